"""Closed-loop sampling: cache equivalence, return-to-go bookkeeping, masks, seeds."""

from __future__ import annotations

import numpy as np
import pytest
from rdkit import Chem

from dt.generate.policy import Policy, SamplingError, extrapolation_warning, parse_target
from dt.generate.config import GenerationConfig
from dt.generate.rollout import check_config, rollout, screen_sampling
from dt.mdp.scorer import Scorer
from tests.full_history import FullHistorySteps


@pytest.fixture(scope="module")
def policy(tiny_model) -> Policy:
    return Policy.load(tiny_model)


def _run(policy, n=13, workers=0, **kw):
    steps = None if kw.pop("use_cache", True) else FullHistorySteps
    cfg = GenerationConfig(batch_size=kw.pop("batch_size", 8), max_steps=kw.pop("max_steps", 30), **kw)
    with Scorer(policy.objectives, workers=workers) as scorer:
        return rollout(policy, np.full((n, 1), 0.8), cfg, scorer, steps=steps)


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
    import dt.generate.rollout as sampling

    n = kw.pop("n")
    steps = None if kw.pop("use_cache", True) else FullHistorySteps
    targets = np.linspace(0.5, 0.9, n)[:, None]
    cfg = GenerationConfig(max_steps=kw.pop("max_steps", 30), seed=6, **kw)
    here = rollout(policy, targets, cfg, Scorer(policy.objectives), steps=steps)
    lanes = []
    real_lane = sampling._Lane
    monkeypatch.setattr(sampling, "_Lane", lambda *a, **k: lanes.append(len(a[1])) or real_lane(*a, **k))
    with Scorer(policy.objectives, workers=workers) as scorer:
        there = rollout(policy, targets, cfg, scorer, steps=steps)
    assert len(lanes) == 2 * -(-n // cfg.batch_size) and min(lanes) >= 1  # two lanes per batch
    assert [r.actions for r in here] == [r.actions for r in there]
    for a, b in zip(here, there):
        assert a.smiles == b.smiles and a.stopped == b.stopped
        # a molecule reached by two orderings may be scored from either: last-bit differences
        np.testing.assert_allclose(a.achieved, b.achieved, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.final_rtg, b.final_rtg, rtol=0, atol=1e-12)


@pytest.mark.slow
def test_lockstep_twins_equal_lone_rollouts(policy):
    # Greedy rollouts with one target take the same actions: all 8 rows are twins, built and
    # scored once per step, and must equal the same rollout run alone.
    together = _run(policy, n=8, greedy=True, seed=0)
    alone = _run(policy, n=1, greedy=True, seed=0)[0]
    for r in together:
        assert r.actions == alone.actions and r.smiles == alone.smiles
        np.testing.assert_array_equal(r.achieved, alone.achieved)
        np.testing.assert_array_equal(r.final_rtg, alone.final_rtg)


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_start_fragment_is_a_substructure(policy):
    frag = "c1ccccc1"
    res = _run(policy, n=40, seed=6, start=frag, batch_size=40)
    pattern = Chem.MolFromSmiles(frag)
    for r in res:
        assert Chem.MolFromSmiles(r.smiles).HasSubstructMatch(pattern), r.smiles


@pytest.mark.parametrize("frag", ["c1ccccc1", "c1ccncc1C", "C1CCNC1"])
@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_cached_equals_uncached(policy):
    import copy

    import torch

    from dt.model import DecisionTransformerModel

    config = copy.deepcopy(policy.model.config)
    torch.manual_seed(0)
    other = copy.copy(policy)
    other.model = DecisionTransformerModel(config).eval()
    a = _run(other, n=9, seed=11)
    b = _run(other, n=9, seed=11, use_cache=False)
    assert [r.actions for r in a] == [r.actions for r in b]


@pytest.mark.slow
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
        res = rollout(prior, np.zeros((7, 0)), GenerationConfig(seed=3, max_steps=30), scorer)
        again = rollout(prior, np.zeros((7, 0)), GenerationConfig(seed=3, max_steps=30), scorer)
    assert [r.smiles for r in res] == [r.smiles for r in again]
    assert all(Chem.MolFromSmiles(r.smiles) is not None for r in res if r.smiles)
    assert all(r.achieved.shape == (0,) for r in res)


def _build_in_lockstep(batch, objectives, grammar, smiles: str) -> int:
    """Every rollout of ``batch`` takes the actions of ``smiles``, scored as rollouts are
    (the final molecules too, for a final-only batch); returns the molecules scored."""
    rows = np.arange(len(batch.states))
    with Scorer(objectives) as scorer:
        for a in grammar.encode(smiles)[0]:
            edit = batch.apply(rows, np.full(len(rows), a), scorer)
            if edit is not None:
                batch.observe(edit)
        batch.finish_end(batch.submit_end(rows, scorer))
        return scorer.misses


def test_a_measured_objective_holds_its_return_to_go_while_a_computed_one_decrements(policy):
    # The bookkeeping of a model with objectives qed,column=pIC50: two lockstep rollouts (twins,
    # built and scored once) build phenol; qed is observed, pIC50 never is.
    from types import SimpleNamespace

    from dt.mdp.features import CHEM_FEATURES
    from dt.mdp.objectives import ObjectiveSet
    from dt.generate.rollout import _Batch

    objectives = ObjectiveSet.parse("qed,column=pIC50")
    batch = _Batch(SimpleNamespace(grammar=policy.grammar, objectives=objectives),
                   np.array([[0.8, 7.0], [0.6, 5.0]]))
    scored = _build_in_lockstep(batch, objectives, policy.grammar, "c1ccccc1O")
    assert batch.score_steps and scored > 1  # qed decrements: every step is scored
    qed = objectives.score_mol(Chem.MolFromSmiles("Oc1ccccc1"))[0]
    assert batch.rtg[:, 0] == pytest.approx([0.8 - qed, 0.6 - qed], abs=1e-9)  # decremented
    assert batch.rtg[:, 1].tolist() == [7.0, 5.0]  # held at the target
    assert np.isnan(batch.values[:, 1]).all()  # achieved: unmeasured
    slot = len(CHEM_FEATURES) + 1  # the state feature of pIC50: never observed, 0
    assert all(c[slot] == 0 and c[slot - 1] == pytest.approx(qed) for c in batch.chem)


@pytest.mark.parametrize("workers", [0, 1])
def test_rollouts_of_a_measured_only_model_hold_the_target_and_measure_nothing(policy, workers):
    import copy

    from dt.mdp.objectives import ObjectiveSet

    measured = copy.copy(policy)  # the tiny model's one return input, read as a measured value
    measured.objectives = ObjectiveSet.parse("column=pIC50")
    assert measured.measured_names == ["pIC50"] and policy.measured_names == []
    res = _run(measured, n=5, seed=3, workers=workers)
    assert any(r.steps > 3 for r in res)
    for r in res:
        assert r.final_rtg.tolist() == [0.8] and np.isnan(r.achieved).all()
    again = _run(measured, n=5, seed=3, workers=workers)
    assert [r.actions for r in again] == [r.actions for r in res]  # seeded


@pytest.mark.parametrize("workers", [0, 1])
def test_rollouts_of_a_terminal_reward_model_hold_the_target_and_score_the_result(policy,
                                                                                  workers):
    """A model trained with --rewards terminal: its R̂ is held at the target, as in its data,
    its objective's state feature reads 0, and the achieved value is the RDKit score."""
    import copy

    from rdkit.Chem import QED

    from dt.chem.molecules import to_mol
    from dt.mdp.features import CHEM_FEATURES
    from dt.mdp.objectives import ObjectiveSet
    from dt.generate.rollout import _Batch

    terminal = copy.copy(policy)
    terminal.objectives = ObjectiveSet.parse("qed").with_rewards("terminal")
    res = _run(terminal, n=5, seed=3, workers=workers)
    assert any(r.steps > 3 for r in res)
    for r in res:
        assert r.final_rtg.tolist() == [0.8]  # held
        if r.smiles:
            assert r.achieved[0] == pytest.approx(QED.qed(to_mol(r.smiles)), abs=1e-9)
    # the bookkeeping, as for a measured objective above: two rollouts build phenol
    from types import SimpleNamespace

    objectives = ObjectiveSet.parse("qed,logp").with_rewards("terminal")
    batch = _Batch(SimpleNamespace(grammar=policy.grammar, objectives=objectives),
                   np.array([[0.8, 2.0], [0.6, 1.0]]))
    scored = _build_in_lockstep(batch, objectives, policy.grammar, "c1ccccc1O")
    assert not batch.score_steps and scored == 1  # every R̂ held: phenol alone is scored
    assert batch.rtg.tolist() == [[0.8, 2.0], [0.6, 1.0]]  # held at the targets
    expect = objectives.score_mol(Chem.MolFromSmiles("Oc1ccccc1"))
    np.testing.assert_allclose(batch.values, np.tile(expect, (2, 1)))  # scored: achieved
    slot = len(CHEM_FEATURES)
    assert all(c[slot] == 0 and c[slot + 1] == 0 for c in batch.chem)  # features read 0


@pytest.mark.parametrize("spec,rewards,proxy,expect", [
    ("qed", "terminal", None, True),
    ("qed", "dense", None, False),
    ("qed,logp", ["terminal", "dense"], None, False),  # logP decrements
    ("qed,column=pIC50", "terminal", None, True),  # pIC50 held, no proxy
    ("qed,column=pIC50", "terminal", object(), False),  # a proxy predicts pIC50 each step
    ("column=pIC50", "terminal", None, False),  # nothing computable to score at all
])
def test_which_policies_score_their_final_molecules_only(spec, rewards, proxy, expect):
    from types import SimpleNamespace

    from dt.mdp.objectives import ObjectiveSet
    from dt.generate.rollout import scores_final_only

    objectives = ObjectiveSet.parse(spec).with_rewards(rewards)
    assert scores_final_only(SimpleNamespace(objectives=objectives, proxy=proxy)) is expect


@pytest.mark.parametrize("workers", [0, 1])
def test_final_only_scoring_gives_the_rollouts_of_scoring_every_step(policy, monkeypatch,
                                                                      workers):
    """A policy whose every R̂ is held scores its final molecules only: the same compounds,
    achieved values and returns as scoring every step, with fewer molecules scored."""
    import copy

    import dt.generate.rollout as sampling
    from dt.mdp.objectives import ObjectiveSet

    terminal = copy.copy(policy)
    terminal.objectives = ObjectiveSet.parse("qed").with_rewards("terminal")
    cfg = GenerationConfig(batch_size=8, max_steps=30, seed=4)
    targets = np.linspace(0.6, 0.9, 11)[:, None]

    def run():
        with Scorer(terminal.objectives, workers=workers) as scorer:
            return rollout(terminal, targets, cfg, scorer), scorer.misses

    fast, fast_scored = run()
    monkeypatch.setattr(sampling, "scores_final_only", lambda p: False)
    slow, slow_scored = run()
    assert fast_scored <= len(targets) < slow_scored
    assert [r.actions for r in fast] == [r.actions for r in slow]
    assert any(r.steps > 3 for r in fast)
    for a, b in zip(fast, slow):
        assert a.smiles == b.smiles and a.stopped == b.stopped
        np.testing.assert_allclose(a.achieved, b.achieved, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(a.final_rtg, b.final_rtg)


# ============================================================================================
# Known answers for the logit filters: _filter_logits (temperature, top-k, top-p) and _choose
# (inverse-CDF sampling). No model: hand-written logits, hand-computed softmax probabilities.
# ============================================================================================

import torch  # noqa: E402  (this section's own imports, kept with the section)

from dt.generate.rollout import _choose, _filter_logits  # noqa: E402

NEG = float("-inf")
# softmax([2, 1, 0, -1]) = e^x / (e^2 + e + 1 + e^-1) = e^x / 11.4752
SOFTMAX_2101 = [0.6439, 0.2369, 0.0871, 0.0321]


def _filtered(logits: list[list[float]], temperature: float = 1.0, **cfg) -> torch.Tensor:
    """_filter_logits on a literal [B, A] batch with GenerationConfig(**cfg)."""
    return _filter_logits(torch.tensor(logits), GenerationConfig(**cfg), temperature)


def _kept(row: torch.Tensor) -> list[int]:
    """Indices of a row's entries that survived the filter (not -inf)."""
    return torch.isfinite(row).nonzero().flatten().tolist()


def test_hand_computed_softmax_is_right():
    # Guards the literals below: if this fails, the expected sets in the top-p tests are wrong.
    probs = torch.tensor([[2.0, 1.0, 0.0, -1.0]]).softmax(-1)[0]
    assert probs.tolist() == pytest.approx(SOFTMAX_2101, abs=1e-4)
    assert sum(SOFTMAX_2101[:2]) == pytest.approx(0.8808, abs=1e-4)


def test_top_k_two_keeps_exactly_the_two_largest():
    out = _filtered([[2.0, 1.0, 0.0, -1.0]], top_k=2)
    assert out.shape == (1, 4)
    assert out[0].tolist() == [2.0, 1.0, NEG, NEG]  # kept logits are unchanged


def test_top_k_one_keeps_the_argmax_wherever_it_is():
    out = _filtered([[0.0, -1.0, 3.0, 1.0, 2.0]], top_k=1)
    assert out[0].tolist() == [NEG, NEG, 3.0, NEG, NEG]


@pytest.mark.parametrize("top_k", [0, 4, 9])  # off, = A, > A
def test_top_k_off_or_not_smaller_than_the_vocabulary_is_identity(top_k: int):
    logits = [[2.0, 1.0, 0.0, -1.0]]
    assert _filtered(logits, top_k=top_k).tolist() == logits


def test_top_k_keeps_every_tie_at_the_kth_value():
    # The cut is "strictly below the k-th largest": three logits tied at the top all stay.
    out = _filtered([[1.0, 1.0, 0.0, 1.0, -2.0]], top_k=2)
    assert _kept(out[0]) == [0, 1, 3]


@pytest.mark.parametrize("top_p,kept", [
    (0.5, [0]),  # mass before index 1 is 0.6439 > 0.5
    (0.7, [0, 1]),  # before index 2: 0.8808 > 0.7
    (0.9, [0, 1, 2]),  # before index 3: 0.9679 > 0.9
    (0.99, [0, 1, 2, 3]),  # 0.9679 <= 0.99: nothing dropped
    (0.01, [0]),  # the most likely token always stays
])
def test_top_p_keeps_the_smallest_prefix_reaching_p(top_p: float, kept: list[int]):
    out = _filtered([[2.0, 1.0, 0.0, -1.0]], top_p=top_p)
    assert _kept(out[0]) == kept
    assert out[0, kept].tolist() == [2.0, 1.0, 0.0, -1.0][:len(kept)]  # values untouched


def test_top_p_follows_probability_not_position():
    # The same logits shuffled: the kept set is scattered back to the original indices.
    out = _filtered([[0.0, -1.0, 2.0, 1.0]], top_p=0.7)
    assert out[0].tolist() == [NEG, NEG, 2.0, 1.0]


def test_top_p_one_is_identity():
    logits = [[2.0, 1.0, 0.0, -1.0], [NEG, 0.5, NEG, 0.25]]
    assert _filtered(logits, top_p=1.0).tolist() == logits


@pytest.mark.parametrize("temperature,scaled", [
    (1.0, [2.0, 1.0, 0.0, -1.0]),
    (2.0, [1.0, 0.5, 0.0, -0.5]),
    (0.5, [4.0, 2.0, 0.0, -2.0]),
    (0.0, [2e6, 1e6, 0.0, -1e6]),  # T=0 divides by 1e-6: finite, argmax kept (no inf/NaN)
])
def test_temperature_divides_the_logits(temperature: float, scaled: list[float]):
    out = _filtered([[2.0, 1.0, 0.0, -1.0]], temperature=temperature)
    assert out[0].tolist() == pytest.approx(scaled)


@pytest.mark.parametrize("temperature,kept", [
    # top_p = 0.85 on softmax(logits / T); masses before each index, hand-computed:
    (0.5, [0]),  # softmax([4, 2, 0, -2]) = [0.8650, 0.1171, ...]: 0.8650 > 0.85
    (1.0, [0, 1]),  # [0, 0.6439, 0.8808, ...]: index 2 has 0.8808 before it
    (2.0, [0, 1, 2]),  # softmax([1, .5, 0, -.5]) = [.4551, .2760, .1674, .1015]: 0.8985 > 0.85
])
def test_temperature_is_applied_before_top_p(temperature: float, kept: list[int]):
    out = _filtered([[2.0, 1.0, 0.0, -1.0]], temperature=temperature, top_p=0.85)
    assert _kept(out[0]) == kept


def test_top_p_is_taken_over_the_top_k_survivors():
    # top_k=3 renormalises over [2, 1, 0]: [0.6652, 0.2447, 0.0900], so 0.9100 lies before
    # index 2 and top_p=0.9 drops it; without top_k only 0.8808 lies before it and it stays.
    assert _kept(_filtered([[2.0, 1.0, 0.0, -1.0]], top_k=3, top_p=0.9)[0]) == [0, 1]
    assert _kept(_filtered([[2.0, 1.0, 0.0, -1.0]], top_p=0.9)[0]) == [0, 1, 2]


def test_illegal_entries_stay_illegal_and_do_not_count():
    logits = [[NEG, 2.0, 1.0, NEG, 0.0]]  # 3 legal of 5
    assert _kept(_filtered(logits, top_k=2)[0]) == [1, 2]
    # top_k larger than the legal count: the k-th value is -inf, only the illegal stay out
    out = _filtered(logits, top_k=4)
    assert _kept(out[0]) == [1, 2, 4] and not torch.isnan(out).any()
    # legal probabilities [0.6652, 0.2447, 0.0900] (as in the top-k test above)
    assert _kept(_filtered(logits, top_p=0.7)[0]) == [1, 2]
    assert _kept(_filtered(logits, top_p=0.95)[0]) == [1, 2, 4]
    assert _kept(_filtered(logits, temperature=3.0, top_k=5, top_p=0.999)[0]) == [1, 2, 4]


@pytest.mark.parametrize("cfg", [dict(top_k=1), dict(top_p=0.01), dict(top_k=1, top_p=0.01)])
def test_a_single_legal_action_always_survives(cfg: dict):
    out = _filtered([[NEG, NEG, -5.0, NEG, NEG]], **cfg)
    assert out[0].tolist() == [NEG, NEG, -5.0, NEG, NEG]


def test_batch_rows_are_filtered_independently():
    rows = [[2.0, 1.0, 0.0, -1.0, -3.0],
            [-1.0, 0.0, 1.0, 2.0, -3.0],
            [NEG, 0.0, NEG, 5.0, 4.9]]  # 3 rows x 5 actions: odd sizes
    out = _filtered(rows, top_k=2)
    assert out.shape == (3, 5)
    assert [_kept(r) for r in out] == [[0, 1], [2, 3], [3, 4]]
    both = _filtered(rows, top_k=3, top_p=0.8)
    for i, row in enumerate(rows):  # each row filtered alone gives the same answer
        assert torch.equal(both[i:i + 1], _filtered([row], top_k=3, top_p=0.8))


def test_filter_does_not_modify_its_input():
    logits = torch.tensor([[2.0, 1.0, 0.0, -1.0]])
    _filter_logits(logits, GenerationConfig(top_k=2, top_p=0.5), 2.0)
    assert logits.tolist() == [[2.0, 1.0, 0.0, -1.0]]


def test_choose_greedy_is_the_row_argmax():
    logits = torch.tensor([[0.0, 3.0, 1.0], [NEG, 0.0, 0.5], [9.0, NEG, NEG]])
    assert _choose(logits, torch.zeros(3), greedy=True).tolist() == [1, 2, 0]


def test_choose_inverts_the_cdf():
    # probabilities [0.5, 0.25, 0.25]: cdf [0.5, 0.75, 1.0]
    logits = torch.log(torch.tensor([[0.5, 0.25, 0.25]])).repeat(4, 1)
    u = torch.tensor([0.1, 0.49, 0.6, 0.9])
    assert _choose(logits, u, greedy=False).tolist() == [0, 0, 1, 2]


def test_choose_never_picks_a_filtered_entry():
    # probabilities [0, 0.5, 0, 0.5, 0]: a zero-probability index has the cdf of the one
    # before it, so the search lands on the legal one; u near 1 is clamped inside the row.
    logits = torch.tensor([[NEG, 0.0, NEG, 0.0, NEG]]).repeat(4, 1)
    u = torch.tensor([1e-6, 0.25, 0.75, 1.0 - 1e-7])
    assert _choose(logits, u, greedy=False).tolist() == [1, 1, 3, 3]


def test_choose_after_top_k_samples_only_the_top_k():
    filtered = _filtered([[2.0, 1.0, 0.0, -1.0]] * 5, top_k=2)
    u = torch.tensor([0.0001, 0.3, 0.6, 0.8, 0.9999])
    # over the two kept: [e^2, e] / (e^2 + e) = [0.7311, 0.2689]
    assert _choose(filtered, u, greedy=False).tolist() == [0, 0, 0, 1, 1]


def test_choose_u_zero_does_not_pick_an_illegal_first_entry():
    logits = torch.tensor([[NEG, 0.0, 0.0]])  # index 0 (STOP) illegal, as on the empty molecule
    assert _choose(logits, torch.zeros(1), greedy=False).tolist() == [1]



def test_the_screen_draws_hotter_and_unguided_unless_told(tiny_guided_model):
    # known answers for screen_sampling, then rollout applying it
    policy = Policy.load(tiny_guided_model)
    assert policy.surrogate is not None and policy.model.has_null_return
    policy.metadata["sampling"] = {**policy.metadata.get("sampling", {}),
                                   "temperature": 0.5, "guidance": 2.0}
    at = screen_sampling(policy, GenerationConfig(rerank=8))
    assert (at.temperature, at.guidance) == (0.7, 1.0)  # max(0.5, 0.7); the conditional policy
    told = screen_sampling(policy, GenerationConfig(rerank=8, temperature=0.4, guidance=3.0))
    assert (told.temperature, told.guidance) == (0.4, 3.0)  # what the user says stands
    off = screen_sampling(policy, GenerationConfig(rerank=1))
    assert (off.temperature, off.guidance) == (None, None)  # no screen: the calibrated ones
    own = screen_sampling(policy, GenerationConfig(rerank=8, screen_temperature=0.0,
                                                 screen_guidance=2.0))
    assert (own.temperature, own.guidance) == (0.5, 2.0)
    policy.metadata["sampling"]["temperature"] = 1.2  # calibrated hotter than 0.7: kept
    assert screen_sampling(policy, GenerationConfig(rerank=8)).temperature == 1.2
    policy.metadata["sampling"]["temperature"] = 0.5
    targets = np.array([[0.5], [0.7]])
    cfg = dict(rerank=3, max_steps=20, seed=2, screen_draws=1)
    with Scorer(policy.objectives) as scorer:
        default = rollout(policy, targets, GenerationConfig(**cfg), scorer)
        explicit = rollout(policy, targets, GenerationConfig(temperature=0.7, guidance=1.0, **cfg),
                           scorer)
        calibrated = rollout(policy, targets, GenerationConfig(temperature=0.5, guidance=2.0, **cfg),
                             scorer)
    assert [r.actions for r in default] == [r.actions for r in explicit]
    assert [r.actions for r in default] != [r.actions for r in calibrated]
    for bad, message in ((dict(screen_temperature=-1.0), "--screen_temperature must be"),
                         (dict(screen_guidance=float("nan")), "--screen_guidance must be")):
        with pytest.raises(SamplingError, match=message):
            check_config(GenerationConfig(**bad))


# ============================================================================================
# The edit MDP's failed-score rule (dt.mdp.step) in rollouts: a NaN score ends a rollout there.
# ============================================================================================


class _FailingScorer(Scorer):
    """A scorer that fails (NaN) on the molecules in ``bad``."""

    def __init__(self, objectives, bad, workers=0):
        super().__init__(objectives, workers=workers)
        self.bad = set(bad)

    def submit(self, mols, keys):
        pending = super().submit(mols, keys)
        out = pending.result()
        out[[k in self.bad for k in keys]] = np.nan
        from dt.mdp.step import ReadyScores

        return ReadyScores(out)


@pytest.mark.parametrize("workers", [0, 1])
def test_a_failed_score_ends_the_rollout_there_and_leaves_the_others_as_they_were(policy,
                                                                                  workers):
    from dt.mdp.step import NAN_SCORE

    cfg = GenerationConfig(batch_size=8, max_steps=30, seed=5)
    targets = np.full((8, 1), 0.8)
    with Scorer(policy.objectives) as scorer:
        normal = rollout(policy, targets, cfg, scorer)
    # fail on the third molecule the first long rollout passes through
    r0 = next(r for r in normal if r.steps > 6)
    state, path = policy.grammar.new_state(), []
    for a in r0.actions:
        if policy.grammar.apply(state, a):
            path.append((len(state.actions), state.smiles()))
    _, bad = path[2]
    with _FailingScorer(policy.objectives, {bad}, workers=workers) as scorer:
        failed = rollout(policy, targets, cfg, scorer)
    assert normal[0].ended is None
    hit = 0
    for a, b in zip(normal, failed):
        passes = any(policy.grammar.decode(a.actions[:t]) == bad
                     for t in range(1, len(a.actions) + 1))
        if not passes:  # untouched by the failure: the same rollout
            assert b.actions == a.actions and b.ended is None
            continue
        hit += 1
        assert b.ended == NAN_SCORE and not b.stopped  # ended there, neither stopped nor cut
        assert policy.grammar.decode(b.actions) == bad and np.isnan(b.achieved).all()
        assert b.actions == a.actions[:len(b.actions)]  # the same steps up to the failure
    assert hit >= 1
