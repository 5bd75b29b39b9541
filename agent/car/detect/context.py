"""What the detector's stages hand each other (``SegmentContext``), and what comes out of it
(``SegmentResult``). Positions are UTM metres; once registered (agent.car.detect.stages.
register), points and poses are in the map's frame."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from agent.car.detect.filters import FilterResult
from agent.car.detect.params import DetectParams, SegmentPriors
from agent.car.detect.pathframe import PathFrame
from agent.car.detect.stallframe import StallGeometry
from agent.car.points import Poses, ProjectedPoints
from agent.model.stallmap import StallMapUtm
from agent.model.vehicle import VehicleConfig

SIDES = (1, -1)  # +1 left of the path, -1 right
SIDE_NAME = {1: "left", -1: "right"}


@dataclass(frozen=True)
class StallJudgement:
    id: str
    occupied: bool
    p_occupied: float


@dataclass(frozen=True)
class Gap:
    start_xy: tuple[float, float]  # UTM m
    end_xy: tuple[float, float]
    length_m: float
    free_spaces: int
    side: str  # "left" | "right"


@dataclass(frozen=True)
class Cluster:
    center_xy: tuple[float, float]  # UTM m
    points: int
    side: str


@dataclass
class SegmentResult:
    stalls: list[StallJudgement] = field(default_factory=list)
    gaps: list[Gap] = field(default_factory=list)
    clusters: list[Cluster] = field(default_factory=list)
    diagnostics: dict = field(default_factory=dict)


# mean_shift(xy, bandwidth, seeds) -> (labels, centres): agent.car.detect.meanshift.mean_shift's
# signature (seeds None: one at every point), injectable so that a baseline can run another
# implementation.
MeanShift = Callable[[np.ndarray, float, np.ndarray | None], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class SideRow:
    """What one side's row is expected to give: its kind, where its faces begin (|l| m),
    the length of a car's face along it, and the points one car gives in this pass."""

    kind: str
    face_m: float
    face_len_m: float
    points_per_car: float
    stray_points: int = 0  # dropped as not persistent


@dataclass(frozen=True)
class Registration:
    """The map onto the points: the along-path shift as it wandered (knots s -> shift),
    the lateral shift, the pitch aliases left open (offset m, weight), and the rows'
    first lateral move (knots s -> shift, none when not made)."""

    knots_s: np.ndarray
    knots_along_m: np.ndarray
    left_m: float
    aliases: list[tuple[float, float]]
    pre_s: np.ndarray
    pre_left_m: np.ndarray


@dataclass
class SegmentContext:
    """The segment as it goes through the stages (in agent.car.detect.stages' order): each
    stage reads what the earlier ones left and adds its own."""

    segment_points: ProjectedPoints
    segment_poses: Poses
    vehicle: VehicleConfig
    stall_map: StallMapUtm | None
    params: DetectParams
    priors: SegmentPriors
    mean_shift: MeanShift
    diag: dict = field(default_factory=dict)
    # thin, place
    pts: ProjectedPoints | None = None
    poses: Poses | None = None
    # frame: the path frame and every point in it
    frame: PathFrame | None = None
    s_pt: np.ndarray | None = None
    l_pt: np.ndarray | None = None
    side_pt: np.ndarray | None = None
    xy: np.ndarray | None = None
    near_map: StallMapUtm | None = None
    geo: StallGeometry | None = None
    side_kind: dict[int, str] = field(default_factory=dict)
    # filters
    by_point: FilterResult | None = None
    keep: np.ndarray | None = None
    # the sensors that reported anything in this segment: only they saw anything
    active_vehicle: VehicleConfig | None = None
    # persistence, cluster
    rows: dict[int, SideRow] = field(default_factory=dict)
    lasting: np.ndarray | None = None
    noise_sd_m: float = 0.0
    members: dict[int, list[np.ndarray]] = field(default_factory=dict)
    clustered: np.ndarray | None = None
    # register (points and poses moved into the map's frame)
    reg: Registration | None = None
    poses_map: Poses | None = None
    # margins: gap rows (side, s0, s1, start xy, end xy, length) and the gaps per side
    clusters: list[Cluster] = field(default_factory=list)
    gap_rows: list[tuple] = field(default_factory=list)
    gap_s: dict[int, list[tuple[float, float]]] = field(default_factory=dict)
    # observe, judge
    judged: np.ndarray | None = None  # indices into near_map
    slanted: np.ndarray | None = None
    stalls_out: list[StallJudgement] = field(default_factory=list)
    gaps_out: list[Gap] = field(default_factory=list)
