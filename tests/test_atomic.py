"""atomic_write: the target appears whole or keeps its old content; no temporary is left."""

from __future__ import annotations

import os
import stat

import pytest

from rgdagger.atomic import atomic_write, write_bytes_atomic


def test_write_creates_parents_and_leaves_no_temporary(tmp_path):
    out = tmp_path / "a" / "b.bin"
    assert write_bytes_atomic(out, b"hello") == out
    assert out.read_bytes() == b"hello"
    assert sorted(p.name for p in out.parent.iterdir()) == ["b.bin"]


def test_error_in_block_keeps_old_content_and_removes_temporary(tmp_path):
    out = tmp_path / "x.txt"
    out.write_text("old")
    with pytest.raises(RuntimeError), atomic_write(out) as tmp:
        tmp.write_text("half")
        assert tmp.parent == out.parent and tmp.name.startswith(".x.txt.")
        raise RuntimeError("boom")
    assert out.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.txt"]


def test_permissions_follow_the_umask_not_mkstemp(tmp_path):
    old = os.umask(0o022)
    try:
        out = write_bytes_atomic(tmp_path / "p.bin", b"", fsync=True)
    finally:
        os.umask(old)
    assert stat.S_IMODE(out.stat().st_mode) == 0o644


def test_replaces_an_existing_file(tmp_path):
    out = tmp_path / "r.bin"
    write_bytes_atomic(out, b"1")
    with atomic_write(out) as tmp:
        tmp.write_bytes(b"22")
    assert out.read_bytes() == b"22"
