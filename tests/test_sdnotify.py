"""sd_notify over a real AF_UNIX datagram socket standing in for systemd's."""

from __future__ import annotations

import os
import random
import socket

import pytest

from agent.model import sdnotify
from agent.model.sdnotify import Notifier, watchdog_timeout_s


def _recv(sock: socket.socket) -> list[str]:
    sock.settimeout(2.0)
    return sock.recv(4096).decode().split("\n")


@pytest.fixture(params=["path", "abstract"])
def notify_socket(request, tmp_path):
    """(receiving socket, the NOTIFY_SOCKET value systemd would set)."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if request.param == "path":
        path = tmp_path / "notify"
        sock.bind(str(path))
        value = str(path)
    else:
        name = f"parkagent-notify-{os.getpid()}-{random.randrange(1 << 30)}"
        sock.bind("\0" + name)
        value = "@" + name
    yield sock, value
    sock.close()


def test_ready_status_watchdog_stopping(notify_socket):
    sock, value = notify_socket
    n = Notifier.from_env({"NOTIFY_SOCKET": value})
    assert n.enabled
    assert n.ready(status="listening on can0")
    assert _recv(sock) == ["READY=1", "STATUS=listening on can0"]
    assert n.status("42 segments\nsent")  # one line, whatever the caller passes
    assert _recv(sock) == ["STATUS=42 segments sent"]
    assert n.watchdog()
    assert _recv(sock) == ["WATCHDOG=1"]
    assert n.stopping()
    assert _recv(sock) == ["STOPPING=1"]
    assert n.reloading()
    reload_msg = _recv(sock)
    assert reload_msg[0] == "RELOADING=1" and reload_msg[1].startswith("MONOTONIC_USEC=")
    assert n.sent == 5 and not n.errors
    n.close()


def test_module_level_notify_reads_the_environment(notify_socket, monkeypatch):
    sock, value = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", value)
    assert sdnotify.notify("READY=1")
    assert _recv(sock) == ["READY=1"]


def test_watchdog_tick_pings_at_half_the_timeout(notify_socket):
    sock, value = notify_socket
    env = {"NOTIFY_SOCKET": value, "WATCHDOG_USEC": "30000000", "WATCHDOG_PID": str(os.getpid())}
    n = Notifier.from_env(env)
    assert n.watchdog_interval_s == 15.0
    assert n.tick(now=100.0)  # the first tick pings at once
    assert _recv(sock) == ["WATCHDOG=1"]
    assert not n.tick(now=110.0)
    assert n.tick(now=115.0)
    assert _recv(sock) == ["WATCHDOG=1"]
    assert n.sent == 2


def test_watchdog_is_not_ours_when_the_pid_differs():
    assert watchdog_timeout_s({"WATCHDOG_USEC": "2000000"}) == 2.0
    assert watchdog_timeout_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_timeout_s({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_timeout_s({"WATCHDOG_USEC": "soon"}) is None
    assert watchdog_timeout_s({}) is None


def test_not_under_systemd_is_a_no_op():
    n = Notifier.from_env({})
    assert not n.enabled
    assert n.ready() is False and n.watchdog() is False and n.status("x") is False
    assert n.watchdog_interval_s is None and n.tick() is False
    assert n.sent == 0 and not n.errors


def test_socket_gone_is_counted_not_raised(tmp_path):
    n = Notifier(str(tmp_path / "no-such-socket"))
    assert n.ready() is False
    assert n.errors == {"ENOENT": 1}
    assert Notifier("vsock:2:1234").enabled is False  # unsupported form: no-op


def test_assignments_are_checked():
    n = Notifier("@whatever")
    with pytest.raises(ValueError):
        n.notify("READY")
    with pytest.raises(ValueError):
        n.notify("STATUS=a\nREADY=1")
