"""Atomic writes: whole files or nothing, ordinary permissions."""

from __future__ import annotations

import os
import stat

import pytest

from kittishape.formats.atomic import atomic_write_bytes, atomic_write_text


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "sub" / "a.txt"
    atomic_write_text(p, "one")
    atomic_write_text(p, "two")
    assert p.read_text() == "two"
    assert [q.name for q in p.parent.iterdir()] == ["a.txt"]
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask


def test_failed_write_keeps_the_old_file(tmp_path):
    p = tmp_path / "b.bin"
    atomic_write_bytes(p, b"old")


    with pytest.raises(TypeError):
        atomic_write_bytes(p, "not bytes")  # type: ignore[arg-type]
    assert p.read_bytes() == b"old"
    assert [q.name for q in tmp_path.iterdir()] == ["b.bin"]


def test_leftover_temp_names_are_skipped_and_folders_made(tmp_path, monkeypatch):
    import threading

    import kittishape.formats.atomic as atomic

    p = tmp_path / "new" / "deeper" / "c.bin"
    monkeypatch.setattr(atomic, "_calls", iter(range(5)))
    atomic_write_bytes(p, b"x")  # name 0, and the folders made on the way
    assert [q.name for q in p.parent.iterdir()] == ["c.bin"]
    # a killed run of a process with this pid and thread left the next two names behind
    head = f".c.bin.{os.getpid()}-{threading.get_ident()}-"
    for k in (1, 2):
        (p.parent / f"{head}{k}{atomic.TEMP_SUFFIX}").write_bytes(b"stale")
    atomic_write_bytes(p, b"y" * 100_000)  # takes name 3
    assert p.read_bytes() == b"y" * 100_000
    assert sorted(q.name for q in p.parent.iterdir()) == sorted(
        ["c.bin", f"{head}1.tmp", f"{head}2.tmp"])
    assert atomic.remove_stale_temps(tmp_path) == 2
