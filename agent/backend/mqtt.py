"""MQTT: messages through a broker (Mosquitto, EMQX, HiveMQ ...), optional (``[mqtt]`` extra:
paho-mqtt >= 2).

Topic layout: ``parkagent/v1/occupancy/<area>/<vehicle_id>``, the payload the signed
msgpack message, unchanged (the HMAC covers it end to end; the broker is not trusted).
``<area>`` partitions a city (a geohash or H3 cell of the segment, or a lot's name); a
fusion service subscribes to the areas it owns (``.../occupancy/<area>/+``) or to all
(``.../occupancy/#``).

Delivery is at least once and nothing is lost in a crash: the service's client has a
fixed client id and a persistent session (clean_session false), subscribes with QoS 1 and
acknowledges a message (PUBACK) only after the SQLite transaction that accepted or
rejected it has committed. A message whose batch never committed (SIGKILL) is redelivered
by the broker when the service connects again; if it had in fact committed just before
the kill, the redelivered copy is counted as a replay, which is what it is.

``MqttSource`` looks like the datagram sources to the service's loop: a file descriptor
to wait on (a socketpair the client's network thread writes to) and ``recv_batch``.
``MqttSink`` is the vehicle side: ``write(msg)`` publishes with QoS 1.
"""

from __future__ import annotations

import contextlib
import queue
import socket
import threading
from urllib.parse import urlsplit

from agent.model.errors import InputError
from agent.model.messages import encode

DEFAULT_TOPIC = "parkagent/v1/occupancy/#"


def _client_module():
    try:
        import paho.mqtt.client as mqtt
    except ImportError:
        raise InputError(None, "MQTT needs paho-mqtt (pip install 'parkagent[mqtt]')") from None
    return mqtt


def parse_mqtt_url(url: str) -> tuple[str, int, str]:
    """``mqtt://HOST[:PORT][/TOPIC FILTER]`` -> (host, port, topic filter)."""
    parts = urlsplit(url)
    try:
        port = parts.port or 1883
    except ValueError:
        port = None
    if parts.scheme != "mqtt" or not parts.hostname or port is None:
        raise ValueError(f"{url}: expected mqtt://HOST[:PORT][/topic/filter]")
    topic = parts.path.lstrip("/") or DEFAULT_TOPIC
    return parts.hostname, port, topic


def topic_for(vehicle_id: str, area: str = "default", prefix: str = "parkagent/v1/occupancy"):
    for part in (vehicle_id, area):
        if not part or any(c in part for c in "/+#\0"):
            raise ValueError(f"{part!r} cannot be an MQTT topic level")
    return f"{prefix}/{area}/{vehicle_id}"


class MqttSource:
    """A subscription whose messages the service's loop reads like datagrams."""

    kind = "mqtt"

    def __init__(self, url: str, client_id: str = "parkagent-fuse", keepalive: int = 30):
        mqtt = _client_module()
        try:
            self.host, self.port, self.topic = parse_mqtt_url(url)
        except ValueError as e:
            raise InputError(url, str(e)) from None
        self.url = url
        self.received = 0
        self._queue: queue.Queue = queue.Queue()
        self._unacked: list[tuple[int, int]] = []
        self._lock = threading.Lock()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.connected = threading.Event()
        self.client = mqtt.Client(
            mqtt.CallbackAPIVersion.VERSION2,
            client_id=client_id,
            clean_session=False,
            manual_ack=True,
        )
        self.client.on_connect = self._on_connect
        self.client.on_message = self._on_message
        try:
            self.client.connect(self.host, self.port, keepalive)
        except OSError as e:
            self.close()
            raise InputError(url, f"cannot reach the broker: {e.strerror or e}") from None
        self.client.loop_start()

    # paho's network thread --------------------------------------------------------------

    def _on_connect(self, client, userdata, flags, reason_code, properties) -> None:
        if not reason_code.is_failure:
            # Subscribing at every (re)connect; the persistent session keeps the queue.
            client.subscribe(self.topic, qos=1)
            self.connected.set()

    def _on_message(self, client, userdata, message) -> None:
        self._queue.put((bytes(message.payload), message.mid, message.qos))
        with contextlib.suppress(BlockingIOError):
            self._wake_w.send(b"\0")

    # the service's thread ---------------------------------------------------------------

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}/{self.topic}"

    def fileno(self) -> int:
        return self._wake_r.fileno()

    @property
    def sock(self):
        return self._wake_r  # what the service's selector registers

    def recv_batch(self, max_n: int) -> list[tuple[bytes, bool]]:
        with contextlib.suppress(BlockingIOError):
            while self._wake_r.recv(4096):
                pass
        out = []
        while len(out) < max_n:
            try:
                payload, mid, qos = self._queue.get_nowait()
            except queue.Empty:
                break
            out.append((payload, False))
            if qos > 0:
                self._unacked.append((mid, qos))
        if self._queue.qsize():
            with contextlib.suppress(BlockingIOError):
                self._wake_w.send(b"\0")  # more than a batch waiting: come back at once
        self.received += len(out)
        return out

    def committed(self) -> None:
        """The batch's transaction has committed: acknowledge its messages to the broker."""
        for mid, qos in self._unacked:
            self.client.ack(mid, qos)
        self._unacked.clear()

    def rolled_back(self) -> None:
        """Not committed: no PUBACK, so the broker delivers them again after a reconnect."""
        self._unacked.clear()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.client.loop_stop()
            self.client.disconnect()
        self._wake_r.close()
        self._wake_w.close()


class MqttSink:
    """Publishes each message (msgpack) with QoS 1 to ``topic_for(vehicle_id, area)``."""

    def __init__(self, url: str, area: str = "default", client_id: str = ""):
        mqtt = _client_module()
        try:
            self.host, self.port, _ = parse_mqtt_url(url)
        except ValueError as e:
            raise InputError(url, str(e)) from None
        self.area = area
        self.sent = 0
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id)
        try:
            self.client.connect(self.host, self.port, 30)
        except OSError as e:
            raise InputError(url, f"cannot reach the broker: {e.strerror or e}") from None
        self.client.loop_start()

    def write(self, msg: dict) -> None:
        info = self.client.publish(
            topic_for(str(msg["vehicle_id"]), self.area), encode(msg, "msgpack"), qos=1
        )
        self._last = info
        self.sent += 1

    def send_bytes(self, data: bytes, vehicle_id: str) -> None:
        self._last = self.client.publish(topic_for(vehicle_id, self.area), data, qos=1)
        self.sent += 1

    def flush(self, timeout: float = 5.0) -> None:
        last = getattr(self, "_last", None)
        if last is not None:
            last.wait_for_publish(timeout)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.flush()
            self.client.loop_stop()
            self.client.disconnect()

    def __enter__(self) -> MqttSink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
