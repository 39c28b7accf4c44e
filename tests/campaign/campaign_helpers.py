"""Helpers of the campaign tests: logged results, results for a batch, a workbench without
a model (for the tests that only read and write its tables) and one trained tiny workbench
shared by the session."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

TINY = ["--init_from", "none", "--hidden_size", "32", "--n_layer", "2", "--n_head", "2",
        "--steps", "3", "--batch_size", "16", "--workers", "1",
        "--progress", "false"]

_TRAINED: dict[str, Path] = {}


def qed(smiles: str) -> float:
    from rdkit.Chem import QED

    from dt.chem.molecules import to_mol

    return round(QED.qed(to_mol(smiles)), 4)


def write_logs(path: Path, n: int = 40) -> Path:
    """n molecules of the embedded corpus with a 'measured' column (their QED)."""
    from dt.data.corpus import DEFAULT_CORPUS, sample_smiles

    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["SMILES", "score"])
        for s in sample_smiles(DEFAULT_CORPUS, n, 0):
            w.writerow([s, qed(s)])
    return path


def results(batch: Path, out: Path) -> Path:
    """A results file for a batch: every candidate measured, plus one never suggested."""
    with open(batch) as f:
        rows = list(csv.DictReader(f))
    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["smiles", "score"])
        for r in rows:
            w.writerow([r["smiles"], qed(r["smiles"])])
        w.writerow(["CCOC(=O)c1ccccc1", 0.5])
    return out


def bare_workbench(directory: Path, objective: str = "column=score"):
    """A workbench with the state and objective files ``create`` writes but no model: for
    the commands that only read and write the tables (observe, retract, status)."""
    from dt.campaign.update_settings import UpdateSettings
    from dt.campaign.state import FORMAT, OBJECTIVE_FILE, STATE_FILE, VERSION
    from dt.campaign.workbench import Workbench
    from dt.mdp.objectives import ObjectiveSet

    directory.mkdir(parents=True)
    objectives = ObjectiveSet.parse(objective).to_json()
    (directory / OBJECTIVE_FILE).write_text(json.dumps(objectives))
    (directory / STATE_FILE).write_text(json.dumps({
        "format": FORMAT, "version": VERSION, "objective": objectives, "seed": 0,
        "proxy": False, "settings": dataclasses.asdict(UpdateSettings()), "history": []}))
    return Workbench(directory)


def trained_workbench(tmp_path_factory) -> Path:
    """A workbench made from 40 logged molecules with a tiny from-scratch model, made once a
    session (copy it before changing it)."""
    if "W" not in _TRAINED:
        from tests.conftest import load_script

        root = tmp_path_factory.mktemp("wb")
        logs = write_logs(root / "logs.csv")
        code = load_script("workbench.py").main(
            ["init", "--dir", str(root / "W"), "--logs", str(logs), "--objective",
             "column=score", *TINY])
        assert code == 0
        _TRAINED["W"] = root / "W"
    return _TRAINED["W"]
