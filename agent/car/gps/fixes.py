"""GPS fixes as columnar arrays, one row per valid fix (RMC merged with its GGA)."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class Fixes:
    t_utc: np.ndarray  # float64, the fix's own time from the sentence (s since the epoch, UTC)
    t_host: np.ndarray  # float64, host receive time from the log prefix; nan when absent
    lat_deg: np.ndarray  # float64
    lon_deg: np.ndarray  # float64
    speed_mps: np.ndarray  # float64, speed over ground; nan when absent
    course_deg: np.ndarray  # float64, course over ground, clockwise from true north; nan
    heading_deg: np.ndarray  # float64, true heading (HDT/THS), clockwise from true north; nan
    quality: np.ndarray  # int8, GGA fix quality (0 when no GGA was seen for this fix)
    hdop: np.ndarray  # float64, nan when absent

    def __len__(self) -> int:
        return int(self.t_utc.shape[0])

    @staticmethod
    def empty() -> Fixes:
        z = np.empty(0)
        return Fixes(z, z, z, z, z, z, z, np.empty(0, np.int8), z)

    @staticmethod
    def concat(parts: list[Fixes]) -> Fixes:
        parts = [p for p in parts if len(p)]
        if not parts:
            return Fixes.empty()
        if len(parts) == 1:
            return parts[0]
        return Fixes(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Fixes)}
        )

    def take(self, idx: np.ndarray | slice) -> Fixes:
        return Fixes(**{f.name: getattr(self, f.name)[idx] for f in fields(Fixes)})
