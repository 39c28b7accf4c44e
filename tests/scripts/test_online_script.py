"""Online agents (dt/online/agents.py, reinforce.py, a2c.py, ppo.py, odt.py) and online.py: the top-10
curve, learning a trivial objective, seeded runs, the command's outputs, one-line errors."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import load_script
from dt.online.env import MolEditEnv, Oracle
from dt.mdp.objectives import ObjectiveSet
from dt.online.agents import METHODS, Budget, RunningMeanStd, method_module
from dt.online.outputs import auc, top_k_curve

ROOT = Path(__file__).resolve().parents[2]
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
    assert set(METHODS) == {"reinforce", "a2c", "ppo", "reinvent", "dt-online"}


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
    (["--method", "nonsense"], "invalid choice: 'nonsense'"),
    (["--method", "dt-online"], "--method dt-online fine-tunes a trained model: pass --model"),
    (["--budget", "0"], "--budget must be at least 1"),
    (["--budget", "many"], "invalid int value"),
    (["--objective", "nonsense"], "unknown score 'nonsense'"),
    (["--start", "C.C"], "invalid start"),
    (["--method", "a2c", "--n_steps", "0"], "--n_steps must be at least 1"),
    (["--method", "reinforce", "--clip_range", "0.1"], "unrecognized argument --clip_range"),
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


# -- dt-online (dt/online/odt.py): online fine-tuning of a trained DT ----------------------------------

ODT_SMALL = ["--rollouts_per_round", "2", "--updates_per_round", "2", "--batch_size", "4"]


def test_dt_online_relabels_its_rollouts_exactly_and_bounds_its_buffer(tiny_model):
    from dt.online.agents import Meter
    from dt.mdp.grammar import STOP
    from dt.online.odt import OracleScorer, ReplayBuffer, relabel
    from dt.generate.policy import Policy
    from dt.generate.config import GenerationConfig
    from dt.generate.rollout import rollout

    policy = Policy.load(tiny_model)
    oracle = Oracle(policy.objectives)
    scorer = OracleScorer(oracle, Meter(oracle, Budget(10**6), False, "test"))
    outs = rollout(policy, np.full((4, 1), 0.9), GenerationConfig(batch_size=4, seed=0), scorer)
    # one oracle call per distinct molecule the rollouts passed through, intermediates included
    seen = set()
    for r in outs:
        state = policy.grammar.new_state()
        for a in r.actions:
            if policy.grammar.apply(state, a) and state.smiles():
                seen.add(state.smiles())
    assert oracle.calls == len(seen) and {c.smiles for c in oracle.log} == seen
    calls = oracle.calls
    eps = [relabel(policy.grammar, r, oracle.scorer) for r in outs]
    assert oracle.calls == calls  # relabelling replays scored states: no new call
    eps = [(r, ep) for r, ep in zip(outs, eps) if ep is not None]
    assert len(eps) >= 3
    score = {c.smiles: c.score for c in oracle.log}
    for r, ep in eps:  # hindsight: the rewards sum to the score the rollout reached
        assert ep.actions == r.actions and ep.actions[-1] == STOP and ep.smiles == r.smiles
        np.testing.assert_allclose(ep.rewards.sum(0), r.achieved, atol=1e-9)
        np.testing.assert_allclose(ep.final, r.achieved)
        assert ep.states.shape == (len(r.actions), len(policy.spec.state_mean))
        if r.smiles:
            assert score[r.smiles] == pytest.approx(float(r.achieved[0]))
    buffer = ReplayBuffer(2)
    buffer.add(ep for _, ep in eps)
    assert len(buffer) == 2  # the most recent two
    assert [e.smiles for e in buffer.episodes] == [ep.smiles for _, ep in eps[-2:]]
    batch = buffer.sample(5, policy.spec, np.random.default_rng(0))
    assert batch["states"].shape[:2] == batch["actions"].shape == batch["labels"].shape
    assert batch["returns_to_go"].shape[0] == 5 and batch["attention_mask"].sum() > 0


def test_dt_online_fine_tunes_a_terminal_reward_model_with_its_own_reward_form(tmp_path):
    """A model trained with terminal QED (the --rewards auto default for qed) is fine-tuned
    against the dense environment: its rollouts are relabelled with terminal rewards (0 until
    STOP, whose reward is the final QED), from the oracle's cache."""
    from tests.conftest import _train_tiny
    from dt.online.agents import Meter
    from dt.mdp.grammar import STOP
    from dt.online.odt import OracleScorer, relabel
    from dt.generate.policy import Policy
    from dt.generate.config import GenerationConfig
    from dt.generate.rollout import rollout
    from dt.data.builder import BuildConfig, build_dataset

    data = tmp_path / "term"
    build_dataset(BuildConfig(out=str(data), max_molecules=40, val_fraction=0.2, progress=False))
    model = _train_tiny(data, tmp_path / "model", init_from="none", return_dropout=0.0)
    policy = Policy.load(model)
    assert policy.objectives.forms == ("terminal",)  # the default for qed
    oracle = Oracle(ObjectiveSet.parse("qed"))  # the environment's: dense
    scorer = OracleScorer(oracle, Meter(oracle, Budget(10**6), False, "test"))
    outs = rollout(policy, np.full((4, 1), 0.9), GenerationConfig(batch_size=4, seed=0), scorer)
    calls = oracle.calls
    eps = [ep for ep in (relabel(policy.grammar, r, oracle.scorer, policy.objectives)
                         for r in outs) if ep is not None]
    assert eps and oracle.calls == calls  # relabelling costs no call
    for ep in eps:
        assert ep.actions[-1] == STOP and np.all(ep.rewards[:-1] == 0)
        assert ep.rewards[-1, 0] == pytest.approx(oracle.scorer.score([ep.smiles])[0, 0])
    out = tmp_path / "odt"
    assert _main(["--method", "dt-online", "--model", str(model), "--dataset", str(data),
                  "--budget", "40", "--out", str(out), "--progress", "false", *ODT_SMALL]) == 0
    assert json.loads((out / "summary.json").read_text())["oracle_calls"] == 40


def test_the_replayed_masks_are_the_rollouts_masks(tiny_model):
    from dt.online.buffer import legal_masks
    from dt.generate.policy import Policy

    policy = Policy.load(tiny_model)
    grammar = policy.grammar
    env = MolEditEnv(oracle=Oracle(policy.objectives), grammar=grammar, start="c1ccccc1",
                     illegal_action="raise")
    rng = np.random.default_rng(3)
    _, info = env.reset(seed=0)
    fragment = len(env.start_actions)
    actions, expected = list(env.start_actions), [None] * fragment
    done = False
    while not done:  # a random legal episode after the fragment, the env's masks recorded
        legal = np.flatnonzero(info["action_mask"])
        expected.append(info["action_mask"].copy())
        a = int(rng.choice(legal))
        actions.append(a)
        _, _, terminated, truncated, info = env.step(a)
        done = terminated or truncated
    masks, free = legal_masks(grammar, actions, fragment)
    assert masks.shape == (len(actions), grammar.num_actions)
    assert free.tolist() == [False] * fragment + [True] * (len(actions) - fragment)
    for t in range(fragment, len(actions)):
        np.testing.assert_array_equal(masks[t], expected[t])


def test_dt_online_targets_lie_above_the_best_seen(tiny_model):
    from dt.online.odt import Args, target_returns
    from dt.generate.policy import Policy

    policy = Policy.load(tiny_model)
    scale = policy.spec.return_scale[0]
    returns = np.array([[0.2], [0.5], [0.4]])
    up, down = np.array([1.0]), np.array([-1.0])
    args = Args(model=str(tiny_model), target_boost=0.5)
    assert target_returns(returns, policy, up, args)[0] == pytest.approx(0.5 + 0.5 * scale)
    assert target_returns(returns, policy, down, args)[0] == pytest.approx(0.2 - 0.5 * scale)
    empty = target_returns(np.zeros((0, 1)), policy, up, Args(model=str(tiny_model),
                                                                target_boost=0.0))
    assert empty[0] == pytest.approx(policy.return_range()["qed"]["max"])


@pytest.mark.slow  # three runs
def test_dt_online_a_seed_repeats_its_run_and_the_budget_is_exact(tiny_model, tmp_path):
    for name, seed in (("a", "1"), ("b", "1"), ("c", "2")):
        argv = ["--method", "dt-online", "--model", str(tiny_model), "--budget", "90",
                "--out", str(tmp_path / name), "--seed", seed, "--progress", "false", *ODT_SMALL,
                "--rollouts_per_round", "1"]
        assert _main(argv) == 0
    logs = [(tmp_path / n / "oracle_calls.csv").read_text() for n in "abc"]
    assert logs[0] == logs[1] != logs[2]
    assert (tmp_path / "a" / "best.csv").read_text() == (tmp_path / "b" / "best.csv").read_text()
    assert len(list(csv.DictReader((tmp_path / "a" / "oracle_calls.csv").open()))) == 90
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["method"] == "dt-online" and summary["stopped_by"] == "oracle budget"
    assert summary["history"] and all(np.isfinite(h["loss"]) for h in summary["history"])
    assert not any("entropy" in k for h in summary["history"] for k in h)  # CE alone


@pytest.mark.slow  # a new interpreter (torch, RDKit imports)
def test_online_py_runs_dt_online_end_to_end_in_a_subprocess(tiny_model, tmp_path):
    out = tmp_path / "odt"
    proc = subprocess.run([sys.executable, str(ROOT / "online.py"), "--method", "dt-online",
                           "--model", str(tiny_model), "--objective", "qed", "--budget", "80",
                           "--out", str(out), "--seed", "0", "--start", "c1ccccc1", *ODT_SMALL],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert all((out / name).stat().st_size > 0 for name in OUTPUTS)
    rows = list(csv.DictReader((out / "oracle_calls.csv").open()))
    # the fragment is the first call, as in MolEditEnv: its partial rings are not counted
    assert len(rows) == 80 and rows[0]["smiles"] == "c1ccccc1"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["oracle_calls"] == 80 and summary["method_args"]["model"] == str(tiny_model)
    assert "Traceback" not in proc.stderr
    # the fine-tuned checkpoint: its weights moved, its run recorded, and generate.py reads it
    from dt.train.checkpoint import load_model
    tuned, offline = load_model(str(out / "model")), load_model(str(tiny_model))
    assert tuned.config.metadata["online_fine_tuning"]["oracle_calls"] == 80
    assert any(not np.allclose(a.detach().numpy(), b.detach().numpy())
               for a, b in zip(tuned.parameters(), offline.parameters()))
    assert (out / "model" / "README.md").read_text().startswith("# Fine-tuned online")
    gen = subprocess.run([sys.executable, str(ROOT / "generate.py"), "--model", str(out / "model"),
                          "--target", "0.8", "--num", "4", "--out", str(tmp_path / "g.csv"),
                          "--workers", "0"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert gen.returncode == 0, gen.stderr
    assert len(list(csv.DictReader((tmp_path / "g.csv").open()))) == 4


def test_dt_online_bad_input_is_one_line_and_exit_2(tiny_model, tiny_dataset, tmp_path, capsys):
    model, dataset, empty = str(tiny_model), str(tiny_dataset), tmp_path / "empty"
    empty.mkdir()
    cases = [
        (["--model", str(tmp_path / "missing")], "no such directory"),
        (["--model", str(empty)], "is not a molDT checkpoint (no config.json)"),
        (["--model", dataset], "is not a molDT checkpoint (no config.json)"),
        (["--model", model, "--objective", "logp"], "--objective must be the model's"),
        (["--model", model, "--grammar", str(ROOT / "priors" / "moses")],
         "grammar is not the model's"),
        (["--model", model, "--dataset", str(tmp_path / "missing")], "--dataset: dataset not "
         "found"),
        (["--model", model, "--updates_per_round", "-1"], "--updates_per_round must be"),
    ]
    for argv, message in cases:
        out = tmp_path / "out"
        assert _main(["--method", "dt-online", *argv, "--out", str(out)]) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
        assert not out.exists()


def test_the_online_checkpoint_drops_the_offline_target_map(tiny_model, tmp_path):
    """The target map describes the offline weights; online fine-tuning changes them, so
    the saved checkpoint has none (its other sampling defaults stay)."""
    from dt.train.checkpoint import load_model
    from dt.online.odt import save_model
    from dt.generate.policy import Policy

    model = load_model(str(tiny_model))
    model.config.metadata["sampling"] = {**model.config.metadata.get("sampling", {}),
                                         "target_map": {"conditioned": [[0.2, 1.0]],
                                                        "achieved": [[0.4, 0.8]]},
                                         "target_map_mad": {"off": 1.0, "on": 0.9}}
    save_model(model, Path(tiny_model), tmp_path / "tuned", {"source": str(tiny_model),
               "oracle_calls": 1, "rounds": 1, "seed": 0})
    policy = Policy.load(tmp_path / "tuned")
    assert policy.target_map is None and "target_map_mad" not in policy.metadata["sampling"]
    assert "temperature" in policy.metadata["sampling"]
