"""Did the devices open at start? A reader thread retries a device it cannot open, forever
(right for a car whose USB receiver may come later, or a CAN link that is still being set
up at boot); a person who typed `parkagent record --channel can1` with no can1 wants to
hear so at once. ``first_open_failures`` waits until each reader has either opened its
device or failed to once, and says which failed; ``parkagent run`` and ``record`` stop
with exit status 2 on it unless ``--wait`` asks them to keep retrying."""

from __future__ import annotations

import threading
import time

from agent.model.errors import InputError

# Long enough for the first open on a loaded machine (python-can's import is inside it);
# a device that is there opens in milliseconds, one that is not fails as fast.
FIRST_OPEN_TIMEOUT_S = 60.0


def device_of(reader) -> str:
    """What a person calls the reader's device: can0, /dev/ttyUSB0, host:port."""
    for attr in ("channel", "device"):
        value = getattr(reader, attr, None)
        if value:
            return str(value)
    host, port = getattr(reader, "host", None), getattr(reader, "port", None)
    return f"{host}:{port}" if host else reader.name


def first_open_failures(
    readers, stop: threading.Event | None = None, timeout_s: float = FIRST_OPEN_TIMEOUT_S
) -> list[tuple[str, str]]:
    """(device, error) of each started reader whose first open failed; [] when all opened
    (or when ``stop`` was set meanwhile). A reader that neither opened nor failed within
    ``timeout_s`` counts as failed."""
    deadline = time.monotonic() + timeout_s
    pending = list(readers)
    failed: list[tuple[str, str]] = []
    while pending:
        if stop is not None and stop.is_set():
            return []
        for r in list(pending):
            if r.connected.is_set() or r.counts.get("opened", 0):
                pending.remove(r)
            elif r.counts.get("open_failed", 0):
                pending.remove(r)
                failed.append((device_of(r), r.last_error or "cannot open"))
        if pending and time.monotonic() > deadline:
            failed += [(device_of(r), f"did not open within {timeout_s:.0f} s") for r in pending]
            break
        if pending:
            time.sleep(0.02)
    return failed


def first_open_error(failed: list[tuple[str, str]]):
    """The InputError (exit status 2) for ``first_open_failures``' list, named by the first
    device that failed."""
    first, *rest = failed
    text = f"cannot open: {first[1]}" + "".join(f"; {d}: cannot open: {e}" for d, e in rest)
    return InputError(first[0], text + " (--wait keeps retrying until it opens)")
