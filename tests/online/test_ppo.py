"""dt.online.ppo: sb3-contrib's MaskablePPO on the edit environment, with tiny budgets. Every
action is legal (the environments raise on an illegal one), one history entry per rollout,
the budget is overshot by at most num_envs - 1 calls, a seed gives the same run, and bad
settings are one line before any environment is built."""

from __future__ import annotations

import math

import pytest

pytest.importorskip("sb3_contrib")

from dt.mdp.objectives import ObjectiveSet  # noqa: E402
from dt.online.agents import Budget  # noqa: E402
from dt.online.env import MolEditEnv, Oracle  # noqa: E402
from dt.online.ppo import Args, train  # noqa: E402

TINY = dict(num_envs=2, n_steps=8, batch_size=8, n_epochs=1, hidden_size=16)


def _run(budget: Budget, seed: int = 0, **kw):
    oracle = Oracle(ObjectiveSet.parse("qed"))
    result = train(lambda: MolEditEnv(oracle=oracle, illegal_action="raise"),
                   Args(**{**TINY, **kw}), seed, budget)
    return result, oracle


@pytest.mark.slow  # stable-baselines3's import and two runs: several seconds
def test_a_tiny_run_and_its_seed():
    (a, oa), (b, ob) = (_run(Budget(45), seed=3) for _ in range(2))
    assert a.method == "ppo" and a.stopped_by == "oracle budget"
    # checked once per vector step: up to num_envs - 1 molecules beyond the budget
    assert 45 <= oa.calls <= 45 + TINY["num_envs"] - 1
    assert a.env_steps % TINY["num_envs"] == 0  # counted a vector step at a time
    assert [h["iteration"] for h in a.history] == list(range(len(a.history)))
    # one entry per finished rollout of num_envs x n_steps = 16 transitions
    assert [h["env_steps"] for h in a.history] == [16 * (i + 1) for i in range(len(a.history))]
    assert a.history[0]["episodes"] >= 0 and math.isnan(a.history[0]["policy_loss"])  # no update yet
    assert all(math.isfinite(h["policy_loss"]) for h in a.history[1:])
    assert len(a.episode_returns) >= sum(h["episodes"] for h in a.history)
    # the same seed: the same molecules in the same order, the same curve
    assert [(c.smiles, c.score) for c in oa.log] == [(c.smiles, c.score) for c in ob.log]
    assert a.episode_returns == b.episode_returns


@pytest.mark.parametrize("bad, message", [
    (dict(n_steps=0), "--n_steps, --batch_size and --n_epochs must be at least 1"),
    (dict(batch_size=0), "--n_steps, --batch_size and --n_epochs must be at least 1"),
    (dict(num_envs=1, n_steps=1), "a rollout needs at least 2 transitions (num_envs x n_steps)"),
    (dict(gae_lambda=1.5), "--gae_lambda must lie in [0, 1] and --clip_range be > 0"),
    (dict(clip_range=0.0), "--gae_lambda must lie in [0, 1] and --clip_range be > 0"),
    (dict(learning_rate=0.0), "--learning_rate must be a positive number, got 0.0"),
])
def test_bad_settings_are_one_line_before_any_environment_is_built(bad, message):
    def make_env():
        raise AssertionError("no environment may be built for bad settings")

    with pytest.raises(ValueError) as err:
        train(make_env, Args(**{**TINY, **bad}), 0, Budget(10))
    assert str(err.value) == message
    Args().check()  # the defaults are valid
