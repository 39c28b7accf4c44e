"""bench/quality.py: the helpers it uses (now in dt.generate.evaluation and dt.generate.report), its flags, and
one end-to-end smoke run as a subprocess."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dt.generate import evaluation
from dt.generate.report import write_json

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "bench" / "quality.py"


@pytest.fixture(scope="module")
def quality():
    spec = importlib.util.spec_from_file_location("bench_quality", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_target_sweep_spans_p05_to_p95():
    returns = np.arange(101, dtype=float)[:, None]  # percentiles are the values themselves
    t = evaluation.target_sweep(returns, 5)
    assert t.shape == (5, 1)
    np.testing.assert_allclose(t[:, 0], [5, 27.5, 50, 72.5, 95])
    two = np.c_[np.arange(101.0), -np.arange(101.0)]
    t2 = evaluation.target_sweep(two, 3)
    np.testing.assert_allclose(t2, [[5, -95], [50, -50], [95, -5]])
    np.testing.assert_allclose(evaluation.target_sweep(returns, 1), [[50.0]])
    with_nan = np.r_[returns, [[np.nan]]]
    np.testing.assert_allclose(evaluation.target_sweep(with_nan, 2)[:, 0], [5, 95])
    with pytest.raises(ValueError):
        evaluation.target_sweep(returns, 0)


def test_sampled_targets_are_real_rows():
    rng = np.random.default_rng(1)
    returns = rng.normal(size=(50, 3))
    t = evaluation.sampled_targets(returns, 7, seed=0)
    assert t.shape == (7, 3)
    rows = {tuple(r) for r in returns}
    assert all(tuple(r) in rows for r in t)  # each target is one molecule's return vector
    assert len({tuple(r) for r in t}) == 7  # without replacement when there are enough
    assert (np.diff(t[:, 0]) >= 0).all()
    np.testing.assert_array_equal(t, evaluation.sampled_targets(returns, 7, seed=0))  # seeded
    assert evaluation.sampled_targets(returns[:3], 5, seed=0).shape == (5, 3)


def test_extrapolation_target_and_eval_trajectory(tmp_path):
    x = np.array([1.0, 2.0, 3.0, np.nan])
    assert evaluation.extrapolation_target(x, lower_is_better=False) == pytest.approx(3.2)
    assert evaluation.extrapolation_target(x, lower_is_better=True) == pytest.approx(0.8)
    log = tmp_path / "training_log.jsonl"
    rows = [{"loss": 3.0, "step": 5}, {"eval_loss": 2.0, "step": 5},
            {"eval_loss": 1.5, "step": 10}, {"eval_loss": 1.5, "step": 10}]
    log.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    ev = evaluation.eval_trajectory(log)
    assert ev["eval_steps"] == [5, 10] and ev["first_eval_loss"] == 2.0
    assert ev["last_eval_loss"] == 1.5 and ev["still_falling"]
    log.write_text(json.dumps({"eval_loss": 2.0, "step": 5}) + "\n"
                   + json.dumps({"eval_loss": 1.995, "step": 10}) + "\n")
    assert not evaluation.eval_trajectory(log)["still_falling"]  # within 1%: a plateau
    assert math.isnan(evaluation.eval_trajectory(tmp_path / "missing")["last_eval_loss"])


def test_json_is_strict_and_atomic(tmp_path):
    out = tmp_path / "sub" / "q.json"
    write_json(out, {"a": math.nan, "b": np.float32(1.5), "c": np.arange(2), "d": np.bool_(True)})
    assert json.loads(out.read_text()) == {"a": None, "b": 1.5, "c": [0, 1], "d": True}
    assert [p.name for p in out.parent.iterdir()] == ["q.json"]  # no temporary left


def test_flags_fill_the_profile_and_name_the_tasks(quality, tmp_path):
    args = quality.parse_args(["--quick", "--tasks", "qed,multi,qed", "--steps", "7",
                               "--fcd_reference", "0", "--work_dir", str(tmp_path)])
    assert args.mode == "quick" and args.steps == 7  # an explicit flag wins over the profile
    assert args.per_target == quality.PROFILES["quick"]["per_target"]
    assert args.task_list == ["qed", "logp,tpsa,sa"]  # "multi" is the joint task, deduplicated
    assert args.models_dir == tmp_path / "models" and args.json.name == "quality-quick.json"
    one = quality.parse_args(["--smoke", "--tasks", "qed"])
    # 4 policies x 3 targets x 4, extrapolation x2, calibration x9, the screen's k = 8 a row
    assert quality.rollouts_per_task(one, "qed") == 4 * 3 * 4 + 2 * 4 + 9 * 4 + 8 * 3 * 4
    alone = quality.parse_args(["--smoke", "--tasks", "qed", "--rerank", "1"])
    assert quality.rollouts_per_task(alone, "qed") == 4 * 3 * 4 + 2 * 4 + 9 * 4
    with pytest.raises(SystemExit):
        quality.parse_args(["--tasks", "qed,nope"])
    with pytest.raises(SystemExit):
        quality.parse_args(["--rerank", "0"])


@pytest.mark.slow
def test_smoke_run(tmp_path):
    out = tmp_path / "q.json"
    held_out = tmp_path / "held_out.smi"  # FCD's reference: a few molecules of the corpus
    held_out.write_text("\n".join(["CCO", "c1ccccc1O", "CC(=O)Nc1ccc(O)cc1", "CCN(CC)CC",
                                    "O=C(O)c1ccccc1", "CC(C)Cc1ccc(C(C)C(=O)O)cc1"]) + "\n")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    r = subprocess.run([sys.executable, str(SCRIPT), "--smoke", "--tasks", "qed", "--json",
                        str(out), "--work_dir", str(tmp_path / "work"), "--no_progress",
                        "--fcd_reference", "6", "--test_corpus", str(held_out)],
                       check=False, capture_output=True, text=True, cwd=ROOT, env=env,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "| method | validity |" in r.stdout and "## Targets" in r.stdout
    assert "| DT constant R̂ |" in r.stdout and "| best of dataset |" in r.stdout
    data = json.loads(out.read_text())
    task = data["tasks"]["qed"]
    methods = task["methods"]
    assert "| data at the targets |" in r.stdout and "| PAINS+Brenk pass (qed) |" in r.stdout
    assert "## Targets with the surrogate screen" in r.stdout  # --rerank's default, 8
    assert data["targets_table_screened"] and data["targets_met_screened"] is not None
    for name in ("DT", "DT constant R̂", "BC top 10%", "uniform random", "no conditioning",
                 "data at the targets", "DT + surrogate screen"):
        m = methods[name]
        assert isinstance(m["validity"], float) and 0 <= m["validity"] <= 1, name
        assert isinstance(m["objectives"]["qed"]["mad"], float), name
        assert isinstance(m["fcd"], float) and m["fcd"] >= 0, name  # FCD against held_out
    best = methods["best of dataset"]
    assert isinstance(best["validity"], float) and best["objectives"]["qed"]["mad"] is None
    assert isinstance(best["objectives"]["qed"]["top1"], float)
    for kind in ("dt", "bc"):
        m = task["models"][kind]
        assert m["train"]["steps"] == 10
        assert isinstance(m["eval_trajectory"]["last_eval_loss"], float)
    assert task["extrapolation"]["target"] > task["dataset"]["returns"]["qed"]["max"]
    assert data["targets_table"] and {"metric", "ours", "molgpt", "target", "met"} <= set(
        data["targets_table"][0])
    assert data["reference"]["molgpt_guacamol"]["mad"]["qed"] == 0.056


def test_cache_key_reads_an_unset_rewards_as_auto_for_named_objectives(quality):
    """Builds recorded with --rewards auto and with --rewards unset (its default since a spec
    file's own key may decide) are the same data for named objectives, so the same key."""
    base = {"input": "corpus.smi", "objective": "qed", "seed": 0}
    assert (quality.determining({**base, "rewards": None})
            == quality.determining({**base, "rewards": "auto"}))
    spec = {**base, "objective": "spec.json"}
    assert quality.determining({**spec, "rewards": None})["rewards"] is None


def test_cache_key_reads_a_recorded_augment_1_as_today_s_build(quality):
    """A build.json of a molDT that had --augment records one ordering (its default) as
    augment 1: the same data as a build of today, so the same key."""
    base = {"input": "corpus.smi", "objective": "qed", "seed": 0, "rewards": "auto"}
    assert quality.determining({**base, "augment": 1}) == quality.determining(base)
    assert quality.determining({**base, "augment": 2}) != quality.determining(base)


def test_cache_key_of_a_config_matches_its_build_json(quality, tmp_path):
    """The key the benchmark computes before a build equals the one it reads back from that
    build's build.json, so a built dataset is reused (build.json leaves out the engine)."""
    from dataclasses import asdict

    from dt.data.builder import BuildConfig, build_dataset

    cfg = BuildConfig(max_molecules=6, out=str(tmp_path / "ds"), progress=False)
    build_dataset(cfg)
    recorded = json.loads((tmp_path / "ds" / "build.json").read_text())["config"]
    assert quality.determining(asdict(cfg)) == quality.determining(recorded)
