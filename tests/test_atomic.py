"""agent.io.atomic: a file replaced whole, or left as it was."""

from __future__ import annotations

import os
import stat

import pytest

from agent.io.atomic import write_atomic


def test_replaces_whole_and_leaves_no_temporary(tmp_path):
    p = tmp_path / "map.geojson"
    write_atomic(p, b"first")
    write_atomic(p, b"second, longer than the first")
    assert p.read_bytes() == b"second, longer than the first"
    assert sorted(os.listdir(tmp_path)) == ["map.geojson"]


def test_a_secret_is_created_readable_by_the_owner_only(tmp_path):
    p = tmp_path / "keys.toml"
    write_atomic(p, b"[keys]\n", mode=0o600)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600


def test_a_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    p = tmp_path / "state"
    write_atomic(p, b"old")

    def broken(fd, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "write", broken)
    with pytest.raises(OSError):
        write_atomic(p, b"new")
    monkeypatch.undo()
    assert p.read_bytes() == b"old"
    assert sorted(os.listdir(tmp_path)) == ["state"]  # nor half a temporary


def test_atomic_output_replaces_only_on_success(tmp_path):
    import pytest

    from agent.io.atomic import atomic_output

    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_output(target) as f:
        f.write(b"half a ")
        raise RuntimeError("the run failed")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]  # no temporary left
    with atomic_output(target) as f:
        f.write(b"new and whole")
    assert target.read_bytes() == b"new and whole"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]
    assert target.stat().st_mode & 0o777 == 0o666 & ~_umask()


def _umask() -> int:
    import os

    m = os.umask(0)
    os.umask(m)
    return m
