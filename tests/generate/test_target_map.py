"""The target map: fitted on rollouts, inverted, saved, applied by the rollouts."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from dt.generate.calibration import MAP_MIN_Z, calibrate_checkpoint, map_grid
from dt.generate.policy import Policy, SamplingError
from dt.generate.config import GenerationConfig
from dt.generate.rollout import rollout
from dt.mdp.scorer import Scorer
from dt.generate.target_map import TargetMap, fit_target_map


def test_a_compressed_linear_response_is_inverted():
    """achieved = 0.2 + 0.5 c (a model that undershoots high targets): the map conditions
    on (t - 0.2) / 0.5 inside the range it measured, and clips at its ends."""
    c = np.linspace(0.0, 1.0, 400)[:, None]
    m = fit_target_map(c, 0.2 + 0.5 * c)
    assert m is not None and len(m.conditioned[0]) == 16
    t = np.array([[0.3], [0.5], [0.65]])
    assert m(t)[:, 0] == pytest.approx((t[:, 0] - 0.2) / 0.5, abs=1e-9)
    low, high = m(np.array([[0.0], [2.0]]))[:, 0]
    assert low == pytest.approx(m.conditioned[0][0]) and high == pytest.approx(m.conditioned[0][-1])


def test_violators_are_pooled_and_a_flat_response_gets_no_map():
    # bin means 0, 1, 0.5, 2 (8 rollouts each): the middle two pool to 0.75
    c = np.repeat(np.arange(4.0), 8)[:, None]
    a = np.repeat([0.0, 1.0, 0.5, 2.0], 8)[:, None]
    m = fit_target_map(c, a, bins=4)
    assert m.achieved[0] == pytest.approx((0.0, 0.75, 2.0))
    assert m.conditioned[0] == pytest.approx((0.0, 1.5, 3.0))
    assert fit_target_map(c, np.full_like(a, 0.7)) is None  # conditioning does nothing
    assert fit_target_map(c[:8], a[:8]) is None  # too few rollouts for two bins


def test_an_objective_without_knots_passes_through_and_nan_stays():
    c = np.linspace(0, 1, 64)
    m = fit_target_map(np.c_[c, c], np.c_[0.5 * c, np.full(64, np.nan)])  # second unscored
    assert m.conditioned[1] == ()
    out = m(np.array([[0.25, 7.0], [np.nan, np.nan]]))
    assert out[0] == pytest.approx([0.5, 7.0], abs=1e-9)
    assert np.isnan(out[1]).all()


def test_json_round_trip_and_corrupt_records():
    m = fit_target_map(np.linspace(0, 1, 64)[:, None], np.linspace(0.3, 0.6, 64)[:, None])
    again = TargetMap.from_json(json.loads(json.dumps(m.to_json())), 1)
    t = np.array([[0.4], [0.55]])
    assert again(t) == pytest.approx(m(t), abs=1e-5)
    with pytest.raises(ValueError, match="objective"):
        TargetMap.from_json(m.to_json(), 2)
    with pytest.raises(ValueError, match="increase"):
        TargetMap.from_json({"conditioned": [[0.0, 0.0]], "achieved": [[0.1, 0.2]]}, 1)


def test_map_grid_is_wider_than_the_calibration_targets():
    returns = np.random.default_rng(0).uniform(0, 1, (1000, 1))
    grid = map_grid(returns, 50)
    assert grid[0, 0] == pytest.approx(np.percentile(returns, 1))
    assert grid[-1, 0] == pytest.approx(np.percentile(returns, 99.5))
    assert map_grid(np.full((5, 1), np.nan), 10).shape == (0, 1)
    assert map_grid(returns, 0).shape == (0, 1)


def _with_map(model, tmp_path, record) -> Path:
    path = tmp_path / "m"
    shutil.copytree(model, path)
    config = json.loads((path / "config.json").read_text())
    config["metadata"].setdefault("sampling", {})["target_map"] = record
    (path / "config.json").write_text(json.dumps(config))
    return path


def test_rollouts_condition_on_the_mapped_return_and_report_the_target(tiny_model, tmp_path):
    # condition on 0.2 + 2 (t - 0.4) for t in [0.4, 0.8]
    record = {"conditioned": [[0.2, 1.0]], "achieved": [[0.4, 0.8]]}
    policy = Policy.load(_with_map(tiny_model, tmp_path, record))
    targets = np.array([[0.5], [0.7]])
    with Scorer(policy.objectives) as scorer:
        mapped = rollout(policy, targets, GenerationConfig(seed=1, max_steps=6), scorer)
        plain = rollout(policy, targets, GenerationConfig(seed=1, max_steps=6, target_map=False),
                        scorer)
        direct = rollout(policy, np.array([[0.4], [0.8]]),
                         GenerationConfig(seed=1, max_steps=6, target_map=False), scorer)
    assert [r.target[0] for r in mapped] == [0.5, 0.7]
    assert [r.conditioned[0] for r in mapped] == pytest.approx([0.4, 0.8])
    assert all(r.conditioned is None for r in plain)
    # conditioning through the map is conditioning on the mapped value itself
    assert [r.smiles for r in mapped] == [r.smiles for r in direct]


def test_a_corrupt_map_is_a_one_line_error_at_load(tiny_model, tmp_path):
    path = _with_map(tiny_model, tmp_path, {"conditioned": [[1.0, 0.5]], "achieved": [[0, 1]]})
    with pytest.raises(SamplingError, match="corrupt target map"):
        Policy.load(path)


def test_calibration_keeps_a_map_only_when_the_paired_test_says_so(tiny_model, tmp_path):
    model = tmp_path / "cal"
    shutil.copytree(tiny_model, model)
    targets = np.linspace(0.5, 0.85, 16)[:, None]
    grid = np.linspace(0.3, 0.95, 64)[:, None]
    result = calibrate_checkpoint(model, targets, temperatures=(1.0,), grid=grid)
    fit = result["target_map"]
    sampling = Policy.load(model).metadata["sampling"]
    assert sampling["target_map_mad"]["off"] == pytest.approx(fit["baseline"])
    temp = result["temperature"]
    assert fit["baseline"] == pytest.approx(temp["mad"][temp["best"]])
    assert sampling["target_map_mad"]["z"] == pytest.approx(fit["z"])
    kept = fit["z"] is not None and fit["z"] > MAP_MIN_Z
    assert (fit["map"] is not None) == kept == ("target_map" in sampling)
    if kept:
        assert fit["mad"] < fit["baseline"]
    # recalibrating without a grid drops a saved map: it belonged to the old temperature
    # and guidance
    stale = _with_map(model, tmp_path / "stale",
                      {"conditioned": [[0.2, 1.0]], "achieved": [[0.4, 0.8]]})
    assert Policy.load(stale).target_map is not None
    calibrate_checkpoint(stale, targets, temperatures=(1.0,))
    assert "target_map" not in Policy.load(stale).metadata["sampling"]


def test_the_keep_rule_is_a_paired_test():
    from dt.generate.calibration import paired_z

    rng = np.random.default_rng(0)
    before = rng.uniform(0, 1, (256, 1))
    # the same errors shifted by 0.05: a clear improvement, far above the threshold
    assert paired_z(before, before - 0.05) > 100
    # an improvement of 0.003 mean with noise of sd 0.1 per target: not kept
    noisy = before - 0.003 + rng.normal(0, 0.1, (256, 1))
    assert paired_z(before, noisy) < MAP_MIN_Z
    # known answer: differences 1, 2, 3 -> mean 2, sd 1, se 1/sqrt(3)
    z = paired_z(np.array([[1.0], [2.0], [3.0]]), np.zeros((3, 1)))
    assert z == pytest.approx(2 * np.sqrt(3))
    assert paired_z(np.array([[1.0]]), np.array([[0.0]])) is None
    # NaN rows are skipped; a row mean skips NaN entries
    z2 = paired_z(np.array([[1.0, np.nan], [2.0, 2.0], [3.0, 3.0], [np.nan, np.nan]]),
                  np.zeros((4, 2)))
    assert z2 == pytest.approx(z)
