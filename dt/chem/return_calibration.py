"""Return calibration: how closely achieved scores follow the targets a model was asked for,
one objective at a time (MAD, Spearman rank correlation, share within a tolerance, and a
per-target table). Numbers only, no molecules.
"""

from __future__ import annotations

import math

import numpy as np

from dt.chem.sets import _mean, _sd


def _ranks(x: np.ndarray) -> np.ndarray:
    """[N] 1-based ranks, ties given the mean of the ranks they span (``rankdata``'s "average").

    Callers pass finite arrays. A stray NaN is ranked above every number and tied with no
    other NaN (the NaNs take the last ranks, one each, in input order), so the correlation
    stays a number rather than NaN; scipy's own NaN policies would propagate or drop it.
    """
    from scipy import stats  # 0.3 s to import: loaded when a correlation is asked for

    nan = np.isnan(x)
    ranks = np.empty(len(x), dtype=np.float64)
    ranks[~nan] = stats.rankdata(x[~nan], method="average")
    ranks[nan] = len(x) - nan.sum() + 1 + np.arange(nan.sum())
    return ranks


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation (Pearson on tie-averaged ranks) of two finite [N] arrays.

    NaN when N < 2 or either side is constant (checked here, so scipy's ConstantInputWarning
    is never raised).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if len(x) < 2:
        return math.nan
    rx, ry = _ranks(x), _ranks(y)
    if np.ptp(rx) == 0 or np.ptp(ry) == 0:
        return math.nan
    from scipy import stats

    return float(stats.spearmanr(rx, ry).statistic)


def _check_pair(targets: np.ndarray, achieved: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(targets, dtype=np.float64)
    a = np.asarray(achieved, dtype=np.float64)
    if t.ndim != 1 or t.shape != a.shape:
        raise ValueError(f"targets {t.shape} and achieved {a.shape} must both be [N] (one "
                         "objective); pass one column at a time")
    if np.isnan(t).any():
        raise ValueError("targets contain NaN; a requested return must be a number")
    return t, a


def calibration(targets: np.ndarray, achieved: np.ndarray, tolerance: float) -> dict[str, float]:
    """How well achieved scores follow the requested targets, for one objective.

    ``targets`` and ``achieved`` are [N]. NaN achieved values (failed molecules) are
    excluded and counted in ``n_nan``. Returns {"mad": mean |target - achieved|,
    "spearman": rank correlation of target and achieved, "within_tol": fraction with
    |target - achieved| <= tolerance, "n": pairs used, "n_nan": pairs excluded}; the first
    three are NaN when no pair remains (spearman also when either side is constant).
    Raises ValueError on mismatched shapes, NaN targets or a negative tolerance.
    """
    if not tolerance >= 0:
        raise ValueError(f"tolerance must be >= 0, got {tolerance}")
    t, a = _check_pair(targets, achieved)
    ok = ~np.isnan(a)
    t, a = t[ok], a[ok]
    err = np.abs(t - a)
    n = len(err)
    return {
        "mad": float(err.mean()) if n else math.nan,
        "spearman": spearman(t, a),
        "within_tol": float((err <= tolerance).mean()) if n else math.nan,
        "n": n,
        "n_nan": int((~ok).sum()),
    }


def calibration_table(targets: np.ndarray, achieved: np.ndarray) -> list[dict[str, float]]:
    """One row per distinct target, ascending: {"target", "mean", "sd", "mad", "n", "n_nan"}.

    mean / sd (ddof=1, NaN below 2) / mad are over the non-NaN achieved values at that
    target; n counts them and n_nan the NaN ones. Raises ValueError like :func:`calibration`.
    """
    t, a = _check_pair(targets, achieved)
    rows = []
    for target in np.unique(t):
        at = a[t == target]
        ok = at[~np.isnan(at)]
        rows.append({
            "target": float(target),
            "mean": _mean(ok),
            "sd": _sd(ok),
            "mad": _mean(np.abs(ok - target)),
            "n": len(ok),
            "n_nan": len(at) - len(ok),
        })
    return rows
