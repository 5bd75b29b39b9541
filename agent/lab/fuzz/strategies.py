"""Hypothesis strategies for outsiders' bytes: real inputs mutated, and values from scratch.

A mutation is drawn as a short list of operations at positions given as fractions of the
input's length (so that shrinking works on any input): flip a bit, overwrite a byte,
insert bytes (random, or a token known to hurt parsers: 400 digits, a tab, NaN, deep
brackets, a NUL), delete or duplicate a range, splice in another seed. Line formats get
line operations too (duplicate, drop, swap, truncate a line).
"""

from __future__ import annotations

import math

from hypothesis import strategies as st

# Bytes that parsers trip over, inserted whole.
TOKENS = (
    b"9" * 400,
    b"-" + b"1" * 40,
    b"1e400",
    b"NaN",
    b"Infinity",
    b"-0",
    b"\t",
    b"\x0b",
    b"\x00",
    b"\r",
    b"\n",
    b"\xff\xfe",
    b"\xc1",
    b"(",
    b")",
    b"#",
    b"$",
    b"*",
    b",",
    b"[" * 40,
    b"{" * 40,
    b'"',
    b"\\",
    b"\xed\xa0\x80",  # a UTF-8 encoded lone surrogate
    b"\xe2\x80\xa8",  # a Unicode line separator
    b"\xdf\xff\xff\xff\xff",  # msgpack map32 header claiming 4 G entries
    b"\xdd\x7f\xff\xff\xff",  # msgpack array32
    b"\x91" * 60,  # msgpack nesting
    b"\xcb\x7f\xf8\x00\x00\x00\x00\x00\x00",  # msgpack float64 NaN
    b"\xcf\xff\xff\xff\xff\xff\xff\xff\xff",  # uint64 max
    b"\xd6\xff\x00\x00\x00\x00",  # timestamp ext
)

_frac = st.floats(0.0, 1.0, allow_nan=False)


def _at(n: int, f: float) -> int:
    return min(n, int(f * (n + 1)))


def _op():
    return st.one_of(
        st.tuples(st.just("flip"), _frac, st.integers(0, 7)),
        st.tuples(st.just("set"), _frac, st.integers(0, 255)),
        st.tuples(st.just("insert"), _frac, st.binary(min_size=1, max_size=12)),
        st.tuples(st.just("token"), _frac, st.sampled_from(TOKENS)),
        st.tuples(st.just("delete"), _frac, _frac),
        st.tuples(st.just("dup"), _frac, _frac),
        st.tuples(st.just("truncate"), _frac, st.just(0)),
        st.tuples(st.just("repeat"), _frac, st.integers(2, 200)),
    )


def apply_ops(data: bytes, ops: list[tuple], splice: bytes = b"") -> bytes:
    b = bytearray(data)
    for kind, f, arg in ops:
        n = len(b)
        i = _at(n, f)
        if kind == "flip" and n:
            b[min(i, n - 1)] ^= 1 << arg
        elif kind == "set" and n:
            b[min(i, n - 1)] = arg
        elif kind == "insert" or kind == "token":
            b[i:i] = arg
        elif kind == "delete":
            b[i : i + 1 + int(arg * 64)] = b""
        elif kind == "dup":
            j = i + 1 + int(arg * 64)
            b[j:j] = b[i:j]
        elif kind == "truncate":
            del b[i:]
        elif kind == "repeat" and n:
            b[i:i] = b[i : i + 1] * arg  # a run: 200 of one byte
    if splice and ops and ops[0][0] == "flip" and ops[0][2] == 7:
        b += splice  # sometimes another seed's bytes follow
    return bytes(b)


def mutated(seeds: list[bytes], max_ops: int = 6) -> st.SearchStrategy[bytes]:
    """A seed, mutated by up to ``max_ops`` operations (none, often: the valid path must
    be reached too)."""
    return st.builds(
        apply_ops,
        st.sampled_from(seeds),
        st.lists(_op(), max_size=max_ops),
        st.sampled_from([b"", *seeds]),
    )


def _line_op():
    return st.one_of(
        st.tuples(st.just("dup"), _frac, _frac),
        st.tuples(st.just("drop"), _frac, _frac),
        st.tuples(st.just("swap"), _frac, _frac),
        st.tuples(st.just("cut"), _frac, _frac),
        st.tuples(st.just("bytes"), _frac, st.lists(_op(), min_size=1, max_size=3)),
    )


def apply_line_ops(lines: list[bytes], ops: list[tuple]) -> list[bytes]:
    out = list(lines)
    for kind, f, arg in ops:
        if not out:
            break
        i = min(len(out) - 1, int(f * len(out)))
        if kind == "dup":
            out.insert(i, out[min(len(out) - 1, int(arg * len(out)))])
        elif kind == "drop":
            del out[i]
        elif kind == "swap":
            j = min(len(out) - 1, int(arg * len(out)))
            out[i], out[j] = out[j], out[i]
        elif kind == "cut":
            out[i] = out[i][: int(arg * len(out[i]))]
        elif kind == "bytes":
            out[i] = apply_ops(out[i], arg)
    return out


def mutated_lines(lines: list[bytes], max_ops: int = 8) -> st.SearchStrategy[list[bytes]]:
    """A run of the seed lines (from a random start), line- and byte-mutated."""
    n = len(lines)
    return st.builds(
        lambda a, k, ops: apply_line_ops(lines[a : a + k], ops),
        st.integers(0, max(0, n - 1)),
        st.integers(1, max(1, n)),
        st.lists(_line_op(), max_size=max_ops),
    )


# -- values --------------------------------------------------------------------------------

_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**64), 2**64),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, math.nan, math.inf, 1e308, 5e-324]),
    st.text(max_size=20),
    st.binary(max_size=10),
)


def values(max_leaves: int = 30) -> st.SearchStrategy:
    """msgpack-able values, nested, with non-string keys too."""
    return st.recursive(
        _scalars,
        lambda inner: st.one_of(
            st.lists(inner, max_size=5),
            st.dictionaries(st.one_of(st.text(max_size=8), st.integers(-5, 5)), inner, max_size=5),
        ),
        max_leaves=max_leaves,
    )


def deep(depth: int) -> object:
    v: object = []
    for _ in range(depth):
        v = [v]
    return v


def field_edits(paths: list[tuple]) -> st.SearchStrategy[list[tuple]]:
    """Edits of a message: (path, new value) with values from scratch, deep nesting, or
    a deletion (the value ``_DELETE``)."""
    value = st.one_of(
        values(),
        st.integers(0, 600).map(deep),
        st.just(10**400),
        st.just(DELETE),
        st.lists(st.fixed_dictionaries({"id": st.text(max_size=70), "occupied": values()})),
    )
    return st.lists(st.tuples(st.sampled_from(paths), value), max_size=4)


DELETE = object()


def apply_edits(msg: dict, edits: list[tuple]) -> dict:
    import copy

    out = copy.deepcopy(msg)
    for path, v in edits:
        node = out
        for k in path[:-1]:
            if (
                isinstance(node, dict)
                and k in node
                or isinstance(node, list)
                and isinstance(k, int)
                and k < len(node)
            ):
                node = node[k]
            else:
                node = None
                break
        if node is None:
            continue
        last = path[-1]
        if isinstance(node, dict):
            if v is DELETE:
                node.pop(last, None)
            else:
                node[last] = v
        elif isinstance(node, list) and isinstance(last, int) and last < len(node):
            if v is DELETE:
                del node[last]
            else:
                node[last] = v
    return out


# TOML values that are valid TOML but not what the file wants (a wrong type, a huge or
# non-finite number, a date, nesting), put in the place of a key's value.
TOML_VALUES = (
    '"x"',
    '""',
    "-1",
    "0",
    "1e400",
    "-1e400",
    "nan",
    "inf",
    "9" * 30,
    "0x7fffffffffffffff",
    "true",
    "[]",
    "[1, 2, 3]",
    "[[[[[[[[]]]]]]]]",
    "{a = 1}",
    "1979-05-27T07:32:00Z",
    "07:32:00",
    '"\\u0000"',
    '"' + "a" * 300 + '"',
    "3.14",
)


def _toml_edit(text: str, edits: list[tuple[float, str]]) -> bytes:
    lines = text.splitlines()
    assigned = [i for i, ln in enumerate(lines) if " = " in ln]
    for f, value in edits:
        i = assigned[min(len(assigned) - 1, int(f * len(assigned)))]
        key = lines[i].split(" = ", 1)[0]
        lines[i] = f"{key} = {value}"
    return ("\n".join(lines) + "\n").encode()


def toml_edited(text: str) -> st.SearchStrategy[bytes]:
    """The TOML seed with some keys' values replaced by valid TOML of the wrong kind."""
    return st.builds(
        _toml_edit, st.just(text), st.lists(st.tuples(_frac, st.sampled_from(TOML_VALUES)))
    )


def json_edited(doc: object, paths: list[tuple]) -> st.SearchStrategy[bytes]:
    """The JSON seed document with some of its fields replaced (any JSON value, deep
    nesting, a 400-digit integer, NaN) or deleted."""
    import json

    def dump(edits) -> bytes:
        out = apply_edits(doc, edits)
        try:
            return json.dumps(out, default=repr).encode()
        except (ValueError, TypeError, RecursionError):
            return json.dumps(doc).encode()

    return st.builds(dump, field_edits(paths))
