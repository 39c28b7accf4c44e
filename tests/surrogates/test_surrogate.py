"""The surrogate screen: the choice rule by known answers, the fit on a dataset, the files, and
``rollout(..., rerank=k)`` keeping each row's candidate predicted nearest its target, a
molecule no earlier row kept where it has one."""

from __future__ import annotations

import numpy as np
import pytest

from dt.data.limits import screen_tier
from dt.data.dataset import load_trajectories
from dt.generate.policy import Policy, SamplingError
from dt.surrogates.kernel import KernelSurrogate
from dt.mdp.proxy import ProxyError, fit_proxy, smiles_fingerprints
from dt.generate.config import GenerationConfig
from dt.generate.config import DEFAULT_SCREEN_UNCERTAINTY
from dt.generate.rollout import check_config, rollout
from dt.mdp.scorer import Scorer
from dt.surrogates.surrogate import (SURROGATE_DIR, choose, expected_squared_distance, fit_surrogate,
                          load_surrogate, predicted_distance, save_surrogate)


def test_choose_known_answers():
    # two groups of three candidates, one objective with sd 0.1
    pred = np.array([[0.50], [0.72], [0.69],    # target 0.7: 0.69 is nearest (0.01)
                     [np.nan], [0.95], [0.95]])  # target 0.9: not a molecule never; a tie
    keep = choose(pred, np.array([[0.7], [0.9]]), np.array([0.1]), 3)
    assert keep.tolist() == [2, 4]  # the first of the tied candidates
    assert choose(np.zeros((0, 1)), np.zeros((0, 1)), np.array([0.1]), 3).tolist() == []


def test_choose_keeps_a_molecule_once_where_it_can():
    # four groups of two candidates for target 0.7, sd 0.1; A is always predicted on target
    pred = np.array([[0.70], [0.60],      # A, B: A
                     [0.70], [0.65],      # A again, C: A is kept, so C
                     [0.70], [0.70],      # A, A: no other candidate, so A (the first)
                     [np.nan], [0.90]])   # no molecule, B: B, never the non-molecule
    smiles = ["A", "B", "A", "C", "A", "A", "", "B"]
    targets, sd = np.full((4, 1), 0.7), np.array([0.1])
    assert choose(pred, targets, sd, 2, smiles).tolist() == [0, 3, 4, 7]
    assert choose(pred, targets, sd, 2).tolist() == [0, 2, 4, 7]  # without SMILES: nearest
    # molecules kept before this call (an earlier round's) are avoided the same way
    assert choose(pred, targets, sd, 2, smiles, taken={"A"}).tolist() == [1, 3, 4, 7]
    with pytest.raises(ValueError, match="7 SMILES for 8 candidates"):
        choose(pred, targets, sd, 2, smiles[:7])


def test_choose_prefers_the_lowest_tier_then_the_nearest():
    # two groups of three for target 0.7, sd 0.1; tiers by name: A* 0, B* 1, C* 2
    pred = np.array([[0.70], [0.60], [0.50],     # C1 (2), B1 (1), A1 (0): A1, the only 0
                     [0.70], [0.65], [np.nan]])  # C2 (2), B2 (1), no molecule: B2
    smiles = ["C1", "B1", "A1", "C2", "B2", ""]
    calls = []

    def tier(s):
        calls.append(s)
        return {"A": 0, "B": 1, "C": 2}[s[0]]
    targets, sd = np.full((2, 1), 0.7), np.array([0.1])
    assert choose(pred, targets, sd, 3, smiles, tier=tier).tolist() == [2, 4]
    assert calls == ["C1", "B1", "A1", "C2", "B2"]  # nearest first; never the non-molecule
    calls.clear()
    # a tier 0 nearest: nothing further is asked
    assert choose(pred[:3], targets[:1], sd, 3, ["A1", "B1", "C1"], tier=tier).tolist() == [0]
    assert calls == ["A1"]
    # kept molecules still come first: A1 taken before, so B1
    assert choose(pred[:3], targets[:1], sd, 3, smiles[:3], taken={"A1"}, tier=tier).tolist() \
        == [1]
    with pytest.raises(ValueError, match="a tier needs the candidates' SMILES"):
        choose(pred, targets, sd, 3, tier=tier)


def test_choose_weighs_objectives_by_their_sd():
    # target (logp 2, tpsa 60); sd 1 and 20: candidate 0 is 0.5 sd off in logP only, candidate
    # 1 is 10 units off in TPSA only (0.5 sd) plus 0.1 in logP: candidate 0 wins
    pred = np.array([[2.5, 60.0], [2.1, 70.0]])
    assert choose(pred, np.array([[2.0, 60.0]]), np.array([1.0, 20.0]), 2).tolist() == [0]
    # with TPSA's sd 100, ten units of TPSA are only 0.1 sd: candidate 1 wins
    assert choose(pred, np.array([[2.0, 60.0]]), np.array([1.0, 100.0]), 2).tolist() == [1]


def test_fit_on_a_dataset_predicts_its_objective(tiny_dataset, tiny_prior_dataset):
    data = load_trajectories(str(tiny_dataset))
    surrogate = fit_surrogate(data, ["qed"])
    assert surrogate is not None and surrogate.names == ["qed"]
    assert surrogate.info["training_molecules"] == len(data.train.smiles)
    assert surrogate.validation["molecules"] == len(data.validation.smiles)
    pred, _ = surrogate.predict(["CCO", "not a smiles"])
    assert np.isfinite(pred[0, 0]) and np.isnan(pred[1, 0])
    # the kernel ridge on its training molecules: their own values nearer than the mean
    y = data.train.returns[:, 0]
    fit = surrogate.predict(data.train.smiles)[0][:, 0]
    assert np.abs(fit - y).mean() < np.abs(y - y.mean()).mean()
    # a prior's dataset has nothing to predict
    assert fit_surrogate(load_trajectories(str(tiny_prior_dataset)), []) is None


def test_files_round_trip_and_removal(tiny_dataset, tmp_path):
    surrogate = fit_surrogate(load_trajectories(str(tiny_dataset)), ["qed"])
    save_surrogate(surrogate, tmp_path)
    again = load_surrogate(tmp_path)
    pred = surrogate.predict(["CCO", "c1ccccc1O"])[0]
    assert np.allclose(again.predict(["CCO", "c1ccccc1O"])[0], pred)
    (tmp_path / SURROGATE_DIR / "surrogate.safetensors").write_bytes(b"garbage")
    with pytest.raises(ProxyError, match="corrupted"):
        load_surrogate(tmp_path)
    save_surrogate(None, tmp_path)  # a model without one: an earlier one is removed
    assert load_surrogate(tmp_path) is None


def test_a_surrogate_an_older_molDT_wrote_is_one_line_naming_train_py(tiny_dataset,
                                                                        tmp_path):
    import json

    from dt.surrogates.kernel import CONFIG

    data = load_trajectories(str(tiny_dataset))
    model_dir = tmp_path / "model"
    command = f"python train.py --dataset DATASET --output_dir {model_dir}"
    # the ridge ensemble of dt.mdp.proxy, which models held in surrogate/ before the kernel
    fps, _ = smiles_fingerprints(data.train.smiles)
    val_fps, _ = smiles_fingerprints(data.validation.smiles)
    fit_proxy(fps, data.train.returns, ["qed"], val_fps,
              data.validation.returns).save(model_dir / SURROGATE_DIR)
    with pytest.raises(ProxyError, match="older molDT \\(the ridge-ensemble surrogate\\)") as err:
        load_surrogate(model_dir)
    assert command in str(err.value) and "\n" not in str(err.value)
    # a kernel surrogate saved into that directory replaces it whole
    save_surrogate(fit_surrogate(data, ["qed"]), model_dir)
    assert isinstance(load_surrogate(model_dir), KernelSurrogate)
    assert not (model_dir / SURROGATE_DIR / "proxy.json").exists()
    # the kernel surrogate of format 1 (before the descriptors)
    path = model_dir / SURROGATE_DIR / CONFIG
    path.write_text(json.dumps({**json.loads(path.read_text()), "version": 1}))
    with pytest.raises(ProxyError, match="older molDT \\(format 1\\)") as err:
        load_surrogate(model_dir)
    assert command in str(err.value) and "\n" not in str(err.value)
    assert str(err.value).startswith(f"{model_dir / SURROGATE_DIR} was written by")


def test_training_saves_a_surrogate(tiny_model):
    policy = Policy.load(tiny_model)
    assert isinstance(policy.surrogate, KernelSurrogate) and policy.surrogate.names == ["qed"]
    assert policy.metadata["surrogate"]["objectives"] == ["qed"]


def test_rerank_keeps_each_rows_candidate_nearest_its_target(tiny_model):
    policy = Policy.load(tiny_model)
    targets = np.array([[0.4], [0.6], [0.8]])
    cfg = dict(batch_size=64, max_steps=30, seed=3)
    with Scorer(policy.objectives) as scorer:
        kept = rollout(policy, targets, GenerationConfig(rerank=4, screen_prefers="none",
                                                       screen_draws=1, screen_uncertainty=0,
                                                       **cfg), scorer)
        # the same seed and batch on the repeated targets draws the very same candidates
        cands = rollout(policy, np.repeat(targets, 4, axis=0), GenerationConfig(**cfg), scorer)
    pred = policy.surrogate.predict([r.smiles for r in cands])[0][:, 0]
    assert len(kept) == 3
    taken: set[str] = set()
    for i, r in enumerate(kept):
        group = range(4 * i, 4 * i + 4)
        dist = [abs(pred[j] - targets[i, 0]) if np.isfinite(pred[j]) else np.inf for j in group]
        # the nearest candidate whose molecule no earlier row kept (else the nearest)
        ranked = [4 * i + int(j) for j in np.argsort(dist, kind="stable")]
        free = [j for j in ranked if np.isfinite(pred[j]) and cands[j].smiles not in taken]
        best = free[0] if free else ranked[0]
        taken.add(cands[best].smiles)
        assert r.actions == cands[best].actions
        assert r.predicted[0] == pytest.approx(pred[best])
        assert r.target[0] == targets[i, 0]


def test_rerank_keeps_distinct_compounds_where_the_candidates_allow(tiny_model):
    # short rollouts at one target repeat molecules often: the nearest candidate alone would
    # keep one twice, the screen keeps each molecule once while a group offers another
    policy = Policy.load(tiny_model)
    targets = np.full((16, 1), 0.6)
    cfg = dict(batch_size=64, max_steps=2, seed=0)
    cfg["screen_prefers"] = "none"  # the distance alone
    cfg["screen_uncertainty"] = 0.0  # of the predictions alone
    with Scorer(policy.objectives) as scorer:
        kept = rollout(policy, targets, GenerationConfig(rerank=4, screen_draws=1, **cfg), scorer)
        cands = rollout(policy, np.repeat(targets, 4, axis=0), GenerationConfig(**cfg), scorer)
        # a later round of the same draw, told what the first kept
        later = rollout(policy, targets, GenerationConfig(rerank=4, screen_draws=1, **cfg),
                        scorer, exclude={kept[0].smiles})
    smiles = [r.smiles for r in cands]
    pred = policy.surrogate.predict(smiles)[0]
    nearest = [smiles[i] for i in choose(pred, targets, policy.surrogate.std, 4)]
    assert len(set(nearest)) < len(nearest)  # the case this test is about occurs
    distinct = choose(pred, targets, policy.surrogate.std, 4, smiles)
    assert [r.smiles for r in kept] == [smiles[i] for i in distinct]
    assert len({r.smiles for r in kept}) > len(set(nearest))
    taken = choose(pred, targets, policy.surrogate.std, 4, smiles, {kept[0].smiles})
    assert [r.smiles for r in later] == [smiles[i] for i in taken]
    assert later[0].smiles != kept[0].smiles  # its group had another candidate


def test_rerank_prefers_candidates_within_the_corpus_then_new_ones(tiny_model):
    # the default preferences: each row keeps its nearest candidate of the lowest tier
    policy = Policy.load(tiny_model)
    assert policy.metadata["corpus_alerts"]["molecules"] > 0  # train.py recorded them
    targets = np.full((12, 1), 0.6)
    cfg = dict(batch_size=64, max_steps=30, seed=1)
    with Scorer(policy.objectives) as scorer:
        kept = rollout(policy, targets, GenerationConfig(rerank=4, screen_draws=1,
                                                       screen_uncertainty=0, **cfg), scorer)
        cands = rollout(policy, np.repeat(targets, 4, axis=0), GenerationConfig(**cfg), scorer)
    smiles = [r.smiles for r in cands]
    tier = screen_tier(("limits", "novel"), policy.limits, policy.training)
    tiers = [tier(s) if s else 9 for s in smiles]
    assert len(set(tiers)) > 1  # the candidates differ in tier: the case the test is about
    pred = policy.surrogate.predict(smiles)[0]
    want = choose(pred, targets, policy.surrogate.std, 4, smiles, tier=tier)
    assert [r.smiles for r in kept] == [smiles[i] for i in want]
    nearest = choose(pred, targets, policy.surrogate.std, 4, smiles)
    assert sum(tiers[i] for i in want) < sum(tiers[i] for i in nearest)
    with pytest.raises(SamplingError, match="--screen_prefers: unknown rings"):
        check_config(GenerationConfig(screen_prefers="limits,rings"))


def test_rerank_needs_a_surrogate_and_k_at_least_one(tiny_model):
    with pytest.raises(SamplingError, match="--rerank must be at least 1"):
        check_config(GenerationConfig(rerank=0))
    policy = Policy.load(tiny_model)
    policy.surrogate = None
    with Scorer(policy.objectives) as scorer, pytest.raises(SamplingError, match="surrogate"):
        rollout(policy, np.array([[0.5]]), GenerationConfig(rerank=2, max_steps=5), scorer)


def test_the_screen_draws_again_for_rows_predicted_far_from_their_target(tiny_model):
    # k 4; a row whose kept candidate is predicted farther than the tolerance draws 4 more,
    # and every row chooses again from all it drew
    policy = Policy.load(tiny_model)
    targets = np.array([[0.3], [0.5], [0.6], [0.7], [0.8], [0.9]])
    n, scale = len(targets), policy.surrogate.std
    cfg = dict(max_steps=30, seed=5, screen_prefers="none")
    with Scorer(policy.objectives) as scorer:
        one = rollout(policy, targets, GenerationConfig(rerank=4, screen_draws=1, batch_size=4 * n,
                                                      **cfg), scorer)
        first = np.array([predicted_distance(r.predicted, t, scale) for r, t in zip(one, targets)])
        tol = float(np.median(first))  # some rows near enough, some not
        far = first > tol
        assert 0 < far.sum() < n
        again = rollout(policy, targets, GenerationConfig(rerank=4, screen_draws=2,
                                                        screen_tolerance=tol,
                                                        batch_size=4 * n, **cfg), scorer)
        # the same candidates: the first draw is one batch, the far rows' draw the next
        rows = np.concatenate([np.repeat(targets, 4, axis=0), np.repeat(targets[far], 4, axis=0)])
        cands = rollout(policy, rows, GenerationConfig(batch_size=4 * n, **cfg), scorer)
        never = rollout(policy, targets, GenerationConfig(rerank=4, screen_tolerance=float("inf"),
                                                        batch_size=4 * n, **cfg), scorer)
    assert [r.candidates for r in one] == [4] * n
    assert [r.candidates for r in again] == [8 if f else 4 for f in far]
    assert [r.smiles for r in never] == [r.smiles for r in one]  # inf: one draw
    # the pool padded to 8 a row: row i's first 4, then its second 4 where it drew again
    pool = np.full((n, 8), -1)
    pool[:, :4] = np.arange(4 * n).reshape(n, 4)
    pool[far, 4:] = 4 * n + np.arange(4 * far.sum()).reshape(-1, 4)
    smiles = [cands[j].smiles if j >= 0 else "" for j in pool.ravel()]
    pred, sd = policy.surrogate.predict(smiles)  # NaN for the padding ""
    want = choose(pred, targets, scale, 8, smiles, spread=sd,
                  uncertainty=DEFAULT_SCREEN_UNCERTAINTY)  # the screen's default weight
    assert [r.smiles for r in again] == [smiles[i] for i in want]
    got = np.array([predicted_distance(r.predicted, t, scale) for r, t in zip(again, targets)])
    assert (got[far] < first[far]).any()  # the case the screen's second draw is for
    # the distance: root of the summed squares in sd units, inf for no molecule
    assert predicted_distance(np.array([[3.0, 8.0], [np.nan, 0.0]]), np.zeros(2),
                              np.array([1.0, 2.0])).tolist() == [5.0, np.inf]
    with pytest.raises(SamplingError, match="--screen_tolerance must be a number >= 0"):
        check_config(GenerationConfig(screen_tolerance=float("nan")))
    with pytest.raises(SamplingError, match="--screen_draws must be at least 1"):
        check_config(GenerationConfig(screen_draws=0))


def test_the_screen_weighs_the_surrogates_uncertainty(tiny_model):
    # known answers: target 0.7, sd 0.1; A is predicted on target but uncertain, B a little
    # off but nearly certain
    pred, spread = np.array([[0.70], [0.75]]), np.array([[0.2], [0.01]])
    target, sd = np.array([[0.7]]), np.array([0.1])
    assert expected_squared_distance(pred, target, sd, spread).tolist() == pytest.approx(
        [4.0, 0.26])  # (0/0.1)² + (0.2/0.1)², (0.05/0.1)² + (0.01/0.1)²
    assert expected_squared_distance(pred, target, sd, spread, 0.5).tolist() == pytest.approx(
        [2.0, 0.255])
    assert expected_squared_distance(pred, target, sd, np.full((2, 1), np.nan)).tolist() \
        == pytest.approx([0.0, 0.25])  # no spread known: the predictions alone
    assert expected_squared_distance(np.array([[np.nan]]), target, sd, np.array([[0.1]])
                                     ).tolist() == [np.inf]
    assert choose(pred, target, sd, 2, spread=spread, uncertainty=0).tolist() == [0]
    assert choose(pred, target, sd, 2, spread=spread).tolist() == [1]
    assert choose(pred, target, sd, 2, ["A", "B"], spread=spread).tolist() == [1]
    # the screen ranks by the surrogate's own spread at the configured weight
    policy = Policy.load(tiny_model)
    targets = np.array([[0.4], [0.6], [0.8]])
    cfg = dict(batch_size=64, max_steps=30, seed=5)
    screened = dict(rerank=4, screen_prefers="none", screen_draws=1)
    with Scorer(policy.objectives) as scorer:
        # the same seed and batch on the repeated targets draws the very same candidates
        cands = rollout(policy, np.repeat(targets, 4, axis=0), GenerationConfig(**cfg), scorer)
        kept = {u: rollout(policy, targets, GenerationConfig(screen_uncertainty=u, **screened,
                                                           **cfg), scorer) for u in (0.0, 4.0)}
    smiles = [r.smiles for r in cands]
    p, s = policy.surrogate.predict(smiles)
    assert np.isfinite(s[np.isfinite(p[:, 0])]).all() and (s[np.isfinite(p[:, 0])] >= 0).all()
    for u, rows in kept.items():
        want = choose(p, targets, policy.surrogate.std, 4, smiles, spread=s, uncertainty=u)
        assert [r.smiles for r in rows] == [smiles[i] for i in want]
        for r, i in zip(rows, want):  # each kept compound carries its own spread
            assert r.predicted_sd.shape == (1,) and r.predicted_sd[0] == pytest.approx(s[i, 0])
    assert [r.smiles for r in kept[0.0]] != [r.smiles for r in kept[4.0]]  # the weight matters
    with pytest.raises(SamplingError, match="--screen_uncertainty must be a number >= 0"):
        check_config(GenerationConfig(screen_uncertainty=-1))
