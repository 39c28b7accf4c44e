"""dt.chem.molecules: parsing, the one canonical SMILES, stable hashes, log silencing (known answers)."""

from __future__ import annotations

import numpy as np
import pytest
from rdkit import Chem

from dt.chem.molecules import canonical_smiles, molecule_hashes, quiet_rdkit, short_hashes, to_mol

# RDKit's parse-error line for an unclosed ring, as it prints it to stderr.
_PARSE_ERROR = "SMILES Parse Error"


# -- to_mol ----------------------------------------------------------------------------------

@pytest.mark.parametrize("smiles,heavy_atoms", [
    ("C", 1),  # methane
    ("CCO", 3),  # ethanol
    ("c1ccccc1", 6),  # benzene, aromatic form
    ("C1=CC=CC=C1", 6),  # benzene, Kekulé form
    ("CC(=O)[O-]", 4),  # acetate: a charged atom parses
    ("CCO.O", 4),  # two fragments are one Mol
])
def test_to_mol_parses_and_counts_heavy_atoms(smiles: str, heavy_atoms: int):
    mol = to_mol(smiles)
    assert isinstance(mol, Chem.Mol)
    assert mol.GetNumAtoms() == heavy_atoms  # implicit hydrogens are not atoms


@pytest.mark.parametrize("smiles", [
    "",  # empty: short-circuits before RDKit
    "C1CC",  # unclosed ring
    "c1cccc1",  # aromatic 5-ring of carbons: cannot be kekulised
    "C(C)(C)(C)(C)C",  # pentavalent carbon: fails sanitisation
    "not a smiles",
    "CC)",  # unbalanced parenthesis
])
def test_to_mol_returns_none_for_invalid_input(smiles: str):
    assert to_mol(smiles) is None


def test_to_mol_never_raises_even_on_a_non_string():
    # RDKit raises (Boost.Python ArgumentError) instead of returning None here; the contract
    # is "never raises", so the caller's loop over a dirty corpus keeps going.
    assert to_mol(123) is None  # type: ignore[arg-type]


def test_to_mol_is_silent_on_failure(capfd):
    to_mol("C1CC")
    assert _PARSE_ERROR not in capfd.readouterr().err


# -- canonical_smiles ------------------------------------------------------------------------

@pytest.mark.parametrize("written,canonical", [
    ("OCC", "CCO"),
    ("C(O)C", "CCO"),
    ("C1=CC=CC=C1", "c1ccccc1"),  # Kekulé input comes out aromatic
    ("C1=CC=CC=C1O", "Oc1ccccc1"),  # phenol
    ("OC(=O)c1ccccc1OC(C)=O", "CC(=O)Oc1ccccc1C(=O)O"),  # aspirin, from the acid end
    ("CC(=O)OC1=CC=CC=C1C(O)=O", "CC(=O)Oc1ccccc1C(=O)O"),  # aspirin, Kekulé
    ("OCC.O", "CCO.O"),  # fragments are kept (the grammar rejects them later)
])
def test_canonical_smiles_known_answers(written: str, canonical: str):
    assert canonical_smiles(written) == canonical


def test_two_writings_share_one_canonical_form_and_one_hash():
    a, b = canonical_smiles("OC(=O)c1ccccc1OC(C)=O"), canonical_smiles("CC(=O)Oc1ccccc1C(=O)O")
    assert a == b
    ha, hb = molecule_hashes([a, b])
    assert ha == hb


def test_canonical_smiles_drops_stereo_and_isotopes_by_default():
    assert canonical_smiles("C[C@H](N)O") == "CC(N)O"
    assert canonical_smiles("C[C@@H](N)O") == "CC(N)O"  # both enantiomers: one molecule
    assert canonical_smiles("F/C=C/F") == "FC=CF"
    assert canonical_smiles("[13CH4]") == "C"


def test_canonical_smiles_keeps_stereo_and_isotopes_when_asked():
    assert canonical_smiles("C[C@H](N)O", stereo=True) == "C[C@H](N)O"
    assert canonical_smiles("[13CH4]", stereo=True) == "[13CH4]"
    assert canonical_smiles("F/C=C/F", stereo=True) == "F/C=C/F"


@pytest.mark.parametrize("charged", ["[NH4+]", "CC(=O)[O-]", "C[N+](C)(C)C"])
def test_canonical_smiles_keeps_formal_charges(charged: str):
    assert canonical_smiles(charged) == charged  # these are already canonical


def test_canonical_smiles_accepts_a_mol():
    assert canonical_smiles(Chem.MolFromSmiles("OCC")) == "CCO"
    assert canonical_smiles(Chem.MolFromSmiles("C[C@H](N)O"), stereo=True) == "C[C@H](N)O"


@pytest.mark.parametrize("bad", ["", "C1CC", "c1cccc1", "not a smiles"])
def test_canonical_smiles_of_invalid_input_is_none(bad: str):
    assert canonical_smiles(bad) is None


def test_canonical_smiles_is_idempotent():
    for smi in ["CC(=O)Oc1ccccc1C(=O)O", "CCO.O", "C[N+](C)(C)C", "Oc1ccccc1"]:
        once = canonical_smiles(smi)
        assert canonical_smiles(once) == once


# -- molecule_hashes -------------------------------------------------------------------------

def test_molecule_hashes_are_pinned_int64_values():
    # Literal values: the hashes are stored in membership records on disk, so they must not
    # change between runs, interpreters (unlike hash()) or library versions.
    h = molecule_hashes(["CCO", "c1ccccc1", ""])
    assert h.dtype == np.int64 and h.shape == (3,)
    assert h.tolist() == [-4371986520294612883, -5212566591749869834, -5426141060434712860]


def test_short_hashes_are_the_top_halves_and_keep_the_order():
    h = molecule_hashes(["CCO", "c1ccccc1", ""])
    short = short_hashes(h)
    assert short.dtype == np.int32
    assert short.tolist() == [-1017932436, -1213645235, -1263371916]  # the pinned values >> 32
    ordered = np.sort(molecule_hashes([f"C{i}" for i in range(50)]))
    assert (np.diff(short_hashes(ordered)) >= 0).all()  # a sorted record stays sorted


def test_molecule_hashes_hash_the_string_not_the_molecule():
    # Non-canonical input gives another hash: callers must canonicalise first.
    same, other, written = molecule_hashes(["CCO", "CCO", "OCC"])
    assert same == other
    assert written != same


def test_molecule_hashes_of_nothing_is_an_empty_int64_array():
    h = molecule_hashes([])
    assert h.dtype == np.int64 and h.shape == (0,)


def test_molecule_hashes_odd_batch_shape_and_distinctness():
    smiles = ["C", "CC", "CCC", "CCCC", "CCCCC", "CCCCCC", "CCCCCCC"]  # 7: an odd size
    h = molecule_hashes(smiles)
    assert h.shape == (7,)
    assert len(set(h.tolist())) == 7


# -- quiet_rdkit -----------------------------------------------------------------------------

def test_quiet_rdkit_silences_inside_and_restores_after(capfd):
    Chem.MolFromSmiles("C1CC")
    assert _PARSE_ERROR in capfd.readouterr().err  # RDKit is loud by default
    with quiet_rdkit():
        Chem.MolFromSmiles("C1CC")
    assert capfd.readouterr().err == ""
    Chem.MolFromSmiles("C1CC")
    assert _PARSE_ERROR in capfd.readouterr().err  # logging is back on afterwards


def test_quiet_rdkit_restores_logging_when_the_block_raises(capfd):
    with pytest.raises(RuntimeError), quiet_rdkit():
        raise RuntimeError("boom")
    capfd.readouterr()
    Chem.MolFromSmiles("C1CC")
    assert _PARSE_ERROR in capfd.readouterr().err
