"""Known-answer tests for dt/chem/sets.py on small hand-made sets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rdkit import DataStructs
from rdkit.Chem import rdFingerprintGenerator

from dt.chem.molecules import canonical_smiles, molecule_hashes, short_hashes, to_mol
from dt.chem.sets import (
    internal_diversity,
    is_novel,
    novelty,
    top_k,
    unique_at,
    uniqueness,
    validity,
)

ASPIRIN = "CC(=O)Oc1ccccc1C(=O)O"
CAFFEINE = "Cn1c(=O)c2c(ncn2C)n(C)c1=O"


def hashes_of(smiles: list[str]) -> np.ndarray:
    return np.unique(molecule_hashes([canonical_smiles(s) for s in smiles]))


# ----------------------------------------------------------------------------- validity etc.


def test_validity_counts_none_empty_and_unparseable_as_invalid():
    assert validity(["CCO", None, "C1CC", "CCN", "c1ccccc1"]) == pytest.approx(0.6)
    assert validity(["", "CCO"]) == 0.5
    assert validity(["CCO", float("nan")]) == 0.5  # a pandas NaN is not a molecule
    assert math.isnan(validity([]))


def test_uniqueness_uses_canonical_smiles():
    assert uniqueness(["CCO", "OCC", "CCN", "CCC"]) == pytest.approx(0.75)
    # one more copy of CCC: 3 distinct out of 5
    assert uniqueness(["CCO", "OCC", "CCN", "CCC", "CCC"]) == pytest.approx(0.6)


def test_uniqueness_skips_invalid_and_truncates_at_k():
    smiles = [None, "CCO", "bad(", "CCO", "CCN", "CCC"]
    assert uniqueness(smiles) == pytest.approx(3 / 4)  # over the 4 valid ones
    assert uniqueness(smiles, k=2) == pytest.approx(1 / 2)  # first 2 valid: CCO, CCO
    assert uniqueness(smiles, k=3) == pytest.approx(2 / 3)
    assert uniqueness(smiles, k=100) == uniqueness(smiles)  # fewer than k valid: all of them
    assert unique_at(smiles, ks=(2, 3)) == {"unique@2": 0.5, "unique@3": pytest.approx(2 / 3)}
    assert math.isnan(uniqueness([None, "bad("]))
    with pytest.raises(ValueError):
        uniqueness(smiles, k=0)


# ----------------------------------------------------------------------------- novelty


def test_novelty_set_and_hashes_agree():
    training = ["CCO", "c1ccccc1", "CC(=O)O"]
    generated = ["OCC", "CCO", "CCN", "C1=CC=CC=C1", "CCCC", None, "bad("]
    # distinct valid: CCO, CCN, benzene, CCCC -> CCN and CCCC are novel
    as_set = {canonical_smiles(s) for s in training}
    assert novelty(generated, as_set) == pytest.approx(0.5)
    assert novelty(generated, hashes_of(training)) == pytest.approx(0.5)
    assert novelty(generated, list(as_set)) == pytest.approx(0.5)
    assert math.isnan(novelty([None], as_set))


def test_is_novel_per_compound():
    training = ["CCO", "c1ccccc1"]
    generated = ["OCC", "CCN", None, "CCN", "bad(", "c1ccccc1"]
    expected = np.array([False, True, False, True, False, False])
    for t in ({canonical_smiles(s) for s in training}, hashes_of(training)):
        got = is_novel(generated, t)
        assert got.dtype == bool and got.shape == (6,)
        np.testing.assert_array_equal(got, expected)


def test_a_short_record_gives_the_same_novelty():
    training = ["CCO", "c1ccccc1", "CC(=O)O"]
    generated = ["OCC", "CCO", "CCN", "C1=CC=CC=C1", "CCCC", None, "bad("]
    short = np.unique(short_hashes(hashes_of(training)))
    assert short.dtype == np.int32
    assert novelty(generated, short) == pytest.approx(0.5)  # as with the 64-bit record
    np.testing.assert_array_equal(is_novel(generated, short), is_novel(generated, hashes_of(training)))


def test_novelty_against_empty_or_edge_hashes():
    generated = ["CCO", "CCN"]
    assert novelty(generated, np.array([], dtype=np.int64)) == 1.0
    # a query hash larger than every training hash must not index past the end
    h = hashes_of(["CCO", "CCN", "CCC"])
    assert novelty(["CCO", "CCN", "CCC"], h) == 0.0
    assert novelty(generated, h[:1]) == pytest.approx(0.5)


def test_novelty_rejects_unsorted_hashes():
    h = hashes_of(["CCO", "CCN", "CCC"])[::-1].copy()
    with pytest.raises(ValueError, match="sorted"):
        novelty(["CCO"], h)


# ----------------------------------------------------------------------------- diversity


def test_internal_diversity_identical_is_zero():
    assert internal_diversity(["CCO", "OCC", "CCO"]) == pytest.approx(0.0)


def test_internal_diversity_pair_is_one_minus_tanimoto():
    gen = rdFingerprintGenerator.GetMorganGenerator(radius=2, fpSize=2048)
    a, b = (gen.GetFingerprint(to_mol(s)) for s in (ASPIRIN, CAFFEINE))
    expected = 1.0 - DataStructs.TanimotoSimilarity(a, b)
    assert 0 < expected < 1
    assert internal_diversity([ASPIRIN, None, CAFFEINE, "bad("]) == pytest.approx(expected)


def test_internal_diversity_mean_over_pairs_and_subsampling():
    smiles = [ASPIRIN, CAFFEINE, "CCO", "c1ccccc1"]
    gen = rdFingerprintGenerator.GetMorganGenerator(radius=2, fpSize=2048)
    fps = [gen.GetFingerprint(to_mol(s)) for s in smiles]
    sims = [DataStructs.TanimotoSimilarity(fps[i], fps[j]) for i in range(4) for j in range(i)]
    assert internal_diversity(smiles) == pytest.approx(1 - np.mean(sims))
    sub = internal_diversity(smiles, max_molecules=3, seed=1)
    assert sub == internal_diversity(smiles, max_molecules=3, seed=1)  # seeded
    assert 0 <= sub <= 1
    assert math.isnan(internal_diversity(["CCO", None]))


# ----------------------------------------------------------------------------- top-k


def test_top_k_counts_duplicates_once():
    smiles = ["CCO", "OCC", "CCN", "CCC", "CCCC", None]
    values = [0.9, 0.9, 0.5, 0.3, math.nan, 5.0]  # OCC duplicates CCO; NaN and invalid skipped
    got = top_k(smiles, values, ks=(1, 2, 3, 4))
    assert got["top1"] == pytest.approx(0.9)
    assert got["top2"] == pytest.approx(0.7)
    assert got["top3"] == pytest.approx((0.9 + 0.5 + 0.3) / 3)
    assert math.isnan(got["top4"])  # only 3 distinct scored molecules


def test_top_k_lowest_and_shape_check():
    smiles = ["CCO", "CCN", "CCC"]
    assert top_k(smiles, np.array([3.0, 1.0, 2.0]), ks=(2,), largest=False) == {"top2": 1.5}
    with pytest.raises(ValueError):
        top_k(smiles, [1.0, 2.0])
