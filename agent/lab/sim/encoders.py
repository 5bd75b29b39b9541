"""The simulated radar reports on other vendors' buses: encoded through their real DBCs.

agent.lab.sim.canbus writes the Continental object list. Here the same reports (the same
cycles, the same objects) are written as a ``generic`` radar (one object per frame:
Toyota's TRACK_A, the Delphi ESR's Target messages) or as the Mando corner radars' CAN FD
point lists, as the vehicle file's profile describes them, so that a trip in another
format is the same trip and its score can be compared with the Continental one's.

Every frame is encoded by cantools from the DBC with ``strict=True`` (a value outside a
signal's range is an error, not a silent wrap): the project's own bit packing is what is
under test on the reading side, so it is not used on the writing side. Each value is first
clipped into its signal's range, as the radar itself would saturate (the ESR's lateral rate
ends at +-8 m/s). What the format cannot carry is lost as it would be on the car: the
objects beyond a sensor's slots (the nearest are kept), DynProp, the quality fields, the
parts of the velocity that the radar does not measure.

Each sensor's channel (``[[radar.sensors]] channel``) is its own bus: its frames queue only
behind its own. Classic buses run at 500 kbit/s; CAN FD ones at 500 kbit/s with the data
phase at 2 Mbit/s (bit-rate switch).
"""

from __future__ import annotations

import binascii
import math
from collections.abc import Callable

import numpy as np

from agent.car.radar.decoder import CRC16_INIT
from agent.car.radar.profile import GENERIC, POINTS, POINTS_PER_FRAME, RadarProfile, RadarSetup
from agent.lab.sim.canbus import BusParams, Frames
from agent.lab.sim.radar_model import RadarCycles, RadarReports
from agent.model.vehicle import VehicleConfig

ARBITRATION_BPS = 500_000.0
FD_DATA_BPS = 2_000_000.0
_STUFFING = 1.1  # about one stuff bit per ten on typical payloads
_PROB_CLASS_VALUE = np.array([0.0, 0.125, 0.375, 0.625, 0.825, 0.945, 0.9945, 0.9995])


def frame_time_s(length: np.ndarray, fd: np.ndarray) -> np.ndarray:
    """Time on the wire of frames of ``length`` bytes (classic, or CAN FD with BRS)."""
    length = np.asarray(length, float)
    classic = (47 + 8 * length) * _STUFFING / ARBITRATION_BPS
    # FD: SOF, 11-bit id, control up to BRS and the ACK/EOF at the nominal rate; the
    # rest (ESI, DLC, data, the 17/21-bit CRC and its stuff bits) at the data rate.
    crc = np.where(length > 16, 21, 17)
    fd_t = 30 / ARBITRATION_BPS + (5 + 8 * length + crc + 6) * _STUFFING / FD_DATA_BPS
    return np.where(fd, fd_t, classic)


class _Encoder:
    """cantools' strict encoding of one message, with every value clipped into range."""

    def __init__(self, msg):
        self.msg = msg
        # (name, lo, hi, scale, offset, an integer signal, default value)
        self.signals = []
        for sig in msg.signals:
            lo = float(sig.minimum) if sig.minimum is not None else -math.inf
            hi = float(sig.maximum) if sig.maximum is not None else math.inf
            lo, hi = min(lo, hi), max(lo, hi)
            scale, offset = float(sig.scale), float(sig.offset)
            integer = scale == 1.0 and offset == 0.0 and not sig.is_float
            self.signals.append((sig.name, lo, hi, scale, offset, integer, min(max(0.0, lo), hi)))
        self._cache: dict[tuple, bytes] = {}

    def encode(self, values: dict[str, float]) -> bytes:
        data = {}
        for name, lo, hi, scale, offset, integer, default in self.signals:
            v = min(max(float(values.get(name, default)), lo), hi)
            # On the signal's grid, and inside its range after rounding.
            raw = round((v - offset) / scale)
            v = raw * scale + offset
            if v > hi + 1e-12:
                v -= scale
            elif v < lo - 1e-12:
                v += scale
            data[name] = int(round(v)) if integer else v
        return bytes(self.msg.encode(data, scaling=True, padding=False, strict=True))

    def encode_cached(self, values: dict[str, float]) -> bytes:
        key = tuple(sorted(values.items()))
        if key not in self._cache:
            self._cache[key] = self.encode(values)
        return self._cache[key]


def vendor_frames(
    vehicle: VehicleConfig,
    setup: RadarSetup,
    cycles: RadarCycles,
    reports: RadarReports,
    host_offset_s: float,
    rng: np.random.Generator,
    params: BusParams | None = None,
) -> Frames:
    """All frames of the trip in the vehicle file's radar format, sorted by receive time."""
    P = params or BusParams()
    channel_of = {s.id: (s.channel or "can0") for s in vehicle.sensors}
    names = tuple(sorted(set(channel_of.values())))
    t_first = (
        cycles.t_meas + P.processing_s + rng.normal(0, P.processing_jitter_s, cycles.t_meas.size)
    )
    n_obj = cycles.n_objects.astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(n_obj)[:-1]])
    rows = []  # (t ready, order key, channel, can id, payload, fd)
    for bus in setup.buses:
        sensors = set(bus.sensor_ids)
        encode: Callable = _generic_cycle if bus.kind == GENERIC else _points_cycle
        if bus.kind not in (GENERIC, POINTS):
            raise ValueError(f"profile '{bus.kind}' is written by agent.lab.sim.canbus")
        enc = _Encoders(bus)
        fd = bus.needs_fd
        for ci in np.flatnonzero(np.isin(cycles.sensor, list(sensors))).tolist():
            s = int(cycles.sensor[ci])
            objs = reports.take(slice(int(starts[ci]), int(starts[ci] + n_obj[ci])))
            ch = names.index(channel_of[s])
            for k, (cid, payload) in enumerate(encode(bus, enc, s, int(ci), objs)):
                rows.append((t_first[ci], ci * 1000 + k, ch, cid, payload, fd))
    if not rows:
        return Frames(np.empty(0), np.empty(0, np.int64), np.empty(0, np.int64),
                      np.zeros((0, 8), np.uint8), channels=names)  # fmt: skip
    t_nom = np.array([r[0] for r in rows])
    key = np.array([r[1] for r in rows], np.int64)
    chan = np.array([r[2] for r in rows], np.int64)
    can_id = np.array([r[3] for r in rows], np.int64)
    dlc = np.array([len(r[4]) for r in rows], np.int64)
    fd = np.array([r[5] for r in rows], bool)
    width = 64 if dlc.max() > 8 else 8
    pad = bytes(width)
    data = np.frombuffer(b"".join(r[4] + pad[len(r[4]) :] for r in rows), np.uint8)
    data = data.reshape(len(rows), width)
    order = np.lexsort((key, t_nom))
    t_nom, chan, can_id, dlc, fd, data = (
        t_nom[order], chan[order], can_id[order], dlc[order], fd[order], data[order]
    )  # fmt: skip
    # Each bus on its own: a frame starts when it is ready and its bus is free.
    t_rx = np.empty_like(t_nom)
    dur = frame_time_s(dlc, fd)
    for c in range(len(names)):
        sel = np.flatnonzero(chan == c)
        if not sel.size:
            continue
        cum = np.concatenate([[0.0], np.cumsum(dur[sel])[:-1]])
        start = np.maximum.accumulate(t_nom[sel] - cum) + cum
        t_rx[sel] = start + dur[sel]
    t_rx = t_rx + host_offset_s + rng.uniform(0, P.host_jitter_s, t_rx.size)
    order = np.argsort(t_rx, kind="stable")
    return Frames(
        t_rx[order], can_id[order], dlc[order], data[order], chan[order], names, fd[order]
    )


class _Encoders:
    """One strict encoder per message the bus sends."""

    def __init__(self, bus: RadarProfile):
        self.db = bus.db
        self._enc: dict[str, _Encoder] = {}

    def __call__(self, name: str) -> _Encoder:
        if name not in self._enc:
            self._enc[name] = _Encoder(self.db.get_message_by_name(name))
        return self._enc[name]


def _generic_cycle(bus: RadarProfile, enc: _Encoders, sensor: int, ci: int, objs: RadarReports):
    """The frames of one cycle of a one-object-per-frame radar: every slot, in slot order
    (the empty ones marked invalid), each followed by its quality frame."""
    g = bus.generic
    slots = [m for m in bus.objects if m.sensor == sensor]
    n = min(len(objs), len(slots))  # the nearest first: the sensor keeps those
    x, y = objs.dist_long_m[:n], objs.dist_lat_m[:n]
    vx, vy = objs.vrel_long_mps[:n], objs.vrel_lat_mps[:n]
    r = np.hypot(x, y)
    a = np.arctan2(y, x)
    with np.errstate(invalid="ignore", divide="ignore"):
        rr = np.where(r > 0, (vx * x + vy * y) / r, 0.0)
    tg = -vx * np.sin(a) + vy * np.cos(a)
    phys: dict[str, np.ndarray] = {}
    if g.x is not None:
        phys[g.x], phys[g.y] = x, y * g.y_sign
    else:
        az = a * g.y_sign
        phys[g.range], phys[g.azimuth] = r, (az if g.azimuth_rad else np.degrees(az))
    for sig, v in (
        (g.vx, vx),
        (g.vy, vy * g.y_sign),
        (g.range_rate, rr),
        (g.lat_rate, tg * g.y_sign),
    ):
        if sig is not None:
            phys[sig] = v
    if g.rcs is not None:
        phys[g.rcs] = objs.rcs_dbsm[:n]
    if g.id is not None:
        phys[g.id] = objs.obj_id[:n].astype(float)
    prob = _PROB_CLASS_VALUE[np.clip(objs.prob_exist[:n].astype(int), 0, 7)]
    counter = {"COUNTER": float(ci % 256)}
    out = []
    for i, m in enumerate(slots):
        e = enc(m.layout.name)
        if i < n:
            vals = {k: float(v[i]) for k, v in phys.items()}
            if g.valid is not None:
                vals[g.valid] = float(g.a_valid_value())
            out.append((m.can_id, e.encode({**counter, **vals})))
        elif g.valid is not None:
            vals = {g.valid: float(g.an_invalid_value())}
            out.append((m.can_id, e.encode_cached(vals)))
        else:
            break
        if m.quality_id is not None:
            q = enc(m.quality_layout.name)
            if i < n:
                out.append((m.quality_id, q.encode({g.prob_exist: prob[i] * g.prob_exist_max})))
            else:
                out.append((m.quality_id, q.encode_cached({g.prob_exist: 0.0})))
    return out


def _points_cycle(bus: RadarProfile, enc: _Encoders, sensor: int, ci: int, objs: RadarReports):
    """One cycle of a Mando corner radar: the metadata frame with the point count, five
    points a frame, and the CRC frame over the two."""
    grp = next(g for g in bus.points if g.sensor == sensor)
    db = bus.db
    n = min(len(objs), 13 * POINTS_PER_FRAME)
    x, y = objs.dist_long_m[:n], objs.dist_lat_m[:n]
    vx, vy = objs.vrel_long_mps[:n], objs.vrel_lat_mps[:n]
    r = np.hypot(x, y)
    az = np.arctan2(y, x) * bus.y_sign
    with np.errstate(invalid="ignore", divide="ignore"):
        rr = np.where(r > 0, (vx * x + vy * y) / r, 0.0)
    meta_name = db.get_message_by_frame_id(grp.meta_id & 0x1FFFFFFF).name
    crc_name = db.get_message_by_frame_id(grp.crc_id & 0x1FFFFFFF).name
    meta = enc(meta_name).encode({"RADAR_POINT_COUNT": float(n)})
    frames = [(grp.meta_id, meta)]
    for k in range((n + POINTS_PER_FRAME - 1) // POINTS_PER_FRAME):
        vals = {"MESSAGE_ID": float(k + 1), "LAYOUT_ID": 0.0}
        for j in range(POINTS_PER_FRAME):
            i = k * POINTS_PER_FRAME + j
            if i >= n:
                break  # the last frame's empty places: zeros
            vals[f"POINT_{j + 1}_DISTANCE"] = float(r[i])
            vals[f"POINT_{j + 1}_AZIMUTH"] = float(az[i])
            vals[f"POINT_{j + 1}_REL_VELOCITY"] = float(rr[i])
        frames.append((grp.points_id, enc(grp.name).encode(vals)))
    crc = binascii.crc_hqx(b"".join(p for _, p in frames), CRC16_INIT)
    frames.append((grp.crc_id, enc(crc_name).encode({"CRC16": float(crc)})))
    return frames
