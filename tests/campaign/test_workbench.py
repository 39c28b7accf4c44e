"""The suggest/observe workbench through its facade (dt/campaign/workbench.py) and its command
line (workbench.py): a round end to end, the lock, retract, and one-line errors for bad input.
The commands' own rules are tested beside their modules (test_observations, test_suggest,
test_update, test_status, test_state)."""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.campaign.campaign_helpers import TINY, bare_workbench, write_logs
from tests.conftest import ROOT, load_script


def test_round_end_to_end_in_a_subprocess(tmp_path):
    """init -> suggest -> observe -> update -> status through workbench.py's main, in a
    fresh interpreter (one, to keep the test short: each command is the real CLI path)."""
    logs = write_logs(tmp_path / "logs.csv", 30)
    w = tmp_path / "W"
    driver = f"""
import sys
sys.path[:0] = [{str(ROOT)!r}, {str(ROOT / 'tests')!r}, {str(ROOT / 'tests' / 'campaign')!r}]
from tests.conftest import load_script
from tests.campaign.campaign_helpers import results
from pathlib import Path
wb = load_script("workbench.py")
W, tmp = {str(w)!r}, Path({str(tmp_path)!r})
steps = [["init", "--dir", W, "--logs", {str(logs)!r}, "--objective", "column=score", *{TINY!r}],
         ["suggest", "--dir", W, "--n", "5", "--oversample", "2", "--out", str(tmp / "batch.csv"),
          "--progress", "false"],
         None,
         ["update", "--dir", W, "--steps", "2", "--progress", "false"],
         ["status", "--dir", W]]
for argv in steps:
    if argv is None:
        argv = ["observe", "--dir", W, str(results(tmp / "batch.csv", tmp / "results.csv"))]
    code = wb.main(argv)
    print("EXIT", argv[0], code, flush=True)
    if code:
        sys.exit(code)
"""
    proc = subprocess.run([sys.executable, "-c", driver], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for cmd in ("init", "suggest", "observe", "update", "status"):
        assert f"EXIT {cmd} 0" in proc.stdout
    assert "round 1: 6 of 6 rows accepted (5 suggested, 1 never suggested" in proc.stdout
    assert "| 1 | 5 | 6 |" in proc.stdout  # round 1: 5 suggested, 6 observed
    assert (w / "progress.png").stat().st_size > 0
    from dt.campaign.workbench import Workbench

    wbk = Workbench(w)
    obs = wbk.observations()
    assert len(obs) == 36 and obs["round"].max() == 1
    assert obs.loc[obs["canonical"] == "CCOC(=O)c1ccccc1", "suggested"].tolist() == [False]
    assert wbk.model_stamp()["version"] == 1 and wbk.model_stamp()["observations"] == 36
    assert [h["command"] for h in wbk.state()["history"]] == ["init", "suggest", "observe",
                                                              "update"]


def test_the_facade_keeps_torch_out_of_reading_a_workbench():
    """Importing dt.campaign.workbench (status, observe) loads neither torch nor the
    trainer; UpdateSettings, made of the trainer's settings, comes when asked for."""
    code = ("import sys; import dt.campaign.workbench as w; "
            "assert 'torch' not in sys.modules, 'torch'; "
            "from dt.campaign.workbench import UpdateSettings; "
            "from dt.train.trainer import ModelArguments; "
            "assert UpdateSettings().hidden_size == ModelArguments().hidden_size")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_a_second_command_gets_a_clear_error(tmp_path, capsys):
    wb = load_script("workbench.py")
    w = bare_workbench(tmp_path / "W").dir
    results = tmp_path / "r.csv"
    results.write_text("smiles,score\nCCO,0.4\n")
    fd = os.open(w / ".lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.pwrite(fd, b"pid 4242: update\n", 0)
        capsys.readouterr()
        assert wb.main(["observe", "--dir", str(w), str(results)]) == 2
        err = capsys.readouterr().err
        assert err == f"error: {w} is in use by another workbench command (pid 4242: update)\n"
    finally:
        os.close(fd)
    assert wb.main(["observe", "--dir", str(w), str(results)]) == 0  # free again


@pytest.mark.parametrize("text, message", [
    ("smiles,other\nCCO,1\n", "no column 'score', a measured objective of this workbench "
                              "(columns: smiles, other)"),
    ("smiles,score\nCCO,active\nCCN,>10\n", "column 'score' holds no number (e.g. 'active')"),
    ("name,score\nethanol,0.4\n", "no 'smiles' column (columns: name, score)"),
    ("smiles,score\nCCO,0.4\nCCN,-1e308\n", "r.csv row 3: score = -1e+308 is beyond what the "
                                            "model can represent"),
    ("smiles,score\nCCO,0.4\nCCN,inf\n", "r.csv row 3: score = 'inf' is not a finite number"),
])
def test_bad_results_files_give_one_line_errors(tmp_path, capsys, text, message):
    wb = load_script("workbench.py")
    w = bare_workbench(tmp_path / "W")
    assert w.observe(_write(tmp_path / "ok.csv", "smiles,score\nCCCC,0.3\n")).accepted == 1
    bad = _write(tmp_path / "r.csv", text)
    capsys.readouterr()
    assert wb.main(["observe", "--dir", str(w.dir), str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err
    assert len(w.observations()) == 1  # unchanged


def test_retract_on_the_command_line(tmp_path, capsys):
    wb = load_script("workbench.py")
    w = bare_workbench(tmp_path / "W")
    w.observe(_write(tmp_path / "r.csv", "smiles,score\nCCO,0.4\nCCCC,0.3\n"))
    capsys.readouterr()
    assert wb.main(["retract", "--dir", str(w.dir), "OCC"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("retracted 1 observation(s) of 1 compound(s) (round 0; kept in ")
    assert list(w.observations()["canonical"]) == ["CCCC"]
    assert wb.main(["retract", "--dir", str(w.dir), "OCC"]) == 2  # nothing left to take back
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no observation of OCC" in err
    assert wb.main(["retract", "--dir", str(w.dir)]) == 2
    assert "retract needs SMILES to take back, or --file RESULTS" in capsys.readouterr().err
    assert [h["command"] for h in w.state()["history"]] == ["observe", "retract"]


@pytest.mark.parametrize("kwargs, message", [
    ({}, "init needs one of --model M, --dataset D or --logs CSV"),
    ({"logs": "x.csv"}, "--logs needs --objective"),
    ({"logs": "x.csv", "objective": "qed"}, "has no measured column"),
    ({"logs": "x.csv", "objective": "column=round"}, "clashes with a column of the "
                                                     "observation table"),
])
def test_create_refuses_what_cannot_be_a_workbench(tmp_path, kwargs, message):
    from dt.campaign.workbench import Workbench, WorkbenchError

    with pytest.raises(WorkbenchError, match=message):
        Workbench.create(tmp_path / "W", **kwargs)
    assert not (tmp_path / "W" / "workbench.json").exists()


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path
