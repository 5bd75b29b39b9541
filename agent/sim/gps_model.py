"""A consumer GNSS receiver on the probe's roof: 10 Hz NMEA with realistic errors.

* Fixes on whole 100 ms epochs of UTC. The position is the antenna's (the vehicle file's
  antenna offset from the centroid, turned by the heading), plus a slowly drifting bias
  (first-order Gauss-Markov, ~0.5-1.5 m rms per axis, correlation time tens of seconds:
  the multipath / atmosphere error a receiver's filter cannot remove) plus white noise
  (~0.25 m). ``bias_m`` instead holds the bias's size within a range (a receiver without
  corrections among buildings: 2-3 m for the whole trip), its direction and size drifting
  with the same correlation time.
* Speed and course from the antenna's true velocity (Doppler: centimetres per second of
  noise), the course's noise growing as the speed falls; below ~0.5 m/s the course is
  meaningless: the receiver holds its last value, which drifts.
* Course is clockwise from TRUE north: the grid azimuth of the motion plus the meridian
  convergence at the fix (about -1.8 degrees around Ann Arbor in UTM 17N).
* RMC and GGA every epoch (talker GN: a multi-constellation receiver), GSA and GSV once a
  second (a parser must pass them by). HDOP and satellites drift slowly.
* The host-time prefix is when the host read the line: the fix time + the receiver's output
  latency (30-80 ms, varying) + the serial transfer of the lines before it + the host
  clock's constant offset from UTC.
* A few damaged lines (a bad checksum, a line cut short, two lines run together) and
  optionally a short outage (no fix: status V, quality 0, empty fields).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from agent.geo.projection import UtmProjection

KNOTS_PER_MPS = 1.0 / 0.514444
_GSA_PRNS = ",".join(["05", "12", "15", "18", "20", "24", "25", "29"] + [""] * 4)


@dataclass
class GpsParams:
    rate_hz: float = 10.0
    talker: str = "GN"
    bias_sigma_m: tuple[float, float] = (0.5, 1.5)  # drawn per trip
    bias_tau_s: tuple[float, float] = (30.0, 90.0)
    # A bias of this size (m, drawn per trip, kept within the range) instead of the
    # per-axis Gauss-Markov of bias_sigma_m; None: the Gauss-Markov.
    bias_m: tuple[float, float] | None = None
    white_sigma_m: float = 0.25
    speed_sigma_mps: float = 0.04
    latency_s: tuple[float, float] = (0.030, 0.080)
    baud: int = 115200
    corrupt_prob: float = 0.002  # per line
    outage_s: float = 0.0  # a stretch without fix (0: none)
    altitude_m: float = 263.0  # Ann Arbor
    geoid_sep_m: float = -34.5


@dataclass
class GpsOutput:
    lines: list[str]  # the log lines, with their host-time prefix
    t_utc: np.ndarray  # per epoch
    lat_deg: np.ndarray  # reported
    lon_deg: np.ndarray
    speed_mps: np.ndarray
    course_deg: np.ndarray
    valid: np.ndarray  # bool
    corrupted_lines: list[int]  # 0-based indices into lines of deliberately damaged ones


def nmea_checksum(body: str) -> str:
    c = 0
    for ch in body.encode("ascii"):
        c ^= ch
    return f"{c:02X}"


def _sentence(body: str) -> str:
    return f"${body}*{nmea_checksum(body)}"


def _latlon_fields(lat: float, lon: float) -> str:
    la, lo = abs(lat), abs(lon)
    lad, lod = int(la), int(lo)
    lam, lom = (la - lad) * 60.0, (lo - lod) * 60.0
    if round(lam, 5) >= 60.0:
        lad, lam = lad + 1, 0.0
    if round(lom, 5) >= 60.0:
        lod, lom = lod + 1, 0.0
    return (
        f"{lad:02d}{lam:08.5f},{'N' if lat >= 0 else 'S'},"
        f"{lod:03d}{lom:08.5f},{'E' if lon >= 0 else 'W'}"
    )


def _gauss_markov(rng, n: int, dt: float, sigma: float, tau: float) -> np.ndarray:
    """First-order Gauss-Markov process: x_k = a x_{k-1} + sqrt(1 - a^2) sigma w_k."""
    a = math.exp(-dt / tau)
    w = rng.normal(0.0, sigma * math.sqrt(1 - a * a), n)
    w[0] = rng.normal(0.0, sigma)
    # A linear recurrence solved in closed form blockwise would be faster; a Python loop over
    # 18 000 epochs (30 minutes) takes ~5 ms and is exact.
    out = np.empty(n)
    x = 0.0
    for k, wk in enumerate(w.tolist()):
        x = a * x + wk if k else wk
        out[k] = x
    return out


BIAS_SIZE_WANDER = 0.25  # the held bias's size wanders this share of its range, rms
BIAS_TURN_RAD = 0.5  # and its direction this much, rms, over a correlation time


def held_bias(
    rng, n: int, dt: float, size_m: tuple[float, float], tau_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """A bias whose size stays within ``size_m`` for the whole trip: the size starts at a
    draw from the range and wanders inside it, the direction starts anywhere and turns, both
    as Gauss-Markov processes of correlation time ``tau_s``."""
    lo, hi = size_m
    m0 = rng.uniform(lo, hi)
    size = np.clip(m0 + _gauss_markov(rng, n, dt, BIAS_SIZE_WANDER * (hi - lo), tau_s), lo, hi)
    phi = rng.uniform(0.0, 2 * math.pi) + _gauss_markov(rng, n, dt, BIAS_TURN_RAD, tau_s)
    return size * np.cos(phi), size * np.sin(phi)


def simulate_gps(
    traj,
    antenna_x_m: float,
    antenna_y_m: float,
    proj: UtmProjection,
    host_offset_s: float,
    rng: np.random.Generator,
    params: GpsParams | None = None,
) -> GpsOutput:
    P = params or GpsParams()
    dt = 1.0 / P.rate_hz
    k0 = math.ceil(traj.t_start * P.rate_hz - 1e-6)
    k1 = math.floor(traj.t_end * P.rate_hz + 1e-6)
    t = np.arange(k0, k1 + 1) / P.rate_hz  # whole epochs of UTC
    n = t.size
    x, y, h, v, w = traj.at(t)
    c, s = np.cos(h), np.sin(h)
    ax = x + c * antenna_x_m - s * antenna_y_m
    ay = y + s * antenna_x_m + c * antenna_y_m
    # The antenna's velocity: the car's plus the yaw rate's sweep of the antenna's arm.
    vx = v * c - w * (s * antenna_x_m + c * antenna_y_m)
    vy = v * s + w * (c * antenna_x_m - s * antenna_y_m)
    if P.bias_m is None:
        sig_b = rng.uniform(*P.bias_sigma_m)
        tau = rng.uniform(*P.bias_tau_s)
        ex = _gauss_markov(rng, n, dt, sig_b, tau) + rng.normal(0, P.white_sigma_m, n)
        ey = _gauss_markov(rng, n, dt, sig_b, tau) + rng.normal(0, P.white_sigma_m, n)
    else:
        bx, by = held_bias(rng, n, dt, P.bias_m, rng.uniform(*P.bias_tau_s))
        ex = bx + rng.normal(0, P.white_sigma_m, n)
        ey = by + rng.normal(0, P.white_sigma_m, n)
    lon, lat = proj.inverse(ax + ex, ay + ey)
    conv = proj.convergence_deg(lat, lon)
    # Doppler speed: small noise, never negative.
    vxm = vx + rng.normal(0, P.speed_sigma_mps, n)
    vym = vy + rng.normal(0, P.speed_sigma_mps, n)
    speed = np.hypot(vxm, vym)
    grid_az = (90.0 - np.degrees(np.arctan2(vym, vxm))) % 360.0
    course = (grid_az + conv) % 360.0
    # Stopped: the course is whatever the receiver held, drifting.
    slow = speed < 0.5
    drift = rng.normal(0, 0.8, n).tolist()
    held = course.tolist()
    last = held[0] if not slow[0] else float(rng.uniform(0, 360))
    for k, is_slow in enumerate(slow.tolist()):
        if is_slow:
            last = (last + drift[k]) % 360.0
            held[k] = last
        else:
            last = held[k]
    course = np.asarray(held)
    # Satellites and HDOP: slow random walks within receiver-typical ranges.
    sats = np.clip(np.round(11 + np.cumsum(rng.normal(0, 0.05, n))), 6, 20).astype(int)
    hdop = np.clip(0.9 + 0.25 * np.sin(np.arange(n) / 700.0 + rng.uniform(0, 6)), 0.6, 2.5)
    hdop = hdop + 0.02 * (12 - sats)
    valid = np.ones(n, bool)
    if P.outage_s > 0 and n > 20:
        a = int(rng.integers(n // 4, n // 2))
        valid[a : a + int(P.outage_s * P.rate_hz)] = False
    latency = rng.uniform(*P.latency_s, n)
    lines: list[str] = []
    host_t: list[float] = []
    talker = P.talker
    char_s = 10.0 / P.baud
    gsv_fields = _gsv_fields(rng)
    tl = t.tolist()
    for k in range(n):
        tk = tl[k]
        sec = math.floor(tk + 1e-9)
        cs_ = int(round((tk - sec) * 100))
        if cs_ == 100:
            sec, cs_ = sec + 1, 0
        tm = _utc(sec)
        hhmmss = f"{tm[3]:02d}{tm[4]:02d}{tm[5]:02d}.{cs_:02d}"
        ddmmyy = f"{tm[2]:02d}{tm[1]:02d}{tm[0] % 100:02d}"
        if valid[k]:
            ll = _latlon_fields(float(lat[k]), float(lon[k]))
            rmc = (
                f"{talker}RMC,{hhmmss},A,{ll},{speed[k] * KNOTS_PER_MPS:.3f},"
                f"{course[k]:.2f},{ddmmyy},,,A"
            )
            gga = (
                f"{talker}GGA,{hhmmss},{ll},1,{sats[k]:02d},{hdop[k]:.2f},"
                f"{P.altitude_m + ey[k] * 1.5:.1f},M,{P.geoid_sep_m:.1f},M,,"
            )
        else:
            rmc = f"{talker}RMC,{hhmmss},V,,,,,,,{ddmmyy},,,N"
            gga = f"{talker}GGA,{hhmmss},,,,,0,{sats[k] // 3:02d},99.99,,,,,,"
        sentences = [_sentence(rmc), _sentence(gga)]
        if cs_ == 0:  # once a second: DOP and satellites in view
            h_k = hdop[k]
            sentences.append(
                _sentence(f"{talker}GSA,A,3,{_GSA_PRNS},{h_k * 1.6:.2f},{h_k:.2f},{h_k * 1.3:.2f}")
            )
            sentences += [_sentence(b) for b in gsv_fields]
        t_line = tk + latency[k] + host_offset_s
        for sen in sentences:
            t_line += (len(sen) + 2) * char_s
            lines.append(sen)
            host_t.append(t_line)
    corrupted = _corrupt(lines, rng, P.corrupt_prob)
    out = [f"({ht:.6f}) {ln}" for ht, ln in zip(host_t, lines, strict=True)]
    return GpsOutput(out, t, lat, lon, speed, course, valid, corrupted)


def _gsv_fields(rng) -> list[str]:
    prns = [5, 12, 15, 18, 20, 24, 25, 29, 31, 2, 10, 13]
    sats = [
        (p, int(rng.integers(10, 85)), int(rng.integers(0, 360)), int(rng.integers(22, 48)))
        for p in prns
    ]
    out = []
    n_msg = math.ceil(len(sats) / 4)
    for i in range(n_msg):
        chunk = sats[4 * i : 4 * i + 4]
        body = ",".join(f"{p:02d},{e:02d},{a:03d},{snr:02d}" for p, e, a, snr in chunk)
        out.append(f"GPGSV,{n_msg},{i + 1},{len(sats):02d},{body}")
    return out


def _utc(sec: int) -> tuple[int, int, int, int, int, int]:
    g = time.gmtime(sec)
    return g.tm_year, g.tm_mon, g.tm_mday, g.tm_hour, g.tm_min, g.tm_sec


def _corrupt(lines: list[str], rng, prob: float) -> list[int]:
    """Damages a few lines in place the way serial links do; returns their indices."""
    idx = np.flatnonzero(rng.random(len(lines)) < prob).tolist()
    done = []
    for i in idx:
        ln = lines[i]
        kind = rng.integers(0, 3)
        if kind == 0:  # a flipped character: the checksum no longer matches
            j = int(rng.integers(7, max(8, len(ln) - 4)))
            ch = ln[j]
            repl = "7" if ch != "7" else "3"
            lines[i] = ln[:j] + repl + ln[j + 1 :]
        elif kind == 1:  # cut short (bytes lost)
            lines[i] = ln[: int(rng.integers(10, max(11, len(ln) - 3)))]
        else:  # the start of the next sentence lost: two run together
            lines[i] = ln[: int(rng.integers(15, max(16, len(ln) - 3)))] + "$GNG"
        done.append(i)
    return done
