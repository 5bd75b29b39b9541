"""The probe car's own occupancy map: every message it emits, fused, written as GeoJSON.

issue 6: "the daemon keeps this map for its own passes". The statistics are
agent.model.belief's (the same BeliefMap the fusion service runs, with the calibration
file's measurement model and Markov decay); this sink only feeds it and writes the file.

Nothing here needs to be durable: the spool holds every message the car emitted, so at
start the map is rebuilt from it (``restore``), and the file is written atomically after
each message (a reader never sees half a map). A crash loses at most the file's latest
version, never a report.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from agent.model.belief import BeliefMap
from agent.model.calibration import Calibration
from agent.model.errors import SkipCounter
from agent.model.geojson import build_geojson, rows_from_beliefs, write_geojson
from agent.model.messages import validate_message


class OwnMapSink:
    def __init__(self, path: str | Path, calibration: Calibration, stall_map=None):
        self.path = Path(path)
        self.stall_map = stall_map
        kinds = stall_map.kind_by_id() if stall_map is not None else None
        self.model_for = calibration.model_lookup(kinds)
        self.beliefs = BeliefMap(self.model_for)
        self.messages = 0
        self.skips = SkipCounter()  # spool records that are not occupancy messages
        self._latest_t: float | None = None

    def restore(self, messages: Iterable[dict]) -> int:
        """Fuses earlier messages (the spool's, in seq order) without writing each time."""
        n = 0
        for msg in messages:
            self._fuse(msg)
            n += 1
        if n:
            self._write()
        return n

    def write(self, msg: dict) -> None:
        self._fuse(msg)
        self._write()

    def flush(self) -> None:
        pass  # every write() already replaced the file

    def close(self) -> None:
        pass

    def doc(self) -> dict:
        # "Now" is the newest report's time, not the host clock: a replayed or recorded
        # trip then shows what the car knew when it passed, not the prior it decays to.
        t = self._latest_t if self._latest_t is not None else 0.0
        rows = rows_from_beliefs(self.beliefs.beliefs)
        return build_geojson(rows, self.stall_map, self.model_for, t)

    def _fuse(self, msg: dict) -> None:
        why = validate_message(msg)
        if why is not None:
            # A spool record damaged in a way that still decodes: never fused, counted.
            where = f"seq {msg.get('seq')!r:.30} ({why})"
            self.skips.skip("own map: not an occupancy message", where)
            return
        if not msg["stalls"]:
            return  # no map, or nothing observed: nothing to fuse
        self.beliefs.fuse_message(msg)
        self.messages += 1
        t_end = float(msg["segment"]["t_end"])
        self._latest_t = t_end if self._latest_t is None else max(self._latest_t, t_end)

    def _write(self) -> None:
        write_geojson(self.path, self.doc())
