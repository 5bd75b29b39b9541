"""Every tunable of the detector, one dataclass per stage, each with the physics that sets
its default (how the defaults were reached: docs/results.md, "Tuning history"); and the
priors one segment's registration takes from the ones before it (agent.car.detect.memory)."""

from __future__ import annotations

from dataclasses import dataclass, field

from agent.car.detect.judgement import GapParams, JudgeParams

KINDS = ("perpendicular", "parallel", "angled")


def _by_kind(kind: str, perpendicular: float, parallel: float, angled: float) -> float:
    return {"parallel": parallel, "angled": angled}.get(kind, perpendicular)


@dataclass(frozen=True)
class ThinParams:
    # Each sensor's cycles kept one per this much travel: creeping or standing, the radars
    # repeat what they said from the same place. 0 keeps every cycle.
    min_cycle_travel_m: float = 0.1


@dataclass(frozen=True)
class TrackParams:
    # The fixes' offset from the Doppler-integrated track, averaged over this many
    # seconds, places the track; a pass is shorter, so it is one offset (0: raw fixes).
    window_s: float = 120.0
    # The heading that places each detection: the track's direction across this much
    # travel, at most heading_max_half_s either side (the course is noisy when creeping).
    heading_travel_m: float = 3.0
    heading_max_half_s: float = 5.0


@dataclass(frozen=True)
class FilterParams:
    # Above Doppler and ego-speed errors (~0.25 m/s), below a car creeping in the aisle.
    max_ground_speed_mps: float = 1.0
    # The radar's own confidence; below 50 % it is mostly ghosts and multipath.
    min_prob_exist: float = 0.5
    # Beyond this (a tight U-turn) the interpolated heading lags and points smear.
    max_yaw_rate_dps: float = 30.0
    # Below this the probe stands; its pose is held, so points stay placed: off.
    min_probe_speed_mps: float = 0.0
    # Nearer the path than this: the probe itself, its wheel arches, the kerb below.
    min_lateral_m: float = 1.2
    # Beyond the short-range radars' 10 m range nothing is trusted.
    max_lateral_m: float = 12.0
    # How deep a row reaches behind its nearest face: a perpendicular car is ~4.8 m long,
    # a parallel one ~1.9 m wide plus kerb and scatter.
    row_depth_perpendicular_m: float = 5.5
    row_depth_parallel_m: float = 3.0
    row_depth_angled_m: float = 5.0
    # With a map, a point farther than this from every stall is no parked car: the GPS
    # bias before registration (up to ~3 m across a row), the overhang, the radar's error.
    map_margin_m: float = 4.0

    def row_depth(self, kind: str) -> float:
        return _by_kind(
            kind,
            self.row_depth_perpendicular_m,
            self.row_depth_parallel_m,
            self.row_depth_angled_m,
        )


@dataclass(frozen=True)
class ClusterParams:
    # The seed paper's flat-kernel bandwidths: 2.0 m facing the narrow ends of
    # perpendicular cars, 4.5 m facing the long sides of parallel ones.
    bandwidth_perpendicular_m: float = 2.0
    bandwidth_parallel_m: float = 4.5
    bandwidth_angled_m: float = 2.5
    # The part of a stall's pitch that a car's face covers along the row.
    face_fraction: float = 0.7
    # Where a side's returns begin (its faces): this percentile of their distance.
    face_percentile: float = 10.0
    # A cluster of fewer points than this share of what one car gives in a pass
    # (clustering.expected_points_per_car) is clutter; and never fewer than the count.
    min_cluster_fraction: float = 0.09
    min_cluster_points: int = 4
    # A piece of a split cluster shorter than this along the row is not a car.
    min_cluster_extent_m: float = 0.5
    # A cluster whose own spread (noise taken out) is a face shorter than this is a spot:
    # a pole, a sign, a kerb's end; a car seen in part still shows half its face.
    min_object_face_m: float = 0.8
    # The radar's own position error, beside the GPS jitter, in a spot's spread.
    radar_position_sd_m: float = 0.15
    # Persistence: a return needs this share of what a car's return has around it within
    # the radius, and at least the count (a car seen now and then still has one).
    persistence_radius_m: float = 0.5
    persistence_fraction: float = 0.06
    persistence_min_neighbours: int = 1
    # A stretch with no return longer than this many of a car's return spacings (and
    # than min_void_m) is free kerb even inside a mean-shift cluster: it is split there.
    min_void_m: float = 0.5
    void_spacings: float = 8.0
    # Mean-shift's seeds: one at the mean of each square cell of the bandwidth over this,
    # not one at every point (0): seeds that close climb to the same mode (docs/results.md).
    seed_cell_fraction: float = 8.0

    def bandwidth(self, kind: str) -> float:
        return _by_kind(
            kind,
            self.bandwidth_perpendicular_m,
            self.bandwidth_parallel_m,
            self.bandwidth_angled_m,
        )


@dataclass(frozen=True)
class MarginParams:
    # nu-SVM: at most this share of two clusters' points inside the margin (strays), for
    # ~5 cm of gap overstated; nu's meaning does not change with the points' number (0:
    # C-SVC with svm_c).
    svm_nu: float = 0.02
    svm_c: float = 1.0
    # Per cluster, the points nearest its neighbour (the margin's) that the SVM sees: the
    # support vectors lie among them; a dense pass's 300 cost 1.7x the fit (docs/results.md).
    svm_max_points: int = 150
    # The SVC fitted through libsvm without scikit-learn's input validation (checked once
    # per process against the estimator's own fit, which takes over if they differ).
    svm_fast_fit: bool = True
    # A stall's pitch along the row where the map does not say.
    pitch_perpendicular_m: float = 2.6
    pitch_parallel_m: float = 6.5
    pitch_angled_m: float = 3.0

    def pitch(self, kind: str) -> float:
        return _by_kind(
            kind, self.pitch_perpendicular_m, self.pitch_parallel_m, self.pitch_angled_m
        )


@dataclass(frozen=True)
class RegistrationParams:
    # Search the shift that aligns the detections with the map.
    enabled: bool = True
    # Past three sigma of a consumer GPS's bias, so the next pitch alias is searched too.
    max_shift_m: float = 4.5
    # Across the row: rougher (cars park at varying depth), never below map_margin_m's.
    max_lateral_m: float = 4.0
    step_m: float = 0.05
    # First the rows moved across the path to the points' faces, per window (0: off), by
    # at most prealign_max_m, where a row would come within prealign_clearance_m of it.
    prealign_window_m: float = 40.0
    prealign_max_m: float = 5.0
    prealign_clearance_m: float = 0.5
    # The bias's prior spread: ~1 m rms per axis with SBAS, 1.5-3 m under trees and
    # beside buildings; narrower than the receivers met, a bias past half a pitch lands a
    # pitch off with confidence.
    prior_sigma_m: float = 1.5
    # Prior that a car's returns stand where the map has no stall: between a row's stalls
    # (a driveway, a hydrant zone) about a stall's; past a row's ends less likely.
    p_unmapped: float = 0.5
    p_row_end: float = 0.15
    # How far past a row's ends the compared stretch reaches: a row's end car displaced
    # by a bias of up to ~3 m still speaks for its alias.
    row_end_m: float = 3.0
    # ... and how far inside a row of long stalls it stops (their ends tell no alias).
    end_inside_m: float = 2.0
    # Of a perpendicular or angled row, a cluster's points deeper than this behind its
    # face are no car's face (an island's lamp post, a hedge): left out. With drop_spots,
    # clusters of a spot's spread too (off: a split also leaves short pieces of faces).
    max_depth_m: float = 1.5
    # Of a parallel row, deeper than a car is wide (its ends seen at a slant reach across
    # it) behind the row's faces: the kerb's frontage, a hedge, a wall 1-4 m behind it.
    max_depth_parallel_m: float = 2.2
    drop_spots: bool = False
    # A standing probe's repeats say no more than one cycle: a point weighs
    # min(1, probe speed / this).
    full_weight_speed_mps: float = 1.0
    # Registered per window of this much row, linked by a Gauss-Markov prior: between
    # passes with the bias's correlation time (consumer GPS: a minute), along one pass on
    # the rigid Doppler track with the track's (its integration drifts slowly).
    window_m: float = 16.0
    bias_tau_s: float = 60.0
    track_tau_s: float = 600.0
    # The counts along the row: bins, and each point spread over a Gaussian (radar noise
    # and the reference point's wander) so that the likelihood over shifts is smooth.
    bin_m: float = 0.05
    soft_m: float = 0.3
    # Prior share of occupied stalls (only its log enters: a weak term).
    p_occupied: float = 0.6
    # Point density over an empty stall, relative to an occupied one (spill, clutter).
    spill: float = 0.1
    # Effective independent points per stall: for placing the stalls within a pitch, and
    # (more tempered: only the rows' ends and irregularities speak) between aliases.
    n_eff_stall: float = 4.0
    n_eff_alias: float = 2.0
    # A bumper or flank sits about this far inside the stall's front line.
    inset_m: float = 0.3


@dataclass(frozen=True)
class ObserveParams:
    # Only stalls whose row meets the path at less than this are judged: in a turn the
    # sensors sweep a row at a slant and the pose's heading lags.
    max_row_angle_deg: float = 30.0
    # A stall's front this deep inside it is what a sensor must have seen.
    depth_m: float = 1.0
    # The stalls that could matter lie within this of the path (the radars' 10 m plus a
    # stall's depth).
    reach_m: float = 15.0


@dataclass(frozen=True)
class DetectParams:
    """The stages' parameters (agent.car.detect.stages, in their order)."""

    default_kind: str = "perpendicular"  # a row's kind where there is no map
    thin: ThinParams = field(default_factory=ThinParams)
    track: TrackParams = field(default_factory=TrackParams)
    filters: FilterParams = field(default_factory=FilterParams)
    clustering: ClusterParams = field(default_factory=ClusterParams)
    margins: MarginParams = field(default_factory=MarginParams)
    registration: RegistrationParams = field(default_factory=RegistrationParams)
    observe: ObserveParams = field(default_factory=ObserveParams)
    gaps: GapParams = field(default_factory=GapParams)
    judge: JudgeParams = field(default_factory=JudgeParams)


@dataclass(frozen=True)
class RegistrationHypothesis:
    """One way the earlier segments may have been registered (which pitch alias), with its
    posterior weight: the bias it implies for this segment (the prior's mean and spread,
    east/north metres) and the stalls' occupancy it implies, as (stall id, P(occupied))."""

    weight: float
    prior_xy: tuple[float, float] | None = None
    prior_sigma_m: float | None = None
    stall_prior: tuple[tuple[str, float], ...] = ()
    # The time (s, GPS clock) at which prior_xy and prior_sigma_m held. Given, the prior
    # for each stretch of this pass is the bias process carried on from then to the time
    # the probe passed it; else they hold for this pass as they are.
    prior_t: float | None = None


@dataclass(frozen=True)
class SegmentPriors:
    """What the segments before this one know (agent.car.detect.memory): the bias (east,
    north m) and its spread, the stalls' occupancy seen, or several such hypotheses with
    their weights (which then take the place of the others)."""

    prior_xy: tuple[float, float] | None = None
    prior_xy_sigma_m: float | None = None
    stall_prior: tuple[tuple[str, float], ...] = ()
    hypotheses: tuple[RegistrationHypothesis, ...] = ()
