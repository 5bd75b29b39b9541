"""Unknown keys in a TOML file a person wrote (the vehicle file, agent.toml): an error that
names the file, the line and the nearest known key, instead of a setting silently ignored
(``idd = "probe-07"`` would otherwise leave the car's id at its default).

The files say what keys they know in a table: ``{"table": {"key": "what it is", ...}}``,
where a table of an array of tables (``[[radar.sensors]]``) is named with its dotted path
and ``None`` marks a table whose other keys someone else checks (a radar profile's
options). ``check_tables`` walks a parsed document against it. tomllib gives no positions,
so ``key_line`` finds the line in the text: the header of the table (the index-th one of
an array of tables), then the key under it.
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Iterable, Mapping
from pathlib import Path

from agent.errors import InputError

_ARRAY_HEADER = re.compile(r"^\s*\[\[\s*([^\]]+?)\s*\]\]")
_HEADER = re.compile(r"^\s*\[\s*([^\]]+?)\s*\]")
_PART = r"""(?:"[^"]*"|'[^']*'|[A-Za-z0-9_\-]+)"""
_KEY = re.compile(rf"^\s*({_PART}(?:\s*\.\s*{_PART})*)\s*=")


def _norm(dotted: str) -> str:
    parts = re.findall(r""""([^"]*)"|'([^']*)'|([A-Za-z0-9_\-]+)""", dotted)
    return ".".join(a or b or c for a, b, c in parts)


def key_line(text: str, table: str, key: str, index: int | None = None) -> int | None:
    """The 1-based line where ``key`` is set in ``table`` ("" for the top level; for an
    array of tables, its ``index``-th table), or where table ``key`` begins; None when it
    cannot be told (an inline table, say)."""
    want = f"{table}.{key}" if table else key
    current, current_index = "", 0
    counts: dict[str, int] = {}
    for no, line in enumerate(text.splitlines(), 1):
        m = _ARRAY_HEADER.match(line)
        if m:
            current = _norm(m.group(1))
            current_index = counts.get(current, 0)
            counts[current] = current_index + 1
            if current == want or current.startswith(want + "."):
                return no
            continue
        m = _HEADER.match(line)
        if m:
            current, current_index = _norm(m.group(1)), 0
            if current == want or current.startswith(want + "."):
                return no
            continue
        m = _KEY.match(line)
        if m:
            full = _norm(m.group(1))
            full = f"{current}.{full}" if current else full
            in_table = current == table and (index is None or current_index == index)
            if (full == want or full.startswith(want + ".")) and (in_table or not table):
                return no
    return None


def nearest(key: str, known: Iterable[str]) -> str | None:
    """The known key a typo most likely meant (difflib's closest match), or None."""
    close = difflib.get_close_matches(key, list(known), n=1, cutoff=0.6)
    return close[0] if close else None


def unknown_key_error(
    path: str | Path,
    text: str,
    table: str,
    key: str,
    known: Iterable[str],
    index: int | None = None,
) -> InputError:
    """``index``: which table of an array of tables (None: a plain table)."""
    known = sorted(known)
    where = f"[{table}]" if index is None else f"[[{table}]] number {index + 1}"
    what = f"{where} unknown key '{key}'" if table else f"unknown section [{key}]"
    guess = nearest(key, known)
    if guess is not None:
        guess = f"'{guess}'" if table else f"[{guess}]"
    hint = f"; did you mean {guess}?" if guess else ""
    shown = ", ".join(known) if table else ", ".join(f"[{k}]" for k in known)
    return InputError(
        path, f"{what}{hint} (known: {shown})", line=key_line(text, table, key, index)
    )


def check_tables(
    doc: Mapping, schema: Mapping[str, Mapping[str, str] | None], path: str | Path, text: str
) -> None:
    """Raises the InputError of the first unknown table or key of ``doc`` (a parsed TOML
    document) under ``schema``. Tables of the schema that are absent are not an error;
    a value of the wrong type is the reader's to report."""
    top = {name.split(".")[0] for name in schema}
    for name in doc:
        if name not in top:
            raise unknown_key_error(path, text, "", name, top)
    for name, known in schema.items():
        if known is None:
            continue
        value: object = doc
        for part in name.split("."):
            value = value.get(part) if isinstance(value, Mapping) else None
        array = isinstance(value, list)
        for i, table in enumerate(value if array else [value]):
            if not isinstance(table, Mapping):
                continue
            sub = {k for k in schema if k.startswith(name + ".")}
            allowed = set(known) | {k[len(name) + 1 :].split(".")[0] for k in sub}
            for key in table:
                if key not in allowed:
                    raise unknown_key_error(path, text, name, key, allowed, i if array else None)
