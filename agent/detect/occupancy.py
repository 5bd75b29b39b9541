"""The detection of one segment: points and poses in, stall judgements, gaps and clusters
out. Pure: no files, no clocks, no threads.

The steps (each in its own module, with its physics there):

0. each sensor's cycles kept one per 0.1 m of travel: a creeping or standing probe repeats
   itself from the same place (agent.detect.thinning); and the track placed from the
   receiver's velocity held to its fixes, every detection moved with its pose, so that the
   fixes' noise and the bias's faster drift do not scatter and smear the cars' returns
   (agent.geo.track_smoothing);
a. filters: drop moving objects, ghosts, points off the rows (agent.detect.filters);
b. split by side of the path (the sign of l in the path frame, agent.detect.pathframe):
   "adjacent along the row" is per row, and the two sides are two rows;
c. flat-kernel mean-shift per side with the bandwidth of that side's parking kind, and
   clutter dropped: clusters too small, or spots - poles, signs - whose spread along the
   row is only the position noise (agent.detect.clustering);
f. (with a map) registration of the map to the clusters' points: the GPS bias along the
   row as it wandered, per pitch alias, and across it (agent.detect.matching); points
   and poses are moved into the map's frame;
d. linear soft-margin SVMs between clusters adjacent along the row give the free gaps,
   plus the free stretches before the first and after the last cluster up to where the
   sensors' view ended (agent.detect.margins, agent.detect.observed); with a map, cut to
   the rows' stalls;
e. which stalls the sensors observed while the probe drove along their row
   (agent.detect.observed; a turn's slanting sweep is not a pass along a row);
f. each observed stall judged from the gaps and the points in it, under each pitch
   alias the registration left open (agent.detect.matching).

Without a map, gaps and clusters are still reported and the stall list is empty. Positions
are UTM metres; with a map they are in the map's frame: the registration's shift (the GPS
bias, as it wandered during the pass) is taken out of every point and pose after
clustering (a shift that wanders slowly moves a cluster whole), so the map is the
absolute reference, not a biased GPS.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from agent.detect import (
    clustering,
    freespace,
    grouped,
    judgement,
    margins,
    matching,
    observed,
    thinning,
)
from agent.detect.filters import point_filters, row_filter
from agent.detect.params import DetectParams, RegistrationHypothesis
from agent.detect.pathframe import PathFrame
from agent.detect.stallframe import StallFrames, stall_frames
from agent.geo import track_smoothing
from agent.io.stallmap import StallMapUtm
from agent.points import Segment
from agent.vehicle import VehicleConfig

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


def _submap(stalls: StallMapUtm, idx: np.ndarray) -> StallMapUtm:
    return StallMapUtm(
        [stalls.ids[i] for i in idx],
        [stalls.kinds[i] for i in idx],
        [stalls.polygons_m[i] for i in idx],
        stalls.centers_m[idx],
        stalls.axis_long[idx],
        stalls.width_m[idx],
        stalls.length_m[idx],
    )


def _side_kinds(near_map: StallMapUtm | None, geo, params: DetectParams) -> dict[int, str]:
    out = {}
    for side in (1, -1):
        kinds = [] if geo is None else [near_map.kinds[i] for i in np.flatnonzero(geo.side == side)]
        out[side] = _majority(kinds, params.default_kind)
    return out


def _shift_stalls(stalls: StallMapUtm, frame: PathFrame, ks, kv) -> StallMapUtm:
    """The stalls moved across the path by the lateral shift at their place along it."""
    s_c, _ = frame.project(stalls.centers_m[:, 0], stalls.centers_m[:, 1])
    move = _shift_xy(frame, s_c, 0.0, np.interp(s_c, ks, kv))
    return StallMapUtm(
        list(stalls.ids),
        list(stalls.kinds),
        [p + m for p, m in zip(stalls.polygons_m, move, strict=True)],
        stalls.centers_m + move,
        stalls.axis_long,
        stalls.width_m,
        stalls.length_m,
    )


def _majority(kinds: list[str], default: str) -> str:
    if not kinds:
        return default
    vals, counts = np.unique(np.asarray(kinds), return_counts=True)
    return str(vals[int(np.argmax(counts))])


def detect_segment(
    segment: Segment,
    vehicle: VehicleConfig,
    stall_map: StallMapUtm | None,
    params: DetectParams | None = None,
) -> SegmentResult:
    params = params or DetectParams()
    pts = segment.points
    poses = segment.poses
    diag: dict = {"points": len(pts)}
    if len(poses) < 2:
        diag["skipped"] = "fewer than two poses"
        return SegmentResult(diagnostics=diag)
    # 0. the cycles a creeping or standing probe repeated from the same place (thinning)
    cycles = thinning.keep_by_travel(pts.t, pts.sensor, poses, params.min_cycle_travel_m)
    if not cycles.all():
        pts = pts.take(np.flatnonzero(cycles))
    diag["points_repeated"] = int((~cycles).sum())
    # 0'. the track from the integrated velocity held to the fixes, every detection moved
    # with the pose it was placed from (agent.geo.track_smoothing)
    if params.track_window_s > 0:
        sx, sy = track_smoothing.smoothed_positions(poses, params.track_window_s)
        sh = track_smoothing.smoothed_headings(
            poses, params.heading_travel_m, params.heading_max_half_s
        )
        # every detection placed again from its pose on the smoothed track
        px, py = np.interp(pts.t, poses.t, sx), np.interp(pts.t, poses.t, sy)
        ph = np.interp(pts.t, poses.t, sh)
        c, s_ = np.cos(ph), np.sin(ph)
        pts = dataclasses.replace(
            pts,
            x_m=px + c * pts.fwd_m - s_ * pts.left_m,
            y_m=py + s_ * pts.fwd_m + c * pts.left_m,
        )
        poses = dataclasses.replace(poses, x_m=sx, y_m=sy, heading_rad=sh)
    frame = PathFrame.from_poses(poses)
    diag["path_m"] = round(frame.length_m, 1)
    s_pt, l_pt = frame.project(pts.x_m, pts.y_m)
    side_pt = np.where(l_pt >= 0, 1, -1)
    xy = np.column_stack([pts.x_m, pts.y_m])

    # The stalls that could matter: within reach of the path.
    near_map = None
    geo = None
    if stall_map is not None and len(stall_map):
        reach = 15.0
        sc, lc = frame.project(stall_map.centers_m[:, 0], stall_map.centers_m[:, 1])
        idx = np.flatnonzero(
            (np.abs(lc) <= reach) & (sc >= -reach) & (sc <= frame.length_m + reach)
        )
        near_map = _submap(stall_map, idx)
        geo = matching.stall_geometry(near_map, frame)
        diag["stalls_near"] = int(idx.size)
    side_kind = _side_kinds(near_map, geo, params)
    # a. filters, first the tests of each point alone (the rows' filter follows the move)
    by_point = point_filters(pts, l_pt, poses, params)
    # The rows moved across the path to the points' faces first (see
    # matching.coarse_lateral_profile): a bias of metres across the row must not put the
    # map's row on the wrong side of the path before anything looks at the points.
    pre_s, pre_v = np.array([0.0]), np.array([0.0])  # the move made (none)
    if geo is not None and params.prealign_window_m > 0:
        pre = row_filter(by_point, pts, s_pt, l_pt, None, side_kind, params)
        found_s, found_v = matching.coarse_lateral_profile(
            s_pt[pre.keep], l_pt[pre.keep], geo, params.prealign_max_m, params.prealign_window_m
        )
        # Only where a row would come near the path or cross it: short of that the sides
        # are right, and the registration below takes the bias out finer than this does.
        fronts = [
            np.median(geo.front[geo.side == side]) for side in (1, -1) if (geo.side == side).any()
        ]
        near_path = min(fronts) - params.prealign_clearance_m if fronts else np.inf
        moved = bool(np.max(np.abs(found_v)) >= near_path)
        if moved:
            pre_s, pre_v = found_s, found_v
            near_map = _shift_stalls(near_map, frame, pre_s, pre_v)
            geo = matching.stall_geometry(near_map, frame)
            side_kind = _side_kinds(near_map, geo, params)
        diag["prealign_left_m"] = {
            "found": [round(float(found_v.min()), 2), round(float(found_v.max()), 2)],
            "applied": moved,
        }

    # a. (cont.) the rows' filter, against the map as moved
    filt = row_filter(by_point, pts, s_pt, l_pt, near_map, side_kind, params)
    keep = filt.keep
    diag["removed"] = filt.removed
    diag["points_kept"] = int(keep.sum())

    # Only sensors that reported anything in this segment can have observed anything: a
    # silent sensor (unplugged, blinded) must not make a row look empty.
    active = {int(i) for i in np.unique(pts.sensor)}
    veh = dataclasses.replace(vehicle, sensors=tuple(s for s in vehicle.sensors if s.id in active))

    # b. per side: what one car should yield, and the persistent points
    per_side = {}
    lasting = np.zeros(len(pts), dtype=bool)
    n_car: dict[int, float] = {}
    for side in (1, -1):
        sel = np.flatnonzero(keep & (side_pt == side))
        kind = side_kind[side]
        face = float(np.percentile(np.abs(l_pt[sel]), 10)) if sel.size else 3.0
        face_len = 0.7 * params.pitch(kind)
        expected = clustering.expected_points_per_car(
            pts, poses, veh, side, face_m=face_len, distance_m=face
        )
        n_car[side] = expected
        ok = clustering.persistent(xy[sel], expected, face_len, params)
        lasting[sel[ok]] = True
        per_side[side] = (kind, face, face_len, expected, int((~ok).sum()))

    # c. mean-shift per side, clusters split at voids, clutter dropped. In the GPS's frame:
    # the registration below moves a cluster as a whole (its shift is constant or wanders
    # slowly along the row), so the clusters do not depend on it - and the registration
    # can then rely on what the clustering found to be cars, not poles and signs.
    noise_sd = clustering.position_noise_sd(
        poses, frame.project(poses.x_m, poses.y_m)[1], params.radar_position_sd_m
    )
    diag["position_noise_sd_m"] = round(noise_sd, 3)
    members_of: dict[int, list[np.ndarray]] = {}
    clustered = np.zeros(len(pts), dtype=bool)
    sides_diag = {}
    for side in (1, -1):
        kind, face, face_len, expected, n_stray = per_side[side]
        sel = np.flatnonzero(lasting & (side_pt == side))
        bw = params.bandwidth(kind)
        min_pts = clustering.min_cluster_points(expected, params)
        void = clustering.void_length(expected, face_len, params)
        labels, centres, counts, dropped = clustering.cluster_side(
            xy[sel],
            bw,
            min_pts,
            s_pt[sel],
            params.min_cluster_extent_m,
            void,
            noise_sd,
            params.min_object_face_m,
        )
        clustered[sel[labels >= 0]] = True
        members_of[side] = [sel[m] for m in grouped.groups(labels, len(centres))]
        sides_diag[SIDE_NAME[side]] = {
            "kind": kind,
            "bandwidth_m": bw,
            "points": int(sel.size + n_stray),
            "stray_points": n_stray,
            "face_m": round(face, 2),
            "expected_points_per_car": round(float(expected), 1),
            "min_cluster_points": int(min_pts),
            "void_m": round(float(void), 2),
            "clusters": len(centres),
            "clusters_dropped": int(dropped),
        }

    # What the registration compares with the stalls: the cars' faces. Past a row's end
    # stand an island's lamp post and hedge, ~2.5 m behind the cars' fronts and often
    # joined to the end car by the mean-shift; taken for a car, it stands where the map has
    # no stall and pulls the map a pitch over, just where the row's end should tell the
    # pitch aliases apart. So the points deeper than a car's returns reach behind its face
    # are left out (DetectParams.register_max_depth_m), and with register_drop_spots the
    # pieces of clusters whose own spread along the row (the position noise taken out, as
    # the clustering judges a whole cluster) is a spot's.
    reg_pts = clustered.copy()
    for side in (1, -1):
        on_side = clustered & (side_pt == side)
        if not on_side.any():
            continue
        # the row's faces: where most of the side's clustered returns begin
        row_face = float(np.percentile(np.abs(l_pt[on_side]), 10))
        # A car facing the aisle with its nose or tail (perpendicular, angled) shows its
        # bumper, and deeper returns only from its flank at a slant. A parallel car shows
        # its flank, and its ends, the kerb, the tree lawn behind it are all within a few
        # metres: no depth tells them apart there, so nothing is cut.
        kind = per_side[side][0]
        depth = params.register_max_depth_m if kind != "parallel" else 0.0
        spread = grouped.percentiles(s_pt, members_of[side], [10, 90])
        nearest = grouped.percentiles(np.abs(l_pt), members_of[side], [10])[:, 0]
        for m, (p10, p90), near_m in zip(members_of[side], spread, nearest, strict=True):
            if m.size == 0:
                continue
            if params.register_drop_spots:
                sd = (p90 - p10) / 2.563
                own = np.sqrt(max(sd * sd - noise_sd * noise_sd, 0.0))
                if own * np.sqrt(12.0) < params.min_object_face_m:
                    reg_pts[m] = False
                    continue
            if depth > 0:
                # a cluster's own nearest face, or the row's where it stands back from it
                # (a lamp post alone on an island is no face of the row)
                near = min(float(near_m), row_face + 0.5)
                reg_pts[m[np.abs(l_pt[m]) > near + depth]] = False
    diag["registration_points_dropped"] = int((clustered & ~reg_pts).sum())

    # f (first half). Register the map to the detections: the along-path shift as it
    # wanders along the pass, and a lateral one. From here on, points and poses are moved into
    # the map's frame, so that clusters, gaps and the sensors' view all line up with it.
    d_along = np.zeros(len(pts))
    d_left = 0.0
    poses_c = poses
    aliases = [(0.0, 1.0)]
    if geo is not None and clustered.any():
        use = np.zeros(len(near_map), dtype=bool)
        for side in (1, -1):
            m = clustered & (side_pt == side)
            if m.any():
                lo, hi = s_pt[m].min() - 3.0, s_pt[m].max() + 3.0
                use |= (geo.side == side) & (geo.s1 >= lo) & (geo.s0 <= hi)
        # where the probe was when: the poses' own place on the path
        ps_pose = np.maximum.accumulate(frame.project(poses.x_m, poses.y_m)[0])
        # The lateral bias first, roughly: the points' nearest face against the rows'
        # fronts does not depend on the shift along the row, and a bias of a metre or two
        # to the side would put the sensors' view, as seen from the biased poses, beside
        # the rows (a parallel row's front can even come to lie under the biased path).
        d_left0 = matching.register_lateral(
            s_pt[clustered], l_pt[clustered], geo, use, 0.0, params.register_max_lateral_m
        )
        pm = _shift_xy(frame, ps_pose, 0.0, d_left0)
        poses_l = dataclasses.replace(poses, x_m=poses.x_m - pm[:, 0], y_m=poses.y_m - pm[:, 1])
        # Only stalls the sensors saw whole (as placed by the poses, the along-row bias
        # still in them): a stall at the edge of the view holds part of a car and would
        # pull the shift its way.
        use &= observed.observed_stalls(near_map, frame, poses_l, veh, params.observe_depth_m)[0]
        # A standing probe's repeated returns say no more than one cycle's (params).
        v_pt = np.interp(pts.t, poses.t, poses.speed_mps)
        w_pt = np.clip(v_pt / max(params.register_full_weight_speed_mps, 1e-6), 0.0, 1.0)
        # where the sensors swept each row (the poses still biased along it, as the points),
        # as deep inside it as a stall must be seen to count as observed: right at the
        # faces, close to the probe, the fields of view leave gaps between them
        cover = {}
        for side in (1, -1):
            depth_l = per_side[side][1] + params.observe_depth_m
            cv = observed.covered_interval(frame, side * depth_l, poses_l, veh)
            if cv is not None:
                cover[side] = cv
        kt, kv, rdiag = matching.register_along_path(
            s_pt[reg_pts],
            side_pt[reg_pts],
            geo,
            use,
            ps_pose,
            poses.t,
            params,
            pt_w=w_pt[reg_pts],
            hypotheses=_hypotheses(near_map, frame, params),
            cover=cover,
        )
        aliases = [(o, w) for o, w in rdiag.get("aliases", []) if w >= 0.01] or aliases
        d_along = np.interp(s_pt, kt, kv)
        d_left = matching.register_lateral(
            (s_pt - d_along)[clustered],
            l_pt[clustered],
            geo,
            use,
            0.0,
            params.register_max_lateral_m,
        )
        # the whole lateral shift: the rows' first move (where it was made) and this one
        rdiag["shift_left_m"] = round(d_left + float(np.median(pre_v)), 3)
        # the bias in world terms (east, north): its median over the pass, and at the
        # pass's last window (the best prior for the next segment, a few seconds later)
        for key, s_k, v_k in (
            ("bias_xy_m", float(np.median(kt)), float(np.median(kv))),
            ("bias_end_xy_m", float(kt[-1]), float(kv[-1])),
        ):
            t_k = frame.tangent_at(np.array([s_k]))[0]
            l_k = d_left + float(np.interp(s_k, pre_s, pre_v))  # the rows' first move too
            b_xy = v_k * t_k + l_k * np.array([-t_k[1], t_k[0]])
            rdiag[key] = [round(float(b_xy[0]), 3), round(float(b_xy[1]), 3)]
        # the path's direction there: an alias offset along the path, in world terms
        rdiag["tangent_end"] = [round(float(v), 5) for v in t_k]
        diag["registration"] = rdiag
        move = _shift_xy(frame, s_pt, d_along, d_left)
        xy = xy - move
        s_pt = s_pt - d_along
        l_pt = l_pt - d_left
        pm = _shift_xy(frame, ps_pose, np.interp(ps_pose, kt, kv), d_left)
        poses_c = dataclasses.replace(poses, x_m=poses.x_m - pm[:, 0], y_m=poses.y_m - pm[:, 1])

    # d. gaps between clusters adjacent along the row (in the map's frame now)
    clusters: list[Cluster] = []
    gap_rows: list[tuple[int, float, float, np.ndarray, np.ndarray, float]] = []
    gap_s: dict[int, list[tuple[float, float]]] = {1: [], -1: []}
    for side in (1, -1):
        name = SIDE_NAME[side]
        kind, face, face_len, expected, n_stray = per_side[side]
        members = members_of[side]
        if members:
            cs = np.array([float(np.mean(s_pt[m])) for m in members])
            members = [members[k] for k in np.argsort(cs)]
        for m in members:
            c = xy[m].mean(axis=0)
            clusters.append(Cluster((float(c[0]), float(c[1])), int(m.size), name))
        n_svm = 0
        mgs = []
        for a, b in zip(members[:-1], members[1:], strict=True):
            mid = 0.5 * (np.median(s_pt[a]) + np.median(s_pt[b]))
            u = frame.tangent_at(mid)[0]
            mgs.append(
                margins.svm_gap(xy[a], xy[b], u, params.svm_c, params.svm_max_points, params.svm_nu)
            )
        if mgs:  # the gaps' ends in the path frame, all in one query
            ends_xy = np.array([[mg.start_xy, mg.end_xy] for mg in mgs], float).reshape(-1, 2)
            s_ends = frame.project(ends_xy[:, 0], ends_xy[:, 1])[0].reshape(-1, 2)
        for mg, (sa, sb) in zip(mgs, s_ends if mgs else [], strict=True):
            gap_rows.append((side, float(sa), float(sb), mg.start_xy, mg.end_xy, mg.length_m))
            gap_s[side].append((float(sa), float(sb)))
            n_svm += mg.method == "svm"
        # ... and before the first and after the last, up to where the sensors' view ended:
        # as deep inside the row as a stall must be seen to count as observed. Right at the
        # faces of a row close to the path (a parallel row's flanks ~2 m off) the wedges of
        # the front, side and rear sensors leave holes between them; the longest unbroken
        # run there can be just where the probe stood still, and a free stretch before
        # the first car would then be lost.
        cov = observed.covered_interval(frame, side * (face + params.observe_depth_m), poses_c, veh)
        if cov is not None:
            lo, hi = cov
            if members:
                first = float(np.percentile(s_pt[members[0]], 2))
                last = float(np.percentile(s_pt[members[-1]], 98))
                ends = [(lo, first), (last, hi)]
            else:
                ends = [(lo, hi)]
            for sa, sb in ends:
                if sb - sa > 0.1:
                    p = frame.point(np.array([sa, sb]), side * face)
                    gap_rows.append((side, sa, sb, p[0], p[1], sb - sa))
                    gap_s[side].append((sa, sb))
        sides_diag[name]["svm_gaps"] = int(n_svm)
        sides_diag[name]["covered_s"] = (
            None if cov is None else [round(cov[0], 1), round(cov[1], 1)]
        )
    diag["sides"] = sides_diag

    # e, f. observed stalls, judged in the map's frame
    stalls_out: list[StallJudgement] = []
    slant = np.zeros(0, dtype=bool)
    if near_map is not None and len(near_map):
        seen, odiag = observed.observed_stalls(
            near_map, frame, poses_c, veh, depth_m=params.observe_depth_m
        )
        diag.update(odiag)
        # only where the probe drove along the row (see DetectParams.max_row_angle_deg)
        slant = matching.row_angle_deg(near_map, geo, frame) > params.max_row_angle_deg
        diag["stalls_slanted"] = int((seen & slant).sum())
        which = np.flatnonzero(seen & ~slant)
        cp = np.flatnonzero(clustered)
        # Judged under each pitch alias the registration left open, weighted by its
        # posterior: where the aliases agree (a run of equal stalls) the judgement is as
        # sure as ever, where they do not it is as unsure as the registration.
        p = np.zeros(which.size)
        wsum = 0.0
        per_alias = []
        rays = _Rays.of(pts, xy, poses, poses_c, veh, by_point.keep, noise_sd)
        sf = stall_frames(_submap(near_map, which), frame.project)
        for off, w in aliases:
            _, jd = matching.judge(geo, which, off, 0.0, gap_s, s_pt[cp], l_pt[cp], n_car, params)
            ev = rays.evidence(_moved_along(sf, frame, geo.center[which] + off, off))
            ray_z = judgement.ray_log_odds(ev, params.judge)
            pk = judgement.p_occupied(ray_z, jd["z"], params.judge)
            p += w * pk
            wsum += w
            per_alias.append((off, w, pk))
        p /= max(wsum, 1e-12)
        # what each alias would say, for the next segment's registration (agent.detect.memory)
        diag["judged_under_aliases"] = [
            {
                "offset_m": float(off),
                "weight": round(float(w / max(wsum, 1e-12)), 4),
                "p": {near_map.ids[k]: round(float(pk[j]), 3) for j, k in enumerate(which)},
            }
            for off, w, pk in per_alias
        ]
        for j, k in enumerate(which):
            stalls_out.append(StallJudgement(near_map.ids[k], bool(p[j] >= 0.5), float(p[j])))
        diag["stalls_observed"] = int(which.size)
        diag["stalls_occupied"] = int(sum(s.occupied for s in stalls_out))

    # With a map, a gap is free kerb in front of stalls: the parts of it beyond the mapped
    # rows (the approach to a row, the end zone of a lot, a driveway, a side of the street
    # with no parking) hold no parking space and are cut off, and so are rows the probe
    # only swept while turning. Without a map every gap is reported whole.
    rows_s = None
    if geo is not None:
        rows_s = {
            side: _union_s(geo.s0[ok], geo.s1[ok])
            for side in (1, -1)
            for ok in [(geo.side == side) & ~geo.hidden_mask() & ~slant]
        }
    gaps_out: list[Gap] = []
    l_rows = np.zeros(len(gap_rows))
    if rows_s is not None and gap_rows:  # each gap's offset from the path: one query
        ends_xy = np.array([[r[3], r[4]] for r in gap_rows], float).reshape(-1, 2)
        l_rows = frame.project(ends_xy[:, 0], ends_xy[:, 1])[1].reshape(-1, 2).mean(axis=1)
    for (side, sa, sb, pa, pb, length), l_row in zip(gap_rows, l_rows.tolist(), strict=True):
        pieces = [(sa, sb, pa, pb, length)]
        if rows_s is not None:
            pieces = []
            for a, b in rows_s[side]:
                lo, hi = max(sa, a), min(sb, b)
                if hi - lo < 0.1:
                    continue
                if lo == sa and hi == sb:
                    pieces.append((sa, sb, pa, pb, length))
                else:
                    ends = frame.point(np.array([lo, hi]), l_row)
                    pieces.append((lo, hi, ends[0], ends[1], hi - lo))
        # the pitch from the map's stalls near the gap where there is a map
        for a, b, qa, qb, length_m in pieces:
            pitch = params.pitch(side_kind[side])
            if geo is not None:
                st = np.flatnonzero(geo.side == side)
                if st.size:
                    mid = 0.5 * (a + b)
                    nearest = st[np.argsort(np.abs(geo.center[st] - mid))[:3]]
                    if np.min(np.abs(geo.center[nearest] - mid)) < 10.0:
                        pitch = float(np.median(geo.extent[nearest]))
            gaps_out.append(
                Gap(
                    (float(qa[0]), float(qa[1])),
                    (float(qb[0]), float(qb[1])),
                    float(length_m),
                    margins.free_spaces(length_m, pitch),
                    SIDE_NAME[side],
                )
            )
    diag["clusters"] = len(clusters)
    diag["gaps"] = len(gaps_out)
    if np.any(pre_v != 0.0) and (clusters or gaps_out):
        # Gaps and clusters were placed in the frame of the rows as first moved across the
        # path; the messages give them in the map's own (all of them in one projection).
        p = np.array(
            [c.center_xy for c in clusters] + [e for g in gaps_out for e in (g.start_xy, g.end_xy)],
            float,
        )
        s_p = frame.project(p[:, 0], p[:, 1])[0]
        p = p - _shift_xy(frame, s_p, 0.0, np.interp(s_p, pre_s, pre_v))
        q = [(float(x), float(y)) for x, y in p]
        n = len(clusters)
        clusters = [dataclasses.replace(c, center_xy=q[i]) for i, c in enumerate(clusters)]
        gaps_out = [
            dataclasses.replace(g, start_xy=q[n + 2 * i], end_xy=q[n + 2 * i + 1])
            for i, g in enumerate(gaps_out)
        ]
    return SegmentResult(stalls_out, gaps_out, clusters, diag)


@dataclass
class _Rays:
    """The segment's rays (sensor origin to return, in the map's frame) and its sensor
    cycles, for the free-space evidence of stalls placed under any alias."""

    origins: np.ndarray
    points: np.ndarray
    cycle_t: np.ndarray
    cycle_sensor: np.ndarray
    poses: object
    mounts: list
    noise_sd_m: float

    @staticmethod
    def of(
        pts, xy, poses, poses_c, vehicle: VehicleConfig, keep: np.ndarray, noise_sd_m: float
    ) -> _Rays:
        n = max((s.id for s in vehicle.sensors), default=0) + 1
        mx, my = np.zeros(n), np.zeros(n)
        for s in vehicle.sensors:
            mx[s.id], my[s.id] = s.x_m, s.y_m
        sid = np.clip(pts.sensor.astype(np.int64), 0, n - 1)
        heading = np.interp(pts.t, poses.t, poses.heading_rad)
        org = freespace.sensor_origins(
            xy[:, 0], xy[:, 1], pts.fwd_m, pts.left_m, mx[sid], my[sid], heading
        )
        cyc = np.unique(np.column_stack([pts.sensor.astype(float), pts.t]), axis=0)
        mounts = [
            (s.id, s.x_m, s.y_m, np.radians(s.yaw_deg), np.radians(s.fov_deg) / 2, s.range_m)
            for s in vehicle.sensors
        ]
        return _Rays(org[keep], xy[keep], cyc[:, 1], cyc[:, 0], poses_c, mounts, noise_sd_m)

    def evidence(self, sf: StallFrames):
        counts = freespace.ray_counts(sf, self.origins, self.points, noise_sd_m=self.noise_sd_m)
        pc = self.poses
        expo = freespace.face_exposure(
            sf, self.cycle_t, self.cycle_sensor, pc.t, pc.x_m, pc.y_m, pc.heading_rad, self.mounts
        )
        return freespace.StallEvidence(counts.hits, counts.passes, counts.spread_m, expo)


def _moved_along(sf: StallFrames, frame: PathFrame, s_at: np.ndarray, off: float) -> StallFrames:
    """The stalls' frames moved ``off`` metres along the path (a pitch alias)."""
    if off == 0.0:
        return sf
    d = off * frame.tangent_at(s_at)
    return dataclasses.replace(sf, front_a=sf.front_a + d, front_b=sf.front_b + d, mid=sf.mid + d)


def _union_s(s0: np.ndarray, s1: np.ndarray, join_m: float = 0.5) -> list[tuple[float, float]]:
    """The stretches [a, b] of the row that stalls cover (stalls less than ``join_m``
    apart - a painted line, a drawing's slack - are one stretch)."""
    out: list[list[float]] = []
    for a, b in sorted(zip(s0.tolist(), s1.tolist(), strict=True)):
        if out and a <= out[-1][1] + join_m:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def _hypotheses(
    stalls: StallMapUtm, frame: PathFrame, params: DetectParams
) -> list[matching.Hypothesis]:
    """The registration's priors from what earlier segments left (DetectParams)."""
    hs = params.register_hypotheses or (
        RegistrationHypothesis(
            1.0,
            params.register_prior_xy,
            params.register_prior_xy_sigma_m,
            params.register_stall_prior,
        ),
    )
    out = []
    for h in hs:
        prior = 0.0
        if h.prior_xy is not None:
            bxy = np.asarray(h.prior_xy, float)

            def prior(s, bxy=bxy):  # the known bias, along the path at s
                return frame.tangent_at(s) @ bxy

        p_prior = None
        if h.stall_prior:
            known = dict(h.stall_prior)
            p_prior = np.array([known.get(i, np.nan) for i in stalls.ids], float)
        out.append(
            matching.Hypothesis(
                float(np.log(max(h.weight, 1e-12))), prior, h.prior_sigma_m, p_prior, h.prior_t
            )
        )
    return out


def _shift_xy(frame: PathFrame, s, along, left) -> np.ndarray:
    """World displacements (n, 2) of shifts (along, left) in the path frame at s."""
    s = np.atleast_1d(np.asarray(s, float))
    t = frame.tangent_at(s)
    along = np.broadcast_to(np.asarray(along, float), s.shape)
    left = np.broadcast_to(np.asarray(left, float), s.shape)
    return along[:, None] * t + left[:, None] * np.column_stack([-t[:, 1], t[:, 0]])
