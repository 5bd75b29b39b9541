"""A trip directory (docs/formats.md §3 (trip directory)): which file is which."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from agent.errors import InputError

# python-can's LogReader picks its parser by suffix; these are the forms it reads.
RADAR_NAMES = (
    "radar.log",
    "radar.asc",
    "radar.blf",
    "radar.trc",
    "radar.log.gz",
    "radar.asc.gz",
    "radar.trc.gz",
)


@dataclass(frozen=True)
class TripFiles:
    name: str
    radar: Path
    gps: Path
    vehicle: Path
    map: Path | None
    truth: Path | None


def find_trip(
    trip_dir: str | Path | None,
    radar: str | Path | None = None,
    gps: str | Path | None = None,
    vehicle: str | Path | None = None,
    stall_map: str | Path | None = None,
    truth: str | Path | None = None,
) -> TripFiles:
    """Files named on the command line take the place of the trip directory's own."""
    d = Path(trip_dir) if trip_dir is not None else None
    if d is not None and not d.is_dir():
        raise InputError(d, "no such trip directory" if not d.exists() else "not a directory")

    def pick(given, names: tuple[str, ...], what: str, required: bool) -> Path | None:
        if given is not None:
            p = Path(given)
            if not p.is_file():
                raise InputError(p, f"no such {what} file")
            return p
        if d is not None:
            for n in names:
                if (d / n).is_file():
                    return d / n
        if required:
            where = d if d is not None else Path(".")
            raise InputError(where, f"no {what} file ({_one_of(names)}) in the trip{_hint(d)}")
        return None

    name = d.resolve().name if d is not None else "trip"
    return TripFiles(
        name=name,
        radar=pick(radar, RADAR_NAMES, "radar log", True),
        gps=pick(gps, ("gps.nmea", "gps.log", "gps.txt"), "NMEA log", True),
        vehicle=pick(vehicle, ("vehicle.toml",), "vehicle", True),
        map=pick(stall_map, ("map.geojson", "map.json"), "map", False),
        truth=pick(truth, ("truth.json",), "truth", False),
    )


def _one_of(names: tuple[str, ...]) -> str:
    return names[0] if len(names) == 1 else f"{', '.join(names[:-1])} or {names[-1]}"


def _hint(d: Path | None) -> str:
    """What to do instead: a folder of trips is not a trip (``replay DIR/*``); else what a
    trip directory holds."""
    if d is None:
        return ""
    try:
        trips = sorted(
            p.name
            for p in d.iterdir()
            if p.is_dir() and any((p / n).is_file() for n in RADAR_NAMES)
        )
    except OSError:
        trips = []
    if trips:
        shown = ", ".join(trips[:4]) + (", ..." if len(trips) > 4 else "")
        return f"; it holds trip directories ({shown}): name them, e.g. `parkagent replay {d}/*`"
    return (
        "; a trip directory holds radar.log (CAN frames, candump -L), gps.nmea and "
        "vehicle.toml, and optionally map.geojson and truth.json (docs/formats.md §3)"
    )
