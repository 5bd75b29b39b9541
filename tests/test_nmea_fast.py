"""The NMEA parser's fast path against its general path (``NmeaParser(fast=False)``).

The fast path reads the usual line (one RMC/GGA of plain fields, or a type not used) with
one regex and hands every other line to the general path; both must give the same output
bit for bit: the fixes, the skip counts with their first locations, the ignored counts, the
counters, and which line completed each fix. Checked on every real receiver log of
tests/data/gpsd-nmea/, the shipped and the second-opinion trips, and those trips' lines
damaged one character at a time.
"""

from __future__ import annotations

import random
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from agent.car.gps.fixes import Fixes
from agent.car.gps.nmea import _FOLD_MAX_CHARS, NmeaParser, _xor, _xor_short
from agent.car.io.nmealog import iter_nmea_lines

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"
CORPUS = sorted((DATA / "gpsd-nmea").glob("*.log"))
TRIPS = sorted((ROOT / "replay_logs").glob("*/gps.nmea")) + sorted(
    (DATA / "second-opinion").glob("*/gps.nmea")
)


def _run(lines: list, fast: bool, one_at_a_time: bool) -> tuple[Fixes, list[int], NmeaParser]:
    """The fixes, the number of the line whose feed returned each, and the parser."""
    p = NmeaParser(fast=fast)
    parts, at = [], []
    if one_at_a_time:
        for n, line in enumerate(lines, 1):
            got = p.feed([line], where_prefix="gps.nmea", first_line=n)
            parts.append(got)
            at += [n] * len(got)
    else:
        got = p.feed(lines, where_prefix="gps.nmea")
        parts.append(got)
        at += [len(lines)] * len(got)
    last = p.flush()
    parts.append(last)
    at += [len(lines) + 1] * len(last)
    return Fixes.concat(parts), at, p


def _bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a).tobytes()


def assert_same(lines: list, one_at_a_time: bool = True) -> int:
    """Both paths over ``lines``; returns the number of fixes."""
    f_old, at_old, old = _run(lines, fast=False, one_at_a_time=one_at_a_time)
    f_new, at_new, new = _run(lines, fast=True, one_at_a_time=one_at_a_time)
    for c in fields(Fixes):
        a, b = getattr(f_old, c.name), getattr(f_new, c.name)
        assert a.dtype == b.dtype, c.name
        assert _bits(a) == _bits(b), c.name
    assert at_old == at_new
    assert old.skips.counts == new.skips.counts
    assert old.skips.examples == new.skips.examples
    assert old.ignored == new.ignored
    assert (old.lines, old.sentences, old.fixes, old.host_time_seen) == (
        new.lines,
        new.sentences,
        new.fixes,
        new.host_time_seen,
    )
    assert old._ref_t == new._ref_t or (old._ref_t != old._ref_t and new._ref_t != new._ref_t)
    return len(f_old)


@pytest.mark.parametrize("path", CORPUS, ids=lambda p: p.name)
def test_gpsd_logs_give_the_same_on_both_paths(path):
    lines = list(iter_nmea_lines(path))
    assert_same(lines, one_at_a_time=True)
    assert_same(lines, one_at_a_time=False)


@pytest.mark.parametrize("path", TRIPS, ids=lambda p: p.parent.name)
def test_trips_give_the_same_on_both_paths(path):
    lines = list(iter_nmea_lines(path))
    assert assert_same(lines, one_at_a_time=True) > 100
    assert assert_same(lines, one_at_a_time=False) > 100


def test_the_corpora_are_all_there():
    assert len(CORPUS) == 114
    assert len(TRIPS) == 9


def test_the_fast_path_takes_the_trips_usual_lines():
    # not a speed test: that the fast path is the one used, so the checks above compare two
    # different readings (a fast path that always declined would pass them trivially)
    p = NmeaParser()
    lines = list(iter_nmea_lines(TRIPS[0]))
    took = sum(p._plain(line, "gps.nmea", n) for n, line in enumerate(lines, 1))
    assert took > 0.95 * len(lines)
    assert p.fixes > 100


_ALPHABET = "$!*,.()0123456789ABCDEFGNPRSVWaf \t\x00\xe9-+_e"


def _signed(line: str, upper: bool) -> str:
    """The line with its checksum made right again (the damage then reaches the fields)."""
    star = line.rfind("*")
    start = line.rfind("$", 0, star)
    if star < 0 or start < 0:
        return line
    cs = f"{_xor(line[start + 1 : star]):02X}"
    return line[: star + 1] + (cs if upper else cs.lower()) + line[star + 3 :]


def _damaged(lines: list[str], rng: random.Random, n: int) -> list[str]:
    out = []
    for _ in range(n):
        s = list(rng.choice(lines))
        i = rng.randrange(len(s) + 1)
        op = rng.randrange(5)
        if op == 0 and i < len(s):
            s[i] = rng.choice(_ALPHABET)
        elif op == 1:
            s.insert(i, rng.choice(_ALPHABET))
        elif op == 2 and i < len(s):
            del s[i]
        elif op == 3:
            s = s[:i]
        out.append("".join(s))
        if rng.random() < 0.6:
            out[-1] = _signed(out[-1], upper=rng.random() < 0.9)
        if op == 4:  # the line as it was: the epochs around the damaged ones stay in play
            out[-1] = rng.choice(lines)
    return out


@pytest.mark.parametrize("path", TRIPS[:3] + TRIPS[-2:], ids=lambda p: p.parent.name)
def test_damaged_trip_lines_give_the_same_on_both_paths(path):
    lines = list(iter_nmea_lines(path))
    rng = random.Random(path.parent.name)
    damaged = _damaged(lines, rng, 4000)
    assert assert_same(damaged, one_at_a_time=True) > 0
    old = _run(damaged, fast=False, one_at_a_time=False)[2]
    assert len(old.skips.counts) >= 4  # the damage reached several of the refusals


def test_lines_of_every_kind_give_the_same_on_both_paths():
    # what the trips lack: prefixes with spaces, old RMCs, bytes, HDT/VTG/ZDA, spliced lines
    signed = [
        "( 1700000000.5 ) $GPRMC,123519.00,A,4807.038,N,01131.000,E,022.4,084.4,230394,,,A*00",
        "$GPRMC,123520,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*00",
        "$GPGGA,123520,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*00",
        "$HEHDT,4.0,T*00",
        "$GPVTG,054.7,T,034.4,M,005.5,N,010.2,K,A*00",
        "$GPZDA,123521,23,03,1994,00,00*00",
        "$GPGGA,123521.00,4807.038,N,01131.000,E,1,08,,545.4,M,46.9,M,,*00",
        "$GPRMC,240000.00,A,4807.038,N,01131.000,E,,,230394,,,A*00",
        "$GPGGA,123522.00,0000.000,N,00000.000,E,1,08,0.9,545.4,M,46.9,M,,*00",
        "$GPRMC,123523.00,V,,,,,,,230394,,,N*00",
        "$GPRMC,123524.00,A,4807.038,N,01131.000,E,022.4,084.4,230394,,,N*00",
        "$GPGGA,123525.00,4807.038,N,01131.000,E,8,08,0.9,545.4,M,46.9,M,,*00",
        "$GNRMC,123526.00,A,0007.038,S,00031.000,W,1e3,-0.0,230394,,,A,V*00",
        "$GPGGA,123526.00,0007.038,S,00031.000,W,6,08,inf,545.4,M,46.9,M,,*00",
        "$GPGSV,3,1,12,05,77,319,32*00",
    ]
    lines = [_signed(x, upper=True) for x in signed] + [
        b"$GPGGA,123527,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*43",
        "$GPRMC,123528.00,A,4807.038,N,01131.000,E,,,230394,,,A*7E$GPGGA,123528.00,",
        "$GPRMC,123529.00,A,4807.038,N,01131.000,E,,,230394,,,A*00",  # bad checksum
        "$PGRME,15.0,M,45.0,M,25.0,M*1C",
        "!AIVDM,1,1,,A,13aEOK?P00PD2wVMdLDRhgvL289?,0*26",
        "$GPGSV,3,1,12,05,77,319,32",
        "(1700000000.5) garbage",
        None,
        "",
    ]
    f = assert_same(lines, one_at_a_time=True)
    assert assert_same(lines, one_at_a_time=False) == f >= 4


def test_the_folded_checksum_is_the_xor_of_the_bytes():
    rng = random.Random(3)
    for k in range(3000):
        n = k % (_FOLD_MAX_CHARS + 1)
        text = "".join(chr(rng.randrange(256)) for _ in range(n))
        assert _xor_short(text) == _xor(text)
