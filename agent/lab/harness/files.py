"""The trip files the harness plays: reading them (frames, the GPS schedule, the logged
interfaces), cutting a trip's first seconds, shifting the GPS clock for the sensitivity
runs, stretching a trip in time, and writing a trip as it was actually played.

Stretching (``--rate R``, R < 1 slower): radar times and NMEA host prefixes are stretched
around the first radar frame, and the UTC times inside the sentences alike (checksums
redone), so the clock relation is kept; the speed fields and the radar's relative
velocities are left as they were (they agree with each other, so stationary objects stay
stationary), which makes the positions along the path the same but the segmenter's time
rules (GPS gap, maximum duration) see a slower car.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import re
import shutil
from pathlib import Path

from agent.car.can_frames import FrameBatch
from agent.car.io.candump import write_frames
from agent.car.io.canlog import read_can_log
from agent.car.trip import find_trip
from agent.lab.sim.writer import copy_vehicle_file
from agent.model.errors import InputError, SkipCounter

_PREFIX = re.compile(r"^\((\d+(?:\.\d+)?)\)\s*(.*)$")
_SENTENCE = re.compile(r"\$([A-Z]{2})([A-Z]{3}),([^*$]*)\*([0-9A-Fa-f]{2})")
_TIME_FIELD = {"RMC": 0, "GGA": 0, "GNS": 0, "GST": 0, "ZDA": 0, "GLL": 4, "GBS": 0}


def nmea_checksum(body: str) -> str:
    """The two hex digits after an NMEA sentence's *: XOR of the body's characters."""
    c = 0
    for ch in body:
        c ^= ord(ch)
    return f"{c:02X}"


def split_prefix(line: str) -> tuple[float | None, str]:
    m = _PREFIX.match(line)
    if not m:
        return None, line
    return float(m.group(1)), m.group(2)


def _tod(text: str) -> float | None:
    if len(text) < 6 or not text[:6].isdigit():
        return None
    try:
        frac = float(text[6:]) if len(text) > 6 else 0.0
    except ValueError:
        return None
    return int(text[0:2]) * 3600 + int(text[2:4]) * 60 + int(text[4:6]) + frac


def _fmt_tod(seconds: float, decimals: int) -> str:
    seconds = round(seconds % 86400.0, decimals)
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    sec = f"{s:0{3 + decimals}.{decimals}f}" if decimals else f"{int(round(s)):02d}"
    return f"{int(h):02d}{int(m):02d}{sec}"


class NmeaStretcher:
    """Rewrites the UTC time (and RMC/ZDA date) of every sentence with a good checksum so
    that UTC runs at ``1/rate`` around the anchor; damaged sentences stay as they were."""

    def __init__(self, rate: float, anchor_utc: float):
        self.rate = rate
        self.anchor = anchor_utc
        self.day: float | None = None  # epoch seconds of the current UTC midnight

    def utc_of(self, kind: str, fields: list[str]) -> float | None:
        idx = _TIME_FIELD.get(kind)
        if idx is None or idx >= len(fields):
            return None
        tod = _tod(fields[idx])
        if tod is None:
            return None
        if kind == "RMC" and len(fields) > 8 and len(fields[8]) == 6 and fields[8].isdigit():
            d = fields[8]
            day = dt.datetime(2000 + int(d[4:6]), int(d[2:4]), int(d[0:2]), tzinfo=dt.UTC)
            self.day = day.timestamp()
        if self.day is None:
            return None
        return self.day + tod

    def sentence(self, m: re.Match) -> str:
        talker, kind, rest, cs = m.groups()
        body = f"{talker}{kind},{rest}"
        if nmea_checksum(body) != cs.upper():
            return m.group(0)
        fields = rest.split(",")
        utc = self.utc_of(kind, fields)
        if utc is None:
            return m.group(0)
        new = self.anchor + (utc - self.anchor) / self.rate
        idx = _TIME_FIELD[kind]
        old = fields[idx]
        decimals = len(old) - 7 if len(old) > 7 else 0
        fields[idx] = _fmt_tod(new, max(decimals, 2 if self.rate != 1 else decimals))
        when = dt.datetime.fromtimestamp(new, dt.UTC)
        if kind == "RMC" and len(fields) > 8 and fields[8]:
            fields[8] = when.strftime("%d%m%y")
        if kind == "ZDA" and len(fields) > 3:
            fields[1], fields[2], fields[3] = (
                when.strftime("%d"),
                when.strftime("%m"),
                str(when.year),
            )
        body = f"{talker}{kind}," + ",".join(fields)
        return f"${body}*{nmea_checksum(body)}"

    def line(self, text: str) -> str:
        return _SENTENCE.sub(self.sentence, text)


def first_utc(gps_path: Path) -> float | None:
    s = NmeaStretcher(1.0, 0.0)
    for raw in gps_path.read_text(errors="replace").splitlines():
        _, text = split_prefix(raw)
        for m in _SENTENCE.finditer(text):
            talker, kind, rest, cs = m.groups()
            if nmea_checksum(f"{talker}{kind},{rest}") != cs.upper():
                continue
            utc = s.utc_of(kind, rest.split(","))
            if utc is not None:
                return utc
    return None


def median_host_minus_utc(gps_path: Path) -> float:
    s = NmeaStretcher(1.0, 0.0)
    diffs = []
    for raw in gps_path.read_text(errors="replace").splitlines():
        th, text = split_prefix(raw)
        if th is None:
            continue
        for m in _SENTENCE.finditer(text):
            talker, kind, rest, cs = m.groups()
            if kind != "RMC" or nmea_checksum(f"{talker}{kind},{rest}") != cs.upper():
                continue
            utc = s.utc_of(kind, rest.split(","))
            if utc is not None:
                diffs.append(th - utc)
    diffs.sort()
    return diffs[len(diffs) // 2] if diffs else 0.0


def stretch_trip(trip, rate: float, out_dir: Path):
    """A copy of the trip played at ``rate`` (stretched as the module docstring says);
    returns its TripFiles. The radar log must be candump -L (what canplayer plays)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    anchor_host = None
    radar_out = out_dir / "radar.log"
    with open(trip.radar, errors="replace") as src, open(radar_out, "w") as dst:
        for raw in src:
            th, rest = split_prefix(raw.rstrip("\n"))
            if th is None:
                dst.write(raw)
                continue
            if anchor_host is None:
                anchor_host = th
            dst.write(f"({anchor_host + (th - anchor_host) / rate:.6f}) {rest}\n")
    if anchor_host is None:
        raise InputError(trip.radar, "no candump -L lines with a timestamp to play")
    # The UTC anchor sits where the host anchor sits on the GPS clock, so that host - UTC
    # (clock offset + receiver latency) keeps its value.
    anchor_utc = anchor_host - median_host_minus_utc(trip.gps)
    stretcher = NmeaStretcher(rate, anchor_utc)
    with open(out_dir / "gps.nmea", "w") as dst:
        for raw in trip.gps.read_text(errors="replace").splitlines():
            th, text = split_prefix(raw)
            text = stretcher.line(text)
            if th is not None:
                dst.write(f"({anchor_host + (th - anchor_host) / rate:.6f}) {text}\n")
            else:
                dst.write(text + "\n")
    copy_vehicle_file(trip.vehicle, out_dir)
    if trip.map is not None:
        shutil.copyfile(trip.map, out_dir / "map.geojson")
    return find_trip(out_dir)


def slice_trip(src: str | Path, dst: str | Path, seconds: float) -> Path:
    """The first ``seconds`` of a trip (from its first radar frame) as a trip directory
    (radar.log and gps.nmea cut, vehicle and map copied)."""
    files = find_trip(src)
    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    t0 = None
    with open(files.radar, errors="replace") as f, open(dst / "radar.log", "w") as out:
        for raw in f:
            th, _ = split_prefix(raw)
            if th is None:
                continue
            t0 = th if t0 is None else t0
            if th >= t0 + seconds:
                break
            out.write(raw)
    if t0 is None:
        raise InputError(files.radar, "no candump -L lines with a timestamp")
    with open(dst / "gps.nmea", "w") as out:
        for raw in files.gps.read_text(errors="replace").splitlines():
            th, _ = split_prefix(raw)
            if th is None or th < t0 + seconds:
                out.write(raw + "\n")
    copy_vehicle_file(files.vehicle, dst)
    if files.map is not None:
        shutil.copyfile(files.map, dst / "map.geojson")
    return dst


def shift_gps(trip, shift_s: float, out_path: Path):
    """The trip with its NMEA host prefixes shifted by ``shift_s`` (the radar clock shifted
    by -shift_s against the GPS): the sensitivity runs. Returns TripFiles."""
    with open(out_path, "w") as dst:
        for raw in trip.gps.read_text(errors="replace").splitlines():
            th, text = split_prefix(raw)
            dst.write(f"({th + shift_s:.6f}) {text}\n" if th is not None else raw + "\n")
    return find_trip(trip.radar.parent, radar=trip.radar, gps=out_path, vehicle=trip.vehicle,
                     stall_map=trip.map)  # fmt: skip


def gps_schedule(gps_path: Path, t0_radar: float) -> list[tuple[float, str]]:
    """(seconds after the first radar frame, sentence) for every line of the NMEA log."""
    out = []
    for raw in gps_path.read_text(errors="replace").splitlines():
        th, text = split_prefix(raw)
        if not text.strip():
            continue
        if th is None:
            raise InputError(
                gps_path,
                "the harness needs the host-time prefix on every line to know when it was "
                "received: (1700000000.123456) $GPRMC,...",
            )
        out.append((th - t0_radar, text))
    out.sort(key=lambda x: x[0])
    return out


def radar_frames(radar_path: Path):
    """The log's frames as one FrameBatch (all of them, in file order)."""
    return FrameBatch.concat(list(read_can_log(radar_path, SkipCounter())))


def candump_interfaces(radar_path: Path, limit: int = 5000) -> list[str]:
    names: list[str] = []
    with open(radar_path, errors="replace") as f:
        for i, raw in enumerate(f):
            parts = raw.split()
            if len(parts) >= 3 and parts[1] not in names:
                names.append(parts[1])
            if i >= limit:
                break
    return names or ["can0"]


def write_as_played(trip, frames, frame_times, gps_played: list[tuple[float, str]], out_dir: Path):
    """The trip as the players actually played it: the frames that went out (finite
    ``frame_times``), stamped with those times, in candump -L, and the NMEA lines written,
    prefixed with the times the writes completed; vehicle file and map copied. The replay
    of this is the replay of what the daemon received, whatever lateness a loaded machine
    gave the players. Returns TripFiles."""
    import numpy as np

    out_dir.mkdir(parents=True, exist_ok=True)
    times = np.asarray(frame_times, float)
    sent = np.isfinite(times)
    played = dataclasses.replace(frames.take(sent), t=times[sent])
    write_frames(out_dir / "radar.log", played)
    with open(out_dir / "gps.nmea", "w") as f:
        f.writelines(f"({t:.6f}) {text}\n" for t, text in gps_played)
    copy_vehicle_file(trip.vehicle, out_dir)
    if trip.map is not None:
        shutil.copyfile(trip.map, out_dir / "map.geojson")
    return find_trip(out_dir)
