"""Datagram, stdout, file and fan-out sinks, with real sockets on loopback only."""

from __future__ import annotations

import contextlib
import io
import json
import os
import random
import socket
import time
import tomllib
from pathlib import Path

import msgpack
import pytest

from agent.car.sinks import MultiSink, Sink, sinks_from_config
from agent.car.sinks.datagram import (
    DEFAULT_MAX_DATAGRAM,
    UdpSink,
    UnixDatagramSink,
    open_datagram_sink,
)
from agent.car.sinks.file import FileSink
from agent.car.sinks.spool import SpoolSink, read_spool
from agent.car.sinks.stdout import StdoutSink
from agent.model.errors import InputError

REPO = Path(__file__).resolve().parents[1]


def _msg(seq: int, pad: int = 0) -> dict:
    return {
        "schema": "parkagent.occupancy/1",
        "vehicle_id": "probe-01",
        "seq": seq,
        "segment": {"id": f"probe-01-{seq:06d}", "t_start": 1.5, "t_end": 2.5, "points": 3},
        "stalls": [{"id": "A-001", "occupied": True, "p_occupied": 0.93}],
        "gaps": [],
        "clusters": [{"center": [-83.71612, 42.29311], "points": 152}],
        "pad": "x" * pad,
    }


def _recv(sock: socket.socket, timeout: float = 2.0) -> dict:
    sock.settimeout(timeout)
    data = sock.recv(70000)
    return msgpack.unpackb(data, raw=False)


@pytest.fixture
def udp4_receiver():
    r = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    r.bind(("127.0.0.1", 0))
    yield r, r.getsockname()[1]
    r.close()


def test_every_sink_has_the_protocol(tmp_path):
    spool = SpoolSink(tmp_path / "spool", fsync=False)
    sinks = [
        spool,
        UdpSink("udp://127.0.0.1:9"),
        UnixDatagramSink("unix:///nonexistent.sock"),
        StdoutSink(io.StringIO()),
    ]
    for s in sinks:
        assert isinstance(s, Sink)
        s.close()


def test_udp_unicast_ipv4_delivers_one_msgpack_message_per_datagram(udp4_receiver):
    r, port = udp4_receiver
    with UdpSink(f"udp://127.0.0.1:{port}") as sink:
        sink.write(_msg(1))
        sink.write(_msg(2))
        assert _recv(r) == _msg(1)
        assert _recv(r) == _msg(2)
        assert sink.sent == 2 and not sink.errors
        assert not sink.sock.getblocking()


def test_udp_unicast_ipv6_loopback():
    try:
        r = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
        r.bind(("::1", 0))
    except OSError as e:
        pytest.skip(f"no IPv6 loopback here: {e}")
    with r, UdpSink(f"udp://[::1]:{r.getsockname()[1]}") as sink:
        sink.write(_msg(7))
        assert _recv(r)["seq"] == 7
        assert sink.sent == 1


def test_udp_multicast_on_loopback():
    group = f"239.255.{random.randrange(1, 255)}.{random.randrange(1, 255)}"
    r = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    # Bound to the group address: only this group's datagrams reach the socket.
    r.bind((group, 0))
    port = r.getsockname()[1]
    mreq = socket.inet_aton(group) + socket.inet_aton("127.0.0.1")
    r.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
    with r, UdpSink(f"udp://{group}:{port}?ttl=0&if=127.0.0.1") as sink:
        assert sink.multicast
        assert sink.sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0
        assert sink.sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP) == 1
        sink.write(_msg(3))
        assert _recv(r) == _msg(3)
        assert sink.sent == 1 and not sink.errors


def test_udp_multicast_interface_by_name_and_defaults():
    with UdpSink("udp://239.255.0.1:5005?if=lo") as sink:
        # Default TTL is 1: the vehicle's own network segment, never routed further.
        assert sink.sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 1
        sink._set_multicast_if()  # applied at the first send; by name via ip_mreqn
    with UdpSink("udp://239.255.0.1:5005?loop=0") as sink:
        assert sink.sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP) == 0


def test_udp_ipv6_multicast_failure_is_counted_not_raised():
    # lo has no IPv6 multicast route here (and ff00::/8 goes to eth0, which a test must
    # not use), so the send fails: it must be counted, not raised.
    with UdpSink("udp://[ff02::1:7777]:5005?ttl=0&if=lo") as sink:
        assert sink.sock.getsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS) == 0
        sink.write(_msg(1))
        assert sink.sent + sum(sink.errors.values()) == 1


def test_udp_broadcast_on_loopback():
    # 127.255.255.255 is lo's broadcast address: a broadcast that stays on this machine.
    r = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    r.bind(("127.255.255.255", 0))
    with r, UdpSink(f"udp://127.255.255.255:{r.getsockname()[1]}") as sink:
        sink.write(_msg(4))
        assert _recv(r) == _msg(4)
    # Without SO_BROADCAST the kernel refuses a broadcast: the sink must have set it.
    plain = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with plain, pytest.raises(PermissionError):
        plain.sendto(b"x", ("127.255.255.255", 9))


def test_udp_limited_broadcast_target_gets_so_broadcast():
    # Not sent: 255.255.255.255 would leave by the default route, off loopback.
    with UdpSink("udp://255.255.255.255:5005") as sink:
        assert sink.sock.getsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST) == 1
        assert sink.sock.getblocking() is False


def test_udp_receiver_absent_is_counted_not_raised(udp4_receiver):
    r, port = udp4_receiver
    r.close()  # nobody listens on that port any more
    with UdpSink(f"udp://127.0.0.1:{port}") as sink:
        for i in range(6):
            sink.write(_msg(i))
            time.sleep(0.01)  # lets the ICMP port-unreachable come back
        assert sink.errors["ECONNREFUSED"] >= 1
        assert sink.sent + sink.errors["ECONNREFUSED"] == 6


def test_too_big_is_counted_never_split(udp4_receiver):
    r, port = udp4_receiver
    with UdpSink(f"udp://127.0.0.1:{port}?max=1000") as sink:
        sink.write(_msg(1, pad=2000))
        sink.write(_msg(2))
        assert sink.errors == {"too big": 1}
        assert _recv(r)["seq"] == 2  # the first never went out, not even in part
    with UdpSink(f"udp://127.0.0.1:{port}") as sink:
        assert sink.max_datagram == DEFAULT_MAX_DATAGRAM
        sink.write(_msg(3, pad=DEFAULT_MAX_DATAGRAM))
        sink.write(_msg(4, pad=60000))
        assert sink.errors == {"too big": 1}
        got = _recv(r)
        assert got["seq"] == 4 and len(got["pad"]) == 60000


@pytest.mark.parametrize(
    "url",
    [
        "udp://localhost:5005",  # no DNS in the car
        "udp://127.0.0.1",  # no port
        "udp://127.0.0.1:0",
        "udp://127.0.0.1:5005?ttl=1",  # ttl on unicast
        "udp://239.255.0.1:5005?ttl=300",
        "udp://239.255.0.1:5005?loop=yes",
        "udp://239.255.0.1:5005?hops=1",
        "udp://239.255.0.1:5005?if=a/b",
        "udp://127.0.0.1:5005?max=70000",
        "unix://relative.sock",
        "unix://@",
        "unix:///x.sock?ttl=1",
        "tcp://127.0.0.1:5005",
    ],
)
def test_bad_targets_are_value_errors(url):
    with pytest.raises(ValueError):
        open_datagram_sink(url).close()


@pytest.fixture
def unix_receiver(tmp_path):
    path = tmp_path / "occupancy.sock"
    r = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    r.bind(str(path))
    yield r, path
    r.close()


def test_unix_datagram_path(unix_receiver):
    r, path = unix_receiver
    with UnixDatagramSink(f"unix://{path}") as sink:
        sink.write(_msg(5))
        assert _recv(r) == _msg(5)
        assert sink.sent == 1 and not sink.errors


def test_unix_datagram_abstract():
    name = f"parkagent-test-{os.getpid()}-{random.randrange(1 << 30)}"
    r = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    r.bind("\0" + name)
    with r, open_datagram_sink(f"unix://@{name}") as sink:
        sink.write(_msg(6))
        assert _recv(r) == _msg(6)


def test_unix_receiver_absent_or_gone_is_counted(unix_receiver, tmp_path):
    with UnixDatagramSink(f"unix://{tmp_path}/missing.sock") as sink:
        sink.write(_msg(1))
        assert sink.errors == {"ENOENT": 1} and sink.sent == 0
    r, path = unix_receiver
    r.close()  # the socket file stays, nobody reads it
    with UnixDatagramSink(f"unix://{path}") as sink:
        sink.write(_msg(2))
        assert sink.errors == {"ECONNREFUSED": 1}


def test_unix_receiver_restarting_is_reached_again(tmp_path):
    path = tmp_path / "relay.sock"
    with UnixDatagramSink(f"unix://{path}") as sink:
        sink.write(_msg(1))  # no consumer yet
        r = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        r.bind(str(path))
        with r:
            sink.write(_msg(2))
            assert _recv(r)["seq"] == 2
        assert sink.errors == {"ENOENT": 1} and sink.sent == 1


def test_full_receiver_queue_never_blocks(unix_receiver):
    r, path = unix_receiver  # bound, never read: its queue fills up
    with UnixDatagramSink(f"unix://{path}") as sink:
        t0 = time.monotonic()
        for i in range(2000):
            sink.write(_msg(i))
            if sink.errors:
                break
        assert time.monotonic() - t0 < 5.0
        assert sink.errors["EAGAIN"] >= 1
        assert sink.sent >= 1


def test_stdout_sink_writes_json_lines_flushed_each_time():
    class Recorder(io.StringIO):
        flushes = 0

        def flush(self):
            self.flushes += 1
            super().flush()

    out = Recorder()
    sink = StdoutSink(out)
    sink.write(_msg(1))
    assert out.flushes == 1 and out.getvalue().endswith("\n")
    sink.write(_msg(2))
    lines = out.getvalue().splitlines()
    assert [json.loads(line)["seq"] for line in lines] == [1, 2]
    assert json.loads(lines[0]) == _msg(1)


def test_stdout_sink_broken_pipe_is_counted():
    rfd, wfd = os.pipe()
    os.close(rfd)
    stream = open(wfd, "w", buffering=1)  # noqa: SIM115 (closed below)
    try:
        sink = StdoutSink(stream)
        sink.write(_msg(1))
        sink.write(_msg(2))
        assert sink.errors == {"EPIPE": 1, "not written (stream closed)": 1}
        assert sink.written == 0
    finally:
        with contextlib.suppress(BrokenPipeError):
            stream.close()


def test_multisink_writes_the_spool_first_and_survives_a_failing_sink(tmp_path, udp4_receiver):
    r, port = udp4_receiver
    order = []

    class Failing:
        def write(self, msg):
            order.append("failing")
            raise OSError(28, "No space left on device")

        def flush(self):
            pass

        def close(self):
            pass

    spool = SpoolSink(tmp_path / "spool", fsync=False)
    real_write = spool.write

    def spy(msg):
        order.append("spool")
        real_write(msg)

    spool.write = spy
    with MultiSink(
        [("spool", spool), ("failing", Failing()), ("udp", UdpSink(f"udp://127.0.0.1:{port}"))]
    ) as multi:
        multi.write(_msg(9))
        assert order == ["spool", "failing"]
        assert multi.errors == {"failing: ENOSPC": 1}
        assert _recv(r)["seq"] == 9
        stats = multi.stats()
        assert stats["udp"]["sent"] == 1 and stats["spool"]["written"] == 1
    assert [m["seq"] for m in read_spool(tmp_path / "spool")] == [9]


def test_sinks_from_the_shipped_example_config(tmp_path):
    cfg = tomllib.loads((REPO / "systemd" / "parkagent.toml.example").read_text())
    out = io.StringIO()
    sinks = sinks_from_config({**cfg["sinks"], "stdout": True}, tmp_path, stdout=out)
    with sinks:
        names = [name for name, _ in sinks.sinks]
        assert names[0] == "spool" and names[-1] == "stdout"
        assert set(cfg["sinks"]["udp"]) <= set(names)
        sinks.write(_msg(1))
        assert json.loads(out.getvalue())["seq"] == 1
    assert [m["seq"] for m in read_spool(tmp_path / "spool")] == [1]


@pytest.mark.parametrize(
    "cfg",
    [
        {"udpp": []},
        {"udp": "unix:///x.sock"},
        {"udp": ["udp://localhost:1"]},
        {"udp": [5005]},
        {"spool_max_bytes": 10, "spool_file_bytes": 100},
        {"spool_max_bytes": "big"},
        {"stdout": "yes"},
    ],
)
def test_bad_sink_config_is_an_input_error(cfg, tmp_path):
    with pytest.raises(InputError) as e:
        sinks_from_config(cfg, tmp_path, where="/etc/parkagent/agent.toml")
    assert str(e.value).startswith("/etc/parkagent/agent.toml:")
    # A failed build leaves no lock behind: a corrected config can take the spool.
    sinks_from_config({"spool_dir": "spool"}, tmp_path).close()


@pytest.mark.parametrize("fmt", ["msgpack", "jsonl"])
def test_file_sink_writes_whole_messages_and_leaves_the_stream_open(fmt):
    from agent.model.messages import iter_messages

    class Stream(io.BytesIO):
        flushes = 0

        def flush(self):
            self.flushes += 1

    stream = Stream()
    sink = FileSink(stream, fmt)
    assert isinstance(sink, Sink)
    msgs = [{"seq": i, "stalls": [{"id": f"P-{i}", "p_occupied": 0.5}]} for i in range(3)]
    for i, m in enumerate(msgs):
        sink.write(m)
        assert stream.flushes == i + 1  # each message is out before the next is made
    sink.close()
    assert not stream.closed  # the caller's (an atomic output file, stdout)
    assert list(iter_messages(stream.getvalue())) == msgs
    assert sink.stats() == {"written": 3, "errors": {}}
    with pytest.raises(ValueError, match="unknown message format"):
        FileSink(stream, "xml")
