"""The suggest/observe workbench (dt/campaign/workbench.py, workbench.py): a round end to end, kill -9
during update, the lock, and one-line errors for bad results files."""

from __future__ import annotations

import csv
import fcntl
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import ROOT, load_script

TINY = ["--init_from", "none", "--hidden_size", "32", "--n_layer", "2", "--n_head", "2",
        "--steps", "3", "--batch_size", "16", "--augment", "1", "--workers", "1",
        "--progress", "false"]


def _qed(smiles: str) -> float:
    from rdkit.Chem import QED

    from dt.chem.molecules import to_mol

    return round(QED.qed(to_mol(smiles)), 4)


def _write_logs(path: Path, n: int = 40) -> Path:
    """n molecules of the embedded corpus with a 'measured' column (their QED)."""
    from dt.data.corpus import DEFAULT_CORPUS, sample_smiles

    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["SMILES", "score"])
        for s in sample_smiles(DEFAULT_CORPUS, n, 0):
            w.writerow([s, _qed(s)])
    return path


def _results(batch: Path, out: Path) -> Path:
    """A results file for a batch: every candidate measured, plus one never suggested."""
    with open(batch) as f:
        rows = list(csv.DictReader(f))
    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["smiles", "score"])
        for r in rows:
            w.writerow([r["smiles"], _qed(r["smiles"])])
        w.writerow(["CCOC(=O)c1ccccc1", 0.5])
    return out


@pytest.fixture(scope="module")
def base_wb(tmp_path_factory) -> Path:
    """A workbench made from 40 logged molecules with a tiny from-scratch model."""
    wb = load_script("workbench.py")
    root = tmp_path_factory.mktemp("wb")
    logs = _write_logs(root / "logs.csv")
    assert wb.main(["init", "--dir", str(root / "W"), "--logs", str(logs), "--objective",
                    "column=score", *TINY]) == 0
    return root / "W"


@pytest.fixture
def wb_dir(base_wb, tmp_path) -> Path:
    shutil.copytree(base_wb, tmp_path / "W")
    return tmp_path / "W"


def test_round_end_to_end_in_a_subprocess(tmp_path):
    """init -> suggest -> observe -> update -> status through workbench.py's main, in a
    fresh interpreter (one, to keep the test short: each command is the real CLI path)."""
    logs = _write_logs(tmp_path / "logs.csv", 30)
    w = tmp_path / "W"
    driver = f"""
import sys
sys.path[:0] = [{str(ROOT)!r}, {str(ROOT / 'tests')!r}]
from conftest import load_script
from test_workbench import _results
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
        argv = ["observe", "--dir", W, str(_results(tmp / "batch.csv", tmp / "results.csv"))]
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


def test_suggest_is_new_diverse_and_reproducible(wb_dir, tmp_path):
    from dt.campaign.workbench import Workbench

    other = tmp_path / "W2"
    shutil.copytree(wb_dir, other)
    a = Workbench(wb_dir).suggest(6, oversample=2, out=str(tmp_path / "a.csv"), progress=False)
    b = Workbench(other).suggest(6, oversample=2, progress=False)
    assert [r["smiles"] for r in a] == [r["smiles"] for r in b]  # same seed, same state
    seen = set(Workbench(wb_dir).observations()["canonical"])
    assert len({r["smiles"] for r in a}) == len(a) and not seen & {r["smiles"] for r in a}
    # the same request again before any observation: the same round, the same batch
    again = Workbench(wb_dir).suggest(6, oversample=2, progress=False)
    assert [r["smiles"] for r in again] == [r["smiles"] for r in a] and again[0]["round"] == 1
    # once the batch is observed, the same request is a new round, with new molecules
    Workbench(wb_dir).observe(_results(tmp_path / "a.csv", tmp_path / "ra.csv"))
    c = Workbench(wb_dir).suggest(6, oversample=2, progress=False)
    assert c[0]["round"] == 2 and not {r["smiles"] for r in c} & {r["smiles"] for r in a}


def test_kill_9_during_update_leaves_the_workbench_usable(wb_dir):
    from dt.generate.policy import Policy
    from dt.campaign.workbench import Workbench

    proc = subprocess.Popen([sys.executable, str(ROOT / "workbench.py"), "update", "--dir",
                             str(wb_dir), "--steps", "100000", "--minutes", "5", "--progress",
                             "false"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        # wait until the dataset is built and training has started in W's temporary dir
        while time.monotonic() < deadline and proc.poll() is None:
            if any((p / "data" / "build.json").is_file() for p in wb_dir.glob(".update-*")):
                break
            time.sleep(0.2)
        time.sleep(1.0)
        assert proc.poll() is None, "update ended before it could be killed"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert list(wb_dir.glob(".update-*"))  # the killed update left its temporary directory
    wb = Workbench(wb_dir)
    assert wb.status(png=False)["model"]["version"] == 0  # the old model, still complete
    Policy.load(wb.model_dir)
    stamp = wb.update(steps=2, progress=False)  # a rerun cleans up and succeeds
    assert stamp["version"] == 1 and not list(wb_dir.glob(".update-*"))
    Policy.load(wb.model_dir)


def test_a_model_caught_between_the_swap_renames_is_restored(wb_dir):
    from dt.campaign.workbench import Workbench

    wb = Workbench(wb_dir)
    (wb_dir / "model").rename(wb_dir / ".model.old-999999")
    with wb.lock("test"):
        pass
    assert (wb_dir / "model" / "model.safetensors").is_file()
    assert not list(wb_dir.glob(".model.old-*"))


def test_a_second_command_gets_a_clear_error(wb_dir, tmp_path, capsys):
    wb = load_script("workbench.py")
    results = tmp_path / "r.csv"
    results.write_text("smiles,score\nCCO,0.4\n")
    fd = os.open(wb_dir / ".lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.pwrite(fd, b"pid 4242: update\n", 0)
        capsys.readouterr()
        assert wb.main(["observe", "--dir", str(wb_dir), str(results)]) == 2
        err = capsys.readouterr().err
        assert err == (f"error: {wb_dir} is in use by another workbench command "
                       "(pid 4242: update)\n")
    finally:
        os.close(fd)
    assert wb.main(["observe", "--dir", str(wb_dir), str(results)]) == 0  # free again


@pytest.mark.parametrize("text, message", [
    ("smiles,other\nCCO,1\n", "no column 'score', a measured objective of this workbench "
                              "(columns: smiles, other)"),
    ("smiles,score\nCCO,active\nCCN,>10\n", "column 'score' holds no number (e.g. 'active')"),
    ("name,score\nethanol,0.4\n", "no 'smiles' column (columns: name, score)"),
])
def test_bad_results_files_give_one_line_errors(wb_dir, tmp_path, capsys, text, message):
    wb = load_script("workbench.py")
    bad = tmp_path / "bad.csv"
    bad.write_text(text)
    capsys.readouterr()
    assert wb.main(["observe", "--dir", str(wb_dir), str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err
    assert len(load_script("workbench.py").Workbench(wb_dir).observations()) == 40  # unchanged


def test_observe_counts_what_it_skips_and_flags(wb_dir, tmp_path):
    from dt.campaign.workbench import Workbench

    f = tmp_path / "r.csv"
    f.write_text("SMILES,score\nCCO,0.4\nnot_a_smiles,0.3\nCCN,\nCCC,n/a\nCCCl,high\n")
    rep = Workbench(wb_dir).observe(f)
    assert (rep.rows, rep.accepted, rep.unsuggested) == (5, 1, 1)
    assert rep.skipped == {"invalid SMILES": 1, "no value": 2, "score not a number": 1}
    assert Workbench(wb_dir).observe(f).already_observed  # the same file again adds nothing
    assert len(Workbench(wb_dir).observations()) == 41


@pytest.mark.slow
def test_a_workbench_with_a_proxy_refits_it_and_suggests_with_predictions(tmp_path):
    """init --proxy true: the model carries a proxy fitted on the logs, its suggestions the
    predicted value, spread and domain flag, and an update refits it on the observations."""
    import json

    import numpy as np

    wb = load_script("workbench.py")
    logs = _write_logs(tmp_path / "logs.csv", 60)
    w = tmp_path / "W"
    assert wb.main(["init", "--dir", str(w), "--logs", str(logs), "--objective",
                    "column=score", "--proxy", "true", "--val_fraction", "0.2", *TINY]) == 0
    meta = json.loads((w / "model" / "proxy" / "proxy.json").read_text())
    assert meta["objectives"] == ["score"]
    from dt.campaign.workbench import Workbench

    rows = Workbench(w).suggest(4, oversample=2, out=str(tmp_path / "b.csv"), progress=False)
    assert rows and all(np.isfinite(r["score_predicted"]) and "proxy_in_domain" in r
                        for r in rows)
    Workbench(w).observe(_results(tmp_path / "b.csv", tmp_path / "rb.csv"))
    Workbench(w).update(progress=False)
    refit = json.loads((w / "model" / "proxy" / "proxy.json").read_text())
    assert (refit["domain"]["training_molecules"] > meta["domain"]["training_molecules"])


def test_prior_misfits_checks_every_ordering_the_build_writes(tmp_path):
    """A molecule that fits a prior in its canonical ordering but not in a random one is left
    out only when the build writes random orderings (--augment > 1): before, such a build
    trained from scratch."""
    import json

    from dt.mdp.tokens import token_roles
    from dt.data.builder import encode_molecule
    from dt.campaign.workbench import _prior_misfits

    smi = "CC(=O)Nc1ccc(O)cc1"
    _, (canonical,) = encode_molecule(smi, 1, 0, 60)
    roles: dict[str, list[str]] = {"atom": [], "branch": [], "ring": [], "index": []}
    for token, role in token_roles(canonical):
        if token not in roles[role]:
            roles[role].append(token)
    tokens = ["[STOP]", *sorted({t for ts in roles.values() for t in ts})]
    (tmp_path / "config.json").write_text(json.dumps(
        {"metadata": {"grammar": {"tokens": tokens, "roles": roles, "max_length": 60}}}))
    assert _prior_misfits([smi], str(tmp_path), augment=1) == ([], set())
    out, lacking = _prior_misfits([smi], str(tmp_path), augment=4, seed=0)
    assert out == [smi] and lacking  # tokens in roles the canonical ordering never has
    assert _prior_misfits([smi], "none", augment=4) == ([], set())


@pytest.mark.slow
def test_an_update_with_too_few_molecules_for_a_proxy_trains_without_one(tmp_path, capsys):
    """init --proxy true on 12 logged molecules: too few to fit a proxy, so the first model
    is trained without one (and says so) instead of failing."""
    import json

    wb = load_script("workbench.py")
    logs = _write_logs(tmp_path / "logs.csv", 12)
    w = tmp_path / "W"
    assert wb.main(["init", "--dir", str(w), "--logs", str(logs), "--objective",
                    "column=score", "--proxy", "true", "--val_fraction", "0.2", *TINY]) == 0
    assert "fitted no proxy (--proxy needs at least" in capsys.readouterr().err
    assert not (w / "model" / "proxy").exists()
    from dt.campaign.workbench import MODEL_STAMP
    assert json.loads((w / "model" / MODEL_STAMP).read_text())["proxy"] is False
