"""Status: rounds, observations, the best compound per measured objective, the best and
top-10 mean per round and so far, and W/progress.png. It reads only (its PNG is written
atomically), so it takes no lock and works while another command runs.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from dt.campaign.state import PROGRESS_PNG, WorkbenchDir
from dt.utils.files import write_atomic

TOP_K = 10


def status(wb: WorkbenchDir, png: bool = True) -> dict:
    """Rounds, observations, the best per objective and per round, the model's stamp;
    writes W/progress.png when ``png`` and there are observations."""
    state = wb.state()
    measured = wb.objectives().measured_objectives
    obs, sug = wb.observations(), wb.suggestions()
    rounds = wb.last_round()
    per_round = []
    for r in range(rounds + 1):
        here = obs[obs["round"] <= r] if len(obs) else obs
        this = obs[obs["round"] == r] if len(obs) else obs
        entry = {"round": r, "suggested": int((sug["round"] == r).sum()) if len(sug) else 0,
                 "observed": int(len(this))}
        for m in measured:
            entry[m.name] = {"best": best(this[m.column], m.sign),
                             "top10_mean": top_mean(this[m.column], m.sign),
                             "best_so_far": best(here[m.column], m.sign),
                             "top10_so_far": top_mean(here[m.column], m.sign)}
        per_round.append(entry)
    best_of = {}
    for m in measured:
        vals = obs[m.column].to_numpy(dtype=np.float64) if len(obs) else np.zeros(0)
        if np.isfinite(vals).any():
            i = int(np.nanargmax(vals * m.sign))
            best_of[m.name] = {"value": float(vals[i]), "smiles": obs["canonical"].iloc[i],
                               "round": int(obs["round"].iloc[i])}
    out = {"dir": str(wb.dir), "rounds": rounds, "observations": int(len(obs)),
           "molecules": int(obs["canonical"].nunique()) if len(obs) else 0,
           "suggested": int(len(sug)),
           "unsuggested_observations": int((~obs["suggested"]).sum()) if len(obs)
           and "suggested" in obs else 0,
           "objectives": [m.name for m in measured], "best": best_of, "per_round": per_round,
           "model": wb.model_stamp(), "seed": state["seed"]}
    if png and len(obs):
        out["png"] = str(wb.dir / PROGRESS_PNG)
        plot_progress(out["png"], obs, measured)
    return out


def top_mean(values: np.ndarray, sign: float, k: int = TOP_K) -> float:
    """Mean of the k best finite values (in the direction ``sign``); NaN if none."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if not len(v):
        return math.nan
    return float(np.mean(np.sort(v * sign)[::-1][:k] * sign))


def best(values: np.ndarray, sign: float) -> float:
    """The best finite value (in the direction ``sign``); NaN if none."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(np.max(v * sign) * sign) if len(v) else math.nan


def plot_progress(path: str, obs: pd.DataFrame, measured: list) -> None:
    """PNG of each measured objective by round: every observed value, the best so far and
    the top-10 mean so far; written atomically."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rounds = np.arange(int(obs["round"].max()) + 1)
    fig, axes = plt.subplots(1, len(measured), figsize=(5.5 * len(measured), 4), dpi=110,
                             squeeze=False)
    jitter = np.random.default_rng(0).uniform(-0.15, 0.15, len(obs))
    for ax, m in zip(axes[0], measured):
        y = obs[m.column].to_numpy(dtype=np.float64)
        ax.scatter(obs["round"].to_numpy() + jitter, y, s=6, alpha=0.3, label="observed")
        so_far = [obs[m.column][obs["round"] <= r] for r in rounds]
        ax.plot(rounds, [best(v, m.sign) for v in so_far], "o-", label="best so far")
        ax.plot(rounds, [top_mean(v, m.sign) for v in so_far], "s-",
                label=f"top-{TOP_K} mean so far")
        ax.set_xlabel("round (0: initial logs)")
        ax.set_ylabel(m.name + (f" ({m.units})" if m.units else ""))
        ax.set_xticks(rounds)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("molDT workbench: progress by round")
    fig.tight_layout()
    write_atomic(path, lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)
