"""How realistic a generated batch looks: structural alerts (RDKit FilterCatalogs), large
rings, property drift from a reference set, the Fréchet ChemNet Distance, and ``summarize``
and ``drift_profile``, which gather these with the metrics of ``dt.chem.sets`` in one dict.

Inputs may hold invalid entries, skipped as in ``dt.chem.sets``; each public function parses
its input once. A figure with nothing to average over is NaN, never 0.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from rdkit import Chem
from rdkit.Chem.FilterCatalog import FilterCatalog, FilterCatalogParams

from dt.chem.molecules import to_mol
from dt.chem.scores import score_mol
from dt.chem.sets import (
    MAX_DIVERSITY_MOLECULES,
    Training,
    _internal_diversity,
    _mean,
    _novelty,
    _sd,
    _uniqueness,
    _valid,
    _Valid,
)

FILTER_CATALOGS: tuple[str, ...] = ("PAINS", "BRENK", "NIH", "ZINC")
DEFAULT_FILTERS: tuple[str, ...] = ("PAINS", "BRENK")
# Drift scores SA, which is slow: above this many molecules a side is subsampled (seeded).
MAX_DRIFT_MOLECULES = 10_000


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
    return _large_ring_fraction(_valid(smiles).mols, size)


def _large_ring_fraction(mols: list[Chem.Mol], size: int) -> float:
    return _mean([largest_ring(m) >= size for m in mols]) if mols else math.nan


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


# ----------------------------------------------------------------------------- summary


def summarize(
    smiles: Sequence[str | None],
    training: Training | None = None,
    reference_smiles: Sequence[str | None] | None = None,
) -> dict[str, float]:
    """One flat dict of set metrics for a generated batch, ready to log or write as JSON.

    Keys: n, n_valid, validity, uniqueness, internal_diversity, pass_<CATALOG> and pass_all
    (PAINS, BRENK), ring8_fraction (a ring of 8+ atoms), plus novelty when ``training`` is
    given and the :func:`drift` keys when ``reference_smiles`` is given. Invalid entries are
    tolerated as in each metric.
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
    out[f"ring{LARGE_RING}_fraction"] = _large_ring_fraction(valid.mols, LARGE_RING)
    if reference_smiles is not None:
        out.update(_drift(valid, _valid(reference_smiles), MAX_DRIFT_MOLECULES, 0))
    return out


def drift_profile(smiles: Sequence[str | None], max_molecules: int | None = 1000, seed: int = 0
                  ) -> dict[str, float]:
    """The realism figures printed beside every generation: {"n", "qed_mean", "sa_mean",
    "pass_all" (PAINS + Brenk), "ring8_fraction"} over the valid molecules (of a seeded
    subsample of ``max_molecules`` entries when there are more). Saved with a model for its
    training molecules, so that generation can show both side by side."""
    if max_molecules is not None and len(smiles) > max_molecules:  # before parsing: cheap
        rows = np.sort(np.random.default_rng(seed).choice(len(smiles), max_molecules,
                                                          replace=False))
        smiles = [smiles[i] for i in rows]
    valid = _valid(smiles)
    p = _profile(valid, None, seed)
    return {"n": len(valid.mols), "qed_mean": _mean(p["qed"]), "sa_mean": _mean(p["sa"]),
            "pass_all": _filter_pass_rate(valid, DEFAULT_FILTERS)["all"],
            "ring8_fraction": _large_ring_fraction(valid.mols, LARGE_RING)}


# ----------------------------------------------------------------------------- FCD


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
