"""Observations (dt/campaign/observations.py): reading a results file, the values training
cannot use, recognising the same results saved again, and retract."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.campaign.campaign_helpers import bare_workbench


def _write(path: Path, text: str, newline: str = "\n", bom: bool = False) -> Path:
    data = text.replace("\n", newline).encode()
    path.write_bytes(b"\xef\xbb\xbf" + data if bom else data)
    return path


def test_observe_counts_what_it_skips_and_flags(tmp_path):
    wb = bare_workbench(tmp_path / "W")
    f = _write(tmp_path / "r.csv", "SMILES,score\nCCO,0.4\nnot_a_smiles,0.3\nCCN,\nCCC,n/a\n"
                                   "CCCl,high\n")
    rep = wb.observe(f)
    assert (rep.rows, rep.accepted, rep.unsuggested) == (5, 1, 1)
    assert rep.skipped == {"invalid SMILES": 1, "no value": 2, "score not a number": 1}
    assert wb.observe(f).already_observed  # the same file again adds nothing
    assert len(wb.observations()) == 1
    again = wb.observe(_write(tmp_path / "r2.csv", "smiles,score\nOCC,0.5\n"))
    assert again.repeats == 1  # the same compound, a new value: kept and flagged


def test_the_same_results_saved_again_add_nothing(tmp_path):
    """CRLF line endings, another column order or row order, another SMILES of the same
    compound: the same parsed rows are the same results."""
    wb = bare_workbench(tmp_path / "W", "column=score,column=act")
    first = wb.observe(_write(tmp_path / "a.csv", "smiles,score,act\nCCO,0.4,1\nc1ccccc1,0.3,2\n"
                                                  "CCCN,0.2,\n"))
    assert first.accepted == 3
    for i, (text, newline) in enumerate([
            ("smiles,score,act\nCCO,0.4,1\nc1ccccc1,0.3,2\nCCCN,0.2,\n", "\r\n"),
            ("act,smiles,score\n2,C1=CC=CC=C1,0.30\n,NCCC,0.2\n1,OCC,0.4\n", "\n")]):
        rep = wb.observe(_write(tmp_path / f"b{i}.csv", text, newline))
        assert rep.already_observed and rep.round == 0 and rep.accepted == 0
    assert len(wb.observations()) == 3
    assert not wb.observations()["repeat"].any()
    changed = wb.observe(_write(tmp_path / "c.csv", "smiles,score,act\nCCO,0.41,1\n"))
    assert changed.accepted == 1 and changed.repeats == 1


def test_a_file_recorded_by_its_bytes_is_still_recognised(tmp_path):
    """Workbenches before content digests recorded a file by the hash of its bytes."""
    wb = bare_workbench(tmp_path / "W")
    f = _write(tmp_path / "r.csv", "smiles,score\nCCO,0.4\n")
    wb.observe(f)
    obs = wb.observations()
    obs["batch"] = hashlib.sha256(f.read_bytes()).hexdigest()[:16]
    wb.write_table("observations.parquet", obs)
    assert wb.observe(f).already_observed and len(wb.observations()) == 1


@pytest.mark.parametrize("header", ["SMILES,score", "score,SMILES"])
def test_a_byte_order_mark_does_not_hide_the_header(tmp_path, header):
    """Spreadsheets save UTF-8 CSV with a byte-order mark before the first column name."""
    wb = bare_workbench(tmp_path / "W")
    rows = "CCO,0.4\nCCCC,0.3\n" if header.startswith("S") else "0.4,CCO\n0.3,CCCC\n"
    rep = wb.observe(_write(tmp_path / "r.csv", f"{header}\n{rows}", "\r\n", bom=True))
    assert rep.accepted == 2 and rep.ignored_columns == []
    assert sorted(wb.observations()["canonical"]) == ["CCCC", "CCO"]


@pytest.mark.parametrize("cell, message", [
    ("-1e308", "score = -1e+308 is beyond what the model can represent"),
    ("1e300", "score = 1e+300 is beyond what the model can represent"),
    ("1e999", "score = '1e999' is not a finite number"),
    ("-inf", "score = '-inf' is not a finite number"),
    ("1e20", "score = 1e+20 is absurdly far from the other values of score (median 0.4"),
])
def test_a_value_training_cannot_use_is_refused_with_its_row(tmp_path, cell, message):
    """One such value used to end every later update with "training loss became nan". The
    row is the spreadsheet's: the header is row 1, and a blank line still counts."""
    from dt.campaign.workbench import WorkbenchError

    wb = bare_workbench(tmp_path / "W")
    text = f"smiles,score\nCCO,0.4\n\nCCCC,0.3\nCCN,{cell}\nCCCl,0.5\n"
    with pytest.raises(WorkbenchError) as err:
        wb.observe(_write(tmp_path / "r.csv", text))
    assert str(err.value).startswith("r.csv row 5: ") and message in str(err.value)
    assert "fix or remove the row" in str(err.value) and "\n" not in str(err.value)
    assert len(wb.observations()) == 0 and not (wb.dir / "observations.parquet").exists()


def test_far_but_plausible_values_are_kept(tmp_path):
    wb = bare_workbench(tmp_path / "W")
    wb.observe(_write(tmp_path / "a.csv", "smiles,score\nCCO,7.1\nCCCC,7.3\nCCN,7.2\n"))
    rep = wb.observe(_write(tmp_path / "b.csv", "smiles,score\nCCCl,0\nCCBr,-12.5\nCCF,4000\n"))
    assert rep.accepted == 3


def test_the_spread_has_a_floor_for_a_column_of_equal_values():
    from dt.campaign.observations import check_values
    from dt.campaign.state import WorkbenchError

    zeros = np.r_[np.zeros(20), 5.0]  # inactive compounds and one hit: no spread at all
    check_values(zeros, zeros, [f"row {i}" for i in range(21)], "act", "fix it")
    far = np.r_[np.zeros(20), 5e6, 6e6]
    with pytest.raises(WorkbenchError, match=r"^row 20: act = 5e\+06 is absurdly far .* "
                                             r"\(1 more like it\): fix it$"):
        check_values(far, far, [f"row {i}" for i in range(22)], "act", "fix it")


def test_logs_with_an_absurd_value_stop_init_before_any_training(tmp_path):
    from dt.campaign.workbench import Workbench, WorkbenchError

    logs = _write(tmp_path / "logs.csv", "SMILES,pIC50\nCCO,6.1\nCCCC,-1e300\n")
    with pytest.raises(WorkbenchError, match=r"logs.csv row 3: pIC50 = -1e\+300 is beyond"):
        Workbench.create(tmp_path / "W", logs=str(logs), objective="column=pIC50")
    assert not (tmp_path / "W" / "workbench.json").exists()


def test_row_labels_follow_the_file_as_a_spreadsheet_numbers_it(tmp_path):
    from dt.campaign.observations import row_labels

    f = _write(tmp_path / "r.csv", "\nsmiles,score\n\nCCO,1\n\"C\nC\",2\nCCN,3\n")
    assert row_labels(f, 3) == ["row 4", "row 5", "row 6"]  # a quoted cell spans two lines
    assert row_labels(f, 4) == ["data row 1", "data row 2", "data row 3", "data row 4"]
    assert row_labels(tmp_path / "r.sdf", 2) == ["record 1", "record 2"]


def test_content_digest_ignores_order_but_not_values():
    from dt.campaign.observations import content_digest

    a = [{"canonical": "CCO", "s": 0.4}, {"canonical": "CCCC", "s": 0.3}]
    assert content_digest(a, ["s"]) == content_digest(a[::-1], ["s"])
    assert content_digest(a, ["s"]) != content_digest([{**a[0], "s": 0.41}, a[1]], ["s"])
    assert content_digest(a, ["s"]) != content_digest([{"canonical": "CCO", "t": 0.4},
                                                       {"canonical": "CCCC", "t": 0.3}], ["t"])


def test_retract_takes_back_compounds_and_keeps_them(tmp_path):
    from dt.campaign.workbench import WorkbenchError

    wb = bare_workbench(tmp_path / "W")
    wb.observe(_write(tmp_path / "a.csv", "smiles,score\nCCO,0.4\nCCCC,0.3\nCCN,0.2\n"))
    # round 1 begins with its suggestions
    pd.DataFrame({"round": [1], "canonical": ["CCCl"]}).to_parquet(wb.dir / "suggestions.parquet")
    wb.observe(_write(tmp_path / "b.csv", "smiles,score\nOCC,0.45\nCCCl,0.5\n"))
    rep = wb.retract(["OCC"], round=1)  # only round 1's observation of ethanol
    assert (rep.observations, rep.molecules, rep.rounds) == (1, 1, [1])
    obs = wb.observations()
    assert sorted(zip(obs["canonical"], obs["round"])) == [("CCCC", 0), ("CCCl", 1), ("CCN", 0),
                                                           ("CCO", 0)]
    kept = pd.read_parquet(wb.dir / "retracted.parquet")
    assert list(kept["canonical"]) == ["CCO"] and kept["score"].tolist() == [0.45]
    assert "retracted_at" in kept
    for bad, message in [(["C1CC"], "invalid SMILES 'C1CC'"), (["CCCCCC"], "no observation of "
                                                                          "CCCCCC"),
                         (["CCO", "CCCCCC"], "no observation of CCCCCC")]:
        with pytest.raises(WorkbenchError, match=message):
            wb.retract(bad)
    assert len(wb.observations()) == 4  # an error retracts nothing
    with pytest.raises(WorkbenchError, match="retract needs SMILES"):
        wb.retract(["CCO"], file=str(tmp_path / "a.csv"))


def test_retract_a_results_file_then_observe_it_again(tmp_path):
    from dt.campaign.workbench import WorkbenchError

    wb = bare_workbench(tmp_path / "W")
    a = _write(tmp_path / "a.csv", "smiles,score\nCCO,0.4\nCCCC,0.3\n")
    wb.observe(a)
    wb.observe(_write(tmp_path / "b.csv", "smiles,score\nCCN,0.2\n"))
    crlf = _write(tmp_path / "a-crlf.csv", "smiles,score\nCCCC,0.3\nCCO,0.4\n", "\r\n")
    assert wb.retract(file=str(crlf)).observations == 2  # the same results, other bytes
    assert list(wb.observations()["canonical"]) == ["CCN"]
    with pytest.raises(WorkbenchError, match="no observation came from .* as it is now"):
        wb.retract(file=str(a))
    rep = wb.observe(a)  # taken back: the file is new again
    assert not rep.already_observed and rep.accepted == 2


def test_a_retract_killed_between_its_two_writes_is_rerun_without_duplicates(tmp_path,
                                                                            monkeypatch):
    from dt.campaign import state

    wb = bare_workbench(tmp_path / "W")
    wb.observe(_write(tmp_path / "a.csv", "smiles,score\nCCO,0.4\nCCCC,0.3\n"))
    real = state.WorkbenchDir.write_table

    def killed(self, name, df):
        real(self, name, df)
        if name == "retracted.parquet":
            raise KeyboardInterrupt  # as a kill after the first write

    monkeypatch.setattr(state.WorkbenchDir, "write_table", killed)
    with pytest.raises(KeyboardInterrupt):
        wb.retract(["CCO"])
    monkeypatch.setattr(state.WorkbenchDir, "write_table", real)
    assert len(wb.observations()) == 2  # nothing lost: still observed, and kept
    wb.retract(["CCO"])
    assert list(wb.observations()["canonical"]) == ["CCCC"]
    assert len(pd.read_parquet(wb.dir / "retracted.parquet")) == 1
