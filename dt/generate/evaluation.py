"""Evaluate a trained model: target sweeps, baselines and the tables' numbers.

Does conditioning on a return deliver it, and better than what needs no model? For one
trained checkpoint and the dataset it was trained on, :func:`evaluate` sweeps targets over
the training return range, runs unfiltered rollouts at each and scores every batch of
molecules the same way (``dt.chem.metrics``), beside these rows:

  DT                 closed loop: R̂ is decremented by the reward observed after each edit.
  DT constant R̂      the same model with R̂ held at the target (closed_loop=False).
  BC top 10%         (optional) a second, target-blind model, e.g. behaviour cloning on the
                     top 10% (train.py --condition_on_returns false --top_fraction 0.1); its
                     MAD/Spearman are of its outputs against the same target sweep.
  uniform random     uniform over the grammar's legal actions, same step limit.
  no conditioning    for each target, a training molecule drawn at random (seeded): the MAD
                     floor any conditioning must beat.
  data at the targets  for each target, the training molecules whose returns lie nearest
                     it: what the data itself holds at the requested values. Its MAD is
                     near zero by construction; its realism (SA, PAINS+Brenk, rings) is
                     the reference of a sweep that asks for the tails, where real molecules
                     differ from the average training molecule.
  best of dataset    the top training molecules: top-1/10/100 over the whole training set;
                     its set metrics are of the top N by the first objective, N = the
                     rollouts per method.

Targets (``dt.generate.targets``): for one objective, evenly spaced values from the 5th to
the 95th percentile of the training returns; for several, target vectors drawn (seeded) from
held-out validation molecules' returns, so that every combination is one a real molecule
has. For one objective there is also an extrapolation probe: a target beyond the dataset's
best.

The result is a plain dict, numpy values included, that the tables of :mod:`dt.generate.report`
read (``dt.generate.report.write_json`` writes it as strict JSON); ``bench/quality.py`` runs it for
its tasks after building the datasets and training the models.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dt.chem import metrics
from dt.chem.molecules import canonical_smiles
from dt.mdp.objectives import ObjectiveSet
from dt.generate.policy import Policy
from dt.generate.config import GenerationConfig
from dt.generate.rollout import rollout, sampling_at
# re-exported: the targets were this module's, and callers import them from here
from dt.generate.targets import (EXTRAPOLATE_FRACTION, extrapolation_target,  # noqa: F401
                                 sampled_targets, target_levels, target_sweep)
from dt.mdp.scorer import Scorer, default_workers
from dt.surrogates.surrogate import fit_for_screen, r2_text

if TYPE_CHECKING:
    from dt.data.dataset import LoadedData

# Within-tolerance thresholds per objective, in its own units (the "within ±" column).
TOLERANCE = {"qed": 0.05, "logp": 0.25, "sa": 0.25, "tpsa": 5.0}
TOP_KS = (1, 10, 100)
STILL_FALLING = 0.01  # last eval loss more than 1% below the previous one
DRIFT_REFERENCE = 2000  # training molecules sampled for the drift reference
BC_LABEL = "BC top 10%"
AT_TARGETS = "data at the targets"
GENERATIVE = ("DT", "DT constant R̂", BC_LABEL, "uniform random")  # rows that run rollouts
SCREENED = "DT + surrogate screen"  # with rerank k > 1: k rollouts a row, one kept
METHODS = (*GENERATIVE, "no conditioning", AT_TARGETS, "best of dataset")

Log = Callable[[str], None]


# ----------------------------------------------------------------------------- one batch


def run_policy(policy: Policy, targets: np.ndarray, scorer: Scorer, seed: int,
               progress: bool = False, **cfg_kw) -> dict:
    """One unfiltered rollout per row of ``targets`` [N, K]; ``cfg_kw`` are
    :class:`GenerationConfig` fields (closed_loop, uniform, max_steps, ...). Returns {"smiles"
    [N] ("" where invalid), "achieved" [N, K], "stopped" [N] bool, "candidates" [N] (the
    rollouts each compound's screen drew; 1 without it), "seconds"}. Raises what
    :func:`dt.generate.rollout.rollout` raises."""
    t0 = time.perf_counter()
    res = rollout(policy, targets, GenerationConfig(seed=seed, **cfg_kw), scorer, progress=progress)
    return {"smiles": [r.smiles for r in res],
            "achieved": np.stack([r.achieved for r in res]).astype(np.float64),
            "stopped": np.array([r.stopped for r in res]),
            "candidates": np.array([r.candidates for r in res]),
            "seconds": time.perf_counter() - t0}


def prepare_screen(policy: Policy, data: LoadedData, seed: int = 0) -> list[str]:
    """Give a model that lacks them what the screen needs, in memory (nothing is written): a
    surrogate fitted from ``data`` as train.py fits it, and the record of its corpus's alerts
    from the training molecules. Returns a line for each thing done; raises ValueError (one
    line) when no surrogate can be fitted."""
    done = []
    if policy.surrogate is None:
        policy.surrogate = fit_for_screen(data, policy.names)
        done.append(f"surrogate fitted from the dataset: {r2_text(policy.surrogate.validation)}")
    if policy.ensure_corpus_alerts(data.train.smiles, seed):
        done.append("the corpus's alerts recorded from the dataset (the model predates them)")
    return done


def training_reference(smiles: Sequence[str], rng: np.random.Generator, seed: int) -> dict:
    """Realism figures of at most DRIFT_REFERENCE training molecules drawn with ``rng``:
    {"qed_mean", "qed_sd", "sa_mean", "sa_sd", "heavy_atoms_mean", "ring8_fraction",
    "pass_all"} (the last: the PAINS+Brenk pass rate)."""
    rows = rng.choice(len(smiles), min(DRIFT_REFERENCE, len(smiles)), replace=False)
    picked = [smiles[i] for i in rows]
    ref = metrics.drift([], picked, seed=seed)
    out = {k.removeprefix("ref_"): v for k, v in ref.items() if k.startswith("ref_")}
    out["ring8_fraction"] = metrics.large_ring_fraction(picked)
    out["pass_all"] = metrics.filter_pass_rate(picked)["all"]
    return out


def evaluate_set(smiles: list[str], achieved: np.ndarray, names: Sequence[str],
                 signs: np.ndarray, *, targets: np.ndarray | None = None,
                 stopped: np.ndarray | None = None, training: metrics.Training | None = None,
                 reference: dict | None = None, tolerance: dict[str, float] | None = None,
                 seed: int = 0, fcd_ref: metrics.FCDReference | None = None) -> dict:
    """Every metric of one batch of molecules (invalid entries as "").

    ``achieved`` [N, K] are their scores for the objectives ``names`` (``signs`` [K]: +1
    higher is better, -1 lower is); ``targets`` [N, K] what was asked (None: MAD, Spearman
    and within-tolerance are NaN), ``tolerance`` {name: value} the within-tolerance bound
    (KeyError for a name it lacks when there are targets); ``stopped`` [N] whether each
    rollout ended with STOP; ``training`` the novelty record; ``reference`` the
    :func:`training_reference` figures, copied in as ``ref_*``; ``fcd_ref`` ChemNet
    statistics (``metrics.fcd_reference``) for the FCD. Returns a flat dict of set metrics
    plus {"objectives": {name: {"top1", "top10", "top100", "mad", "spearman", "within_tol",
    "mean_achieved", ...}}}; a metric with nothing to average (or not asked for) is NaN.
    """
    m = metrics.summarize(smiles, training=training)
    out = {k: m.get(k, math.nan) for k in ("n", "n_valid", "validity", "uniqueness", "novelty",
                                           "internal_diversity", "pass_all")}
    out["unique@1000"] = (metrics.uniqueness(smiles, 1000) if m["n_valid"] >= 1000
                          else math.nan)
    d = metrics.drift(smiles, [], seed=seed)
    props = ("qed_mean", "qed_sd", "sa_mean", "sa_sd", "heavy_atoms_mean")
    out.update({k: d[k] for k in props})
    reference = reference or {}
    out.update({f"ref_{k}": reference.get(k, math.nan) for k in props})
    out["ring8_fraction"] = metrics.large_ring_fraction(smiles)
    out["ref_ring8_fraction"] = reference.get("ring8_fraction", math.nan)
    out["ref_pass_all"] = reference.get("pass_all", math.nan)
    out["fcd"] = metrics.fcd(smiles, fcd_ref) if fcd_ref is not None else math.nan
    out["stopped"] = float(np.mean(stopped)) if stopped is not None and len(stopped) else math.nan
    per = {}
    for j, name in enumerate(names):
        entry = metrics.top_k(smiles, achieved[:, j], TOP_KS, largest=signs[j] > 0)
        if targets is not None:
            with warnings.catch_warnings():  # all-NaN achieved: NaN figures, not a warning
                warnings.simplefilter("ignore", RuntimeWarning)
                entry.update(metrics.calibration(targets[:, j], achieved[:, j],
                                                 (tolerance or {})[name]))
        else:
            entry.update({"mad": math.nan, "spearman": math.nan, "within_tol": math.nan})
        col = achieved[:, j]
        entry["mean_achieved"] = (float(np.nanmean(col)) if len(col) and not np.isnan(col).all()
                                  else math.nan)
        per[name] = entry
    out["objectives"] = per
    return out


# ----------------------------------------------------------------------------- baselines


def no_conditioning(smiles: Sequence[str], returns: np.ndarray, n: int,
                    rng: np.random.Generator) -> dict:
    """The no-model baseline as a :func:`run_policy` result: n training molecules drawn
    with ``rng`` (with replacement if fewer), with their returns [N, K] as achieved."""
    pick = rng.choice(len(smiles), n, replace=len(smiles) < n)
    return {"smiles": [smiles[i] for i in pick],
            "achieved": np.asarray(returns, dtype=np.float64)[pick], "stopped": None,
            "seconds": 0.0}


def data_at_targets(smiles: Sequence[str], returns: np.ndarray, levels: np.ndarray,
                    per_target: int) -> dict:
    """The lookup baseline as a :func:`run_policy` result, in the order of
    ``np.repeat(levels, per_target, axis=0)``: for each of the [T, K] target ``levels``,
    the ``per_target`` training molecules (``smiles`` [N], ``returns`` [N, K]) nearest it,
    each objective in units of its training sd, nearest first (ties by index; repeated in
    that order when fewer). Rows with a NaN return are never picked; ValueError when every
    row has one."""
    returns = np.asarray(returns, dtype=np.float64).reshape(len(returns), -1)
    ok = np.flatnonzero(~np.isnan(returns).any(axis=1))
    if not len(ok):
        raise ValueError("no training molecule has a return for every objective")
    scale = returns[ok].std(axis=0)
    scale[~(scale > 0)] = 1.0  # a constant objective: plain distance
    picks = []
    for level in np.asarray(levels, dtype=np.float64).reshape(len(levels), -1):
        dist = (((returns[ok] - level) / scale) ** 2).sum(axis=1)  # [len(ok)]
        nearest = ok[np.argsort(dist, kind="stable")[:per_target]]
        picks.extend(np.resize(nearest, per_target).tolist())
    return {"smiles": [smiles[i] for i in picks], "achieved": returns[picks], "stopped": None,
            "seconds": 0.0}


def best_of_dataset(smiles: Sequence[str], returns: np.ndarray, names: Sequence[str],
                    signs: np.ndarray, n: int, **set_kw) -> dict:
    """The dataset's own best: set metrics (:func:`evaluate_set`, ``set_kw`` passed on) of
    the top n molecules by the first objective, and each objective's top-1/10/100 over all
    of ``smiles`` [N] with ``returns`` [N, K]; NaN returns rank last."""
    returns = np.asarray(returns, dtype=np.float64)
    top = np.argsort(-signs[0] * returns[:, 0], kind="stable")[:n]
    out = evaluate_set([smiles[i] for i in top], returns[top], names, signs, **set_kw)
    for j, name in enumerate(names):
        out["objectives"][name].update(metrics.top_k(smiles, returns[:, j], TOP_KS,
                                                     largest=signs[j] > 0))
    out["rollout_s"] = 0.0
    return out


def extrapolation_probe(policy: Policy, smiles: Sequence[str], returns: np.ndarray, n: int,
                        scorer: Scorer, seed: int, training: metrics.Training | None,
                        progress: bool = False) -> dict:
    """n rollouts of the DT (closed loop and constant R̂) at :func:`extrapolation_target` of
    the training ``returns`` [N] (one objective). Returns {"target", "rollouts", "dataset":
    its top-1/10, "methods": {method: top1, top10, validity, mean_achieved,
    beyond_dataset_best (fraction past the dataset's best), novelty}}."""
    x = np.asarray(returns, dtype=np.float64).reshape(-1)
    lower = policy.objectives.signs()[0] < 0
    target = extrapolation_target(x, lower)
    best = float(np.nanmin(x) if lower else np.nanmax(x))
    out = {"target": target, "rollouts": n, "methods": {},
           "dataset": metrics.top_k(smiles, x, (1, 10), largest=not lower)}
    for method, kw in (("DT", {}), ("DT constant R̂", {"closed_loop": False})):
        r = run_policy(policy, np.full((n, 1), target), scorer, seed, progress, **kw)
        ach = r["achieved"][:, 0]
        beyond = (ach < best) if lower else (ach > best)
        out["methods"][method] = {
            **metrics.top_k(r["smiles"], ach, (1, 10), largest=not lower),
            "validity": metrics.validity(r["smiles"]),
            "mean_achieved": float(np.nanmean(ach)) if not np.isnan(ach).all() else math.nan,
            "beyond_dataset_best": float(np.mean(beyond)),
            "novelty": metrics.novelty(r["smiles"], training) if training is not None
            else math.nan}
    return out


def drift_warnings(names: Sequence[str], method: str, m: dict) -> list[str]:
    """A warning line when an :func:`evaluate_set` result drifted from the training
    molecules in what was not optimised (SA up, QED down, size off by 30%); else []."""
    out = []
    if "sa" not in names and m["sa_mean"] - m["ref_sa_mean"] > 0.5:
        out.append(f"mean SA {m['sa_mean']:.2f} vs {m['ref_sa_mean']:.2f} in the training set")
    if "qed" not in names and m["qed_mean"] < m["ref_qed_mean"] - 0.1:
        out.append(f"mean QED {m['qed_mean']:.2f} vs {m['ref_qed_mean']:.2f} in the training set")
    ref_ha = m["ref_heavy_atoms_mean"]
    if ref_ha and math.isfinite(m["heavy_atoms_mean"]) and \
            abs(m["heavy_atoms_mean"] - ref_ha) > 0.3 * ref_ha:
        out.append(f"mean heavy atoms {m['heavy_atoms_mean']:.1f} vs {ref_ha:.1f} in the "
                   "training set")
    if not out:
        return []
    return [f"warning: {','.join(names)} / {method}: {'; '.join(out)}; a high score reached "
            "by long, odd molecules is not a success"]


# ----------------------------------------------------------------------------- training runs


def eval_trajectory(log_path: str | Path) -> dict:
    """First/last validation losses of a run's ``training_log.jsonl`` and whether it was
    still falling (last more than 1% below the previous one): {"eval_steps", "eval_losses",
    "first_eval_loss", "last_eval_loss", "still_falling"}; NaN losses when the log is
    missing or has no validation."""
    log_path = Path(log_path)
    evals = []
    if log_path.is_file():
        for line in log_path.read_text().splitlines():
            row = json.loads(line) if line.strip() else {}
            if "eval_loss" in row:
                evals.append((int(row.get("step", 0)), float(row["eval_loss"])))
    # trainer.evaluate() after training logs a second row at the last step: keep the last
    by_step: dict[int, float] = {}
    for step, loss in evals:
        by_step[step] = loss
    steps = sorted(by_step)
    losses = [by_step[s] for s in steps]
    falling = len(losses) >= 2 and losses[-1] < losses[-2] * (1 - STILL_FALLING)
    return {"eval_steps": steps, "eval_losses": losses,
            "first_eval_loss": losses[0] if losses else math.nan,
            "last_eval_loss": losses[-1] if losses else math.nan,
            "still_falling": bool(falling)}


def dataset_info(data: LoadedData) -> dict:
    """{"train_molecules", "validation_molecules", "returns": the build's return summary}."""
    return {"train_molecules": len(data.train),
            "validation_molecules": len(data.validation) if data.validation else 0,
            "returns": data.meta.build.get("summary", {}).get("returns", {})}


# ----------------------------------------------------------------------------- evaluation


def evaluate_policies(data: LoadedData, policy: Policy, bc_policy: Policy | None = None, *,
                      levels: np.ndarray | None = None, n_targets: int = 7,
                      per_target: int = 64, extrapolate: int = 64, seed: int = 0,
                      training: metrics.Training | None = None,
                      fcd_reference: Sequence[str] | metrics.FCDReference | None = None,
                      tolerance: dict[str, float] | None = None, bc_label: str = BC_LABEL,
                      rerank: int = 1, progress: bool = False, log: Log | None = None) -> dict:
    """Every row of the tables for a loaded ``policy`` (and optional target-blind
    ``bc_policy``) on ``data``, its training dataset.

    ``levels`` [T, K] are the targets (None: :func:`target_levels` with ``n_targets``), each
    run ``per_target`` times; ``extrapolate`` rollouts probe beyond the best (one objective;
    0 skips). ``training`` is the novelty record (None: the checkpoint's, else the dataset's
    training molecules); ``fcd_reference`` SMILES or statistics for the FCD (None skips it);
    ``tolerance`` per objective overrides TOLERANCE. ``rerank`` k > 1 adds the row
    :data:`SCREENED`: the DT's rollouts through the surrogate screen, each the best of k
    (:mod:`dt.surrogates.surrogate`; a policy without a surrogate gets one fitted from ``data`` as
    train.py fits it, in memory). Returns {"objectives", "targets": {"how",
    "levels", "per_target", "n"}, "tolerance", "methods": {row: evaluate_set result +
    "rollout_s"}, "extrapolation": probe or None, "warnings"}. Raises ValueError when the
    model's objectives are not the dataset's, an objective has no tolerance or a count is
    below 1; SamplingError (a ValueError) for ``levels`` of the wrong width.
    """
    from dt.data.dataset import load_training_molecules

    names, signs = policy.names, policy.objectives.signs()
    data_names = ObjectiveSet.from_json(data.meta.objectives).names
    if not names or data_names != names:  # a prior has no target to evaluate against
        raise ValueError(f"the model's objectives ({','.join(names) or 'none'}) are not the "
                         f"dataset's ({','.join(data_names) or 'none'})")
    if per_target < 1 or (levels is None and n_targets < 1):
        raise ValueError(f"need at least one target and one rollout per target, got "
                         f"{n_targets if levels is None else len(levels)} x {per_target}")
    tol = {**TOLERANCE, **(tolerance or {})}
    missing = [n for n in names if n not in tol]
    if missing:
        raise ValueError(f"no tolerance for {', '.join(missing)}: pass tolerance={{name: value}}")
    tol = {n: tol[n] for n in names}
    if training is None:
        training = load_training_molecules(policy.path)
    if training is None:  # no record beside the weights: the dataset's molecules
        training = {c for c in map(canonical_smiles, data.train.smiles) if c}
    if fcd_reference is not None and not isinstance(fcd_reference, metrics.FCDReference):
        fcd_reference = metrics.fcd_reference(fcd_reference)
    if levels is None:
        levels, how = target_levels(data, n_targets, seed)
    else:
        levels = np.asarray(levels, dtype=np.float64).reshape(len(levels), -1)
        how = f"{len(levels)} given target{'s' if len(levels) != 1 else ''}"
    targets = np.repeat(levels, per_target, axis=0)  # [T * per_target, K]
    smiles, train_ret = data.train.smiles, data.train.returns.astype(np.float64)
    # one generator, in this order: the drift reference's rows, then the no-conditioning draw
    rng = np.random.default_rng(seed)
    reference = training_reference(smiles, rng, seed)
    set_kw = {"training": training, "reference": reference, "tolerance": tol, "seed": seed,
              "fcd_ref": fcd_reference}
    scorer = Scorer(policy.objectives, workers=default_workers())  # same rollouts, faster
    try:
        if log:
            log(f"  rollouts: {len(targets)} per policy ({how})")
        runs = {"DT": run_policy(policy, targets, scorer, seed, progress),
                "DT constant R̂": run_policy(policy, targets, scorer, seed, progress,
                                            closed_loop=False)}
        screen = None  # the screen's T, w and rollouts a compound
        if rerank > 1:
            for line in prepare_screen(policy, data, seed):
                if log:
                    log(f"  {line}")
            runs[SCREENED] = run_policy(policy, targets, scorer, seed, progress, rerank=rerank)
            t, w = sampling_at(policy, GenerationConfig(rerank=rerank))
            screen = {"temperature": t, "guidance": w,
                      "rollouts_a_compound": float(np.mean(runs[SCREENED]["candidates"]))}
            if log:
                log(f"  the screen drew {screen['rollouts_a_compound']:.2f} rollouts a compound "
                    f"at T {t:g}, w {w}")
        if bc_policy is not None:
            runs[bc_label] = run_policy(bc_policy, targets, scorer, seed, progress)
        runs["uniform random"] = run_policy(policy, targets, scorer, seed, progress,
                                            uniform=True, max_steps=policy.default_max_steps)
        runs["no conditioning"] = no_conditioning(smiles, train_ret, len(targets), rng)
        runs[AT_TARGETS] = data_at_targets(smiles, train_ret, levels, per_target)
        results = {}
        for name, r in runs.items():
            results[name] = evaluate_set(r["smiles"], r["achieved"], names, signs,
                                         targets=targets, stopped=r["stopped"], **set_kw)
            results[name]["rollout_s"] = r["seconds"]
        if screen is not None:
            results[SCREENED]["drawn_at"] = screen
        results["best of dataset"] = best_of_dataset(smiles, train_ret, names, signs,
                                                     len(targets), **set_kw)
        extrapolation = None
        if len(names) == 1 and extrapolate > 0:  # a seed of its own: not the sweep again
            extrapolation = extrapolation_probe(policy, smiles, train_ret[:, 0], extrapolate,
                                                scorer, seed + 1, training, progress)
    finally:
        scorer.close()
    warns = [w for method, r in runs.items() if r["stopped"] is not None
             for w in drift_warnings(names, method, results[method])]
    return {"objectives": names,
            "targets": {"how": how, "levels": levels, "per_target": per_target,
                        "n": len(targets)},
            "tolerance": tol, "methods": results, "extrapolation": extrapolation,
            "warnings": warns}


def evaluate(model_dir: str | Path, dataset_dir: str | Path,
             targets: np.ndarray | Sequence[float] | None = None, per_target: int = 64,
             seed: int = 0, *, bc_model_dir: str | Path | None = None, n_targets: int = 7,
             extrapolate: int = 64,
             fcd_reference: Sequence[str] | metrics.FCDReference | None = None,
             tolerance: dict[str, float] | None = None, progress: bool = False,
             log: Log | None = None) -> dict:
    """Evaluate a checkpoint on the dataset it was trained on, as ``bench/quality.py`` does
    for one task (it samples with the checkpoint's calibrated defaults; train.py calibrates).

    ``targets``: [T, K] target levels, or [T] for one objective (None: the sweep of
    :func:`target_levels`, ``n_targets`` levels); ``bc_model_dir``: a target-blind model
    for the BC row (None: no BC row); other arguments as :func:`evaluate_policies`. Returns
    its result plus {"task", "dataset": {"dir", "train_molecules", "validation_molecules",
    "returns"}, "models": {"dt"[, "bc"]: {"dir", "eval_trajectory"}}, "seconds"}, in the
    bench's key order; :func:`dt.generate.report.task_report` prints it. Raises SamplingError for a
    directory that is no molDT checkpoint, BuildError for a missing dataset, ValueError as
    :func:`evaluate_policies`.
    """
    from dt.data.dataset import load_trajectories

    t0 = time.perf_counter()
    data = load_trajectories(str(dataset_dir))
    policy = Policy.load(model_dir)
    bc = Policy.load(bc_model_dir) if bc_model_dir is not None else None
    models = {"dt": model_dir, **({"bc": bc_model_dir} if bc is not None else {})}
    res = evaluate_policies(data, policy, bc, levels=targets, n_targets=n_targets,
                            per_target=per_target, extrapolate=extrapolate, seed=seed,
                            fcd_reference=fcd_reference, tolerance=tolerance,
                            progress=progress, log=log)
    return {"task": ",".join(res["objectives"]), "objectives": res["objectives"],
            "dataset": {"dir": str(dataset_dir), **dataset_info(data)},
            "models": {k: {"dir": str(d), "eval_trajectory":
                           eval_trajectory(Path(d) / "training_log.jsonl")}
                       for k, d in models.items()},
            **{k: v for k, v in res.items() if k != "objectives"},
            "seconds": time.perf_counter() - t0}
