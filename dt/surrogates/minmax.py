"""Morgan count fingerprints and their MinMax kernel: the surrogate's similarity of two
molecules (``dt.surrogates.kernel``; docs/surrogate.md).

A capped count vector is a set of *tokens* (bit, level): bit i with count c contributes the
tokens (i, 1) .. (i, c). Then Σ min(a_i, b_i) is the number of tokens two molecules share,
and the MinMax kernel Σ min / Σ max is a Tanimoto similarity of token sets, computed as a
sparse [N, T] by dense [T, B] product (T = FP_BITS COUNT_CAP token ids).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from rdkit.Chem import rdFingerprintGenerator
from tqdm.auto import tqdm

from dt.chem.molecules import quiet_rdkit, to_mol
from dt.surrogates.descriptors import (Skeletons, csr_rows, pack_rows, run_index, skeleton_row,
                                       skeletons_of_rows)

FP_RADIUS = 2
FP_BITS = 2048
COUNT_CAP = 16  # counts above this are read as this (a token id is bit * COUNT_CAP + level - 1)
TOKENS = FP_BITS * COUNT_CAP  # token ids: bit * COUNT_CAP + level - 1
# A progress bar's unit is one molecule's fingerprint: on the 2-core machine under load one
# took about 1.5 ms and a kernel entry 0.2 µs
KERNEL_PAIRS_PER_UNIT = 7_500
_FPGEN = rdFingerprintGenerator.GetMorganGenerator(radius=FP_RADIUS, fpSize=FP_BITS)


@dataclass
class Counts:
    """Sparse capped Morgan counts of N molecules, CSR: molecule n's on bits are
    ``bits[indptr[n]:indptr[n + 1]]`` with their ``counts``; ``ok`` [N] says which parsed
    (a blank or unparseable SMILES has no bits)."""

    indptr: np.ndarray  # [N + 1] int64
    bits: np.ndarray  # [nnz] int32
    counts: np.ndarray  # [nnz] uint8, 1 .. COUNT_CAP
    ok: np.ndarray  # [N] bool

    def __len__(self) -> int:
        return len(self.indptr) - 1

    @property
    def sizes(self) -> np.ndarray:
        """[N] float64: the tokens of each molecule (Σ of its capped counts)."""
        return np.add.reduceat(np.append(self.counts, 0).astype(np.float64),
                               self.indptr[:-1]) * (np.diff(self.indptr) > 0)

    def take(self, rows: np.ndarray) -> Counts:
        """The molecules ``rows``, in that order."""
        indptr, idx = csr_rows(self.indptr, rows)
        return Counts(indptr, self.bits[idx], self.counts[idx], self.ok[rows])

    def token_columns(self) -> tuple[np.ndarray, np.ndarray]:
        """The molecules' token sets in CSR form: (row pointers [N + 1], token ids [Σ sizes])."""
        reps = self.counts.astype(np.int64)
        # bit i with count c gives the tokens i COUNT_CAP + 0 .. c - 1
        col = np.repeat(self.bits.astype(np.int64) * COUNT_CAP, reps) + run_index(reps)
        crow = np.concatenate([[0], np.cumsum(self.sizes.astype(np.int64))])
        return crow, col

    def tokens(self) -> torch.Tensor:
        """[N, FP_BITS COUNT_CAP] sparse CSR float32 0/1: the molecules' token sets."""
        crow, col = self.token_columns()
        row = np.repeat(np.arange(len(self)), np.diff(crow))
        coo = torch.sparse_coo_tensor(torch.from_numpy(np.stack([row, col])),
                                      torch.ones(len(col)), size=(len(self), TOKENS),
                                      is_coalesced=True, check_invariants=True)
        with warnings.catch_warnings():  # CSR is "beta", but its product is 20x COO's speed
            warnings.filterwarnings("ignore", "Sparse CSR tensor support", UserWarning)
            return coo.to_sparse_csr()


def _fingerprint_row(mol) -> tuple[np.ndarray, np.ndarray] | None:
    """One molecule's (on bits int32, capped counts) of the count fingerprint; None for none."""
    if mol is None:
        return None
    fp = _FPGEN.GetCountFingerprintAsNumPy(mol)  # [FP_BITS] folded counts
    on = np.flatnonzero(fp)
    return on.astype(np.int32), np.minimum(fp[on], COUNT_CAP)


def _counts_of_rows(rows: Sequence[tuple[np.ndarray, np.ndarray] | None]) -> Counts:
    """The :class:`Counts` of :func:`_fingerprint_row` results, in order."""
    indptr, (bits, counts) = pack_rows(rows, (np.int32, np.uint8))
    return Counts(indptr, bits, counts, np.array([r is not None for r in rows], dtype=bool))


@dataclass
class Molecules:
    """N molecules as the surrogate reads them, from one parse: their count fingerprints (the
    MinMax kernel's) and their :class:`dt.surrogates.descriptors.Skeletons` (the linear part's)."""

    counts: Counts
    skeletons: Skeletons

    def __len__(self) -> int:
        return len(self.counts)

    @property
    def ok(self) -> np.ndarray:
        """[N] bool: the molecules that parsed."""
        return self.counts.ok & self.skeletons.ok

    def take(self, rows: np.ndarray) -> Molecules:
        """The molecules ``rows``, in that order."""
        return Molecules(self.counts.take(rows), self.skeletons.take(rows))


def featurize(smiles: Sequence[str], bar: tqdm | None = None) -> Molecules:
    """The :class:`Molecules` of SMILES (a blank or unparseable one is not ``ok``), one
    molecule at a time, so that no more than one parsed molecule is held at once. ``bar``, if
    given, advances by one a molecule."""
    counts, skel = [], []
    with quiet_rdkit():
        for smi in smiles:
            mol = to_mol(smi) if smi else None
            counts.append(_fingerprint_row(mol))
            skel.append(skeleton_row(mol))
            if bar is not None:
                bar.update(1)
    return Molecules(_counts_of_rows(counts), skeletons_of_rows(skel))


def minmax_kernel(a: Counts, b: Counts, chunk: int = 512, bar: tqdm | None = None
                  ) -> torch.Tensor:
    """[len(a), len(b)] float32 MinMax similarities (0 where either molecule has no bits).
    The larger set is the sparse side and the smaller is made dense ``chunk`` molecules at a
    time: memory [chunk, FP_BITS COUNT_CAP], work Σ tokens of the larger times the smaller.
    ``bar``, if given, advances by each chunk's entries / KERNEL_PAIRS_PER_UNIT."""
    if len(a) < len(b):
        return minmax_kernel(b, a, chunk, bar).T.contiguous()
    ta = a.tokens()  # [Na, T] sparse
    crow, col = b.token_columns()
    size_a = torch.from_numpy(a.sizes).float()[:, None]  # [Na, 1]
    size_b = torch.from_numpy(b.sizes).float()  # [Nb]
    out = torch.empty(len(a), len(b))
    for lo in range(0, len(b), chunk):
        hi = min(lo + chunk, len(b))
        dense = torch.zeros(hi - lo, TOKENS)  # [C, T] the token sets of b[lo:hi]
        rows = np.repeat(np.arange(hi - lo), np.diff(crow[lo:hi + 1]))
        dense[torch.from_numpy(rows), torch.from_numpy(col[crow[lo]:crow[hi]])] = 1.0
        common = ta @ dense.T  # [Na, C] shared tokens (Na >= Nb > 0 here)
        union = (size_a + size_b[None, lo:hi]).sub_(common).clamp_min_(1)  # 0 only if both
        out[:, lo:hi] = common.div_(union)  # are empty, and then common is 0 too
        if bar is not None:
            bar.update(len(a) * (hi - lo) / KERNEL_PAIRS_PER_UNIT)
    return out
