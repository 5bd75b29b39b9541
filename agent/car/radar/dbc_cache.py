"""DBC files read through a cache of their catalogs, so that a start does without cantools.

Importing cantools (with python-can) and parsing a DBC cost a replay 0.2 to 0.3 s before its
first frame, every time, for the same few files. The decoder needs only the DBC's catalog
(agent.car.radar.dbc_catalog: messages and bit fields), which is kept as JSON in
``$XDG_CACHE_HOME/parkagent/dbc/`` (else ``~/.cache/parkagent/dbc/``), one file per
catalog, named by the SHA-256 of the DBC's bytes and of what the extraction depends on:
the format below, the code that extracts (its modules' source) and cantools' version.
A changed DBC, a new cantools or a changed extractor is a new name: nothing goes stale.

The cache is an optimisation only. A missing, unreadable, damaged or foreign file is
ignored (the DBC is parsed and the file written anew); a cache directory that cannot be
made or written (a read-only home, the daemon's sandbox without a CacheDirectory=) means
no cache, not an error. Files are replaced whole (agent.model.atomic), and JSON is all
they hold: a cache file is never code.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import os
from importlib.util import find_spec
from pathlib import Path
from typing import TYPE_CHECKING

from agent.car.radar import bitfields, dbc_catalog
from agent.car.radar.dbc_catalog import DbcCatalog, catalog_from_database
from agent.model.atomic import atomic_output
from agent.model.errors import InputError

if TYPE_CHECKING:  # the type only: importing cantools is what the cache saves
    from cantools.database.can import Database

FORMAT = "parkagent-dbc-catalog/1"  # the file's layout; bump when it changes
DBC_ENCODING = "cp1252"  # cantools' default for a .dbc file (load_file)


def cache_dir() -> Path | None:
    """Where catalogs are kept: ``$XDG_CACHE_HOME/parkagent/dbc`` when XDG_CACHE_HOME is an
    absolute path (the XDG spec ignores a relative one), else ``~/.cache/parkagent/dbc``;
    None without a home."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    if not os.path.isabs(base):
        try:
            base = str(Path.home() / ".cache")
        except (RuntimeError, KeyError):  # no HOME and no passwd entry
            return None
    return Path(base) / "parkagent" / "dbc"


def load_dbc(path: str | Path) -> Database:
    """The cantools Database of a DBC file (for what needs more than the catalog: the
    lab's encoders, tests). Raises InputError naming the file."""
    path = Path(path)
    return parse_dbc(path, _read(path))


def parse_dbc(path: Path, data: bytes) -> Database:
    """cantools' parse of a DBC's bytes, as ``load_file(path, "dbc", strict=False)`` reads
    the file (cp1252, undecodable bytes replaced, universal newlines)."""
    import cantools  # here, not at the top: with a warm cache a start never needs it

    text = io.TextIOWrapper(io.BytesIO(data), encoding=DBC_ENCODING, errors="replace")
    try:
        return cantools.database.load(text, database_format="dbc", strict=False)
    except Exception as e:  # cantools raises many kinds (ParseError, Error, UnicodeError...)
        raise InputError(path, f"not a readable DBC file: {e}") from None


def load_catalog(path: str | Path) -> DbcCatalog:
    """The catalog of a DBC file: from the cache when it holds this file's, else parsed
    (cantools) and stored. Raises InputError naming the file, as load_dbc does."""
    path = Path(path)
    data = _read(path)
    key = catalog_key(data)
    where = cache_dir()
    entry = None if where is None else where / f"{key}.json"
    if entry is not None:
        cat = read_entry(entry, key)
        if cat is not None:
            return cat
    cat = catalog_from_database(parse_dbc(path, data))
    if entry is not None:
        write_entry(entry, key, cat, path)
    return cat


def catalog_key(data: bytes) -> str:
    """The cache name of a DBC's catalog: a hash of its bytes and of the extraction's own
    version (format, extracting code, cantools)."""
    h = hashlib.sha256()
    h.update(f"{FORMAT}\0{_cantools_version()}\0".encode())
    h.update(_code_digest())
    h.update(data)
    return h.hexdigest()


def read_entry(entry: Path, key: str) -> DbcCatalog | None:
    """The catalog a cache file holds, or None when it is missing, unreadable, damaged,
    another format's or another key's."""
    try:
        doc = json.loads(entry.read_bytes())
        if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("key") != key:
            return None
        return dbc_catalog.catalog_from_json(doc.get("messages"))
    except (OSError, ValueError, RecursionError):  # ValueError: bad JSON, UTF-8 or content
        return None


def write_entry(entry: Path, key: str, cat: DbcCatalog, dbc_path: Path) -> bool:
    """Stores a catalog; False (and nothing written) when the cache directory cannot be
    made or written."""
    doc = {
        "format": FORMAT,
        "key": key,
        "dbc": str(dbc_path),  # for a person looking at the cache; not read back
        "messages": dbc_catalog.catalog_to_json(cat),
    }
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        with atomic_output(entry) as f:
            f.write(json.dumps(doc, separators=(",", ":")).encode())
    except OSError:
        return False
    return True


def _read(path: Path) -> bytes:
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        return path.read_bytes()
    except OSError as e:
        raise InputError(path, f"not a readable DBC file: {e}") from None


@functools.cache
def _code_digest() -> bytes:
    """A hash of the modules whose code decides what a catalog holds, so that a change to
    them (a rule of BitField's, the extraction) cannot meet an old catalog."""
    h = hashlib.sha256()
    for mod in (bitfields, dbc_catalog):
        try:
            h.update(Path(mod.__file__).read_bytes())
        except (OSError, TypeError):  # no source beside the module: FORMAT alone
            h.update(mod.__name__.encode())
    return h.digest()


@functools.cache
def _cantools_version() -> str:
    """cantools' version without importing it: the name of its ``.dist-info`` directory
    beside the package (what pip installs), else importlib.metadata's answer (which costs
    ~40 ms to import), else "unknown"."""
    spec = find_spec("cantools")
    if spec is None or not spec.origin:
        return "none"
    site = Path(spec.origin).parent.parent
    try:
        found = sorted(
            n[len("cantools-") : -len(".dist-info")]
            for n in os.listdir(site)
            if n.startswith("cantools-") and n.endswith(".dist-info")
        )
    except OSError:
        found = []
    if len(found) == 1:
        return found[0]
    from importlib import metadata  # an unusual install: ask the slow way

    try:
        return metadata.version("cantools")
    except metadata.PackageNotFoundError:
        return "unknown"
