"""The systemd notify protocol (sd_notify(3)) without libsystemd: newline-separated
``KEY=value`` assignments in one datagram to the AF_UNIX socket named by
``$NOTIFY_SOCKET`` (a path, or ``@name`` in the abstract namespace).

Outside systemd (no NOTIFY_SOCKET) every call is a no-op returning False, so the daemon
calls it unconditionally. A failed send is counted in ``errors`` and never raised: a
status line is not worth the agent's life. With Type=notify, READY=1 ends the start-up
(the unit waits for it); with WatchdogSec=, systemd sets ``$WATCHDOG_USEC`` and kills and
restarts the agent if WATCHDOG=1 does not come at least that often, so the main loop
calls ``tick()`` and it pings at half the timeout, as sd_watchdog_enabled(3) advises.
"""

from __future__ import annotations

import errno
import os
import socket
import time
from collections import Counter
from collections.abc import Mapping


def _address(value: str) -> str | bytes | None:
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    return None  # vsock:CID:PORT and other forms newer systemd may use: not supported


def watchdog_timeout_s(env: Mapping[str, str] | None = None) -> float | None:
    """The watchdog timeout systemd set for THIS process, in seconds, or None.

    ``$WATCHDOG_PID``, when set, must be our pid: a child that inherited the environment
    must not ping on the parent's behalf."""
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC", "")
    if not usec.isdigit() or int(usec) == 0:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid is not None and (not pid.isdigit() or int(pid) != os.getpid()):
        return None
    return int(usec) / 1e6


class Notifier:
    """``Notifier.from_env()`` in the daemon; an explicit ``address`` in tests."""

    def __init__(self, address: str | None, watchdog_timeout: float | None = None):
        self.address = _address(address) if address else None
        self.watchdog_timeout = watchdog_timeout
        self.sent = 0
        self.errors: Counter[str] = Counter()
        self._sock: socket.socket | None = None
        self._last_ping: float | None = None

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> Notifier:
        env = os.environ if env is None else env
        return cls(env.get("NOTIFY_SOCKET") or None, watchdog_timeout_s(env))

    @property
    def enabled(self) -> bool:
        return self.address is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """How often to send WATCHDOG=1: half the timeout, or None without a watchdog."""
        if not self.enabled or self.watchdog_timeout is None:
            return None
        return self.watchdog_timeout / 2

    def notify(self, *assignments: str) -> bool:
        """Sends ``KEY=value`` assignments in one datagram; True if it went out."""
        if self.address is None:
            return False
        for a in assignments:
            if "=" not in a or "\n" in a:
                raise ValueError(f"not a single KEY=value assignment: {a!r}")
        data = "\n".join(assignments).encode()
        try:
            if self._sock is None:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                # systemd reads its notify socket promptly; a bounded wait covers a busy
                # PID 1 without ever hanging the agent.
                sock.settimeout(1.0)
                self._sock = sock
            self._sock.sendto(data, self.address)
        except OSError as e:
            name = errno.errorcode.get(e.errno, type(e).__name__) if e.errno else "timeout"
            self.errors[name] += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        parts = ["READY=1"]
        if status is not None:
            parts.append(_status(status))
        return self.notify(*parts)

    def status(self, text: str) -> bool:
        """Shown by ``systemctl status`` ("Status: ..."); one line."""
        return self.notify(_status(text))

    def watchdog(self) -> bool:
        self._last_ping = time.monotonic()
        return self.notify("WATCHDOG=1")

    def tick(self, now: float | None = None) -> bool:
        """WATCHDOG=1 if half the watchdog timeout has passed since the last one. Call it
        from the loop that does the work, so a stuck loop stops the pings."""
        interval = self.watchdog_interval_s
        if interval is None:
            return False
        now = time.monotonic() if now is None else now
        if self._last_ping is not None and now - self._last_ping < interval:
            return False
        self._last_ping = now
        return self.notify("WATCHDOG=1")

    def reloading(self) -> bool:
        # MONOTONIC_USEC lets systemd >= 253 (Type=notify-reload) order the reload.
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self.notify("RELOADING=1", f"MONOTONIC_USEC={usec}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _status(text: str) -> str:
    return "STATUS=" + " ".join(str(text).split())


def notify(*assignments: str) -> bool:
    """One-shot sd_notify: ``notify("READY=1")``. No-op (False) outside systemd."""
    n = Notifier.from_env()
    try:
        return n.notify(*assignments)
    finally:
        n.close()
