"""bench/levers.py end to end at a tiny budget: every row is measured and tabled."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # a full bench run (trains and samples): ~30 s

ROOT = Path(__file__).resolve().parents[2]


def test_levers_smoke(tiny_dataset, tiny_prior, tmp_path):
    out = tmp_path / "levers.json"
    test_corpus = tmp_path / "test.smi"
    test_corpus.write_text("\n".join(["CCO", "c1ccccc1O", "CC(=O)Nc1ccccc1", "CCN(CC)CC",
                                      "OC(=O)c1ccccc1", "CCOC(=O)C", "c1ccncc1", "CC(C)O"]))
    env = {**os.environ, "HF_DATASETS_OFFLINE": "1", "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "levers.py"), "--dataset",
                        str(tiny_dataset), "--prior", str(tiny_prior), "--settings",
                        "scratch,prior_rd", "--steps", "2", "--targets", "2", "--per_target", "3",
                        "--fcd_reference", "8", "--test_corpus", str(test_corpus),
                        "--models_dir", str(tmp_path / "m"), "--json", str(out)],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = json.loads(out.read_text())["rows"]
    assert "data (training molecules)" in rows
    assert {"scratch / default", "prior_rd / w=0",
            "prior_rd / w=4", "prior_rd / filters pains,brenk"} <= set(rows)
    for name, row in rows.items():
        for key in ("sa_mean", "qed_mean", "pass_all", "ring8_fraction", "fcd"):
            assert key in row, (name, key)
    assert "| setting | train s |" in r.stdout
    # bench/levers_table.py: the same rows as one table, the data row first
    t = subprocess.run([sys.executable, str(ROOT / "bench" / "levers_table.py"), str(out),
                        "--variants", "default"], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert t.returncode == 0, t.stderr
    lines = t.stdout.strip().splitlines()
    assert lines[0].startswith("| task | dataset | steps | setting |")
    assert "data (training molecules)" in lines[2]
    assert sorted(line.split(" | ")[3] for line in lines[3:]) == ["prior_rd / default",
                                                                   "scratch / default"]
    bad = subprocess.run([sys.executable, str(ROOT / "bench" / "levers_table.py"),
                          str(tmp_path / "missing.json")], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert bad.returncode == 2 and bad.stderr.startswith("error: cannot read")
    assert bad.stderr.count("\n") == 1


def test_levers_on_a_trained_checkpoint(tiny_dataset, tiny_model, tmp_path):
    """--model evaluates a train.py checkpoint without training, and --recalibrate works on a
    copy: the original's config is untouched."""
    before = (Path(tiny_model) / "config.json").read_text()
    test_corpus = tmp_path / "test.smi"
    test_corpus.write_text("\n".join(["CCO", "c1ccccc1O", "CC(=O)Nc1ccccc1", "CCN(CC)CC"]))
    out = tmp_path / "levers.json"
    env = {**os.environ, "HF_DATASETS_OFFLINE": "1", "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    args = [sys.executable, str(ROOT / "bench" / "levers.py"), "--dataset", str(tiny_dataset),
            "--targets", "2", "--per_target", "3", "--fcd_reference", "4", "--calibrate", "16",
            "--test_corpus", str(test_corpus), "--models_dir", str(tmp_path / "m"),
            "--variants", "default,no target map", "--json", str(out)]
    r = subprocess.run(args + ["--model", str(tiny_model), "--recalibrate", "--target_map"],
                       capture_output=True,
                       text=True, cwd=ROOT, env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    name = Path(tiny_model).name
    rows = json.loads(out.read_text())["rows"]
    row = rows[f"model {name} / default"]
    assert row["eval_loss"] is not None and "sa_mean" in row
    assert (Path(tiny_model) / "config.json").read_text() == before
    copy = json.loads((tmp_path / "m" / f"qed-model-{name}" / "config.json").read_text())
    assert "target_map_mad" in copy["metadata"]["sampling"]  # recalibrated with a map fit
    bad = subprocess.run(args + ["--model", str(tmp_path)], capture_output=True, text=True,
                         cwd=ROOT, env=env, timeout=120)
    assert bad.returncode == 2 and "not a checkpoint written by train.py" in bad.stderr
    assert "Traceback" not in bad.stderr
