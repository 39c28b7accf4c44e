"""generate.py as a subprocess: the table, its scores, sweep, SDF/grid, and bad input."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rdkit import Chem

from dt.chem.molecules import canonical_smiles
from dt.chem.scores import describe

from tests.conftest import load_script

ROOT = Path(__file__).resolve().parents[2]
GENERATE = load_script("generate.py")


def _main(capsys, *args):
    code = GENERATE.main(list(args))
    return code, capsys.readouterr()


def _gen(*args):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(ROOT / "generate.py"), *args], capture_output=True,
                          text=True, cwd=ROOT, env=env, timeout=300)


@pytest.mark.slow
def test_table_scores_match_fresh_rdkit(tiny_model, tmp_path):
    out, sdf, grid = tmp_path / "hits.csv", tmp_path / "hits.sdf", tmp_path / "grid.png"
    r = _gen("--model", str(tiny_model), "--target", "0.8", "--num", "12", "--max_steps", "25",
             "--out", str(out), "--sdf", str(sdf), "--grid", str(grid), "--seed", "1")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "validity" in r.stdout and "stopped by themselves" in r.stdout
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == 12
    assert list(rows[0])[:3] == ["smiles", "target_qed", "qed"]
    assert {"logp", "sa", "mw", "tpsa", "hbd", "hba", "novel", "steps", "stopped"} <= set(rows[0])
    for row in rows:
        mol = Chem.MolFromSmiles(row["smiles"])
        assert mol is not None
        fresh = describe(mol)
        for k in ("qed", "logp", "sa", "mw", "tpsa", "hbd", "hba"):
            assert float(row[k]) == pytest.approx(fresh[k], abs=1e-3), k
        assert float(row["target_qed"]) == 0.8
    assert len([m for m in Chem.SDMolSupplier(str(sdf)) if m is not None]) == 12
    assert grid.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    again = tmp_path / "again.csv"
    assert _gen("--model", str(tiny_model), "--target", "0.8", "--num", "12", "--max_steps", "25",
                "--out", str(again), "--seed", "1").returncode == 0
    assert again.read_text() == out.read_text()  # seeded


@pytest.mark.slow
def test_without_target_explains_the_range(tiny_model, capsys):
    code, cap = _main(capsys, "--model", str(tiny_model))
    assert code == 0 and "training return range" in cap.out and "qed:" in cap.out


@pytest.mark.slow
def test_sweep_writes_table_and_plot(tiny_model, tmp_path):
    out = tmp_path / "sweep.csv"
    r = _gen("--model", str(tiny_model), "--sweep", "0.5:0.9:3", "--num", "4", "--max_steps", "20",
             "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    rows = list(csv.DictReader(open(out)))
    assert [float(x["target"]) for x in rows] == [0.5, 0.7, 0.9]
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
    assert "Spearman" in r.stdout


def test_rerank_draws_k_candidates_a_compound_and_says_so(tiny_model, tmp_path, capsys):
    out = tmp_path / "screened.csv"
    code, cap = _main(capsys, "--model", str(tiny_model), "--target", "0.7", "--num", "5",
                      "--rerank", "3", "--screen_draws", "1", "--max_steps", "20", "--workers",
                      "0", "--out", str(out))
    assert code == 0, cap.err
    assert "5 compounds (15 drawn)" in cap.out
    assert re.search(r"best of 3 candidates drawn at T [\d.]+, preferring", cap.out)
    assert "validation R² qed" in cap.out
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == 5 and all(row["surrogate_qed"] != "" for row in rows)
    assert all(float(row["surrogate_qed_sd"]) >= 0 for row in rows)  # its uncertainty
    # drawing again where the kept candidate is predicted far: 3 at a time, 9 at most
    code, cap = _main(capsys, "--model", str(tiny_model), "--target", "0.7", "--num", "5",
                      "--rerank", "3", "--screen_draws", "3", "--max_steps", "20",
                      "--workers", "0")
    drawn = int(re.search(r"5 compounds \((\d+) drawn\)", cap.out).group(1))
    assert code == 0 and 15 <= drawn <= 45 and drawn % 3 == 0
    mean = float(re.search(r"predicted farther than 0.3 sd from the target \(([\d.]+) a kept "
                           r"compound on average\)", cap.out).group(1))
    assert re.search(r"best of 3 candidates drawn at T [\d.]+, up to 9 where", cap.out)
    assert mean == pytest.approx(drawn / 5)
    # the default: k 8 for a model with a surrogate, up to 4 draws
    code, cap = _main(capsys, "--model", str(tiny_model), "--target", "0.7", "--num", "2",
                      "--max_steps", "20", "--workers", "0")
    assert code == 0 and re.search(r"best of 8 candidates drawn at T [\d.]+, up to 32 where",
                                   cap.out)
    assert ("preferring compounds within the corpus's alerts and ring sizes, then new "
            "molecules, then by predicted distance to the target") in cap.out
    code, cap = _main(capsys, "--model", str(tiny_model), "--target", "0.7", "--num", "2",
                      "--max_steps", "20", "--workers", "0", "--screen_prefers", "none",
                      "--screen_uncertainty", "0.5")
    assert code == 0 and ("by expected distance to the target (the prediction and 0.5 x its "
                          "uncertainty)") in cap.out
    assert "preferring" not in cap.out and "predates" not in cap.out
    # a model whose surrogate an older molDT wrote (format 1) is one line naming train.py
    from dt.surrogates.kernel import CONFIG
    from dt.surrogates.surrogate import SURROGATE_DIR

    v1 = tmp_path / "v1"
    shutil.copytree(tiny_model, v1, ignore=shutil.ignore_patterns("checkpoint-*"))
    config = json.loads((v1 / SURROGATE_DIR / CONFIG).read_text())
    (v1 / SURROGATE_DIR / CONFIG).write_text(json.dumps({**config, "version": 1}))
    code, cap = _main(capsys, "--model", str(v1), "--target", "0.7", "--num", "2",
                      "--max_steps", "20", "--workers", "0")
    assert code == 2 and "older molDT (format 1)" in cap.err
    assert f"python train.py --dataset DATASET --output_dir {v1}" in cap.err
    assert cap.err.count("\n") == 1 and not cap.out
    # a model without a surrogate (trained before the screen) samples as before
    old = tmp_path / "old"
    shutil.copytree(tiny_model, old, ignore=shutil.ignore_patterns("checkpoint-*"))
    shutil.rmtree(old / "surrogate")
    code, cap = _main(capsys, "--model", str(old), "--target", "0.7", "--num", "2",
                      "--max_steps", "20", "--workers", "0")
    assert code == 0 and "2 compounds (2 drawn)" in cap.out and "best of" not in cap.out
    code, cap = _main(capsys, "--model", str(old), "--target", "0.7", "--rerank", "2")
    assert code == 2 and "--rerank needs the model's surrogate" in cap.err


@pytest.mark.slow
def test_tolerance_keeps_only_compounds_within_it(tiny_model, tmp_path, capsys):
    out = tmp_path / "tol.csv"
    code, cap = _main(capsys, "--model", str(tiny_model), "--target", "0.5", "--num", "3",
                      "--tolerance", "0.2", "--max_steps", "20", "--batch_size", "16",
                      "--max_draws", "64", "--out", str(out), "--workers", "0")
    assert code == 0, cap.err[-2000:]
    assert "drawn" in cap.out
    for row in csv.DictReader(open(out)):
        assert abs(float(row["qed"]) - 0.5) <= 0.2


@pytest.mark.slow
def test_filters_keep_only_passing_compounds_and_say_how_many_were_drawn(tiny_model, tmp_path):
    from dt.chem.metrics import passes_filters

    out = tmp_path / "f.csv"
    r = _gen("--model", str(tiny_model), "--target", "0.8", "--num", "4", "--filters",
             "pains,brenk,rings,alerts,novel,unique", "--max_steps", "20", "--batch_size", "16",
             "--max_draws", "96",
             "--out", str(out), "--workers", "0")
    assert r.returncode == 0, r.stderr[-2000:]
    rows = list(csv.DictReader(open(out)))
    assert rows and all(passes_filters(Chem.MolFromSmiles(x["smiles"])) for x in rows)
    from dt.mdp.grammar import ring_sizes_of
    from dt.generate.policy import Policy
    known = set(Policy.load(tiny_model).grammar.ring_sizes)
    assert all(set(ring_sizes_of([x["smiles"]])) <= known for x in rows)
    assert all(x["novel"] == "True" for x in rows)  # none of the training molecules ...
    assert len({canonical_smiles(x["smiles"]) for x in rows}) == len(rows)  # ... nor twice
    assert "drawn" in r.stdout and "drift: SA" in r.stdout
    assert "rejected:" in r.stdout or len(rows) == 4


@pytest.mark.slow
def test_a_prior_samples_without_a_target(tiny_prior, tmp_path, capsys):
    out = tmp_path / "prior.csv"
    r = _gen("--model", str(tiny_prior), "--num", "6", "--max_steps", "20", "--out", str(out),
             "--grid", str(tmp_path / "p.png"))
    assert r.returncode == 0, r.stderr[-2000:]
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == 6 and "target_qed" not in rows[0] and "qed" in rows[0]
    assert "drift: SA" in r.stdout and "ring of 8+ atoms" in r.stdout
    code, cap = _main(capsys, "--model", str(tiny_prior), "--target", "0.8")
    assert code == 2 and "is a prior" in cap.err


@pytest.mark.slow
def test_extrapolation_warns_then_runs(tiny_model):
    r = _gen("--model", str(tiny_model), "--target", "3.0", "--num", "2", "--max_steps", "10")
    assert r.returncode == 0 and "extrapolate" in r.stderr


@pytest.mark.parametrize("args, message", [
    (["--target", "0.8", "--start", "C1CC("], "invalid --start"),
    (["--target", "logp=2"], "unknown objective"),
    (["--target", "0.8,0.9"], "objectives"),
    (["--target", "high"], "cannot read --target"),
    (["--sweep", "1:0:3"], "--sweep"),
    (["--target", "0.8", "--filters", "mcf"], "unknown filter"),
    (["--target", "0.8", "--reject_unlikely"], "--reject_unlikely"),  # retired (docs/levers.md)
    (["--target", "0.8", "--guidance", "2"], "return_dropout"),
    (["--target", "nan"], "finite"),
    (["--target", "inf"], "finite"),
    (["--target", "qed=0.8,qed=0.9"], "more than once"),
    (["--target", "0.8", "--temperature", "-1"], "--temperature must be a positive"),
    (["--target", "0.8", "--temperature", "0"], "--temperature must be a positive"),
    (["--target", "0.8", "--top_p", "2"], "--top_p must lie in (0, 1]"),
    (["--target", "0.8", "--top_k", "-1"], "--top_k must be at least 0"),
    (["--target", "0.8", "--max_steps", "0"], "--max_steps must be at least 1"),
    (["--target", "0.8", "--tolerance", "0.1", "--max_draws", "0"], "--max_draws"),
    (["--target", "0.8", "--rerank", "0"], "--rerank must be at least 1"),
    (["--target", "0.8", "--screen_prefers", "best"], "--screen_prefers: unknown best"),
    (["--target", "0.8", "--screen_draws", "0"], "--screen_draws must be at least 1"),
    (["--target", "0.8", "--screen_tolerance", "-1"], "--screen_tolerance must be a number"),
    (["--target", "0.8", "--screen_tolerance", "nan"], "--screen_tolerance must be a number"),
    (["--target", "0.8", "--screen_uncertainty", "-0.5"], "--screen_uncertainty must be a number"),
    (["--target", "0.8", "--filters", "alert"], "unknown filter(s) alert"),
])
def test_bad_input_is_one_line_error(tiny_model, capsys, args, message):
    code, cap = _main(capsys, "--model", str(tiny_model), *args)
    assert code == 2
    lines = cap.err.strip().splitlines()
    assert lines[-1].startswith("error:") and message in lines[-1], cap.err


def test_an_unwritable_output_fails_before_any_work(tiny_model, tmp_path, capsys):
    a_file = tmp_path / "f"
    a_file.write_text("x")
    for flag, path, message in (("--out", tmp_path, "is a directory"),
                                ("--out", a_file / "hits.csv", "is not a directory"),
                                ("--grid", tmp_path, "is a directory"),
                                ("--sdf", a_file / "x.sdf", "is not a directory")):
        code, cap = _main(capsys, "--model", str(tiny_model), "--target", "0.8", "--num", "2",
                          flag, str(path))
        assert code == 2 and message in cap.err and "rollouts" not in cap.err, cap.err
    assert a_file.read_text() == "x"


def test_missing_or_incompatible_model(tmp_path, capsys):
    code, cap = _main(capsys, "--model", str(tmp_path / "nope"), "--target", "0.5")
    assert code == 2 and "model directory not found" in cap.err
    other = tmp_path / "gpt2"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"model_type": "gpt2"}))
    code, cap = _main(capsys, "--model", str(other), "--target", "0.5")
    assert code == 2 and "not a molDT checkpoint" in cap.err


@pytest.mark.slow
def test_a_bad_input_through_the_real_script_has_no_traceback(tiny_model):
    r = _gen("--model", str(tiny_model), "--target", "logp=2")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("error: --target names unknown")


@pytest.mark.slow
def test_ctrl_c_is_one_line_and_leaves_no_worker(tiny_model, tmp_path):
    import signal
    import time

    out = tmp_path / "hits.csv"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, str(ROOT / "generate.py"), "--model", str(tiny_model),
                             "--target", "0.8", "--num", "100000", "--workers", "1", "--out",
                             str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            cwd=ROOT, env=env)
    seen = b""
    while b"rollouts" not in seen:  # the progress bar: rollouts are under way
        chunk = proc.stderr.read1(4096)
        assert chunk, "generate.py ended before its rollouts started"
        seen += chunk
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    lines = (seen + err).decode().replace("\r", "\n").strip().splitlines()
    assert proc.returncode == 130
    assert lines[-1] == "interrupted (no output file is left half-written)"
    assert "Traceback" not in "\n".join(lines)
    assert not out.exists()
    if Path("/proc").is_dir():  # Linux: no process of that command line (the workers) is left
        left = [p for p in Path("/proc").iterdir() if p.name.isdigit()
                and str(out).encode() in _read_bytes(p / "cmdline")]
        assert not left, f"processes left: {left}"


@pytest.fixture(scope="module")
def measured_model(tmp_path_factory) -> Path:
    """A tiny model trained on 30 molecules of the embedded corpus with objectives
    column=pIC50 (a made-up measured value, read from a CSV) and qed."""
    from itertools import islice

    from tests.conftest import _train_tiny
    from dt.data.corpus import DEFAULT_CORPUS, read_smiles
    from dt.data.builder import BuildConfig, build_dataset

    tmp = tmp_path_factory.mktemp("measured")
    smis = list(islice(read_smiles(DEFAULT_CORPUS), 30))
    (tmp / "m.csv").write_text("smiles,pIC50\n" + "".join(f"{s},{5 + 0.1 * i}\n"
                                                         for i, s in enumerate(smis)))
    build_dataset(BuildConfig(input=str(tmp / "m.csv"), out=str(tmp / "ds"), progress=False,
                              objective="column=pIC50:higher:log units,qed", val_fraction=0.2,
                              workers=1, rewards="dense"))  # QED decremented beside it
    return _train_tiny(tmp / "ds", tmp / "model", init_from="none", return_dropout=0.0)


@pytest.mark.slow
def test_a_measured_objective_is_held_and_reported_unmeasured(measured_model, tmp_path, capsys):
    from dt.generate.policy import Policy
    from dt.generate.config import GenerationConfig
    from dt.generate.rollout import rollout
    from dt.mdp.scorer import Scorer

    policy = Policy.load(measured_model)  # the measured objective travelled with the model
    assert policy.names == ["pIC50", "qed"] and policy.measured_names == ["pIC50"]
    target = np.array([7.0, 0.8])
    with Scorer(policy.objectives) as scorer:
        res = rollout(policy, np.tile(target, (6, 1)), GenerationConfig(seed=2, max_steps=20),
                      scorer)
    for r in res:
        assert r.final_rtg[0] == 7.0 and np.isnan(r.achieved[0])  # held, unmeasured
        assert r.final_rtg[1] == pytest.approx(0.8 - r.achieved[1], abs=1e-9)  # decremented

    out = tmp_path / "hits.csv"
    code, cap = _main(capsys, "--model", str(measured_model), "--target", "pIC50=7,qed=0.8",
                      "--num", "4", "--max_steps", "20", "--out", str(out), "--workers", "0",
                      "--grid", str(tmp_path / "g.png"))
    assert code == 0, cap.err
    rows = list(csv.DictReader(open(out)))
    assert list(rows[0])[:6] == ["smiles", "target_pIC50", "target_qed", "pIC50", "qed",
                                 "unmeasured"]
    for row in rows:
        assert row["pIC50"] == "" and row["unmeasured"] == "pIC50" and row["qed"] != ""
    assert "pIC50: unmeasured (target 7;" in cap.out and "pIC50: achieved" not in cap.out
    assert "qed: achieved" in cap.out and "(on qed; pIC50 unmeasured)" in cap.out
    assert (tmp_path / "g.png").read_bytes()[:4] == b"\x89PNG"
    code, cap = _main(capsys, "--model", str(measured_model))
    assert code == 0 and "pIC50: min" in cap.out and "measured: generation cannot" in cap.out
    for args, message in ((["--target", "pIC50=7,qed=0.8", "--tolerance", "0.1"],
                           "--tolerance cannot check pIC50"),
                          (["--sweep", "5:8:3"], "--sweep calibrates the first objective, pIC50")):
        code, cap = _main(capsys, "--model", str(measured_model), *args)
        lines = cap.err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and message in lines[0], cap.err


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError:  # the process ended while we looked
        return b""


@pytest.mark.slow
def test_a_terminal_reward_model_holds_its_target_end_to_end(tmp_path, capsys):
    """build_dataset --rewards terminal -> train -> generate: the flag travels with the data
    and the model, R̂ is held at the target, and the table's qed is the compound's."""
    from tests.conftest import _train_tiny
    from dt.generate.policy import Policy
    from dt.generate.config import GenerationConfig
    from dt.generate.rollout import rollout
    from dt.mdp.scorer import Scorer
    from dt.data.builder import BuildConfig, build_dataset

    build_dataset(BuildConfig(out=str(tmp_path / "ds"), progress=False, max_molecules=30,
                              objective="qed", rewards="terminal", val_fraction=0.2,
                              workers=1))
    model = _train_tiny(tmp_path / "ds", tmp_path / "model", init_from="none",
                        return_dropout=0.0)
    policy = Policy.load(model)
    assert policy.objectives.rewards == "terminal"
    with Scorer(policy.objectives) as scorer:
        res = rollout(policy, np.full((4, 1), 0.8), GenerationConfig(seed=1, max_steps=20), scorer)
    assert all(r.final_rtg[0] == 0.8 for r in res)
    out = tmp_path / "hits.csv"
    code, cap = _main(capsys, "--model", str(model), "--target", "0.8", "--num", "4",
                      "--max_steps", "20", "--out", str(out), "--workers", "0")
    assert code == 0, cap.err
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 4
    for row in rows:
        expect = describe(Chem.MolFromSmiles(row["smiles"]))["qed"]
        assert float(row["qed"]) == pytest.approx(expect, abs=1e-3)


def test_the_summary_names_the_return_the_target_map_conditioned_on(tiny_model, tmp_path,
                                                                     capsys):
    model = tmp_path / "m"
    shutil.copytree(tiny_model, model)
    config = json.loads((model / "config.json").read_text())
    config["metadata"].setdefault("sampling", {})["target_map"] = {
        "conditioned": [[0.2, 1.0]], "achieved": [[0.4, 0.8]]}
    (model / "config.json").write_text(json.dumps(config))
    args = ["--model", str(model), "--target", "0.5", "--num", "4", "--max_steps", "8",
            "--workers", "0"]
    code, out = _main(capsys, *args)
    assert code == 0, out.err
    assert "(target 0.5, conditioned on 0.400 by the target map" in out.out  # 0.2 + 2 (0.5-0.4)
    code, out = _main(capsys, *args, "--no_target_map")
    assert code == 0 and "conditioned on" not in out.out


def test_a_conditional_prior_conditions_on_the_named_objectives(tiny_conditional_prior, tmp_path,
                                                               capsys):
    out = tmp_path / "logp.csv"
    code, cap = _main(capsys, "--model", str(tiny_conditional_prior), "--target", "logp=2.5",
                      "--num", "4", "--max_steps", "20", "--workers", "0", "--out", str(out))
    assert code == 0, cap.err
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == 4 and rows[0]["target_logp"] == "2.5" and "target_qed" not in rows[0]
    assert "logp: achieved" in cap.out
    # no target: unconditional samples (guidance 0), said so
    code, cap = _main(capsys, "--model", str(tiny_conditional_prior), "--num", "3",
                      "--max_steps", "20", "--workers", "0")
    assert code == 0, cap.err
    assert "sampling unconditionally" in cap.out and "3 compounds" in cap.out
    assert "achieved" not in cap.out  # no target was asked for
    # a bare number names no objective; an objective it lacks is refused
    for target, message in (("0.8", "needs name=value"),
                            ("tpsa=60", "cannot condition it on tpsa")):
        code, cap = _main(capsys, "--model", str(tiny_conditional_prior), "--target", target)
        assert code == 2 and message in cap.err and "\n" not in cap.err.strip()


def test_an_uncalibrated_model_says_so_and_a_calibrated_one_does_not(tiny_model, tmp_path,
                                                                     capsys):
    """A model trained with --calibrate_rollouts 0 samples at train.py's default temperature:
    one note on stderr naming it, which --temperature silences; once its config records a
    calibration, no note."""
    args = ["--model", str(tiny_model), "--target", "0.8", "--num", "2", "--max_steps", "6",
            "--workers", "0", "--rerank", "1"]
    code, out = _main(capsys, *args)
    assert code == 0
    assert out.err.count("trained without calibration") == 1
    assert "--calibrate_rollouts 0" in out.err and "sampling at temperature 0.7" in out.err
    code, out = _main(capsys, *args, "--temperature", "0.7")
    assert code == 0 and "without calibration" not in out.err
    model = tmp_path / "calibrated"
    shutil.copytree(tiny_model, model)
    config = json.loads((model / "config.json").read_text())
    config["metadata"]["sampling"] = {"calibrated": True, "temperature": 0.6}
    (model / "config.json").write_text(json.dumps(config))
    code, out = _main(capsys, *args[:1], str(model), *args[2:])
    assert code == 0 and "without calibration" not in out.err
