"""Signed messages: the canonical msgpack, HMAC-SHA256 per vehicle, the key file."""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import struct

import msgpack
import pytest

from agent.model.auth import (
    add_key,
    canonical_bytes,
    load_keys,
    sign,
    signature,
    verify,
)
from agent.model.errors import InputError

KEY = bytes(range(32))


def _msg() -> dict:
    return {
        "schema": "parkagent.occupancy/1",
        "vehicle_id": "probe-01",
        "seq": 7,
        "segment": {
            "id": "probe-01-000007",
            "t_start": 1700000012.3,
            "t_end": 1700000047.9,
            "points": 5321,
            "heading_deg": 87.5,
        },
        "stalls": [{"id": "A-001", "occupied": True, "p_occupied": 0.93}],
        "gaps": [],
        "clusters": [{"center": [-83.71612, 42.29311], "points": 152}],
    }


def test_canonical_bytes_by_hand():
    # {"b": 1, "a": [1.5, "x"]}: keys sorted, 1.5 as a float 64, ints shortest.
    expected = (
        b"\x82"  # map of 2
        + b"\xa1a"
        + b"\x92"
        + b"\xcb"
        + struct.pack(">d", 1.5)
        + b"\xa1x"
        + b"\xa1b"
        + b"\x01"
    )
    assert canonical_bytes({"b": 1, "a": [1.5, "x"], "hmac": "ignored"}) == expected
    tag = hmac.new(KEY, expected, hashlib.sha256).hexdigest()
    assert signature({"b": 1, "a": [1.5, "x"]}, KEY) == tag


def test_sign_then_verify_and_key_order_does_not_matter():
    signed = sign(_msg(), KEY)
    assert len(signed["hmac"]) == 64 and verify(signed, KEY)
    # The same values built in another key order (another implementation) verify.
    reordered = {k: signed[k] for k in reversed(list(signed))}
    reordered["segment"] = dict(reversed(list(signed["segment"].items())))
    assert verify(reordered, KEY)


def test_it_survives_the_wire_as_msgpack_and_as_json_lines():
    signed = sign(_msg(), KEY)
    assert verify(msgpack.unpackb(msgpack.packb(signed, use_bin_type=True), raw=False), KEY)
    assert verify(json.loads(json.dumps(signed)), KEY)
    # A float32 on the wire is another value: the canonical form is of values.
    packed = msgpack.packb(signed, use_bin_type=True, use_single_float=True)
    assert not verify(msgpack.unpackb(packed, raw=False), KEY)


@pytest.mark.parametrize(
    "tamper",
    [
        lambda m: m["stalls"][0].__setitem__("occupied", False),
        lambda m: m.__setitem__("seq", 8),
        lambda m: m["segment"].__setitem__("t_end", 1700000047.8),
        lambda m: m.__setitem__("vehicle_id", "probe-02"),
        lambda m: m.__setitem__("extra", 1),
        lambda m: m.__setitem__("hmac", m["hmac"][:-1] + ("0" if m["hmac"][-1] != "0" else "1")),
        lambda m: m.__setitem__("hmac", m["hmac"].upper()),
        lambda m: m.pop("hmac"),
    ],
)
def test_any_change_breaks_the_signature(tamper):
    signed = sign(_msg(), KEY)
    tamper(signed)
    assert not verify(signed, KEY)


def test_wrong_key_and_uncanonical_values_fail():
    signed = sign(_msg(), KEY)
    assert not verify(signed, b"k" * 32)
    bad = dict(signed)
    bad["stalls"] = [{1: "non-string key"}]
    assert not verify(bad, KEY)


def test_key_file_round_trip_and_add_key(tmp_path):
    path = tmp_path / "keys.toml"
    k1 = add_key(path, "probe-01")
    k2 = add_key(path, "probe-02")
    assert len(k1) == 32 and k1 != k2
    assert load_keys(path) == {"probe-01": k1, "probe-02": k2}
    assert os.stat(path).st_mode & 0o777 == 0o600
    with pytest.raises(InputError, match="has a key already"):
        add_key(path, "probe-01")


@pytest.mark.parametrize(
    "text, match",
    [
        ('[keys]\n"probe-01" = "zz"\n', "not hex"),
        ('[keys]\n"probe-01" = "00ff"\n', "shorter than 16"),
        ('[keys]\n"probe-01" = 5\n', "hex string"),
        ("keys = 3\n", "must be a table"),
        ("[keys\n", "not valid TOML"),
    ],
)
def test_bad_key_files_are_input_errors(tmp_path, text, match):
    path = tmp_path / "keys.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=match):
        load_keys(path)


def test_missing_key_file(tmp_path):
    with pytest.raises(InputError, match="no such key file"):
        load_keys(tmp_path / "nope.toml")
