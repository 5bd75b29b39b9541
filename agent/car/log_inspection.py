"""What a CAN log holds, per channel and per radar sensor: `parkagent inspect`'s logic.

Pure: frames (FrameBatch) go in, and with the vehicle's radar setup the decoder's
detections; with the GPS the front end's placed points (their ground speed and DynProp);
a report (a dict) and its text come out. No files, no sockets.

Per channel: frames (CAN FD among them), the span and rate, the ids the profile reads, the
other ids of its DBC (known, ignored) and the unknown ones (the most frequent listed).
Per sensor: cycles assembled and their rate, detections per cycle, the ranges of distance,
azimuth and speed (5th, 50th and 95th percentiles and the extremes), what its velocity is
made of (agent.car.radar.motion), and with the GPS the share that the moving-object filter
would remove and why (the radar's DynProp; the ground speed). Per bus: what the decoder
skipped, CRC failures among it.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from agent.car.can_frames import FrameBatch, format_key
from agent.car.points import ProjectedPoints
from agent.car.radar.decoder import R_CRC, BusDecoders
from agent.car.radar.detections import (
    DYNPROP_CROSSING_MOVING,
    DYNPROP_MOVING,
    DYNPROP_ONCOMING,
    Detections,
)
from agent.car.radar.motion import VELOCITY_KINDS, velocity_kind
from agent.car.radar.profile import RadarSetup
from agent.model.errors import SkipCounter

TOP_UNKNOWN = 5  # unknown ids listed by name per channel
_MOVING = (DYNPROP_MOVING, DYNPROP_ONCOMING, DYNPROP_CROSSING_MOVING)
# Histogram bins for the percentiles (a log of hours is summed, not kept).
_BINS = {
    "range_m": np.linspace(0.0, 300.0, 3001),
    "azimuth_deg": np.linspace(-180.0, 180.0, 3601),
    "speed_mps": np.linspace(-100.0, 100.0, 2001),
}
QUANTILES = (0.05, 0.5, 0.95)


@dataclass
class _Spread:
    """Min, max and a fine histogram of one quantity (percentiles without keeping it)."""

    bins: np.ndarray
    counts: np.ndarray = None
    lo: float = np.inf
    hi: float = -np.inf

    def __post_init__(self):
        self.counts = np.zeros(self.bins.size - 1, np.int64)

    def add(self, v: np.ndarray) -> None:
        v = v[np.isfinite(v)]
        if v.size:
            self.lo, self.hi = min(self.lo, float(v.min())), max(self.hi, float(v.max()))
            self.counts += np.histogram(np.clip(v, self.bins[0], self.bins[-1]), self.bins)[0]

    def summary(self) -> dict | None:
        n = int(self.counts.sum())
        if n == 0:
            return None
        cum = np.cumsum(self.counts) / n
        mids = 0.5 * (self.bins[1:] + self.bins[:-1])
        q = {f"p{int(p * 100)}": round(float(mids[np.searchsorted(cum, p)]), 2) for p in QUANTILES}
        return {"min": round(self.lo, 2), **q, "max": round(self.hi, 2)}


@dataclass
class _Channel:
    frames: int = 0
    fd: int = 0
    t_first: float = np.inf
    t_last: float = -np.inf
    ids: Counter = field(default_factory=Counter)


@dataclass
class _Sensor:
    detections: int = 0
    spreads: dict = field(default_factory=lambda: {k: _Spread(b) for k, b in _BINS.items()})
    kinds: Counter = field(default_factory=Counter)
    points: int = 0
    moving_dynprop: int = 0
    moving_speed: int = 0
    speed_known: int = 0


class LogInspector:
    """Push the log's batches (and the placed points, with a GPS); read report()."""

    def __init__(self, setup: RadarSetup | None, max_ground_speed_mps: float = 1.0):
        self.setup = setup
        self.max_ground_speed_mps = max_ground_speed_mps
        self.decoder = BusDecoders(setup, record_cycles=True) if setup is not None else None
        self.channels: dict[str, _Channel] = {}
        self.sensors: dict[int, _Sensor] = {}
        self._with_points = False

    def push(self, batch: FrameBatch) -> Detections:
        if not len(batch):
            return Detections.empty()
        for code, name in enumerate(batch.channels):
            sel = batch.channel == code
            n = int(sel.sum())
            if not n:
                continue
            ch = self.channels.setdefault(name, _Channel())
            ch.frames += n
            ch.fd += int(batch.fd[sel].sum())
            t = batch.t[sel]
            ch.t_first, ch.t_last = min(ch.t_first, float(t.min())), max(ch.t_last, float(t.max()))
            ids, counts = np.unique(batch.can_id[sel], return_counts=True)
            ch.ids.update(dict(zip(ids.tolist(), counts.tolist(), strict=True)))
        if self.decoder is None:
            return Detections.empty()
        det = self.decoder.push(batch)
        self._add(det)
        return det

    def flush(self) -> Detections:
        if self.decoder is None:
            return Detections.empty()
        det = self.decoder.flush()
        self._add(det)
        return det

    def _add(self, det: Detections) -> None:
        if not len(det):
            return
        rng = np.hypot(det.dist_long_m, det.dist_lat_m)
        az = np.degrees(np.arctan2(det.dist_lat_m, det.dist_long_m))
        # The relative speed as the radar gives it: its range rate where it measures one,
        # else its longitudinal speed.
        speed = np.where(np.isfinite(det.range_rate_mps), det.range_rate_mps, det.vrel_long_mps)
        kind = velocity_kind(
            det.vrel_long_mps, det.vrel_lat_mps, det.range_rate_mps, det.tangential_mps
        )
        for s in np.unique(det.sensor).tolist():
            m = det.sensor == s
            st = self.sensors.setdefault(int(s), _Sensor())
            st.detections += int(m.sum())
            st.spreads["range_m"].add(rng[m])
            st.spreads["azimuth_deg"].add(az[m])
            st.spreads["speed_mps"].add(speed[m])
            k, c = np.unique(kind[m], return_counts=True)
            st.kinds.update(dict(zip(k.tolist(), c.tolist(), strict=True)))

    def add_points(self, points: ProjectedPoints) -> None:
        """Placed points (a closed segment's, from the front end): the moving filter's view."""
        self._with_points = True
        moving = np.isin(points.dyn_prop, _MOVING)
        gs = points.ground_speed_mps
        fast = ~moving & np.isfinite(gs) & (gs > self.max_ground_speed_mps)
        for s in np.unique(points.sensor).tolist():
            m = points.sensor == s
            st = self.sensors.setdefault(int(s), _Sensor())
            st.points += int(m.sum())
            st.moving_dynprop += int((moving & m).sum())
            st.moving_speed += int((fast & m).sum())
            st.speed_known += int((np.isfinite(gs) & m).sum())

    # --- the report ------------------------------------------------------------------------

    def report(self) -> dict:
        out: dict = {"channels": {}, "sensors": {}, "buses": {}}
        bus_of = {}
        if self.setup is not None:
            for b in self.setup.buses:
                for s in b.sensor_ids:
                    bus_of[s] = b
        for name, ch in sorted(self.channels.items()):
            span = ch.t_last - ch.t_first
            used, known = self._ids(name)
            by_kind = Counter()
            unknown = Counter()
            for cid, n in ch.ids.items():
                if cid in used:
                    by_kind["read"] += n
                elif cid in known:
                    by_kind["known"] += n
                else:
                    by_kind["unknown"] += n
                    unknown[cid] = n
            out["channels"][name or "(unnamed)"] = {
                "frames": ch.frames,
                "can_fd_frames": ch.fd,
                "span_s": round(span, 3),
                "rate_hz": round(ch.frames / span, 1) if span > 0 else None,
                "ids": len(ch.ids),
                "frames_read": by_kind["read"],
                "frames_other_dbc_ids": by_kind["known"],
                "frames_unknown_ids": by_kind["unknown"],
                "unknown_ids": {
                    f"0x{format_key(i)}": n for i, n in unknown.most_common(TOP_UNKNOWN)
                },
            }
        cycles = self._cycles()
        for s in sorted(set(self.sensors) | set(cycles) | set(bus_of)):  # all, even silent
            st = self.sensors.get(s, _Sensor())
            n_cyc, span = cycles.get(s, (0, 0.0))
            b = bus_of.get(s)
            row = {
                "channel": None if b is None else b.channel,
                "cycles": n_cyc,
                "cycle_rate_hz": round((n_cyc - 1) / span, 2) if span > 0 and n_cyc > 1 else None,
                "detections": st.detections,
                "detections_per_cycle": round(st.detections / n_cyc, 2) if n_cyc else None,
                "range_m": st.spreads["range_m"].summary(),
                "azimuth_deg": st.spreads["azimuth_deg"].summary(),
                "relative_speed_mps": st.spreads["speed_mps"].summary(),
                "velocity": {VELOCITY_KINDS[k]: n for k, n in sorted(st.kinds.items())},
            }
            if self._with_points:
                row["placed"] = st.points
                row["moving_dynprop"] = st.moving_dynprop
                row["moving_ground_speed"] = st.moving_speed
                row["ground_speed_known"] = st.speed_known
            out["sensors"][str(s)] = row
        if self.decoder is not None:
            for b in self.setup.buses:
                out["buses"][b.channel or "(any)"] = {
                    "profile": b.name,
                    "sensors": list(b.sensor_ids),
                    "cycles": sum(cycles.get(s, (0, 0.0))[0] for s in b.sensor_ids),
                }
            skips = self.decoder.skips
            out["crc_failed"] = int(skips.counts.get(R_CRC, 0))
            out["skipped"] = skips.as_dict()
        out["with_gps"] = self._with_points
        return out

    def _ids(self, channel: str) -> tuple[set[int], set[int]]:
        if self.setup is None:
            return set(), set()
        used: set[int] = set()
        known: set[int] = set()
        for b in self.setup.buses:
            if b.channel is None or b.channel == channel:
                used |= set(b.can_ids())
                known |= b.known_ids()
        return used, known

    def _cycles(self) -> dict[int, tuple[int, float]]:
        """(cycles, span of their times) per sensor, from the decoder's cycle records."""
        if self.decoder is None:
            return {}
        recs = self.decoder.cycle_records
        if not recs:
            return {}
        a = np.concatenate(recs)
        out = {}
        for s in np.unique(a[:, 1]).astype(int).tolist():
            t = a[a[:, 1] == s, 0]
            out[s] = (int(t.size), float(t.max() - t.min()))
        return out

    def skips(self) -> SkipCounter:
        return self.decoder.skips if self.decoder is not None else SkipCounter()


def detection_records(det: Detections, channel_of: dict[int, str | None]) -> list[dict]:
    """The detections as JSON-ready records (``parkagent inspect --dump``): the measured
    fields only (a velocity component the radar does not give is left out)."""
    rows = []
    rng = np.hypot(det.dist_long_m, det.dist_lat_m)
    az = np.degrees(np.arctan2(det.dist_lat_m, det.dist_long_m))
    optional = (
        "vrel_long_mps",
        "vrel_lat_mps",
        "range_rate_mps",
        "tangential_mps",
        "rcs_dbsm",
        "prob_exist",
    )
    cols = {k: getattr(det, k) for k in optional}
    for i in range(len(det)):
        s = int(det.sensor[i])
        r = {
            "t": round(float(det.t[i]), 6),
            "channel": channel_of.get(s),
            "sensor": s,
            "obj_id": int(det.obj_id[i]),
            "x_m": round(float(det.dist_long_m[i]), 3),
            "y_m": round(float(det.dist_lat_m[i]), 3),
            "range_m": round(float(rng[i]), 3),
            "azimuth_deg": round(float(az[i]), 2),
        }
        for k, v in cols.items():
            x = float(v[i])
            if np.isfinite(x):
                r[k] = round(x, 4)
        if int(det.dyn_prop[i]) != 4:
            r["dyn_prop"] = int(det.dyn_prop[i])
        rows.append(r)
    return rows


def format_report(report: dict, title: str) -> str:
    """The report as the text `parkagent inspect` prints."""
    lines = [title]
    for name, c in report["channels"].items():
        rate = f"{c['rate_hz']:.0f}/s" if c["rate_hz"] else "-"
        fd = f", {c['can_fd_frames']} CAN FD" if c["can_fd_frames"] else ""
        lines.append(
            f"channel {name}: {c['frames']} frames{fd} in {c['span_s']:.1f} s ({rate}), "
            f"{c['ids']} ids: {c['frames_read']} read by the profile, "
            f"{c['frames_other_dbc_ids']} other ids of its DBC, "
            f"{c['frames_unknown_ids']} unknown ids"
        )
        if c["unknown_ids"]:
            top = ", ".join(f"{k} ({n})" for k, n in c["unknown_ids"].items())
            lines.append(f"  unknown ids, most frequent: {top}")
    if not report["sensors"] and report["buses"]:
        lines.append("no sensor decoded anything: check the channels, the ids and the profile")
    for s, r in report["sensors"].items():
        on = f" on {r['channel']}" if r["channel"] else ""
        rate = f" at {r['cycle_rate_hz']:.1f} Hz" if r["cycle_rate_hz"] else ""
        per = f", {r['detections_per_cycle']:.1f} a cycle" if r["detections_per_cycle"] else ""
        lines.append(
            f"sensor {s}{on}: {r['cycles']} cycles{rate}, {r['detections']} detections{per}"
        )
        if not r["cycles"]:
            logged = ", ".join(report["channels"]) or "none"
            lines.append(
                f"  nothing decoded: is its channel in the log (the log's: {logged}), and "
                "are its ids the profile's (see the channels' unknown ids)?"
            )
        for key, label in (
            ("range_m", "range m"),
            ("azimuth_deg", "azimuth deg"),
            ("relative_speed_mps", "rel. speed m/s"),
        ):
            v = r[key]
            if v:
                lines.append(
                    f"  {label:<15} {v['min']:8.2f} .. {v['max']:8.2f}   "
                    f"(p5 {v['p5']:.2f}, median {v['p50']:.2f}, p95 {v['p95']:.2f})"
                )
        if r["velocity"]:
            lines.append("  velocity: " + ", ".join(f"{k} {n}" for k, n in r["velocity"].items()))
        if "placed" in r:
            placed = r["placed"]
            if placed:
                dyn, fast = r["moving_dynprop"], r["moving_ground_speed"]
                lines.append(
                    f"  moving: {100 * (dyn + fast) / placed:.1f} % of {placed} placed points "
                    f"({dyn} by the radar's DynProp, {fast} by their ground speed; "
                    f"ground speed known for {r['ground_speed_known']})"
                )
            else:
                lines.append("  no point placed (no GPS fix at the detections' times?)")
    for bus, b in report["buses"].items():
        lines.append(f"bus {bus} ({b['profile']}, sensors {b['sensors']}): {b['cycles']} cycles")
    if report["buses"]:
        crc = report.get("crc_failed", 0)
        lines.append(f"point cycles whose CRC-16 failed: {crc}" if crc else "no CRC failures")
        if not report.get("skipped"):
            lines.append("the decoder skipped nothing")
    for reason, n in report.get("skipped", {}).items():
        lines.append(f"skipped {n}: {reason}")
    if report["buses"] and not report["with_gps"]:
        lines.append("no GPS log: the moving-object filter's share is not known (give --gps)")
    return "\n".join(lines)
