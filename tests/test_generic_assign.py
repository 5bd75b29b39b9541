"""The generic profile's cycle assignment, all sensors in one pass
(RadarDecoder._assign_generic), against the per-sensor pass it replaced (kept here as the
reference): the same detections, skips, cycle records and open cycles after every push, on
random frames of four sensors on three buses (two sensors sharing one), of one bus with two
sensors, and with the pushes cut at random, to single frames, by bus (an open sensor's bus
silent for a push) and into pushes of empty slots only."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from agent.car.can_frames import FrameBatch
from agent.car.radar.decoder import _NONE, BusDecoders, RadarDecoder, _Cycle, _Rows
from agent.car.radar.detections import Detections
from agent.car.radar.profile import load_radars, merge_buses
from agent.model.vehicle import parse_vehicle

OPENDBC = Path(__file__).resolve().parent / "data" / "opendbc"
SLOTS = 16  # TRACK_A_0..15 (0x210..), TRACK_B_0..15 (0x220..)


class _PerSensor(RadarDecoder):
    """The decoder with the per-sensor assignment (one pass over its bus's frames per
    sensor and push), as it was before the one-pass version."""

    def _assign_generic(  # the per-sensor reference
        self, rows: _Rows, pos, t, timing: tuple[np.ndarray, np.ndarray] | None = None
    ) -> tuple[list[_Cycle], _Rows]:
        """Cycles of the batch's object frames (``rows``) and of ``timing``: (batch index,
        sensor) of the frames of empty slots, which shape the cycles and are otherwise
        dropped."""
        gap = self.profile.cycle_gap_s
        closed: list[_Cycle] = []
        row_idx = rows.pos - pos[0] if len(pos) else np.empty(0, np.int64)  # batch indices
        t_idx, t_sensor = timing if timing is not None else (np.empty(0, np.int64), None)
        sensors = set(np.unique(rows.sensor).tolist()) | set(self._open)
        if t_idx.size:
            sensors |= set(np.unique(t_sensor).tolist())
        by_bus: dict[int, np.ndarray] = {}
        for s in sorted(sensors):
            sel = np.flatnonzero(rows.sensor == s)
            op = self._open.pop(s, None)
            # Only the frames of the sensor's own bus time its cycles (_same_bus): with
            # several buses, the work is done on those alone.
            if self._multi:
                b = self._bus_of.get(s, 0)
                if b not in by_bus:
                    by_bus[b] = np.flatnonzero(self._fbus == b)
                sub = by_bus[b]
                pos_s, t_s = pos[sub], t[sub]
                r_loc = np.searchsorted(sub, row_idx[sel])
                t_loc = np.searchsorted(sub, t_idx[t_sensor == s]) if t_idx.size else t_idx
            else:
                pos_s, t_s = pos, t
                r_loc = row_idx[sel]
                t_loc = t_idx[t_sensor == s] if t_idx.size else t_idx
            if not len(pos_s):  # nothing on its bus in this push: its cycle stays open
                if op is not None:
                    self._open[s] = op
                continue
            # Time of the sensor's latest object frame before each frame of the batch.
            mine = np.zeros(len(pos_s), bool)
            mine[r_loc] = True
            mine[t_loc] = True
            idx = np.where(mine, np.arange(len(pos_s)), -1)
            prev_idx = np.concatenate([[-1], np.maximum.accumulate(idx)[:-1]])
            has_prev = (prev_idx >= 0) | (op is not None)
            prev_t = np.where(prev_idx >= 0, t_s[np.maximum(prev_idx, 0)], op.t_ref if op else 0.0)
            viol = has_prev & (np.abs(t_s - prev_t) > gap)
            nviol = np.cumsum(viol)
            # An object frame opens a new cycle if there is no open one or a frame since the
            # sensor's previous one broke the gap (nviol grew).
            prev_n = np.concatenate([[0], nviol])[np.maximum(prev_idx, -1) + 1]
            prev_n = np.where(prev_idx >= 0, prev_n, 0)
            new_all = mine & ((~has_prev) | (nviol > prev_n))
            cycles = [op] if op else []
            for i in np.flatnonzero(new_all).tolist():
                ti = float(t_s[i])
                cycles.append(_Cycle(int(pos_s[i]), int(s), ti, -1, -1, ti, gap))
            # The cycle of each of the sensor's frames of the batch.
            cyc = np.cumsum(new_all) - 1 + (1 if op else 0)
            keys = np.array([c.key for c in cycles], np.int64)
            rows.key[sel] = keys[cyc[r_loc]]
            # Each cycle's last frame; it closes at the first gap-breaking frame after it.
            last_pos = np.full(len(cycles), -1, np.int64)  # -1: before this batch
            m_idx = np.flatnonzero(mine)
            if m_idx.size:  # cycles grow with the frame index: each one's last frame
                cm = cyc[m_idx]
                ends = np.append(np.flatnonzero(cm[1:] != cm[:-1]), cm.size - 1)
                last_pos[cm[ends]] = pos_s[m_idx[ends]]
            last_t = np.full(len(cycles), np.nan)
            if op:
                last_t[0] = op.t_ref
            has = last_pos >= 0
            last_t[has] = t[last_pos[has] - pos[0]]
            vpos = pos_s[viol]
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


def _vehicle(tmp_path: Path, channels: bool) -> str:
    """Toyota TRACK_A/B with quality frames: sensors 0 and 2 share can0 (slots 0-7 are
    sensor 0's, 8-15 sensor 2's), 1 on can1, 3 on can2; or 0 and 2 on one bus."""
    (tmp_path / "toyota_adas.dbc").write_bytes((OPENDBC / "toyota_adas.dbc").read_bytes())
    per = "[0, 1, 3]" if channels else "0"
    per2 = "[2, 1, 3]" if channels else "2"
    som = ", ".join([f"TRACK_A_{i} = {per}" for i in range(8)]
                    + [f"TRACK_A_{i} = {per2}" for i in range(8, SLOTS)])  # fmt: skip
    sensors = (
        ((0, "can0"), (2, "can0"), (1, "can1"), (3, "can2")) if channels else ((0, ""), (2, ""))
    )
    text = f"""
[radar]
profile = "generic"
dbc = "toyota_adas.dbc"
object_messages = "TRACK_A_\\\\d+"
quality_messages = "TRACK_B_\\\\d+"
prob_exist_signal = "SCORE"
x_signal = "LONG_DIST"
y_signal = "LAT_DIST"
vx_signal = "REL_SPEED"
valid_signal = "VALID"
sensor_of_message = {{ {som} }}
"""
    for s, ch in sensors:
        text += f"[[radar.sensors]]\nid = {s}\n" + (f'channel = "{ch}"\n' if ch else "")
    path = tmp_path / "vehicle.toml"
    path.write_text(text)
    return str(path)


def _soup(rng, n: int, channels: tuple[str, ...]) -> FrameBatch:
    """Object, quality, empty-slot, unknown and short frames on the buses (and one bus no
    sensor names), in bursts with gaps, the buses' clocks apart and stepping back."""
    ids = np.concatenate([0x210 + np.arange(SLOTS), 0x220 + np.arange(SLOTS), [0x123, 0x7FF]])
    p = np.concatenate([np.full(SLOTS, 0.6 / SLOTS), np.full(SLOTS, 0.3 / SLOTS), [0.05, 0.05]])
    steps = rng.choice([0.0005, 0.003, 0.025, 0.06, 0.4, -0.5], n,
                       p=[0.6, 0.2, 0.1, 0.06, 0.02, 0.02])  # fmt: skip
    chan = rng.integers(0, len(channels), n)
    skew = rng.uniform(-0.03, 0.03, len(channels))  # each bus's reader sees its own clock
    data = rng.integers(0, 256, (n, 8)).astype(np.uint8)
    data[:, 7] &= np.where(rng.random(n) < 0.6, 0x7F, 0xFF).astype(np.uint8)  # VALID: bit 63
    return FrameBatch(
        t=100 + np.cumsum(steps) + skew[chan],
        can_id=rng.choice(ids, n, p=p).astype(np.uint32),
        dlc=np.where(rng.random(n) < 0.02, 5, 8).astype(np.uint8),
        data=data,
        channel=chan.astype(np.int16),
        channels=channels,
    )


def _cuts(rng, b: FrameBatch, how: str) -> list[FrameBatch]:
    n = len(b)
    if how == "frames":
        return [b.take(slice(i, i + 1)) for i in range(n)]
    if how == "buses":  # in windows, one bus after the other: the others silent for a push
        out = []
        for lo in range(0, n, 40):
            w = np.zeros(n, bool)
            w[lo : lo + 40] = True
            out += [b.take(w & (b.channel == c)) for c in rng.permutation(len(b.channels))]
        return out
    if how == "empty-slots":  # the valid frames apart from the others
        valid = (b.data[:, 7] & 0x80) > 0
        out = []
        for lo in range(0, n, 25):
            w = np.zeros(n, bool)
            w[lo : lo + 25] = True
            out += [b.take(w & ~valid), b.take(w & valid)]
        return out
    edges = [0, *sorted(set(rng.integers(1, max(n, 2), 6).tolist()) - {n}), n]
    return [b.take(slice(x, y)) for x, y in zip(edges[:-1], edges[1:], strict=True)]


def _open_state(d: RadarDecoder) -> dict:
    return {s: (c.key, c.sensor, c.t, c.t_ref) for s, c in d._open.items()}


def _assert_same(a: Detections, b: Detections) -> None:
    assert len(a) == len(b)
    for f in fields(Detections):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True), f.name


@pytest.mark.parametrize("channels", [True, False], ids=["three buses", "one bus"])
def test_one_pass_assignment_equals_the_per_sensor_one(tmp_path, channels):
    v = parse_vehicle(Path(_vehicle(tmp_path, channels)).read_text(), tmp_path / "vehicle.toml")
    setup = load_radars(v.radar, v.sensors)
    names = ("can0", "can1", "can2", "can9") if channels else ("",)
    rng = np.random.default_rng(13)
    n_det = n_cycles = 0
    silent_open = 0  # pushes during which a sensor had a cycle open and its bus said nothing
    for _ in range(25):
        b = _soup(rng, int(rng.integers(1, 400)), names)
        for how in ("one", "random", "frames", "buses", "empty-slots"):
            new, ref = (
                BusDecoders(setup, record_cycles=True),
                BusDecoders(setup, record_cycles=True),
            )
            ref.decoder = _PerSensor(merge_buses(setup), record_cycles=True)
            parts = [b] if how == "one" else _cuts(rng, b, how)
            got, want = [], []
            for part in parts:
                if channels and len(part):
                    on = set(np.asarray(part.channels)[np.unique(part.channel)].tolist())
                    bus = merge_buses(setup).bus_of_sensor
                    names_of = {i: bb.channel for i, bb in enumerate(setup.buses)}
                    silent_open += any(names_of[bus[s]] not in on for s in new.decoder._open)
                got.append(new.push(part))
                want.append(ref.push(part))
                assert _open_state(new.decoder) == _open_state(ref.decoder)
            got.append(new.flush())
            want.append(ref.flush())
            for a, c in zip(got, want, strict=True):
                _assert_same(a, c)
            assert new.skips.as_dict() == ref.skips.as_dict()
            assert new.cycles == ref.cycles
            rec_new, rec_ref = new.cycle_records, ref.cycle_records
            assert len(rec_new) == len(rec_ref)
            assert all(np.array_equal(x, y) for x, y in zip(rec_new, rec_ref, strict=True))
            n_det += sum(len(a) for a in got)
            n_cycles += new.cycles
    # The soup did exercise what it is for: detections, many cycles, silent buses.
    assert n_det > 1000 and n_cycles > 500
    if channels:
        assert silent_open > 50
