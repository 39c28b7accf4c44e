"""The targets an evaluation asks a model for: which return levels a sweep conditions on.

For one objective, evenly spaced values from the 5th to the 95th percentile of the training
returns (:func:`target_sweep`); for several, the return vectors of real molecules drawn
(seeded) from the held-out validation split (:func:`sampled_targets`), as the percentiles of
several objectives paired up may be a combination no molecule has. :func:`target_levels`
chooses between them for a dataset; :func:`extrapolation_target` is the probe beyond the
dataset's best.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from dt.data.dataset import LoadedData

EXTRAPOLATE_FRACTION = 0.10  # target = best + 10% of the training range


def target_sweep(returns: np.ndarray, n: int, lo: float = 5.0, hi: float = 95.0) -> np.ndarray:
    """[n, K] targets evenly spaced from the lo-th to the hi-th percentile of ``returns``
    [N, K] (rows with a NaN skipped), each objective on its own; n = 1 gives the midpoint.

    Use it for one objective: for several it would pair the p05 of one with the p05 of
    another, which no molecule may have (see :func:`sampled_targets`). ValueError for n < 1.
    """
    returns = np.asarray(returns, dtype=np.float64).reshape(len(returns), -1)
    if n < 1:
        raise ValueError(f"need at least one target, got {n}")
    ok = returns[~np.isnan(returns).any(1)]
    low, high = np.percentile(ok, lo, axis=0), np.percentile(ok, hi, axis=0)
    if n == 1:
        return ((low + high) / 2)[None, :]
    return np.linspace(low, high, n)


def sampled_targets(returns: np.ndarray, n: int, seed: int) -> np.ndarray:
    """[n, K] target vectors: the returns of n molecules of ``returns`` [N, K] (rows with a
    NaN skipped) drawn without replacement (with replacement if fewer), seeded, sorted by
    their first objective for readability."""
    returns = np.asarray(returns, dtype=np.float64).reshape(len(returns), -1)
    ok = returns[~np.isnan(returns).any(1)]
    rng = np.random.default_rng(seed)
    rows = rng.choice(len(ok), n, replace=len(ok) < n)
    picked = ok[rows]
    return picked[np.argsort(picked[:, 0], kind="stable")]


def extrapolation_target(returns: np.ndarray, lower_is_better: bool,
                         fraction: float = EXTRAPOLATE_FRACTION) -> float:
    """A target beyond the best of ``returns`` [N] (NaN skipped): max + ``fraction`` of the
    range, or min - that when lower is better (SA)."""
    x = np.asarray(returns, dtype=np.float64)
    x = x[~np.isnan(x)]
    lo, hi = float(x.min()), float(x.max())
    span = hi - lo
    return lo - fraction * span if lower_is_better else hi + fraction * span


def target_levels(data: LoadedData, n: int, seed: int) -> tuple[np.ndarray, str]:
    """The [n, K] target levels for a dataset and a sentence saying how they were chosen:
    :func:`target_sweep` of the training returns for one objective, :func:`sampled_targets`
    of the validation returns (the training ones without a validation split) for several."""
    train_ret = data.train.returns.astype(np.float64)
    if train_ret.shape[1] == 1:
        levels = target_sweep(train_ret, n)
        return levels, (f"{n} values evenly from p05 to p95 of the training returns "
                        f"({levels[0, 0]:.3g} .. {levels[-1, 0]:.3g})")
    held_out = data.validation is not None and len(data.validation) > 0
    src = data.validation if held_out else data.train
    levels = sampled_targets(src.returns, n, seed)
    return levels, (f"{n} target vectors drawn (seed {seed}) from the returns of "
                    f"{'held-out validation' if held_out else 'training'} molecules, "
                    "so each combination is one a real molecule has")
