"""Closed-loop sampling: cache equivalence, return-to-go bookkeeping, masks, seeds."""

from __future__ import annotations

import numpy as np
import pytest
from rdkit import Chem

from dt.sampling import (Policy, SamplingConfig, SamplingError, extrapolation_warning,
                         parse_target, rollout)
from dt.scoring import Scorer


@pytest.fixture(scope="module")
def policy(tiny_model) -> Policy:
    return Policy.load(tiny_model)


def _run(policy, n=13, workers=0, **kw):
    cfg = SamplingConfig(batch_size=kw.pop("batch_size", 8), max_steps=kw.pop("max_steps", 30), **kw)
    with Scorer(policy.objectives, workers=workers) as scorer:
        return rollout(policy, np.full((n, 1), 0.8), cfg, scorer)


def test_cached_rollouts_equal_uncached(policy):
    a = _run(policy, seed=5)
    b = _run(policy, seed=5, use_cache=False)
    assert [r.actions for r in a] == [r.actions for r in b]
    assert max(len(r.actions) for r in a) > 3  # compared over more than the first steps


@pytest.mark.parametrize("workers,kw", [
    (1, dict(n=21, batch_size=16)),  # lanes of 8 and 8, then 2 and 3
    (2, dict(n=21, batch_size=16, greedy=True)),
    (1, dict(n=3, batch_size=3, max_steps=12)),  # lanes of one and two rows
    (1, dict(n=12, batch_size=12, start="c1ccccc1")),
    (1, dict(n=9, batch_size=9, use_cache=False)),
], ids=["two-lanes", "two-workers-greedy", "tiny-lanes", "start", "uncached"])
def test_scoring_workers_and_lanes_give_the_same_compounds(policy, monkeypatch, workers, kw):
    # With workers a batch runs as two lanes, one scored in another process while the other
    # steps; the rollouts must equal the single-process run (targets differ per row).
    import dt.sampling as sampling

    n = kw.pop("n")
    targets = np.linspace(0.5, 0.9, n)[:, None]
    cfg = SamplingConfig(max_steps=kw.pop("max_steps", 30), seed=6, **kw)
    here = rollout(policy, targets, cfg, Scorer(policy.objectives))
    lanes = []
    real_lane = sampling._lane
    monkeypatch.setattr(sampling, "_lane", lambda *a, **k: lanes.append(len(a[1])) or real_lane(*a, **k))
    with Scorer(policy.objectives, workers=workers) as scorer:
        there = rollout(policy, targets, cfg, scorer)
    assert len(lanes) == 2 * -(-n // cfg.batch_size) and min(lanes) >= 1  # two lanes per batch
    assert [r.actions for r in here] == [r.actions for r in there]
    for a, b in zip(here, there):
        assert a.smiles == b.smiles and a.stopped == b.stopped
        # a molecule reached by two orderings may be scored from either: last-bit differences
        np.testing.assert_allclose(a.achieved, b.achieved, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.final_rtg, b.final_rtg, rtol=0, atol=1e-12)


def test_lockstep_twins_equal_lone_rollouts(policy):
    # Greedy rollouts with one target take the same actions: all 8 rows are twins, built and
    # scored once per step, and must equal the same rollout run alone.
    together = _run(policy, n=8, greedy=True, seed=0)
    alone = _run(policy, n=1, greedy=True, seed=0)[0]
    for r in together:
        assert r.actions == alone.actions and r.smiles == alone.smiles
        np.testing.assert_array_equal(r.achieved, alone.achieved)
        np.testing.assert_array_equal(r.final_rtg, alone.final_rtg)


def test_same_seed_same_compounds_other_seed_differs(policy):
    a, b, c = _run(policy, seed=1), _run(policy, seed=1), _run(policy, seed=2)
    assert [r.smiles for r in a] == [r.smiles for r in b]
    assert [r.actions for r in a] != [r.actions for r in c]


def test_return_to_go_is_decremented_by_observed_rewards(policy):
    for r in _run(policy, seed=3):
        # f(empty) = 0, so the rewards sum to the final score: R̂_end = target - achieved.
        assert r.final_rtg == pytest.approx(r.target - r.achieved, abs=1e-9)
        mol = Chem.MolFromSmiles(r.smiles)
        assert r.achieved[0] == pytest.approx(policy.objectives.score_mol(mol)[0], abs=1e-9)


def test_every_action_is_legal_and_stop_or_cut(policy):
    res = _run(policy, seed=4, max_steps=12)
    g = policy.grammar
    for r in res:
        state = g.new_state()
        for a in r.actions:
            assert g.legal_mask(state)[a]
            g.apply(state, a)
        assert r.stopped == (r.actions[-1] == 0)
        assert r.steps <= 12
        assert r.stopped or r.steps == 12


def test_start_fragment_is_a_substructure(policy):
    frag = "c1ccccc1"
    res = _run(policy, n=40, seed=6, start=frag, batch_size=40)
    pattern = Chem.MolFromSmiles(frag)
    for r in res:
        assert Chem.MolFromSmiles(r.smiles).HasSubstructMatch(pattern), r.smiles


@pytest.mark.parametrize("frag", ["c1ccccc1", "c1ccncc1C", "C1CCNC1"])
def test_no_legal_edit_changes_the_start_fragment(policy, frag):
    # Uniformly random legal actions try every kind of edit, ring closures included: none may
    # bond into the fragment in a way that changes it (a ring bond onto a benzene carbon once
    # bridged the ring, and RDKit no longer saw it as aromatic).
    pattern = Chem.MolFromSmiles(frag)
    start = policy.start_actions(frag)
    res = _run(policy, n=300, seed=7, start=frag, batch_size=100, uniform=True, max_steps=40)
    assert sum(r.steps > 12 for r in res) > 100  # most rollouts edited well past the fragment
    closures = 0
    for r in res:
        assert Chem.MolFromSmiles(r.smiles).HasSubstructMatch(pattern), r.smiles
        state = policy.grammar.new_state()
        for a in start:
            policy.grammar.apply(state, a)
        state.protected, own = state.num_atoms, len(state.rings)
        for a in r.actions[len(start):]:
            policy.grammar.apply(state, a)
        later = state.rings[own:]  # ring bonds added after the fragment: none may end in it
        assert all(left >= state.protected for left, _, _ in later), (r.smiles, later)
        closures += len(later)
    assert closures > 20  # ring closures were tried, and kept off the fragment


def test_greedy_top_k_top_p_run(policy):
    g = _run(policy, n=3, greedy=True)
    assert len({tuple(r.actions) for r in g}) == 1  # same target, greedy: identical
    assert len(_run(policy, n=4, top_k=2, top_p=0.9, temperature=0.7)) == 4


def test_bad_start_and_targets(policy):
    with pytest.raises(SamplingError, match="invalid --start"):
        _run(policy, n=1, start="C1CC(")
    with pytest.raises(SamplingError, match="unknown objective"):
        parse_target("logp=2", policy.names)
    with pytest.raises(SamplingError, match="1 objectives"):
        parse_target("0.5,0.7", policy.names)
    assert parse_target("qed=0.7", policy.names).tolist() == [0.7]
    assert parse_target("0.7", policy.names).tolist() == [0.7]
    assert extrapolation_warning(policy, np.array([5.0])) is not None
    assert extrapolation_warning(policy, np.array([0.8])) is None
    with pytest.raises(SamplingError, match="model directory not found"):
        Policy.load("/nonexistent/model")


def test_open_loop_holds_the_return_to_go_and_uniform_policy_is_legal(policy):
    for r in _run(policy, n=5, seed=7, closed_loop=False):
        assert r.final_rtg == pytest.approx(r.target)
    g = policy.grammar
    for r in _run(policy, n=5, seed=7, uniform=True):
        state = g.new_state()
        for a in r.actions:
            assert g.legal_mask(state)[a]
            g.apply(state, a)


@pytest.mark.parametrize("layout", ["triple", "single"])
def test_cached_equals_uncached_in_both_layouts(policy, layout):
    import copy

    import torch

    from dt.model import DecisionTransformerModel

    config = copy.deepcopy(policy.model.config)
    config.token_layout = layout
    torch.manual_seed(0)
    other = copy.copy(policy)
    other.model = DecisionTransformerModel(config).eval()
    a = _run(other, n=9, seed=11)
    b = _run(other, n=9, seed=11, use_cache=False)
    assert [r.actions for r in a] == [r.actions for r in b]


def test_guided_rollouts_cached_equal_uncached_and_w1_is_conditional(policy):
    import copy

    import torch

    from dt.model import DecisionTransformerModel

    config = copy.deepcopy(policy.model.config)
    config.return_dropout = 0.1
    torch.manual_seed(0)
    guided = copy.copy(policy)
    guided.model = DecisionTransformerModel(config).eval()
    with torch.no_grad():  # a trained null return differs from embed(R̂)
        guided.model.null_return.normal_(0, 1.0)
    a = _run(guided, n=9, seed=4, guidance=2.0)
    b = _run(guided, n=9, seed=4, guidance=2.0, use_cache=False)
    assert [r.actions for r in a] == [r.actions for r in b]
    plain = _run(guided, n=9, seed=4)
    w1 = _run(guided, n=9, seed=4, guidance=1.0)
    assert [r.actions for r in plain] == [r.actions for r in w1]
    with pytest.raises(SamplingError, match="return_dropout"):
        _run(policy, n=2, guidance=2.0)  # the tiny model was trained without return dropout


def test_rollouts_record_the_log_likelihood_of_their_actions(policy):
    res = _run(policy, n=6, seed=2)
    for r in res:
        assert np.isfinite(r.loglik) and r.loglik <= 0
        assert r.loglik <= r.min_step_loglik <= 0  # the least likely step is one of the terms
    uniform = _run(policy, n=4, seed=2, uniform=True)
    for r in uniform:  # uniform over legal actions: each step costs -log(number legal)
        g, state, expected = policy.grammar, policy.grammar.new_state(), 0.0
        for a in r.actions:
            expected -= np.log(g.legal_mask(state).sum())
            g.apply(state, a)
        assert r.loglik == pytest.approx(expected, abs=1e-4)


def test_prior_samples_unconditionally(tiny_prior):
    prior = Policy.load(tiny_prior)
    assert not prior.conditional and prior.names == []
    with Scorer(prior.objectives, workers=1) as scorer:
        res = rollout(prior, np.zeros((7, 0)), SamplingConfig(seed=3, max_steps=30), scorer)
        again = rollout(prior, np.zeros((7, 0)), SamplingConfig(seed=3, max_steps=30), scorer)
    assert [r.smiles for r in res] == [r.smiles for r in again]
    assert all(Chem.MolFromSmiles(r.smiles) is not None for r in res if r.smiles)
    assert all(r.achieved.shape == (0,) for r in res)
