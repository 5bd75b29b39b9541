"""CAN frames -> radar detections, one measurement cycle at a time.

``RadarDecoder(profile).push(batch)`` takes frames in receive order, in batches of any size
(a live source pushes one frame at a time, a replay 65536), and returns the detections of the
cycles that the frames so far have completed; ``flush()`` returns those of the cycles still
open at the end of the input. The result is a function of the frame sequence only, never of
how it was cut into batches: a cycle closes at a frame (the next Obj_0_Status of its sensor,
or the first frame past its timeout), never at a batch boundary.

Continental object list (profile ``conti-ars-srr``)
    A cycle opens at an Obj_0_Status frame; the sensor's Obj_1_General frames that follow
    are its objects; Obj_2_Quality frames are joined to them by object ID within the cycle
    (prob_exist: the midpoint of the ProbOfExist class, see agent.car.radar.profile). It closes
    at the sensor's next Obj_0_Status (the only frame that tells for sure that no more
    Quality/Extended frames come: they are optional and follow the Generals), or at the first
    frame (of any id) whose time differs from the status frame's by more than
    ``cycle_timeout_s`` (a sensor that fell silent; a host clock stepped back or forth).
    Its object frames after that are counted as late and dropped. Detection time: the
    Obj_0_Status frame's receive time.

    A cycle with fewer Obj_1_General frames than its NofObjects lost frames on the bus: its
    objects are kept (each General frame carries a complete object, so the others are still
    right) and the cycle is counted as skipped ("short cycle"). With more than NofObjects the
    Obj_0_Status of the next cycle was most likely lost, so the frames past NofObjects belong
    to a later measurement and would get the wrong time: the first NofObjects are kept, the
    rest dropped, and the cycle counted ("long cycle").

Generic profiles (one object per frame, no status frame)
    A cycle is a burst of one sensor's object frames: it ends at the first frame of any id
    whose time differs by more than ``cycle_gap_s`` from the sensor's last object frame.
    Detection time: the first frame's receive time. Frames of empty slots (``valid_signal``)
    take part in the timing of the cycle and nothing else: they are dropped before any
    per-object work, so a radar that sends every slot every cycle costs little more than
    one that sends only its objects. Quality frames are joined to the object of their slot
    in the same cycle.

Point profiles (``mando-corner``)
    A cycle opens at a sensor's metadata frame and closes at its CRC frame; its point
    frames are the ones between. The CRC-16 is checked over the metadata and point frames'
    payloads; a cycle whose CRC fails, that is cut short by the next metadata frame or by
    ``cycle_timeout_s`` without its CRC frame, is dropped and counted. Points past the
    metadata's count (the last frame's empty places) are skipped. Detection time: the
    metadata frame's receive time.

Time limits compare a frame's time with the reference in both directions and never use a
running maximum, so a clock step (NTP) costs at most the cycle open at that moment.

Several buses (``BusDecoders``, the sensors naming their channels): one decoder for all,
each frame keyed by its bus and id, so the same id on two buses is two sensors' message;
a sensor's cycles are closed and timed by the frames of its own bus only, since each bus
has its own reader live and their frames need not come in time order.

Never raises for bad frames: unknown ids, short DLCs, object frames with no open cycle, late
frames and inconsistent cycles are counted in ``skips`` (SkipCounter) by reason.

Ids are matched as FrameBatch ids (agent.car.can_frames): a 29-bit frame carries CAN_EFF_FLAG and
so never matches an 11-bit DBC message of the same number (another ECU's extended 0x0000060A
is an unknown id, not an Obj_0_Status); an extended DBC message matches only 29-bit frames.
"""

from __future__ import annotations

import binascii
import functools
from dataclasses import dataclass, fields

import numpy as np

from agent.car.can_frames import CAN_EFF_FLAG, FrameBatch, format_key
from agent.car.radar.bitfields import MessageLayout
from agent.car.radar.detections import DYNPROP_UNKNOWN, Detections
from agent.car.radar.profile import (
    CONTI,
    CONTI_MESSAGES,
    GENERIC,
    KIND_CHECKSUM,
    KIND_EXTENDED,
    KIND_GENERAL,
    KIND_QUALITY,
    KIND_STATUS,
    POINT_SIGNALS,
    POINTS,
    POINTS_PER_FRAME,
    RadarProfile,
    RadarSetup,
    merge_buses,
    prob_exist_from_class,
)
from agent.model.errors import SkipCounter

_NONE = np.iinfo(np.int64).max  # "no position": a cycle that is not closed yet

R_UNKNOWN = "unknown CAN id"
R_OTHER_SENSOR = "object frame of a sensor not in the vehicle file"
R_DLC = "frame too short for its message (DLC)"
R_NO_CYCLE = "object frame without an open cycle (no Obj_0_Status before it)"
R_LATE = "object frame after its cycle timed out"
R_SHORT = "short cycle: fewer Obj_1_General frames than NofObjects (objects kept)"
R_LONG = "long cycle: more Obj_1_General frames than NofObjects (extra frames dropped)"
R_UNMATCHED = {
    KIND_QUALITY: "Obj_2_Quality frame without its Obj_1_General in the cycle",
    KIND_EXTENDED: "Obj_3_Extended frame without its Obj_1_General in the cycle",
}
R_CRC = "point cycle whose CRC-16 failed (dropped)"
R_NO_CRC = "point cycle without its CRC frame (dropped)"
R_POINTS_NO_CYCLE = "point or CRC frame without its metadata frame"
R_AFTER_CRC = "point frame after its cycle's CRC frame"
R_CHANNEL = "frame on a CAN channel that no [[radar.sensors]] names"
R_MERGED = (
    "frame of another CAN channel read as the same bus (sensors of different buses merge: "
    "name each [[radar.sensors]] channel)"
)
# The CRC-16/CCITT of the Mando point cycles starts from this (binascii.crc_hqx's
# polynomial is CCITT's 0x1021, unreflected, no final xor).
CRC16_INIT = 0xFFFF


@dataclass
class _Rows:
    """Accepted object frames (of open cycles, or being assembled) as parallel arrays."""

    pos: np.ndarray  # int64, the frame's index in the whole input
    t: np.ndarray  # float64
    kind: np.ndarray  # int8 KIND_* (generic: always KIND_GENERAL)
    sensor: np.ndarray  # int16
    slot: np.ndarray  # int32, generic: index into profile.objects; points: into .points
    data: np.ndarray  # uint8 [n, 8] (CAN FD profiles: [n, 64])
    key: np.ndarray  # int64, the cycle: position of its first frame (conti: its status)

    @staticmethod
    def empty(width: int = 8) -> _Rows:
        return _Rows(
            np.empty(0, np.int64),
            np.empty(0),
            np.empty(0, np.int8),
            np.empty(0, np.int16),
            np.empty(0, np.int32),
            np.empty((0, width), np.uint8),
            np.empty(0, np.int64),
        )

    def __len__(self) -> int:
        return int(self.pos.shape[0])

    def take(self, idx) -> _Rows:
        return _Rows(*(getattr(self, name)[idx] for name in _ROW_FIELDS))

    @staticmethod
    def concat(parts: list[_Rows]) -> _Rows:
        parts = [p for p in parts if len(p)]
        if not parts:
            return _Rows.empty()
        if len(parts) == 1:
            return parts[0]
        return _Rows(*(np.concatenate([getattr(p, name) for p in parts]) for name in _ROW_FIELDS))


_ROW_FIELDS = tuple(f.name for f in fields(_Rows))


@dataclass(slots=True)  # one per measurement cycle: ~100 a second
class _Cycle:
    key: int  # position of the frame that opened it
    sensor: int
    t: float  # the cycle's time
    nof: int  # NofObjects (conti), -1 (generic)
    meas: int  # MeasCounter (conti), -1 (generic)
    t_ref: float  # a frame with |t - t_ref| > limit ends the cycle (conti: t; generic: last)
    limit: float
    close_pos: int = _NONE
    crc_closed: bool = False  # points: closed by its CRC frame (else dropped)


def _where(t: float, can_id: int) -> str:
    ext = " (29-bit)" if can_id & CAN_EFF_FLAG else ""
    return f"t={t:.6f} id=0x{format_key(can_id)}{ext}"


def _where_s(t: float, sensor: int) -> str:
    return f"t={t:.6f} sensor {sensor}"


def _layout_groups(layouts: list) -> tuple[np.ndarray, list[MessageLayout]]:
    """(group of each layout, one layout per group): layouts with the same signals at the
    same bits (TRACK_A_0 .. TRACK_A_15: only the id differs) are decoded together. None
    (no such message) is group 0 of nothing."""
    group = np.zeros(len(layouts), np.int32)
    uniq: list[MessageLayout] = []
    for i, lay in enumerate(layouts):
        if lay is None:
            continue
        for gi, u in enumerate(uniq):
            if u.fields == lay.fields:
                group[i] = gi
                break
        else:
            group[i] = len(uniq)
            uniq.append(lay)
    return group, uniq


def unsaturated(field, values: np.ndarray) -> np.ndarray:
    """A velocity signal's values, nan where they sit at the end of the signal's range: a
    saturated reading is a bound, not a measurement (the ESR's lateral rate ends at 8 m/s,
    less than a side radar sees at 20 mph), and taken as a value it would make a parked car
    look moving. The other component, if any, is still used."""
    lo, hi = _bounds(field)
    return np.where((values <= lo) | (values >= hi), np.nan, values)


@functools.lru_cache(maxsize=256)
def _bounds(field) -> tuple[float, float]:
    """The values at which a signal is saturated: within half a step of the ends of what
    its bits hold and its DBC range allows."""
    ends = field.to_physical(np.array([field.raw_min, field.raw_max]))
    lo, hi = float(ends.min()), float(ends.max())
    if field.minimum is not None and field.maximum is not None and field.maximum > field.minimum:
        lo, hi = max(lo, field.minimum), min(hi, field.maximum)
    half = 0.5 * abs(field.scale)
    return lo + half, hi - half


def _fit(data: np.ndarray, width: int) -> np.ndarray:
    """Payload rows cut or zero-padded to ``width`` bytes."""
    if data.shape[1] == width:
        return data
    if data.shape[1] > width:
        return data[:, :width]
    out = np.zeros((data.shape[0], width), np.uint8)
    out[:, : data.shape[1]] = data
    return out


class RadarDecoder:
    """Assembles measurement cycles from CAN frames; see the module docstring."""

    def __init__(self, profile: RadarProfile, record_cycles: bool = False):
        self.profile = profile
        self.skips = SkipCounter()
        self.cycles = 0  # closed cycles, empty ones included
        # With record_cycles, one row per closed cycle: (t, sensor, meas_counter, nof_objects,
        # n_general) where n_general counts every Obj_1_General frame received for it.
        self.record_cycles = record_cycles
        self.cycle_records: list[np.ndarray] = []
        self._conti = profile.kind == CONTI
        self._points = profile.kind == POINTS
        self._width = profile.width
        self._nframes = 0
        self._open: dict[int, _Cycle] = {}
        self._carry = _Rows.empty(self._width)
        # Conti object frames that cannot close anything yet: assigned to their cycles later,
        # which gives the same result and keeps 1-frame pushes cheap.
        self._pending: list[_Rows] = []
        self._timed_out: set[int] = set()  # conti sensors whose last cycle timed out
        self._build_lookup()

    # --- id lookup ------------------------------------------------------------------------

    def _build_lookup(self) -> None:
        p = self.profile
        # Several buses (a merged profile, see agent.car.radar.profile.merge_buses): the same id
        # on two buses is two messages; every id is keyed by (bus, id).
        self._bus_of = dict(p.bus_of_sensor)
        self._multi = len(set(self._bus_of.values())) > 1
        self._fbus = np.zeros(0, np.int64)  # the bus of each frame of the current push
        rows = []  # (can_id, kind, sensor, slot, min_dlc, configured)
        if self._conti:
            for s, per in p.conti.items():
                for kind, (cid, lay) in per.items():
                    rows.append((cid, kind, s, 0, lay.min_dlc, 1, self._bus_of.get(s, 0)))
            # Other sensors' object lists: recognised, so that they are counted by name.
            configured = {
                self._key(s, cid) for s, per in p.conti.items() for cid, _ in per.values()
            }
            for bus in sorted(set(self._bus_of.values()) | {0}):
                for s in range(8):
                    for _name, base, _names in CONTI_MESSAGES.values():
                        if (bus << 32 | (base + 0x10 * s)) not in configured:
                            rows.append((base + 0x10 * s, KIND_STATUS, s, 0, 0, 0, bus))
        elif self._points:
            for i, g in enumerate(p.points):
                b = self._bus_of.get(g.sensor, 0)
                rows.append((g.meta_id, KIND_STATUS, g.sensor, i, g.meta_layout.min_dlc, 1, b))
                rows.append((g.points_id, KIND_GENERAL, g.sensor, i, g.points_layout.min_dlc, 1, b))
                rows.append((g.crc_id, KIND_CHECKSUM, g.sensor, i, g.crc_layout.min_dlc, 1, b))
        else:
            for i, m in enumerate(p.objects):
                b = self._bus_of.get(m.sensor, 0)
                rows.append((m.can_id, KIND_GENERAL, m.sensor, i, m.layout.min_dlc, 1, b))
                if m.quality_id is not None:
                    lay = m.quality_layout
                    rows.append((m.quality_id, KIND_QUALITY, m.sensor, i, lay.min_dlc, 1, b))
        rows = sorted((r[6] << 32 | r[0], *r[1:6]) for r in rows)
        a = np.array(rows, np.uint64).reshape(-1, 6)
        # One bus: the keys are the ids themselves, matched as the frames' own uint32.
        self._ids = a[:, 0] if self._multi else a[:, 0].astype(np.uint32)
        self._kind = a[:, 1].astype(np.int8)
        self._sensor = a[:, 2].astype(np.int16)
        self._slot = a[:, 3].astype(np.int32)
        self._min_dlc = a[:, 4].astype(np.uint8)
        self._configured = a[:, 5].astype(bool)
        known = p.bus_known or (frozenset(p.known_ids()),)
        self._known = np.array(
            sorted(b << 32 | cid for b, ids in enumerate(known) for cid in ids),
            np.uint64 if self._multi else np.uint32,
        )
        self._generic_valid = p.generic.valid if p.kind == GENERIC else None
        if p.kind == GENERIC:
            # Object slots whose messages have the same signals at the same bits (TRACK_A_0
            # .. TRACK_A_15: only the id differs) are decoded together, one pass a group.
            self._slot_group, self._group_layouts = _layout_groups([m.layout for m in p.objects])
            g = p.generic
            self._decode_names = [
                n
                for n in (g.x, g.y, g.range, g.azimuth, g.vx, g.vy, g.range_rate, g.lat_rate,
                          g.rcs, g.id)
                if n is not None
            ]  # fmt: skip
            self._quality_group, self._quality_layouts = _layout_groups(
                [m.quality_layout for m in p.objects]
            )
        if self._conti:
            self._layouts = {
                s: {k: lay for k, (_, lay) in per.items()} for s, per in p.conti.items()
            }
            # Sensors whose messages of a kind have the same signals at the same bits (in the
            # project's DBC only the CAN id differs) are decoded together: one pass over a
            # group instead of one per sensor. A replay pushes a second of frames at a time,
            # and per-sensor passes were most of what such a push cost.
            self._groups: dict[int, list[tuple[np.ndarray, MessageLayout]]] = {}
            for kind in (KIND_STATUS, KIND_GENERAL, KIND_QUALITY, KIND_EXTENDED):
                groups: list[tuple[list[int], MessageLayout]] = []
                for s in sorted(self._layouts):
                    lay = self._layouts[s].get(kind)
                    if lay is None:
                        continue
                    for members, glay in groups:
                        if glay.fields == lay.fields:
                            members.append(s)
                            break
                    else:
                        groups.append(([s], lay))
                self._groups[kind] = [(np.array(m, np.int16), lay) for m, lay in groups]

    def _key(self, sensor: int, can_id: int) -> int:
        return self._bus_of.get(sensor, 0) << 32 | can_id

    def _same_bus(self, sensor: int) -> np.ndarray | None:
        """The frames of the current push on the sensor's bus (None: one bus, all of them).
        Only they tell about the sensor's cycles: another bus's frames may come out of order
        (each bus has its own reader)."""
        if not self._multi:
            return None
        return self._fbus == self._bus_of.get(sensor, 0)

    def _by_layout(self, kind: int, sensors: np.ndarray):
        """(row mask, layout) per group of sensors sharing the layout of ``kind``, for rows
        of that kind from the given sensors; groups without rows are left out."""
        groups = self._groups[kind]
        if len(groups) == 1:
            return [(slice(None), groups[0][1])] if len(sensors) else []
        out = []
        for members, lay in groups:
            m = np.isin(sensors, members)
            if m.any():
                out.append((m, lay))
        return out

    @staticmethod
    def _lookup(table: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        idx = np.searchsorted(table, ids)
        idx_c = np.minimum(idx, max(len(table) - 1, 0))
        hit = (idx < len(table)) & (table[idx_c] == ids) if len(table) else np.zeros(len(ids), bool)
        return hit, idx_c

    # --- public API -----------------------------------------------------------------------

    def push(self, batch: FrameBatch, bus: np.ndarray | None = None) -> Detections:
        """``bus``: the index of each frame's bus in a merged profile (BusDecoders)."""
        n = len(batch)
        if n == 0:
            return Detections.empty()
        pos = np.arange(self._nframes, self._nframes + n, dtype=np.int64)
        self._nframes += n
        t = np.asarray(batch.t, np.float64)
        can_id = np.asarray(batch.can_id, np.uint32)
        if self._multi:
            self._fbus = np.zeros(n, np.int64) if bus is None else np.asarray(bus, np.int64)
            key = (self._fbus.astype(np.uint64) << np.uint64(32)) | can_id.astype(np.uint64)
        else:
            key = can_id

        hit, li = self._lookup(self._ids, key)
        configured = hit & self._configured[li]
        other = ~hit
        if other.any():
            known, _ = self._lookup(self._known, key[other])
            unknown_idx = np.flatnonzero(other)[~known]
            if unknown_idx.size:
                i0 = unknown_idx[0]
                self.skips.skip(R_UNKNOWN, _where(t[i0], int(can_id[i0])), int(unknown_idx.size))
        unconf = np.flatnonzero(hit & ~configured)
        if unconf.size:
            i0 = unconf[0]
            self.skips.skip(R_OTHER_SENSOR, _where(t[i0], int(can_id[i0])), int(unconf.size))
        short = configured & (np.asarray(batch.dlc) < self._min_dlc[li])
        if short.any():
            i0 = int(np.flatnonzero(short)[0])
            self.skips.skip(R_DLC, _where(t[i0], int(can_id[i0])), int(short.sum()))
        acc = np.flatnonzero(configured & ~short)

        # Could a frame of this batch end an open cycle by time? (|t - reference| > limit)
        # |t - t_ref| > limit for some frame <=> for the latest or the earliest one (rounding
        # of t - t_ref is monotonic in t); fmax/fmin skip nan as the comparison would.
        if self._open and n:
            t_hi = float(np.fmax.reduce(t))
            t_lo = float(np.fmin.reduce(t))
            expiring = any(
                t_hi - c.t_ref > c.limit or c.t_ref - t_lo > c.limit for c in self._open.values()
            )
        else:
            expiring = False
        timing = None
        if self._generic_valid is not None and acc.size:
            # Frames of empty slots: only their times matter (they shape the cycles).
            ok = self._valid_frames(np.asarray(batch.data)[acc], self._slot[li[acc]],
                                    self._kind[li[acc]])  # fmt: skip
            if not ok.all():
                empty = acc[~ok]
                timing = (empty, self._sensor[li[empty]])
                acc = acc[ok]
        if acc.size == 0 and not expiring and timing is None:
            return Detections.empty()
        rows = _Rows(
            pos=pos[acc],
            t=t[acc],
            kind=self._kind[li[acc]],
            sensor=self._sensor[li[acc]],
            slot=self._slot[li[acc]],
            data=_fit(np.asarray(batch.data)[acc], self._width),
            key=np.zeros(acc.size, np.int64),
        )
        if self._conti:
            if (
                not expiring
                and not (rows.kind == KIND_STATUS).any()
                and all(x in self._open for x in set(rows.sensor.tolist()))
            ):
                # Only a status frame or a timeout closes a cycle: nothing to emit yet, and
                # these frames belong to open cycles (orphans are counted at once).
                self._pending.append(rows)
                return Detections.empty()
            rows = _Rows.concat([*self._pending, rows])
            self._pending = []
            closed, rows = self._assign_conti(rows, pos, t)
        elif self._points:
            closed, rows = self._assign_points(rows, pos, t)
        else:
            closed, rows = self._assign_generic(rows, pos, t, timing)
        return self._emit(closed, _Rows.concat([self._carry, rows]))

    def flush(self) -> Detections:
        """Closes every open cycle (end of input) and returns its detections."""
        closed: list[_Cycle] = []
        self._fbus = np.zeros(0, np.int64)
        if self._pending:
            none = np.empty(0, np.int64)
            closed, rows = self._assign_conti(_Rows.concat(self._pending), none, np.empty(0))
            self._pending = []
            self._carry = _Rows.concat([self._carry, rows])
        closed += sorted(self._open.values(), key=lambda c: c.key)
        self._open = {}
        return self._emit(closed, self._carry)

    # --- cycle assignment -------------------------------------------------------------------
    #
    # Time limits compare a frame's own time with a reference time (the status frame's, or the
    # sensor's last object frame's) in both directions: a host clock stepped back by NTP ends
    # the open cycles once, instead of making every frame look late until time catches up.

    def _first_expiry(
        self, seg: np.ndarray, ref_t: np.ndarray, limit: float, pos, t, valid
    ) -> np.ndarray:
        """Per segment (cycle) index, the position of its first batch frame with
        |t - ref_t[seg]| > limit (_NONE if none). seg: the segment of each batch frame."""
        out = np.full(ref_t.shape[0], _NONE, np.int64)
        if not len(t) or not ref_t.size:
            return out
        viol = valid & (np.abs(t - ref_t[np.maximum(seg, 0)]) > limit)
        if viol.any():
            u, first = np.unique(seg[viol], return_index=True)
            out[u] = pos[viol][first]
        return out

    def _assign_conti(self, rows: _Rows, pos, t) -> tuple[list[_Cycle], _Rows]:
        timeout = self.profile.cycle_timeout_s
        closed: list[_Cycle] = []
        keep = np.ones(len(rows), bool)
        # NofObjects and MeasCounter of every status frame, decoded once for all sensors.
        all_st = np.flatnonzero(rows.kind == KIND_STATUS)
        nof_all = np.zeros(len(rows), np.int64)
        meas_all = np.full(len(rows), -1, np.int64)
        for m, lay in self._by_layout(KIND_STATUS, rows.sensor[all_st]):
            idx = all_st[m]
            nof_all[idx] = lay["NofObjects"].raw(rows.data[idx])
            if "MeasCounter" in lay:
                meas_all[idx] = lay["MeasCounter"].raw(rows.data[idx])
        for s in sorted(set(np.unique(rows.sensor).tolist()) | set(self._open)):
            sel = np.flatnonzero(rows.sensor == s)
            is_status = rows.kind[sel] == KIND_STATUS
            st = sel[is_status]
            cycles = [self._open.pop(s)] if s in self._open else []
            carried = len(cycles)
            si = int(s)
            for p0, ts, nof, meas in zip(
                rows.pos[st].tolist(),
                rows.t[st].tolist(),
                nof_all[st].tolist(),
                meas_all[st].tolist(),
                strict=True,
            ):
                cycles.append(_Cycle(p0, si, ts, nof, meas, ts, timeout))
            if not cycles:  # no cycle at all: every frame is an orphan (or late)
                late = self._count_orphans(s, sel, np.ones(len(sel), bool), rows)
                if late.any():
                    self.skips.skip(R_LATE, _where_s(rows.t[sel[0]], s), int(late.sum()))
                keep[sel] = False
                continue
            keys = np.array([c.key for c in cycles], np.int64)
            st_pos = keys[carried:]
            # Cycle of every row of this sensor and of every frame of the batch (-1: none).
            ci = np.searchsorted(st_pos, rows.pos[sel], side="right") - 1 + carried
            seg = np.searchsorted(st_pos, pos, side="right") - 1 + carried
            t_c = np.array([c.t for c in cycles])
            same = self._same_bus(s)
            valid = seg >= 0 if same is None else (seg >= 0) & same
            expiry = self._first_expiry(seg, t_c, timeout, pos, t, valid)
            ci_ok = np.maximum(ci, 0)
            orphan = ci < 0
            late = ~orphan & ~is_status & (expiry[ci_ok] <= rows.pos[sel])
            late |= self._count_orphans(s, sel, orphan, rows)
            if late.any():
                i0 = sel[late][0]
                self.skips.skip(R_LATE, _where_s(rows.t[i0], s), int(late.sum()))
            keep[sel[orphan | late]] = False
            rows.key[sel] = keys[ci_ok]
            # A cycle closes at the next status of its sensor, or at its timeout.
            nxt = np.full(len(cycles), _NONE, np.int64)
            nxt[:-1] = keys[1:]
            close = np.minimum(nxt, expiry)
            for c, cp in zip(cycles, close.tolist(), strict=True):
                if cp != _NONE:
                    c.close_pos = cp
                    closed.append(c)
                else:
                    self._open[s] = c
            if s in self._open:
                self._timed_out.discard(s)
            else:  # the last cycle closed without a next status: by its timeout
                self._timed_out.add(s)
        return closed, rows.take(keep)

    def _count_orphans(self, s: int, sel, orphan: np.ndarray, rows: _Rows) -> np.ndarray:
        """Counts the frames without a cycle, or returns them (a mask) when they are late."""
        if not orphan.any():
            return np.zeros_like(orphan)
        if s in self._timed_out:
            # Frames of a cycle that an earlier push closed by timeout: late, as they would
            # be had they come in the same batch as their status.
            return orphan.copy()
        i0 = sel[orphan][0]
        self.skips.skip(R_NO_CYCLE, _where_s(rows.t[i0], s), int(orphan.sum()))
        return np.zeros_like(orphan)

    def _assign_generic(
        self, rows: _Rows, pos, t, timing: tuple[np.ndarray, np.ndarray] | None = None
    ) -> tuple[list[_Cycle], _Rows]:
        """Cycles of the batch's object frames (``rows``) and of ``timing``: (batch index,
        sensor) of the frames of empty slots, which shape the cycles and are otherwise
        dropped.

        All sensors in one pass: each sensor's segment is its bus's frames of the batch
        (every frame with one bus), the segments laid end to end, and the running maxima
        and sums taken over the whole and read back per segment (a replay pushes seconds
        of six radars at a time, and one pass per sensor was mostly numpy's per-call cost).
        """
        gap = self.profile.cycle_gap_s
        n = len(pos)
        row_idx = rows.pos - pos[0]  # batch indices
        t_idx, t_sensor = timing if timing is not None else (np.empty(0, np.int64), None)
        # The sensor of each frame of the batch that is one of its object frames (-1: none).
        owner = np.full(n, -1, np.int64)
        owner[row_idx] = rows.sensor
        if t_idx.size:
            owner[t_idx] = t_sensor
        present = np.flatnonzero(np.bincount(owner + 1)[1:]).tolist()
        sensors = sorted(set(present) | set(self._open))
        if not sensors:
            return [], rows
        ops = [self._open.pop(s, None) for s in sensors]
        # Each sensor's segment: its bus's frames, in batch order.
        if self._multi:
            bus = self._fbus
            sbus = np.array([self._bus_of.get(s, 0) for s in sensors], np.int64)
            nb = max(int(bus.max()), int(sbus.max())) + 1
            by_bus = np.argsort(bus, kind="stable")
            count = np.bincount(bus, minlength=nb)
            b_lo = np.concatenate([[0], np.cumsum(count)[:-1]])
            seg_len = count[sbus]
        else:
            by_bus = np.arange(n)
            b_lo = np.zeros(1, np.int64)
            sbus = np.zeros(len(sensors), np.int64)
            seg_len = np.full(len(sensors), n, np.int64)
        seg_lo = np.concatenate([[0], np.cumsum(seg_len)])
        total = int(seg_lo[-1])
        if total == 0:  # nothing on their buses in this push: their cycles stay open
            self._open.update((s, op) for s, op in zip(sensors, ops, strict=True) if op)
            return [], rows
        seg = np.repeat(np.arange(len(sensors)), seg_len)  # the segment of each element
        lo = seg_lo[:-1][seg]
        frame = by_bus[np.arange(total) - lo + b_lo[sbus][seg]]  # batch index of each element
        t_v, pos_v = t[frame], pos[frame]
        seg_sensor = np.array(sensors, np.int64)
        mine = owner[frame] == seg_sensor[seg]
        has_op = np.array([op is not None for op in ops], bool)
        op_t = np.array([op.t_ref if op is not None else 0.0 for op in ops], np.float64)
        # Time of the sensor's latest object frame before each element (in its segment).
        k = np.arange(total)
        run = np.maximum.accumulate(np.where(mine, k, -1))
        prev = np.concatenate([[-1], run])[:total]
        own_prev = prev >= lo
        has_prev = own_prev | has_op[seg]
        prev_t = np.where(own_prev, t_v[np.maximum(prev, 0)], op_t[seg])
        viol = has_prev & (np.abs(t_v - prev_t) > gap)
        nviol = np.cumsum(viol)
        # An object frame opens a new cycle if there is no open one or a frame since the
        # sensor's previous one broke the gap (nviol grew).
        before = np.concatenate([[0], nviol])[seg_lo[:-1]]  # nviol before each segment
        prev_n = np.where(own_prev, nviol[np.maximum(prev, 0)], before[seg])
        new_all = mine & (~has_prev | (nviol > prev_n))
        # Cycles in sensor order, each sensor's open one first: the cycle of each element.
        n_ops = np.cumsum(has_op)
        cyc = np.cumsum(new_all) - 1 + n_ops[seg]
        new_k = np.flatnonzero(new_all)
        new_seg = seg[new_k]
        cuts = np.searchsorted(new_seg, np.arange(len(sensors) + 1)).tolist()
        new_pos, new_t = pos_v[new_k].tolist(), t_v[new_k].tolist()
        cycles: list[_Cycle] = []
        cyc_seg: list[int] = []
        for g, (s, op) in enumerate(zip(sensors, ops, strict=True)):
            if op is not None:
                cycles.append(op)
            for i in range(cuts[g], cuts[g + 1]):
                cycles.append(_Cycle(new_pos[i], s, new_t[i], -1, -1, new_t[i], gap))
            cyc_seg += [g] * (len(cycles) - len(cyc_seg))
        keys = np.array([c.key for c in cycles], np.int64)
        at = np.full(n, -1, np.int64)  # each batch frame's element in its sensor's segment
        m_idx = np.flatnonzero(mine)
        at[frame[m_idx]] = m_idx
        rows.key[:] = keys[cyc[at[row_idx]]]
        # Each cycle's last element; it closes at the first gap-breaking one after it.
        last_k = np.full(len(cycles), -1, np.int64)  # -1: none in this batch
        if m_idx.size:  # cycles grow with the element index: each one's last element
            cm = cyc[m_idx]
            ends = np.append(np.flatnonzero(cm[1:] != cm[:-1]), cm.size - 1)
            last_k[cm[ends]] = m_idx[ends]
        cseg = np.array(cyc_seg, np.int64)
        has = last_k >= 0
        last_t = np.where(has, t_v[np.maximum(last_k, 0)], op_t[cseg])
        v_k = np.flatnonzero(viol)
        j = np.searchsorted(v_k, np.where(has, last_k + 1, seg_lo[:-1][cseg]))
        j_c = np.minimum(j, max(v_k.size - 1, 0))
        ok = (j < v_k.size) & (v_k[j_c] < seg_lo[1:][cseg]) if v_k.size else np.zeros(len(j), bool)
        close = np.where(ok, pos_v[v_k[j_c]] if v_k.size else 0, _NONE)
        closed: list[_Cycle] = []
        for c, cp, lt in zip(cycles, close.tolist(), last_t.tolist(), strict=True):
            c.t_ref = lt  # the gap is measured from the cycle's latest frame
            if cp != _NONE:
                c.close_pos = cp
                closed.append(c)
            else:
                self._open[c.sensor] = c
        return closed, rows

    # --- emission -------------------------------------------------------------------------

    def _emit(self, closed: list[_Cycle], rows: _Rows) -> Detections:
        if not closed:
            self._carry = rows
            return Detections.empty()
        closed.sort(key=lambda c: (c.close_pos, c.key))
        keys = np.array([c.key for c in closed], np.int64)
        order = np.argsort(keys)
        skeys = keys[order]
        idx = np.searchsorted(skeys, rows.key)
        idx_c = np.minimum(idx, len(skeys) - 1)
        done = (idx < len(skeys)) & (skeys[idx_c] == rows.key)
        self._carry = rows.take(~done)
        rows = rows.take(done)
        row_cycle = order[idx_c[done]]  # index into `closed` (its emission order)
        self.cycles += len(closed)
        if self._conti:
            det = self._detections_conti(closed, rows, row_cycle)
        elif self._points:
            det = self._detections_points(closed, rows, row_cycle)
        else:
            det = self._detections_generic(closed, rows, row_cycle)
        return det

    def _detections_conti(self, closed: list[_Cycle], rows: _Rows, row_cycle) -> Detections:
        nof = np.array([c.nof for c in closed], np.int64)
        gen = np.flatnonzero(rows.kind == KIND_GENERAL)
        # Generals in (emission order of cycle, arrival) order; rank within the cycle.
        g_order = gen[np.lexsort((rows.pos[gen], row_cycle[gen]))]
        g_cyc = row_cycle[g_order]
        n_gen = np.bincount(g_cyc, minlength=len(closed))
        starts = np.concatenate([[0], np.cumsum(n_gen)[:-1]])
        g_rank = np.arange(g_order.size) - starts[g_cyc]
        keep = g_rank < nof[g_cyc]
        for mask, reason in ((n_gen < nof, R_SHORT), (n_gen > nof, R_LONG)):
            if mask.any():
                c0 = closed[int(np.flatnonzero(mask)[0])]
                where = f"t={c0.t:.6f} sensor {c0.sensor} MeasCounter {c0.meas}"
                self.skips.skip(reason, where, int(mask.sum()))
        if self.record_cycles:
            self.cycle_records.append(
                np.array(
                    [(c.t, c.sensor, c.meas, c.nof, n) for c, n in zip(closed, n_gen, strict=True)],
                    np.float64,
                ).reshape(-1, 5)
            )
        g = g_order[keep]
        gc = g_cyc[keep]
        m = len(g)
        out = {
            "t": np.array([c.t for c in closed], np.float64)[gc],
            "sensor": rows.sensor[g].astype(np.int16),
            "obj_id": np.full(m, -1, np.int16),
            "dist_long_m": np.full(m, np.nan),
            "dist_lat_m": np.full(m, np.nan),
            "vrel_long_mps": np.full(m, np.nan),
            "vrel_lat_mps": np.full(m, np.nan),
            "dyn_prop": np.full(m, DYNPROP_UNKNOWN, np.int8),
            "rcs_dbsm": np.full(m, np.nan),
            "prob_exist": np.full(m, np.nan),
        }
        obj_id = np.full(m, -1, np.int64)
        for sm, lay in self._by_layout(KIND_GENERAL, rows.sensor[g]):
            raw = lay.raw(rows.data[g[sm]])
            obj_id[sm] = raw["ID"]
            for name, col in (
                ("DistLong", "dist_long_m"),
                ("DistLat", "dist_lat_m"),
                ("VrelLong", "vrel_long_mps"),
                ("VrelLat", "vrel_lat_mps"),
                ("RCS", "rcs_dbsm"),
            ):
                if name in raw:
                    out[col][sm] = lay[name].to_physical(raw[name])
            if "DynProp" in raw:
                out["dyn_prop"][sm] = raw["DynProp"].astype(np.int8)
        out["obj_id"] = obj_id.astype(np.int16)
        # Join Quality (and check Extended) by (cycle, object ID).
        gkey = gc.astype(np.int64) * 65536 + obj_id
        for kind in (KIND_QUALITY, KIND_EXTENDED):
            q = np.flatnonzero(rows.kind == kind)
            if q.size == 0:
                continue
            q = q[np.argsort(rows.pos[q], kind="stable")]
            qid = np.empty(q.size, np.int64)
            qval = np.full(q.size, np.nan)
            for sm, lay in self._by_layout(kind, rows.sensor[q]):
                names = ["ID"]
                if kind == KIND_QUALITY and "ProbOfExist" in lay:
                    names.append("ProbOfExist")
                raw = lay.raw(rows.data[q[sm]], names)
                qid[sm] = raw["ID"]
                if "ProbOfExist" in raw:
                    qval[sm] = prob_exist_from_class(raw["ProbOfExist"])
            qkey = row_cycle[q].astype(np.int64) * 65536 + qid
            ukey, first = np.unique(qkey, return_index=True)  # first frame per (cycle, ID)
            j = np.searchsorted(ukey, gkey)
            j_c = np.minimum(j, max(len(ukey) - 1, 0))
            matched = (j < len(ukey)) & (ukey[j_c] == gkey)
            if kind == KIND_QUALITY:
                out["prob_exist"][matched] = qval[first[j_c[matched]]]
            # ukey is unique: the (cycle, ID) pairs that some General has are those hit.
            hit = np.zeros(len(ukey), bool)
            hit[j_c[matched]] = True
            n_unmatched = q.size - int(hit.sum())
            if n_unmatched:
                self.skips.skip(R_UNMATCHED[kind], None, n_unmatched)
        return Detections(**out)

    # --- generic ---------------------------------------------------------------------------

    def _valid_frames(self, data: np.ndarray, slot: np.ndarray, kind: np.ndarray) -> np.ndarray:
        """Which frames are worth decoding: all but the object frames of empty slots."""
        g = self.profile.generic
        keep = np.ones(len(slot), bool)
        obj = kind == KIND_GENERAL
        grp = self._slot_group[slot]
        for gi, lay in enumerate(self._group_layouts):
            sel = np.flatnonzero(obj & (grp == gi))
            if sel.size:
                keep[sel] = g.is_valid(lay[g.valid].raw(data[sel]))
        return keep

    def _detections_generic(self, closed: list[_Cycle], rows: _Rows, row_cycle) -> Detections:
        p = self.profile
        g = p.generic
        order = np.lexsort((rows.pos, row_cycle))
        rows = rows.take(order)
        rc = row_cycle[order]
        is_q = rows.kind == KIND_QUALITY
        qrows, qrc = rows.take(is_q), rc[is_q]
        rows, rc = rows.take(~is_q), rc[~is_q]
        m = len(rows)
        t_c = np.array([c.t for c in closed], np.float64)
        cols = {k: np.full(m, np.nan) for k in ("x", "y", "vx", "vy", "rr", "tg", "rcs")}
        oid = rows.slot.astype(np.int64)
        grp = self._slot_group[rows.slot]
        for gi in np.unique(grp).tolist():
            sm = np.flatnonzero(grp == gi)
            lay = self._group_layouts[gi]
            v = lay.decode(rows.data[sm], self._decode_names)  # one word per byte window
            if g.x is not None:
                xv, yv = v[g.x], v[g.y] * g.y_sign
            else:
                r_m, az = v[g.range], v[g.azimuth]
                az = (az if g.azimuth_rad else np.radians(az)) * g.y_sign
                xv, yv = r_m * np.cos(az), r_m * np.sin(az)
            cols["x"][sm], cols["y"][sm] = xv, yv
            for key, sig, sign in (
                ("vx", g.vx, 1.0),
                ("vy", g.vy, g.y_sign),
                ("rr", g.range_rate, 1.0),
                ("tg", g.lat_rate, g.y_sign),
            ):
                if sig is not None:
                    cols[key][sm] = unsaturated(lay[sig], v[sig]) * sign
            if g.rcs is not None:
                cols["rcs"][sm] = v[g.rcs]
            if g.id is not None:
                oid[sm] = np.rint((v[g.id] - lay[g.id].offset) / lay[g.id].scale)
        prob = np.full(m, np.nan)
        if len(qrows):
            prob = self._join_quality(rows, rc, qrows, qrc)
        if self.record_cycles:
            n_obj = np.bincount(rc, minlength=len(closed))
            self.cycle_records.append(
                np.array(
                    [(c.t, c.sensor, -1, -1, n) for c, n in zip(closed, n_obj, strict=True)],
                    np.float64,
                ).reshape(-1, 5)
            )
        return Detections(
            t=t_c[rc],
            sensor=rows.sensor.astype(np.int16),
            obj_id=oid.astype(np.int16),
            dist_long_m=cols["x"],
            dist_lat_m=cols["y"],
            vrel_long_mps=cols["vx"],
            vrel_lat_mps=cols["vy"],
            dyn_prop=np.full(m, DYNPROP_UNKNOWN, np.int8),
            rcs_dbsm=cols["rcs"],
            prob_exist=prob,
            range_rate_mps=cols["rr"],
            tangential_mps=cols["tg"],
        )

    def _join_quality(self, rows: _Rows, rc, qrows: _Rows, qrc) -> np.ndarray:
        """prob_exist of each object row from the quality frame of its slot and cycle (the
        first one); those of empty slots join nothing and are not decoded."""
        p = self.profile
        g = p.generic
        qkey = qrc.astype(np.int64) * 65536 + qrows.slot
        okey = rc.astype(np.int64) * 65536 + rows.slot
        ukey, first = np.unique(qkey, return_index=True)
        j = np.minimum(np.searchsorted(ukey, okey), max(len(ukey) - 1, 0))
        hit = ukey[j] == okey
        out = np.full(len(rows), np.nan)
        if not hit.any():
            return out
        q = first[j[hit]]  # the quality row of each object row that has one
        val = np.full(q.size, np.nan)
        qgrp = self._quality_group[qrows.slot[q]]
        for gi in np.unique(qgrp).tolist():
            sm = np.flatnonzero(qgrp == gi)
            lay = self._quality_layouts[gi]
            val[sm] = lay[g.prob_exist].decode(qrows.data[q[sm]]) / g.prob_exist_max
        out[hit] = np.clip(val, 0.0, 1.0)
        return out

    # --- points ----------------------------------------------------------------------------

    def _assign_points(self, rows: _Rows, pos, t) -> tuple[list[_Cycle], _Rows]:
        timeout = self.profile.cycle_timeout_s
        closed: list[_Cycle] = []
        keep = np.ones(len(rows), bool)
        meta_rows = np.flatnonzero(rows.kind == KIND_STATUS)
        count = np.zeros(len(rows), np.int64)
        for gi, grp in enumerate(self.profile.points):
            sel = meta_rows[rows.slot[meta_rows] == gi]
            if sel.size:
                count[sel] = grp.meta_layout["RADAR_POINT_COUNT"].raw(rows.data[sel])
        for s in sorted(set(np.unique(rows.sensor).tolist()) | set(self._open)):
            sel = np.flatnonzero(rows.sensor == s)
            is_meta = rows.kind[sel] == KIND_STATUS
            st = sel[is_meta]
            cycles = [self._open.pop(s)] if s in self._open else []
            carried = len(cycles)
            for p0, ts, n in zip(
                rows.pos[st].tolist(), rows.t[st].tolist(), count[st].tolist(), strict=True
            ):
                cycles.append(_Cycle(p0, int(s), ts, n, -1, ts, timeout))
            if not cycles:
                if sel.size:
                    self.skips.skip(R_POINTS_NO_CYCLE, _where_s(rows.t[sel[0]], s), sel.size)
                keep[sel] = False
                continue
            keys = np.array([c.key for c in cycles], np.int64)
            new_pos = keys[carried:]
            ci = np.searchsorted(new_pos, rows.pos[sel], side="right") - 1 + carried
            seg = np.searchsorted(new_pos, pos, side="right") - 1 + carried
            t_c = np.array([c.t for c in cycles])
            same = self._same_bus(s)
            valid = seg >= 0 if same is None else (seg >= 0) & same
            expiry = self._first_expiry(seg, t_c, timeout, pos, t, valid)
            orphan = ci < 0
            ci_ok = np.maximum(ci, 0)
            late = ~orphan & ~is_meta & (expiry[ci_ok] <= rows.pos[sel])
            # The first CRC frame of a cycle closes it; what of the cycle comes after is
            # out of place.
            is_crc = (rows.kind[sel] == KIND_CHECKSUM) & ~orphan & ~late
            crc_pos = np.full(len(cycles), _NONE, np.int64)
            np.minimum.at(crc_pos, ci_ok[is_crc], rows.pos[sel][is_crc])
            after = ~orphan & ~late & ~is_meta & (rows.pos[sel] > crc_pos[ci_ok])
            for mask, reason in ((orphan, R_POINTS_NO_CYCLE), (late, R_LATE), (after, R_AFTER_CRC)):
                if mask.any():
                    self.skips.skip(reason, _where_s(rows.t[sel[mask][0]], s), int(mask.sum()))
            keep[sel[orphan | late | after]] = False
            rows.key[sel] = keys[ci_ok]
            nxt = np.full(len(cycles), _NONE, np.int64)
            nxt[:-1] = keys[1:]
            close = np.minimum(np.minimum(nxt, expiry), crc_pos)
            for c, cp, crc in zip(cycles, close.tolist(), crc_pos.tolist(), strict=True):
                if cp != _NONE:
                    c.close_pos = cp
                    c.crc_closed = cp == crc
                    closed.append(c)
                else:
                    self._open[s] = c
        return closed, rows.take(keep)

    def _detections_points(self, closed: list[_Cycle], rows: _Rows, row_cycle) -> Detections:
        p = self.profile
        order = np.lexsort((rows.pos, row_cycle))
        rows = rows.take(order)
        rc = row_cycle[order]
        starts = np.searchsorted(rc, np.arange(len(closed) + 1))
        good = np.zeros(len(closed), bool)
        n_frames = np.bincount(rc[rows.kind == KIND_GENERAL], minlength=len(closed))
        # Each cycle's rows: its metadata frame, its point frames, its CRC frame last.
        crc_rows = np.flatnonzero(rows.kind == KIND_CHECKSUM)
        want = np.full(len(closed), -1, np.int64)
        crc_at = np.full(len(closed), -1, np.int64)
        for gi, grp in enumerate(p.points):
            sel = crc_rows[rows.slot[crc_rows] == gi]
            if sel.size:
                want[rc[sel]] = grp.crc_layout["CRC16"].raw(rows.data[sel])
                crc_at[rc[sel]] = sel
        full = all(
            g.meta_layout.length == rows.data.shape[1] == g.points_layout.length for g in p.points
        )
        no_crc = bad_crc = 0
        for i, c in enumerate(closed):
            if not c.crc_closed:
                no_crc += 1
                continue
            a, b = int(starts[i]), int(crc_at[i])
            if full:  # whole rows, in order: the payloads as they came
                payload = rows.data[a:b].tobytes()
            else:
                grp = p.points[int(rows.slot[a])]
                payload = b"".join(
                    rows.data[j, : (grp.meta_layout if rows.kind[j] == KIND_STATUS
                                    else grp.points_layout).length].tobytes()
                    for j in range(a, b)
                )  # fmt: skip
            if binascii.crc_hqx(payload, CRC16_INIT) == want[i]:
                good[i] = True
            else:
                bad_crc += 1
        if no_crc:
            first = next(c for c in closed if not c.crc_closed)
            self.skips.skip(R_NO_CRC, _where_s(first.t, first.sensor), no_crc)
        if bad_crc:
            first = next(c for c, ok in zip(closed, good, strict=True) if c.crc_closed and not ok)
            self.skips.skip(R_CRC, _where_s(first.t, first.sensor), bad_crc)
        if self.record_cycles:
            self.cycle_records.append(
                np.array(
                    [(c.t, c.sensor, -1, c.nof, n) for c, n in zip(closed, n_frames, strict=True)],
                    np.float64,
                ).reshape(-1, 5)
            )
        # The point frames of the good cycles; each frame holds places 5 (MESSAGE_ID - 1) ..
        # +4 of its cycle, of which those below the metadata's count are points.
        pf = np.flatnonzero((rows.kind == KIND_GENERAL) & good[rc])
        count = np.array([c.nof for c in closed], np.int64)
        t_c = np.array([c.t for c in closed], np.float64)
        parts = []
        for gi in np.unique(rows.slot[pf]).tolist():
            sel = pf[rows.slot[pf] == gi]
            lay = p.points[gi].points_layout
            d = rows.data[sel]
            msg_id = lay["MESSAGE_ID"].raw(d)
            place = 5 * (msg_id[:, None] - 1) + np.arange(POINTS_PER_FRAME)[None, :]
            ok = (msg_id[:, None] >= 1) & (place < count[rc[sel]][:, None])
            fr, k = np.nonzero(ok)  # the points worth decoding, frame by frame
            if fr.size == 0:
                continue
            vals = {}
            for name in POINT_SIGNALS:
                per_k = np.stack(
                    [lay[f"POINT_{j + 1}_{name}"].decode(d) for j in range(POINTS_PER_FRAME)], 1
                )
                vals[name] = per_k[fr, k]
            az = vals["AZIMUTH"] * p.y_sign
            rng = vals["DISTANCE"]
            rr = unsaturated(lay["POINT_1_REL_VELOCITY"], vals["REL_VELOCITY"])
            parts.append((sel[fr], place[fr, k], rng * np.cos(az), rng * np.sin(az), rr))
        if not parts:
            return Detections.empty()
        idx, place, x, y, rr = (np.concatenate(a) for a in zip(*parts, strict=True))
        o = np.lexsort((place, idx))
        idx, place, x, y, rr = idx[o], place[o], x[o], y[o], rr[o]
        n = idx.size
        nan = np.full(n, np.nan)
        return Detections(
            t=t_c[rc[idx]],
            sensor=rows.sensor[idx].astype(np.int16),
            obj_id=place.astype(np.int16),
            dist_long_m=x,
            dist_lat_m=y,
            vrel_long_mps=nan,
            vrel_lat_mps=nan.copy(),
            dyn_prop=np.full(n, DYNPROP_UNKNOWN, np.int8),
            rcs_dbsm=nan.copy(),
            prob_exist=nan.copy(),
            range_rate_mps=rr,
            tangential_mps=nan.copy(),
        )


class BusDecoders:
    """The vehicle's radars on their buses: one decoder for all of them (a merged profile,
    agent.car.radar.profile.merge_buses), told each frame's bus from its channel, so that the
    same ids on two buses are two sensors, and each sensor's cycles are timed by the frames
    of its own bus only (each bus has its own reader: their frames need not interleave in
    time order). With one bus that names no channel, every frame is on it, whatever its
    channel (and frames of a second channel are counted: buses merging is a
    misconfiguration)."""

    def __init__(self, setup: RadarSetup, record_cycles: bool = False):
        self.setup = setup
        self.decoder = RadarDecoder(merge_buses(setup), record_cycles)
        self._index = {b.channel: i for i, b in enumerate(setup.buses)}
        self._any = len(setup.buses) == 1 and setup.buses[0].channel is None
        self.own_skips = SkipCounter()
        self._first_channel: str | None = None

    @property
    def skips(self) -> SkipCounter:
        out = SkipCounter()
        out.merge(self.own_skips)
        out.merge(self.decoder.skips)
        return out

    @property
    def cycles(self) -> int:
        return self.decoder.cycles

    @property
    def cycle_records(self) -> list[np.ndarray]:
        return self.decoder.cycle_records

    def push(self, batch: FrameBatch) -> Detections:
        if not len(batch):
            return Detections.empty()
        counts = np.bincount(batch.channel, minlength=len(batch.channels))
        if self._any:
            self._note_merged(batch, counts)
            return self.decoder.push(batch)
        table = np.array([self._index.get(name, -1) for name in batch.channels], np.int64)
        bus = table[batch.channel]
        if (table < 0).any():
            for code, name in enumerate(batch.channels):
                if counts[code] and table[code] < 0:
                    j = int(np.flatnonzero(batch.channel == code)[0])
                    where = f"t={batch.t[j]:.6f} channel '{name or '(unnamed)'}'"
                    self.own_skips.skip(R_CHANNEL, where, int(counts[code]))
            keep = bus >= 0
            batch, bus = batch.take(keep), bus[keep]
        return self.decoder.push(batch, bus)

    def _note_merged(self, batch: FrameBatch, counts: np.ndarray) -> None:
        for code, name in enumerate(batch.channels):
            if not counts[code] or not name:
                continue
            if self._first_channel is None:
                self._first_channel = name
            elif name != self._first_channel:
                j = int(np.flatnonzero(batch.channel == code)[0])
                where = f"t={batch.t[j]:.6f} channel '{name}' besides '{self._first_channel}'"
                self.own_skips.skip(R_MERGED, where, int(counts[code]))

    def flush(self) -> Detections:
        return self.decoder.flush()
