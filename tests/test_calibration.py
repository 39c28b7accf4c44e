"""Calibration: validation likelihoods, the rejection threshold, temperature and guidance."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from dt.calibration import (calibrate_checkpoint, calibration_error, calibration_targets,
                            choose_sampling, loglik_threshold, molecule_logliks)
from dt.policy import Policy
from dt.sampling import SamplingConfig
from dt.scoring import Scorer


def test_molecule_logliks_known_answer_for_a_uniform_model(tiny_model):
    """A model whose logits are all equal gives each step -log(number of legal actions)."""
    policy = Policy.load(tiny_model)
    with torch.no_grad():
        policy.model.action_head.weight.zero_()
        policy.model.action_head.bias.zero_()
    g = policy.grammar
    smiles = ["CCO", "c1ccccc1"]
    with Scorer(policy.objectives) as scorer:
        ll = molecule_logliks(policy, smiles, scorer)
    for (total, worst), smi in zip(ll, smiles):
        state, steps = g.new_state(), []
        for a in g.encode(smi)[0]:
            steps.append(-np.log(g.legal_mask(state).sum()))
            g.apply(state, a)
        assert total == pytest.approx(sum(steps), abs=1e-4)
        assert worst == pytest.approx(min(steps), abs=1e-4)


def test_calibrate_checkpoint_saves_temperature_and_likelihoods(tiny_model, tmp_path):
    model = tmp_path / "m"
    shutil.copytree(tiny_model, model)
    targets = np.array([[0.6], [0.8], [0.7]])
    result = calibrate_checkpoint(model, targets, ["CCO", "CCN", "c1ccccc1O"],
                                  temperatures=(0.5, 1.0))
    policy = Policy.load(model)
    sampling = policy.metadata["sampling"]
    assert sampling["calibrated"] and sampling["temperature"] == result["temperature"]["best"]
    assert {"0.5", "1.0"} <= set(sampling["calibration_mad"])
    assert len(sampling["calibration_mad"]) == 2 + result["temperature"]["extended"]
    temp = result["temperature"]
    assert min(temp["mad"]) == 0.5  # never extended below the grid
    if temp["extended"]:  # the best was the highest: values above 1.0 were tried
        assert max(temp["mad"]) > 1.0
    assert temp["at_lower_edge"] == (temp["best"] == 0.5)
    assert result["guidance"] is None and "guidance" not in sampling  # no null return
    assert len(sampling["validation_min_step_loglik"]) == 3
    assert loglik_threshold(policy, 0.0) == min(sampling["validation_min_step_loglik"])
    with Scorer(policy.objectives) as scorer:
        err = calibration_error(policy, targets, SamplingConfig(temperature=0.5), scorer)
    assert err == pytest.approx(result["temperature"]["mad"][0.5])


def test_a_priors_calibration_records_only_likelihoods(tiny_prior, tmp_path):
    model = tmp_path / "p"
    shutil.copytree(tiny_prior, model)
    result = calibrate_checkpoint(model, np.zeros((2, 0)), ["CCO", "CCCN"])
    assert result["temperature"] is None and result["loglik"] == 2
    sampling = Policy.load(model).metadata["sampling"]
    assert sampling["temperature"] == 1.0  # a prior samples its own distribution


def test_choose_sampling_is_for_the_conditional_policy_whatever_is_saved(
        tiny_guided_model, tmp_path):
    """The temperature is chosen at w = 1 even when the checkpoint already has a guidance
    saved, and that sweep's best is the guidance sweep's w = 1 entry (known answer)."""
    saved = tmp_path / "saved"
    shutil.copytree(tiny_guided_model, saved)
    config = json.loads((saved / "config.json").read_text())
    config.setdefault("metadata", {}).setdefault("sampling", {})["guidance"] = 4.0
    (saved / "config.json").write_text(json.dumps(config))
    targets = np.array([[0.55], [0.7], [0.85], [0.6]])
    fresh, resaved = Policy.load(tiny_guided_model), Policy.load(saved)
    assert fresh.default_guidance is None and resaved.default_guidance == 4.0
    with Scorer(fresh.objectives) as scorer:
        a = choose_sampling(fresh, targets, temperatures=(0.5, 1.0), seed=3, scorer=scorer)
        b = choose_sampling(resaved, targets, temperatures=(0.5, 1.0), seed=3, scorer=scorer)
        t = a["temperature"]["best"]
        w1 = calibration_error(fresh, targets, SamplingConfig(temperature=t, seed=3,
                                                              guidance=1.0), scorer)
    # precondition: w = 4 samples differently, so a sweep at the saved w = 4 would differ
    assert a["guidance"]["mad"][4.0] != a["guidance"]["mad"][1.0]
    assert a == b
    assert set(a["guidance"]["mad"]) == {1.0, 2.0, 4.0}
    assert a["guidance"]["mad"][1.0] == pytest.approx(w1)


def test_calibrate_checkpoint_saves_the_guidance_weight(tiny_guided_model, tmp_path):
    model = tmp_path / "g"
    shutil.copytree(tiny_guided_model, model)
    result = calibrate_checkpoint(model, np.array([[0.6], [0.8]]), temperatures=(0.7,),
                                  weights=(1.0, 2.0))
    sampling = Policy.load(model).metadata["sampling"]
    assert sampling["guidance"] == result["guidance"]["best"] in (1.0, 2.0)
    assert set(sampling["guidance_mad"]) == {"1.0", "2.0"}


def test_calibration_targets_known_answers():
    one = np.arange(101, dtype=float)[:, None]  # p05 = 5, p95 = 95
    np.testing.assert_allclose(calibration_targets(one, 4)[:, 0], [5, 35, 65, 95])
    two = np.stack([np.arange(50.0), -np.arange(50.0)], 1)  # rows of real molecules
    picked = calibration_targets(two, 8, seed=1)
    assert picked.shape == (8, 2) and (picked[:, 1] == -picked[:, 0]).all()
    assert len({tuple(r) for r in picked}) == 8  # drawn without replacement
    np.testing.assert_array_equal(picked, calibration_targets(two, 8, seed=1))  # seeded
    assert calibration_targets(np.zeros((5, 0)), 3).shape == (3, 0)  # a prior
    assert calibration_targets(np.full((4, 2), np.nan), 3).shape == (0, 2)  # nothing complete
    assert calibration_targets(one, 0).shape == (0, 1)
