"""The detector's stages, in the order they run (``STAGES``), each a function of the
segment's context (agent.car.detect.context). The algorithms live in their own modules; a
stage says which run on what, and why there.

1. thin: each sensor's cycles kept one per so much travel (agent.car.detect.thinning);
2. place: the track from the Doppler velocity held to the fixes, every detection placed
   again from it (agent.car.geo.track_smoothing);
3. frame: the path frame, the stalls within reach of the path (agent.car.detect.pathframe,
   agent.car.detect.stallframe);
4. filter_points: what is not a parked car by itself (agent.car.detect.filters);
5. prealign: the rows moved across the path to the points' faces where a bias would put
   them near or across it (agent.car.detect.registration.coarse_lateral_profile);
6. filter_rows: what lies off the rows;
7. persistence: what one car should give per side, and the returns that persist
   (agent.car.detect.clustering);
8. cluster: flat-kernel mean-shift per side with that side's bandwidth, seeded one a
   cell, split at voids, clutter dropped (agent.car.detect.clustering,
   agent.car.detect.meanshift);
9. register: the map onto the clusters' faces, along the row as the bias wandered and
   across it; points and poses moved into the map's frame (agent.car.detect.registration);
10. margins: linear soft-margin SVMs between clusters adjacent along the row, and the
    free stretches before the first and after the last (agent.car.detect.margins,
    agent.car.detect.observed);
11. observe: the stalls the sensors saw while the probe drove along their row;
12. judge: each such stall from the rays' evidence and the gaps, under each pitch alias
    the registration left open (agent.car.detect.freespace, agent.car.detect.judgement);
13. report: the gaps cut to the rows, gaps and clusters back in the map's own frame.

The paper places the detections from the raw fixes and judges a stall from the clusters
and gaps alone; stages 1, 2, 5, 9 and the rays of 12 are what it leaves out.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from agent.car.detect import (
    clustering,
    freespace,
    grouped,
    judgement,
    margins,
    observed,
    registration,
    thinning,
)
from agent.car.detect.context import (
    SIDE_NAME,
    SIDES,
    Cluster,
    Gap,
    Registration,
    SegmentContext,
    SideRow,
    StallJudgement,
)
from agent.car.detect.filters import point_filters, row_filter
from agent.car.detect.params import RegistrationHypothesis, SegmentPriors
from agent.car.detect.pathframe import PathFrame
from agent.car.detect.stallframe import StallFrames, row_angle_deg, stall_frames, stall_geometry
from agent.car.geo import track_smoothing
from agent.car.points import Poses
from agent.model.stallmap import StallMapUtm
from agent.model.vehicle import VehicleConfig

# Where a side has no returns at all, its faces are taken this far from the path (an
# aisle's half width): only the expected count per car depends on it.
DEFAULT_FACE_M = 3.0
# The stalls compared with a side's clusters reach this far past the clusters' ends
# along the path: a car half in view at the end of the pass.
CLUSTER_REACH_M = 3.0
# A cluster standing back from its row's faces by more than this is not of the row (a
# lamp post alone on an island): its depth is measured from the row's faces.
ROW_FACE_SLACK_M = 0.5
# An alias the registration gives less weight than this is not judged under.
MIN_ALIAS_WEIGHT = 0.01
# A gap or a piece of one shorter than this (m) along the row is none.
MIN_GAP_M = 0.1
# Stalls less than this far apart along the row (a painted line, a drawing's slack) make
# one stretch of row.
ROW_JOIN_M = 0.5
# A gap's pitch comes from the map's stalls within this of its middle.
PITCH_NEAR_M = 10.0
# Added to the bound of the stalls a segment may keep: rounding must not lose one on it.
_BOX_SLACK_M = 1.0


def thin(ctx: SegmentContext) -> None:
    pts = ctx.segment_points
    cycles = thinning.keep_by_travel(
        pts.t, pts.sensor, ctx.segment_poses, ctx.params.thin.min_cycle_travel_m
    )
    ctx.pts = pts if cycles.all() else pts.take(np.flatnonzero(cycles))
    ctx.poses = ctx.segment_poses
    ctx.diag["points_repeated"] = int((~cycles).sum())


def place(ctx: SegmentContext) -> None:
    p = ctx.params.track
    if p.window_s <= 0:
        return
    poses, pts = ctx.poses, ctx.pts
    sx, sy = track_smoothing.smoothed_positions(poses, p.window_s)
    sh = track_smoothing.smoothed_headings(poses, p.heading_travel_m, p.heading_max_half_s)
    px, py = np.interp(pts.t, poses.t, sx), np.interp(pts.t, poses.t, sy)
    ph = np.interp(pts.t, poses.t, sh)
    c, s = np.cos(ph), np.sin(ph)
    ctx.pts = dataclasses.replace(
        pts, x_m=px + c * pts.fwd_m - s * pts.left_m, y_m=py + s * pts.fwd_m + c * pts.left_m
    )
    ctx.poses = dataclasses.replace(poses, x_m=sx, y_m=sy, heading_rad=sh)


def frame(ctx: SegmentContext) -> None:
    ctx.frame = PathFrame.from_poses(ctx.poses)
    ctx.diag["path_m"] = round(ctx.frame.length_m, 1)
    ctx.s_pt, ctx.l_pt = ctx.frame.project(ctx.pts.x_m, ctx.pts.y_m)
    ctx.side_pt = np.where(ctx.l_pt >= 0, 1, -1)
    ctx.xy = np.column_stack([ctx.pts.x_m, ctx.pts.y_m])
    m = ctx.stall_map
    if m is not None and len(m):
        idx = stalls_near_path(ctx.frame, m, ctx.params.observe.reach_m)
        ctx.near_map = submap(m, idx)
        ctx.geo = stall_geometry(ctx.near_map, ctx.frame)
        ctx.diag["stalls_near"] = int(idx.size)
    ctx.side_kind = _side_kinds(ctx)
    # Only sensors that reported anything in this segment can have observed anything: a
    # silent sensor (unplugged, blinded) must not make a row look empty.
    active = {int(i) for i in np.unique(ctx.pts.sensor)}
    ctx.active_vehicle = dataclasses.replace(
        ctx.vehicle, sensors=tuple(s for s in ctx.vehicle.sensors if s.id in active)
    )


def stalls_near_path(
    frame: PathFrame, stall_map: StallMapUtm, reach_m: float, prefilter: bool = True
) -> np.ndarray:
    """The stalls (ascending indices) whose centre projects within ``reach_m`` of the path,
    its ends extended by as much. ``prefilter``: only the stalls in a box around the path
    are projected. A stall kept has |l| <= reach and |s - s_i| <= length + reach from its
    nearest path sample i, so it lies within their hypot of the path: the box loses none
    (tests/test_pointgrid.py compares the two)."""
    if prefilter:
        bound = math.hypot(frame.length_m + reach_m, reach_m) + _BOX_SLACK_M
        lo, hi = frame.xy.min(axis=0) - bound, frame.xy.max(axis=0) + bound
        cand = stall_map.centers_in_box(lo, hi)
    else:
        cand = np.arange(len(stall_map))
    sc, lc = frame.project(stall_map.centers_m[cand, 0], stall_map.centers_m[cand, 1])
    keep = (np.abs(lc) <= reach_m) & (sc >= -reach_m) & (sc <= frame.length_m + reach_m)
    return cand[keep]


def filter_points(ctx: SegmentContext) -> None:
    ctx.by_point = point_filters(ctx.pts, ctx.l_pt, ctx.poses, ctx.params.filters)


def prealign(ctx: SegmentContext) -> None:
    """A bias of metres across the row must not put the map's row on the wrong side of
    the path before anything looks at the points by side."""
    rp = ctx.params.registration
    geo = ctx.geo
    ctx.reg = _no_registration()
    if geo is None or rp.prealign_window_m <= 0:
        return
    pre = row_filter(
        ctx.by_point, ctx.pts, ctx.s_pt, ctx.l_pt, None, ctx.side_kind, ctx.params.filters
    )
    found_s, found_v = registration.coarse_lateral_profile(
        ctx.s_pt[pre.keep], ctx.l_pt[pre.keep], geo, rp.prealign_max_m, rp.prealign_window_m
    )
    # Only where a row would come near the path or cross it: short of that the sides are
    # right, and the registration takes the bias out finer than this does.
    fronts = [np.median(geo.front[geo.side == side]) for side in SIDES if (geo.side == side).any()]
    near_path = min(fronts) - rp.prealign_clearance_m if fronts else np.inf
    moved = bool(np.max(np.abs(found_v)) >= near_path)
    if moved:
        ctx.reg = dataclasses.replace(ctx.reg, pre_s=found_s, pre_left_m=found_v)
        ctx.near_map = _shift_stalls(ctx.near_map, ctx.frame, found_s, found_v)
        ctx.geo = stall_geometry(ctx.near_map, ctx.frame)
        ctx.side_kind = _side_kinds(ctx)
    ctx.diag["prealign_left_m"] = {
        "found": [round(float(found_v.min()), 2), round(float(found_v.max()), 2)],
        "applied": moved,
    }


def filter_rows(ctx: SegmentContext) -> None:
    filt = row_filter(
        ctx.by_point, ctx.pts, ctx.s_pt, ctx.l_pt, ctx.near_map, ctx.side_kind, ctx.params.filters
    )
    ctx.keep = filt.keep
    ctx.diag["removed"] = filt.removed
    ctx.diag["points_kept"] = int(filt.keep.sum())


def persistence(ctx: SegmentContext) -> None:
    cp = ctx.params.clustering
    ctx.lasting = np.zeros(len(ctx.pts), dtype=bool)
    for side in SIDES:
        sel = np.flatnonzero(ctx.keep & (ctx.side_pt == side))
        kind = ctx.side_kind[side]
        face = (
            float(np.percentile(np.abs(ctx.l_pt[sel]), cp.face_percentile))
            if sel.size
            else DEFAULT_FACE_M
        )
        face_len = cp.face_fraction * ctx.params.margins.pitch(kind)
        expected = clustering.expected_points_per_car(
            ctx.pts, ctx.poses, ctx.active_vehicle, side, face_m=face_len, distance_m=face
        )
        ok = clustering.persistent(ctx.xy[sel], expected, face_len, cp)
        ctx.lasting[sel[ok]] = True
        ctx.rows[side] = SideRow(kind, face, face_len, expected, int((~ok).sum()))


def cluster(ctx: SegmentContext) -> None:
    """In the GPS's frame: the registration moves a cluster as a whole, so the clusters do
    not depend on it, and it can rely on what the clustering found to be cars."""
    cp = ctx.params.clustering
    ctx.noise_sd_m = clustering.position_noise_sd(
        ctx.poses, ctx.frame.project(ctx.poses.x_m, ctx.poses.y_m)[1], cp.radar_position_sd_m
    )
    ctx.diag["position_noise_sd_m"] = round(ctx.noise_sd_m, 3)
    ctx.clustered = np.zeros(len(ctx.pts), dtype=bool)
    sides = {}
    for side in SIDES:
        row = ctx.rows[side]
        sel = np.flatnonzero(ctx.lasting & (ctx.side_pt == side))
        bw = cp.bandwidth(row.kind)
        min_pts = clustering.min_cluster_points(row.points_per_car, cp)
        void = clustering.void_length(row.points_per_car, row.face_len_m, cp)
        labels, centres, _, dropped = clustering.cluster_side(
            ctx.xy[sel],
            bw,
            min_pts,
            ctx.s_pt[sel],
            cp.min_cluster_extent_m,
            void,
            ctx.noise_sd_m,
            cp.min_object_face_m,
            bw / cp.seed_cell_fraction if cp.seed_cell_fraction > 0 else 0.0,
            mean_shift=ctx.mean_shift,
        )
        ctx.clustered[sel[labels >= 0]] = True
        ctx.members[side] = [sel[m] for m in grouped.groups(labels, len(centres))]
        sides[SIDE_NAME[side]] = {
            "kind": row.kind,
            "bandwidth_m": bw,
            "points": int(sel.size + row.stray_points),
            "stray_points": row.stray_points,
            "face_m": round(row.face_m, 2),
            "expected_points_per_car": round(float(row.points_per_car), 1),
            "min_cluster_points": int(min_pts),
            "void_m": round(float(void), 2),
            "clusters": len(centres),
            "clusters_dropped": int(dropped),
        }
    ctx.diag["sides"] = sides


def register(ctx: SegmentContext) -> None:
    """The along-path shift as it wandered along the pass, and a lateral one; from here on
    points and poses are in the map's frame, so that clusters, gaps and the sensors' view
    all line up with it (the map is the absolute reference, not a biased GPS)."""
    ctx.poses_map = ctx.poses
    reg_pts = _registration_points(ctx)
    ctx.diag["registration_points_dropped"] = int((ctx.clustered & ~reg_pts).sum())
    geo = ctx.geo
    if geo is None or not ctx.clustered.any():
        return
    rp = ctx.params.registration
    s_pt, l_pt, side_pt, clustered = ctx.s_pt, ctx.l_pt, ctx.side_pt, ctx.clustered
    use = _stalls_by_clusters(ctx, geo)
    poses, frame, veh = ctx.poses, ctx.frame, ctx.active_vehicle
    ps_pose = np.maximum.accumulate(frame.project(poses.x_m, poses.y_m)[0])
    # The lateral bias first, roughly: it does not depend on the shift along the row, and
    # a metre or two of it would put the sensors' view, as seen from the biased poses,
    # beside the rows.
    d_left0 = registration.register_lateral(
        s_pt[clustered], l_pt[clustered], geo, use, 0.0, rp.max_lateral_m, rp.inset_m
    )
    # Where along the row a car's returns lie: at the depth of the row's faces (an angled
    # row's cars pulled in deep stand further along the aisle than its stalls' fronts).
    depths = {}
    for side in SIDES:
        on = geo.side == side
        if on.any():
            front = float(np.median(geo.front[on])) + side * d_left0
            depths[side] = max(ctx.rows[side].face_m - front, 0.0)
    ctx.geo = geo = stall_geometry(ctx.near_map, frame, depths)
    use = _stalls_by_clusters(ctx, geo)
    poses_l = _moved_poses(poses, frame, ps_pose, 0.0, d_left0)
    # Only stalls the sensors saw whole: one at the edge of the view holds part of a car.
    depth = ctx.params.observe.depth_m
    use &= observed.observed_stalls(ctx.near_map, frame, poses_l, veh, depth)[0]
    # A standing probe's repeated returns say no more than one cycle's.
    v_pt = np.interp(ctx.pts.t, poses.t, poses.speed_mps)
    w_pt = np.clip(v_pt / max(rp.full_weight_speed_mps, 1e-6), 0.0, 1.0)
    # where the sensors swept each row, as deep inside it as a stall must be seen
    cover = {}
    for side in SIDES:
        cv = observed.covered_interval(frame, side * (ctx.rows[side].face_m + depth), poses_l, veh)
        if cv is not None:
            cover[side] = cv
    kt, kv, rdiag = registration.register_along_path(
        s_pt[reg_pts],
        side_pt[reg_pts],
        geo,
        use,
        ps_pose,
        poses.t,
        rp,
        pt_w=w_pt[reg_pts],
        hypotheses=_hypotheses(ctx),
        cover=cover,
        rigid_track=ctx.params.track.window_s > 0,
    )
    aliases = [(o, w) for o, w in rdiag.get("aliases", []) if w >= MIN_ALIAS_WEIGHT]
    d_along = np.interp(s_pt, kt, kv)
    d_left = registration.register_lateral(
        (s_pt - d_along)[clustered], l_pt[clustered], geo, use, 0.0, rp.max_lateral_m, rp.inset_m
    )
    reg = dataclasses.replace(
        ctx.reg, knots_s=kt, knots_along_m=kv, left_m=d_left, aliases=aliases or [(0.0, 1.0)]
    )
    ctx.reg = reg
    # the whole lateral shift: the rows' first move (where it was made) and this one
    rdiag["shift_left_m"] = round(d_left + float(np.median(reg.pre_left_m)), 3)
    # the bias in world terms (east, north): its median over the pass, and at the pass's
    # last window (the best prior for the next segment, a few seconds later)
    for key, s_k, v_k in (
        ("bias_xy_m", float(np.median(kt)), float(np.median(kv))),
        ("bias_end_xy_m", float(kt[-1]), float(kv[-1])),
    ):
        t_k = frame.tangent_at(np.array([s_k]))[0]
        l_k = d_left + float(np.interp(s_k, reg.pre_s, reg.pre_left_m))
        b_xy = v_k * t_k + l_k * np.array([-t_k[1], t_k[0]])
        rdiag[key] = [round(float(b_xy[0]), 3), round(float(b_xy[1]), 3)]
    # the path's direction there: an alias offset along the path, in world terms
    rdiag["tangent_end"] = [round(float(v), 5) for v in t_k]
    ctx.diag["registration"] = rdiag
    ctx.xy = ctx.xy - shift_xy(frame, s_pt, d_along, d_left)
    ctx.s_pt = s_pt - d_along
    ctx.l_pt = l_pt - d_left
    ctx.poses_map = _moved_poses(poses, frame, ps_pose, np.interp(ps_pose, kt, kv), d_left)


def gaps(ctx: SegmentContext) -> None:
    """In the map's frame now."""
    mp = ctx.params.margins
    frame, s_pt, xy = ctx.frame, ctx.s_pt, ctx.xy
    depth = ctx.params.observe.depth_m
    ctx.gap_s = {1: [], -1: []}
    for side in SIDES:
        name = SIDE_NAME[side]
        members = ctx.members[side]
        if members:
            cs = np.array([float(np.mean(s_pt[m])) for m in members])
            members = [members[k] for k in np.argsort(cs)]
        for m in members:
            c = xy[m].mean(axis=0)
            ctx.clusters.append(Cluster((float(c[0]), float(c[1])), int(m.size), name))
        mgs = []
        for a, b in zip(members[:-1], members[1:], strict=True):
            mid = 0.5 * (np.median(s_pt[a]) + np.median(s_pt[b]))
            u = frame.tangent_at(mid)[0]
            mgs.append(
                margins.svm_gap(
                    xy[a], xy[b], u, mp.svm_c, mp.svm_max_points, mp.svm_nu, mp.svm_fast_fit
                )
            )
        if mgs:  # the gaps' ends in the path frame, all in one query
            ends_xy = np.array([[mg.start_xy, mg.end_xy] for mg in mgs], float).reshape(-1, 2)
            s_ends = frame.project(ends_xy[:, 0], ends_xy[:, 1])[0].reshape(-1, 2)
        for mg, (sa, sb) in zip(mgs, s_ends if mgs else [], strict=True):
            ctx.gap_rows.append((side, float(sa), float(sb), mg.start_xy, mg.end_xy, mg.length_m))
            ctx.gap_s[side].append((float(sa), float(sb)))
        # ... and before the first and after the last, up to where the sensors' view ended,
        # as deep inside the row as a stall must be seen: right at the faces of a row close
        # to the path the wedges leave holes, and a free stretch before the first car could
        # be lost in one.
        face = ctx.rows[side].face_m
        cov = observed.covered_interval(
            frame, side * (face + depth), ctx.poses_map, ctx.active_vehicle
        )
        if cov is not None:
            lo, hi = cov
            if members:
                first = float(np.percentile(s_pt[members[0]], 2))
                last = float(np.percentile(s_pt[members[-1]], 98))
                ends = [(lo, first), (last, hi)]
            else:
                ends = [(lo, hi)]
            for sa, sb in ends:
                if sb - sa > MIN_GAP_M:
                    p = frame.point(np.array([sa, sb]), side * face)
                    ctx.gap_rows.append((side, sa, sb, p[0], p[1], sb - sa))
                    ctx.gap_s[side].append((sa, sb))
        ctx.diag["sides"][name]["svm_gaps"] = sum(mg.method == "svm" for mg in mgs)
        ctx.diag["sides"][name]["covered_s"] = (
            None if cov is None else [round(cov[0], 1), round(cov[1], 1)]
        )


def observe(ctx: SegmentContext) -> None:
    """Only where the probe drove along the row: in a turn the sensors sweep a row at a
    slant, the path frame folds, the pose's heading lags."""
    nm = ctx.near_map
    ctx.slanted = np.zeros(0, dtype=bool)
    ctx.judged = np.zeros(0, dtype=int)
    if nm is None or not len(nm):
        return
    op = ctx.params.observe
    seen, odiag = observed.observed_stalls(
        nm, ctx.frame, ctx.poses_map, ctx.active_vehicle, depth_m=op.depth_m
    )
    ctx.diag.update(odiag)
    ctx.slanted = row_angle_deg(nm, ctx.geo, ctx.frame) > op.max_row_angle_deg
    ctx.diag["stalls_slanted"] = int((seen & ctx.slanted).sum())
    ctx.judged = np.flatnonzero(seen & ~ctx.slanted)


def judge(ctx: SegmentContext) -> None:
    """Under each pitch alias the registration left open, weighted by its posterior: where
    the aliases agree the judgement is as sure as ever, where they do not it is as unsure
    as the registration."""
    which = ctx.judged
    if which is None or ctx.near_map is None or not len(ctx.near_map):
        return
    params = ctx.params
    cp = np.flatnonzero(ctx.clustered)
    n_car = {side: row.points_per_car for side, row in ctx.rows.items()}
    rays = _Rays.of(ctx)
    sf = stall_frames(submap(ctx.near_map, which), ctx.frame.project)
    centre = ctx.geo.center[which]
    p = np.zeros(which.size)
    wsum = 0.0
    per_alias = []
    # the rays' evidence under every alias in one pass over the rays
    aliases = ctx.reg.aliases
    ev_all = rays.evidence(
        _stacked([_moved_along(sf, ctx.frame, centre + off, off) for off, _ in aliases])
    )
    n = which.size
    for i, (off, w) in enumerate(aliases):
        gap_z, _ = judgement.gap_log_odds(
            ctx.geo, which, off, ctx.gap_s, ctx.s_pt[cp], ctx.l_pt[cp], n_car, params.gaps
        )
        ev = _rows_of(ev_all, slice(i * n, (i + 1) * n))
        ray_z = judgement.ray_log_odds(ev, params.judge)
        pk = judgement.p_occupied(ray_z, gap_z, params.judge)
        p += w * pk
        wsum += w
        per_alias.append((off, w, pk))
    p /= max(wsum, 1e-12)
    ids = ctx.near_map.ids
    # what each alias would say, for the next segment's registration (agent.car.detect.memory)
    ctx.diag["judged_under_aliases"] = [
        {
            "offset_m": float(off),
            "weight": round(float(w / max(wsum, 1e-12)), 4),
            "p": {ids[k]: round(float(pk[j]), 3) for j, k in enumerate(which)},
        }
        for off, w, pk in per_alias
    ]
    ctx.stalls_out = [
        StallJudgement(ids[k], bool(p[j] >= 0.5), float(p[j])) for j, k in enumerate(which)
    ]
    ctx.diag["stalls_observed"] = int(which.size)
    ctx.diag["stalls_occupied"] = int(sum(s.occupied for s in ctx.stalls_out))


def report(ctx: SegmentContext) -> None:
    """With a map, a gap is free kerb in front of stalls: its parts beyond the mapped rows
    (the approach to a row, a lot's end zone, a driveway, a street's side with no
    parking) hold no parking space and are cut off, and so are rows the probe swept only
    while turning. Without a map every gap is reported whole."""
    frame, geo = ctx.frame, ctx.geo
    rows_s = None
    if geo is not None:
        slant = ctx.slanted if ctx.slanted is not None else np.zeros(geo.side.size, bool)
        if slant.size != geo.side.size:
            slant = np.zeros(geo.side.size, bool)
        rows_s = {
            side: _union_s(geo.s0[ok], geo.s1[ok])
            for side in SIDES
            for ok in [(geo.side == side) & ~geo.hidden_mask() & ~slant]
        }
    l_rows = np.zeros(len(ctx.gap_rows))
    if rows_s is not None and ctx.gap_rows:  # each gap's offset from the path: one query
        ends_xy = np.array([[r[3], r[4]] for r in ctx.gap_rows], float).reshape(-1, 2)
        l_rows = frame.project(ends_xy[:, 0], ends_xy[:, 1])[1].reshape(-1, 2).mean(axis=1)
    for (side, sa, sb, pa, pb, length), l_row in zip(ctx.gap_rows, l_rows.tolist(), strict=True):
        pieces = [(sa, sb, pa, pb, length)]
        if rows_s is not None:
            pieces = []
            for a, b in rows_s[side]:
                lo, hi = max(sa, a), min(sb, b)
                if hi - lo < MIN_GAP_M:
                    continue
                if lo == sa and hi == sb:
                    pieces.append((sa, sb, pa, pb, length))
                else:
                    ends = frame.point(np.array([lo, hi]), l_row)
                    pieces.append((lo, hi, ends[0], ends[1], hi - lo))
        for a, b, qa, qb, length_m in pieces:
            pitch = _gap_pitch(ctx, side, 0.5 * (a + b))
            ctx.gaps_out.append(
                Gap(
                    (float(qa[0]), float(qa[1])),
                    (float(qb[0]), float(qb[1])),
                    float(length_m),
                    margins.free_spaces(length_m, pitch),
                    SIDE_NAME[side],
                )
            )
    ctx.diag["clusters"] = len(ctx.clusters)
    ctx.diag["gaps"] = len(ctx.gaps_out)
    reg = ctx.reg
    if np.any(reg.pre_left_m != 0.0) and (ctx.clusters or ctx.gaps_out):
        # Placed in the frame of the rows as first moved across the path; the messages
        # give them in the map's own (all of them in one projection).
        p = np.array(
            [c.center_xy for c in ctx.clusters]
            + [e for g in ctx.gaps_out for e in (g.start_xy, g.end_xy)],
            float,
        )
        s_p = frame.project(p[:, 0], p[:, 1])[0]
        p = p - shift_xy(frame, s_p, 0.0, np.interp(s_p, reg.pre_s, reg.pre_left_m))
        q = [(float(x), float(y)) for x, y in p]
        n = len(ctx.clusters)
        ctx.clusters = [dataclasses.replace(c, center_xy=q[i]) for i, c in enumerate(ctx.clusters)]
        ctx.gaps_out = [
            dataclasses.replace(g, start_xy=q[n + 2 * i], end_xy=q[n + 2 * i + 1])
            for i, g in enumerate(ctx.gaps_out)
        ]


STAGES = (
    thin,
    place,
    frame,
    filter_points,
    prealign,
    filter_rows,
    persistence,
    cluster,
    register,
    gaps,
    observe,
    judge,
    report,
)


# -- helpers ------------------------------------------------------------------------------


def submap(stalls: StallMapUtm, idx: np.ndarray) -> StallMapUtm:
    """The stalls ``idx`` of ``stalls`` (a map's rectangles are worked out for these
    only: StallMapUtm.take)."""
    return stalls.take(idx)


def shift_xy(frame: PathFrame, s, along, left) -> np.ndarray:
    """World displacements (n, 2) of shifts (along, left) in the path frame at s."""
    s = np.atleast_1d(np.asarray(s, float))
    t = frame.tangent_at(s)
    along = np.broadcast_to(np.asarray(along, float), s.shape)
    left = np.broadcast_to(np.asarray(left, float), s.shape)
    return along[:, None] * t + left[:, None] * np.column_stack([-t[:, 1], t[:, 0]])


def _no_registration() -> Registration:
    zero = np.array([0.0])
    return Registration(zero, zero, 0.0, [(0.0, 1.0)], zero, zero)


def _moved_poses(poses: Poses, frame: PathFrame, ps_pose, along, left) -> Poses:
    pm = shift_xy(frame, ps_pose, along, left)
    return dataclasses.replace(poses, x_m=poses.x_m - pm[:, 0], y_m=poses.y_m - pm[:, 1])


def _side_kinds(ctx: SegmentContext) -> dict[int, str]:
    out = {}
    for side in SIDES:
        kinds = (
            []
            if ctx.geo is None
            else [ctx.near_map.kinds[i] for i in np.flatnonzero(ctx.geo.side == side)]
        )
        out[side] = _majority(kinds, ctx.params.default_kind)
    return out


def _majority(kinds: list[str], default: str) -> str:
    if not kinds:
        return default
    vals, counts = np.unique(np.asarray(kinds), return_counts=True)
    return str(vals[int(np.argmax(counts))])


def _shift_stalls(stalls: StallMapUtm, frame: PathFrame, ks, kv) -> StallMapUtm:
    """The stalls moved across the path by the lateral shift at their place along it."""
    s_c, _ = frame.project(stalls.centers_m[:, 0], stalls.centers_m[:, 1])
    move = shift_xy(frame, s_c, 0.0, np.interp(s_c, ks, kv))
    return StallMapUtm(
        list(stalls.ids),
        list(stalls.kinds),
        [p + m for p, m in zip(stalls.polygons_m, move, strict=True)],
        stalls.centers_m + move,
        stalls.axis_long,
        stalls.width_m,
        stalls.length_m,
    )


def _stalls_by_clusters(ctx: SegmentContext, geo) -> np.ndarray:
    """The stalls of each side within reach of that side's clusters along the path."""
    use = np.zeros(len(ctx.near_map), dtype=bool)
    for side in SIDES:
        m = ctx.clustered & (ctx.side_pt == side)
        if m.any():
            lo, hi = ctx.s_pt[m].min() - CLUSTER_REACH_M, ctx.s_pt[m].max() + CLUSTER_REACH_M
            use |= (geo.side == side) & (geo.s1 >= lo) & (geo.s0 <= hi)
    return use


def _registration_points(ctx: SegmentContext) -> np.ndarray:
    """What the registration compares with the stalls: the cars' faces. Past a row's end
    stand an island's lamp post and hedge, ~2.5 m behind the cars' fronts and often joined
    to the end car by the mean-shift; taken for a car it stands where the map has no stall
    and pulls the map a pitch over, just where the row's end should tell the aliases
    apart. So points deeper than a car's returns reach behind its face are left out, and
    (RegistrationParams.drop_spots) pieces of clusters with a spot's spread."""
    rp, cp = ctx.params.registration, ctx.params.clustering
    s_pt, l_pt, clustered = ctx.s_pt, ctx.l_pt, ctx.clustered
    reg_pts = clustered.copy()
    noise = ctx.noise_sd_m
    for side in SIDES:
        on_side = clustered & (ctx.side_pt == side)
        if not on_side.any():
            continue
        row_face = float(np.percentile(np.abs(l_pt[on_side]), cp.face_percentile))
        # A car facing the aisle with its nose or tail shows its bumper, deeper returns
        # only from its flank at a slant. A parallel car shows its flank, and its ends
        # seen at a slant as deep as it is wide; behind that stand the kerb's frontage.
        parallel = ctx.rows[side].kind == "parallel"
        depth = rp.max_depth_parallel_m if parallel else rp.max_depth_m
        members = ctx.members[side]
        spread = grouped.percentiles(s_pt, members, [10, 90])
        nearest = grouped.percentiles(np.abs(l_pt), members, [cp.face_percentile])[:, 0]
        for m, (p10, p90), near_m in zip(members, spread, nearest, strict=True):
            if m.size == 0:
                continue
            if rp.drop_spots:
                sd = (p90 - p10) / 2.563
                own = np.sqrt(max(sd * sd - noise * noise, 0.0))
                if own * np.sqrt(12.0) < cp.min_object_face_m:
                    reg_pts[m] = False
                    continue
            if depth > 0:
                near = min(float(near_m), row_face + ROW_FACE_SLACK_M)
                reg_pts[m[np.abs(l_pt[m]) > near + depth]] = False
    return reg_pts


def _hypotheses(ctx: SegmentContext) -> list[registration.Hypothesis]:
    """The registration's priors from what earlier segments left (SegmentPriors)."""
    pr, rp = ctx.priors, ctx.params.registration
    hs = pr.hypotheses or (
        # one hypothesis from the single-prior fields
        _hypothesis_of(pr),
    )
    out = []
    for h in hs:
        prior = 0.0
        if h.prior_xy is not None:
            bxy = np.asarray(h.prior_xy, float)

            def prior(s, bxy=bxy):  # the known bias, along the path at s
                return ctx.frame.tangent_at(s) @ bxy

        p_prior = None
        if h.stall_prior:
            known = dict(h.stall_prior)
            p_prior = np.array([known.get(i, np.nan) for i in ctx.near_map.ids], float)
        sigma = h.prior_sigma_m if h.prior_sigma_m is not None else rp.prior_sigma_m
        out.append(
            registration.Hypothesis(
                float(np.log(max(h.weight, 1e-12))), prior, sigma, p_prior, h.prior_t
            )
        )
    return out


def _hypothesis_of(pr: SegmentPriors) -> RegistrationHypothesis:
    return RegistrationHypothesis(1.0, pr.prior_xy, pr.prior_xy_sigma_m, pr.stall_prior)


def _gap_pitch(ctx: SegmentContext, side: int, mid: float) -> float:
    """The pitch of the map's stalls near a gap's middle, else the side's kind's."""
    pitch = ctx.params.margins.pitch(ctx.side_kind[side])
    geo = ctx.geo
    if geo is not None:
        st = np.flatnonzero(geo.side == side)
        if st.size:
            nearest = st[np.argsort(np.abs(geo.center[st] - mid))[:3]]
            if np.min(np.abs(geo.center[nearest] - mid)) < PITCH_NEAR_M:
                pitch = float(np.median(geo.extent[nearest]))
    return pitch


def _union_s(s0: np.ndarray, s1: np.ndarray) -> list[tuple[float, float]]:
    """The stretches [a, b] of the row that stalls cover (stalls less than ROW_JOIN_M
    apart are one stretch)."""
    out: list[list[float]] = []
    for a, b in sorted(zip(s0.tolist(), s1.tolist(), strict=True)):
        if out and a <= out[-1][1] + ROW_JOIN_M:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


@dataclasses.dataclass
class _Rays:
    """The segment's rays (sensor origin to return, in the map's frame) and its sensor
    cycles, for the free-space evidence of stalls placed under any alias."""

    origins: np.ndarray
    points: np.ndarray
    cycle_t: np.ndarray
    cycle_sensor: np.ndarray
    poses: Poses
    mounts: list
    noise_sd_m: float

    @staticmethod
    def of(ctx: SegmentContext) -> _Rays:
        pts, vehicle = ctx.pts, ctx.vehicle
        keep = ctx.by_point.keep
        mx, my = _mount_tables(vehicle)
        sid = np.clip(pts.sensor.astype(np.int64), 0, mx.size - 1)
        heading = np.interp(pts.t, ctx.poses.t, ctx.poses.heading_rad)
        org = freespace.sensor_origins(
            ctx.xy[:, 0], ctx.xy[:, 1], pts.fwd_m, pts.left_m, mx[sid], my[sid], heading
        )
        # the sensor cycles: every (sensor, time) that gave a detection, once
        order = np.lexsort((pts.t, pts.sensor))
        st, tt = pts.sensor[order], pts.t[order]
        first = np.concatenate([[True], (np.diff(st) != 0) | (np.diff(tt) != 0)])[: st.size]
        cyc = np.column_stack([st[first].astype(float), tt[first]])
        mounts = [
            (s.id, s.x_m, s.y_m, np.radians(s.yaw_deg), np.radians(s.fov_deg) / 2, s.range_m)
            for s in vehicle.sensors
        ]
        return _Rays(
            org[keep],
            ctx.xy[keep],
            cyc[:, 1],
            cyc[:, 0],
            ctx.poses_map,
            mounts,
            ctx.noise_sd_m,
        )

    def evidence(self, sf: StallFrames) -> freespace.StallEvidence:
        counts = freespace.ray_counts(sf, self.origins, self.points, noise_sd_m=self.noise_sd_m)
        pc = self.poses
        expo = freespace.face_exposure(
            sf, self.cycle_t, self.cycle_sensor, pc.t, pc.x_m, pc.y_m, pc.heading_rad, self.mounts
        )
        return freespace.StallEvidence(counts.hits, counts.passes, counts.spread_m, expo)


def _mount_tables(vehicle: VehicleConfig) -> tuple[np.ndarray, np.ndarray]:
    n = max((s.id for s in vehicle.sensors), default=0) + 1
    mx, my = np.zeros(n), np.zeros(n)
    for s in vehicle.sensors:
        mx[s.id], my[s.id] = s.x_m, s.y_m
    return mx, my


def _stacked(frames: list[StallFrames]) -> StallFrames:
    """Several stalls' frames as one (their rows one after another)."""
    return StallFrames(
        *(
            np.concatenate([getattr(f, fl.name) for f in frames])
            for fl in dataclasses.fields(StallFrames)
        )
    )


def _rows_of(ev: freespace.StallEvidence, rows: slice) -> freespace.StallEvidence:
    return freespace.StallEvidence(
        *(getattr(ev, fl.name)[rows] for fl in dataclasses.fields(freespace.StallEvidence))
    )


def _moved_along(sf: StallFrames, frame: PathFrame, s_at: np.ndarray, off: float) -> StallFrames:
    """The stalls' frames moved ``off`` metres along the path (a pitch alias)."""
    if off == 0.0:
        return sf
    d = off * frame.tangent_at(s_at)
    return dataclasses.replace(sf, front_a=sf.front_a + d, front_b=sf.front_b + d, mid=sf.mid + d)
