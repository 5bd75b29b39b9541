"""`parkagent run` as the harness's child process: its command line, its stderr read line
by line (ready, log lines), its stats file, its CPU and memory, and the wait until it has
taken in everything that was played."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path


class DaemonProcess:
    """``parkagent run`` as a child process, its stderr collected line by line."""

    def __init__(self, argv: list[str], echo: bool = True, env: dict | None = None):
        self.argv = argv
        self.echo = echo
        if env is None:
            env = dict(os.environ)
            # The harness's own systemd context (if any) is not the daemon's.
            for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                env.pop(k, None)
        env = dict(env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        self.env = env
        self.lines: list[str] = []
        self.ready = threading.Event()
        self.proc: subprocess.Popen | None = None
        self._cond = threading.Condition()
        self._reader: threading.Thread | None = None
        self.stats_path: Path | None = None
        if "--stats-json" in argv:
            self.stats_path = Path(argv[argv.index("--stats-json") + 1])

    def start(self) -> DaemonProcess:
        self.proc = subprocess.Popen(
            self.argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
            env=self.env,
        )
        self._reader = threading.Thread(target=self._read, name="daemon-stderr", daemon=True)
        self._reader.start()
        return self

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stderr is not None
        for line in self.proc.stderr:
            line = line.rstrip("\n")
            with self._cond:
                self.lines.append(line)
                if line.strip() == "parkagent: ready":
                    self.ready.set()
                self._cond.notify_all()
            if self.echo:
                print(f"  daemon| {line}", file=sys.stderr, flush=True)
        with self._cond:
            self._cond.notify_all()

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def wait_ready(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.ready.wait(0.2):
                return True
            if not self.alive():
                return self.ready.is_set()
        return False

    def wait_for_line(self, needle: str, timeout_s: float, after: int = 0) -> str | None:
        """The first stderr line (from index ``after``) containing ``needle``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for line in self.lines[after:]:
                    if needle in line:
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or (not self.alive() and not self._reader.is_alive()):
                    return None
                self._cond.wait(min(left, 0.2))

    def stats(self) -> dict | None:
        if self.stats_path is None:
            return None
        try:
            return json.loads(self.stats_path.read_text())
        except (OSError, ValueError):
            return None

    def signal(self, sig: int) -> None:
        if self.alive():
            self.proc.send_signal(sig)

    def terminate(self, timeout_s: float) -> int | None:
        """SIGTERM, then waits; None if it did not exit in time (then it is killed)."""
        if self.proc is None:
            return None
        self.signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            return None
        if self._reader is not None:
            self._reader.join(timeout=5)
        return rc

    def kill(self) -> None:
        if self.alive():
            self.proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=10)

    def tail(self, n: int = 15) -> str:
        return "\n".join(self.lines[-n:])


def daemon_argv(
    channel: str | list[str],
    gps_link: Path | None,
    state_dir: Path,
    vehicle: Path,
    stall_map: Path | None,
    stats: Path,
    interface: str = "socketcan",
    extra: list[str] | None = None,
) -> list[str]:
    argv = [sys.executable, "-m", "agent", "run", "--interface", interface]
    for ch in [channel] if isinstance(channel, str) else channel:
        argv += ["--channel", ch]
    argv += ["--state-dir", str(state_dir), "--vehicle", str(vehicle)]
    if stall_map is not None:
        argv += ["--map", str(stall_map)]
    if gps_link is not None:
        argv += ["--gps-device", str(gps_link), "--baud", "115200"]
    else:
        argv += ["--no-gps"]
    argv += ["--stats-json", str(stats), "--status-interval", "1"]
    return argv + list(extra or [])


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of a process, from /proc/<pid>/stat."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_kb(pid: int) -> int | None:
    with contextlib.suppress(OSError, ValueError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return None


def gps_lines_read(stats: dict) -> int:
    """NMEA lines the daemon's GPS readers have handed to its front end's inbox."""
    readers = stats.get("readers", [])
    return sum(int(r.get("counts", {}).get("lines", 0)) for r in readers if r.get("kind") != "can")


def wait_taken_in(
    daemon: DaemonProcess, frames: int, timeout_s: float, gps_lines: int | None = None
) -> bool:
    """Until the daemon's stats say its front end has handled ``frames`` frames and (if
    given) its GPS reader has read ``gps_lines`` lines, with nothing left in its inbox; or
    its counts have stood still for 5 s (something lost for good), or the time is up.
    True if everything was taken in. A line counted by the reader is in the inbox until
    handled, and the stats are written between turns of the main loop: an empty inbox
    there means all of it went through the front end."""
    deadline = time.monotonic() + timeout_s
    last, still_since = None, time.monotonic()
    while time.monotonic() < deadline and daemon.alive():
        s = daemon.stats() or {}
        lines = gps_lines_read(s)
        if (
            s.get("frames", 0) >= frames
            and (gps_lines is None or lines >= gps_lines)
            and s.get("inbox", 1) == 0
        ):
            return True
        now = (s.get("frames"), lines)
        if now != last:
            last, still_since = now, time.monotonic()
        elif time.monotonic() - still_since > 5.0:
            return False
        time.sleep(0.3)
    return False
