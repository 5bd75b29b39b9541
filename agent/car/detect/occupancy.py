"""The detection of one segment: points and poses in, stall judgements, gaps and clusters
out. Pure: no files, no clocks, no threads.

The stages and what each does: agent.car.detect.stages (``STAGES``, in the order they run),
over the segment's context (agent.car.detect.context). Without a map, gaps and clusters are
still reported and the stall list is empty. Positions are UTM metres; with a map they are
in the map's frame: the registration's shift (the GPS bias) is taken out of every point
and pose after clustering, so the map is the absolute reference, not a biased GPS.
"""

from __future__ import annotations

from collections.abc import Callable

from agent.car.detect.context import (
    Cluster,
    Gap,
    MeanShift,
    SegmentContext,
    SegmentResult,
    StallJudgement,
)
from agent.car.detect.meanshift import mean_shift as _mean_shift
from agent.car.detect.params import DetectParams, SegmentPriors
from agent.car.detect.stages import STAGES
from agent.car.points import Segment
from agent.model.stallmap import StallMapUtm
from agent.model.vehicle import VehicleConfig

__all__ = ["Cluster", "Gap", "SegmentResult", "StallJudgement", "detect_segment"]


def detect_segment(
    segment: Segment,
    vehicle: VehicleConfig,
    stall_map: StallMapUtm | None,
    params: DetectParams | None = None,
    priors: SegmentPriors | None = None,
    mean_shift: MeanShift | None = None,
    on_stage: Callable[[str, float], None] | None = None,
    clock: Callable[[], float] | None = None,
) -> SegmentResult:
    """The segment's judgements, gaps and clusters. ``priors``: what earlier segments
    left (agent.car.detect.memory); ``mean_shift``: the clustering to run (default: ours,
    agent.car.detect.meanshift). ``on_stage``: told each stage's name and the ``clock``'s
    difference across it (both or neither; the detection itself knows no clock)."""
    if (on_stage is None) != (clock is None):
        raise ValueError("on_stage and clock go together")
    ctx = SegmentContext(
        segment.points,
        segment.poses,
        vehicle,
        stall_map,
        params or DetectParams(),
        priors or SegmentPriors(),
        mean_shift or _mean_shift,
        diag={"points": len(segment.points)},
    )
    if len(segment.poses) < 2:
        ctx.diag["skipped"] = "fewer than two poses"
        return SegmentResult(diagnostics=ctx.diag)
    if on_stage is None:
        for stage in STAGES:
            stage(ctx)
    else:
        t = clock()
        for stage in STAGES:
            stage(ctx)
            t_next = clock()
            on_stage(stage.__name__, t_next - t)
            t = t_next
    return SegmentResult(ctx.stalls_out, ctx.gaps_out, ctx.clusters, ctx.diag)
