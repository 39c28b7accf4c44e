"""dt.online.agents: what the online agents share. The masked actor-critic gives an illegal
action probability 0 and an entropy over the legal ones, networks and draws are seeded without
touching global state, the budget and its meter count exactly, bad settings are one line.

RunningMeanStd's update against numpy and the list of methods are in
tests/scripts/test_online_script.py."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from rdkit import Chem

from dt.mdp.objectives import ObjectiveSet
from dt.online import agents
from dt.online.agents import (
    MASKED_LOGIT,
    ActorCritic,
    Budget,
    Meter,
    RunningMeanStd,
    TrainResult,
    actor_critic_update,
    build_network,
    check_common,
    make_envs,
    mean_or_nan,
    method_module,
    one_thread,
    sample,
    start_run,
)
from dt.online.env import EnvError, MolEditEnv, Oracle

B, D, A, H = 3, 7, 5, 11  # batch, features, actions, hidden: odd sizes so shapes cannot hide


def _masks() -> torch.Tensor:
    """[B, A] three rows: two legal actions, one, all."""
    return torch.tensor([[True, False, True, False, False],
                         [False, False, False, True, False],
                         [True] * A])


def test_the_network_shapes_and_the_masked_distribution():
    net = build_network(D, A, H, seed=0)
    assert isinstance(net, ActorCritic)
    x = torch.randn(B, D, generator=torch.Generator().manual_seed(1))
    m = _masks()
    dist = net.dist(x, m)
    assert dist.probs.shape == (B, A) and net.value(x).shape == (B,)
    assert (dist.probs[~m] == 0).all()  # an illegal action: probability exactly 0
    torch.testing.assert_close(dist.probs.sum(-1), torch.ones(B))
    assert dist.probs[1, 3] == 1.0  # a single legal action is certain
    # the entropy is that of the legal actions' renormalised softmax
    logits = net.actor(x)
    for i in range(B):
        p = torch.softmax(logits[i][m[i]], -1)
        torch.testing.assert_close(dist.entropy()[i], -(p * p.log()).sum())
    assert dist.entropy()[1] == 0.0
    assert MASKED_LOGIT == -1e9


def test_a_fresh_actor_is_near_uniform():
    # the actor's last layer is initialised with std 0.01: every legal action about equal
    x = torch.randn(B, D, generator=torch.Generator().manual_seed(2))
    probs = build_network(D, A, H, seed=3).dist(x, _masks()).probs
    torch.testing.assert_close(probs[2], torch.full((A,), 1 / A), atol=0.02, rtol=0)


def test_sampling_never_draws_an_illegal_action_and_is_seeded():
    net = build_network(D, A, H, seed=0)
    dist = net.dist(torch.zeros(B, D), _masks())
    draws = torch.stack([sample(dist, g) for g in [torch.Generator().manual_seed(5)]
                         for _ in range(300)])  # [300, B]
    assert draws.shape == (300, B)
    assert _masks().gather(1, draws.T).all()  # every draw of every row is legal
    assert set(draws[:, 0].tolist()) == {0, 2} and set(draws[:, 1].tolist()) == {3}
    again = sample(dist, torch.Generator().manual_seed(9))
    assert torch.equal(again, sample(dist, torch.Generator().manual_seed(9)))


def test_a_network_is_its_seed_and_leaves_the_global_rng_alone():
    state = torch.get_rng_state()
    a, b, c = (build_network(D, A, H, seed=s) for s in (4, 4, 5))
    assert torch.equal(torch.get_rng_state(), state)  # no global draw was made
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(pa, pb), name
    assert not torch.equal(a.actor[0].weight, c.actor[0].weight)


def test_one_thread_restores_the_thread_count_even_after_an_error():
    before = torch.get_num_threads()
    with pytest.raises(RuntimeError):
        with one_thread():
            assert torch.get_num_threads() == 1
            raise RuntimeError("inside")
    assert torch.get_num_threads() == before


def test_running_mean_std_normalises_and_clips_to_float32():
    rms = RunningMeanStd((2,), clip=3.0)
    rms.update(np.array([[0.0, 10.0], [2.0, 10.0]]))
    # the first batch all but sets the statistics (a prior weight of 1e-4 at mean 0)
    np.testing.assert_allclose(rms.mean, np.array([1.0, 10.0]) * 2 / (2 + 1e-4))
    out = rms.normalize(np.array([[1.0, 10.0], [100.0, -100.0]]))
    assert out.dtype == np.float32 and out.shape == (2, 2)
    np.testing.assert_allclose(out[0], [0.0, 0.0], atol=1e-2)
    assert out[1].tolist() == [3.0, -3.0]  # clipped (the second feature's std is ~1e-4)


def test_budget_and_mean_or_nan_known_answers():
    assert not Budget(10).spent(9, 10**9) and Budget(10).spent(10, 0)
    assert Budget(10, env_steps=5).spent(0, 5) and not Budget(10, env_steps=5).spent(9, 4)
    assert mean_or_nan([1.0, 2.0]) == 1.5 and math.isnan(mean_or_nan([]))


def _oracle() -> Oracle:
    return Oracle(ObjectiveSet.parse("qed"))


def _score(oracle: Oracle, smiles: str) -> None:
    oracle.score_mol(Chem.MolFromSmiles(smiles), smiles)


def test_the_meter_counts_steps_and_the_best_score_and_says_what_stopped_it():
    oracle = _oracle()
    meter = Meter(oracle, Budget(3, env_steps=100), progress=False, desc="test")
    assert not meter.step() and meter.env_steps == 1 and meter.best == -math.inf
    _score(oracle, "CCO")
    _score(oracle, "CC(=O)Oc1ccccc1C(=O)O")
    assert not meter.step(4) and meter.env_steps == 5
    assert meter.best == pytest.approx(max(c.score for c in oracle.log))
    _score(oracle, "CCO")  # a molecule seen before is no new call
    assert not meter.step() and oracle.calls == 2
    _score(oracle, "c1ccccc1")
    assert meter.step() and meter.stopped_by == "oracle budget"
    meter.close()
    capped = Meter(_oracle(), Budget(3, env_steps=2), progress=False, desc="test")
    assert not capped.step() and capped.step()
    assert capped.stopped_by == "environment-step cap"
    capped.close()


def test_make_envs_needs_one_shared_oracle_and_the_feature_vector():
    oracle = _oracle()
    envs, shared = make_envs(lambda: MolEditEnv(oracle=oracle), 3)
    assert len(envs) == 3 and shared is oracle and len({id(e) for e in envs}) == 3
    with pytest.raises(EnvError) as err:
        make_envs(lambda: MolEditEnv("qed"), 2)  # each builds its own oracle
    assert str(err.value) == "make_env must build environments that share one Oracle"
    with pytest.raises(EnvError) as err:
        make_envs(lambda: MolEditEnv(oracle=oracle, observation="dict"), 1)
    assert str(err.value) == "the agents read the feature vector: use observation='box'"


GOOD = dict(learning_rate=1e-3, num_envs=2, hidden_size=8, gamma=1.0, ent_coef=0.0,
            vf_coef=0.5, max_grad_norm=0.5)


@pytest.mark.parametrize("change, message", [
    (dict(learning_rate=0.0), "--learning_rate must be a positive number, got 0.0"),
    (dict(learning_rate=float("nan")), "--learning_rate must be a positive number, got nan"),
    (dict(num_envs=0), "--num_envs and --hidden_size must be at least 1"),
    (dict(hidden_size=0), "--num_envs and --hidden_size must be at least 1"),
    (dict(gamma=0.0), "--gamma must lie in (0, 1], got 0.0"),
    (dict(gamma=1.5), "--gamma must lie in (0, 1], got 1.5"),
    (dict(ent_coef=-0.1), "--ent_coef and --vf_coef must be >= 0, --max_grad_norm > 0"),
    (dict(vf_coef=-1.0), "--ent_coef and --vf_coef must be >= 0, --max_grad_norm > 0"),
    (dict(max_grad_norm=0.0), "--ent_coef and --vf_coef must be >= 0, --max_grad_norm > 0"),
])
def test_check_common_refuses_settings_outside_their_meaning(change, message):
    check_common(SimpleNamespace(**GOOD))  # the good ones pass
    with pytest.raises(ValueError) as err:
        check_common(SimpleNamespace(**{**GOOD, **change}))
    assert str(err.value) == message


def test_an_update_moves_the_policy_toward_the_better_action():
    """Two states' worth of one row, actions 0 and 2 (both legal), returns 1 and 0: after
    steps of the update, the action with the higher return gains probability."""
    net = build_network(D, A, H, seed=0)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    x = torch.zeros(2, D)
    m = _masks()[[0, 0]]
    a, g = torch.tensor([0, 2]), torch.tensor([1.0, 0.0])
    args = SimpleNamespace(ent_coef=0.0, vf_coef=0.5, norm_adv=True, max_grad_norm=0.5)
    before = net.dist(x[:1], m[:1]).probs[0, 0].item()
    ret_rms = RunningMeanStd(())
    for _ in range(20):
        losses = actor_critic_update(net, opt, x, m, a, g, ret_rms, args)
    assert set(losses) == {"policy_loss", "value_loss", "entropy"}
    assert all(math.isfinite(v) for v in losses.values())
    assert net.dist(x[:1], m[:1]).probs[0, 0].item() > before + 0.1
    assert ret_rms.count == pytest.approx(40, abs=1e-3)  # every batch's returns were seen


def test_start_run_builds_what_reinforce_and_a2c_share_from_the_seed():
    oracle = _oracle()
    args = SimpleNamespace(**GOOD)
    run = start_run(lambda: MolEditEnv(oracle=oracle), args, seed=3, budget=Budget(5),
                    progress=False, name="x")
    assert len(run.envs) == 2 and run.oracle is oracle
    assert isinstance(run.result, TrainResult) and run.result.method == "x"
    obs_dim = run.envs[0].observation_space.shape[0]
    assert run.obs_rms.mean.shape == (obs_dim,) and run.ret_rms.mean.shape == ()
    twin = build_network(obs_dim, int(run.envs[0].action_space.n), GOOD["hidden_size"], 3)
    for p, q in zip(run.net.parameters(), twin.parameters()):
        assert torch.equal(p, q)
    assert torch.equal(torch.randint(10**6, (4,), generator=run.gen),
                       torch.randint(10**6, (4,), generator=torch.Generator().manual_seed(3)))
    run.meter.close()


def test_method_module_imports_each_method_and_refuses_others():
    for name in ("reinforce", "a2c", "ppo"):
        module = method_module(name)
        assert module.__name__ == agents.METHODS[name]
        assert callable(module.train) and hasattr(module, "Args")
    with pytest.raises(KeyError):
        method_module("dqn")
