"""Known-answer tests for dt/chem/metrics.py on small hand-made sets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rdkit import DataStructs
from rdkit.Chem import rdFingerprintGenerator
from rdkit.Chem.FilterCatalog import FilterCatalog, FilterCatalogParams

from dt.chem.molecules import canonical_smiles, molecule_hashes, short_hashes, to_mol
from dt.chem.metrics import (
    alert_frequencies,
    calibration,
    calibration_table,
    drift,
    drift_profile,
    filter_pass_rate,
    large_ring_fraction,
    largest_ring,
    passes_filters,
    internal_diversity,
    is_novel,
    novelty,
    spearman,
    summarize,
    top_k,
    unique_at,
    uniqueness,
    validity,
)
from dt.chem.scores import score_mol

RHODANINE = "O=C1NC(=S)SC1=Cc1ccccc1"  # PAINS ene_rhod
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


# ----------------------------------------------------------------------------- calibration


def test_calibration_known_mad_and_spearman():
    got = calibration(np.array([1, 2, 3, 4.0]), np.array([1.5, 2, 2.5, 5]), tolerance=0.5)
    assert got["mad"] == pytest.approx(0.5)
    assert got["spearman"] == pytest.approx(1.0)
    assert got["within_tol"] == pytest.approx(0.75)
    assert (got["n"], got["n_nan"]) == (4, 0)


def test_calibration_reversed_is_minus_one():
    got = calibration(np.array([1, 2, 3, 4.0]), np.array([8, 6, 4, 2.0]), tolerance=0.0)
    assert got["spearman"] == pytest.approx(-1.0)
    assert got["mad"] == pytest.approx((7 + 4 + 1 + 2) / 4)
    assert got["within_tol"] == 0.0


def test_spearman_with_ties_hand_computed():
    # ranks: x -> [1.5, 1.5, 3, 4], y -> [1, 2.5, 2.5, 4]; centred at 2.5:
    # x' = [-1, -1, .5, 1.5], y' = [-1.5, 0, 0, 1.5]; x'.y' = 3.75, |x'|^2 = |y'|^2 = 4.5
    x, y = np.array([1, 1, 2, 3.0]), np.array([1, 2, 2, 4.0])
    assert spearman(x, y) == pytest.approx(3.75 / 4.5)
    assert calibration(x, y, tolerance=1)["spearman"] == pytest.approx(5 / 6)
    assert math.isnan(spearman(np.array([1, 1, 1.0]), np.array([1, 2, 3.0])))  # constant side


def test_spearman_matches_scipy_on_random_ties():
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(13)
    x, y = rng.integers(0, 5, 37).astype(float), rng.integers(0, 7, 37).astype(float)
    assert spearman(x, y) == pytest.approx(stats.spearmanr(x, y).statistic)


def test_calibration_excludes_and_counts_nan():
    got = calibration(np.array([1, 2, 3, 4.0]), np.array([1.5, math.nan, 2.5, 5]), tolerance=0.5)
    assert (got["n"], got["n_nan"]) == (3, 1)
    assert got["mad"] == pytest.approx((0.5 + 0.5 + 1) / 3)
    assert got["within_tol"] == pytest.approx(2 / 3)
    empty = calibration(np.array([1.0]), np.array([math.nan]), tolerance=0.5)
    assert math.isnan(empty["mad"]) and math.isnan(empty["spearman"]) and empty["n_nan"] == 1
    with pytest.raises(ValueError):
        calibration(np.zeros((3, 2)), np.zeros((3, 2)), tolerance=0.1)
    with pytest.raises(ValueError):
        calibration(np.array([math.nan]), np.array([1.0]), tolerance=0.1)


def test_calibration_table_per_target():
    targets = np.array([0.5, 0.9, 0.5, 0.9, 0.5, 0.9])
    achieved = np.array([0.4, 0.8, 0.6, math.nan, 0.8, 0.7])
    rows = calibration_table(targets, achieved)
    assert [r["target"] for r in rows] == [0.5, 0.9]
    lo, hi = rows
    assert (lo["n"], lo["n_nan"], hi["n"], hi["n_nan"]) == (3, 0, 2, 1)
    assert lo["mean"] == pytest.approx(0.6)
    assert lo["sd"] == pytest.approx(np.std([0.4, 0.6, 0.8], ddof=1))
    assert lo["mad"] == pytest.approx((0.1 + 0.1 + 0.3) / 3)
    assert hi["mean"] == pytest.approx(0.75)
    assert hi["mad"] == pytest.approx(0.15)


# ----------------------------------------------------------------------------- drift


def test_drift_equals_direct_computation():
    gen = [ASPIRIN, "CCO", None, ASPIRIN]
    ref = [CAFFEINE, "c1ccccc1", "bad("]
    got = drift(gen, ref)
    gm = [to_mol(s) for s in (ASPIRIN, "CCO", ASPIRIN)]
    rm = [to_mol(s) for s in (CAFFEINE, "c1ccccc1")]
    for prefix, mols in (("", gm), ("ref_", rm)):
        qed = [score_mol("qed", m) for m in mols]
        sa = [score_mol("sa", m) for m in mols]
        assert got[f"{prefix}qed_mean"] == pytest.approx(np.mean(qed))
        assert got[f"{prefix}qed_sd"] == pytest.approx(np.std(qed, ddof=1))
        assert got[f"{prefix}sa_mean"] == pytest.approx(np.mean(sa))
        assert got[f"{prefix}sa_sd"] == pytest.approx(np.std(sa, ddof=1))
        assert got[f"{prefix}heavy_atoms_mean"] == pytest.approx(
            np.mean([m.GetNumHeavyAtoms() for m in mols]))
    assert got["heavy_atoms_mean"] == pytest.approx((13 + 3 + 13) / 3)
    assert math.isnan(drift(["CCO"], [None])["ref_qed_mean"])


# ----------------------------------------------------------------------------- filters


def test_filter_pass_rate_pains_hit_and_benzene():
    params = FilterCatalogParams()
    params.AddCatalog(FilterCatalogParams.FilterCatalogs.PAINS)
    assert FilterCatalog(params).HasMatch(to_mol(RHODANINE))  # the fixture is a real PAINS hit
    got = filter_pass_rate([RHODANINE, "c1ccccc1", None, "bad(", "CCO", "c1ccccc1"])
    assert set(got) == {"PAINS", "BRENK", "all"}
    assert got["PAINS"] == pytest.approx(3 / 4)  # over the 4 valid molecules
    assert got["all"] <= min(got["PAINS"], got["BRENK"])
    assert filter_pass_rate(["c1ccccc1"], catalogs=("pains", "nih", "zinc")) == {
        "PAINS": 1.0, "NIH": 1.0, "ZINC": 1.0, "all": 1.0}
    assert math.isnan(filter_pass_rate([None])["all"])
    with pytest.raises(ValueError, match="MCF"):
        filter_pass_rate(["CCO"], catalogs=("MCF",))


# ----------------------------------------------------------------------------- summary


def test_summarize_keys_and_values():
    smiles = ["CCO", "OCC", None, RHODANINE, ASPIRIN]
    out = summarize(smiles, training=hashes_of(["CCO"]), reference_smiles=[CAFFEINE, ASPIRIN])
    assert (out["n"], out["n_valid"]) == (5, 4)
    assert out["validity"] == pytest.approx(0.8)
    assert out["uniqueness"] == pytest.approx(0.75)
    assert out["novelty"] == pytest.approx(2 / 3)
    assert out["internal_diversity"] == pytest.approx(internal_diversity(smiles))
    assert out["pass_PAINS"] == pytest.approx(0.75)
    assert out["ref_qed_mean"] == pytest.approx(drift(smiles, [CAFFEINE, ASPIRIN])["ref_qed_mean"])
    bare = summarize(smiles)
    assert "novelty" not in bare and "qed_mean" not in bare


def test_largest_ring_and_large_ring_fraction_known_answers():
    assert largest_ring(to_mol("CCO")) == 0
    assert largest_ring(to_mol("c1ccc2ccccc2c1")) == 6  # SSSR rings of naphthalene
    assert largest_ring(to_mol("C1=CC=CC=CC=C1")) == 8  # cyclooctatetraene
    assert large_ring_fraction(["C1=CC=CC=CC=C1", "c1ccccc1", "CC", None]) == pytest.approx(1 / 3)
    assert math.isnan(large_ring_fraction([None, "xx"]))


def test_passes_filters_known_answers():
    assert passes_filters(to_mol("CC(=O)Nc1ccccc1"))  # acetanilide passes PAINS and Brenk
    assert not passes_filters(to_mol("O=C1C=CC(=O)C=C1"), ["pains"])  # a quinone: PAINS
    assert not passes_filters(to_mol("C=CC(=O)CC"))  # a Michael acceptor: a Brenk alert
    assert passes_filters(to_mol("C=CC(=O)CC"), ["pains"])  # ... but no PAINS alert
    assert not passes_filters(None)
    with pytest.raises(ValueError, match="unknown filter"):
        passes_filters(to_mol("CC"), ["mcf"])


def test_alert_frequencies_known_answers():
    # methyl vinyl ketone twice (a Michael acceptor), an imine, benzene (no alert), an invalid
    got = alert_frequencies(["C=CC(=O)C", "CC(=O)C=C", "CC=NC", "c1ccccc1", "xx", None])
    assert got == {"Michael_acceptor_1": pytest.approx(2 / 4), "imine_1": pytest.approx(1 / 4)}
    assert list(got) == ["Michael_acceptor_1", "imine_1"]  # most frequent first
    assert alert_frequencies(["C=CC(=O)C"], ["pains"]) == {}  # no PAINS alert there
    # the shares agree with the pass rate: the molecules with no alert pass
    mols = ["C=CC(=O)C", "CC(=O)Nc1ccccc1", "CCCCCCCCCCCC(=O)O"]
    assert set(alert_frequencies(mols)) == {"Michael_acceptor_1", "Aliphatic_long_chain"}
    assert filter_pass_rate(mols)["all"] == pytest.approx(1 / 3)
    assert alert_frequencies(["xx"]) == {}
    with pytest.raises(ValueError, match="unknown filter catalog.s. MCF"):
        alert_frequencies(["CC"], ["mcf"])


def test_drift_profile_matches_its_parts():
    smiles = ["CC(=O)Nc1ccccc1", "C=CC(=O)CC", "C1=CC=CC=CC=C1", None]
    p = drift_profile(smiles)
    assert p["n"] == 3
    assert p["qed_mean"] == pytest.approx(np.mean([score_mol("qed", to_mol(s)) for s in smiles[:3]]))
    assert p["pass_all"] == pytest.approx(filter_pass_rate(smiles)["all"])
    assert p["ring8_fraction"] == pytest.approx(1 / 3)
