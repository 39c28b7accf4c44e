"""The surrogate screen: draw k rollouts per compound, keep the one predicted nearest its target.

``generate.py --rerank k`` (``GenerationConfig.rerank``) asks the policy for k candidates per
requested compound and keeps, for each, the candidate whose *predicted* objective values lie
nearest the target. The prediction comes from a surrogate fitted by ``train.py`` on the
training molecules' logged values, never from the objectives themselves, so the screen calls
no oracle: it is the generate-then-screen step of a campaign, with the QSAR model the logs
allow.

* Surrogate: :class:`dt.surrogates.kernel.KernelSurrogate`, kernel ridge regression with the MinMax
  kernel over Morgan count fingerprints plus a linear kernel on descriptors of fragment
  commonness and skeletal complexity (``dt.surrogates.descriptors``), fitted on every objective: the
  training split's final molecules and their returns (a return is the final molecule's
  value: dense rewards sum to it, a terminal one is it). Scored on the validation split (R²,
  MAE in ``surrogate/surrogate.json`` and the model's metadata). Fitting takes seconds to a
  minute (one Cholesky factorisation of the [N, N] kernel). The surrogate of an older molDT
  (the ridge ensemble of ``dt.mdp.proxy`` in ``surrogate/proxy.json``, or the MinMax-only
  kernel of format 1) is a one-line error at load that names the command rebuilding it.
* Choice: the smallest sum over objectives of ((prediction − target) / training sd)²; the
  first such candidate on a tie, a candidate that is no molecule never. With
  ``--screen_uncertainty`` u > 0 (default 0), u spread² / training sd² is added for each
  objective, where the spread is the kernel's posterior standard deviation
  (``dt.surrogates.kernel``); u 1 makes it the expected squared distance.
  Weighing the spread guards the screen against the winner's curse (among many candidates,
  the one predicted nearest is often one the surrogate misjudges), but it also prefers the
  simple molecules the training set covers densely, so it is off by default (figures in
  docs/screen.md). Among the compounds of one call the screen keeps a molecule once where it
  can: a request whose nearest candidate an earlier request already kept takes its nearest
  one not yet kept, and a round of resampling (``dt.generate.selection.draw``) avoids the
  earlier rounds' compounds alike. Without that, a sharper screen returns the same
  well-predicted compound for several requests; the policy's own repeats stay visible with
  ``--rerank 1``.
* Preferences (``--screen_prefers``, :func:`dt.data.limits.screen_tier`): before the
  distance, a request prefers its candidates within the training corpus's limits (no alert
  the corpus lacks, no ring size it lacks), then new molecules; the nearest of the best such
  tier is kept. ``--screen_prefers none`` ranks by the distance alone.

The screen narrows the spread of what the policy proposes and, by its preferences, chooses
among the policy's candidates; it cannot make the policy itself more realistic or more novel
(its own figures are those of ``--rerank 1``).

On disk: ``surrogate/`` in the model directory (``surrogate.safetensors`` and
``surrogate.json``: safetensors and JSON, nothing unpickled).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Collection, Sequence
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from dt.data.dataset import LoadedData
from dt.mdp.proxy import CONFIG as PROXY_CONFIG
from dt.surrogates.kernel import (CONFIG, MIN_TRAIN, MIN_VALIDATION, KernelConfig, KernelError,
                                  KernelSurrogate, OutdatedSurrogate, featurize, fit_kernel,
                                  fit_work)
from dt.utils.cli import bar_options

SURROGATE_DIR = "surrogate"  # inside a model directory
Surrogate = KernelSurrogate  # the one surrogate a model directory holds


def _finite_rows(smiles, returns: np.ndarray) -> tuple[list[str], np.ndarray]:
    """The molecules whose every return is finite (a measured one may be missing)."""
    returns = np.asarray(returns, dtype=np.float64).reshape(len(smiles), -1)
    keep = np.isfinite(returns).all(1)
    return [s for s, k in zip(smiles, keep) if k], returns[keep]


def fit_surrogate(data: LoadedData, names: list[str],
                  cfg: KernelConfig | None = None) -> KernelSurrogate | None:
    """The surrogate of a scored dataset's objectives ``names``: fitted (``cfg``, default
    :class:`dt.surrogates.kernel.KernelConfig`) on the training split's final molecules and returns,
    scored on the validation split. None for a dataset without objectives (a prior's),
    without a validation split, or with fewer usable molecules than
    :data:`dt.surrogates.kernel.MIN_TRAIN` / :data:`dt.surrogates.kernel.MIN_VALIDATION`.
    A progress bar shows the share done and the time left (an estimate:
    :func:`dt.surrogates.kernel.fit_work`)."""
    if not names or data.validation is None:
        return None
    smiles, y = _finite_rows(data.train.smiles, data.train.returns)
    val_smiles, val_y = _finite_rows(data.validation.smiles, data.validation.returns)
    work = len(smiles) + len(val_smiles) + fit_work(len(smiles), len(val_smiles))
    with tqdm(total=work, desc="surrogate fit", dynamic_ncols=True, postfix="fingerprints",
              bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}{postfix}]",
              **bar_options()) as bar:
        mols, val_mols = featurize(smiles, bar), featurize(val_smiles, bar)
        if mols.ok.sum() < MIN_TRAIN or val_mols.ok.sum() < MIN_VALIDATION:
            return None
        return fit_kernel(mols, y, list(names), val_mols, val_y, cfg, bar=bar)


def fit_for_screen(data: LoadedData, names: list[str],
                   cfg: KernelConfig | None = None) -> KernelSurrogate:
    """:func:`fit_surrogate`, for a model that has none but is asked to screen (a benchmark's
    model trained before the screen existed); ValueError (one line) when none can be fitted."""
    surrogate = fit_surrogate(data, names, cfg)
    if surrogate is None:
        raise ValueError("too few scored molecules (training and validation) to fit a "
                         "surrogate for the screen")
    return surrogate


def r2_text(validation: dict) -> str:
    """"validation R² qed 0.57, ..." for a printed line, from a surrogate's ``validation``
    (or its :func:`summary`'s)."""
    return "validation R² " + ", ".join(f"{n} {v:.2f}" for n, v in
                                       validation.get("r2", {}).items())


def save_surrogate(surrogate: Surrogate | None, model_dir: str | Path) -> None:
    """Write ``model_dir/surrogate`` (atomically, file by file), after removing an earlier
    model's from a reused directory (with None, only that)."""
    d = Path(model_dir) / SURROGATE_DIR
    shutil.rmtree(d, ignore_errors=True)
    if surrogate is not None:
        surrogate.save(d)


def load_surrogate(model_dir: str | Path) -> Surrogate | None:
    """The :class:`KernelSurrogate` in ``model_dir/surrogate``, or None if the model has none.
    Raises KernelError (a ProxyError, one line) for a corrupt one, and for one an older molDT
    wrote (the ridge ensemble, or kernel format 1), naming the command that rebuilds it."""
    d = Path(model_dir) / SURROGATE_DIR
    if not d.exists():
        return None
    if (d / PROXY_CONFIG).exists() and not (d / CONFIG).exists():
        raise KernelError(f"{d} was written by an older molDT (the ridge-ensemble surrogate); "
                          f"{retrain_command(model_dir)}")
    try:
        return KernelSurrogate.load(d)
    except OutdatedSurrogate as err:
        raise KernelError(f"{err}; {retrain_command(model_dir)}") from None


def retrain_command(model_dir: str | Path) -> str:
    """What rebuilds a model's surrogate: train.py fits it at the end of training, and has
    no refit-only mode, so the model is retrained into its own directory."""
    return (f"retrain the model to refit it: python train.py --dataset DATASET "
            f"--output_dir {model_dir} (DATASET: the one it was trained on)")


def summary(surrogate: Surrogate) -> dict:
    """What the model's metadata records of its surrogate: objectives, molecules, validation."""
    return {"objectives": surrogate.names,
            "training_molecules": surrogate.info.get("training_molecules"),
            "validation": surrogate.validation}


def choose(predicted: np.ndarray, targets: np.ndarray, scale: np.ndarray, k: int,
           smiles: Sequence[str] | None = None, taken: Collection[str] = (),
           tier: Callable[[str], int] | None = None, spread: np.ndarray | None = None,
           uncertainty: float = 1.0) -> np.ndarray:
    """The kept candidate of each of N groups of k consecutive candidates: the one of the
    smallest expected squared distance (:func:`expected_squared_distance`).

    Args:
        predicted: [N k, K] surrogate predictions (NaN: not a molecule).
        targets: [N, K] the requested targets, in the objectives' units.
        scale: [K] the objectives' training sd (the distance's units).
        k: candidates per group.
        smiles: [N k] the candidates' canonical SMILES, or None. Given, the groups choose in
            order, and a group whose nearest candidate an earlier group already kept keeps
            its nearest one not yet kept (its nearest still, when all k are kept already).
        taken: molecules kept before this call (an earlier round's), avoided the same way.
        tier: ranks a candidate's SMILES before its distance (0 the best:
            :func:`dt.data.limits.screen_tier`); needs ``smiles``. A group keeps its
            nearest candidate of the lowest tier among those not yet kept. Called lazily,
            nearest first, until a candidate of tier 0 turns up.
        spread: [N k, K] the predictions' standard deviations (NaN: none known), or None.
        uncertainty: the spread's weight u in the distance (1, the expected squared
            distance; 0: the predictions alone; the screen passes ``--screen_uncertainty``).

    Returns:
        [N] indices into the N k candidates.
    """
    targets = np.asarray(targets, dtype=np.float64).reshape(len(targets), len(scale))
    predicted = np.asarray(predicted, dtype=np.float64).reshape(len(targets), k, len(scale))
    if spread is not None:
        spread = np.asarray(spread, dtype=np.float64).reshape(predicted.shape)
    dist = expected_squared_distance(predicted, targets[:, None, :], scale, spread,
                                     uncertainty)  # [N, k]
    if smiles is None:
        if tier is not None:
            raise ValueError("choose: a tier needs the candidates' SMILES")
        return np.arange(len(targets)) * k + dist.argmin(1)  # argmin: the first on a tie
    if len(smiles) != dist.size:
        raise ValueError(f"choose: {len(smiles)} SMILES for {dist.size} candidates")
    keep, kept = np.empty(len(targets), dtype=np.int64), set(taken)
    for i, order in enumerate(np.argsort(dist, axis=1, kind="stable")):  # nearest first
        free = [j for j in order if np.isfinite(dist[i, j]) and smiles[i * k + j] not in kept]
        keep[i] = i * k + (_best_tier(free, [smiles[i * k + j] for j in free], tier)
                           if free else order[0])
        kept.add(smiles[keep[i]])
    return keep


def predicted_distance(predicted: np.ndarray, targets: np.ndarray, scale: np.ndarray
                       ) -> np.ndarray:
    """The screen's distance of predictions [..., K] from targets [..., K] (broadcast): the
    root of the summed squared differences in units of ``scale`` [K] (the objectives'
    training sd); inf where a prediction is NaN (not a molecule)."""
    return np.sqrt(_squared_distance(predicted, targets, scale))


def expected_squared_distance(predicted: np.ndarray, targets: np.ndarray, scale: np.ndarray,
                              spread: np.ndarray | None = None, uncertainty: float = 1.0
                              ) -> np.ndarray:
    """The screen's ranking [...] of predictions [..., K] against targets [..., K]
    (broadcast): Σ ((predicted − target)² + uncertainty spread²) / scale², in units of
    ``scale`` [K] (the objectives' training sd); a NaN spread counts 0 (none known), and a
    NaN prediction (not a molecule) gives inf. Under a Gaussian prediction of standard
    deviation ``spread``, with uncertainty 1, it is the expected squared distance of the true
    values from the target."""
    dist = _squared_distance(predicted, targets, scale)
    if spread is None or not uncertainty:
        return dist
    var = np.nan_to_num((np.asarray(spread, dtype=np.float64) / scale) ** 2, nan=0.0)
    return dist + uncertainty * var.sum(-1)


def _squared_distance(predicted: np.ndarray, targets: np.ndarray, scale: np.ndarray
                      ) -> np.ndarray:
    z = (np.asarray(predicted, dtype=np.float64) - targets) / scale
    return np.where(np.isnan(z).any(-1), np.inf, (z ** 2).sum(-1))


def _best_tier(order: list[int], smiles: list[str], tier: Callable[[str], int] | None) -> int:
    """The first of ``order`` (nearest first) of the lowest tier; stops at a tier 0."""
    if tier is None:
        return order[0]
    best, best_tier = order[0], None
    for j, s in zip(order, smiles):
        t = tier(s)
        if best_tier is None or t < best_tier:
            best, best_tier = j, t
        if t == 0:
            break
    return best
