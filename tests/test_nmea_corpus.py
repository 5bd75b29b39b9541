"""The NMEA parser against gpsd's own regression expectations (tests/data/gpsd-nmea/).

In a ``.chk`` file the lines that are not JSON are the sentences gpsd accepted, in order,
and each JSON line is a report gpsd made after the sentence before it. gpsd reports a TPV
after many sentence types and merges them into one running state, so a TPV's position
belongs to the sentence that immediately precedes it only when that sentence carries a
position. We therefore compare exactly:

- RMC: every TPV with a position directly after an accepted RMC is compared with our fix
  for that RMC's epoch (its UTC time of day): lat/lon to 1e-6 deg, speed, track, and time
  (modulo gpsd's GPS-week-rollover correction, see below).
- GGA: the same for a TPV directly after a GGA of an epoch that has no RMC in the log
  (there our fix's position is the GGA's).

And in the other direction: every fix of ours has an epoch that gpsd accepted an RMC or GGA
for (we invent nothing), and every gpsd RMC report with both a position and a time has a
fix of ours (we lose nothing gpsd could place in time).

gpsd moves dates it considers too old forward by 1024 GPS weeks (its rollover guard, based
on its build date); we take the receiver's date as written, so our time may differ from
gpsd's by a whole number of 1024-week periods and by nothing else.
"""

from __future__ import annotations

import json
import math
from datetime import datetime
from pathlib import Path

import pytest

from agent.car.gps.fixes import Fixes
from agent.car.gps.nmea import NmeaParser
from agent.car.io.nmealog import iter_nmea_lines, read_nmea_log
from agent.model.errors import SkipCounter

DATA = Path(__file__).resolve().parent / "data"
CORPUS = DATA / "gpsd-nmea"
LOGS = sorted(CORPUS.glob("*.log"))
ROLLOVER_S = 1024 * 7 * 86400.0

# Filled by the per-log tests, checked (and printed) by the summary test at the end.
_COMPARED: dict[str, tuple[int, int, int, int]] = {}  # rmc, gga, dropped, rollover


def _key(time_field: str) -> int | None:
    """hhmmss[.sss] -> milliseconds of the day, as the test's own independent reading."""
    try:
        h, m, s = int(time_field[0:2]), int(time_field[2:4]), float(time_field[4:])
    except ValueError:
        return None
    return round((h * 3600 + m * 60 + s) * 1000)


def _sentence_kind_key(line: str) -> tuple[str, int | None]:
    """('RMC'|'GGA'|other, epoch key) of an NMEA sentence line."""
    s = line[line.find("$") :] if "$" in line else line
    f = s.split(",")
    if len(f) < 2 or len(f[0]) != 6:
        return "", None
    kind = f[0][3:6]
    if kind not in ("RMC", "GGA"):
        return kind, None
    return kind, _key(f[1])


def _gpsd_sentences(chk: Path) -> list[tuple[str, list[dict]]]:
    """Each sentence gpsd accepted, with the TPV reports it made right after it."""
    out: list[tuple[str, list[dict]]] = []
    for line in chk.read_bytes().decode("utf-8", "replace").splitlines():
        if line.startswith("{"):
            rep = json.loads(line)
            if out and rep.get("class") == "TPV":
                out[-1][1].append(rep)
        elif line.strip():
            out.append((line.strip(), []))
    return out


def _align(sentences: list[str], lines: list[str]) -> list[int | None]:
    """The log line of each accepted sentence: they are a subsequence of the log (a log
    line may carry more than the sentence: junk before the '$', a spliced line). gpsd
    reads a byte stream, so it can also accept a sentence broken over two lines
    (isync.log): that one has no line (None); it is never an RMC or GGA here."""
    idx: list[int | None] = []
    j = 0
    for s in sentences:
        k = j
        while k < len(lines) and s not in lines[k]:
            k += 1
        if k == len(lines):
            assert _sentence_kind_key(s)[0] not in ("RMC", "GGA"), f"not in the log: {s}"
            idx.append(None)
        else:
            idx.append(k)
            j = k
    return idx


def _log_lines_as_gpsd_saw_them(log: Path) -> list[str]:
    """gpsfake removes its 'Delay-Cookie' write-boundary markers before gpsd sees a line."""
    lines = list(iter_nmea_lines(log))
    cookie = next(
        (ln.split(":", 1)[1].split()[0] for ln in lines if ln.startswith("# Delay-Cookie:")),
        None,
    )
    if cookie:
        lines = [ln if ln.startswith("#") else ln.replace(cookie, "") for ln in lines]
    return lines


def _iso(t: str) -> float:
    return datetime.fromisoformat(t.replace("Z", "+00:00")).timestamp()


def test_corpus_is_complete():
    assert CORPUS.is_dir(), f"the test data are missing: expected it at {CORPUS}"
    assert len(LOGS) == 114
    assert all(p.with_name(p.name + ".chk").is_file() for p in LOGS)


@pytest.mark.parametrize("log", LOGS, ids=[p.stem for p in LOGS])
def test_log_reads_without_raising(log: Path):
    skips = SkipCounter()
    fixes = read_nmea_log(log, skips)
    assert isinstance(fixes, Fixes)
    assert len(set(map(len, vars(fixes).values()))) == 1  # all columns the same length
    # Only valid fixes: real positions, a time.
    assert ((fixes.lat_deg != 0.0) | (fixes.lon_deg != 0.0)).all()
    assert (abs(fixes.lat_deg) <= 90.0).all() and (abs(fixes.lon_deg) <= 180.0).all()
    assert all(math.isfinite(t) for t in fixes.t_utc)


@pytest.mark.parametrize("log", LOGS, ids=[p.stem for p in LOGS])
def test_log_agrees_with_gpsd(log: Path):
    lines = _log_lines_as_gpsd_saw_them(log)
    accepted = _gpsd_sentences(log.with_name(log.name + ".chk"))
    at = _align([s for s, _ in accepted], lines)

    # Epochs as gpsd accepted them: a new one at each accepted RMC/GGA whose time differs
    # from the accepted RMC/GGA before it. Feeding the parser one epoch's lines and then
    # flush() gives exactly that epoch's fix (or none): that is how we know which of our
    # fixes belongs to which gpsd report.
    starts, prev_key = [0], None
    epoch_of_sentence = []
    for (s, _), i in zip(accepted, at, strict=True):
        kind, key = _sentence_kind_key(s)
        if i is not None and key is not None and key != prev_key:
            if i > starts[-1]:
                starts.append(i)
            prev_key = key
        epoch_of_sentence.append(len(starts) - 1)
    starts.append(len(lines))

    parser = NmeaParser()
    per_epoch: list[Fixes] = []
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        parser.feed(lines[a:b], where_prefix=log.name, first_line=a + 1)
        per_epoch.append(parser.flush())
    assert all(len(f) <= 1 for f in per_epoch), "one epoch gave two fixes"
    with_rmc_gga = {
        ep
        for ep, (s, _), i in zip(epoch_of_sentence, accepted, at, strict=True)
        if i is not None and _sentence_kind_key(s)[1] is not None
    }
    invented = [starts[g] + 1 for g, f in enumerate(per_epoch) if len(f) and g not in with_rmc_gga]
    assert not invented, f"fixes where gpsd accepted no RMC/GGA, lines {invented[:5]}"

    # Fed in epoch-sized pieces with flushes == fed all at once.
    whole = NmeaParser()
    all_at_once = Fixes.concat([whole.feed(lines), whole.flush()])
    pieces = Fixes.concat(per_epoch)
    assert len(pieces) == len(all_at_once)
    assert (pieces.t_utc == all_at_once.t_utc).all()
    assert (pieces.lat_deg == all_at_once.lat_deg).all()

    n_rmc = n_gga = n_dropped = n_rollover = 0
    for e, ((s, tpvs), i) in enumerate(zip(accepted, at, strict=True)):
        kind, key = _sentence_kind_key(s)
        tpvs = [t for t in tpvs if "lat" in t]
        if kind not in ("RMC", "GGA") or key is None or not tpvs:
            continue
        ep = epoch_of_sentence[e]
        epoch_lines = lines[starts[ep] : starts[ep + 1]]
        kinds_here = [_sentence_kind_key(ln)[0] for ln in epoch_lines]
        if kind == "GGA" and ("RMC" in kinds_here or kinds_here.count("GGA") > 1):
            continue  # our position is the RMC's, or the first GGA's: not this one's
        fix = per_epoch[ep]
        tpv = tpvs[0]
        if not len(fix):
            # We refuse only what gpsd could not place in time either (an RMC whose date
            # field is garbage and no date before it), or a GGA-only epoch.
            assert kind == "GGA" or "time" not in tpv, f"{log.name}:{i + 1}: dropped {s}"
            n_dropped += 1
            print(f"dropped {log.name}:{i + 1}: {s}")
            continue
        where = f"{log.name}:{i + 1}: {s} -> ours {fix.lat_deg[0]}, {fix.lon_deg[0]}"
        assert fix.lat_deg[0] == pytest.approx(tpv["lat"], abs=1e-6), where
        assert fix.lon_deg[0] == pytest.approx(tpv["lon"], abs=1e-6), where
        if kind == "RMC":
            n_rmc += 1
            if "time" in tpv:
                dt = fix.t_utc[0] - _iso(tpv["time"])
                assert abs(dt - round(dt / ROLLOVER_S) * ROLLOVER_S) < 1e-3, where
                n_rollover += abs(dt) > 1.0
            if "speed" in tpv:  # gpsd prints 3 decimals
                assert fix.speed_mps[0] == pytest.approx(tpv["speed"], abs=6e-4), where
            if "track" in tpv:
                assert fix.course_deg[0] == pytest.approx(tpv["track"], abs=1e-4), where
        else:
            n_gga += 1
    _COMPARED[log.name] = (n_rmc, n_gga, n_dropped, n_rollover)


def test_zz_enough_was_compared(capsys):
    """Runs after the per-log tests (pytest keeps file order): the comparison is not vacuous."""
    if len(_COMPARED) < len(LOGS):
        pytest.skip("run with the per-log tests to get the totals")
    rmc, gga, dropped, rollover = (sum(v[k] for v in _COMPARED.values()) for k in range(4))
    logs_rmc = sum(1 for v in _COMPARED.values() if v[0])
    logs_any = sum(1 for v in _COMPARED.values() if v[0] or v[1])
    with capsys.disabled():
        print(
            f"\ngpsd corpus: {len(_COMPARED)} logs read; {rmc} gpsd RMC reports compared in "
            f"{logs_rmc} logs ({rollover} with gpsd's 1024-week date shift), {gga} GGA-only "
            f"reports; {logs_any} logs compared; {dropped} gpsd reports without a fix of ours "
            f"(none of them with a time)"
        )
    assert rmc >= 1000
    assert logs_rmc >= 75
    assert gga >= 50
