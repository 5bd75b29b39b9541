"""NMEA 0183 lines -> valid GPS fixes (docs/formats.md §2 (NMEA)).

One ``Fixes`` row per epoch (one UTC time of day): the RMC of the epoch gives position,
speed, course, date and status; the GGA of the same epoch gives the fix quality and HDOP
(and the position when the receiver sends no RMC); HDT/THS give a true heading and VTG
fills speed/course when there is no RMC. The parser is incremental: it keeps the open epoch
across ``feed`` calls and emits a fix once the next epoch's first RMC/GGA arrives (or on
``flush``), so a live serial stream and a whole log file give the same rows.

What is used and what is refused, and why:

- A line may carry the host receive time as candump writes it, ``(1700000000.123456) ``.
- Framing and checksum are checked here, before pynmea2 sees the sentence: pynmea2 checks a
  checksum only when there is one, and we need a reason for every refusal. A line can hold
  several sentences (two writes spliced when a serial buffer overflows, ``$$GNRMC``, junk
  before the ``$``); like gpsd's packet layer we resynchronise on every ``$``/``!`` and take
  each piece on its own checksum, so a spliced line costs only its broken part.
- A sentence without a checksum is refused (``no checksum``). NMEA makes the checksum
  mandatory for RMC/GGA since 0183 v2.0, a truncated line is indistinguishable from a
  checksum-less one, and gpsd itself ignores such logs (the corpus's hp58534a.log:
  "No checksums, everything ignored"). ``accept_missing_checksum=True`` is there for the
  rare old receiver that never sends one.
- AIS (``!AIVDM``) and vendor (``$P...``) sentences are skipped and counted. Standard
  sentences we do not use (GSV, GSA, GLL, TXT...) are counted in ``ignored``, not in
  ``skips``: they are not damaged, merely not needed.
- A fix is valid only with RMC status ``A`` (and an RMC mode indicator that is not ``N``)
  when the epoch has an RMC, GGA quality 1..6 when it has a GGA, a real position (empty
  fields and the 0/0 placeholder that cold-starting receivers print are refused) and good
  checksums. GGA quality 7 (manual input) and 8 (simulator) are refused too: neither is a
  measurement of where the car is. The RMC navigational-status field (NMEA 4.1, ``V`` =
  "no status given") is not a validity flag and is not used.
- Time: ``t_utc`` = date + time of day. The RMC carries the date. An epoch without one
  (a GGA-only receiver, or an RMC lost to a bad checksum) takes the calendar day that puts
  it nearest to a reference: the last placed fix (or a ZDA date) if there is one, else the
  host receive time. Nearest-day is right for gaps under 12 h and handles midnight. With no
  reference at all the fix cannot be placed in time and is counted (``no date``).
- ``t_host`` is the host receive time of the epoch's first RMC/GGA (the least delayed
  sentence of the epoch), nan when the line had no prefix.

Known limitation: HDT/THS/VTG carry no time, so they are given to the epoch of the last
RMC/GGA before them. A receiver that sends its HDT *before* the epoch's first RMC/GGA (the
Hemisphere order HDT, GGA, VTG, ZDA) gets its heading one epoch late.

Nothing here raises on input: every line either contributes or is counted.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Iterable
from datetime import date

import numpy as np
import pynmea2
from pynmea2.nmea_utils import datestamp as _pynmea2_datestamp

from agent.car.gps.fixes import Fixes
from agent.model.errors import SkipCounter

KNOT_MPS = 1852.0 / 3600.0
_EPOCH_ORDINAL = date(1970, 1, 1).toordinal()
_DAY_S = 86400.0

# At most 12 + 9 digits: a time in seconds to the nanosecond until the year 33658. More
# is no clock of ours (400 digits read as infinity).
_HOST_PREFIX = re.compile(r"\(\s*(\d{1,12}(?:\.\d{0,9})?)\s*\)\s*")
# NMEA 0183 caps a sentence at 82 characters; a line of several spliced sentences with a
# host prefix stays far below this. Longer: not worth splitting into pieces.
MAX_LINE_CHARS = 1024
_SPLIT = re.compile(r"(?=[$!])")
_HEX = frozenset("0123456789ABCDEFabcdef")

# Sentence types used; everything else standard is counted in ``ignored``.
_USED = frozenset(("RMC", "GGA", "HDT", "THS", "VTG", "ZDA"))
_VALID_GGA_QUALITY = frozenset(range(1, 7))  # 7 manual input, 8 simulator: not measured

# Skip reasons (stable strings: they appear in run summaries).
R_GARBAGE = "nmea: not a sentence"
R_UNKNOWN = "nmea: unknown sentence"
R_PREFIX = "nmea: bad host time prefix"
R_SPLICED = "nmea: truncated sentence (spliced line)"
R_NO_CHECKSUM = "nmea: no checksum"
R_BAD_CHECKSUM = "nmea: bad checksum"
R_AIS = "nmea: AIS/encapsulated sentence"
R_VENDOR = "nmea: vendor sentence"
R_BAD_FIELD = "nmea: unreadable field"
R_NO_TIME = "nmea: fix without time"
R_NOT_TEXT = "nmea: not text"
R_INTERNAL = "nmea: unparseable line"
R_TOO_LONG = "nmea: line too long"
R_STATUS_V = "nmea: fix not valid (RMC status V)"
R_QUALITY = "nmea: fix not valid (GGA quality)"
R_NO_POSITION = "nmea: fix without position"
R_NO_DATE = "nmea: fix without date (no RMC date, no earlier fix, no host time)"


def host_time(line: str) -> float:
    """The host receive time of a log line's ``(1700000000.123456)`` prefix, nan without
    one: what a replay needs to interleave the NMEA log with the radar log."""
    if not isinstance(line, str) or not line.lstrip().startswith("("):
        return math.nan
    m = _HOST_PREFIX.match(line.lstrip())
    return float(m.group(1)) if m else math.nan


def _xor(text: str) -> int:
    c = 0
    for b in text.encode("latin-1", "replace"):
        c ^= b
    return c


# pynmea2.nmea_utils.dm_to_sd's pattern, compiled once (it calls re.match per value)
_DM = re.compile(r"^(\d+)(\d\d\.\d+)$")


def dm_to_sd(dm):
    """pynmea2.nmea_utils.dm_to_sd, line for line, with the pattern compiled once."""
    if not dm or dm == "0":
        return 0.0
    r = _DM.match(dm)
    if not r:
        raise ValueError(f"Geographic coordinate value '{dm}' is not valid DDDMM.MMM")
    d, m = r.groups()
    return float(d) + float(m) / 60


def _tod_s(s: str) -> float | None:
    """hhmmss[.sss] -> seconds of the UTC day, exactly as written (pynmea2's timestamp
    goes through float microseconds and loses a microsecond on values like .099)."""
    if len(s) < 6 or not s[:6].isdigit():
        return None
    h, m = int(s[0:2]), int(s[2:4])
    try:
        sec = float(s[4:])
    except ValueError:
        return None
    if h > 23 or m > 59 or not (0.0 <= sec < 61.0):  # 60.x: a leap second
        return None
    return h * 3600.0 + m * 60.0 + sec


def _field0(msg) -> str:
    return msg.data[0] if msg.data else ""


def _field(fields: list[str], i: int) -> str:
    """Field i as pynmea2 hands it out for a field without a type: '' past the end."""
    return fields[i] if i < len(fields) else ""


_DATES: dict[str, object] = {}


def _datestamp(v: str):
    """pynmea2's RMC ``datestamp``: None for an empty field, the date, or the raw text when
    it does not parse. strptime is slow and a trip has one date: remembered."""
    if v == "":
        return None
    d = _DATES.get(v)
    if d is None:
        try:
            d = _pynmea2_datestamp(v)
        except Exception:  # pynmea2 returns the raw value on any failure
            d = v
        if len(_DATES) > 64:
            _DATES.clear()
        _DATES[v] = d
    return d


def _gps_qual(v: str) -> int:
    """pynmea2's GGA ``gps_qual`` (int, else the raw text or None) as an int, -1 for not one."""
    if v == "":
        return -1
    try:
        return int(v)
    except Exception:
        return -1


def _num(v) -> float:
    """A pynmea2 field value as float: pynmea2 returns the raw string when its own
    conversion fails, and None for an empty field."""
    if v is None or isinstance(v, str) and not v.strip():
        return math.nan
    try:
        f = float(v)
    except (TypeError, ValueError):
        return math.nan
    return f if math.isfinite(f) else math.nan


def _signed(lat: float, lat_dir: str, lon: float, lon_dir: str) -> tuple[float, float] | None:
    """Degrees signed by their hemispheres; None off the globe or at the fake 0/0."""
    if lat_dir == "S":
        lat = -lat
    if lon_dir == "W":
        lon = -lon
    if not (math.isfinite(lat) and math.isfinite(lon)) or abs(lat) > 90.0 or abs(lon) > 180.0:
        return None
    if lat == 0.0 and lon == 0.0:
        return None
    return lat, lon


def _latlon(lat_f: str, lat_dir: str, lon_f: str, lon_dir: str) -> tuple[float, float] | None:
    """Signed degrees from the four position fields, or None for an empty, malformed or 0/0
    position.

    pynmea2's ``latitude`` turns an empty field or a missing hemisphere into 0.0, which is
    exactly the fake position we must not use: so the fields are checked first. The
    conversion is pynmea2's own (``dm_to_sd``, signed by the hemisphere), as its
    ``latitude``/``longitude`` properties do it.
    """
    if not lat_f or not lon_f or lat_dir not in ("N", "S") or lon_dir not in ("E", "W"):
        return None
    try:
        lat = dm_to_sd(lat_f)
        lon = dm_to_sd(lon_f)
    except (TypeError, ValueError):
        return None
    return _signed(lat, lat_dir, lon, lon_dir)


# The usual RMC and GGA line, whole: an optional host prefix, one sentence (no other '$',
# '!' or '*'), time and position fields of digits. Its groups are the fields the general
# path reads (the position split into degrees and minutes as dm_to_sd splits it).
_FIELD = r"[^,*$!]*"
_HMS = r"(\d{4})(\d\d(?:\.\d+)?)"  # hhmm, ss[.sss]
_POS = r"(\d+)(\d\d\.\d+),([NS]),(\d+)(\d\d\.\d+),([EW])"
_USUAL_LINE = re.compile(
    r"(?:\((\d{1,12}\.\d{0,9})\) )?\$((?!P)[A-Z0-9]{2})"  # 1 host time, 2 talker
    rf"(?:(?:RMC,{_HMS},({_FIELD}),{_POS},({_FIELD}),({_FIELD}),({_FIELD}),{_FIELD},{_FIELD},"
    rf"({_FIELD})"  # RMC: 3-4 time, 5 status, 6-11 position, 12 speed, 13 course, 14 date, 15 mode
    rf"|GGA,{_HMS},{_POS},({_FIELD}),{_FIELD},({_FIELD}))"  # GGA: 16-17, 18-23, 24 quality, 25 HDOP
    rf"(?:,{_FIELD})*\*([0-9A-Fa-f]{{2}})"  # 26 checksum
    r"|([A-Z]{3}),[^$!]*)",  # 27 any other type (the sentence not looked into)
    re.ASCII,
)
_HHMM_S: dict[str, float | None] = {}  # "hhmm" -> its seconds of the day (None: not a time)


def _hhmm_s(hhmm: str) -> float | None:
    """``_tod_s``'s hours and minutes (h * 3600.0 + m * 60.0, the same float), remembered:
    at most 10,000 keys of four digits."""
    v = _HHMM_S.get(hhmm, -1.0)
    if v == -1.0:
        h, m = int(hhmm[:2]), int(hhmm[2:])
        v = _HHMM_S[hhmm] = h * 3600.0 + m * 60.0 if h <= 23 and m <= 59 else None
    return v


# A body this short is XORed by folding one integer (7 shifts cover 2**7 bytes).
_FOLD_MAX_CHARS = 128


def _xor_short(text: str) -> int:
    """``_xor`` of a text of at most _FOLD_MAX_CHARS characters: byte i of the integer is
    XORed onto byte 0 by exactly the shifts whose sizes sum to i."""
    x = int.from_bytes(text.encode("latin-1", "replace"), "little")
    x ^= x >> 512
    x ^= x >> 256
    x ^= x >> 128
    x ^= x >> 64
    x ^= x >> 32
    x ^= x >> 16
    x ^= x >> 8
    return x & 0xFF


_NS = ("N", "S")
_EW = ("E", "W")


def _latlon_fast(lat_f: str, lat_dir: str, lon_f: str, lon_dir: str) -> tuple[float, float] | None:
    """``_latlon``, the usual ``ddmm.mmm``/``dddmm.mmm`` fields read without the regex (the
    same split into degrees and minutes, the same floats); any other field goes to it."""
    i = lat_f.find(".")
    j = lon_f.find(".")
    if not (
        i >= 3
        and j >= 3
        and lat_dir in _NS
        and lon_dir in _EW
        and lat_f[:i].isdigit()
        and lat_f[i + 1 :].isdigit()
        and lon_f[:j].isdigit()
        and lon_f[j + 1 :].isdigit()
        and lat_f.isascii()
        and lon_f.isascii()
    ):
        return _latlon(lat_f, lat_dir, lon_f, lon_dir)
    return _position(
        lat_f[: i - 2], lat_f[i - 2 :], lat_dir, lon_f[: j - 2], lon_f[j - 2 :], lon_dir
    )


def _position(
    lat_d: str, lat_m: str, lat_dir: str, lon_d: str, lon_m: str, lon_dir: str
) -> tuple[float, float] | None:
    """``_latlon`` of fields already split into degrees and minutes as dm_to_sd splits
    them (the same floats)."""
    lat = float(lat_d) + float(lat_m) / 60
    lon = float(lon_d) + float(lon_m) / 60
    return _signed(lat, lat_dir, lon, lon_dir)


def _num_fast(v: str) -> float:
    """``_num`` of a field's text (float() refuses blank text as _num does)."""
    try:
        f = float(v)
    except ValueError:
        return math.nan
    return f if math.isfinite(f) else math.nan


_DAYS: dict[str, int | None] = {}


def _day(v: str) -> int | None:
    """An RMC date field as days since 1970-01-01 (None when there is no date), as
    ``_rmc`` reads it; remembered like ``_datestamp``."""
    day = _DAYS.get(v, -1)
    if day == -1:
        d = _datestamp(v)
        day = d.toordinal() - _EPOCH_ORDINAL if isinstance(d, date) else None
        if len(_DAYS) > 64:
            _DAYS.clear()
        _DAYS[v] = day
    return day


def _nearest_day(ref_t: float, tod: float) -> float:
    """The instant with this time of day nearest to ref_t (handles midnight)."""
    t = math.floor(ref_t / _DAY_S) * _DAY_S + tod
    if t - ref_t > _DAY_S / 2:
        t -= _DAY_S
    elif ref_t - t > _DAY_S / 2:
        t += _DAY_S
    return t


class _Epoch:
    __slots__ = (
        "key",
        "tod",
        "t_host",
        "where",
        "kinds",
        "rmc_ok",
        "rmc_pos",
        "rmc_day",
        "speed_mps",
        "course_deg",
        "gga_quality",
        "gga_pos",
        "hdop",
        "heading_deg",
        "vtg_speed_mps",
        "vtg_course_deg",
    )

    def __init__(self, key: int, tod: float, t_host: float, where: str):
        self.key = key
        self.tod = tod
        self.t_host = t_host
        self.where = where
        self.kinds: dict[str, str] = {}  # sentence type -> talker of the one used
        self.rmc_ok: bool | None = None  # None: no RMC in this epoch
        self.rmc_pos: tuple[float, float] | None = None
        self.rmc_day: int | None = None  # days since 1970-01-01
        self.speed_mps = math.nan
        self.course_deg = math.nan
        self.gga_quality: int | None = None  # None: no GGA in this epoch
        self.gga_pos: tuple[float, float] | None = None
        self.hdop = math.nan
        self.heading_deg = math.nan
        self.vtg_speed_mps = math.nan
        self.vtg_course_deg = math.nan


_TEXT = (str, bytes)
_NO_FIXES = Fixes.empty()  # what a feed that completed no epoch returns (nothing to fill)


class NmeaParser:
    """Incremental NMEA parser; see the module docstring for the rules."""

    def __init__(
        self,
        skips: SkipCounter | None = None,
        accept_missing_checksum: bool = False,
        fast: bool = True,
    ):
        self.skips = skips if skips is not None else SkipCounter()
        # False: every line through the general path only (the reference the fast path is
        # tested and benched against; the same output, slower)
        self.fast = fast
        self.ignored: Counter = Counter()  # standard sentence types not used, by type
        self.accept_missing_checksum = accept_missing_checksum
        self.lines = 0  # lines fed
        self.sentences = 0  # sentences used (checksum good, type used)
        self.fixes = 0  # fixes emitted
        self.host_time_seen = False  # some line carried a host receive time prefix
        self._epoch: _Epoch | None = None
        self._ref_t = math.nan  # the last placed fix (or ZDA) time: the date for dateless epochs
        self._rows: list[tuple] = []

    # -- public --------------------------------------------------------------------------

    def feed(self, lines: Iterable[str], where_prefix: str = "", first_line: int = 1) -> Fixes:
        """Parses lines; returns the fixes whose epochs were completed by them."""
        if isinstance(lines, _TEXT):
            lines = lines.splitlines()
        src = where_prefix or "<nmea>"
        n = first_line
        if self.fast:
            plain = self._plain
            for line in lines:
                self.lines += 1
                try:
                    if not plain(line, src, n):
                        self._line(line, src, n)
                except Exception:  # never let one line stop the trip; but say so
                    self.skips.skip(R_INTERNAL, f"{src}:{n}")
                n += 1
            return self._take() if self._rows else _NO_FIXES
        for line in lines:
            self.lines += 1
            try:
                self._line(line, src, n)
            except Exception:
                self.skips.skip(R_INTERNAL, f"{src}:{n}")
            n += 1
        return self._take()

    def flush(self) -> Fixes:
        """End of input: closes the open epoch."""
        if self._epoch is not None:
            ep, self._epoch = self._epoch, None
            self._close(ep)
        return self._take()

    # -- lines and sentences -------------------------------------------------------------

    def _take(self) -> Fixes:
        if not self._rows:
            return _NO_FIXES
        if not self.fast:
            return self._take_columns()
        # one array for the rows, each column a contiguous row of it (one fix, as a live or
        # replayed stream mostly emits: its columns are contiguous as they are); quality
        # (0..6) is exact as a float
        f = np.array(self._rows, np.float64).T
        if len(self._rows) > 1:
            f = f.copy()
        self._rows = []
        return Fixes(
            t_utc=f[0],
            t_host=f[1],
            lat_deg=f[2],
            lon_deg=f[3],
            speed_mps=f[4],
            course_deg=f[5],
            heading_deg=f[6],
            quality=f[7].astype(np.int8),
            hdop=f[8],
        )

    def _take_columns(self) -> Fixes:
        cols = list(zip(*self._rows, strict=True))
        self._rows = []
        f = [np.asarray(c, np.float64) for c in cols]
        return Fixes(
            t_utc=f[0],
            t_host=f[1],
            lat_deg=f[2],
            lon_deg=f[3],
            speed_mps=f[4],
            course_deg=f[5],
            heading_deg=f[6],
            quality=np.asarray(cols[7], np.int8),
            hdop=f[8],
        )

    def _line(self, line, src: str, n: int) -> None:
        if not isinstance(line, str):
            if isinstance(line, bytes | bytearray):
                line = bytes(line).decode("ascii", "replace")
            else:
                self.skips.skip(R_NOT_TEXT, f"{src}:{n}")
                return
        if len(line) > MAX_LINE_CHARS:
            self.skips.skip(R_TOO_LONG, f"{src}:{n}")
            return
        s = line.strip()
        if not s or s[0] == "#":  # blank lines and log headers (gpsd's test logs have them)
            return
        t_host = math.nan
        if s[0] == "(":
            m = _HOST_PREFIX.match(s)
            if m is None:
                self.skips.skip(R_PREFIX, f"{src}:{n}")
                return
            t_host = float(m.group(1))
            self.host_time_seen = True
            s = s[m.end() :]
        if "$" not in s and "!" not in s:
            self.skips.skip(R_GARBAGE, f"{src}:{n}")
            return
        pieces = [q for p in _SPLIT.split(s) if len(q := p.strip()) > 1 and q[0] in "$!"]
        if not pieces:
            self.skips.skip(R_GARBAGE, f"{src}:{n}")
            return
        last = len(pieces) - 1
        for i, p in enumerate(pieces):
            self._sentence(p, t_host, f"{src}:{n}", spliced=i < last)

    def _sentence(self, p: str, t_host: float, where: str, spliced: bool) -> None:
        if p[0] == "!":
            self.skips.skip(R_AIS, where)
            return
        if p[1] == "P":
            self.skips.skip(R_VENDOR, where)
            return
        star = p.rfind("*")
        if star < 0:
            body = p[1:]
        else:
            body = p[1:star]
        comma = body.find(",")
        addr = body if comma < 0 else body[:comma]
        if len(addr) != 5 or not addr.isalnum() or not addr.isupper():
            if spliced and star < 0:
                self.skips.skip(R_SPLICED, where)
            elif addr.isalnum():  # $SNRSTAT, $GYOACC...: a receiver's own, without the P
                self.skips.skip(R_UNKNOWN, where)
            else:
                self.skips.skip(R_GARBAGE, where)
            return
        kind = addr[2:]
        if kind not in _USED:
            self.ignored[kind] += 1
            return
        # Checksum: '*' then exactly two hex digits, ending the sentence.
        if star < 0:
            if spliced:
                self.skips.skip(R_SPLICED, where)
                return
            if not self.accept_missing_checksum:
                self.skips.skip(R_NO_CHECKSUM, where)
                return
        else:
            cs = p[star + 1 :]
            if len(cs) != 2 or cs[0] not in _HEX or cs[1] not in _HEX:
                self.skips.skip(R_SPLICED if spliced else R_BAD_CHECKSUM, where)
                return
            if int(cs, 16) != _xor(body):
                self.skips.skip(R_BAD_CHECKSUM, where)
                return
        fields = body.split(",")[1:]
        talker = addr[:2]
        self.sentences += 1
        # RMC and GGA, nearly every line of a log, are read from the fields directly, exactly
        # as pynmea2's attributes would give them (see _field, _datestamp, _gps_qual, _num):
        # building a pynmea2 object and reading ten attributes cost most of a replay's NMEA time.
        if kind == "RMC":
            self._rmc(talker, fields, t_host, where)
        elif kind == "GGA":
            self._gga(talker, fields, t_host, where)
        else:
            self._untimed(kind, talker, fields)

    def _untimed(self, kind: str, talker: str, fields: list[str]) -> None:
        """HDT, THS, VTG, ZDA: the sentences without an epoch of their own."""
        if kind == "HDT":
            self._heading(_num(pynmea2.HDT(talker, kind, fields).heading))
        elif kind == "THS":
            # pynmea2 has no THS: heading, mode (A autonomous, E estimated; M manual,
            # S simulator and V invalid are not measurements).
            if len(fields) >= 2 and fields[1] in ("A", "E"):
                self._heading(_num(fields[0]))
        elif kind == "VTG":
            self._vtg(pynmea2.VTG(talker, kind, fields))
        elif kind == "ZDA":
            self._zda(pynmea2.ZDA(talker, kind, fields))

    # -- the fast path -------------------------------------------------------------------

    def _plain(self, line, src: str, n: int) -> bool:
        """The common line read without the general path's splitting, regexes and pynmea2:
        one ``$`` sentence with a good checksum (after an optional ``(digits.digits) ``
        prefix), an RMC or GGA of the usual field count, or a type not used. For any other
        line it returns False having changed nothing, and ``_line`` reads it: so both paths
        give the same fixes, skips and counts (tests/test_nmea_fast.py)."""
        if type(line) is not str or len(line) > MAX_LINE_CHARS or not line.isascii():
            return False
        s = line.strip()
        m = _USUAL_LINE.fullmatch(s)
        if m is not None:
            other = m[27]
            if other is None:
                return self._usual(m, s, src, n)
            if other not in _USED:
                if m[1] is not None:
                    self.host_time_seen = True
                self.ignored[other] += 1
                return True
        if len(s) < 2:
            return False
        if s[0] == "(":
            k = s.find(") $")
            num = s[1:k]
            whole, _, frac = num.partition(".")
            if (
                k < 0
                or not 0 < len(whole) <= 12
                or not whole.isdigit()
                or len(frac) > 9
                or (frac and not frac.isdigit())
            ):
                return False
            t_host = float(num)
            p = s[k + 2 :]
        elif s[0] == "$":
            t_host = math.nan
            p = s
        else:
            return False
        # one sentence, its address five upper-case letters or digits, not a vendor's
        star = p.rfind("*")
        if (
            star < 7
            or p.find(",") != 6
            or p.find("$", 1) >= 0
            or "!" in p
            or p[1] == "P"
            or not p[1:6].isalnum()
            or not p[1:6].isupper()
        ):
            return False
        kind = p[3:6]
        if kind not in _USED:
            if t_host == t_host:
                self.host_time_seen = True
            self.ignored[kind] += 1
            return True
        cs = p[star + 1 :]
        body = p[1:star]
        if len(cs) != 2 or cs[0] not in _HEX or cs[1] not in _HEX or int(cs, 16) != _xor(body):
            return False
        f = body.split(",")  # f[0] is the address: f[i + 1] is the sentence's field i
        if kind == "RMC":
            if len(f) < 13 or (tod := _tod_s(f[1])) is None:
                return False
        elif kind == "GGA":
            if len(f) < 9 or (tod := _tod_s(f[1])) is None:
                return False
        else:
            tod = None
        if t_host == t_host:
            self.host_time_seen = True
        self.sentences += 1
        talker = p[1:3]
        if tod is None:
            self._untimed(kind, talker, f[1:])
        elif kind == "RMC":
            ok = f[2] == "A" and f[12] != "N"
            ep = self._open_at(tod, talker, kind, t_host, src, n)
            if ep is not None:
                ep.rmc_ok = ok
                ep.rmc_pos = _latlon_fast(f[3], f[4], f[5], f[6])
                ep.rmc_day = _day(f[9])
                ep.speed_mps = _num_fast(f[7]) * KNOT_MPS
                c = _num_fast(f[8])
                ep.course_deg = c % 360.0 if -360.0 <= c <= 720.0 else math.nan
        else:
            q = _gps_qual(f[6])
            ep = self._open_at(tod, talker, kind, t_host, src, n)
            if ep is not None:
                ep.gga_quality = q
                ep.gga_pos = _latlon_fast(f[2], f[3], f[4], f[5])
                ep.hdop = _num_fast(f[8])
        return True

    def _usual(self, m: re.Match, s: str, src: str, n: int) -> bool:
        """An RMC or GGA line of ``_USUAL_LINE``, read from its groups as ``_rmc``/``_gga``
        read the same fields; False (nothing changed) for a bad checksum or time."""
        g = m.groups()
        body = s[s.find("$") + 1 : -3]
        cs = _xor_short(body) if len(body) <= _FOLD_MAX_CHARS else _xor(body)
        if int(g[25], 16) != cs:
            return False
        rmc = g[2] is not None
        base = _hhmm_s(g[2] if rmc else g[15])
        sec = float(g[3] if rmc else g[16])  # digits, a point, digits: always a float
        if base is None or sec >= 61.0:
            return False
        tod = base + sec
        if g[0] is None:
            t_host = math.nan
        else:
            t_host = float(g[0])
            self.host_time_seen = True
        self.sentences += 1
        if rmc:
            ep = self._open_at(tod, g[1], "RMC", t_host, src, n)
            if ep is not None:
                ep.rmc_ok = g[4] == "A" and g[14] != "N"
                ep.rmc_pos = _position(g[5], g[6], g[7], g[8], g[9], g[10])
                ep.rmc_day = _day(g[13])
                ep.speed_mps = _num_fast(g[11]) * KNOT_MPS
                c = _num_fast(g[12])
                ep.course_deg = c % 360.0 if -360.0 <= c <= 720.0 else math.nan
        else:
            ep = self._open_at(tod, g[1], "GGA", t_host, src, n)
            if ep is not None:
                ep.gga_quality = _gps_qual(g[23])
                ep.gga_pos = _position(g[17], g[18], g[19], g[20], g[21], g[22])
                ep.hdop = _num_fast(g[24])
        return True

    def _open_at(
        self, tod: float, talker: str, kind: str, t_host: float, src: str, n: int
    ) -> _Epoch | None:
        """``_open`` for a time of day already read (the location formatted only when an
        epoch starts)."""
        key = round(tod * 1000.0)
        ep = self._epoch
        if ep is None or ep.key != key:
            if ep is not None:
                self._close(ep)
            ep = self._epoch = _Epoch(key, tod, t_host, f"{src}:{n}")
        elif ep.t_host != ep.t_host:
            ep.t_host = t_host
        had = ep.kinds.get(kind)
        if had is not None and (had == "GN" or talker != "GN"):
            self.ignored[f"{kind} repeated in its epoch"] += 1
            return None
        ep.kinds[kind] = talker
        return ep

    # -- per sentence type ---------------------------------------------------------------

    def _open(
        self, time_field: str, talker: str, kind: str, valid: bool, t_host: float, where: str
    ) -> _Epoch | None:
        """The epoch this RMC/GGA belongs to (closing the previous one if it is new), or
        None when the sentence is not to be used."""
        tod = _tod_s(time_field)
        if tod is None:
            # Receivers without a fix print empty fields: that is "no fix", not damage.
            if not valid:
                self.skips.skip(R_STATUS_V if kind == "RMC" else R_QUALITY, where)
            else:
                self.skips.skip(R_BAD_FIELD if time_field else R_NO_TIME, where)
            return None
        key = round(tod * 1000.0)
        ep = self._epoch
        if ep is None or ep.key != key:
            if ep is not None:
                self._close(ep)
            ep = self._epoch = _Epoch(key, tod, t_host, where)
        elif math.isnan(ep.t_host):
            ep.t_host = t_host
        # Multi-constellation receivers repeat a sentence per talker for one epoch
        # (GPGGA + GLGGA, GPRMC + GARMC): one epoch, one fix. The first is kept, except
        # that a GN (combined solution) sentence wins over a single-constellation one.
        had = ep.kinds.get(kind)
        if had is not None and (had == "GN" or talker != "GN"):
            self.ignored[f"{kind} repeated in its epoch"] += 1
            return None
        ep.kinds[kind] = talker
        return ep

    def _rmc(self, talker: str, f: list[str], t_host: float, where: str) -> None:
        # RMC fields: 0 time, 1 status, 2-5 lat, N/S, lon, E/W, 6 speed (kn), 7 course,
        # 8 date, 9-10 magnetic variation, 11 mode (NMEA 2.3), 12 nav status (4.1).
        # A field the sentence does not have reads '' (NMEA before 2.3), as in pynmea2.
        ok = _field(f, 1) == "A" and _field(f, 11) != "N"
        ep = self._open(_field(f, 0), talker, "RMC", ok, t_host, where)
        if ep is None:
            return
        ep.rmc_ok = ok
        ep.rmc_pos = _latlon(_field(f, 2), _field(f, 3), _field(f, 4), _field(f, 5))
        d = _datestamp(_field(f, 8))
        ep.rmc_day = d.toordinal() - _EPOCH_ORDINAL if isinstance(d, date) else None
        ep.speed_mps = _num(_field(f, 6)) * KNOT_MPS
        ep.course_deg = self._angle(_num(_field(f, 7)))

    def _gga(self, talker: str, f: list[str], t_host: float, where: str) -> None:
        # GGA fields: 0 time, 1-4 lat, N/S, lon, E/W, 5 quality, 6 satellites, 7 HDOP, ...
        q = _gps_qual(_field(f, 5))
        ep = self._open(_field(f, 0), talker, "GGA", q in _VALID_GGA_QUALITY, t_host, where)
        if ep is None:
            return
        ep.gga_quality = q
        ep.gga_pos = _latlon(_field(f, 1), _field(f, 2), _field(f, 3), _field(f, 4))
        ep.hdop = _num(_field(f, 7))

    def _heading(self, deg: float) -> None:
        if self._epoch is not None:
            deg = self._angle(deg)
            if not math.isnan(deg):
                self._epoch.heading_deg = deg

    def _vtg(self, msg) -> None:
        ep = self._epoch
        if ep is None or msg.faa_mode == "N":
            return
        ep.vtg_course_deg = self._angle(_num(msg.true_track))
        kmh = _num(msg.spd_over_grnd_kmph)
        ep.vtg_speed_mps = (
            kmh / 3.6 if not math.isnan(kmh) else _num(msg.spd_over_grnd_kts) * KNOT_MPS
        )

    def _zda(self, msg) -> None:
        # ZDA is only a date source (its time is not always the epoch's: ac12.log sends a
        # ZDA two seconds ahead of its RMC).
        tod = _tod_s(_field0(msg))
        try:
            day = date(int(msg.year), int(msg.month), int(msg.day)).toordinal() - _EPOCH_ORDINAL
        except (TypeError, ValueError, OverflowError):  # a year of ten digits overflows C int
            return
        if tod is not None and math.isnan(self._ref_t):
            self._ref_t = day * _DAY_S + tod

    @staticmethod
    def _angle(deg: float) -> float:
        return deg % 360.0 if -360.0 <= deg <= 720.0 else math.nan

    # -- closing an epoch ----------------------------------------------------------------

    def _close(self, ep: _Epoch) -> None:
        if ep.rmc_ok is False:
            self.skips.skip(R_STATUS_V, ep.where)
            return
        if ep.gga_quality is not None and ep.gga_quality not in _VALID_GGA_QUALITY:
            self.skips.skip(R_QUALITY, ep.where)
            return
        # The RMC's position when there is an RMC (it is the sentence with the date, and
        # the one gpsd reports); the GGA's only for an epoch without RMC.
        pos = ep.rmc_pos if ep.rmc_ok else ep.gga_pos
        if pos is None:
            self.skips.skip(R_NO_POSITION, ep.where)
            return
        if ep.rmc_day is not None:
            t = ep.rmc_day * _DAY_S + ep.tod
        elif not math.isnan(self._ref_t):
            t = _nearest_day(self._ref_t, ep.tod)
        elif not math.isnan(ep.t_host):
            t = _nearest_day(ep.t_host, ep.tod)
        else:
            self.skips.skip(R_NO_DATE, ep.where)
            return
        self._ref_t = t
        speed, course = ep.speed_mps, ep.course_deg
        if math.isnan(speed):
            speed = ep.vtg_speed_mps
        if math.isnan(course):
            course = ep.vtg_course_deg
        quality = ep.gga_quality if ep.gga_quality is not None else 0
        self._rows.append(
            (t, ep.t_host, pos[0], pos[1], speed, course, ep.heading_deg, quality, ep.hdop)
        )
        self.fixes += 1
