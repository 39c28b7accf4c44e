"""Calibration of a checkpoint's sampling defaults on held-out (validation) molecules.

Two things are chosen from measurements after training and saved in the checkpoint's
``config.json`` (``metadata.sampling``), so that ``generate.py`` uses them by default:

- the temperature and the guidance weight w (models trained with ``--return_dropout``),
  together, by the calibration error (target vs achieved) of a small grid, among the
  settings whose compounds are realistic (:func:`realism_checks`);
- on request, the target map (:mod:`dt.generate.target_map`): which return to condition on so that
  the mean achieved value meets a target, fitted at that temperature and guidance and kept
  only when it lowers the calibration error significantly (``train.py --target_map``; off
  by default: where it helps calibration it costs realism, docs/levers.md).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import replace
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from dt.chem import metrics
from dt.data.dataset import LoadedData
from dt.generate.evaluation import data_at_targets, sampled_targets, target_sweep
from dt.utils.files import write_text_atomic
from dt.generate.policy import CALIBRATION_FINISHED, CALIBRATION_STARTED, Policy
from dt.generate.report import PROJECT_TARGETS
from dt.generate.config import GenerationConfig
from dt.generate.rollout import Rollout, rollout
from dt.mdp.scorer import Scorer, default_workers
from dt.generate.target_map import fit_target_map
from dt.utils.cli import bar_options

TEMPERATURES = (0.5, 0.7, 1.0)
GUIDANCE_WEIGHTS = (1.0, 2.0, 4.0)
# A target map is kept when it lowers the calibration error by more than this many standard
# errors of the paired per-target differences: a one-sided test at 5%. With one rollout per
# target the test has little power; the logP model of docs/levers.md, whose map lowered MAD
# by 12% on an independent sweep, scored z = 1.97 on its 256 targets, the main job's QED
# model, whose map was noise, 0.52.
MAP_MIN_Z = 1.645
# What chooses the defaults, recorded with a benchmark's reused models so that a changed rule
# recalibrates them (the weights stay).
CALIBRATION_RULE = ("temperature and guidance together: the lowest error among the settings "
                    "passing the realism checks")
# The realism checks a sampling setting must pass to be chosen by its calibration error: the
# quality benchmark's drift targets and uniqueness target (dt.generate.report.PROJECT_TARGETS). A
# hotter or more strongly guided setting can calibrate better by reaching the targets with
# molecules unlike real ones at those targets (more PAINS/Brenk alerts, higher SA), a colder
# one by repeating itself (docs/quality.md).
SA_DRIFT = PROJECT_TARGETS["sa_drift"]
PASS_DRIFT = PROJECT_TARGETS["pass_drift"]
MIN_UNIQUENESS = PROJECT_TARGETS["uniqueness"]


def realism_reference(smiles: Sequence[str], returns: np.ndarray, targets: np.ndarray
                      ) -> dict | None:
    """What real molecules give at the calibration ``targets`` [N, K]: for each target the
    molecule of ``smiles`` (with logged ``returns`` [M, K]) nearest it
    (:func:`dt.generate.evaluation.data_at_targets`), and of those N molecules {"sa_mean", "pass_all"
    (PAINS + Brenk), "n"}. None when there is nothing to compare against (no targets, no
    molecule with every return)."""
    returns = np.asarray(returns, dtype=np.float64).reshape(len(returns), -1)
    if not len(targets) or not len(smiles) or returns.shape[1] == 0:
        return None
    try:
        picked = data_at_targets(smiles, returns, targets, 1)["smiles"]
    except ValueError:  # no molecule has every return
        return None
    prof = metrics.drift_profile(picked, max_molecules=None)
    return {"sa_mean": prof["sa_mean"], "pass_all": prof["pass_all"], "n": len(picked)}


def realism_checks(smiles: Sequence[str], reference: dict | None) -> dict:
    """The realism of one sweep point's compounds (invalid ones as ""): {"sa_mean",
    "pass_all", "uniqueness", "failed": names of the checks not passed}. The checks:
    uniqueness at least MIN_UNIQUENESS; with a :func:`realism_reference`, mean SA within
    SA_DRIFT of the reference's and the PAINS+Brenk pass rate at most PASS_DRIFT below it (a
    higher one is no fault)."""
    prof = metrics.drift_profile(list(smiles), max_molecules=None)
    out = {"sa_mean": prof["sa_mean"], "pass_all": prof["pass_all"],
           "uniqueness": metrics.uniqueness(list(smiles)), "failed": []}
    if not out["uniqueness"] >= MIN_UNIQUENESS:  # NaN (nothing valid) fails too
        out["failed"].append("uniqueness")
    if reference is not None:
        if not abs(out["sa_mean"] - reference["sa_mean"]) <= SA_DRIFT + 1e-12:
            out["failed"].append("sa")
        if not out["pass_all"] >= reference["pass_all"] - PASS_DRIFT - 1e-12:
            out["failed"].append("pains_brenk")
    return out


def _errors(policy: Policy, res: Sequence[Rollout], targets: np.ndarray) -> np.ndarray:
    """[N, Kc] |achieved - target| of rollouts ``res`` for ``targets`` [N, K]."""
    ach = np.stack([r.achieved for r in res])
    computed = ~policy.objectives.measured()  # [K]
    scale = np.asarray(policy.spec.return_scale, dtype=np.float64).reshape(-1)
    scale = np.broadcast_to(scale, (ach.shape[1],))
    return np.abs(ach - targets)[:, computed] / scale[computed]


def calibration_errors(policy: Policy, targets: np.ndarray, cfg: GenerationConfig,
                       scorer: Scorer) -> np.ndarray:
    """[N, Kc] |achieved - target| of one rollout per target row, for the computed objectives
    (a measured one is not observed at generation), each in units of its return scale (NaN:
    not scored)."""
    return _errors(policy, rollout(policy, targets, cfg, scorer), targets)


def _nanmean(x: np.ndarray, axis=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(x, axis=axis)


def calibration_error(policy: Policy, targets: np.ndarray, cfg: GenerationConfig,
                      scorer: Scorer) -> float:
    """Mean absolute error between target and achieved (:func:`calibration_errors`),
    averaged over the computed objectives and the targets (NaN scores skipped)."""
    return float(_nanmean(calibration_errors(policy, targets, cfg, scorer)))


def sweep_point(policy: Policy, targets: np.ndarray, cfg: GenerationConfig, scorer: Scorer,
                reference: dict | None = None) -> tuple[float, dict]:
    """One setting of a calibration sweep: (calibration error as :func:`calibration_error`,
    :func:`realism_checks` of the same rollouts against ``reference``)."""
    res = rollout(policy, targets, cfg, scorer)
    return (float(_nanmean(_errors(policy, res, targets))),
            realism_checks([r.smiles for r in res], reference))


def _best(errors: dict, checks: dict | None = None):
    """The key of ``errors`` ({setting: err}) with the fewest failed realism checks in
    ``checks`` ({setting: realism_checks result}), then the lowest error, then the smallest
    setting."""
    checks = checks or {}
    return min(errors, key=lambda k: (len(checks.get(k, {}).get("failed", ())),
                                      np.nan_to_num(errors[k], nan=np.inf), k))


def calibrate_grid(policy: Policy, targets: np.ndarray, temperatures=TEMPERATURES,
                   weights: Sequence[float | None] = (None,), seed: int = 0,
                   scorer: Scorer | None = None, extend: int = 2,
                   reference: dict | None = None, bar: tqdm | None = None) -> dict:
    """The calibration error and realism checks (:func:`realism_checks` against
    ``reference``) of every (temperature, guidance weight) pair; the best pair has the fewest
    failed checks, then the lowest error (``weights`` (None,): no guidance). Returns {"best":
    (T, w), "points": {(T, w): (err, checks)}, "extended": n, "at_lower_edge": bool}.

    Both are searched together because they interact: on the main job's model the best
    pair, T 0.5 with w 2, is missed by choosing the temperature at w = 1 first (T 0.7),
    whose stronger guidance then fails the checks. When the best temperature is the
    highest tried, the grid is extended above it (x1.3, at most ``extend`` times, counted in
    "extended"). It is not extended below its lowest value: colder sampling lowers the error
    by collapsing onto the most common molecules, losing uniqueness without calibrating
    better (docs/levers.md), so a best at the lower edge
    is reported as such instead. ``bar``, if given, advances by the rollouts of each point
    (and grows by an extension's)."""
    scorer = scorer or Scorer(policy.objectives)
    points: dict = {}

    def measure(t: float) -> None:
        for w in weights:
            points[(t, w)] = sweep_point(policy, targets, GenerationConfig(
                temperature=t, seed=seed, guidance=w, target_map=False), scorer, reference)
            if bar is not None:
                bar.update(len(targets))

    def best() -> tuple:
        return _best({k: v[0] for k, v in points.items()},
                     {k: v[1] for k, v in points.items()})
    for t in temperatures:
        measure(t)
    extended = 0
    while extended < extend and best()[0] == max(t for t, _ in points):
        if bar is not None:
            bar.total += len(targets) * len(weights)
        measure(round(best()[0] * 1.3, 3))
        extended += 1
    chosen = best()
    order = sorted(points, key=lambda k: (k[0], -1.0 if k[1] is None else k[1]))
    return {"best": chosen, "points": {k: points[k] for k in order}, "extended": extended,
            "at_lower_edge": chosen[0] == min(t for t, _ in points)}


def _slice(grid: dict, axis: int) -> dict:
    """The sweep through the grid's best pair along one axis (0: temperature, 1: guidance):
    {"best", "mad": {value: err}, "checks": {value: checks}}."""
    best = grid["best"]
    line = {k[axis]: v for k, v in grid["points"].items() if k[1 - axis] == best[1 - axis]}
    return {"best": best[axis], "mad": {k: v[0] for k, v in line.items()},
            "checks": {k: v[1] for k, v in line.items()}}


def _temperature_sweep(grid: dict) -> dict:
    """The grid's temperature line (:func:`_slice`) with its "extended" and "at_lower_edge"."""
    return {**_slice(grid, 0), "extended": grid["extended"],
            "at_lower_edge": grid["at_lower_edge"]}


def calibrate_temperature(policy: Policy, targets: np.ndarray, temperatures=TEMPERATURES,
                          seed: int = 0, scorer: Scorer | None = None,
                          guidance: float | None = None, extend: int = 2,
                          reference: dict | None = None) -> dict:
    """:func:`calibrate_grid` over the temperatures at one guidance weight: {"best": T,
    "mad": {T: err}, "checks": {T: checks}, "extended": n, "at_lower_edge": bool}."""
    return _temperature_sweep(calibrate_grid(policy, targets, temperatures, (guidance,), seed,
                                             scorer, extend, reference))


def choose_sampling(policy: Policy, targets: np.ndarray, temperatures=TEMPERATURES,
                    weights=GUIDANCE_WEIGHTS, seed: int = 0, scorer: Scorer | None = None,
                    grid: np.ndarray | None = None, reference: dict | None = None,
                    bar: tqdm | None = None) -> dict:
    """The sampling defaults by calibration error on ``targets`` [N, K] (a conditional
    model), among the settings that pass the realism checks against ``reference``
    (:func:`realism_reference`; None: uniqueness only): the temperature and, for a model
    trained with return dropout, the guidance weight together (:func:`calibrate_grid`),
    then (given a ``grid``, :func:`map_grid`) the target map at both. Returns
    {"temperature": sweep, "guidance": sweep or None, "grid": [one dict per pair],
    "target_map": :func:`calibrate_target_map`'s result or None, "reference": reference};
    the two sweeps run through the chosen pair ({"best", "mad", "checks"}; the
    temperature's also "extended" and "at_lower_edge"). Nothing is saved
    (:func:`calibrate_checkpoint` does that). ``bar``, if given, advances by the rollouts."""
    scorer = scorer or Scorer(policy.objectives)
    guided = policy.model.has_null_return  # else a saved guidance is not used
    found = calibrate_grid(policy, targets, temperatures, tuple(weights) if guided else (None,),
                           seed, scorer, reference=reference, bar=bar)
    temp = _temperature_sweep(found)
    guide = _slice(found, 1) if guided else None
    mapped = None
    if grid is not None and len(grid):
        w = guide["best"] if guide is not None else None
        mapped = calibrate_target_map(policy, grid, targets, temp["best"], w, seed, scorer,
                                      bar)
    return {"temperature": temp, "guidance": guide,
            "grid": [{"temperature": t, "guidance": w, "mad": v[0], **v[1]}
                     for (t, w), v in found["points"].items()],
            "target_map": mapped, "reference": reference}


def calibrate_target_map(policy: Policy, grid: np.ndarray, targets: np.ndarray,
                         temperature: float, guidance: float | None, seed: int = 0,
                         scorer: Scorer | None = None, bar: tqdm | None = None) -> dict:
    """Fit a target map on rollouts conditioned on ``grid`` [M, K] (wider than the targets,
    so that a target the model undershoots can be reached by conditioning beyond it), at the
    chosen temperature and guidance, and measure the calibration error on ``targets`` [N, K]
    with and without it, the same seed (without it, these are the sweeps' rollouts again:
    the sweeps keep only their means, so the 256 rollouts are run a second time). The map is
    kept only when it lowers the error by more than MAP_MIN_Z standard errors of the paired
    per-target differences: on a model whose achieved value hardly rises with the return, a
    map fitted to noise conditions on extreme returns and can do worse at the ends than no
    map (docs/levers.md). Returns {"map": TargetMap or None (not kept), "mad":
    error with the map or None, "baseline": error without, "z": improvement / its standard
    error or None}. ``bar``, if given, advances by the rollouts (len(grid) + 2 len(targets);
    its total shrinks by the last two when no map is fitted)."""
    scorer = scorer or Scorer(policy.objectives)
    cfg = GenerationConfig(temperature=temperature, seed=seed + 1, guidance=guidance,
                         target_map=False)
    res = rollout(policy, grid, cfg, scorer)
    if bar is not None:
        bar.update(len(grid))
    computed = ~policy.objectives.measured()  # [K]: a measured objective is not observed
    achieved = np.stack([r.achieved for r in res])  # [M, K]
    achieved[:, ~computed] = np.nan
    fitted = fit_target_map(grid, achieved)
    out: dict = {"map": None, "mad": None, "baseline": None, "z": None}
    if fitted is None:
        if bar is not None:
            bar.total -= 2 * len(targets)
            bar.refresh()
        return out
    sampling = {**policy.metadata.get("sampling", {}), "target_map": fitted.to_json()}
    mapped = replace(policy, metadata={**policy.metadata, "sampling": sampling})
    cfg = GenerationConfig(temperature=temperature, seed=seed, guidance=guidance)
    off = calibration_errors(policy, targets, replace(cfg, target_map=False), scorer)  # [N, Kc]
    if bar is not None:
        bar.update(len(targets))
    on = calibration_errors(mapped, targets, cfg, scorer)
    if bar is not None:
        bar.update(len(targets))
    out.update(mad=float(_nanmean(on)), baseline=float(_nanmean(off)), z=paired_z(off, on))
    if out["z"] is not None and out["z"] > MAP_MIN_Z:
        out["map"] = fitted
    return out


def paired_z(before: np.ndarray, after: np.ndarray) -> float | None:
    """The mean per-row improvement (row means of ``before`` minus those of ``after``, both
    [N, K] errors, NaN skipped) over its standard error; None with fewer than two rows."""
    d = _nanmean(before, 1) - _nanmean(after, 1)  # [N]
    d = d[np.isfinite(d)]
    if len(d) < 2:
        return None
    se = max(float(d.std(ddof=1) / np.sqrt(len(d))), 1e-12)  # finite, for the JSON
    return float(d.mean() / se)


def map_grid(returns: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """The [n, K] returns a target map is fitted on, from validation ``returns`` [N, K]:
    for one objective evenly spaced from p01 to p99.5 (wider than the calibration targets'
    p05-p95, to reach their ends); for several, drawn validation return vectors (seed + 1:
    other molecules than the targets'). Empty when there is no complete row or n < 1."""
    returns = np.asarray(returns, dtype=np.float64).reshape(len(returns), -1)
    if n < 1 or returns.shape[1] == 0 or not (~np.isnan(returns).any(1)).any():
        return returns[:0]
    if returns.shape[1] == 1:
        return target_sweep(returns, n, 1.0, 99.5)
    return sampled_targets(returns, n, seed + 1)


def calibration_targets(returns: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """The [n, K] targets the sampling defaults are chosen on, from validation ``returns``
    [N, K]: for one objective n values evenly spaced from p05 to p95 (the range users ask
    for, weighted as the quality benchmark weighs it, and the same every time: only the
    rollouts are random); for several, the return vectors of n validation molecules drawn
    (seeded, :func:`dt.generate.evaluation.sampled_targets`), so that every combination is one a real
    molecule has. bench/calibration.py measured the evenly spaced targets as the steadier
    judge (docs/levers.md). A prior (K = 0) gets [n, 0]; no complete
    row, or n < 1, gives no targets (calibration is skipped)."""
    returns = np.asarray(returns, dtype=np.float64).reshape(len(returns), -1)
    if n < 1 or not (~np.isnan(returns).any(1)).any():
        return returns[:0]
    if returns.shape[1] == 0:  # a prior: nothing to target
        return np.zeros((n, 0))
    if returns.shape[1] == 1:
        return target_sweep(returns, n)
    return sampled_targets(returns, n, seed)


def mark_calibration_started(path: str | Path) -> None:
    """Record in a checkpoint's config that its calibration has begun
    (``metadata.sampling.calibration``; the file is replaced atomically), so that a run
    killed before the calibration ends is refused by ``Policy.load`` rather than used with
    its uncalibrated defaults. ValueError (one line) if the checkpoint does not load."""
    from dt.train.checkpoint import load_model

    config = load_model(str(path)).config
    config.metadata["sampling"] = {**config.metadata.get("sampling", {}),
                                   "calibration": CALIBRATION_STARTED}
    write_text_atomic(Path(path) / "config.json", config.to_json_string())


def calibrate_checkpoint(path: str | Path, targets: np.ndarray,
                         temperatures=TEMPERATURES, weights=GUIDANCE_WEIGHTS,
                         seed: int = 0, grid: np.ndarray | None = None,
                         reference: dict | None = None) -> dict:
    """Choose a checkpoint's sampling defaults on validation molecules and save them in its
    config (``metadata.sampling``; the file is replaced atomically).

    ``targets`` [N, K] are calibration targets (:func:`calibration_targets`; temperature
    and, for a model trained with return dropout, guidance are chosen by the calibration
    error on them; a prior, K = 0, skips both). ``grid`` [M, K] (:func:`map_grid`) fits a
    target map, saved when it lowers the error significantly (:func:`calibrate_target_map`);
    without a grid, or when it does not, the checkpoint has none (a map saved before belongs
    to the old temperature and guidance, and is dropped). ``reference``
    (:func:`realism_reference`) is what real molecules give at the targets, for the realism
    checks (None: uniqueness only). Returns {"temperature": sweep, "guidance": sweep or None,
    "target_map": result or None, "reference": reference, "seconds": wall time}; the time is also saved as
    ``metadata.stage_seconds.calibration``. A progress bar counts the rollouts
    (``dt.utils.cli.bar_options``).
    """
    started = time.perf_counter()
    mark_calibration_started(path)  # until the choices below are saved
    policy = Policy.load(path, unfinished_ok=True)
    sampling = dict(policy.model.config.metadata.get("sampling", {}))
    # validation likelihoods recorded by an older calibration, for a retired --reject_unlikely
    for retired in ("validation_min_step_loglik", "validation_illegal_steps"):
        sampling.pop(retired, None)
    result: dict = {"temperature": None, "guidance": None, "target_map": None,
                    "reference": reference,
                    # the errors are in units of the training returns' sd; one objective:
                    # multiply by this to read them in the objective's own units
                    "scale": policy.spec.return_scale, "names": policy.names}
    # a model of measured objectives only has nothing to calibrate against: its defaults
    # (temperature, no guidance) stay
    sweep = bool(policy.conditional and len(targets) and not policy.objectives.measured().all())
    pairs = len(temperatures) * (len(weights) if policy.model.has_null_return else 1)
    total = ((pairs * len(targets) + (len(grid) + 2 * len(targets) if grid is not None
                                      and len(grid) else 0)) if sweep else 0)
    with Scorer(policy.objectives, workers=default_workers()) as scorer, \
            tqdm(total=total, desc="calibration", unit="mol", **bar_options()) as bar:
        if sweep:
            chosen = choose_sampling(policy, targets, temperatures, weights, seed, scorer, grid,
                                     reference, bar)
            temp, guide, mapped = chosen["temperature"], chosen["guidance"], chosen["target_map"]
            for stale in ("target_map", "target_map_mad", "guidance_checks"):
                sampling.pop(stale, None)
            sampling.update(temperature=temp["best"], calibrated=True,
                            calibration_mad={str(k): v for k, v in temp["mad"].items()},
                            calibration_checks={str(k): v for k, v in temp["checks"].items()},
                            calibration_grid=chosen["grid"], calibration_reference=reference,
                            calibration_targets=len(targets))
            if guide is not None:
                sampling.update(guidance=guide["best"],
                                guidance_mad={str(k): v for k, v in guide["mad"].items()},
                                guidance_checks={str(k): v for k, v in guide["checks"].items()})
            if mapped is not None:  # both errors, kept or not: the record says why
                sampling["target_map_mad"] = {"off": mapped["baseline"], "on": mapped["mad"],
                                              "z": mapped["z"]}
                if mapped["map"] is not None:
                    sampling["target_map"] = mapped["map"].to_json()
            result.update(chosen)
    config = policy.model.config
    config.metadata["sampling"] = {**sampling, "calibration": CALIBRATION_FINISHED}
    result["seconds"] = round(time.perf_counter() - started, 1)
    config.metadata["stage_seconds"] = {**config.metadata.get("stage_seconds", {}),
                                        "calibration": result["seconds"]}
    write_text_atomic(Path(path) / "config.json", config.to_json_string())  # never half-written
    return result


def calibrate_on_data(path: str | Path, data: LoadedData, n: int, seed: int = 0,
                      target_map: bool = False) -> dict:
    """:func:`calibrate_checkpoint` on the validation split of ``data`` (on the training split
    when it has none): n :func:`calibration_targets` of its returns, judged for realism
    against that split's molecules nearest them (:func:`realism_reference`), with
    ``target_map`` a target map fitted on n more (:func:`map_grid`). The result also says
    which split was used ("source"). ValueError for n < 1 (a calibration on no target chooses
    nothing)."""
    if n < 1:
        raise ValueError(f"calibration needs at least 1 target, got {n} (0 rollouts: skip it)")
    mark_calibration_started(path)  # before the realism reference, which takes a while too
    source = data.validation if data.validation is not None and len(data.validation) else None
    name = "validation" if source is not None else "train"
    source = source if source is not None else data.train
    targets = calibration_targets(source.returns, n, seed)  # [n, 0]: a prior
    result = calibrate_checkpoint(path, targets, seed=seed,
                                  grid=map_grid(source.returns, n, seed) if target_map else None,
                                  reference=realism_reference(source.smiles, source.returns,
                                                              targets))
    result["source"] = name
    return result
