"""Known-answer tests for dt/chem/realism.py on small hand-made sets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rdkit.Chem.FilterCatalog import FilterCatalog, FilterCatalogParams

from dt.chem.molecules import canonical_smiles, molecule_hashes, to_mol
from dt.chem.realism import (
    alert_frequencies,
    drift,
    drift_profile,
    filter_pass_rate,
    large_ring_fraction,
    largest_ring,
    passes_filters,
    summarize,
)
from dt.chem.scores import score_mol
from dt.chem.sets import internal_diversity

RHODANINE = "O=C1NC(=S)SC1=Cc1ccccc1"  # PAINS ene_rhod
ASPIRIN = "CC(=O)Oc1ccccc1C(=O)O"
CAFFEINE = "Cn1c(=O)c2c(ncn2C)n(C)c1=O"


def hashes_of(smiles: list[str]) -> np.ndarray:
    return np.unique(molecule_hashes([canonical_smiles(s) for s in smiles]))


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
