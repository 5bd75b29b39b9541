"""The live agent: the same pipeline as the replay, fed by SocketCAN and a GPS receiver.

Threads, and why:
- one reader thread per source (CAN, GPS), so that receiving never waits on anything: a
  reader hands batches to the bounded ``inbox`` without blocking and counts what did not
  fit;
- the main thread runs the driver and its FrontEnd (agent.car.driver: the same scheduling,
  GPS-loss and quiet-radar rules as the replay; decode, project, segment: vectorised and
  cheap) and handles signals, STATUS and the systemd watchdog (pinged from this loop, so a
  wedged front end stops the pings and systemd restarts the agent);
- one worker thread runs the SegmentProcessor (clustering, SVMs, matching) and writes to
  the sinks, so that a slow segment never holds up the front end or the watchdog.

Rules on top of the driver's:
- Memory is bounded: the inbox holds at most ``INBOX_BATCHES`` batches, the worker queue
  ``WORK_SEGMENTS`` segments (the segmenter caps a segment at 600 m / 300 s), the driver
  holds a second or two of frames (until the GPS is a second ahead of them, or lost), and
  the pose track, clock window and decoder keep only a few seconds.
- Catching up: each turn of the main loop takes everything waiting in the inbox and pushes
  it as one NMEA push and one frame batch, so a front end that fell behind does bigger,
  not more, pushes; the driver's clock is then the inputs' own receive times (the wall
  clock is given to it only when nothing waits), and a stall of the whole process (the GIL
  held by a long C call, a throttled CPU) is not counted as time without fixes.

On SIGTERM or SIGINT the readers stop (handing over what the kernel already held), the
open segment is closed and processed, the sinks are flushed and closed, and the process
exits 0: a message for the last stretch of driving is never lost. SIGUSR1 logs the status
line. ``stats_path`` gets a JSON snapshot at every status interval and at exit.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from agent.car.can_frames import FrameBatch
from agent.car.detect import margins
from agent.car.driver import RADAR_IDLE_S, Driver
from agent.car.interfaces.opening import first_open_error, first_open_failures
from agent.car.interfaces.socketcan import CAN_MTU, mtu_of
from agent.car.pipeline import FrontEnd, SegmentProcessor
from agent.car.points import Segment
from agent.car.segmenter import GPS_LOSS_S
from agent.model.errors import InputError

INBOX_BATCHES = 4096  # ~80 s of CAN batches at 20 ms: the front end is far faster
WORK_SEGMENTS = 8  # closed segments waiting for the worker; one is ~a minute of driving
STATUS_EVERY_S = 5.0
READY_WAIT_S = 2.0  # how long READY waits for the CAN bus to open (it may never, at boot)
MERGE_FRAMES = 20000  # at most this many frames (~2.5 s of a full bus) pushed at once
PUMP_ITEMS = 4096  # inbox items taken per turn of the main loop
PUMP_MAX_S = 0.2  # and no longer than this taking them
STALL_S = 0.4  # a turn of the main loop this much longer than its wait is a stall
SMALL_RCVBUF = 2 << 20  # below this, say how to raise net.core.rmem_max
BEHIND_ITEMS = 4  # inbox items (~20 ms of input each) that mean the front end is behind
# Reader counts that are faults worth a line in STATUS (the rest is routine).
_FAULTS = (
    "link_down",
    "link_up",
    "interface_gone",
    "reconnects",
    "open_failed",
    "recv_failed",
    "read_failed",
    "socket_drops",
    "frames_dropped_queue_full",
    "lines_dropped_queue_full",
    "fixes_dropped_queue_full",
    "overlong_line",
    "bad_json",
)


@dataclass
class DaemonParts:
    front: FrontEnd
    processor: SegmentProcessor
    sinks: object  # agent.car.sinks.MultiSink
    notifier: object  # agent.model.sdnotify.Notifier
    readers: list  # threads with .start() .stop() .join() .counts .snapshot()
    inbox: queue.Queue
    # Signs a message (agent.model.auth.sign under the vehicle's key) before any sink sees
    # it, so the spool keeps what went on the wire and can be ingested as it is.
    sign: Callable[[dict], dict] | None = None


def rss_kb() -> int | None:
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return None


class Daemon:
    def __init__(
        self,
        parts: DaemonParts,
        gps_loss_s: float = GPS_LOSS_S,
        status_interval_s: float = STATUS_EVERY_S,
        stats_path: str | Path | None = None,
        log=None,
        stop_event: threading.Event | None = None,
        status_event: threading.Event | None = None,
        require_open: bool = False,
    ):
        """``require_open``: a CAN interface or GPS device that cannot be opened at start
        is an InputError (exit status 2) instead of being retried until it can."""
        self.p = parts
        self.require_open = require_open
        self.gps_loss_s = gps_loss_s
        self.driver = Driver(parts.front, gps_loss_s, on_event=self._gps_event)
        self.status_interval_s = status_interval_s
        self.stats_path = Path(stats_path) if stats_path else None
        self.log = log or (lambda text: print(text, file=sys.stderr, flush=True))
        self.counts: Counter = Counter()
        self.last_seq: int | None = None
        self.fatal: str | None = None
        self._stop = stop_event or threading.Event()
        self._status_requested = status_event or threading.Event()
        self._work: queue.Queue[Segment | None] = queue.Queue(maxsize=WORK_SEGMENTS)
        self._worker = threading.Thread(target=self._work_loop, name="segments", daemon=True)
        self._started_mono = time.monotonic()
        self._last_frames_mono: float | None = None
        self._newest_frame_t = -math.inf  # receive time of the newest frame handled
        self._state = "starting"

    def request_stop(self, *_args) -> None:
        self._stop.set()

    def request_status(self, *_args) -> None:
        self._status_requested.set()

    def install_signal_handlers(self) -> None:
        signal.signal(signal.SIGTERM, self.request_stop)
        signal.signal(signal.SIGINT, self.request_stop)
        signal.signal(signal.SIGUSR1, self.request_status)

    # -- the main loop ------------------------------------------------------------------

    def run(self) -> int:
        # The SVM's binding is loaded at the first fit (agent.model.native; scikit-learn's
        # whole ~1 s import where that falls back): here, before "ready", not in a message
        margins.preload()
        self._worker.start()
        for r in self.p.readers:
            r.start()
        if self.require_open:
            failed = first_open_failures(self.p.readers, self._stop)
            if failed:
                self._abandon()
                raise first_open_error(failed)
        self._wait_for_can()
        self._state = "running"
        self.p.notifier.ready(self.status_line())
        self.log("parkagent: ready")
        next_status = time.monotonic() + self.status_interval_s
        try:
            prev = time.monotonic()
            while not self._stop.is_set() and self.fatal is None:
                self._pump(timeout=0.1)
                now = time.monotonic()
                self._discount_stall(now - prev)
                prev = now
                # The driver's rules judge by what has been handled; with more than a few
                # batches (tens of ms) waiting in the inbox the daemon is behind, and a fix
                # may be among them: the wall clock is not given to the driver then.
                if self.p.inbox.qsize() < BEHIND_ITEMS:
                    self._queue(self.driver.tick(time.time()))
                self._check_readers()
                self.p.notifier.tick()
                if now >= next_status:
                    self.p.notifier.status(self.status_line())
                    self._write_stats()
                    next_status = now + self.status_interval_s
                if self._status_requested.is_set():
                    self._status_requested.clear()
                    self.log(f"parkagent: status: {self.status_line()}")
                    self._write_stats()
        finally:
            self._shutdown()
        if self.fatal is not None:
            self.log(f"parkagent: fatal: {self.fatal}")
            return 1
        return 0

    def _wait_for_can(self) -> None:
        cans = [r for r in self.p.readers if hasattr(r, "channel")]
        deadline = time.monotonic() + READY_WAIT_S
        while cans and not all(r.connected.is_set() for r in cans):
            if time.monotonic() > deadline or self._stop.is_set():
                for r in cans:
                    if not r.connected.is_set():
                        self.log(f"parkagent: waiting for {r.channel}: {r.last_error}")
                return
            time.sleep(0.02)
        for r in cans:
            fd_socketcan = getattr(r, "fd", False) and getattr(r, "interface", "") == "socketcan"
            if fd_socketcan and mtu_of(r.channel) == CAN_MTU:
                self.log(
                    f"parkagent: warning: {r.channel} carries classic CAN only (MTU 16) "
                    "but the radar sends CAN FD frames: none will arrive; bring it up "
                    f"as CAN FD (ip link set {r.channel} mtu 72, or type can ... fd on)"
                )
            buf = getattr(r, "rcvbuf_bytes", None)
            if buf is not None and buf < SMALL_RCVBUF:
                # Without CAP_NET_ADMIN (the systemd unit drops it) the socket gets at most
                # net.core.rmem_max: ~208 KiB by default, some 280 frames, 35 ms of a full bus.
                self.log(
                    f"parkagent: warning: the {r.channel} socket's receive buffer is "
                    f"{buf // 1024} KiB; a stall of the agent longer than "
                    f"~{buf / 768 / 8000 * 1000:.0f} ms at 8,000 frames/s would lose frames: "
                    "set the sysctl net.core.rmem_max = 8388608"
                )

    def _pump(self, timeout: float) -> None:
        """Handles what the readers have handed over: waits for the first item, then takes
        whatever else is there, and pushes it as ONE NMEA push and ONE frame batch. When
        the front end falls behind (a slow machine, a burst), its pushes grow instead of
        multiplying, so the per-call cost is spread and it catches up rather than falling
        further behind. The fixes go in before the frames of the same turn, as the offline
        replay feeds the GPS ahead of the radar: a detection is placed once the fix after
        it is in. Bounded in items, frames and time, so that the main loop's checks (and
        the watchdog) still come round several times a second."""
        try:
            item = self.p.inbox.get(timeout=timeout)
        except queue.Empty:
            return
        deadline = time.monotonic() + PUMP_MAX_S
        frames: list[FrameBatch] = []
        lines: list[str] = []
        n_frames = 0
        taken = 1
        while True:
            kind, payload = item
            if kind == "frames":
                frames.append(payload)
                n_frames += len(payload)
            elif kind == "nmea":
                lines.extend(payload)
            else:
                self._handle(item)
            if n_frames >= MERGE_FRAMES or taken >= PUMP_ITEMS or time.monotonic() > deadline:
                break
            try:
                item = self.p.inbox.get_nowait()
            except queue.Empty:
                break
            taken += 1
        if lines:
            self._handle(("nmea", lines))
        if frames:
            self._handle(("frames", FrameBatch.concat(frames)))

    def _handle(self, item) -> None:
        kind, payload = item
        if kind == "frames":
            self._last_frames_mono = time.monotonic()
            if len(payload):
                self._newest_frame_t = max(self._newest_frame_t, float(payload.t[-1]))
            segments = self.driver.frames(payload)
        elif kind == "nmea":
            segments = self.driver.nmea(payload)
        elif kind == "fixes":
            segments = self.driver.fixes(payload)
        else:
            return
        self._queue(segments)

    def _queue(self, segments: list[Segment], block: bool = False) -> None:
        for seg in segments:
            self.counts["segments"] += 1
            try:
                self._work.put(seg, block=block)
            except queue.Full:
                # The worker is far behind (minutes of driving): keep memory bounded.
                self.counts["segments_dropped_worker_busy"] += 1
                self.log(f"parkagent: segment {seg.index} dropped: the worker is behind")

    def _discount_stall(self, loop_s: float) -> None:
        """A turn of the main loop waits at most 0.1 s for input. A much longer turn means
        the process itself did not run (a long C call on the worker holding the GIL, a
        swapped or throttled machine), and the GPS reader did not either: that time is not
        time without fixes (the driver's GPS-loss clock is moved on by it)."""
        stall = loop_s - 0.1
        if stall < STALL_S:
            return
        self.counts["main_loop_stalls"] += 1
        self.driver.stalled(stall)

    def _gps_event(self, kind: str) -> None:
        """The driver's GPS-loss rule changed state: counted and logged."""
        self.counts[kind] += 1
        if kind == "gps_lost":
            self.log("parkagent: GPS lost: closing the open segment")
        else:
            self.log("parkagent: GPS back")

    def _check_readers(self) -> None:
        for r in self.p.readers:
            if not r.is_alive() and not self._stop.is_set():
                # A reader thread only ends on stop(); anything else is a bug: exit non-zero
                # so that systemd restarts the agent (Restart=on-failure).
                self.fatal = f"reader {r.name} stopped unexpectedly: {r.last_error}"

    def _abandon(self) -> None:
        """Stops before anything was received (a device that would not open): the
        threads end, the sinks close, no message is made."""
        self._state = "stopped"
        for r in self.p.readers:
            r.stop()
        for r in self.p.readers:
            r.join(timeout=5.0)
        self._work.put(None)
        self._worker.join()
        self.p.sinks.close()

    def _shutdown(self) -> None:
        self._state = "stopping"
        self.p.notifier.stopping()
        for r in self.p.readers:
            r.stop()
        for r in self.p.readers:
            r.join(timeout=5.0)
        # What the readers had already handed over is processed, then the open segment.
        while True:
            try:
                self._handle(self.p.inbox.get_nowait())
            except queue.Empty:
                break
        self._queue(self.driver.close(), block=True)
        self._work.put(None)
        self._worker.join()
        self.p.sinks.flush()
        self.p.sinks.close()
        self._state = "stopped"
        self._write_stats()
        self.log(f"parkagent: stopped; {self.status_line()}")
        faults = self.fault_summary()
        self.log(f"parkagent: faults: {faults or 'none'}")

    # -- the worker ---------------------------------------------------------------------

    def _work_loop(self) -> None:
        while True:
            seg = self._work.get()
            if seg is None:
                return
            projection = self.p.front.projection
            if projection is None:
                self.counts["segments_without_fix"] += 1
                continue
            try:
                msg = self.p.processor.process(seg, projection)
            except InputError as e:
                # The seq could not be recorded (state directory unwritable): a message
                # without a durable seq could repeat one, so none is sent; stop the agent.
                self.counts["segment_errors"] += 1
                self.fatal = str(e)
                self._stop.set()
                continue
            except Exception as e:  # noqa: BLE001 - one bad segment must not stop the car's agent
                self.counts["segment_errors"] += 1
                self.log(f"parkagent: segment {seg.index} failed: {type(e).__name__}: {e}")
                continue
            if self.p.sign is not None:
                msg = self.p.sign(msg)
            try:
                self.p.sinks.write(msg)
            except Exception as e:  # noqa: BLE001 - sinks count OSErrors; anything else is a bug
                self.fatal = f"writing message seq {msg.get('seq')}: {type(e).__name__}: {e}"
                self._stop.set()
                continue
            self.counts["messages"] += 1
            self.last_seq = msg.get("seq")
            self.log(
                f"parkagent: message seq {msg['seq']}: {len(msg['stalls'])} stalls, "
                f"{msg['segment']['points']} points"
            )

    # -- reporting ----------------------------------------------------------------------

    def fault_summary(self) -> str:
        """Error frames, link events, reconnects and drops, one line ('' if none)."""
        parts = []
        for r in self.p.readers:
            snap = r.snapshot()
            c = snap["counts"]
            items = {k: v for k, v in c.items() if v and (k in _FAULTS or k.startswith("error_"))}
            items.update(snap.get("interface_losses", {}))
            if items:
                parts.append(
                    f"{r.name}: " + ", ".join(f"{k} {v}" for k, v in sorted(items.items()))
                )
        own = {
            k: v
            for k, v in self.counts.items()
            if v and k not in ("messages", "segments", "gps_back")
        }
        if own:
            parts.append(", ".join(f"{k} {v}" for k, v in sorted(own.items())))
        return "; ".join(parts)

    def status_line(self) -> str:
        f = self.p.front.stats
        parts = []
        for r in self.p.readers:
            snap = r.snapshot()
            if snap["kind"] == "can":
                lost = snap["counts"].get("socket_drops", 0) + snap["counts"].get(
                    "frames_dropped_queue_full", 0
                )
                parts.append(f"{snap['channel']} {snap['link']}: {f.frames} frames, {lost} lost")
            else:
                state = "connected" if snap["connected"] else "disconnected"
                parts.append(f"gps {state}")
        age = self.driver.fix_age_s  # stalls discounted
        if age is None:
            parts.append("no fix yet")
        else:
            lost = "LOST" if self.driver.gps_lost else "ok"
            parts.append(f"{f.fixes} fixes ({lost}, {age:.1f} s ago)")
        lag = self.radar_lag_s()
        flowing = (
            self._last_frames_mono is not None
            and time.monotonic() - self._last_frames_mono < RADAR_IDLE_S
        )
        if flowing and lag is not None and lag > 1.0:
            parts.append(f"front end {lag:.1f} s behind")
        seq = f", last seq {self.last_seq}" if self.last_seq is not None else ""
        parts.append(f"{f.projected} points, {self.counts['messages']} messages{seq}")
        faults = self.fault_summary()
        if faults:
            parts.append(f"faults: {faults}")
        return "; ".join(parts)

    def radar_lag_s(self) -> float | None:
        """How far behind the front end is: now minus the receive time of the newest frame
        it has handled (None before the first). Grows only while frames keep coming and
        the front end cannot keep up."""
        if not math.isfinite(self._newest_frame_t):
            return None
        return round(time.time() - self._newest_frame_t, 3)

    def stats(self) -> dict:
        f = self.p.front.stats
        offset = self.p.front.clock.offset_s
        return {
            "state": self._state,
            "pid": os.getpid(),
            "uptime_s": round(time.monotonic() - self._started_mono, 3),
            "frames": f.frames,
            "detections": f.detections,
            "points": f.projected,
            "fixes": f.fixes,
            "segments": self.counts["segments"],
            "messages": self.counts["messages"],
            "last_seq": self.last_seq,
            "gps_lost": self.counts["gps_lost"],
            "gps_back": self.counts["gps_back"],
            "clock_offset_s": None if not math.isfinite(offset) else offset,
            "counts": dict(self.counts),
            "readers": [r.snapshot() for r in self.p.readers],
            "sinks": self.p.sinks.stats() if hasattr(self.p.sinks, "stats") else {},
            "decoder_skips": self.p.front.decoder.skips.as_dict(),
            "skips": f.skips.as_dict(),
            "inbox": self.p.inbox.qsize(),
            "radar_lag_s": self.radar_lag_s(),
            "work": self._work.qsize(),
            "rss_kb": rss_kb(),
            "fatal": self.fatal,
            "status": self.status_line(),
        }

    def _write_stats(self) -> None:
        if self.stats_path is None:
            return
        tmp = self.stats_path.with_name(self.stats_path.name + ".tmp")
        try:
            tmp.write_text(json.dumps(self.stats(), default=str) + "\n")
            os.replace(tmp, self.stats_path)
        except OSError as e:
            self.counts["stats_write_failed"] += 1
            if self.counts["stats_write_failed"] == 1:
                self.log(f"parkagent: cannot write {self.stats_path}: {e.strerror}")
