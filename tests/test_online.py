"""Online agents (dt/agents.py, reinforce.py, a2c.py, ppo.py) and online.py: the top-10
curve, learning a trivial objective, seeded runs, the command's outputs, one-line errors."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import load_script
from dt.env import MolEditEnv, Oracle
from dt.objectives import ObjectiveSet
from dt.agents import METHODS, Budget, RunningMeanStd, method_module
from dt.online_outputs import auc, top_k_curve

ROOT = Path(__file__).resolve().parent.parent
OUTPUTS = ("best.csv", "oracle_calls.csv", "top10.png", "summary.json")

# Settings that learn molecular weight (about heavy atoms: the agent must learn not to STOP
# early and to prefer heavy atoms) within 3,000 environment steps.
LEARNING = {"reinforce": {"num_envs": 8, "learning_rate": 1e-2},
            "a2c": {"learning_rate": 1e-2},
            "ppo": {"n_steps": 32, "learning_rate": 1e-3}}


def _run(method: str, objective: str, budget: Budget, seed: int = 0, **kw):
    oracle = Oracle(ObjectiveSet.parse(objective))
    module = method_module(method)
    result = module.train(lambda: MolEditEnv(oracle=oracle, illegal_action="raise"),
                          module.Args(**kw), seed, budget)
    return result, oracle


def test_top_k_curve_and_auc_known_answers():
    curve = top_k_curve([0.5, float("nan"), 0.1, 0.9, 0.3], k=2)
    np.testing.assert_allclose(curve, [0.5, 0.5, 0.3, 0.7, 0.7])
    assert np.isnan(top_k_curve([float("nan"), 1.0], k=2)[0])
    assert auc(np.array([0.0, 1.0]), 4) == pytest.approx(0.75)  # 0, 1, then 1 held twice


def test_running_mean_std_matches_numpy():
    x = np.random.default_rng(0).normal(3.0, 2.0, size=(50, 4))
    rms = RunningMeanStd((4,))
    for chunk in np.array_split(x, 7):
        rms.update(chunk)
    np.testing.assert_allclose(rms.mean, x.mean(0), rtol=1e-5)
    np.testing.assert_allclose(rms.var, x.var(0), rtol=1e-4)


def test_the_methods_offered():
    assert set(METHODS) == {"reinforce", "a2c", "ppo"}


@pytest.mark.slow  # about 2 s each
@pytest.mark.parametrize("method", sorted(LEARNING))
def test_each_agent_learns_molecular_weight_against_its_first_iteration(method):
    result, oracle = _run(method, "mw", Budget(10**9, env_steps=3000), **LEARNING[method])
    first = result.history[0]["mean_return"]
    last = float(np.mean(result.episode_returns[-16:]))
    assert result.env_steps == 3000 and result.stopped_by == "environment-step cap"
    assert last > 2 * first, (first, last)  # measured: a2c 49 -> 1359, ppo 65 -> 203, reinforce 43 -> 356


def test_a_seed_gives_the_same_run_and_the_budget_is_exact():
    runs = [_run("reinforce", "qed", Budget(150), seed=s, num_envs=4) for s in (0, 0, 1)]
    logs = [[(c.smiles, c.score) for c in oracle.log] for _, oracle in runs]
    assert logs[0] == logs[1] and logs[0] != logs[2]
    assert [len(log) for log in logs] == [150] * 3  # checked after every environment step
    assert runs[0][0].stopped_by == "oracle budget"


def _main(argv):
    return load_script("online.py").main(argv)


def test_online_py_writes_its_outputs_and_a_seed_repeats_them(tmp_path, capsys):
    for name in ("a", "b"):
        argv = ["--method", "a2c", "--budget", "120", "--out", str(tmp_path / name),
                "--seed", "3", "--progress", "false", "--top", "5", "--num_envs", "4"]
        assert _main(argv) == 0
    a, b = tmp_path / "a", tmp_path / "b"
    for name in OUTPUTS:
        assert (a / name).stat().st_size > 0
    for name in ("best.csv", "oracle_calls.csv"):
        assert (a / name).read_text() == (b / name).read_text()
    calls = list(csv.DictReader((a / "oracle_calls.csv").open()))
    assert [int(r["call"]) for r in calls] == list(range(1, 121))
    best = list(csv.DictReader((a / "best.csv").open()))
    assert len(best) == 5 and {"smiles", "score", "qed", "logp", "sa", "mw", "tpsa"} <= set(best[0])
    assert float(best[0]["score"]) == max(float(r["score"]) for r in calls)
    summary = json.loads((a / "summary.json").read_text())
    assert summary["oracle_calls"] == 120 and summary["method"] == "a2c"
    assert "wrote" in capsys.readouterr().out


@pytest.mark.slow  # a new interpreter (torch, RDKit, stable-baselines3 imports)
def test_online_py_runs_ppo_end_to_end_in_a_subprocess(tmp_path):
    out = tmp_path / "ppo"
    proc = subprocess.run([sys.executable, str(ROOT / "online.py"), "--method", "ppo",
                           "--objective", "qed", "--budget", "150", "--out", str(out),
                           "--n_steps", "16", "--start", "c1ccccc1"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert all((out / name).is_file() for name in OUTPUTS)
    rows = list(csv.DictReader((out / "oracle_calls.csv").open()))
    assert len(rows) == 150 and rows[0]["smiles"] == "c1ccccc1"  # the fragment, scored first
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("argv, message", [
    (["--method", "dt-online"], "invalid choice: 'dt-online'"),
    (["--budget", "0"], "--budget must be at least 1"),
    (["--budget", "many"], "invalid int value"),
    (["--objective", "nonsense"], "unknown score 'nonsense'"),
    (["--start", "C.C"], "invalid start"),
    (["--method", "a2c", "--n_steps", "0"], "--n_steps must be at least 1"),
    (["--method", "reinforce", "--clip_range", "0.1"], "unrecognized arguments"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, tmp_path, capsys):
    assert _main([*argv, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "out").exists()


def test_an_unwritable_out_is_refused_before_any_work(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    for out in (blocker, blocker / "sub"):
        assert _main(["--out", str(out), "--budget", "10"]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: cannot write --out {out}") and err.count("\n") == 1
