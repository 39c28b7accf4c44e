"""Parsing a batch of generated SMILES, and the set metrics of that batch alone (MOSES-style):
validity, uniqueness, novelty against a training set, internal diversity and top-k values.

Every set metric takes a sequence of SMILES that may hold invalid entries (None, "", text
RDKit cannot parse, non-strings); metrics defined over valid molecules skip them. Molecules
are identified by ``dt.chem.molecules.canonical_smiles`` (stereo dropped), so "OCC" and "CCO" are
one molecule. Each public function parses its input once; ``dt.chem.realism.summarize`` parses
once for all metrics. Mols are not cached across calls: an RDKit Mol costs ~30 KB, so a
process-wide cache of a generation run would hold hundreds of MB.

A metric with nothing to average over returns NaN, never 0. The underscore helpers here
(``_valid``, ``_mean``, ``_sd`` and the ``_<metric>`` forms that take parsed molecules) are
shared with ``dt.chem.realism`` and ``dt.chem.return_calibration``; they are not public API.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Collection, Sequence
from typing import Any, NamedTuple

import numpy as np
from rdkit import Chem, DataStructs
from rdkit.Chem import rdFingerprintGenerator

from dt.chem.molecules import canonical_smiles, molecule_hashes, short_hashes, to_mol

# Diversity is quadratic in molecules: above this many, a seeded subsample is used.
MAX_DIVERSITY_MOLECULES = 5000

# A training set is either canonical SMILES or the sorted hashes of them: int64
# (``dt.chem.molecules.molecule_hashes``) or their int32 top halves
# (``dt.chem.molecules.short_hashes``), as ``dt.data.dataset.load_training_molecules`` returns them.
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
