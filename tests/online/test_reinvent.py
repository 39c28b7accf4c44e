"""REINVENT (dt/online/reinvent.py): likelihoods against the sampler's own, the agent starts as its
prior, one oracle call per new finished molecule, learning a trivial objective, online.py end
to end and its one-line errors."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from tests.conftest import load_script
from dt.online.agents import Budget
from dt.online.env import MolEditEnv, Oracle
from dt.mdp.objectives import ObjectiveSet
from dt.online import reinvent

SMALL = dict(batch_size=8, replay=4, memory_size=10)


def _run(objective: str, budget: Budget, seed: int = 0, start: str | None = None,
         max_steps: int | None = None, **kw):
    oracle = Oracle(ObjectiveSet.parse(objective))
    result = reinvent.train(lambda: MolEditEnv(oracle=oracle, start=start, max_steps=max_steps,
                                               illegal_action="raise"),
                            reinvent.Args(**{**SMALL, **kw}), seed, budget)
    return result, oracle


def _first_round(batch: int = 8, seed: int = 0) -> list[str]:
    """The distinct SMILES of round 0's rollouts, drawn from the prior itself (the agent
    before any step), in order of first appearance."""
    from dt.online.odt import _round_seed
    from dt.generate.policy import Policy
    from dt.generate.config import GenerationConfig
    from dt.generate.rollout import rollout
    from dt.mdp.scorer import Scorer

    policy = Policy.load(reinvent.DEFAULT_PRIOR)
    cfg = GenerationConfig(temperature=1.0, batch_size=batch, seed=_round_seed(seed, 0))
    outs = rollout(policy, np.zeros((batch, 0)), cfg, Scorer(policy.objectives))
    return list(dict.fromkeys(r.smiles for r in outs if r.smiles))


def test_sequence_logliks_are_the_samplers_own():
    """The batched teacher-forced likelihood equals what the rollout itself recorded (masked,
    temperature 1), fragment steps left out; padding changes nothing."""
    from dt.generate.policy import Policy
    from dt.generate.config import GenerationConfig
    from dt.generate.rollout import rollout
    from dt.mdp.scorer import Scorer

    policy = Policy.load(reinvent.DEFAULT_PRIOR)
    for start in (None, "c1ccccc1"):
        cfg = GenerationConfig(temperature=1.0, batch_size=6, seed=1, start=start)
        outs = rollout(policy, np.zeros((6, 0)), cfg, Scorer(policy.objectives))
        fragment = len(policy.start_actions(start)) if start else 0
        seqs = []
        for r in outs:
            states, legal, chosen = reinvent.replay_actions(policy, r.actions, fragment)
            assert chosen.sum() == len(r.actions) - fragment
            seqs.append(reinvent.Sample(np.asarray(r.actions), states, legal, chosen, 0.0))
        with torch.no_grad():
            together = reinvent.sequence_logliks(policy.model, seqs).numpy()
            alone = [reinvent.sequence_logliks(policy.model, [s]).item() for s in seqs]
        np.testing.assert_allclose(together, [r.loglik for r in outs], atol=1e-4)
        np.testing.assert_allclose(together, alone, atol=1e-4)
        assert len({len(r.actions) for r in outs}) > 1  # the batch really was padded


def test_the_agent_starts_as_the_prior_and_pays_one_call_per_new_molecule():
    # finished molecules only: round 0's calls are exactly the prior's own round-0 molecules
    first_round = _first_round()
    _, oracle = _run("qed", Budget(len(first_round)))
    assert [c.smiles for c in oracle.log] == first_round
    result, oracle = _run("qed", Budget(40), sigma=10.0, likelihood_penalty=0.0)
    first = result.history[0]
    # before its first step the agent is the prior: equal likelihoods, and the loss is the
    # mean of (sigma S)^2 over the first batch's distinct molecules (no replay yet)
    assert first["agent_loglik"] == pytest.approx(first["prior_loglik"], abs=1e-4)
    scores = np.array([c.score for c in oracle.log[:first["oracle_calls"]]])
    assert first["loss"] == pytest.approx(float(np.mean((10.0 * scores) ** 2)), rel=1e-4)
    assert oracle.calls == 40 and result.stopped_by == "oracle budget"
    from dt.chem.scores import score_mol
    from dt.chem.molecules import to_mol
    for c in oracle.log[:5]:
        assert c.score == pytest.approx(score_mol("qed", to_mol(c.smiles)))


def test_rollouts_cut_at_the_step_limit_are_scored_and_trained_on():
    result, oracle = _run("qed", Budget(30), max_steps=8)
    assert oracle.calls == 30 and result.stopped_by == "oracle budget"
    assert len(result.history) >= 2  # rounds trained on molecules no rollout STOPped


def test_memory_keeps_the_best_once_and_replays_by_score():
    def sample(score):
        return reinvent.Sample(np.zeros(1), np.zeros((1, 1)), np.ones((1, 1), bool),
                               np.ones(1, bool), score)

    memory = reinvent.Memory(3)
    memory.add(["a", "b", "c", "a"], [sample(0.1), sample(0.9), sample(0.5), sample(1.0)])
    memory.add(["d"], [sample(0.7)])
    assert sorted(memory.items) == ["b", "c", "d"]  # "a" kept once (its first score), then out
    rng = np.random.default_rng(0)
    assert memory.sample(3, rng) == []  # replay only once the memory holds more than asked
    drawn = [memory.sample(1, rng)[0].score for _ in range(400)]
    # p proportional to score - min: 0.9 -> 0.4/0.6, 0.7 -> 0.2/0.6, 0.5 -> ~0
    assert drawn.count(0.9) > 1.5 * drawn.count(0.7) > 0 and drawn.count(0.5) < 5


def test_a_seed_repeats_the_run_and_a_fragment_is_kept():
    logs = [[(c.smiles, c.score) for c in _run("qed", Budget(30), seed=s)[1].log]
            for s in (0, 0, 1)]
    assert logs[0] == logs[1] and logs[0] != logs[2]
    _, oracle = _run("qed", Budget(20), start="c1ccccc1")
    from dt.chem.molecules import to_mol
    ring = to_mol("c1ccccc1")
    assert all(to_mol(c.smiles).HasSubstructMatch(ring) for c in oracle.log)


@pytest.mark.slow  # about 10 s
def test_reinvent_learns_molecular_weight_against_its_first_iteration():
    result, _ = _run("mw", Budget(10**9, env_steps=12000), batch_size=16, sigma=1.0,
                     learning_rate=2e-3, replay=8)
    first = result.history[0]["mean_return"]
    last = float(np.mean(result.episode_returns[-32:]))
    assert result.stopped_by == "environment-step cap"
    assert last > 1.15 * first, (first, last)  # measured (seed 0): 303 -> 573


def _main(argv):
    return load_script("online.py").main(argv)


@pytest.mark.slow  # rolls out, trains and writes a checkpoint
def test_online_py_runs_reinvent_and_generate_py_samples_its_agent(tmp_path, capsys):
    out = tmp_path / "rv"
    assert _main(["--method", "reinvent", "--objective", "qed", "--budget", "50", "--out",
                  str(out), "--progress", "false", "--batch_size", "16", "--replay", "4"]) == 0
    rows = list(csv.DictReader((out / "oracle_calls.csv").open()))
    assert len(rows) == 50
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == "reinvent" and summary["oracle_calls"] == 50
    from dt.train.checkpoint import load_model
    agent, prior = load_model(str(out / "model")), load_model(str(reinvent.DEFAULT_PRIOR))
    assert agent.config.metadata["online_fine_tuning"]["method"] == "reinvent"
    assert any(not np.allclose(a.detach().numpy(), b.detach().numpy())
               for a, b in zip(agent.parameters(), prior.parameters()))
    assert (out / "model" / "README.md").read_text().startswith(
        "# Fine-tuned online (molDT reinvent)")
    capsys.readouterr()
    gen = load_script("generate.py").main(["--model", str(out / "model"), "--num", "4",
                                           "--out", str(tmp_path / "g.csv"), "--workers", "0"])
    assert gen == 0 and len(list(csv.DictReader((tmp_path / "g.csv").open()))) == 4


def test_reinvent_bad_input_is_one_line_and_exit_2(tiny_model, tmp_path, capsys):
    cases = [
        (["--prior", str(tiny_model)], "is a return-conditioned model"),
        (["--prior", str(tmp_path / "missing")], "grammar source not found"),
        (["--sigma", "0"], "--sigma must be a positive number"),
        (["--replay", "-1"], "--replay must be >= 0"),
        (["--batch_size", "0"], "--batch_size and --memory_size must be at least 1"),
    ]
    for argv, message in cases:
        out = tmp_path / "out"
        assert _main(["--method", "reinvent", *argv, "--out", str(out)]) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
        assert not out.exists()
