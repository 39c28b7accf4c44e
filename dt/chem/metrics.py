"""Metrics for sets of generated molecules (MOSES-style) and for return calibration.

Every set metric takes a sequence of SMILES that may hold invalid entries (None, "", text
RDKit cannot parse, non-strings); metrics defined over valid molecules skip them. Molecules
are identified by ``dt.chem.molecules.canonical_smiles`` (stereo dropped), so "OCC" and "CCO" are
one molecule. Each public function parses its input once; ``summarize`` parses once for
all metrics. Mols are not cached across calls: an RDKit Mol costs ~30 KB, so a
process-wide cache of a generation run would hold hundreds of MB.

A metric with nothing to average over returns NaN, never 0.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Collection, Sequence
from typing import Any, NamedTuple

import numpy as np
from rdkit import Chem, DataStructs
from rdkit.Chem import rdFingerprintGenerator
from rdkit.Chem.FilterCatalog import FilterCatalog, FilterCatalogParams

from dt.chem.molecules import canonical_smiles, molecule_hashes, short_hashes, to_mol
from dt.chem.scores import score_mol

FILTER_CATALOGS: tuple[str, ...] = ("PAINS", "BRENK", "NIH", "ZINC")
DEFAULT_FILTERS: tuple[str, ...] = ("PAINS", "BRENK")
# Subsample sizes: diversity is quadratic in molecules, drift's SA score is slow.
MAX_DIVERSITY_MOLECULES = 5000
MAX_DRIFT_MOLECULES = 10_000

# A training set is either canonical SMILES or the sorted hashes of them: int64
# (``dt.chem.molecules.molecule_hashes``) or their int32 top halves (``dt.chem.molecules.short_hashes``), as
# ``dt.data.dataset.load_training_molecules`` returns them.
Training = np.ndarray | Collection[str]


# ----------------------------------------------------------------------------- parsing


def _parse(smiles: Sequence[Any]) -> list[str | None]:
    """[N] canonical keys aligned with ``smiles``; None where invalid."""
    return [canonical_smiles(s) if isinstance(s, str) and s else None for s in smiles]


class _Valid(NamedTuple):
    """The valid molecules of a batch, in input order, duplicates kept: [n_valid] each."""

    mols: list[Chem.Mol]
    keys: list[str]


def _valid(smiles: Sequence[Any]) -> _Valid:
    """Parse ``smiles`` once, keeping the valid molecules and their canonical keys."""
    mols, keys = [], []
    for s in smiles:
        mol = to_mol(s) if isinstance(s, str) else None  # to_mol silences RDKit's parse errors
        if mol is not None:
            mols.append(mol)
            keys.append(canonical_smiles(mol))
    return _Valid(mols, keys)


def _mean(x: Sequence[float] | np.ndarray) -> float:
    x = np.asarray(x, dtype=np.float64)
    x = x[~np.isnan(x)]
    return float(x.mean()) if len(x) else math.nan


def _sd(x: Sequence[float] | np.ndarray) -> float:
    """Sample standard deviation (ddof=1) of the non-NaN values; NaN below 2 values."""
    x = np.asarray(x, dtype=np.float64)
    x = x[~np.isnan(x)]
    return float(x.std(ddof=1)) if len(x) >= 2 else math.nan


# ----------------------------------------------------------------------------- validity etc.


def validity(smiles: Sequence[str | None]) -> float:
    """Fraction of entries RDKit parses (None, "" and non-strings are invalid); NaN if empty."""
    if len(smiles) == 0:
        return math.nan
    return len(_valid(smiles).mols) / len(smiles)


def uniqueness(smiles: Sequence[str | None], k: int | None = None) -> float:
    """Fraction of distinct canonical SMILES among the first ``k`` valid molecules.

    MOSES convention: invalid entries are dropped before truncating, so this is
    "unique@k" over valid molecules. With ``k=None``, or fewer than ``k`` valid molecules,
    all valid molecules are used. NaN when there is no valid molecule.
    """
    return _uniqueness(_valid(smiles).keys, k)


def _uniqueness(keys: list[str], k: int | None) -> float:
    if k is not None and k < 1:
        raise ValueError(f"k must be a positive integer or None, got {k}")
    keys = keys[:k] if k is not None else keys
    return len(set(keys)) / len(keys) if keys else math.nan


def unique_at(smiles: Sequence[str | None], ks: Sequence[int] = (1000, 10000)) -> dict[str, float]:
    """``{"unique@1000": ..., "unique@10000": ...}``: :func:`uniqueness` at each k."""
    keys = _valid(smiles).keys
    return {f"unique@{k}": _uniqueness(keys, k) for k in ks}


# ----------------------------------------------------------------------------- novelty


def _in_training(keys: Sequence[str], training: Training) -> np.ndarray:
    """[N] bool: is each canonical SMILES in ``training`` (see :func:`novelty`)."""
    if isinstance(training, np.ndarray):
        short = training.dtype == np.int32  # a short record: compare top halves
        hashes = training if short else training.astype(np.int64, copy=False)
        if hashes.ndim != 1:
            raise ValueError(f"training hashes must be 1-D, got shape {hashes.shape}")
        if len(hashes) > 1 and not (hashes[:-1] <= hashes[1:]).all():
            raise ValueError("training hashes must be sorted (np.unique(molecule_hashes(...)))")
        if len(keys) == 0 or len(hashes) == 0:
            return np.zeros(len(keys), dtype=bool)
        query = molecule_hashes(list(keys))
        if short:
            query = short_hashes(query)
        pos = np.searchsorted(hashes, query).clip(max=len(hashes) - 1)
        return hashes[pos] == query
    known = training if isinstance(training, (set, frozenset)) else set(training)
    return np.array([k in known for k in keys], dtype=bool)


def is_novel(smiles_list: Sequence[str | None], training: Training) -> np.ndarray:
    """[N] bool, one per input: valid and absent from ``training``.

    Invalid entries are False. Duplicates are judged independently (each copy of a novel
    molecule is True); this is the per-compound column, not the set metric.
    """
    keys = _parse(smiles_list)
    out = np.zeros(len(keys), dtype=bool)
    rows = [i for i, k in enumerate(keys) if k is not None]
    if rows:
        out[rows] = ~_in_training([keys[i] for i in rows], training)
    return out


def novelty(smiles: Sequence[str | None], training: Training) -> float:
    """Fraction of distinct valid generated molecules that are not in ``training``.

    ``training`` is either a collection of canonical SMILES (``dt.chem.molecules.canonical_smiles``)
    or a sorted int64 array of ``dt.chem.molecules.molecule_hashes`` of them (the record saved with a
    model; int32: their ``dt.chem.molecules.short_hashes``); both give the same answer, up to hash
    collisions (about N / 2**32 per query for a short record of N molecules). Raises ValueError for
    an unsorted hash array. NaN when there is no valid molecule.
    """
    return _novelty(_valid(smiles).keys, training)


def _novelty(keys: list[str], training: Training) -> float:
    distinct = sorted(set(keys))
    if not distinct:
        return math.nan
    return float((~_in_training(distinct, training)).mean())


# ----------------------------------------------------------------------------- diversity


@functools.lru_cache(maxsize=8)
def _morgan(radius: int, bits: int) -> Any:
    return rdFingerprintGenerator.GetMorganGenerator(radius=radius, fpSize=bits)


def internal_diversity(
    smiles: Sequence[str | None],
    radius: int = 2,
    bits: int = 2048,
    max_molecules: int = MAX_DIVERSITY_MOLECULES,
    seed: int = 0,
) -> float:
    """1 - mean Tanimoto similarity over pairs i < j of valid molecules (Morgan bit vectors).

    Duplicates are kept (a set of one molecule repeated has diversity 0) and self-pairs are
    excluded, unlike MOSES's IntDiv, which averages over the full matrix including the
    diagonal. Above ``max_molecules`` valid molecules, a seeded random subset of that size is
    used (the cost is quadratic). NaN with fewer than 2 valid molecules.
    """
    return _internal_diversity(_valid(smiles).mols, radius, bits, max_molecules, seed)


def _internal_diversity(
    mols: list[Chem.Mol], radius: int, bits: int, max_molecules: int, seed: int
) -> float:
    if len(mols) > max_molecules:
        rows = np.random.default_rng(seed).choice(len(mols), size=max_molecules, replace=False)
        mols = [mols[i] for i in np.sort(rows)]
    n = len(mols)
    if n < 2:
        return math.nan
    gen = _morgan(radius, bits)
    fps = [gen.GetFingerprint(m) for m in mols]
    total = 0.0
    for i in range(n - 1):
        total += sum(DataStructs.BulkTanimotoSimilarity(fps[i], fps[i + 1:]))
    return 1.0 - total / (n * (n - 1) / 2)


# ----------------------------------------------------------------------------- top-k


def top_k(
    smiles: Sequence[str | None],
    values: Sequence[float] | np.ndarray,
    ks: Sequence[int] = (1, 10, 100),
    largest: bool = True,
) -> dict[str, float]:
    """``{"top1": ..., "top10": ..., "top100": ...}``: mean of the k best values.

    ``values`` [N] is aligned with ``smiles``. Each distinct valid molecule counts once,
    with its best value; invalid molecules and NaN values are skipped. ``largest=False``
    ranks low values as best (e.g. SA). NaN where fewer than k molecules remain;
    ValueError for a k below 1 or misaligned values.
    """
    if any(k < 1 for k in ks):
        raise ValueError(f"every k must be >= 1, got {tuple(ks)}")
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (len(smiles),):
        raise ValueError(f"values shape {values.shape} does not match {len(smiles)} SMILES")
    keys = _parse(smiles)
    best: dict[str, float] = {}
    for key, v in zip(keys, values):
        if key is None or math.isnan(v):
            continue
        old = best.get(key)
        if old is None or (v > old if largest else v < old):
            best[key] = float(v)
    ranked = np.sort(np.array(list(best.values()), dtype=np.float64))
    if largest:
        ranked = ranked[::-1]
    return {f"top{k}": float(ranked[:k].mean()) if len(ranked) >= k else math.nan for k in ks}


# ----------------------------------------------------------------------------- calibration


def _rankdata(x: np.ndarray) -> np.ndarray:
    """1-based ranks of a 1-D array, ties given the mean of the ranks they span."""
    order = np.argsort(x, kind="stable")
    xs = x[order]
    starts = np.r_[True, xs[1:] != xs[:-1]]  # first position of each run of equal values
    bounds = np.flatnonzero(np.r_[starts, True])  # run i spans sorted positions [b_i, b_(i+1))
    mean_rank = (bounds[:-1] + 1 + bounds[1:]) / 2.0  # mean of 1-based ranks b_i+1 .. b_(i+1)
    ranks = np.empty(len(x), dtype=np.float64)
    ranks[order] = mean_rank[np.cumsum(starts) - 1]
    return ranks


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation (Pearson on tie-averaged ranks) of two finite [N] arrays.

    NaN when N < 2 or either side is constant.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if len(x) < 2:
        return math.nan
    rx = _rankdata(x) - (len(x) + 1) / 2.0  # mean rank is (N + 1) / 2, ties included
    ry = _rankdata(y) - (len(y) + 1) / 2.0
    denom = math.sqrt(float(rx @ rx) * float(ry @ ry))
    return float(rx @ ry) / denom if denom > 0 else math.nan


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


# ----------------------------------------------------------------------------- drift


def _profile(valid: _Valid, max_molecules: int | None, seed: int) -> dict:
    """QED, SA and heavy-atom count of the valid molecules (each distinct one scored once)."""
    mols, keys = valid
    if max_molecules is not None and len(mols) > max_molecules:
        rows = np.sort(np.random.default_rng(seed).choice(len(mols), max_molecules, replace=False))
        mols, keys = [mols[i] for i in rows], [keys[i] for i in rows]
    scored: dict[str, tuple[float, float]] = {}
    for m, k in zip(mols, keys):
        if k not in scored:
            scored[k] = (score_mol("qed", m), score_mol("sa", m))
    return {
        "qed": [scored[k][0] for k in keys],
        "sa": [scored[k][1] for k in keys],
        "heavy_atoms": [m.GetNumHeavyAtoms() for m in mols],
    }


def drift(
    smiles: Sequence[str | None],
    reference_smiles: Sequence[str | None],
    max_molecules: int | None = MAX_DRIFT_MOLECULES,
    seed: int = 0,
) -> dict[str, float]:
    """Property drift of generated molecules from a reference set (e.g. the training set).

    Returns {"qed_mean", "qed_sd", "ref_qed_mean", "ref_qed_sd", "sa_mean", "sa_sd",
    "ref_sa_mean", "ref_sa_sd", "heavy_atoms_mean", "ref_heavy_atoms_mean"} over the valid
    molecules of each side, duplicates kept (it describes what was generated). sd is the
    sample standard deviation (ddof=1). Failed scores are skipped; an empty side gives NaN.
    Each side larger than ``max_molecules`` is subsampled (seeded), since SA is slow.
    """
    return _drift(_valid(smiles), _valid(reference_smiles), max_molecules, seed)


def _drift(gen: _Valid, ref: _Valid, max_molecules: int | None, seed: int) -> dict[str, float]:
    out: dict[str, float] = {}
    for prefix, side in (("", gen), ("ref_", ref)):
        p = _profile(side, max_molecules, seed)
        out[f"{prefix}qed_mean"] = _mean(p["qed"])
        out[f"{prefix}qed_sd"] = _sd(p["qed"])
        out[f"{prefix}sa_mean"] = _mean(p["sa"])
        out[f"{prefix}sa_sd"] = _sd(p["sa"])
        out[f"{prefix}heavy_atoms_mean"] = _mean(p["heavy_atoms"])
    return out


# ----------------------------------------------------------------------------- filters


@functools.lru_cache(maxsize=len(FILTER_CATALOGS))
def _catalog(name: str) -> FilterCatalog:
    params = FilterCatalogParams()
    params.AddCatalog(getattr(FilterCatalogParams.FilterCatalogs, name))
    return FilterCatalog(params)


def _catalog_names(catalogs: Sequence[str]) -> list[str]:
    """The upper-case FilterCatalog names of ``catalogs``; ValueError naming any unknown one."""
    names = [c.upper() for c in catalogs]
    unknown = [c for c in names if c not in FILTER_CATALOGS]
    if unknown:
        raise ValueError(f"unknown filter catalog(s) {', '.join(unknown)}; "
                         f"known: {', '.join(c.lower() for c in FILTER_CATALOGS)}")
    return names


def filter_pass_rate(
    smiles: Sequence[str | None], catalogs: Sequence[str] = DEFAULT_FILTERS
) -> dict[str, float]:
    """Fraction of valid molecules matching no entry of each RDKit FilterCatalog.

    ``catalogs`` are names from PAINS, BRENK, NIH, ZINC (case-insensitive). Returns one key
    per catalog (upper-case name) plus "all": passing every listed catalog. MOSES filters
    with its own MCF list, which RDKit does not ship, so the default here is PAINS + Brenk
    and the numbers are not MOSES's "Filters". Duplicates are kept. NaN values when there
    is no valid molecule; ValueError for an unknown catalog name.
    """
    return _filter_pass_rate(_valid(smiles), catalogs)


def _filter_pass_rate(valid: _Valid, catalogs: Sequence[str]) -> dict[str, float]:
    names = _catalog_names(catalogs)
    mols, keys = valid
    if not mols:
        return {**{c: math.nan for c in names}, "all": math.nan}
    hits_by_key: dict[str, list[bool]] = {}  # each distinct molecule matched once
    for m, k in zip(mols, keys):
        if k not in hits_by_key:
            hits_by_key[k] = [_catalog(c).HasMatch(m) for c in names]
    hits = np.array([hits_by_key[k] for k in keys], dtype=bool)  # [n_valid, n_catalogs]
    out = {c: float((~hits[:, j]).mean()) for j, c in enumerate(names)}
    out["all"] = float((~hits.any(axis=1)).mean())
    return out


def alert_frequencies(smiles: Sequence[str | None],
                      catalogs: Sequence[str] = DEFAULT_FILTERS) -> dict[str, float]:
    """Which alerts of the named RDKit FilterCatalogs the valid molecules of ``smiles`` carry:
    {alert description: fraction of valid molecules matching it}, most frequent first
    (duplicates kept, as :func:`filter_pass_rate`; a molecule counts once per alert). Empty
    when no molecule is valid or none matches; ValueError for an unknown catalog name."""
    names = _catalog_names(catalogs)
    mols, keys = _valid(smiles)
    per_key: dict[str, set[str]] = {}  # each distinct molecule matched once
    for m, k in zip(mols, keys):
        if k not in per_key:
            per_key[k] = alerts_of(m, names)
    counts: dict[str, int] = {}
    for k in keys:
        for alert in per_key[k]:
            counts[alert] = counts.get(alert, 0) + 1
    return {a: n / len(keys) for a, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))}


def alerts_of(mol: Chem.Mol, catalogs: Sequence[str] = DEFAULT_FILTERS) -> set[str]:
    """The descriptions of the alerts of the named RDKit FilterCatalogs that ``mol`` matches
    (empty for a clean molecule); ValueError for an unknown catalog name."""
    return {e.GetDescription() for c in _catalog_names(catalogs)
            for e in _catalog(c).GetMatches(mol)}


def passes_filters(mol: Chem.Mol | None, catalogs: Sequence[str] = DEFAULT_FILTERS) -> bool:
    """True when ``mol`` matches no entry of the named RDKit FilterCatalogs (False for None).
    ValueError for an unknown catalog name."""
    names = _catalog_names(catalogs)
    return mol is not None and not any(_catalog(c).HasMatch(mol) for c in names)


# ----------------------------------------------------------------------------- rings

LARGE_RING = 8  # MOSES has no ring of 8 or more atoms; a model's such rings are its drift


def largest_ring(mol: Chem.Mol) -> int:
    """Atoms in the largest ring of the smallest set of smallest rings (0 if acyclic)."""
    return max((len(r) for r in mol.GetRingInfo().AtomRings()), default=0)


def large_ring_fraction(smiles: Sequence[str | None], size: int = LARGE_RING) -> float:
    """Fraction of valid molecules with a ring of at least ``size`` atoms (NaN if none
    is valid). Duplicates are kept."""
    mols = _valid(smiles).mols
    return _mean([largest_ring(m) >= size for m in mols]) if mols else math.nan


# ----------------------------------------------------------------------------- summary


def summarize(
    smiles: Sequence[str | None],
    training: Training | None = None,
    reference_smiles: Sequence[str | None] | None = None,
) -> dict[str, float]:
    """One flat dict of set metrics for a generated batch, ready to log or write as JSON.

    Keys: n, n_valid, validity, uniqueness, internal_diversity, pass_<CATALOG> and pass_all
    (PAINS, BRENK), ring8_fraction (a ring of 8+ atoms), plus novelty when ``training`` is given and the :func:`drift` keys when
    ``reference_smiles`` is given. Invalid entries are tolerated as in each metric.
    """
    valid = _valid(smiles)  # parsed once for every metric below
    out: dict[str, float] = {
        "n": len(smiles),
        "n_valid": len(valid.mols),
        "validity": len(valid.mols) / len(smiles) if len(smiles) else math.nan,
        "uniqueness": _uniqueness(valid.keys, None),
    }
    if training is not None:
        out["novelty"] = _novelty(valid.keys, training)
    out["internal_diversity"] = _internal_diversity(valid.mols, 2, 2048, MAX_DIVERSITY_MOLECULES, 0)
    out.update({f"pass_{k}": v for k, v in _filter_pass_rate(valid, DEFAULT_FILTERS).items()})
    out[f"ring{LARGE_RING}_fraction"] = (_mean([largest_ring(m) >= LARGE_RING for m in valid.mols])
                                         if valid.mols else math.nan)
    if reference_smiles is not None:
        out.update(_drift(valid, _valid(reference_smiles), MAX_DRIFT_MOLECULES, 0))
    return out


def drift_profile(smiles: Sequence[str | None], max_molecules: int | None = 1000, seed: int = 0
                  ) -> dict[str, float]:
    """The realism figures printed beside every generation: {"n", "qed_mean", "sa_mean",
    "pass_all" (PAINS + Brenk), "ring8_fraction"} over the valid molecules (of a seeded
    subsample of ``max_molecules`` entries when there are more). Saved with a model for its training molecules,
    so that generation can show both side by side."""
    if max_molecules is not None and len(smiles) > max_molecules:  # before parsing: cheap
        rows = np.sort(np.random.default_rng(seed).choice(len(smiles), max_molecules,
                                                          replace=False))
        smiles = [smiles[i] for i in rows]
    valid = _valid(smiles)
    p = _profile(valid, None, seed)
    return {"n": len(valid.mols), "qed_mean": _mean(p["qed"]), "sa_mean": _mean(p["sa"]),
            "pass_all": _filter_pass_rate(valid, DEFAULT_FILTERS)["all"],
            "ring8_fraction": (_mean([largest_ring(m) >= LARGE_RING for m in valid.mols])
                               if valid.mols else math.nan)}



class FCDReference(NamedTuple):
    """ChemNet activation statistics of a reference set: mean [512] and covariance [512, 512]."""
    mu: np.ndarray
    sigma: np.ndarray
    n: int


def _fcd_package() -> Any:
    try:
        import fcd as fcd_pkg
    except ImportError as e:
        raise ImportError("FCD needs the fcd package: pip install -e .[bench]") from e
    return fcd_pkg


@functools.lru_cache(maxsize=1)
def _chemnet() -> Any:
    return _fcd_package().load_ref_model()


def fcd_reference(smiles: Sequence[str | None]) -> FCDReference:
    """ChemNet statistics of the valid entries of ``smiles``, to compare many sets against one
    reference without recomputing it. Raises ValueError with fewer than two valid molecules."""
    valid = [s for s in smiles if s and to_mol(s) is not None]
    if len(valid) < 2:
        raise ValueError(f"FCD needs at least two valid molecules (got {len(valid)})")
    act = _fcd_package().get_predictions(_chemnet(), valid)  # [n, 512]
    return FCDReference(np.mean(act, axis=0), np.cov(act.T), len(valid))


def fcd(smiles: Sequence[str | None], reference: Sequence[str] | FCDReference) -> float:
    """Fréchet ChemNet Distance between the valid entries of ``smiles`` and ``reference`` (SMILES,
    or ``fcd_reference`` statistics); lower is closer. Uses the ``fcd`` package, whose ChemNet
    weights ship inside it, so nothing is downloaded. Raises ImportError with the install hint
    when it is missing, ValueError with fewer than two valid molecules on either side."""
    ref = reference if isinstance(reference, FCDReference) else fcd_reference(reference)
    gen = fcd_reference(smiles)
    return float(_fcd_package().calculate_frechet_distance(mu1=gen.mu, sigma1=gen.sigma,
                                                           mu2=ref.mu, sigma2=ref.sigma))
