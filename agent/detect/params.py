"""Every tunable of the detector in one place, with the physics that sets its default."""

from __future__ import annotations

from dataclasses import dataclass, field

from agent.detect.judgement import JudgeParams

KINDS = ("perpendicular", "parallel", "angled")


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
    # the probe passed it (the mean decaying towards zero, the spread growing towards the
    # bias's own); else prior_xy and prior_sigma_m hold for this pass as they are.
    prior_t: float | None = None


@dataclass(frozen=True)
class DetectParams:
    # -- thinning (agent.detect.thinning) ------------------------------------------------
    # Each sensor's cycles are kept one per this much travel: creeping or standing, the
    # radars repeat what they said from the same place. 0 keeps every cycle.
    min_cycle_travel_m: float = 0.1
    # -- the track (agent.geo.track_smoothing) -------------------------------------------
    # The fixes' offset from the integrated velocity, averaged over this many seconds,
    # places the track: the fix-to-fix noise and the bias's faster drift are taken out of
    # where the detections lie. 0 places them from the raw fixes.
    track_window_s: float = 120.0
    # The heading that places each detection: the track's direction across this much
    # travel (at most heading_max_half_s either side); see track_smoothing.
    heading_travel_m: float = 3.0
    heading_max_half_s: float = 5.0
    # -- filters (agent.detect.filters) --------------------------------------------------
    # A parked car has no ground speed. The radar's DynProp can call it "moving" (or a
    # passing car "stationary") when the ego-motion compensation is off, so both the flag
    # and the measured ground speed are used. 1 m/s is well above the Doppler and ego-speed
    # errors (~0.25 m/s resolution of VrelLong, ~0.1 m/s speed error) and well below a car
    # creeping along the aisle (2-8 m/s).
    max_ground_speed_mps: float = 1.0
    # ProbOfExist: the radar's own confidence; below 50 % it is mostly ghosts and multipath.
    min_prob_exist: float = 0.5
    # While the probe turns hard, the interpolated heading lags and a 10 m range turns a
    # degree of heading error into 17 cm; beyond ~30 deg/s (a tight U-turn) points smear.
    max_yaw_rate_dps: float = 30.0
    # Below this the probe is standing; its pose is held (agent.geo.pose) so points are
    # still placed correctly: off by default.
    min_probe_speed_mps: float = 0.0
    # Points nearer to the probe's path than this are the probe itself, its own wheel
    # arches, or kerbstones under the sensor: not parked cars. (The reference point is the
    # car's centre, its side is ~0.9 m off.)
    min_lateral_m: float = 1.2
    # Beyond the short-range radars' 10 m range nothing is trusted.
    max_lateral_m: float = 12.0
    # How deep a row of parked cars reaches beyond its nearest face, by kind: a
    # perpendicular car is ~4.8 m long, a parallel one ~1.9 m wide plus kerb and scatter.
    row_depth_perpendicular_m: float = 5.5
    row_depth_parallel_m: float = 3.0
    row_depth_angled_m: float = 5.0
    # With a map: a point farther than this from every stall is not a parked car. It covers
    # the GPS bias (this filter comes before the registration takes it out: a consumer
    # receiver's bias wanders by ~1 m rms per axis, and across a row it reaches 3 m now and
    # then - the simulator's own receiver does on some passes), the bumper overhang into
    # the aisle (~0.5 m) and the radar's position error (~0.3 m). At 3 m the row's points
    # were thrown away on such passes before anything could find the bias.
    map_margin_m: float = 4.0

    # -- clustering (agent.detect.clustering) --------------------------------------------
    # Flat-kernel bandwidths from the seed paper's tuning: 2.0 m facing the narrow ends of
    # perpendicular cars (off-street), 4.5 m facing the long sides of parallel cars.
    bandwidth_perpendicular_m: float = 2.0
    bandwidth_parallel_m: float = 4.5
    bandwidth_angled_m: float = 2.5
    default_kind: str = "perpendicular"  # the kind of a row when there is no map
    # A cluster of fewer points than this fraction of what one parked car yields in a pass
    # (see clustering.expected_points_per_car) is clutter: a pole, a sign, a ghost.
    # (This fraction and persistence_fraction, void_spacings and support_points_fraction
    # were tuned while that count took the speed from the fixes, 1.6 times too fast at
    # 4 m/s through their noise: 0.15, 0.1, 5 and 0.25 then, divided or multiplied by 1.6
    # when it took the Doppler speed, so that a car at the defaults is judged as before.)
    min_cluster_fraction: float = 0.09
    min_cluster_points: int = 4  # and never fewer than this
    # A pole or a sign is one point in space; a parked car's returns spread along its face
    # (>= 1.5 m). A piece of a cluster (see split_at_voids) shorter than this along the row
    # is not a car.
    min_cluster_extent_m: float = 0.5
    # ... and a whole mean-shift cluster whose own spread along the row (the measurement
    # noise taken out, see clustering.cluster_side) is that of a face shorter than this is
    # a spot - a pole, a sign, a kerb's end - not a car; a car seen in part still shows
    # half its face.
    min_object_face_m: float = 0.8
    # The radar's own position error that adds to the GPS jitter in a spot's spread.
    radar_position_sd_m: float = 0.15
    # Persistence: a parked car is reported cycle after cycle at nearly the same place, so
    # each of its points has many others within persistence_radius_m; a ghost or a stray
    # return has none. A point with fewer neighbours than persistence_fraction of what a
    # car's point has, or than persistence_min_neighbours, is dropped before clustering
    # (see clustering). The floor is one: a radar that sees a car only now and
    # then (two side radars alone, a fast pass) gives a car's flank a return every half
    # metre or so, and "two others within 0.5 m" dropped a quarter of them, which left
    # voids inside the cars that the split then read as free kerb (robustness sweep,
    # side2 street: Type I 71 % -> 27 %). A return with no other near it is still dropped.
    persistence_radius_m: float = 0.5
    persistence_fraction: float = 0.06
    persistence_min_neighbours: int = 1
    # A stretch along the row with no return at all, longer than void_spacings times the
    # mean spacing of a car's returns (and than min_void_m), is free space even inside a
    # mean-shift cluster: the cluster is split there (see clustering.split_at_voids).
    min_void_m: float = 0.5
    void_spacings: float = 8.0

    # -- margins (agent.detect.margins) ---------------------------------------------------
    # The soft margin in its nu form: at most this fraction of the two clusters' points may
    # lie inside the margin (stray returns, a clutter point labelled into a cluster), at
    # the cost of overstating the gap by the spread of that fraction of a face's points
    # (~5 cm). C's meaning changes with the number of points; nu's does not. svm_nu = 0
    # uses C-SVC with svm_c instead.
    svm_nu: float = 0.02
    svm_c: float = 1.0
    svm_max_points: int = 300  # per cluster, those nearest its neighbour (the margin's)
    # Stall pitch along the row when the map does not say: a perpendicular stall's width,
    # a parallel stall's length, an angled stall's width over the sine of its angle.
    pitch_perpendicular_m: float = 2.6
    pitch_parallel_m: float = 6.5
    pitch_angled_m: float = 3.0

    # -- matching (agent.detect.matching) -------------------------------------------------
    register: bool = True  # search the shift that aligns detections with the map
    # The search reaches past three standard deviations of a consumer GPS's bias (~1-1.5 m
    # per axis), so that the pitch alias next to the true shift is in the search too.
    register_max_shift_m: float = 4.5
    # The lateral bias is as large as the along-row one; its estimate is rougher (cars
    # park at varying depth), so it is clipped a little tighter - but not below what
    # map_margin_m lets through (a 3 m clip left passes with a 3-4 m bias across the row
    # registered short by a metre).
    register_max_lateral_m: float = 4.0
    register_step_m: float = 0.05
    # Before all that, the rows are moved across the path to the points' faces per window of
    # this many metres of path, by up to prealign_max_m (matching.coarse_lateral_profile;
    # 0: off): a receiver's bias can wander metres across a row within a pass.
    prealign_window_m: float = 40.0
    prealign_max_m: float = 5.0
    # ... applied only where the shift brings a row's front within this of the path
    prealign_clearance_m: float = 0.5
    # Prior on the bias: a consumer GPS with SBAS has ~1 m rms per axis, and 1.5-3 m under
    # trees and beside buildings; the prior must not be narrower than the receivers it
    # meets, or a bias past half a pitch is judged a pitch off with confidence. (The
    # simulator's receivers draw 0.5-1.5 m; over 136 lots and pilots of other seeds and
    # the robustness sweep, 16 had a segment judged a stall off with 1.0, 13 with 1.5.)
    register_prior_sigma_m: float = 1.5
    # The bias (east, north, metres) known before this segment, e.g. from the previous
    # segment's registration (agent.detect.memory): the prior's mean, and its standard
    # deviation (None: register_prior_sigma_m).
    register_prior_xy: tuple[float, float] | None = None
    register_prior_xy_sigma_m: float | None = None
    # The stalls' occupancy seen on earlier passes, as (stall id, P(occupied) now) - what
    # agent.detect.memory carries: cars do not move between two passes minutes apart, and
    # the pattern of full and empty stalls pins down which pitch alias this pass is on.
    register_stall_prior: tuple[tuple[str, float], ...] = ()
    # Or several such priors, one per way the earlier segments may have been registered,
    # with their weights (agent.detect.memory): an earlier pass unsure of its pitch alias
    # leaves each of its aliases as a hypothesis, and this pass's evidence sums over them.
    # When given, they take the place of the three above.
    register_hypotheses: tuple[RegistrationHypothesis, ...] = ()
    # The prior that something with a car's returns stands where the map has no stall.
    # Between a row's stalls (a driveway, a hydrant zone, an island): about as likely as a
    # car in a stall (0.6) - a car parked on a private driveway behind the sidewalk, a
    # hedge, a car now and then where it should not stand; a smaller value would let
    # whatever stands in a driveway decide the registration.
    register_p_unmapped: float = 0.5
    # Past a row's first and last stalls: less likely (cars are seldom left on the island
    # at a row's end), though an island holds lamp posts, kerb ends and hedges, and not all
    # of them are told from a car's face (see register_max_depth_m). It is what lets a
    # row's ends - where the tiling of equal stalls stops - tell the pitch aliases apart:
    # under the wrong one the row's end car stands a pitch past the row, and an empty
    # stall at the other end holds nothing. With the island's deep returns left out, what
    # is left there face-deep is seldom anything but a car a pitch off: at 0.3 the ends
    # weighed log(0.6 / 0.3) against the bias prior and lost where the bias passed half
    # a pitch (13 of 136 lots and pilots had a segment a stall off; at 0.15, 9; at 0.1,
    # 8, but a fleet simulation's pass then went wrong with a confidence its fusion
    # believed).
    register_p_row_end: float = 0.15
    # How far past the row's first and last stalls (in the points' own s) the stretch of
    # points compared with the stalls reaches (negative: it stops inside the row), where
    # the sensors swept: far enough to hold the end car of a row displaced by a GPS bias
    # of up to ~3 m, so that the row's ends speak for the alias under either bias.
    register_row_end_m: float = 3.0
    # What the registration compares with the stalls is cars' faces. Of a row whose cars
    # face the aisle with nose or tail (perpendicular, angled), a cluster's points more than
    # register_max_depth_m deeper than its nearest face (or than the row's faces, for a
    # cluster standing back from them) are left out: a car's returns come from its bumper,
    # deeper ones only from the flank of an end car seen at a slant (a line at one s, that
    # says nothing the bumper does not), while a lamp post or a hedge on the island past a
    # row's end stands ~2.5 m behind the cars' fronts, and the mean-shift often joins it to
    # the end car. Taken for a car it would stand where the map has no stall and pull the
    # registration a pitch over. (Of a parallel row nothing is cut: see occupancy.) With
    # register_drop_spots, pieces of clusters whose own spread along the row is a spot's
    # are left out too - off by default: a split also leaves short pieces of real faces.
    register_drop_spots: bool = False
    register_max_depth_m: float = 1.5
    # A standing probe reports the same face cycle after cycle: its repeated returns carry
    # no more about where the cars are than one cycle's. A point counts in the
    # registration with weight min(1, probe speed / this).
    register_full_weight_speed_mps: float = 1.0
    # The bias wanders: registered per window of this many metres of row, linked by a
    # Gauss-Markov prior with this correlation time (consumer GPS: about a minute).
    register_window_m: float = 16.0
    register_bias_tau_s: float = 60.0
    # ... but along one pass, placed from the velocity-integrated track (track_window_s),
    # the placement error changes only as the track's integration drifts (a course a few
    # tenths of a degree off) and as its window slides: windows 5 s apart may differ by
    # ~0.2 m, not by the bias's metre a minute.
    register_track_tau_s: float = 600.0
    # A stall is judged only where the probe drove along its row: the method measures
    # gaps along the row, and while the probe turns (a U-turn, a corner) the sensors sweep
    # a row at a slant, the path frame folds, and the pose's heading lags. Stalls whose
    # row meets the path at more than this angle are not reported by the segment.
    max_row_angle_deg: float = 30.0
    # p_occupied = logistic(gap_weight * (gap_threshold - free fraction)
    #                       + support_weight * (support - 0.5))
    # The support counts a stall's returns in the middle of its extent along the row:
    # a car parked there covers it (a 1.8 m face centred in a 2.6 m stall, give or take
    # 0.3 m; a 4.5 m flank anywhere in a 6.5 m one), while a neighbour's returns spill a
    # few decimetres over the stall's edge (position noise, a registration a few
    # decimetres off).
    support_core_fraction: float = 0.5
    # full support: at least this fraction of the points one car gives (clustering)
    support_points_fraction: float = 0.15
    gap_threshold: float = 0.55
    gap_weight: float = 8.0
    support_weight: float = 3.0
    # Stalls whose aisle-facing front is this deep inside the stall is what a sensor must
    # have seen for the stall to count as observed.
    observe_depth_m: float = 1.0
    # -- judgement (agent.detect.judgement) -----------------------------------------------
    judge: JudgeParams = field(default_factory=JudgeParams)

    def bandwidth(self, kind: str) -> float:
        return {
            "perpendicular": self.bandwidth_perpendicular_m,
            "parallel": self.bandwidth_parallel_m,
            "angled": self.bandwidth_angled_m,
        }.get(kind, self.bandwidth_perpendicular_m)

    def pitch(self, kind: str) -> float:
        return {
            "perpendicular": self.pitch_perpendicular_m,
            "parallel": self.pitch_parallel_m,
            "angled": self.pitch_angled_m,
        }.get(kind, self.pitch_perpendicular_m)

    def row_depth(self, kind: str) -> float:
        return {
            "perpendicular": self.row_depth_perpendicular_m,
            "parallel": self.row_depth_parallel_m,
            "angled": self.row_depth_angled_m,
        }.get(kind, self.row_depth_perpendicular_m)
