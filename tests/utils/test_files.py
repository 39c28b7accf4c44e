"""Atomic writes: the old file survives a failed write, no temporary file is left behind."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from dt.utils.files import write_atomic, write_text_atomic


def test_write_text_atomic_replaces_with_usual_permissions(tmp_path):
    path = tmp_path / "sub" / "out.json"
    write_text_atomic(path, "old")
    write_text_atomic(path, "new")
    assert path.read_text() == "new"
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    assert [p.name for p in path.parent.iterdir()] == ["out.json"]


def test_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "out.csv"
    write_text_atomic(path, "complete")

    def broken(tmp):
        with open(tmp, "w") as f:
            f.write("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_atomic(path, broken)
    assert path.read_text() == "complete"
    assert [p.name for p in tmp_path.iterdir()] == ["out.csv"]


def test_write_dir_atomic_replaces_a_directory_whole_or_not_at_all(tmp_path):
    from dt.utils.files import write_dir_atomic

    target = tmp_path / "model"

    def fill(version: str):
        def write(d: Path) -> None:
            (d / "a.txt").write_text(version)
            (d / "sub").mkdir()
            (d / "sub" / "b.txt").write_text(version)
        return write

    write_dir_atomic(target, fill("one"))
    assert (target / "sub" / "b.txt").read_text() == "one"
    write_dir_atomic(target, fill("two"))
    assert (target / "a.txt").read_text() == "two" and (target / "sub" / "b.txt").read_text() == "two"

    def broken(d: Path) -> None:
        (d / "a.txt").write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_dir_atomic(target, broken)
    assert (target / "a.txt").read_text() == "two"  # the old directory is untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]  # no temporary left
