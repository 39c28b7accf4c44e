"""What an online run writes: the best compounds (CSV with the usual descriptors), the log of
every oracle call (CSV), the top-10 curve (PNG) and a summary (JSON), each written atomically.

Everything is computed from the oracle's log (``dt.online.env.Oracle.log``), cut to the run's budget,
so that a method that overshot it (PPO checks once per vector step) is judged on the same
number of calls. The "score" is the scalar the agents maximise (``Oracle.weights @ values``:
for one higher-is-better objective, its value). The top-10 curve is, after each call, the
mean score of the 10 best molecules found so far (of all of them before the 10th); its
area (``auc_top10``) is the curve's mean over calls 1..budget, the last value held when the
run stopped early, as in the PMO benchmark (Gao et al. 2022).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence

import numpy as np

from dt.online.env import OracleCall
from dt.utils.files import write_atomic
from dt.chem.scores import describe

TOP_K = 10


def top_k_curve(scores: Sequence[float], k: int = TOP_K) -> np.ndarray:
    """[n] the mean of the ``k`` best finite scores among the first i+1 (NaN before any)."""
    heap: list[float] = []  # the k best so far, smallest first
    total, out = 0.0, np.full(len(scores), np.nan)
    for i, s in enumerate(scores):
        if s == s:  # not NaN
            if len(heap) < k:
                heapq.heappush(heap, s)
                total += s
            elif s > heap[0]:
                total += s - heapq.heapreplace(heap, s)
        if heap:
            out[i] = total / len(heap)
    return out


def auc(curve: np.ndarray, budget: int) -> float:
    """The mean of ``curve`` over calls 1..budget, its last value held past its end (NaN
    entries count as 0: nothing found yet)."""
    if budget < 1 or len(curve) == 0:
        return float("nan")
    c = np.nan_to_num(np.asarray(curve[:budget], dtype=np.float64), nan=0.0)
    held = np.full(budget - len(c), c[-1])
    return float(np.concatenate([c, held]).mean())


def best_rows(log: Sequence[OracleCall], names: list[str], n: int) -> list[dict]:
    """The ``n`` best molecules of the log by score (NaN last), one row each: rank, SMILES,
    score, the value of each objective, the standard descriptors (``dt.mdp.objectives.describe``:
    qed, logp, sa, mw, tpsa, hbd, hba; those already an objective column are left out) and the
    oracle call that first scored it."""
    order = sorted(log, key=lambda c: (not c.score == c.score, -c.score if c.score == c.score
                                       else 0.0, c.call))[:n]
    rows = []
    for rank, c in enumerate(order, 1):
        row = {"rank": rank, "smiles": c.smiles, "score": _round(c.score, 6)}
        for j, name in enumerate(names):
            row[name] = _round(c.values[j])
        for key, v in describe(c.smiles).items():
            if key not in row:
                row[key] = _round(v)
        row["oracle_call"] = c.call
        rows.append(row)
    return rows


def log_rows(log: Sequence[OracleCall], names: list[str]) -> list[dict]:
    """One row per oracle call: call index, SMILES, score, and (with several objectives) the
    value of each."""
    rows = []
    for c in log:
        row = {"call": c.call, "smiles": c.smiles, "score": _round(c.score, 6)}
        if len(names) > 1:
            row.update({name: _round(c.values[j], 6) for j, name in enumerate(names)})
        rows.append(row)
    return rows


def plot_top_curve(path: str, curve: np.ndarray, budget: int, title: str, k: int = TOP_K) -> None:
    """PNG of the top-``k`` mean score against oracle calls."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    ax.plot(np.arange(1, len(curve) + 1), curve, color="C0")
    ax.set_xlim(0, max(budget, 1))
    ax.set_xlabel("oracle calls (distinct molecules scored)")
    ax.set_ylabel(f"mean score of the top {k}")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    write_atomic(path, lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)


def _round(x: float, digits: int = 4) -> float:
    return float("nan") if not math.isfinite(float(x)) else round(float(x), digits)
