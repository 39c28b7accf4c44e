"""dt.online.a2c: tiny runs. Every action is legal (the environments raise on an illegal one),
each segment's update is recorded, the oracle budget is exact, truncated episodes (a short
max_steps) are bootstrapped without error, a seed gives the same run and no global RNG is
touched, and bad settings are one line before any environment is built."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dt.mdp.objectives import ObjectiveSet
from dt.online.a2c import Args, train
from dt.online.agents import Budget
from dt.online.env import MolEditEnv, Oracle


def _run(budget: Budget, seed: int = 0, max_steps: int | None = None, **kw):
    oracle = Oracle(ObjectiveSet.parse("qed"))
    result = train(lambda: MolEditEnv(oracle=oracle, illegal_action="raise",
                                      max_steps=max_steps),
                   Args(**{"num_envs": 3, "n_steps": 5, "hidden_size": 16, **kw}), seed, budget)
    return result, oracle


def test_a_tiny_run_records_one_update_per_segment_and_spends_the_budget_exactly():
    result, oracle = _run(Budget(60))
    assert result.method == "a2c" and result.stopped_by == "oracle budget"
    assert oracle.calls == 60  # the budget is checked after every environment step
    history = result.history
    assert [h["iteration"] for h in history] == list(range(len(history)))
    # a segment is n_steps x num_envs = 15 transitions; the cut last one is not used
    assert [h["env_steps"] for h in history] == [15 * (i + 1) for i in range(len(history))]
    assert result.env_steps > history[-1]["env_steps"]
    assert sum(h["episodes"] for h in history) <= len(result.episode_returns)
    for h in history:
        assert {"policy_loss", "value_loss", "entropy", "mean_return"} <= set(h)
        assert math.isfinite(h["policy_loss"]) and h["entropy"] >= 0
        assert h["episodes"] > 0 or math.isnan(h["mean_return"])


def test_truncated_episodes_are_cut_and_bootstrapped():
    # max_steps 4: no episode runs past 4 actions; the run goes on through resets
    result, _ = _run(Budget(10**6, env_steps=120), max_steps=4)
    assert result.env_steps == 120 and result.stopped_by == "environment-step cap"
    assert len(result.episode_returns) >= 120 // 4 - 3  # at most 4 steps each
    assert all(math.isfinite(h["value_loss"]) for h in result.history)


def test_the_same_seed_gives_the_same_run_and_touches_no_global_rng():
    state = torch.get_rng_state()
    np_state = np.random.get_state()[1].copy()
    (a, oa), (b, ob), (c, oc) = (_run(Budget(40), seed=s) for s in (1, 1, 2))
    assert torch.equal(torch.get_rng_state(), state)
    assert (np.random.get_state()[1] == np_state).all()
    log = [(x.smiles, x.score) for x in oa.log]
    assert log == [(x.smiles, x.score) for x in ob.log] and a.history == b.history
    assert log != [(x.smiles, x.score) for x in oc.log]  # another seed, another run


@pytest.mark.parametrize("bad, message", [
    (dict(n_steps=0), "--n_steps must be at least 1, got 0"),
    (dict(gamma=2.0), "--gamma must lie in (0, 1], got 2.0"),
])
def test_bad_settings_are_one_line_before_any_environment_is_built(bad, message):
    def make_env():
        raise AssertionError("no environment may be built for bad settings")

    with pytest.raises(ValueError) as err:
        train(make_env, Args(**bad), 0, Budget(10))
    assert str(err.value) == message
    Args().check()  # the defaults are valid
