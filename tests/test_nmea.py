"""NMEA parser and log reader: the rules of docs/formats.md §2 (NMEA), case by case."""

from __future__ import annotations

import gzip
import math
import random
from datetime import UTC, datetime
from functools import reduce
from pathlib import Path

import numpy as np
import pytest

from agent.car.gps.fixes import Fixes
from agent.car.gps.nmea import NmeaParser, host_time
from agent.car.io.nmealog import iter_nmea_lines, read_nmea_log
from agent.model.errors import InputError, SkipCounter

DATA = Path(__file__).resolve().parent / "data"
CORPUS = DATA / "gpsd-nmea"


def nmea(body: str) -> str:
    """A sentence with its correct checksum."""
    cs = reduce(lambda a, b: a ^ b, body.encode(), 0)
    return f"${body}*{cs:02X}"


def rmc(t="123519.00", status="A", lat="4807.038", ns="N", lon="01131.000", ew="E",
        knots="022.4", course="084.4", date="230394", talker="GP", mode="A"):  # fmt: skip
    return nmea(f"{talker}RMC,{t},{status},{lat},{ns},{lon},{ew},{knots},{course},{date},,,{mode}")


def gga(t="123519.00", lat="4807.038", ns="N", lon="01131.000", ew="E", q="1", hdop="0.9",
        talker="GP"):  # fmt: skip
    return nmea(f"{talker}GGA,{t},{lat},{ns},{lon},{ew},{q},08,{hdop},545.4,M,46.9,M,,")


T0 = datetime(1994, 3, 23, 12, 35, 19, tzinfo=UTC).timestamp()
LAT = 48 + 7.038 / 60
LON = 11 + 31.0 / 60


def parse(lines, **kw) -> tuple[Fixes, NmeaParser]:
    p = NmeaParser(**kw)
    f = Fixes.concat([p.feed(lines, where_prefix="gps.nmea"), p.flush()])
    return f, p


# -- merging and fields ------------------------------------------------------------------


def test_rmc_and_gga_of_one_epoch_make_one_fix():
    f, p = parse([rmc(), gga(hdop="1.3")])
    assert len(f) == 1
    assert f.t_utc[0] == pytest.approx(T0, abs=1e-6)
    assert math.isnan(f.t_host[0])
    assert f.lat_deg[0] == pytest.approx(LAT, abs=1e-12)
    assert f.lon_deg[0] == pytest.approx(LON, abs=1e-12)
    assert f.speed_mps[0] == pytest.approx(22.4 * 1852 / 3600)
    assert f.course_deg[0] == pytest.approx(84.4)
    assert f.quality[0] == 1 and f.quality.dtype == np.int8
    assert f.hdop[0] == pytest.approx(1.3)
    assert math.isnan(f.heading_deg[0])
    assert p.skips.total() == 0


def test_gga_before_rmc_and_different_time_strings_still_merge():
    # saab-r4 writes the GGA time as 130711 and the RMC's as 130711.00.
    f, _ = parse([gga(t="123519"), rmc(t="123519.00")])
    assert len(f) == 1 and f.quality[0] == 1 and f.speed_mps[0] > 0


def test_south_and_west_are_negative():
    f, _ = parse([rmc(ns="S", ew="W")])
    assert f.lat_deg[0] == pytest.approx(-LAT) and f.lon_deg[0] == pytest.approx(-LON)


@pytest.mark.parametrize("talker", ["GP", "GN", "GL", "GA", "BD", "GB", "GQ", "IN"])
def test_any_talker(talker):
    f, _ = parse([rmc(talker=talker), gga(talker=talker)])
    assert len(f) == 1


def test_fix_is_emitted_when_the_next_epoch_starts():
    p = NmeaParser()
    assert len(p.feed([rmc(t="123519.00"), gga(t="123519.00")])) == 0  # epoch still open
    out = p.feed([rmc(t="123519.10")])
    assert len(out) == 1 and out.t_utc[0] == pytest.approx(T0)
    last = p.flush()
    assert len(last) == 1 and last.t_utc[0] == pytest.approx(T0 + 0.1)
    assert len(p.flush()) == 0


def test_fractional_seconds_are_exact():
    f, _ = parse([rmc(t="000231.099", date="220899")])
    assert f.t_utc[0] == datetime(1999, 8, 22, 0, 2, 31, 99000, tzinfo=UTC).timestamp()


def test_host_prefix_gives_t_host():
    f, p = parse([f"(1700000000.123456) {rmc()}", f"(1700000000.200000) {gga()}"])
    assert f.t_host[0] == pytest.approx(1700000000.123456)  # the epoch's first sentence
    assert p.host_time_seen


def test_host_time_of_a_line():
    assert host_time(f"(1700000000.123456) {rmc()}") == 1700000000.123456
    assert math.isnan(host_time(rmc())) and math.isnan(host_time("(garbage) $GP"))
    assert math.isnan(host_time(None))


def test_repeated_talkers_in_one_epoch_give_one_fix_and_gn_wins():
    # sirfstarv: GPGGA + GLGGA; telit: GPRMC + GARMC, for the same epoch.
    lines = [gga(talker="GP", hdop="2.0"), gga(talker="GN", hdop="0.7"), rmc(), rmc(talker="GA")]
    f, _ = parse(lines)
    assert len(f) == 1 and f.hdop[0] == pytest.approx(0.7)


def test_true_heading_from_hdt_and_ths():
    f, _ = parse([rmc(), nmea("HEHDT,4.0,T")])
    assert f.heading_deg[0] == pytest.approx(4.0)
    f, _ = parse([rmc(), nmea("GNTHS,244.28,A")])
    assert f.heading_deg[0] == pytest.approx(244.28)
    f, _ = parse([rmc(), nmea("GNTHS,244.28,V")])  # V: not valid
    assert math.isnan(f.heading_deg[0])


def test_vtg_fills_speed_and_course_when_rmc_has_none():
    f, _ = parse([gga(t="123519.00"), nmea("GPVTG,054.7,T,034.4,M,005.5,N,010.2,K,A"),
                  rmc(t="123519.00", knots="", course="")])  # fmt: skip
    assert f.course_deg[0] == pytest.approx(54.7)
    assert f.speed_mps[0] == pytest.approx(10.2 / 3.6)


def test_missing_course_is_nan_not_zero():
    f, _ = parse([rmc(course="")])
    assert math.isnan(f.course_deg[0]) and f.speed_mps[0] > 0


# -- validity ----------------------------------------------------------------------------


def test_rmc_status_v_is_not_a_fix():
    f, p = parse([rmc(status="V"), gga()])
    assert len(f) == 0
    assert p.skips.counts["nmea: fix not valid (RMC status V)"] == 1


def test_rmc_mode_n_is_not_a_fix():
    f, _ = parse([rmc(mode="N")])
    assert len(f) == 0


@pytest.mark.parametrize("q", ["0", "7", "8", ""])
def test_gga_quality_zero_manual_or_simulated_is_not_a_fix(q):
    f, p = parse([rmc(), gga(q=q)])
    assert len(f) == 0
    assert p.skips.counts["nmea: fix not valid (GGA quality)"] == 1


@pytest.mark.parametrize("q", ["1", "2", "4", "5", "6"])
def test_gga_quality_measured_is_a_fix(q):
    f, _ = parse([rmc(), gga(q=q)])
    assert len(f) == 1 and f.quality[0] == int(q)


def test_empty_position_fields_are_not_zero_zero():
    f, p = parse([rmc(lat="", ns="", lon="", ew="")])
    assert len(f) == 0
    assert p.skips.counts["nmea: fix without position"] == 1


def test_zero_zero_placeholder_is_refused():
    f, _ = parse([rmc(lat="0000.0000", lon="00000.0000")])
    assert len(f) == 0


def test_bad_checksum_is_refused_and_counted_with_line():
    good = rmc()
    bad = good[:-2] + ("00" if good[-2:] != "00" else "01")
    f, p = parse(["# header", bad])
    assert len(f) == 0
    assert p.skips.counts["nmea: bad checksum"] == 1
    assert p.skips.examples["nmea: bad checksum"] == ["gps.nmea:2"]


def test_missing_checksum_is_refused_unless_allowed():
    line = rmc().rsplit("*", 1)[0]
    f, p = parse([line])
    assert len(f) == 0 and p.skips.counts["nmea: no checksum"] == 1
    f, _ = parse([line], accept_missing_checksum=True)
    assert len(f) == 1


def test_lowercase_checksum_is_accepted():
    s = rmc()
    f, _ = parse([s[:-2] + s[-2:].lower()])
    assert len(f) == 1


def test_ais_vendor_and_unused_sentences_are_skipped_cleanly():
    lines = [
        "!AIVDM,1,1,,B,13aGhtw0R<OJf=6LgQ?Ad1FF05`L,0*24",
        nmea("PSRFEPE,074150.799,V,,,,,"),
        nmea("GPGSV,3,1,10,03,41,050,46,07,60,317,49,08,34,315,45,11,35,148,45"),
        rmc(),
    ]
    f, p = parse(lines)
    assert len(f) == 1
    assert p.skips.counts["nmea: AIS/encapsulated sentence"] == 1
    assert p.skips.counts["nmea: vendor sentence"] == 1
    assert p.ignored["GSV"] == 1  # not damaged: not in skips
    assert p.skips.total() == 2


def test_spliced_line_keeps_its_complete_sentence():
    # gp-320fw coldboot: "$GPGSA,...*1E$GPRMC,..." and a write cut short, then resumed.
    line = rmc(t="123519.00")[:30] + rmc(t="123520.00")
    f, p = parse([line, "r" + gga(t="123520.00"), "$" + rmc(t="123521.00")])
    assert list(f.t_utc) == pytest.approx([T0 + 1, T0 + 2])
    assert f.quality[0] == 1
    assert p.skips.counts["nmea: truncated sentence (spliced line)"] == 1


def test_garbage_lines_are_counted_not_raised():
    lines = ["", "   ", "hello world", '{"class":"VERSION"}', "(17000 $GPRMC", "$", "$$", "*",
             "(1700000000.5)", b"\xff\xfe$GPRMC", None, 42, "$GPRMC,,,,*00", "$GPRMC*4B",
             "$GPRMC,1,A,4807.038,N" * 20]  # fmt: skip
    f, p = parse(lines)
    assert len(f) == 0
    assert p.skips.total() >= 8


def test_no_input_line_can_make_it_raise():
    rng = random.Random(1)
    alphabet = "$!*,.0123456789ABCDEFGPRMCGGANSEWV() \t\r\x00\xff"
    good = [rmc(), gga(), nmea("HEHDT,4.0,T"), nmea("GPVTG,054.7,T,034.4,M,005.5,N,010.2,K,A")]
    lines = []
    for _ in range(3000):
        r = rng.random()
        if r < 0.3:
            lines.append("".join(rng.choice(alphabet) for _ in range(rng.randrange(0, 90))))
        else:  # a good sentence with one character changed, cut, or doubled
            s = list(rng.choice(good))
            i = rng.randrange(len(s))
            op = rng.randrange(3)
            if op == 0:
                s[i] = rng.choice(alphabet)
            elif op == 1:
                s = s[:i]
            else:
                s = s + s
            lines.append("".join(s))
    p = NmeaParser()
    p.feed(lines)
    p.flush()
    assert p.skips.counts.get("nmea: unparseable line", 0) == 0  # handled, not just caught
    assert p.lines == 3000


# -- dates: GGA-only and RMC-only receivers ----------------------------------------------


def test_gga_only_takes_the_date_of_the_last_rmc_across_midnight():
    lines = [rmc(t="235959.00", date="311299"), gga(t="235959.50"), gga(t="000000.50")]
    f, _ = parse(lines)
    base = datetime(1999, 12, 31, 23, 59, 59, tzinfo=UTC).timestamp()
    assert list(f.t_utc) == pytest.approx([base, base + 0.5, base + 1.5])
    assert f.quality[0] == 0  # the RMC-only epoch had no GGA
    assert math.isnan(f.speed_mps[1])  # GGA has no speed


def test_gga_only_takes_the_date_of_the_host_prefix():
    host = datetime(2023, 11, 14, 22, 13, 20, 100000, tzinfo=UTC).timestamp()
    f, _ = parse([f"({host:.6f}) {gga(t='221320.00')}"])
    assert f.t_utc[0] == pytest.approx(host - 0.1, abs=1e-6)
    # A host stamp just after midnight, for a fix just before it: the day before.
    host2 = datetime(2023, 11, 15, 0, 0, 0, 50000, tzinfo=UTC).timestamp()
    f, _ = parse([f"({host2:.6f}) {gga(t='235959.95')}"])
    assert f.t_utc[0] == pytest.approx(host2 - 0.1, abs=1e-6)


def test_gga_only_takes_the_date_of_a_zda():
    f, _ = parse([nmea("GPZDA,222449,25,10,2010,+00,00"), gga(t="222450")])
    assert f.t_utc[0] == datetime(2010, 10, 25, 22, 24, 50, tzinfo=UTC).timestamp()


def test_gga_only_without_any_date_is_counted():
    f, p = parse([gga(t="123519"), gga(t="123520")])
    assert len(f) == 0
    assert sum(v for k, v in p.skips.counts.items() if "without date" in k) == 2


def test_rmc_only_receiver_gives_fixes_with_quality_zero():
    f, _ = parse([rmc(t="123519"), rmc(t="123520")])
    assert len(f) == 2 and (f.quality == 0).all() and np.isnan(f.hdop).all()


def test_rmc_with_garbage_date_uses_the_previous_date():
    f, _ = parse([rmc(t="123519"), rmc(t="123520", date="2208-1")])
    assert list(f.t_utc) == pytest.approx([T0, T0 + 1])


# -- incremental -------------------------------------------------------------------------


def test_feeding_in_pieces_equals_feeding_at_once():
    lines = (CORPUS / "nmea-rtk.log").read_text().splitlines()
    whole, _ = parse(lines)
    p = NmeaParser()
    parts = []
    rng = random.Random(7)
    i = 0
    while i < len(lines):
        k = rng.randrange(1, 6)
        parts.append(p.feed(lines[i : i + k], first_line=i + 1))
        i += k
    parts.append(p.flush())
    pieces = Fixes.concat(parts)
    assert len(whole) > 100
    for name in ("t_utc", "lat_deg", "lon_deg", "speed_mps", "quality", "hdop"):
        assert np.array_equal(getattr(whole, name), getattr(pieces, name), equal_nan=True)


# -- the log reader ----------------------------------------------------------------------


def test_missing_file_is_an_input_error(tmp_path):
    with pytest.raises(InputError) as e:
        read_nmea_log(tmp_path / "nope.nmea", SkipCounter())
    assert "no such file" in str(e.value) and "nope.nmea" in str(e.value)
    with pytest.raises(InputError):
        iter_nmea_lines(tmp_path / "nope.nmea")
    with pytest.raises(InputError):
        read_nmea_log(tmp_path, SkipCounter())


def test_bad_bytes_cost_one_line(tmp_path):
    path = tmp_path / "gps.nmea"
    good = [rmc(t="123519"), rmc(t="123520"), rmc(t="123521")]
    data = (good[0] + "\r\n").encode() + b"$GPRMC,12\xff\xfe35,A\r\n" + (good[1] + "\n").encode()
    data += b"\x00\x00\x00\n" + (good[2] + "\n").encode()
    path.write_bytes(data)
    skips = SkipCounter()
    f = read_nmea_log(path, skips)
    assert len(f) == 3
    assert skips.counts["nmea: line not valid UTF-8"] == 1
    assert skips.examples["nmea: line not valid UTF-8"] == [f"{path}:2"]
    assert len(list(iter_nmea_lines(path))) == 5  # one item per line of the file


def test_gzip_log(tmp_path):
    path = tmp_path / "gps.nmea.gz"
    with gzip.open(path, "wt") as fh:
        fh.write("\n".join([rmc(t="123519"), rmc(t="123520")]) + "\n")
    assert len(read_nmea_log(path, SkipCounter())) == 2
    fake = tmp_path / "fake.nmea.gz"
    fake.write_text(rmc() + "\n")
    with pytest.raises(InputError, match="cannot read"):
        read_nmea_log(fake, SkipCounter())


def test_read_corpus_log_with_locations():
    skips = SkipCounter()
    f = read_nmea_log(CORPUS / "firefly-II.log", skips)
    assert len(f) == 23  # its GGAs all have bad checksums (gpsd refuses them too)
    assert skips.counts["nmea: bad checksum"] == 23
    assert skips.examples["nmea: bad checksum"][0].endswith("firefly-II.log:6")
    assert (f.quality == 0).all()


def test_a_zda_with_a_year_beyond_any_calendar_is_ignored_not_an_internal_error():
    # found by the fuzzer: a ten-digit year overflowed the C int of datetime.date
    lines = [nmea("GPZDA,123519.00,14,05,2222222024,00,00"), rmc(), gga(), rmc(t="123520.00")]
    fixes, p = parse(lines)
    assert "nmea: unparseable line" not in p.skips.counts, p.skips.counts
    assert len(fixes) >= 1 and np.isfinite(fixes.t_utc).all()


def test_checksum_and_degrees_are_pynmea2s():
    import random

    from pynmea2.nmea_utils import dm_to_sd as pynmea2_dm_to_sd

    from agent.car.gps import nmea

    rng = random.Random(5)
    alphabet = "GPRMC,0123456789.ABNSEW*$é€\x00\x7f"
    for _ in range(5000):
        text = "".join(rng.choice(alphabet) for _ in range(rng.randint(0, 90)))
        ref = 0
        for b in text.encode("latin-1", "replace"):
            ref ^= b
        assert nmea._xor(text) == ref, text
    values = ["", "0", "4217.1234", "08343.000001", "17.5", "4217", "a4217.1", "4217.5\n", "٤٢١٧.٥"]
    values += [f"{rng.uniform(0, 18000):.{rng.randint(1, 7)}f}" for _ in range(2000)]
    for v in values:
        try:
            ref = pynmea2_dm_to_sd(v)
        except ValueError:
            ref = "ValueError"
        try:
            got = nmea.dm_to_sd(v)
        except ValueError:
            got = "ValueError"
        assert got == ref, v
