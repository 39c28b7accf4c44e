"""dt.mdp.features: layout and known values of the state vector for tiny molecules.

Every expected number is written out here, derived by hand from the grammar (SELFIES bond
capacities) and from RDKit's documented Morgan algorithm, not recomputed with dt.mdp.features.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from dt.mdp.features import (
    CHEM_FEATURES,
    FP_BITS,
    GRAMMAR_FEATURES,
    chem_features,
    describe_features,
    feature_names,
    state_features,
)
from dt.mdp.grammar import STOP, Grammar
from dt.mdp.tokens import GrammarState

# Hand-written SELFIES (kekulé) of the test molecules: the grammar is learned from these
# alone, so the test needs no corpus and the action sequences are exactly these tokens.
ETHANOL = ["[C]", "[C]", "[O]"]
BENZENE = ["[C]", "[=C]", "[C]", "[=C]", "[C]", "[=C]", "[Ring1]", "[=Branch1]"]
ISOPROPANOL = ["[C]", "[C]", "[Branch1]", "[C]", "[C]", "[O]"]  # CC(C)O
HALOMETHANE = ["[F]", "[C]", "[Branch1]", "[C]", "[S]", "[Branch1]", "[C]", "[Cl]", "[Br]"]
TETRAMETHYLSILANE = ["[C]", "[Si]", "[Branch1]", "[C]", "[C]", "[Branch1]", "[C]", "[C]", "[C]"]

N_GRAMMAR, N_CHEM = 6, 12
LN2 = math.log(2.0)  # log1p(1): one occurrence of a fingerprint environment


@pytest.fixture(scope="module")
def grammar() -> Grammar:
    return Grammar.from_token_sequences([ETHANOL, BENZENE, ISOPROPANOL, HALOMETHANE,
                                         TETRAMETHYLSILANE])


def _state(grammar: Grammar, symbols: list[str], stop: bool = False) -> GrammarState:
    """The state after applying ``symbols`` (and STOP if asked) to the empty molecule."""
    state = grammar.new_state()
    for s in symbols:
        grammar.apply(state, grammar.token_to_id[s])
    if stop:
        grammar.apply(state, STOP)
    return state


def _features(grammar: Grammar, symbols: list[str], values: list[float],
              stop: bool = False) -> np.ndarray:
    """Full state vector [D] of a prefix with objective values ``values`` [K]."""
    state = _state(grammar, symbols, stop)
    return state_features(state, chem_features(state, np.asarray(values, dtype=np.float64)))


def _fp_counts(vec: np.ndarray, k: int) -> np.ndarray:
    """Fingerprint counts (undoing log1p) from the tail of a full vector with K objectives."""
    tail = vec[N_GRAMMAR + N_CHEM + k:]
    assert tail.shape == (FP_BITS,)
    return np.rint(np.expm1(tail.astype(np.float64))).astype(int)


# -- names and description -------------------------------------------------------------------

def test_feature_names_layout_is_literal():
    names = feature_names(["qed"])
    assert names[:N_GRAMMAR + N_CHEM + 1] == [
        "atoms", "depth", "free_bonds", "reading_index", "saturated", "step",
        "n_C", "n_N", "n_O", "n_S", "n_F", "n_Cl", "n_Br", "n_other", "rings",
        "aromatic_rings", "heavy_atoms", "chain_bond_order_sum", "obj_qed"]
    assert names[19:] == [f"fp_{i}" for i in range(32)]
    assert len(names) == 51
    assert GRAMMAR_FEATURES == names[:6] and CHEM_FEATURES == names[6:18]


@pytest.mark.parametrize("objectives,dim", [
    ([], 50), (["qed"], 51), (["logp", "tpsa"], 52), (["a", "b", "c"], 53),
])
def test_describe_features_dim_counts_every_part(objectives: list[str], dim: int):
    d = describe_features(objectives)
    assert d["dim"] == dim == len(d["names"])  # 6 grammar + 12 chemistry + K + 32 bits
    assert [n for n in d["names"] if n.startswith("obj_")] == [f"obj_{o}" for o in objectives]


def test_describe_features_is_the_literal_json():
    assert describe_features(["logp", "tpsa"]) == {
        "version": 1, "dim": 52, "names": feature_names(["logp", "tpsa"]),
        "fingerprint": {"type": "morgan_count", "radius": 2, "bins": 32, "transform": "log1p"}}


# -- the empty and partial molecules ---------------------------------------------------------

@pytest.mark.parametrize("k", [0, 1, 3])
def test_empty_molecule_is_all_zeros(grammar, k: int):
    empty = grammar.new_state()
    chem = chem_features(empty, np.zeros(k))
    assert chem.shape == (N_CHEM + k + FP_BITS,) and chem.dtype == np.float32
    vec = state_features(empty, chem)
    assert vec.shape == (len(feature_names(["x"] * k)),) and vec.dtype == np.float32
    assert not vec.any()  # free_bonds is 0 before the first atom too


def test_a_molecule_rdkit_rejects_gets_zero_chemistry():
    # Stand-in for a state whose molecule fails sanitisation (SELFIES makes that rare).
    rejected = SimpleNamespace(mol=lambda: None)
    chem = chem_features(rejected, np.array([0.7, 0.2]))  # type: ignore[arg-type]
    assert chem.shape == (N_CHEM + 2 + FP_BITS,) and not chem.any()


def test_one_carbon(grammar):
    vec = _features(grammar, ["[C]"], [0.0])
    assert vec[:N_GRAMMAR].tolist() == [1, 0, 4, 0, 0, 1]  # a lone carbon: 4 free bonds
    assert vec[N_GRAMMAR:N_GRAMMAR + N_CHEM].tolist() == [1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0]
    assert _fp_counts(vec, 1).sum() == 1  # methane: one radius-0 environment, nothing else


def test_an_open_branch_is_depth_one(grammar):
    # CC then [Branch1][C]: the branch opener and its index token leave the molecule CC
    vec = _features(grammar, ISOPROPANOL[:4], [0.0])
    assert vec[:N_GRAMMAR].tolist() == [2, 1, 1, 0, 0, 4]
    assert vec[N_GRAMMAR:N_GRAMMAR + N_CHEM].tolist() == [2, 0, 0, 0, 0, 0, 0, 0, 0, 0, 2, 1]


def test_a_pending_ring_index_leaves_the_chain_unchanged(grammar):
    # Hexatriene C=CC=CC=C with [Ring1] read and its index still to come: reading_index is
    # set, no ring yet; chain bond orders 2+1+2+1+2 = 8.
    vec = _features(grammar, BENZENE[:7], [0.0])
    assert vec[:N_GRAMMAR].tolist() == [6, 0, 1, 1, 0, 7]
    assert vec[N_GRAMMAR:N_GRAMMAR + N_CHEM].tolist() == [6, 0, 0, 0, 0, 0, 0, 0, 0, 0, 6, 8]


# -- complete molecules ----------------------------------------------------------------------

def test_ethanol_known_values(grammar):
    vec = _features(grammar, ETHANOL, [0.25])
    assert vec.shape == (51,) and vec.dtype == np.float32
    # 3 atoms, main chain, O has 2 - 1 = 1 free bond, not reading an index, not saturated
    assert vec[:N_GRAMMAR].tolist() == [3, 0, 1, 0, 0, 3]
    # 2 C, 1 O, no rings, 3 heavy atoms, two single chain bonds
    assert vec[N_GRAMMAR:N_GRAMMAR + N_CHEM].tolist() == [2, 0, 1, 0, 0, 0, 0, 0, 0, 0, 3, 2]
    assert vec[18] == np.float32(0.25)  # the objective value, as given
    # Morgan, radius 2: 3 atom environments + 3 distinct radius-1 ones; every radius-2
    # environment covers the whole molecule, already seen at radius 1 (CH2), so is dropped.
    counts = _fp_counts(vec, 1)
    assert counts.sum() == 6 and set(counts.tolist()) <= {0, 1}
    np.testing.assert_allclose(vec[19:][counts == 1], LN2, rtol=1e-6)


def test_ethanol_fingerprint_bins_are_pinned(grammar):
    # Pinned to RDKit's Morgan hashing: if this changes, stored datasets and trained models
    # no longer match freshly computed features and FEATURES_VERSION must be bumped.
    counts = _fp_counts(_features(grammar, ETHANOL, [0.0]), 1)
    assert np.flatnonzero(counts).tolist() == [1, 2, 6, 7, 16, 30]


def test_stop_sets_saturated_and_counts_a_step_but_not_the_molecule(grammar):
    before = _features(grammar, ETHANOL, [0.25])
    after = _features(grammar, ETHANOL, [0.25], stop=True)
    assert after[:N_GRAMMAR].tolist() == [3, 0, 1, 0, 1, 4]
    np.testing.assert_array_equal(after[N_GRAMMAR:], before[N_GRAMMAR:])


def test_benzene_known_values(grammar):
    vec = _features(grammar, BENZENE, [1.5, -2.0])
    assert vec.shape == (52,)
    assert vec[:N_GRAMMAR].tolist() == [6, 0, 1, 0, 0, 8]  # 8 tokens; the last C has 1 bond free
    # one (aromatic) ring; chain bonds 2+1+2+1+2 = 8 (the ring closure bond is not a chain bond)
    assert vec[N_GRAMMAR:N_GRAMMAR + N_CHEM].tolist() == [6, 0, 0, 0, 0, 0, 0, 0, 1, 1, 6, 8]
    assert vec[18:20].tolist() == [1.5, -2.0]
    # All six atoms are equivalent: one identifier per radius (0, 1, 2), six times each.
    counts = _fp_counts(vec, 2)
    assert sorted(counts[counts > 0].tolist()) == [6, 6, 6]
    np.testing.assert_allclose(vec[20:][counts == 6], math.log(7.0), rtol=1e-6)


def test_isopropanol_known_values(grammar):
    vec = _features(grammar, ISOPROPANOL, [0.0])
    assert vec[:N_GRAMMAR].tolist() == [4, 0, 1, 0, 0, 6]
    assert vec[N_GRAMMAR:N_GRAMMAR + N_CHEM].tolist() == [3, 0, 1, 0, 0, 0, 0, 0, 0, 0, 4, 3]
    # Radius 0: 4 atoms; radius 1: 4 environments (the two CH3 share an identifier at both
    # radii, so they count twice); every radius-2 environment is the whole molecule, already
    # seen as the central carbon's radius-1 environment, so is dropped: 4 + 4 = 8.
    assert _fp_counts(vec, 1).sum() == 8


def test_every_halogen_and_sulfur_has_its_slot_and_saturation(grammar):
    # FC(S)(Cl)Br: bromine fills carbon's last bond, so the main chain is saturated (done)
    # before any STOP; no free bond is left.
    vec = _features(grammar, HALOMETHANE, [0.0])
    assert vec[:N_GRAMMAR].tolist() == [5, 0, 0, 0, 1, 9]
    assert vec[N_GRAMMAR:N_GRAMMAR + N_CHEM].tolist() == [1, 0, 0, 1, 1, 1, 1, 0, 0, 0, 5, 4]


def test_an_element_without_a_slot_counts_as_other(grammar):
    vec = _features(grammar, TETRAMETHYLSILANE, [0.0])
    names = feature_names(["x"])
    assert vec[names.index("n_other")] == 1  # silicon
    assert vec[names.index("n_C")] == 4
    assert vec[names.index("heavy_atoms")] == 5
    assert vec[names.index("chain_bond_order_sum")] == 4


def test_names_index_the_vector(grammar):
    # The names and the vector agree: look values up by name, not by position.
    names = feature_names(["qed"])
    vec = _features(grammar, ETHANOL, [0.5])
    by_name = dict(zip(names, vec.tolist()))
    assert by_name["n_O"] == 1 and by_name["n_C"] == 2 and by_name["obj_qed"] == 0.5
    assert by_name["free_bonds"] == 1 and by_name["step"] == 3


def test_nan_objective_values_become_zero(grammar):
    vec = _features(grammar, ETHANOL, [float("nan"), 0.75, float("nan")])
    assert vec.shape == (53,)
    assert vec[18:21].tolist() == [0.0, 0.75, 0.0]
    assert not np.isnan(vec).any()


def test_chem_features_do_not_depend_on_grammar_only_steps(grammar):
    # [Branch1] changes the parse but not the molecule: the cached chem part stays valid,
    # which is what lets callers reuse it across such steps.
    state = _state(grammar, ISOPROPANOL[:2])
    before = chem_features(state, np.zeros(1))
    grammar.apply(state, grammar.token_to_id["[Branch1]"])
    np.testing.assert_array_equal(chem_features(state, np.zeros(1)), before)
