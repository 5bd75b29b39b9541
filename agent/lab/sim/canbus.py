"""The radar CAN bus of the probe: the object lists and the other traffic as timed frames.

What a candump of a real ARS/SRR bus shows (compare tests/data/ars408/candump.log):

* per sensor cycle, Obj_0_Status, then one Obj_1_General per object (nearest first), then
  the Obj_2_Quality frames, then the Obj_3_Extended frames (when enabled), sent ~1 ms after
  the measurement ends;
* the vehicle's SpeedInformation / YawRateInformation inputs to each sensor at 20 Hz (the
  sensor needs them to tell stationary from moving objects);
* each sensor's RadarState and VersionID at 1 Hz.

Frames are encoded through the project's DBC (vectorized with agent.car.radar.bitfields, whole
trip at once). The six sensors share one 500 kbit/s bus, so their bursts interleave and a
frame waits for the one before it: the receive time is when the frame's last bit is on
the wire (with the bit-stuffing overhead), on the host's clock, plus the driver's small
timestamp jitter. When the sensors name their channels (the dense scene: 30-60 objects a
cycle fill a bus each), every sensor's frames queue on its own bus.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.car.radar.bitfields import MessageLayout
from agent.car.radar.profile import default_dbc_path, load_dbc
from agent.lab.sim.radar_model import RadarCycles, RadarReports

BITRATE = 500_000.0
_FRAME_BITS_FIXED = 47  # SOF, 11-bit id, control, CRC, ACK, EOF, interframe space


@dataclass
class BusParams:
    processing_s: float = 0.0010  # measurement end -> first frame on the bus
    processing_jitter_s: float = 0.0002
    extended: bool = True  # send Obj_3_Extended frames
    quality: bool = True
    vehicle_period_s: float = 0.050  # SpeedInformation / YawRateInformation
    host_jitter_s: float = 0.00002
    drop_prob: float = 0.0  # frames lost by the receiver (overrun); 0 = none


@dataclass
class Frames:
    t: np.ndarray  # float64, host receive time
    can_id: np.ndarray  # int64
    dlc: np.ndarray  # int64
    data: np.ndarray  # uint8 [n, 8] ([n, 64] with CAN FD frames)
    channel: np.ndarray | None = None  # int64 index into channels; None: all on channels[0]
    channels: tuple[str, ...] = ("can0",)
    fd: np.ndarray | None = None  # bool, CAN FD frames; None: all classic

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def iface(self) -> str | np.ndarray:
        """The interface name of every frame (one name when they share one)."""
        if self.channel is None or len(self.channels) == 1:
            return self.channels[0]
        return np.array(self.channels, dtype=object)[self.channel]


class _Db:
    def __init__(self, dbc_path=None):
        self.db = load_dbc(dbc_path or default_dbc_path())
        self._lay: dict[str, MessageLayout] = {}

    def layout(self, name: str) -> MessageLayout | None:
        if name not in self._lay:
            try:
                msg = self.db.get_message_by_name(name)
            except KeyError:
                return None
            self._lay[name] = MessageLayout.from_message(msg)
        return self._lay[name]


def _frame_time_s(dlc: np.ndarray) -> np.ndarray:
    # Stuff bits: about one per five bits of the stuffed region, ~10 % on typical payloads.
    return (_FRAME_BITS_FIXED + 8 * dlc) * 1.1 / BITRATE


def build_frames(
    cycles: RadarCycles,
    reports: RadarReports,
    ego_t: np.ndarray,
    ego_speed_mps: np.ndarray,
    ego_yaw_rate_rps: np.ndarray,
    t_start: float,
    t_end: float,
    host_offset_s: float,
    rng: np.random.Generator,
    params: BusParams | None = None,
    dbc_path=None,
    channel_of: dict[int, str] | None = None,
) -> Frames:
    """All frames of the trip, sorted by receive time (host clock = UTC + host_offset_s).
    ``channel_of``: each sensor's bus (None: one bus for all)."""
    P = params or BusParams()
    D = _Db(dbc_path)
    sensors = np.unique(cycles.sensor)
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    # (t_nominal, order key, can_id, dlc, data); part_sensor: the sensor of each part
    part_sensor: list[int] = []
    t_first = (
        cycles.t_meas + P.processing_s + rng.normal(0, P.processing_jitter_s, cycles.t_meas.size)
    )
    n_obj = cycles.n_objects.astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(n_obj)[:-1]])
    rank = np.arange(len(reports)) - starts[reports.cycle]
    kinds = [("Obj_1_General", 1)]
    if P.quality:
        kinds.append(("Obj_2_Quality", 2))
    if P.extended:
        kinds.append(("Obj_3_Extended", 3))
    for s in sensors:
        cmask = cycles.sensor == s
        ci = np.flatnonzero(cmask)
        lay = D.layout(f"Obj_0_Status_S{s}")
        raw = {"NofObjects": n_obj[ci], "MeasCounter": cycles.meas_counter[ci]}
        if "InterfaceVersion" in lay:
            raw["InterfaceVersion"] = np.ones(ci.size, np.int64)
        data = lay.pack_raw(raw, ci.size)
        part_sensor.append(int(s))
        parts.append(
            (
                t_first[ci],
                ci * 1000,
                np.full(ci.size, lay.can_id),
                np.full(ci.size, lay.length),
                data,
            )
        )
        ri = np.flatnonzero(cmask[reports.cycle])
        if ri.size == 0:
            continue
        rc = reports.cycle[ri]
        for block, (name, _k) in enumerate(kinds):
            lay = D.layout(f"{name}_S{s}")
            if lay is None:
                continue
            data = lay.pack(_fields(name, reports, ri), ri.size)
            # The frame's place in its cycle: status first, then block by block.
            j = 1 + block * n_obj[rc] + rank[ri]
            part_sensor.append(int(s))
            parts.append(
                (
                    t_first[rc],
                    rc * 1000 + j,
                    np.full(ri.size, lay.can_id),
                    np.full(ri.size, lay.length),
                    data,
                )
            )
    # Vehicle inputs to every sensor at 20 Hz, and each sensor's state at 1 Hz.
    tv = np.arange(t_start + rng.uniform(0, P.vehicle_period_s), t_end, P.vehicle_period_s)
    v = np.interp(tv, ego_t, ego_speed_mps) + rng.normal(0, 0.01, tv.size)
    yaw = np.degrees(np.interp(tv, ego_t, ego_yaw_rate_rps)) + 0.15 + rng.normal(0, 0.08, tv.size)
    direction = np.where(np.abs(v) < 0.05, 0, 1)  # 0 standstill, 1 forward
    base_key = 10**12  # after the radar frames when the times tie
    for k, s in enumerate(sensors):
        lay_y = D.layout(f"YawRateInformation_S{s}")
        lay_v = D.layout(f"SpeedInformation_S{s}")
        # The gateway sends the two inputs back to back, yaw rate first (as in the corpus).
        for m, (lay, phys) in enumerate(((lay_y, {"YawRate": yaw}), (lay_v, {"Speed": np.abs(v)}))):
            if lay is None:
                continue
            data = lay.pack(phys, tv.size)
            if "SpeedDirection" in lay:
                data = data | lay.pack_raw({"SpeedDirection": direction}, tv.size)
            part_sensor.append(int(s))
            parts.append(
                (
                    tv + k * 0.0006 + m * 0.0003,
                    base_key + np.arange(tv.size),
                    np.full(tv.size, lay.can_id),
                    np.full(tv.size, lay.length),
                    data,
                )
            )
        ts = np.arange(t_start + rng.uniform(0, 1.0), t_end, 1.0)
        lay = D.layout(f"RadarState_S{s}")
        if lay is not None:
            vals = {
                "NVMReadStatus": 1,
                "MaxDistanceCfg": 100,
                "SortIndex": 1,
                "SensorID": int(s) & 7,
                "OutputTypeCfg": 1,
                "SendQualityCfg": int(P.quality),
                "SendExtInfoCfg": int(P.extended),
            }
            data = lay.pack({k2: v2 for k2, v2 in vals.items() if k2 in lay}, ts.size)
            part_sensor.append(int(s))
            parts.append(
                (
                    ts,
                    base_key + np.arange(ts.size),
                    np.full(ts.size, lay.can_id),
                    np.full(ts.size, lay.length),
                    data,
                )
            )
        lay = D.layout(f"VersionID_S{s}")
        if lay is not None:
            vals = {"MajorRelease": 4, "MinorRelease": 30, "PatchLevel": 1}
            data = lay.pack({k2: v2 for k2, v2 in vals.items() if k2 in lay}, ts.size)
            part_sensor.append(int(s))
            parts.append(
                (
                    ts + 0.001,
                    base_key + np.arange(ts.size),
                    np.full(ts.size, lay.can_id),
                    np.full(ts.size, lay.length),
                    data,
                )
            )
    t_nom = np.concatenate([p[0] for p in parts])
    key = np.concatenate([p[1] for p in parts])
    can_id = np.concatenate([p[2] for p in parts]).astype(np.int64)
    dlc = np.concatenate([p[3] for p in parts]).astype(np.int64)
    data = np.concatenate([p[4] for p in parts])
    names: tuple[str, ...] = ("can0",)
    chan = np.zeros(t_nom.size, np.int64)
    if channel_of:
        names = tuple(sorted(set(channel_of.values())))
        code = [names.index(channel_of[s]) for s in part_sensor]
        chan = np.concatenate([np.full(p[0].size, c) for p, c in zip(parts, code, strict=True)])
    order = np.lexsort((key, t_nom))
    t_nom, can_id, dlc, data, chan = (
        t_nom[order], can_id[order], dlc[order], data[order], chan[order]
    )  # fmt: skip
    # Each bus: a frame starts when it is ready and the bus is free. With c = the cumulative
    # duration before frame i, start_i - c_i = max over j <= i of (ready_j - c_j).
    dur = _frame_time_s(dlc)
    jitter = rng.uniform(0, P.host_jitter_s, t_nom.size)
    t_rx = np.empty(t_nom.size)
    for b in range(len(names)):
        on = np.flatnonzero(chan == b)
        c = np.concatenate([[0.0], np.cumsum(dur[on])[:-1]])
        start = np.maximum.accumulate(t_nom[on] - c) + c
        t_rx[on] = np.maximum.accumulate(start + dur[on] + host_offset_s + jitter[on])
    if len(names) > 1:  # the buses' frames as the host receives them, in time order
        order = np.argsort(t_rx, kind="stable")
        t_rx, can_id, dlc, data, chan = (
            t_rx[order], can_id[order], dlc[order], data[order], chan[order]
        )  # fmt: skip
    # Zero the payload bytes beyond each frame's DLC (the DBC lengths are < 8 for some).
    data = np.where(np.arange(8)[None, :] < dlc[:, None], data, 0).astype(np.uint8)
    if P.drop_prob > 0:
        keep = rng.random(t_rx.size) >= P.drop_prob
        t_rx, can_id, dlc, data, chan = (
            t_rx[keep], can_id[keep], dlc[keep], data[keep], chan[keep]
        )  # fmt: skip
    if len(names) == 1:
        return Frames(t_rx, can_id, dlc, data, channels=names)
    return Frames(t_rx, can_id, dlc, data, channel=chan, channels=names)


def _fields(name: str, r: RadarReports, i: np.ndarray) -> dict[str, np.ndarray]:
    if name == "Obj_1_General":
        return {
            "ID": r.obj_id[i],
            "DistLong": r.dist_long_m[i],
            "DistLat": r.dist_lat_m[i],
            "VrelLong": r.vrel_long_mps[i],
            "VrelLat": r.vrel_lat_mps[i],
            "DynProp": r.dyn_prop[i],
            "RCS": r.rcs_dbsm[i],
        }
    if name == "Obj_2_Quality":
        return {
            "ID": r.obj_id[i],
            "DistLong_rms": r.dist_long_rms[i],
            "DistLat_rms": r.dist_lat_rms[i],
            "VrelLong_rms": r.vrel_long_rms[i],
            "VrelLat_rms": r.vrel_lat_rms[i],
            "ArelLong_rms": r.arel_long_rms[i],
            "ArelLat_rms": r.arel_lat_rms[i],
            "Orientation_rms": r.orientation_rms[i],
            "MeasState": r.meas_state[i],
            "ProbOfExist": r.prob_exist[i],
        }
    return {
        "ID": r.obj_id[i],
        "ArelLong": r.arel_long_mps2[i],
        "ArelLat": r.arel_lat_mps2[i],
        "Class": r.obj_class[i],
        "OrientationAngle": r.orientation_deg[i],
        "Length": r.length_m[i],
        "Width": r.width_m[i],
    }
