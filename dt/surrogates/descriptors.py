"""How common a molecule's fragments are in the logs and how complex its skeleton is: the
linear part of the surrogate's kernel (``dt.surrogates.kernel``).

The MinMax kernel compares molecules by the fragments they share, so it predicts a new
molecule from the training molecules that share its fragments; a fragment that no training
molecule has simply drops out of the comparison, and a skeleton unlike the data's (a
bridged or spiro system, many stereocentres, a large ring) is read as nothing in particular.
A policy's candidates carry exactly such things more often than the data do, and the
kernel then predicts them as ordinary molecules. These eight descriptors say it in numbers:

* ``fragment_commonness``: the mean, over the molecule's Morgan environments (radius 2,
  unfolded, counted with multiplicity), of log(1 + the number of training molecules that
  have the environment);
* ``unseen_fragments``: the share of its environments that no training molecule has;
* ``heavy_atoms`` and ``rings`` (the SSSR count);
* ``stereocentres``, ``spiro_atoms`` and ``bridgehead_atoms``, each as log10(1 + count); a
  stereocentre counts whether it is assigned or not;
* ``macrocycle``: 1 for a molecule with a ring of more than 8 atoms, else 0.

For a training molecule the frequencies leave the molecule itself out, so that its own
rare environments count as they will in a new molecule's: seen in no *other* molecule.

These are the terms of Ertl and Schuffenhauer's synthetic accessibility score (fragment
contributions from PubChem frequencies, penalties for size, stereocentres, spiro and
bridgehead atoms and macrocycles). Here the frequencies are counted in the user's own
training molecules and the weights are learned from their logged values, so no score is
computed; but the SA objective gains most from them, because its form is theirs
(docs/surrogate.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from rdkit import Chem
from rdkit.Chem import rdFingerprintGenerator, rdMolDescriptors

DESCRIPTORS = ("fragment_commonness", "unseen_fragments", "heavy_atoms", "rings",
               "stereocentres", "spiro_atoms", "bridgehead_atoms", "macrocycle")
STRUCTURE = DESCRIPTORS[2:]  # read from the molecule alone; the first two need the table
ENV_RADIUS = 2
MACROCYCLE = 8  # a ring of more atoms than this is a macrocycle (as in the SA score)
_ENVGEN = rdFingerprintGenerator.GetMorganGenerator(radius=ENV_RADIUS)


@dataclass
class Skeletons:
    """What the descriptors need of N molecules, from one parse: each molecule's unfolded
    Morgan environments in CSR form (molecule n's are ``ids[indptr[n]:indptr[n + 1]]``, each
    once, with ``counts``) and its structure counts [N, len(STRUCTURE)] (NaN rows for a
    molecule that did not parse)."""

    indptr: np.ndarray  # [N + 1] int64
    ids: np.ndarray  # [nnz] int64 environment ids
    counts: np.ndarray  # [nnz] int64, >= 1
    structure: np.ndarray  # [N, 6] float64

    def __len__(self) -> int:
        return len(self.indptr) - 1

    @property
    def ok(self) -> np.ndarray:
        """[N] bool: the molecules that parsed (and so have environments)."""
        return np.diff(self.indptr) > 0

    def take(self, rows: np.ndarray) -> Skeletons:
        """The molecules ``rows``, in that order."""
        indptr, idx = csr_rows(self.indptr, rows)
        return Skeletons(indptr, self.ids[idx], self.counts[idx], self.structure[rows])


def run_index(lengths: np.ndarray) -> np.ndarray:
    """[Σ lengths] int64: 0 .. n - 1 for each run length n, concatenated."""
    lengths = np.asarray(lengths, dtype=np.int64)
    return np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)


def csr_rows(indptr: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``rows`` of a CSR layout, in that order: (their row pointers [len(rows) + 1],
    the indices of their entries in the old layout's arrays)."""
    lo, lengths = indptr[rows], indptr[rows + 1] - indptr[rows]
    return (np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            np.repeat(lo, lengths) + run_index(lengths))


def pack_rows(rows: Sequence[tuple[np.ndarray, ...] | None], dtypes: Sequence[type]
              ) -> tuple[np.ndarray, list[np.ndarray]]:
    """Per-molecule rows of equally long arrays (None: a molecule with none) as one CSR
    layout: (row pointers [len(rows) + 1] int64, each array concatenated, as ``dtypes``)."""
    kept = [r for r in rows if r is not None]
    lengths = [0 if r is None else len(r[0]) for r in rows]
    arrays = [np.concatenate([r[i] for r in kept]).astype(dt) if kept else np.zeros(0, dt)
              for i, dt in enumerate(dtypes)]
    return np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64), arrays


def _structure(mol: Chem.Mol) -> list[float]:
    """The STRUCTURE counts of one molecule."""
    rings = mol.GetRingInfo()
    centres = Chem.FindMolChiralCenters(mol, includeUnassigned=True,
                                        useLegacyImplementation=False)
    return [float(mol.GetNumHeavyAtoms()), float(rings.NumRings()),
            float(np.log10(1 + len(centres))),
            float(np.log10(1 + rdMolDescriptors.CalcNumSpiroAtoms(mol))),
            float(np.log10(1 + rdMolDescriptors.CalcNumBridgeheadAtoms(mol))),
            float(any(len(r) > MACROCYCLE for r in rings.AtomRings()))]


Row = tuple[np.ndarray, np.ndarray, list[float]] | None  # one molecule's (ids, counts, structure)


def skeleton_row(mol: Chem.Mol | None) -> Row:
    """One molecule's part of :class:`Skeletons` (None for no molecule or no atoms)."""
    if mol is None or not mol.GetNumAtoms():
        return None
    env = _ENVGEN.GetSparseCountFingerprint(mol).GetNonzeroElements()  # {id: count}
    return (np.fromiter(env.keys(), np.int64, len(env)),
            np.fromiter(env.values(), np.int64, len(env)), _structure(mol))


def skeletons_of_rows(rows: Sequence[Row]) -> Skeletons:
    """The :class:`Skeletons` of :func:`skeleton_row` results, in order."""
    indptr, (ids, counts) = pack_rows([None if r is None else r[:2] for r in rows],
                                      (np.int64, np.int64))
    structure = np.full((len(rows), len(STRUCTURE)), np.nan)
    for i, r in enumerate(rows):
        if r is not None:
            structure[i] = r[2]
    return Skeletons(indptr, ids, counts, structure)


def skeletons(mols: Sequence[Chem.Mol | None]) -> Skeletons:
    """The :class:`Skeletons` of parsed molecules (None for one that did not parse)."""
    return skeletons_of_rows([skeleton_row(m) for m in mols])


@dataclass
class FragmentTable:
    """How many training molecules have each Morgan environment: ``ids`` [F] sorted int64,
    ``molecules`` [F] int64 (each >= 1)."""

    ids: np.ndarray
    molecules: np.ndarray

    @classmethod
    def count(cls, train: Skeletons) -> FragmentTable:
        """The table of the parsed molecules of ``train`` (each lists an environment once)."""
        ids, molecules = np.unique(train.ids, return_counts=True)
        return cls(ids.astype(np.int64), molecules.astype(np.int64))

    def molecules_with(self, ids: np.ndarray) -> np.ndarray:
        """[len(ids)] int64: the training molecules that have each environment (0: none)."""
        if not len(self.ids):
            return np.zeros(len(ids), np.int64)
        at = np.searchsorted(self.ids, ids).clip(max=len(self.ids) - 1)
        return np.where(self.ids[at] == ids, self.molecules[at], 0)


def describe(sk: Skeletons, table: FragmentTable, leave_out: bool = False) -> np.ndarray:
    """[N, len(DESCRIPTORS)] float64 raw descriptors (module docstring); NaN rows for a
    molecule that did not parse. ``leave_out``: the molecules are the table's own, each left
    out of its own frequencies."""
    seen = table.molecules_with(sk.ids) - int(leave_out)  # [nnz] other molecules with each
    w = sk.counts.astype(np.float64)
    starts = sk.indptr[:-1][sk.ok]
    total = np.add.reduceat(w, starts) if len(w) else np.zeros(0)  # [N ok]
    out = np.full((len(sk), len(DESCRIPTORS)), np.nan)
    if len(w):
        out[sk.ok, 0] = np.add.reduceat(w * np.log1p(np.maximum(seen, 0)), starts) / total
        out[sk.ok, 1] = np.add.reduceat(w * (seen <= 0), starts) / total
    out[:, 2:] = sk.structure  # NaN rows already where a molecule did not parse
    return out
