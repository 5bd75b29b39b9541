"""The detection of one segment: points and poses in, stall judgements, gaps and clusters
out. Pure: no files, no clocks, no threads.

The stages and what each does: agent.detect.stages (``STAGES``, in the order they run),
over the segment's context (agent.detect.context). Without a map, gaps and clusters are
still reported and the stall list is empty. Positions are UTM metres; with a map they are
in the map's frame: the registration's shift (the GPS bias) is taken out of every point
and pose after clustering, so the map is the absolute reference, not a biased GPS.
"""

from __future__ import annotations

from agent.detect.context import (
    Cluster,
    Gap,
    MeanShift,
    SegmentContext,
    SegmentResult,
    StallJudgement,
)
from agent.detect.meanshift import mean_shift as _mean_shift
from agent.detect.params import DetectParams, SegmentPriors
from agent.detect.stages import STAGES
from agent.io.stallmap import StallMapUtm
from agent.points import Segment
from agent.vehicle import VehicleConfig

__all__ = ["Cluster", "Gap", "SegmentResult", "StallJudgement", "detect_segment"]


def detect_segment(
    segment: Segment,
    vehicle: VehicleConfig,
    stall_map: StallMapUtm | None,
    params: DetectParams | None = None,
    priors: SegmentPriors | None = None,
    mean_shift: MeanShift | None = None,
) -> SegmentResult:
    """The segment's judgements, gaps and clusters. ``priors``: what earlier segments
    left (agent.detect.memory); ``mean_shift``: the clustering to run (default: ours,
    agent.detect.meanshift)."""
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
    for stage in STAGES:
        stage(ctx)
    return SegmentResult(ctx.stalls_out, ctx.gaps_out, ctx.clusters, ctx.diag)
