"""Known-answer tests for dt/chem/return_calibration.py."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy import stats

from dt.chem.return_calibration import calibration, calibration_table, spearman


def test_calibration_known_mad_and_spearman():
    got = calibration(np.array([1, 2, 3, 4.0]), np.array([1.5, 2, 2.5, 5]), tolerance=0.5)
    assert got["mad"] == pytest.approx(0.5)
    assert got["spearman"] == pytest.approx(1.0)
    assert got["within_tol"] == pytest.approx(0.75)
    assert (got["n"], got["n_nan"]) == (4, 0)


def test_calibration_reversed_is_minus_one():
    got = calibration(np.array([1, 2, 3, 4.0]), np.array([8, 6, 4, 2.0]), tolerance=0.0)
    assert got["spearman"] == pytest.approx(-1.0)
    assert got["mad"] == pytest.approx((7 + 4 + 1 + 2) / 4)
    assert got["within_tol"] == 0.0


def test_spearman_with_ties_hand_computed():
    # ranks: x -> [1.5, 1.5, 3, 4], y -> [1, 2.5, 2.5, 4]; centred at 2.5:
    # x' = [-1, -1, .5, 1.5], y' = [-1.5, 0, 0, 1.5]; x'.y' = 3.75, |x'|^2 = |y'|^2 = 4.5
    x, y = np.array([1, 1, 2, 3.0]), np.array([1, 2, 2, 4.0])
    assert spearman(x, y) == pytest.approx(3.75 / 4.5)
    assert calibration(x, y, tolerance=1)["spearman"] == pytest.approx(5 / 6)
    assert math.isnan(spearman(np.array([1, 1, 1.0]), np.array([1, 2, 3.0])))  # constant side


def _brute_force_ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks straight from the definition: 1 + (values below) + (other equal values) / 2."""
    return np.array([1 + (x < v).sum() + ((x == v).sum() - 1) / 2 for v in x])


def test_spearman_is_pearson_of_average_ranks_on_random_ties():
    rng = np.random.default_rng(13)
    for n in (2, 3, 37, 200):
        x, y = rng.integers(0, 5, n).astype(float), rng.integers(0, 7, n).astype(float)
        if np.ptp(x) == 0 or np.ptp(y) == 0:
            continue
        expected = np.corrcoef(_brute_force_ranks(x), _brute_force_ranks(y))[0, 1]
        assert spearman(x, y) == pytest.approx(expected, abs=1e-12)
        assert spearman(x, y) == pytest.approx(stats.spearmanr(x, y).statistic, abs=1e-12)


def test_spearman_degenerate_inputs_are_nan_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # scipy's ConstantInputWarning would raise here
        assert math.isnan(spearman(np.array([]), np.array([])))
        assert math.isnan(spearman(np.array([1.0]), np.array([2.0])))
        assert math.isnan(spearman(np.array([2, 2, 2.0]), np.array([1, 2, 3.0])))
        assert math.isnan(spearman(np.array([1, 2, 3.0]), np.array([5, 5, 5.0])))
        assert spearman(np.array([1, 2.0]), np.array([4, 3.0])) == pytest.approx(-1.0)


def test_spearman_ranks_a_stray_nan_above_every_number_and_untied():
    # x ranks as [1, 4, 2, 3]: the NaN takes the last rank
    assert spearman(np.array([1, math.nan, 2, 3]), np.array([1, 4, 2, 3.0])) == pytest.approx(1.0)
    # two NaNs are not tied: ranks [2, 3, 1], in input order
    assert spearman(np.array([math.nan, math.nan, 1]), np.array([2, 3, 1.0])) == pytest.approx(1.0)
    # inf stays below NaN, and two infs tie: ranks [2.5, 2.5, 1, 4]
    got = spearman(np.array([math.inf, math.inf, 0, math.nan]), np.array([2, 3, 1, 4.0]))
    assert got == pytest.approx(np.corrcoef([2.5, 2.5, 1, 4], [2, 3, 1, 4])[0, 1])


def test_calibration_excludes_and_counts_nan():
    got = calibration(np.array([1, 2, 3, 4.0]), np.array([1.5, math.nan, 2.5, 5]), tolerance=0.5)
    assert (got["n"], got["n_nan"]) == (3, 1)
    assert got["mad"] == pytest.approx((0.5 + 0.5 + 1) / 3)
    assert got["within_tol"] == pytest.approx(2 / 3)
    empty = calibration(np.array([1.0]), np.array([math.nan]), tolerance=0.5)
    assert math.isnan(empty["mad"]) and math.isnan(empty["spearman"]) and empty["n_nan"] == 1
    with pytest.raises(ValueError):
        calibration(np.zeros((3, 2)), np.zeros((3, 2)), tolerance=0.1)
    with pytest.raises(ValueError):
        calibration(np.array([math.nan]), np.array([1.0]), tolerance=0.1)


def test_calibration_table_per_target():
    targets = np.array([0.5, 0.9, 0.5, 0.9, 0.5, 0.9])
    achieved = np.array([0.4, 0.8, 0.6, math.nan, 0.8, 0.7])
    rows = calibration_table(targets, achieved)
    assert [r["target"] for r in rows] == [0.5, 0.9]
    lo, hi = rows
    assert (lo["n"], lo["n_nan"], hi["n"], hi["n_nan"]) == (3, 0, 2, 1)
    assert lo["mean"] == pytest.approx(0.6)
    assert lo["sd"] == pytest.approx(np.std([0.4, 0.6, 0.8], ddof=1))
    assert lo["mad"] == pytest.approx((0.1 + 0.1 + 0.3) / 3)
    assert hi["mean"] == pytest.approx(0.75)
    assert hi["mad"] == pytest.approx(0.15)
