"""The calibrated target map: which return to condition on so that a target is reached.

A return-conditioned policy's mean achieved value rises with the return it is conditioned
on, but not one for one: a logP model undershoots its high targets (docs/levers.md, "The
target map"). The map measures that function on validation rollouts and inverts it, one
objective at a time:

    achieved_k(c)  ~  a_k(c)        (binned means of validation rollouts, made monotone)
    condition on   c = a_k^-1(t)    for a requested target t

It is fitted by ``dt.generate.calibration`` on request (``train.py --target_map``) after the
temperature and guidance are chosen, kept only when a paired test says it lowers the
calibration error, and saved in the checkpoint's ``metadata.sampling.target_map`` as knots.
``dt.generate.rollout.rollout`` applies a saved map by default (``generate.py --no_target_map``
turns it off). A target beyond what the model reaches on validation molecules maps to the
highest (lowest) return measured: the map does not extrapolate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAP_BINS = 16  # knots per objective, at most; each a mean over >= MIN_PER_BIN rollouts
MIN_PER_BIN = 8


@dataclass(frozen=True)
class TargetMap:
    """Per objective k: knots ``conditioned[k]`` (increasing) with the mean achieved value
    ``achieved[k]`` (strictly increasing) of rollouts conditioned there. An objective with
    no knots (``[]``) is passed through unchanged."""

    conditioned: tuple[tuple[float, ...], ...]
    achieved: tuple[tuple[float, ...], ...]

    def __call__(self, targets: np.ndarray) -> np.ndarray:
        """[N, K] requested targets -> [N, K] returns to condition on (NaN kept)."""
        targets = np.asarray(targets, dtype=np.float64)
        out = targets.copy()
        for k, (c, a) in enumerate(zip(self.conditioned, self.achieved)):
            if len(c) >= 2:
                col = targets[:, k]
                ok = np.isfinite(col)
                out[ok, k] = np.interp(col[ok], a, c)  # clipped to the end knots
        return out

    def to_json(self) -> dict:
        return {"conditioned": [[round(v, 6) for v in c] for c in self.conditioned],
                "achieved": [[round(v, 6) for v in a] for a in self.achieved]}

    @classmethod
    def from_json(cls, d: dict, k: int) -> TargetMap:
        """ValueError if the record does not hold k objectives of increasing knots."""
        c = tuple(tuple(float(v) for v in row) for row in d["conditioned"])
        a = tuple(tuple(float(v) for v in row) for row in d["achieved"])
        if len(c) != k or len(a) != k or any(len(x) != len(y) for x, y in zip(c, a)):
            raise ValueError(f"target map does not fit {k} objective(s)")
        for x, y in zip(c, a):
            if np.any(np.diff(x) <= 0) or np.any(np.diff(y) <= 0):
                raise ValueError("target map knots must increase")
        return cls(c, a)


def _mean(block: list[float]) -> float:
    return block[1] / block[2]


def _pool_adjacent(y: np.ndarray, w: np.ndarray, x: np.ndarray) -> tuple[list, list]:
    """Isotonic (non-decreasing) fit of bin means y with weights w by pooling adjacent
    violators; returns the pooled blocks' weighted mean x and y, y strictly increasing."""
    blocks: list[list[float]] = []  # [sum w*x, sum w*y, sum w]
    for xi, yi, wi in zip(x, y, w):
        blocks.append([wi * xi, wi * yi, wi])
        # pool while the last block's mean is not above the one before it (by more than
        # rounding: equal means summed in another order differ in the last bit)
        while len(blocks) > 1 and _mean(blocks[-1]) <= _mean(blocks[-2]) + 1e-9 * (
                1.0 + abs(_mean(blocks[-2]))):
            sx, sy, sw = blocks.pop()
            blocks[-1] = [blocks[-1][0] + sx, blocks[-1][1] + sy, blocks[-1][2] + sw]
    return [b[0] / b[2] for b in blocks], [b[1] / b[2] for b in blocks]


def fit_target_map(conditioned: np.ndarray, achieved: np.ndarray,
                   bins: int = MAP_BINS) -> TargetMap | None:
    """A :class:`TargetMap` from rollouts conditioned on ``conditioned`` [N, K] that reached
    ``achieved`` [N, K] (NaN: not scored, skipped). Per objective: quantile bins of the
    conditioned value (at most ``bins``, at least MIN_PER_BIN rollouts each), their mean
    achieved value made non-decreasing by pooling adjacent violators. An objective whose
    achieved value does not rise with its return (fewer than two pooled knots) gets no
    knots. Returns None when no objective has any."""
    conditioned = np.asarray(conditioned, dtype=np.float64)
    achieved = np.asarray(achieved, dtype=np.float64)
    cs, As = [], []
    for k in range(conditioned.shape[1]):
        ok = np.isfinite(conditioned[:, k]) & np.isfinite(achieved[:, k])
        c, a = conditioned[ok, k], achieved[ok, k]
        n_bins = min(bins, len(c) // MIN_PER_BIN)
        if n_bins < 2:
            cs.append(()), As.append(())
            continue
        order = np.argsort(c, kind="stable")
        groups = np.array_split(order, n_bins)  # equal-count bins along c
        x = np.array([c[g].mean() for g in groups])
        y = np.array([a[g].mean() for g in groups])
        w = np.array([len(g) for g in groups], dtype=np.float64)
        px, py = _pool_adjacent(y, w, x)
        keep = np.r_[True, np.diff(px) > 0]  # equal conditioned means (tied returns): one knot
        px, py = np.asarray(px)[keep], np.asarray(py)[keep]
        if len(px) < 2:
            cs.append(()), As.append(())
            continue
        cs.append(tuple(float(v) for v in px)), As.append(tuple(float(v) for v in py))
    if not any(cs):
        return None
    return TargetMap(tuple(cs), tuple(As))
