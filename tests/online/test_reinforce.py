"""dt.online.reinforce: Monte-Carlo returns-to-go (known answers), and tiny runs: every action
is legal (the environments raise on an illegal one), the history records each update, the
step cap stops a run, a seed gives the same run, and no global RNG is touched.

Learning a trivial objective and the oracle budget being exact are in
tests/scripts/test_online_script.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dt.mdp.objectives import ObjectiveSet
from dt.online.agents import Budget
from dt.online.env import MolEditEnv, Oracle
from dt.online.reinforce import Args, returns_to_go, train


def test_returns_to_go_known_answers():
    np.testing.assert_allclose(returns_to_go([1.0, 2.0, 3.0], 1.0), [6.0, 5.0, 3.0])
    np.testing.assert_allclose(returns_to_go([1.0, 2.0, 4.0], 0.5), [1 + 0.5 * (2 + 0.5 * 4),
                                                                    2 + 0.5 * 4, 4.0])
    assert returns_to_go([], 1.0).shape == (0,)
    # gamma 1: the return from s_t is the objective still to gain, f(final) - f(s_t)
    f = np.array([0.0, 0.2, 0.5, 0.45])  # f of s_0 .. s_3
    np.testing.assert_allclose(returns_to_go(np.diff(f).tolist(), 1.0), f[-1] - f[:-1])


def _run(budget: Budget, seed: int = 0, **kw):
    oracle = Oracle(ObjectiveSet.parse("qed"))
    result = train(lambda: MolEditEnv(oracle=oracle, illegal_action="raise"),
                   Args(**{"num_envs": 3, "hidden_size": 16, **kw}), seed, budget)
    return result, oracle


def test_a_tiny_run_records_each_update():
    result, oracle = _run(Budget(10**6, env_steps=200))  # raises on any illegal action
    assert result.method == "reinforce" and result.env_steps == 200
    assert result.stopped_by == "environment-step cap"
    assert result.save is None  # REINFORCE's policy is not kept
    history = result.history
    assert history and [h["iteration"] for h in history] == list(range(len(history)))
    assert all(h["episodes"] == 3 for h in history)  # one complete episode per environment
    assert len(result.episode_returns) == 3 * len(history)  # the cut batch is not used
    steps = [h["env_steps"] for h in history]
    assert steps == sorted(steps) and steps[-1] < 200
    for i, h in enumerate(history):
        batch = result.episode_returns[3 * i:3 * i + 3]
        assert h["mean_return"] == pytest.approx(np.mean(batch))
        assert {"policy_loss", "value_loss", "entropy"} <= set(h)
        assert h["oracle_calls"] <= oracle.calls
    # gamma 1: an episode's return telescopes to its final molecule's QED, in [0, 1]
    assert all(0.0 <= r <= 1.0 for r in result.episode_returns)


def test_the_same_seed_gives_the_same_run_and_touches_no_global_rng():
    state = torch.get_rng_state()
    np_state = np.random.get_state()[1].copy()
    (a, oa), (b, ob) = (_run(Budget(40), seed=2) for _ in range(2))
    assert torch.equal(torch.get_rng_state(), state)
    assert (np.random.get_state()[1] == np_state).all()
    assert [(c.smiles, c.score) for c in oa.log] == [(c.smiles, c.score) for c in ob.log]
    assert a.history == b.history and a.episode_returns == b.episode_returns


def test_bad_settings_are_refused_before_any_environment_is_built():
    def make_env():
        raise AssertionError("no environment may be built for bad settings")

    for bad, message in ((dict(learning_rate=-1.0), "--learning_rate must be a positive"),
                         (dict(num_envs=0), "--num_envs and --hidden_size must be at least 1")):
        with pytest.raises(ValueError, match=message):
            train(make_env, Args(**bad), 0, Budget(10))
    Args().check()  # the defaults are valid
