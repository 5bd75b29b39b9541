"""An occupancy message (docs/formats.md §6 (messages)) built from a closed segment and
what the detector made of it."""

from __future__ import annotations

import numpy as np

from agent.car.points import Segment
from agent.model.messages import SCHEMA
from agent.model.projection import UtmProjection


def _lonlat(projection: UtmProjection, xy) -> list[float]:
    lon, lat = projection.inverse(float(xy[0]), float(xy[1]))
    # 1e-7 degrees is about 1 cm: finer digits are noise in a message.
    return [round(float(lon), 7), round(float(lat), 7)]


def segment_heading_deg(segment: Segment, projection: UtmProjection) -> float:
    """The segment's mean course in degrees clockwise from TRUE north (0..360), as a
    compass or an NMEA course reads: the circular mean of the grid headings, turned back by
    the meridian convergence at the segment's middle."""
    p = segment.poses
    mean = float(np.arctan2(np.sin(p.heading_rad).mean(), np.cos(p.heading_rad).mean()))
    lon, lat = projection.inverse(float(np.mean(p.x_m)), float(np.mean(p.y_m)))
    grid_azimuth = 90.0 - np.degrees(mean)
    return round(float(grid_azimuth + projection.convergence_deg(lat, lon)) % 360.0, 1)


def segment_id(vehicle_id: str, seq: int) -> str:
    """A message's segment id: the vehicle and the seq, unique per vehicle."""
    return f"{vehicle_id}-{seq:06d}"


def renumber(msg: dict, seq: int) -> dict:
    """The message (changed in place and returned) as build_message would have made it with
    ``seq``: a replay in worker processes numbers each trip from 1 and the parent gives the
    messages their run's seq in trip order (agent.car.replay_pool)."""
    msg["seq"] = int(seq)
    msg["segment"]["id"] = segment_id(msg["vehicle_id"], seq)
    return msg


def build_message(
    vehicle_id: str, seq: int, segment: Segment, result, projection: UtmProjection
) -> dict:
    """``result`` is the detector's SegmentResult (agent.car.detect.occupancy)."""
    return {
        "schema": SCHEMA,
        "vehicle_id": vehicle_id,
        "seq": int(seq),
        "segment": {
            "id": segment_id(vehicle_id, seq),
            "t_start": round(segment.t_start, 3),
            "t_end": round(segment.t_end, 3),
            "points": len(segment.points),
            "heading_deg": segment_heading_deg(segment, projection),
        },
        "stalls": [
            {"id": s.id, "occupied": bool(s.occupied), "p_occupied": round(float(s.p_occupied), 3)}
            for s in result.stalls
        ],
        "gaps": [
            {
                "start": _lonlat(projection, g.start_xy),
                "end": _lonlat(projection, g.end_xy),
                "length_m": round(float(g.length_m), 2),
                "free_spaces": int(g.free_spaces),
            }
            for g in result.gaps
        ],
        "clusters": [
            {"center": _lonlat(projection, c.center_xy), "points": int(c.points)}
            for c in result.clusters
        ],
    }
