"""dt.surrogates.minmax: capped Morgan counts and their MinMax kernel. Symmetric, 1 on the
diagonal of any molecule, the Tanimoto similarity on binary counts (RDKit's own on bit
vectors), counts capped at COUNT_CAP, bad SMILES as molecules with no bits, and the same
answer whatever the chunking. Known answers and the brute-force count comparison are in
test_kernel.py."""

from __future__ import annotations

import io

import numpy as np
import pytest
from rdkit import Chem, DataStructs
from rdkit.Chem import rdFingerprintGenerator
from tqdm.auto import tqdm

from dt.surrogates.minmax import (COUNT_CAP, FP_BITS, FP_RADIUS, KERNEL_PAIRS_PER_UNIT, TOKENS,
                                  Counts, featurize, minmax_kernel)

SMILES = ["CCO", "CCCO", "c1ccccc1", "c1ccccc1O", "CC(=O)Nc1ccc(O)cc1", "CCN(CC)CC",
          "O=C(O)c1ccccc1O", "CC(C)Cc1ccc(C(C)C(=O)O)cc1", "C1CCCCC1", "Nc1ccccc1", "C",
          "ClC(Cl)(Cl)Cl"]


def _binary(counts: Counts) -> Counts:
    return Counts(counts.indptr, counts.bits, np.ones_like(counts.counts), counts.ok)


def _quiet(n: int = 0) -> tqdm:
    return tqdm(total=n, disable=False, file=io.StringIO())


def test_the_kernel_is_symmetric_in_0_1_and_1_on_the_diagonal():
    counts = featurize(SMILES).counts
    k = minmax_kernel(counts, counts).numpy()
    assert k.shape == (len(SMILES), len(SMILES))
    np.testing.assert_allclose(k, k.T, atol=1e-7)
    np.testing.assert_allclose(np.diag(k), 1.0, atol=1e-6)  # methane's one bit too
    assert (k >= 0).all() and (k <= 1 + 1e-6).all()
    off = k[~np.eye(len(SMILES), dtype=bool)]
    assert (off < 1 - 1e-6).all()  # distinct molecules are not identical


def test_on_binary_counts_it_is_rdkit_s_tanimoto_of_the_bit_fingerprints():
    gen = rdFingerprintGenerator.GetMorganGenerator(radius=FP_RADIUS, fpSize=FP_BITS)
    fps = [gen.GetFingerprint(Chem.MolFromSmiles(s)) for s in SMILES]
    want = np.array([DataStructs.BulkTanimotoSimilarity(fp, fps) for fp in fps])
    got = minmax_kernel(_binary(featurize(SMILES).counts), _binary(featurize(SMILES).counts))
    np.testing.assert_allclose(got.numpy(), want, atol=1e-6)
    # with the counts, repeated environments weigh in: not the bit Tanimoto in general
    counts = featurize(SMILES).counts
    assert not np.allclose(minmax_kernel(counts, counts).numpy(), want, atol=1e-3)


def test_counts_above_the_cap_are_read_as_the_cap():
    chains = featurize(["C" * 40, "C" * 60]).counts
    assert chains.counts.max() == COUNT_CAP
    assert chains.sizes.tolist() == [chains.counts[:chains.indptr[1]].sum(),
                                     chains.counts[chains.indptr[1]:].sum()]
    # the two chains differ only in how often their CH2 environments repeat, beyond the cap
    assert minmax_kernel(chains.take(np.array([0])), chains.take(np.array([1]))).item() == \
        pytest.approx(1.0)
    shorter = featurize(["C" * 8, "C" * 40]).counts  # below the cap the repeats count
    assert minmax_kernel(shorter, shorter)[0, 1].item() < 0.9


def test_bad_smiles_have_no_bits_and_are_similar_to_nothing():
    mols = featurize(["CCO", "", "not a smiles", "C1CC", "c1ccccc1"])
    assert mols.ok.tolist() == [True, False, False, False, True]
    assert mols.counts.ok.tolist() == mols.ok.tolist()
    assert np.diff(mols.counts.indptr).tolist()[1:4] == [0, 0, 0]
    assert mols.counts.sizes[1:4].tolist() == [0.0, 0.0, 0.0]
    k = minmax_kernel(mols.counts, mols.counts).numpy()
    assert (k[1:4] == 0).all() and (k[:, 1:4] == 0).all()  # not even to themselves
    assert k[0, 0] == pytest.approx(1.0) and k[4, 4] == pytest.approx(1.0)
    assert len(mols.take(np.array([4, 0]))) == 2
    assert mols.take(np.array([4, 0])).ok.tolist() == [True, True]


def test_the_answer_does_not_depend_on_the_chunking_or_the_sparse_side():
    a, b = featurize(SMILES).counts, featurize(SMILES[:5]).counts
    whole = minmax_kernel(a, b).numpy()
    assert whole.shape == (len(SMILES), 5)
    np.testing.assert_allclose(minmax_kernel(a, b, chunk=2).numpy(), whole, atol=1e-7)
    np.testing.assert_allclose(minmax_kernel(b, a, chunk=3).numpy(), whole.T, atol=1e-7)
    assert minmax_kernel(a, featurize([]).counts).shape == (len(SMILES), 0)


def test_the_token_sets_are_the_capped_counts():
    counts = featurize(["CCO", "C" * 30, "c1ccccc1"]).counts
    dense = counts.tokens().to_dense()
    assert dense.shape == (3, TOKENS)
    assert dense.sum(1).tolist() == counts.sizes.tolist()
    crow, col = counts.token_columns()
    for n in range(3):  # bit i with count c: the tokens i*CAP .. i*CAP + c - 1
        lo, hi = counts.indptr[n], counts.indptr[n + 1]
        want = sorted(int(b) * COUNT_CAP + level for b, c in zip(counts.bits[lo:hi],
                                                                  counts.counts[lo:hi])
                      for level in range(int(c)))
        assert sorted(col[crow[n]:crow[n + 1]].tolist()) == want


def test_progress_bars_advance_by_molecules_and_kernel_pairs():
    bar = _quiet(len(SMILES))
    counts = featurize(SMILES, bar=bar).counts
    assert bar.n == len(SMILES)
    bar = _quiet()
    minmax_kernel(counts, counts.take(np.arange(4)), chunk=3, bar=bar)
    assert bar.n == pytest.approx(len(SMILES) * 4 / KERNEL_PAIRS_PER_UNIT)
