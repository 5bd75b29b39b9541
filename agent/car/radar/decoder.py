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
    Detection time: the first frame's receive time.

Time limits compare a frame's time with the reference in both directions and never use a
running maximum, so a clock step (NTP) costs at most the cycle open at that moment.

Never raises for bad frames: unknown ids, short DLCs, object frames with no open cycle, late
frames and inconsistent cycles are counted in ``skips`` (SkipCounter) by reason.

Ids are matched as FrameBatch ids (agent.car.can_frames): a 29-bit frame carries CAN_EFF_FLAG and
so never matches an 11-bit DBC message of the same number (another ECU's extended 0x0000060A
is an unknown id, not an Obj_0_Status); an extended DBC message matches only 29-bit frames.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from agent.car.can_frames import CAN_EFF_FLAG, FrameBatch, format_key
from agent.car.radar.bitfields import MessageLayout
from agent.car.radar.detections import DYNPROP_UNKNOWN, Detections
from agent.car.radar.profile import (
    CONTI,
    CONTI_MESSAGES,
    KIND_EXTENDED,
    KIND_GENERAL,
    KIND_QUALITY,
    KIND_STATUS,
    RadarProfile,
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


@dataclass
class _Rows:
    """Accepted object frames (of open cycles, or being assembled) as parallel arrays."""

    pos: np.ndarray  # int64, the frame's index in the whole input
    t: np.ndarray  # float64
    kind: np.ndarray  # int8 KIND_* (generic: always KIND_GENERAL)
    sensor: np.ndarray  # int16
    slot: np.ndarray  # int32, generic: index into profile.objects; conti: unused (0)
    data: np.ndarray  # uint8 [n, 8]
    key: np.ndarray  # int64, the cycle: position of its first frame (conti: its status)

    @staticmethod
    def empty() -> _Rows:
        return _Rows(
            np.empty(0, np.int64),
            np.empty(0),
            np.empty(0, np.int8),
            np.empty(0, np.int16),
            np.empty(0, np.int32),
            np.empty((0, 8), np.uint8),
            np.empty(0, np.int64),
        )

    def __len__(self) -> int:
        return int(self.pos.shape[0])

    def take(self, idx) -> _Rows:
        return _Rows(**{f.name: getattr(self, f.name)[idx] for f in fields(_Rows)})

    @staticmethod
    def concat(parts: list[_Rows]) -> _Rows:
        parts = [p for p in parts if len(p)]
        if not parts:
            return _Rows.empty()
        if len(parts) == 1:
            return parts[0]
        return _Rows(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(_Rows)}
        )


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


def _where(t: float, can_id: int) -> str:
    ext = " (29-bit)" if can_id & CAN_EFF_FLAG else ""
    return f"t={t:.6f} id=0x{format_key(can_id)}{ext}"


def _where_s(t: float, sensor: int) -> str:
    return f"t={t:.6f} sensor {sensor}"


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
        self._nframes = 0
        self._open: dict[int, _Cycle] = {}
        self._carry = _Rows.empty()
        # Conti object frames that cannot close anything yet: assigned to their cycles later,
        # which gives the same result and keeps 1-frame pushes cheap.
        self._pending: list[_Rows] = []
        self._timed_out: set[int] = set()  # conti sensors whose last cycle timed out
        self._build_lookup()

    # --- id lookup ------------------------------------------------------------------------

    def _build_lookup(self) -> None:
        p = self.profile
        rows = []  # (can_id, kind, sensor, slot, min_dlc, configured)
        if self._conti:
            for s, per in p.conti.items():
                for kind, (cid, lay) in per.items():
                    rows.append((cid, kind, s, 0, lay.min_dlc, 1))
            # Other sensors' object lists: recognised, so that they are counted by name.
            configured = {cid for cid, *_ in rows}
            for s in range(8):
                for _name, base, _names in CONTI_MESSAGES.values():
                    cid = base + 0x10 * s
                    if cid not in configured:
                        rows.append((cid, KIND_STATUS, s, 0, 0, 0))
        else:
            for i, m in enumerate(p.objects):
                rows.append((m.can_id, KIND_GENERAL, m.sensor, i, m.layout.min_dlc, 1))
        rows.sort()
        a = np.array(rows, np.int64).reshape(-1, 6)
        self._ids = a[:, 0].astype(np.uint32)
        self._kind = a[:, 1].astype(np.int8)
        self._sensor = a[:, 2].astype(np.int16)
        self._slot = a[:, 3].astype(np.int32)
        self._min_dlc = a[:, 4].astype(np.uint8)
        self._configured = a[:, 5].astype(bool)
        self._known = np.array(sorted(p.known_ids()), np.uint32)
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

    def push(self, batch: FrameBatch) -> Detections:
        n = len(batch)
        if n == 0:
            return Detections.empty()
        pos = np.arange(self._nframes, self._nframes + n, dtype=np.int64)
        self._nframes += n
        t = np.asarray(batch.t, np.float64)
        can_id = np.asarray(batch.can_id, np.uint32)

        hit, li = self._lookup(self._ids, can_id)
        configured = hit & self._configured[li]
        other = ~hit
        if other.any():
            known, _ = self._lookup(self._known, can_id[other])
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
        if acc.size == 0 and not expiring:
            return Detections.empty()
        rows = _Rows(
            pos=pos[acc],
            t=t[acc],
            kind=self._kind[li[acc]],
            sensor=self._sensor[li[acc]],
            slot=self._slot[li[acc]],
            data=np.asarray(batch.data)[acc],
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
        else:
            closed, rows = self._assign_generic(rows, pos, t)
        return self._emit(closed, _Rows.concat([self._carry, rows]))

    def flush(self) -> Detections:
        """Closes every open cycle (end of input) and returns its detections."""
        closed: list[_Cycle] = []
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
            expiry = self._first_expiry(seg, t_c, timeout, pos, t, seg >= 0)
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

    def _assign_generic(self, rows: _Rows, pos, t) -> tuple[list[_Cycle], _Rows]:
        gap = self.profile.cycle_gap_s
        closed: list[_Cycle] = []
        for s in sorted(set(np.unique(rows.sensor).tolist()) | set(self._open)):
            sel = np.flatnonzero(rows.sensor == s)
            op = self._open.pop(s, None)
            # Time of the sensor's latest object frame before each frame of the batch.
            mine = np.zeros(len(pos), bool)
            mine[np.searchsorted(pos, rows.pos[sel])] = True
            idx = np.where(mine, np.arange(len(pos)), -1)
            prev_idx = np.concatenate([[-1], np.maximum.accumulate(idx)[:-1]])
            has_prev = (prev_idx >= 0) | (op is not None)
            prev_t = np.where(prev_idx >= 0, t[np.maximum(prev_idx, 0)], op.t_ref if op else 0.0)
            viol = has_prev & (np.abs(t - prev_t) > gap)
            nviol = np.cumsum(viol)
            # An object frame opens a new cycle if there is no open one or a frame since the
            # sensor's previous one broke the gap (nviol grew).
            prev_n = np.concatenate([[0], nviol])[np.maximum(prev_idx, -1) + 1]
            prev_n = np.where(prev_idx >= 0, prev_n, 0)
            new_all = mine & ((~has_prev) | (nviol > prev_n))
            new = new_all[mine]
            k = np.cumsum(new)
            cycles = [op] if op else []
            for i in sel[new]:
                ti = float(rows.t[i])
                cycles.append(_Cycle(int(rows.pos[i]), int(s), ti, -1, -1, ti, gap))
            ci = k - 1 + (1 if op else 0)
            keys = np.array([c.key for c in cycles], np.int64)
            rows.key[sel] = keys[ci]
            # Each cycle's last frame; it closes at the first gap-breaking frame after it.
            last_pos = np.full(len(cycles), -1, np.int64)
            if op:
                last_pos[0] = -1  # before this batch
            np.maximum.at(last_pos, ci, rows.pos[sel])
            last_t = np.full(len(cycles), np.nan)
            if op:
                last_t[0] = op.t_ref
            has = last_pos >= 0
            last_t[has] = t[np.searchsorted(pos, last_pos[has])]
            vpos = pos[viol]
            j = np.searchsorted(vpos, np.maximum(last_pos, pos[0] - 1), side="right")
            close = np.full(len(cycles), _NONE, np.int64)
            ok = j < len(vpos)
            close[ok] = vpos[j[ok]]
            for c, cp, lt in zip(cycles, close.tolist(), last_t.tolist(), strict=True):
                c.t_ref = lt  # the gap is measured from the cycle's latest frame
                if cp != _NONE:
                    c.close_pos = cp
                    closed.append(c)
                else:
                    self._open[s] = c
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

    def _detections_generic(self, closed: list[_Cycle], rows: _Rows, row_cycle) -> Detections:
        p = self.profile
        g = p.generic
        order = np.lexsort((rows.pos, row_cycle))
        rows = rows.take(order)
        rc = row_cycle[order]
        m = len(rows)
        t_c = np.array([c.t for c in closed], np.float64)
        x = np.full(m, np.nan)
        y = np.full(m, np.nan)
        vx = np.full(m, np.nan)
        vy = np.full(m, np.nan)
        rcs = np.full(m, np.nan)
        oid = rows.slot.astype(np.int64)
        valid = np.ones(m, bool)
        for slot in np.unique(rows.slot).tolist():
            sm = rows.slot == slot
            lay = p.objects[slot].layout
            d = rows.data[sm]
            if g.x is not None:
                xv, yv = lay[g.x].decode(d), lay[g.y].decode(d) * g.y_sign
            else:
                r_m = lay[g.range].decode(d)
                az = np.radians(lay[g.azimuth].decode(d)) * g.y_sign
                xv, yv = r_m * np.cos(az), r_m * np.sin(az)
            x[sm], y[sm] = xv, yv
            if g.vx is not None:
                vx[sm], vy[sm] = lay[g.vx].decode(d), lay[g.vy].decode(d) * g.y_sign
            elif g.range_rate is not None:
                rr = lay[g.range_rate].decode(d)
                rn = np.hypot(xv, yv)
                with np.errstate(invalid="ignore", divide="ignore"):
                    vx[sm] = np.where(rn > 0, rr * xv / rn, rr)
                    vy[sm] = np.where(rn > 0, rr * yv / rn, 0.0)
            if g.rcs is not None:
                rcs[sm] = lay[g.rcs].decode(d)
            if g.id is not None:
                oid[sm] = lay[g.id].raw(d)
            if g.valid is not None:
                v = lay[g.valid].raw(d)
                if g.valid_values is not None:
                    valid[sm] = np.isin(v, g.valid_values)
                else:
                    valid[sm] = ~np.isin(v, g.invalid_values)
        det = Detections(
            t=t_c[rc],
            sensor=rows.sensor.astype(np.int16),
            obj_id=oid.astype(np.int16),
            dist_long_m=x,
            dist_lat_m=y,
            vrel_long_mps=vx,
            vrel_lat_mps=vy,
            dyn_prop=np.full(m, DYNPROP_UNKNOWN, np.int8),
            rcs_dbsm=rcs,
            prob_exist=np.full(m, np.nan),
        )
        return det.take(valid)
