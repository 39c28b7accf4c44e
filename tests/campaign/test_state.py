"""The workbench directory (dt/campaign/state.py): the state file, the lock, and the recovery
of what a killed command left."""

from __future__ import annotations

import json
import os
import time

import pytest

from tests.campaign.campaign_helpers import bare_workbench


def test_a_model_caught_between_the_swap_renames_is_restored(tmp_path):
    wb = bare_workbench(tmp_path / "W")
    (wb.dir / ".model.old-999999").mkdir()
    (wb.dir / ".model.old-999999" / "model.safetensors").write_bytes(b"weights")
    with wb.lock("test"):
        pass
    assert (wb.dir / "model" / "model.safetensors").read_bytes() == b"weights"
    assert not list(wb.dir.glob(".model.old-*"))


def test_the_lock_removes_only_the_workbenchs_own_leftovers(tmp_path, capsys):
    wb = bare_workbench(tmp_path / "W")
    (wb.dir / ".update-123-abc").mkdir()  # a killed update's work directory
    (wb.dir / ".observations.parquet.xyz").write_bytes(b"half")  # a killed atomic write
    (wb.dir / ".progress.png.fresh").write_bytes(b"status is writing it")
    old_png = wb.dir / ".progress.png.old"
    old_png.write_bytes(b"a status killed long ago")
    os.utime(old_png, (time.time() - 3600, time.time() - 3600))
    (wb.dir / ".git").mkdir()  # the user's
    with wb.lock("test"):
        pass
    names = {p.name for p in wb.dir.iterdir()}
    assert {".progress.png.fresh", ".git"} <= names
    assert not names & {".update-123-abc", ".observations.parquet.xyz", ".progress.png.old"}
    assert capsys.readouterr().err.count("left by an interrupted workbench command") == 3


def test_a_held_lock_is_a_one_line_busy_error_naming_its_holder(tmp_path):
    from dt.campaign.state import WorkbenchBusy

    wb = bare_workbench(tmp_path / "W")
    with wb.lock("update"):
        with pytest.raises(WorkbenchBusy, match=r"in use by another workbench command "
                                                r"\(pid \d+: update\)"):
            with wb.lock("observe"):
                pass
    with wb.lock("observe"):  # released
        assert f"pid {os.getpid()}: observe" in (wb.dir / ".lock").read_text()


def test_a_directory_that_is_no_workbench_is_one_line(tmp_path):
    from dt.campaign.state import WorkbenchDir, WorkbenchError

    with pytest.raises(WorkbenchError, match="is not a workbench .*run workbench.py init"):
        WorkbenchDir(tmp_path).state()
    (tmp_path / "workbench.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(WorkbenchError, match="is not a molDT workbench's state file"):
        WorkbenchDir(tmp_path).state()


def test_tables_are_empty_before_their_first_row_and_rounds_start_at_zero(tmp_path):
    wb = bare_workbench(tmp_path / "W")
    assert list(wb.observations().columns) == ["smiles", "canonical", "score", "round"]
    assert len(wb.suggestions()) == 0 and wb.last_round() == 0 and wb.model_stamp() is None
    state = wb.state()
    wb.record(state, {"command": "test"})
    assert wb.state()["history"][-1]["command"] == "test"
