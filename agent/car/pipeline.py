"""The one pipeline that both the offline replay and the live daemon run.

Like openpilot's radard, the logic is pure and the sources are injected: the driver
(agent.car.driver, which both run) pushes CAN frame batches and fixes in the order it
schedules them, and gets back closed segments (``FrontEnd``) and occupancy messages
(``SegmentProcessor``).
``Pipeline`` joins the two synchronously, which is what a replay wants; the daemon runs the
``SegmentProcessor`` on a worker thread so that receiving never waits on clustering.

Clock: the GPS is the clock. Radar frames carry host receive times; the NMEA log's host
prefix lets ``ClockSync`` map host time to GPS time, and every detection is placed with the
pose interpolated at its own GPS time (within the pose track's tolerance, else dropped and
counted).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from agent.car.can_frames import FrameBatch
from agent.car.detect.memory import RegistrationMemory
from agent.car.detect.params import DetectParams
from agent.car.geo.clock import ClockSync
from agent.car.geo.pose import PoseTrack
from agent.car.geo.transform import sensor_to_vehicle, vehicle_to_world
from agent.car.gps.fixes import Fixes
from agent.car.gps.nmea import NmeaParser
from agent.car.message import build_message
from agent.car.points import ProjectedPoints, Segment
from agent.car.radar.decoder import BusDecoders
from agent.car.radar.detections import Detections
from agent.car.radar.motion import ground_speed, sensor_velocity
from agent.car.radar.profile import load_radars
from agent.car.segmenter import Segmenter
from agent.model.errors import InputError, SkipCounter
from agent.model.projection import UtmProjection
from agent.model.vehicle import VehicleConfig

# A cycle is complete once the next Obj_0_Status of its sensor has arrived (one cycle,
# 50-100 ms on these radars); detections older than this behind the newest frame have
# all come out of the decoder.
RADAR_SETTLE_S = 0.5
# Poses older than this behind the newest fix are forgotten: no detection arrives that late
# (the driver feeds the GPS at most a couple of seconds ahead of the radar), and
# the segmenter keeps its own copy of the poses of the open segment. Bounds memory.
POSE_RETAIN_S = 10.0


@dataclass
class FrontEndStats:
    frames: int = 0
    detections: int = 0
    projected: int = 0
    fixes: int = 0
    skips: SkipCounter = field(default_factory=SkipCounter)


class FrontEnd:
    """Frames and NMEA in, closed segments out. Pure state, no I/O, no threads."""

    def __init__(
        self,
        vehicle: VehicleConfig,
        projection: UtmProjection | None = None,
    ):
        self.vehicle = vehicle
        # One profile per CAN bus the sensors name (agent.car.radar.profile); a bad one
        # stops us here, naming the vehicle file.
        try:
            self.radars = load_radars(vehicle.radar, vehicle.sensors)
        except InputError as e:
            if e.path is not None or vehicle.source is None:
                raise
            raise InputError(vehicle.source, e.message, e.line) from None
        self.profile = self.radars.buses[0]
        self.decoder = BusDecoders(self.radars)
        self.nmea = NmeaParser()
        self.clock = ClockSync()
        self.track = PoseTrack(projection, vehicle.antenna_x_m, vehicle.antenna_y_m)
        self.segmenter = Segmenter()
        self.stats = FrontEndStats()
        self._pending: list[Detections] = []  # decoded, waiting for the GPS to cover them
        self._radar_latest_host_t = -np.inf
        self._closed = False
        # Mount lookup tables indexed by sensor id, so projection is one gather per batch.
        n = max(s.id for s in vehicle.sensors) + 1
        self._known = np.zeros(n, bool)
        self._mx = np.zeros(n)
        self._my = np.zeros(n)
        self._myaw = np.zeros(n)
        for s in vehicle.sensors:
            self._known[s.id] = True
            self._mx[s.id], self._my[s.id] = s.x_m, s.y_m
            self._myaw[s.id] = np.radians(s.yaw_deg)

    @property
    def projection(self) -> UtmProjection | None:
        return self.track.projection

    # -- sources push here ---------------------------------------------------------------

    def push_frames(self, batch: FrameBatch) -> list[Segment]:
        if len(batch):
            self.stats.frames += len(batch)
            self._radar_latest_host_t = max(self._radar_latest_host_t, float(batch.t.max()))
            det = self.decoder.push(batch)
            if len(det):
                self.stats.detections += len(det)
                self._pending.append(det)
        return self._advance()

    def radar_quiet_until(self, host_t: float) -> list[Segment]:
        """The radar has sent everything it will send with a host time up to ``host_t``.

        A closed segment waits until the radar has delivered all frames up to its end (the
        watermark is the newest frame's host time); a radar that went quiet would hold it
        forever. A live source that has seen no frame for a while says so here.
        """
        if np.isfinite(self._radar_latest_host_t):
            self._radar_latest_host_t = max(self._radar_latest_host_t, float(host_t))
        return self._advance()

    def push_fixes(self, fixes: Fixes) -> list[Segment]:
        if not len(fixes):
            return self._advance()
        out: list[Segment] = []
        cuts = self.track.time_jumps(fixes.t_utc).tolist()
        starts = [0, *cuts] if cuts[:1] != [0] else cuts
        for a, b in zip(starts, [*starts[1:], len(fixes)], strict=True):
            if a in cuts:
                # The GPS clock went back: what was built on the old time is handed out
                # now (its watermark would never come again), and the track restarts.
                self._project_ready(final=True)
                out += self.segmenter.close()
                self.track.restart()
            if b > a:
                out += self._push_fix_run(fixes.take(slice(a, b)))
        return out

    def _push_fix_run(self, fixes: Fixes) -> list[Segment]:
        self.stats.fixes += len(fixes)
        self.clock.update(fixes)
        poses = self.track.extend(fixes)
        self._project_ready()
        self.segmenter.push_poses(poses)
        self.track.trim(self.track.covered_until - POSE_RETAIN_S)
        return self._advance()

    def close(self) -> list[Segment]:
        """End of input: flushes the decoder and the parser and closes the open segment."""
        if self._closed:
            return []
        self._closed = True
        det = self.decoder.flush()
        if len(det):
            self.stats.detections += len(det)
            self._pending.append(det)
        self._flush_epoch()
        self._project_ready(final=True)
        segments = self.segmenter.close()
        self._collect_skips()
        return segments

    def close_segment(self) -> list[Segment]:
        """Closes the open segment now (GPS lost, shutdown) but keeps the state for more."""
        # The parser's open epoch is the last fix before the silence: it belongs to the
        # segment closing, not to the one the fixes start when they come back.
        self._flush_epoch()
        self._project_ready(final=True)
        segments = self.segmenter.close()
        return segments

    def drop_unplaceable(self, until_host_t: float) -> list[Segment]:
        """No GPS for a while: the detections received up to ``until_host_t`` that wait
        for a fix after them get none; they are projected now (what cannot be placed is
        dropped and counted). Later ones, and the parser's open epoch, stay: the GPS may be
        coming back with them."""
        if self._pending:
            det = Detections.concat(self._pending)
            old = det.t <= until_host_t
            self._pending = [det.take(old)] if old.any() else []
            self._project_ready(final=True)
            if not old.all():
                self._pending = [det.take(~old)]
        return self._advance()

    # -- internals -----------------------------------------------------------------------

    def _flush_epoch(self) -> None:
        fixes = self.nmea.flush()
        if len(fixes):
            self.stats.fixes += len(fixes)
            self.clock.update(fixes)
            self.segmenter.push_poses(self.track.extend(fixes))

    def _advance(self) -> list[Segment]:
        watermark = self._watermark()
        return self.segmenter.pop_ready(watermark)

    def _watermark(self) -> float:
        """Every point with GPS time <= this has been pushed into the segmenter."""
        covered = self.track.covered_until - self.track.tolerance_s
        if not np.isfinite(self._radar_latest_host_t):
            return covered  # no radar frame yet: nothing is in flight from the radar side
        radar_done = float(self.clock.to_gps(np.array([self._radar_latest_host_t]))[0])
        return min(covered, radar_done - RADAR_SETTLE_S)

    def _project_ready(self, final: bool = False) -> None:
        if not self._pending:
            return
        det = Detections.concat(self._pending)
        self._pending = []
        t_gps = self.clock.to_gps(det.t)
        if final:
            ready = np.ones(len(det), bool)
        else:
            ready = t_gps + self.track.tolerance_s <= self.track.covered_until
        if not ready.all():
            self._pending.append(det.take(~ready))
        if ready.any():
            pts = self._project(det.take(ready), t_gps[ready])
            self.segmenter.push_points(pts)

    def _project(self, det: Detections, t_gps: np.ndarray) -> ProjectedPoints:
        sid = det.sensor.astype(np.int64)
        known = (sid >= 0) & (sid < self._known.size)
        known[known] = self._known[sid[known]]
        if not known.all():
            self.stats.skips.skip(
                "detection from a sensor not in the vehicle file", n=int((~known).sum())
            )
        x, y, heading, speed, ok = self.track.interpolate(t_gps)
        if not ok.all():
            self.stats.skips.skip(
                "detection with no GPS fix within tolerance", n=int((known & ~ok).sum())
            )
        keep = known & ok
        det = det.take(keep)
        sid, t_gps = sid[keep], t_gps[keep]
        x, y, heading, speed = x[keep], y[keep], heading[keep], speed[keep]
        yaw = self._myaw[sid]
        fwd, left = sensor_to_vehicle(
            det.dist_long_m, det.dist_lat_m, self._mx[sid], self._my[sid], yaw
        )
        wx, wy = vehicle_to_world(fwd, left, x, y, heading)
        # A stationary object's relative velocity is minus the sensor's own velocity over
        # the ground: adding that back, on whichever components the radar measures (full,
        # longitudinal, radial...), gives the object's speed over the ground. The yaw-rate
        # term (omega x mount) is left out: the GPS's heading differences are too noisy for
        # a yaw rate (with it, twice the lot's points were removed as moving), and it
        # matters only in tight turns, where the turning filter discounts the points.
        ego_vx, ego_vy = sensor_velocity(speed, 0.0, self._mx[sid], self._my[sid], yaw)
        gs, _kind = ground_speed(
            det.dist_long_m,
            det.dist_lat_m,
            det.vrel_long_mps,
            det.vrel_lat_mps,
            det.range_rate_mps,
            det.tangential_mps,
            ego_vx,
            ego_vy,
        )
        self.stats.projected += len(det)
        return ProjectedPoints(
            t=t_gps,
            x_m=wx,
            y_m=wy,
            fwd_m=fwd,
            left_m=left,
            sensor=det.sensor.astype(np.int16),
            dyn_prop=det.dyn_prop,
            ground_speed_mps=gs,
            rcs_dbsm=det.rcs_dbsm,
            prob_exist=det.prob_exist,
        )

    def _collect_skips(self) -> None:
        for source in (
            self.decoder.skips,
            self.nmea.skips,
            self.track.skips,
            self.segmenter.skips,
        ):
            self.stats.skips.merge(source)


class SegmentProcessor:
    """A closed segment in, its occupancy message out: the statistics (clustering,
    margins, registration, judgement) and the message building. Safe to run on a worker thread: it
    shares nothing mutable with the FrontEnd but the seq counter it owns."""

    def __init__(
        self,
        vehicle: VehicleConfig,
        stall_map,
        detect_params=None,
        seq_start: int = 1,
        seq_source: Callable[[], int] | None = None,
        mean_shift=None,
    ):
        self.vehicle = vehicle
        self.mean_shift = mean_shift  # the clustering to run (None: the detector's own)
        self.stall_map = stall_map  # agent.model.stallmap.StallMap in lon/lat, or None
        self.detect_params = detect_params or DetectParams()
        # The daemon passes a durable counter (agent.model.state.SeqCounter) so that seq never
        # repeats across restarts; a replay just counts from seq_start.
        self._seq_source = seq_source or itertools.count(seq_start).__next__
        self._map_utm = None
        self._map_epsg = None
        # What one segment's registration and judgement leave for the next (the GPS bias,
        # the stalls seen, the pitch aliases left open): agent.car.detect.memory.
        self.memory = RegistrationMemory()

    def process(self, segment: Segment, projection: UtmProjection) -> dict:
        return self.process_with_result(segment, projection)[0]

    def process_with_result(self, segment: Segment, projection: UtmProjection):
        """As process(), also returning the detector's result (plots and studies want it)."""
        # (c) here: the bench (agent.lab.bench.stage_times) swaps occupancy.detect_segment
        from agent.car.detect.occupancy import detect_segment

        map_utm = self._stall_map_utm(projection)
        priors = self.memory.priors_for(segment, self.detect_params.registration)
        result = detect_segment(
            segment, self.vehicle, map_utm, self.detect_params, priors, self.mean_shift
        )
        self.memory.update(segment, result)
        msg = build_message(
            self.vehicle.vehicle_id, self._seq_source(), segment, result, projection
        )
        return msg, result

    def _stall_map_utm(self, projection: UtmProjection):
        if self.stall_map is None:
            return None
        if self._map_epsg != projection.epsg:
            self._map_utm = self.stall_map.to_utm(projection)
            self._map_epsg = projection.epsg
        return self._map_utm


class Pipeline:
    """FrontEnd and SegmentProcessor run inline: the driver (agent.car.driver) feeds the
    front end, and the segments it hands back become messages here."""

    def __init__(
        self,
        vehicle: VehicleConfig,
        stall_map=None,
        detect_params=None,
        emit: Callable[[dict], None] | None = None,
        seq_start: int = 1,
        projection: UtmProjection | None = None,
        keep_results: bool = False,
        mean_shift=None,
        seq_source: Callable[[], int] | None = None,
    ):
        self.front = FrontEnd(vehicle, projection)
        self.processor = SegmentProcessor(
            vehicle,
            stall_map,
            detect_params,
            seq_start,
            seq_source=seq_source,
            mean_shift=mean_shift,
        )
        self.emit = emit
        self.keep_results = keep_results
        self.results: list[tuple[Segment, object, dict]] = []

    def process(self, segments: list[Segment]) -> list[dict]:
        """The closed segments' messages (a segment before any fix cannot be placed)."""
        out = []
        for seg in segments:
            if self.front.projection is None:
                continue  # no fix ever came: nothing can be placed
            if self.keep_results:
                msg, result = self.processor.process_with_result(seg, self.front.projection)
                self.results.append((seg, result, msg))
            else:
                msg = self.processor.process(seg, self.front.projection)
            if self.emit is not None:
                self.emit(msg)
            out.append(msg)
        return out
