"""Detections placed in the world: what the segmenter buffers and the detector clusters."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class ProjectedPoints:
    t: np.ndarray  # float64, detection time on the GPS clock (s since the epoch, UTC)
    x_m: np.ndarray  # float64, UTM easting
    y_m: np.ndarray  # float64, UTM northing
    fwd_m: np.ndarray  # float64, vehicle frame: forward of the reference point
    left_m: np.ndarray  # float64, vehicle frame: to the left (negative: right side)
    sensor: np.ndarray  # int16
    dyn_prop: np.ndarray  # int8 (agent.car.radar.detections.DYNPROP_*)
    ground_speed_mps: np.ndarray  # float64, |v_rel + v_ego| in the world; nan if unknown
    rcs_dbsm: np.ndarray  # float64, nan where unknown
    prob_exist: np.ndarray  # float64, nan where unknown

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @staticmethod
    def empty() -> ProjectedPoints:
        z = np.empty(0)
        return ProjectedPoints(z, z, z, z, z, np.empty(0, np.int16), np.empty(0, np.int8), z, z, z)

    @staticmethod
    def concat(parts: list[ProjectedPoints]) -> ProjectedPoints:
        parts = [p for p in parts if len(p)]
        if not parts:
            return ProjectedPoints.empty()
        if len(parts) == 1:
            return parts[0]
        return ProjectedPoints(
            **{
                f.name: np.concatenate([getattr(p, f.name) for p in parts])
                for f in fields(ProjectedPoints)
            }
        )

    def take(self, idx: np.ndarray | slice) -> ProjectedPoints:
        return ProjectedPoints(
            **{f.name: getattr(self, f.name)[idx] for f in fields(ProjectedPoints)}
        )


@dataclass(frozen=True)
class Poses:
    """The vehicle's reference point on the GPS clock, one row per fix."""

    t: np.ndarray  # float64, GPS clock (s since the epoch, UTC)
    x_m: np.ndarray  # float64, UTM easting of the reference point (antenna offset removed)
    y_m: np.ndarray  # float64, UTM northing
    heading_rad: np.ndarray  # float64, counter-clockwise from the UTM grid's east axis, unwrapped
    speed_mps: np.ndarray  # float64

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @staticmethod
    def empty() -> Poses:
        z = np.empty(0)
        return Poses(z, z, z, z, z)

    @staticmethod
    def concat(parts: list[Poses]) -> Poses:
        parts = [p for p in parts if len(p)]
        if not parts:
            return Poses.empty()
        if len(parts) == 1:
            return parts[0]
        return Poses(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(Poses)}
        )

    def take(self, idx: np.ndarray | slice) -> Poses:
        return Poses(**{f.name: getattr(self, f.name)[idx] for f in fields(Poses)})


@dataclass(frozen=True)
class Segment:
    """A closed stretch of driving: what one occupancy message speaks for."""

    index: int  # 0, 1, 2 ... within the run
    points: ProjectedPoints
    poses: Poses  # the poses over the segment's time span (at least two)
    close_reason: str  # "heading", "gps_outage", "max_length", "max_duration", "end"

    @property
    def t_start(self) -> float:
        return float(self.poses.t[0])

    @property
    def t_end(self) -> float:
        return float(self.poses.t[-1])
