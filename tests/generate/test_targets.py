"""dt.generate.targets: the target levels of an evaluation sweep, on hand-made returns."""

from __future__ import annotations

import numpy as np
import pytest

from dt.data.dataset import Episodes, LoadedData
from dt.generate import evaluation, targets


def _episodes(returns, smiles=None) -> Episodes:
    """One-step episodes with the given final returns [N, K] (all that the sweeps read)."""
    r = np.asarray(returns, dtype=np.float32).reshape(len(returns), -1)
    n, k = r.shape
    return Episodes(np.zeros(n, dtype=np.int64), np.zeros((n, k), np.float32),
                    np.zeros((n, 1), np.float32), np.arange(n + 1, dtype=np.int64),
                    smiles or [f"C{i}" for i in range(n)], r)


def test_target_levels_sweep_one_objective_and_sample_several():
    one = LoadedData(None, _episodes(np.arange(101.0)), None)
    levels, how = targets.target_levels(one, 3, seed=0)
    np.testing.assert_allclose(levels, [[5.0], [50.0], [95.0]])
    assert how.startswith("3 values evenly from p05 to p95") and "(5 .. 95)" in how
    train = np.c_[np.arange(10.0), -np.arange(10.0)]
    val = np.array([[100.0, 1.0], [200.0, 2.0], [300.0, 3.0]])
    two = LoadedData(None, _episodes(train), _episodes(val))
    levels, how = targets.target_levels(two, 3, seed=0)
    np.testing.assert_array_equal(levels, val)  # every held-out row, sorted by the first
    assert "held-out validation" in how
    levels, how = targets.target_levels(LoadedData(None, _episodes(train), None), 2, seed=0)
    assert {tuple(r) for r in levels} <= {tuple(r) for r in train} and "training" in how


def test_sweep_samples_and_extrapolation_on_hand_numbers():
    returns = np.arange(101.0)[:, None]
    np.testing.assert_allclose(targets.target_sweep(returns, 3), [[5.0], [50.0], [95.0]])
    np.testing.assert_allclose(targets.target_sweep(returns, 1), [[50.0]])
    with pytest.raises(ValueError, match="at least one target"):
        targets.target_sweep(returns, 0)
    two = np.c_[np.arange(10.0), np.arange(10.0)[::-1]]
    picked = targets.sampled_targets(two, 4, seed=0)
    assert {tuple(r) for r in picked} <= {tuple(r) for r in two}
    assert (np.diff(picked[:, 0]) >= 0).all()  # sorted by the first objective
    np.testing.assert_array_equal(picked, targets.sampled_targets(two, 4, seed=0))
    assert targets.extrapolation_target(np.array([0.0, 10.0, np.nan]), False) == pytest.approx(11.0)
    assert targets.extrapolation_target(np.array([0.0, 10.0]), True) == pytest.approx(-1.0)


def test_the_targets_are_importable_from_evaluation_too():
    assert evaluation.target_levels is targets.target_levels
    assert evaluation.target_sweep is targets.target_sweep
    assert evaluation.sampled_targets is targets.sampled_targets
