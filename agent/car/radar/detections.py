"""Radar detections as columnar arrays: one row per object reported in a measurement cycle."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

# DynProp values of the Continental object list (docs/formats.md §1 (CAN protocol)).
DYNPROP_MOVING = 0
DYNPROP_STATIONARY = 1
DYNPROP_ONCOMING = 2
DYNPROP_STATIONARY_CANDIDATE = 3
DYNPROP_UNKNOWN = 4
DYNPROP_CROSSING_STATIONARY = 5
DYNPROP_CROSSING_MOVING = 6
DYNPROP_STOPPED = 7


@dataclass(frozen=True)
class Detections:
    t: np.ndarray  # float64, the cycle's time (host clock, s since the epoch)
    sensor: np.ndarray  # int16, sensor id s (0..7 for the Conti profile)
    obj_id: np.ndarray  # int16, the object's id in the list (-1 if the profile has none)
    dist_long_m: np.ndarray  # float64, along the sensor's boresight
    dist_lat_m: np.ndarray  # float64, to the left of the boresight (ISO 8855)
    # The velocity relative to the sensor, as far as the radar measures it (nan: a part it
    # does not measure; agent.car.radar.motion turns what there is into a ground speed).
    vrel_long_mps: np.ndarray  # float64, along the boresight
    vrel_lat_mps: np.ndarray  # float64, to the left of the boresight
    dyn_prop: np.ndarray  # int8, DYNPROP_*; DYNPROP_UNKNOWN where the profile has none
    rcs_dbsm: np.ndarray  # float64, nan where unknown
    prob_exist: np.ndarray  # float64 in [0, 1], nan where no quality frame was seen
    range_rate_mps: np.ndarray | None = None  # float64, along the line of sight (+: receding)
    tangential_mps: np.ndarray | None = None  # float64, across it (+: counter-clockwise)

    def __post_init__(self) -> None:
        for name in ("range_rate_mps", "tangential_mps"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.full(self.t.shape[0], np.nan))

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @staticmethod
    def empty() -> Detections:
        return Detections(
            t=np.empty(0, np.float64),
            sensor=np.empty(0, np.int16),
            obj_id=np.empty(0, np.int16),
            dist_long_m=np.empty(0),
            dist_lat_m=np.empty(0),
            vrel_long_mps=np.empty(0),
            vrel_lat_mps=np.empty(0),
            dyn_prop=np.empty(0, np.int8),
            rcs_dbsm=np.empty(0),
            prob_exist=np.empty(0),
        )

    @staticmethod
    def concat(parts: list[Detections]) -> Detections:
        parts = [p for p in parts if len(p)]
        if not parts:
            return Detections.empty()
        if len(parts) == 1:
            return parts[0]
        return Detections(
            **{
                f.name: np.concatenate([getattr(p, f.name) for p in parts])
                for f in fields(Detections)
            }
        )

    def take(self, idx: np.ndarray | slice) -> Detections:
        return Detections(**{f.name: getattr(self, f.name)[idx] for f in fields(Detections)})
