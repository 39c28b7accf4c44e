"""Calibration: temperature and guidance, and the realism checks."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch

from dt.chem import metrics
from dt.generate.calibration import (_best, calibrate_checkpoint, calibrate_temperature,
                                     calibration_error, calibration_targets, choose_sampling,
                                     realism_checks, realism_reference)
from dt.chem.molecules import to_mol
from dt.generate.policy import Policy
from dt.generate.config import GenerationConfig
from dt.mdp.scorer import Scorer


def test_calibrate_checkpoint_saves_the_temperature(tiny_model, tmp_path):
    model = tmp_path / "m"
    shutil.copytree(tiny_model, model)
    targets = np.array([[0.6], [0.8], [0.7]])
    result = calibrate_checkpoint(model, targets, temperatures=(0.5, 1.0))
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
    # every candidate's realism checks are saved beside its error (here uniqueness only)
    assert set(sampling["calibration_checks"]) == set(sampling["calibration_mad"])
    assert sampling["calibration_reference"] is None
    assert all(set(c) == {"sa_mean", "pass_all", "uniqueness", "failed"}
               for c in sampling["calibration_checks"].values())
    with Scorer(policy.objectives) as scorer:
        err = calibration_error(policy, targets, GenerationConfig(temperature=0.5), scorer)
    assert err == pytest.approx(result["temperature"]["mad"][0.5])


def test_a_priors_calibration_chooses_nothing_and_drops_old_likelihoods(tiny_prior, tmp_path):
    """A checkpoint whose config records the validation likelihoods of the retired
    --reject_unlikely (as priors/moses does) loads, and a new calibration drops them."""
    model = tmp_path / "p"
    shutil.copytree(tiny_prior, model)
    config = json.loads((model / "config.json").read_text())
    config["metadata"]["sampling"].update(validation_min_step_loglik=[-3.2, -1.5],
                                          validation_illegal_steps=0)
    (model / "config.json").write_text(json.dumps(config))
    assert Policy.load(model).metadata["sampling"]["validation_min_step_loglik"]
    result = calibrate_checkpoint(model, np.zeros((2, 0)))
    assert result["temperature"] is None and result["guidance"] is None
    sampling = Policy.load(model).metadata["sampling"]
    assert sampling["temperature"] == 1.0  # a prior samples its own distribution
    assert "validation_min_step_loglik" not in sampling
    assert "validation_illegal_steps" not in sampling


def test_choose_sampling_is_for_the_conditional_policy_whatever_is_saved(
        tiny_guided_model, tmp_path):
    """The choice does not depend on a guidance weight already saved in the checkpoint, and
    the guidance sweep's w = 1 entry is the error at the chosen temperature with w = 1."""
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
        w1 = calibration_error(fresh, targets, GenerationConfig(temperature=t, seed=3,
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


# ----------------------------------------------------------------------------- realism checks


def test_realism_checks_known_answers():
    """Uniqueness, SA within 0.15 of the reference's (both ways) and a pass rate at most
    0.05 below it (a higher one is no fault)."""
    alert = "C=CC(=O)C"  # methyl vinyl ketone: a Michael acceptor, a Brenk alert
    assert not metrics.passes_filters(to_mol(alert)) and metrics.passes_filters(to_mol("CCO"))
    ethanol_sa = metrics.drift_profile(["CCO"], max_molecules=None)["sa_mean"]
    ok = realism_checks(["CCO"], None)
    assert ok["uniqueness"] == 1.0 and ok["pass_all"] == 1.0 and ok["failed"] == []
    assert realism_checks(["CCO", "OCC", "CCN"], None)["failed"] == ["uniqueness"]  # 2 of 3
    assert realism_checks(["", ""], None)["failed"] == ["uniqueness"]  # nothing valid
    ref = {"sa_mean": ethanol_sa, "pass_all": 1.0}
    assert realism_checks(["CCO"], ref)["failed"] == []
    assert realism_checks(["CCO"], {**ref, "sa_mean": ethanol_sa + 0.2})["failed"] == ["sa"]
    assert realism_checks(["CCO"], {**ref, "sa_mean": ethanol_sa - 0.2})["failed"] == ["sa"]
    assert realism_checks(["CCO"], {**ref, "sa_mean": ethanol_sa + 0.1})["failed"] == []
    half = realism_checks(["CCO", alert], {**ref, "sa_mean": math.nan})
    assert half["pass_all"] == 0.5 and half["failed"] == ["sa", "pains_brenk"]
    assert realism_checks(["CCO"], {**ref, "pass_all": 0.5})["failed"] == []  # above: fine
    assert realism_checks(["CCO", alert], {"sa_mean": half["sa_mean"],
                                           "pass_all": 0.55})["failed"] == []  # within 0.05


def test_realism_reference_is_the_molecules_nearest_the_targets():
    smiles = ["CCO", "c1ccccc1", "C=CC(=O)C"]
    returns = np.array([[0.1], [0.5], [0.9]])
    ref = realism_reference(smiles, returns, np.array([[0.45], [0.55], [0.85]]))
    assert ref["n"] == 3  # benzene twice, the Michael acceptor once
    assert ref["pass_all"] == pytest.approx(2 / 3)
    expected = metrics.drift_profile(["c1ccccc1", "c1ccccc1", "C=CC(=O)C"], max_molecules=None)
    assert ref["sa_mean"] == pytest.approx(expected["sa_mean"])
    assert realism_reference(smiles, returns, np.zeros((0, 1))) is None
    assert realism_reference(smiles, np.full((3, 1), np.nan), np.array([[0.5]])) is None


def test_best_prefers_fewer_failed_checks_then_the_lower_error():
    errors = {0.5: 0.10, 0.7: 0.20, 1.0: 0.15}
    assert _best(errors) == 0.5
    checks = {0.5: {"failed": ["uniqueness"]}, 0.7: {"failed": []},
              1.0: {"failed": ["sa", "pains_brenk"]}}
    assert _best(errors, checks) == 0.7
    checks[0.7]["failed"] = ["sa"]  # equal counts: the error decides
    assert _best(errors, checks) == 0.5
    assert _best({0.5: math.nan, 0.7: 0.3}) == 0.7  # an error that could not be measured


def test_calibrate_grid_skips_a_pair_that_fails_the_checks(monkeypatch):
    """Known answers with each pair's error and checks set by hand (no rollouts): a pair
    that fails a check loses to a worse-calibrated one that passes, fewer failures beat
    more, and the grid is extended above its highest temperature while that is the best."""
    import dt.generate.calibration as cal

    def fake(table):
        def point(policy, targets, cfg, scorer, reference=None):
            err, failed = table[(cfg.temperature, cfg.guidance)]
            return err, {"sa_mean": 2.0, "pass_all": 0.9, "uniqueness": 1.0, "failed": failed}
        return point
    table = {(0.5, 1.0): (0.30, []), (0.5, 2.0): (0.10, ["pains_brenk"]),
             (1.0, 1.0): (0.20, []), (1.0, 2.0): (0.05, ["sa", "pains_brenk"])}
    monkeypatch.setattr(cal, "sweep_point", fake(table))
    found = cal.calibrate_grid(None, np.zeros((1, 1)), (0.5, 1.0), (1.0, 2.0), extend=0,
                               scorer=object())
    assert found["best"] == (1.0, 1.0)  # 0.20, the lowest error of the pairs that pass
    assert found["points"][(0.5, 2.0)][0] == 0.10 and found["extended"] == 0
    table[(1.0, 1.0)] = (0.20, ["uniqueness"])  # now every pair fails something
    found = cal.calibrate_grid(None, np.zeros((1, 1)), (0.5, 1.0), (1.0, 2.0), extend=0,
                               scorer=object())
    assert found["best"] == (0.5, 1.0)  # the only one with no failure
    table[(0.5, 1.0)] = (0.30, ["sa"])  # one failure each, but (1.0, 2.0) has two
    assert cal.calibrate_grid(None, np.zeros((1, 1)), (0.5, 1.0), (1.0, 2.0), extend=0,
                              scorer=object())["best"] == (0.5, 2.0)  # 0.10 < 0.20, 0.30
    # extension: the best is at the highest temperature, so 1.3 and then 1.69 are tried
    ext = {(0.5, None): (0.3, []), (1.0, None): (0.2, []), (1.3, None): (0.1, []),
           (1.69, None): (0.05, ["sa"])}
    monkeypatch.setattr(cal, "sweep_point", fake(ext))
    found = cal.calibrate_grid(None, np.zeros((1, 1)), (0.5, 1.0), scorer=object())
    assert found["extended"] == 2 and set(found["points"]) == set(ext)
    assert found["best"] == (1.3, None) and not found["at_lower_edge"]  # 1.69 fails sa
    sweep = cal._temperature_sweep(found)
    assert sweep["best"] == 1.3 and sweep["mad"] == {0.5: 0.3, 1.0: 0.2, 1.3: 0.1, 1.69: 0.05}
    assert sweep["checks"][1.69]["failed"] == ["sa"]


def test_calibrate_temperature_records_the_checks_of_real_rollouts(tiny_model):
    """On a real model: a reference no rollout can meet (SA 100) fails every temperature's
    SA check without changing its rollouts, so the errors decide as without it."""
    policy = Policy.load(tiny_model)
    targets = np.array([[0.6], [0.8], [0.7], [0.65]])
    with Scorer(policy.objectives) as scorer:
        plain = calibrate_temperature(policy, targets, (0.5, 1.0), seed=2, scorer=scorer,
                                      extend=0)
        far = calibrate_temperature(policy, targets, (0.5, 1.0), seed=2, scorer=scorer,
                                    extend=0, reference={"sa_mean": 100.0, "pass_all": 0.0})
    assert set(far["checks"]) == {0.5, 1.0}
    assert all("sa" in c["failed"] for c in far["checks"].values())
    assert far["mad"] == plain["mad"]  # the same rollouts
    extra = {t: set(far["checks"][t]["failed"]) - {"sa"} for t in far["checks"]}
    assert extra == {t: set(c["failed"]) for t, c in plain["checks"].items()}  # sa added only


def test_temperature_and_guidance_are_chosen_together(tiny_guided_model):
    """Every (T, w) pair is measured; the chosen pair is the best of all of them (not the
    best w at the temperature chosen at w = 1), and both sweeps pass through it."""
    policy = Policy.load(tiny_guided_model)
    targets = np.array([[0.55], [0.7], [0.85], [0.6]])
    with Scorer(policy.objectives) as scorer:
        chosen = choose_sampling(policy, targets, temperatures=(0.5, 1.0), weights=(1.0, 4.0),
                                 seed=1, scorer=scorer)
        w4 = calibration_error(policy, targets, GenerationConfig(temperature=0.5, seed=1,
                                                               guidance=4.0), scorer)
    grid = {(p["temperature"], p["guidance"]): p for p in chosen["grid"]}
    temps = {t for t, _ in grid}
    assert {0.5, 1.0} <= temps and set(grid) == {(t, w) for t in temps for w in (1.0, 4.0)}
    assert grid[(0.5, 4.0)]["mad"] == pytest.approx(w4)  # each pair its own rollouts
    t, w = chosen["temperature"]["best"], chosen["guidance"]["best"]
    key = {k: (len(p["failed"]), p["mad"], k) for k, p in grid.items()}
    assert (t, w) == min(grid, key=key.get)
    assert chosen["guidance"]["mad"] == {v: grid[(t, v)]["mad"] for v in (1.0, 4.0)}
    assert chosen["temperature"]["mad"] == {v: grid[(v, w)]["mad"] for v in temps}


def test_a_run_killed_while_calibrating_is_refused_until_a_resume_finishes_it(
        tiny_model, tiny_dataset, tmp_path, monkeypatch):
    """kill -9 during train.py's calibration leaves config.json, weights and surrogate/: the
    checkpoint says its calibration started, so it is refused; re-running train.py with
    --resume_from_checkpoint last (here its two calls: train, then calibrate_on_data) goes on
    from the last checkpoint, trains no further step and finishes it."""
    from safetensors.torch import load_file

    from dt.data.dataset import load_trajectories
    from dt.generate import calibration
    from dt.generate.policy import CALIBRATION_FINISHED, SamplingError
    from dt.train.trainer import DTTrainingArguments, ModelArguments, last_checkpoint, train

    run = tmp_path / "run"
    shutil.copytree(tiny_model, run)
    data = load_trajectories(str(tiny_dataset))

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # the process ends here: nothing after it is written

    monkeypatch.setattr(calibration, "choose_sampling", killed)
    with pytest.raises(KeyboardInterrupt):
        calibration.calibrate_on_data(run, data, 3)
    monkeypatch.undo()
    with pytest.raises(SamplingError, match="stopped while calibrating.*--resume_from_checkpoint"):
        Policy.load(run)
    # the same arguments as the run's (conftest._train_tiny), resumed from its last checkpoint
    args = DTTrainingArguments(output_dir=str(run), max_steps=6, eval_steps=3, save_steps=3,
                               logging_steps=1, per_device_train_batch_size=16, seed=0,
                               disable_tqdm=True, report_to="none")
    result = train(data, ModelArguments(hidden_size=32, n_layer=2, n_head=2, init_from="none",
                                        return_dropout=0.0), args,
                   resume_from_checkpoint=last_checkpoint(run))
    assert result.steps == 6
    calibration.calibrate_on_data(run, data, 3)
    sampling = Policy.load(run).metadata["sampling"]
    assert sampling["calibration"] == CALIBRATION_FINISHED and sampling["calibrated"]
    before, after = load_file(tiny_model / "model.safetensors"), load_file(run / "model.safetensors")
    assert all(torch.equal(before[k], after[k]) for k in before)  # no step was trained again


def test_calibration_on_no_target_is_an_error(tiny_model, tiny_dataset):
    from dt.data.dataset import load_trajectories
    from dt.generate.calibration import calibrate_on_data

    with pytest.raises(ValueError, match="calibration needs at least 1 target, got -1"):
        calibrate_on_data(tiny_model, load_trajectories(str(tiny_dataset)), -1)
