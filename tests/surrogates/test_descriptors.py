"""The surrogate's descriptors: known answers of the structure counts and of the fragment
frequencies, leaving a molecule out of its own, and molecules that do not parse."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rdkit import Chem

from dt.surrogates.descriptors import DESCRIPTORS, FragmentTable, describe, skeletons


def _describe(smiles, table_smiles=None, leave_out=False):
    sk = skeletons([Chem.MolFromSmiles(s) if s else None for s in smiles])
    table_sk = sk if table_smiles is None else skeletons(
        [Chem.MolFromSmiles(s) for s in table_smiles])
    return dict(zip(DESCRIPTORS, describe(sk, FragmentTable.count(table_sk), leave_out).T))


@pytest.mark.parametrize("smiles, name, value", [
    ("c1ccccc1", "heavy_atoms", 6), ("c1ccccc1", "rings", 1), ("c1ccccc1", "macrocycle", 0),
    ("C1CCCCCCCCC1", "macrocycle", 1), ("C1CCCCCCC1", "macrocycle", 0),  # 10 atoms; 8 atoms
    ("C1CCC2(CC1)CCCC2", "spiro_atoms", math.log10(2)),  # spiro[4.5]decane
    ("C1CC2CCC1C2", "bridgehead_atoms", math.log10(3)),  # norbornane: two bridgeheads
    ("C1CC2CCC1C2", "rings", 2),
    ("CC(N)C(=O)O", "stereocentres", math.log10(2)),  # alanine, unassigned
    ("C[C@@H](N)C(=O)O", "stereocentres", math.log10(2)),  # assigned alike
    ("OC(=O)C(O)C(O)C(=O)O", "stereocentres", math.log10(3)),  # tartaric acid
    ("CCO", "stereocentres", 0.0),
])
def test_structure_known_answers(smiles, name, value):
    assert _describe([smiles])[name][0] == pytest.approx(value)


def test_fragment_frequencies_and_leaving_a_molecule_out():
    table = ["CCO", "CCO", "CCN"]
    # each of ethanol's environments is in both ethanols, and some in ethylamine too
    own = _describe(["CCO"], table)
    out = _describe(table, leave_out=True)
    assert own["unseen_fragments"][0] == 0.0
    # left out of its own counts, the first ethanol still sees every environment once more
    assert out["unseen_fragments"][0] == 0.0
    assert out["fragment_commonness"][0] < own["fragment_commonness"][0]
    # ethylamine's N environments are its own: left out, they are unseen
    assert 0 < out["unseen_fragments"][2] < 1
    # benzene shares nothing with the table
    foreign = _describe(["c1ccccc1"], table)
    assert foreign["unseen_fragments"][0] == 1.0 and foreign["fragment_commonness"][0] == 0.0


def test_commonness_is_the_mean_log_frequency_with_multiplicity():
    # propane against a table of one propane: CH3 (x2, count 2), CH2 (x1) at radius 0, and
    # their radius-1 environments; all in one molecule, so log(1 + 1) everywhere
    got = _describe(["CCC"], ["CCC"])
    assert got["fragment_commonness"][0] == pytest.approx(math.log(2))
    assert got["unseen_fragments"][0] == 0.0


def test_molecules_that_do_not_parse_are_nan_rows():
    sk = skeletons([Chem.MolFromSmiles("CCO"), None, Chem.MolFromSmiles("CCN")])
    assert sk.ok.tolist() == [True, False, True]
    got = describe(sk, FragmentTable.count(sk))
    assert np.isnan(got[1]).all() and np.isfinite(got[[0, 2]]).all()
    assert np.array_equal(describe(sk.take(np.array([2, 0])), FragmentTable.count(sk)),
                          got[[2, 0]])
    empty = FragmentTable.count(skeletons([None]))
    assert describe(sk, empty)[0, 1] == 1.0  # an empty table: every environment unseen
