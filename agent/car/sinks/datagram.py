"""Datagram sinks: one msgpack message per UDP or Unix datagram, sent without blocking.

Targets are URLs:

- ``udp://127.0.0.1:5005``, ``udp://[::1]:5005``: unicast.
- ``udp://255.255.255.255:5005``, ``udp://192.168.1.255:5005``: broadcast. SO_BROADCAST
  is set on every IPv4 socket, since a subnet's broadcast address cannot be told from a
  unicast one without the interface's netmask; it has no effect on unicast.
- ``udp://239.255.0.1:5005?ttl=1&loop=1&if=192.168.1.10``: multicast. ``ttl`` (default 1:
  the vehicle's own network segment) sets IP_MULTICAST_TTL / IPV6_MULTICAST_HOPS, ``loop``
  IP_MULTICAST_LOOP (default 1, so a consumer on the same computer hears it), ``if`` the
  outgoing interface by address or name (IP_MULTICAST_IF / IPV6_MULTICAST_IF; default:
  the route's).
- ``unix:///run/parkagent/occupancy.sock``, ``unix://@name`` (abstract namespace): a Unix
  datagram socket that the consumer has bound; the agent needs write permission on it.

Every target also takes ``max=N``: the largest datagram sent (default and ceiling 65507,
the IPv4 UDP limit, used for Unix sockets too so that a consumer reading with a 64 KiB
buffer never gets a truncated message). A message is never split: one that does not fit
is not sent and is counted as "too big" (the spool still has it).

Only numeric addresses: resolving a host name can block for seconds, and the agent must
never wait on the network. Sockets are non-blocking; every send failure (EAGAIN when the
receiver's queue is full, ENOBUFS, ECONNREFUSED when no one listens, ENOENT when the
socket file is missing, ENETUNREACH while an interface is down, EPERM from a firewall or
the unit's IPAddressDeny=) is counted by errno name in ``errors``, never raised.

UDP sockets are connected, so that the kernel reports an absent receiver (ICMP port
unreachable) as ECONNREFUSED on a later send; that count says "nobody is listening", it
is not an exact count of lost messages (UDP is fire and forget; the spool is the record).
Unix sockets are not connected: each send looks the path up again, so a consumer that
restarts and binds a new socket file is reached without the agent noticing.
"""

from __future__ import annotations

import ipaddress
import socket
import struct
from collections import Counter
from urllib.parse import parse_qsl, unquote, urlsplit

from agent.car.sinks import errno_name
from agent.model.messages import encode

DEFAULT_MAX_DATAGRAM = 65507  # 65535 - 20 (IPv4 header) - 8 (UDP header)
_MAX_UDP6 = 65527  # 65535 - 8: the IPv6 header is outside the payload length


def _flag(value: str, key: str, url: str) -> bool:
    if value not in ("0", "1"):
        raise ValueError(f"{url}: {key} must be 0 or 1")
    return value == "1"


def _int_param(value: str, key: str, url: str, lo: int, hi: int) -> int:
    try:
        v = int(value)
    except ValueError:
        v = None
    if v is None or not lo <= v <= hi:
        raise ValueError(f"{url}: {key} must be an integer in {lo}..{hi}")
    return v


def _is_ipv4(text: str) -> bool:
    try:
        ipaddress.IPv4Address(text)
    except ValueError:
        return False
    return True


def _ifname_ok(name: str) -> bool:
    """As the kernel's dev_valid_name(): 1..15 bytes, not . or .., no / : or space."""
    return (
        0 < len(name.encode()) < 16
        and name not in (".", "..")
        and not any(c in name for c in "/:")
        and not any(c.isspace() for c in name)
    )


class DatagramSink:
    """Shared counters and the one send path."""

    def __init__(self, url: str, max_datagram: int):
        self.url = url
        self.max_datagram = max_datagram
        self.sent = 0
        self.bytes_sent = 0
        self.errors: Counter[str] = Counter()
        self.sock: socket.socket | None = None

    def write(self, msg: dict) -> None:
        self.send_bytes(encode(msg, "msgpack"))

    def send_bytes(self, data: bytes) -> bool:
        if len(data) > self.max_datagram:
            self.errors["too big"] += 1
            return False
        if self.sock is None:
            self.errors["closed"] += 1
            return False
        try:
            self._send(data)
        except OSError as e:
            self.errors[errno_name(e)] += 1
            return False
        self.sent += 1
        self.bytes_sent += len(data)
        return True

    def _send(self, data: bytes) -> None:
        raise NotImplementedError

    def flush(self) -> None:
        """Datagrams leave at write(); nothing is buffered here."""

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def stats(self) -> dict:
        return {"sent": self.sent, "bytes": self.bytes_sent, "errors": dict(self.errors)}

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class UdpSink(DatagramSink):
    """``udp://HOST:PORT[?ttl=N&loop=0|1&if=ADDR|NAME&max=N]`` (module docstring)."""

    def __init__(self, url: str, max_datagram: int = DEFAULT_MAX_DATAGRAM):
        parts = urlsplit(url)
        if parts.scheme != "udp" or not parts.hostname or parts.path not in ("", "/"):
            raise ValueError(f"{url}: expected udp://HOST:PORT")
        try:
            port = parts.port
        except ValueError:
            port = None
        if not port:
            raise ValueError(f"{url}: a port in 1..65535 is required")
        host = unquote(parts.hostname)  # [fe80::1%25eth0] carries its zone percent-encoded
        try:
            ip = ipaddress.ip_address(host.split("%", 1)[0])
        except ValueError:
            raise ValueError(f"{url}: the host must be a numeric IP address") from None
        params = dict(parse_qsl(parts.query, keep_blank_values=True))
        unknown = sorted(set(params) - {"ttl", "loop", "if", "max"})
        if unknown:
            raise ValueError(f"{url}: unknown parameter(s) {', '.join(unknown)}")
        v6 = ip.version == 6
        ceiling = _MAX_UDP6 if v6 else DEFAULT_MAX_DATAGRAM
        if "max" in params:
            max_datagram = _int_param(params["max"], "max", url, 1, ceiling)
        super().__init__(url, min(max_datagram, ceiling))
        self.multicast = ip.is_multicast
        if not self.multicast and ({"ttl", "loop", "if"} & set(params)):
            raise ValueError(f"{url}: ttl, loop and if are for multicast addresses only")
        family = socket.AF_INET6 if v6 else socket.AF_INET
        try:
            info = socket.getaddrinfo(
                host, port, family, socket.SOCK_DGRAM, 0, socket.AI_NUMERICHOST
            )
        except socket.gaierror as e:
            raise ValueError(f"{url}: {e.strerror}") from None
        self.address = info[0][4]
        self.v6 = v6
        self.ttl = _int_param(params.get("ttl", "1"), "ttl", url, 0, 255)
        self.loop = _flag(params.get("loop", "1"), "loop", url)
        self.iface = params.get("if") or None
        if self.iface and not (_is_ipv4(self.iface) and not v6) and not _ifname_ok(self.iface):
            raise ValueError(f"{url}: if= takes an interface name (or, for IPv4, an address)")
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            if not v6:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            if self.multicast:
                if v6:
                    sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS, self.ttl)
                    sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_LOOP, self.loop)
                else:
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, self.ttl)
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, self.loop)
        except BaseException:
            sock.close()
            raise
        self.sock = sock
        self._connected = False

    def _set_multicast_if(self) -> None:
        """IP_MULTICAST_IF / IPV6_MULTICAST_IF. Done at the first send, not at start: the
        interface (a USB modem, Wi-Fi) may not exist or have its address yet at boot, and
        that is a counted send failure, retried, rather than a daemon that will not start."""
        iface = self.iface
        if self.v6:
            index = int(iface) if iface.isdigit() else socket.if_nametoindex(iface)
            self.sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_IF, index)
            return
        try:
            addr = ipaddress.IPv4Address(iface)
        except ValueError:
            # By name: struct ip_mreqn {imr_multiaddr, imr_address, imr_ifindex}.
            mreqn = struct.pack("@4s4si", bytes(4), bytes(4), socket.if_nametoindex(iface))
            self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, mreqn)
        else:
            self.sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, addr.packed)

    def _send(self, data: bytes) -> None:
        if not self._connected:
            # Connected lazily, and again after a failure: a route that does not exist yet
            # (interface down at boot) fails this send, counted under its errno, not the
            # daemon's start.
            if self.multicast and self.iface:
                self._set_multicast_if()
            self.sock.connect(self.address)
            self._connected = True
        self.sock.send(data)


class UnixDatagramSink(DatagramSink):
    """``unix:///path/to.sock`` or ``unix://@abstract-name``."""

    def __init__(self, url: str, max_datagram: int = DEFAULT_MAX_DATAGRAM):
        if not url.startswith("unix://"):
            raise ValueError(f"{url}: expected unix:///PATH or unix://@NAME")
        rest, _, query = url[len("unix://") :].partition("?")
        params = dict(parse_qsl(query, keep_blank_values=True))
        unknown = sorted(set(params) - {"max"})
        if unknown:
            raise ValueError(f"{url}: unknown parameter(s) {', '.join(unknown)}")
        if "max" in params:
            max_datagram = _int_param(params["max"], "max", url, 1, DEFAULT_MAX_DATAGRAM)
        super().__init__(url, min(max_datagram, DEFAULT_MAX_DATAGRAM))
        rest = unquote(rest)
        if rest.startswith("@") and len(rest) > 1:
            self.address: str | bytes = b"\0" + rest[1:].encode()
        elif rest.startswith("/"):
            self.address = rest
        else:
            raise ValueError(f"{url}: expected an absolute path or @name after unix://")
        if len(self.address) > 107:
            raise ValueError(f"{url}: a Unix socket address is at most 107 bytes")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.setblocking(False)
        self.sock = sock

    def _send(self, data: bytes) -> None:
        self.sock.sendto(data, self.address)


def open_datagram_sink(url: str, max_datagram: int = DEFAULT_MAX_DATAGRAM) -> DatagramSink:
    """A UdpSink or UnixDatagramSink for ``url``; ValueError for a malformed target."""
    if url.startswith("udp://"):
        return UdpSink(url, max_datagram)
    if url.startswith("unix://"):
        return UnixDatagramSink(url, max_datagram)
    raise ValueError(f"{url}: a datagram target is udp://... or unix://...")
