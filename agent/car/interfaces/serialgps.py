"""The live GPS source: NMEA from a serial receiver through pyserial, on its own thread.

Each line is stamped with the host receive time in candump's prefix form, exactly as a
recorded gps.nmea carries it, so the same parser and clock sync serve the live path and
the replay. A receiver that disappears (USB unplugged: the read raises, or the device
node is gone) is closed and reopened with a back-off until it comes back.
"""

from __future__ import annotations

import queue
import time

from agent.car.interfaces.reconnecting import ReconnectingReader

MAX_LINE = 256  # NMEA allows 82 characters; a longer run without a newline is garbage


class SerialGpsReader(ReconnectingReader):
    # pyserial's SerialException is an OSError; a bad baud rate is a ValueError at open
    open_errors = (OSError, ValueError)

    def __init__(
        self, device: str, baud: int, out: queue.Queue, reopen_s: float = 1.0, batch_s: float = 0.05
    ):
        super().__init__(f"gps-{device}", reopen_s)
        self.device = device
        self.baud = baud
        self.out = out
        self.batch_s = batch_s

    def _open(self):
        import serial

        return serial.Serial(self.device, self.baud, timeout=self.batch_s)

    def _read(self, port) -> None:
        buf = b""
        stopping = False
        while True:
            if self._halt.is_set():
                # Stopping: what the tty already holds arrived before the stop; take it.
                if stopping or not port.in_waiting:
                    break
                stopping = True
            chunk = port.read(port.in_waiting or 1)
            now = time.time()
            lines: list[str] = []
            if chunk:
                buf += chunk
                *complete, buf = buf.split(b"\n")
                for raw in complete:
                    text = raw.strip(b"\r").decode("ascii", "replace").strip()
                    if text:
                        lines.append(f"({now:.6f}) {text}")
                if len(buf) > MAX_LINE:
                    self.counts["overlong_line"] += 1
                    buf = b""
            if lines:
                self._hand_over(lines)

    def _hand_over(self, lines: list[str]) -> None:
        # Never block the port: a consumer that stopped is counted, not waited for.
        try:
            self.out.put_nowait(("nmea", lines))
            self.counts["lines"] += len(lines)
        except queue.Full:
            self.counts["lines_dropped_queue_full"] += len(lines)

    def snapshot(self) -> dict:
        return {
            "kind": "serial",
            "device": self.device,
            "baud": self.baud,
            "connected": self.connected.is_set(),
            "counts": dict(self.counts),
            "last_error": self.last_error,
        }
