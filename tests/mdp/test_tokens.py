"""dt.mdp.tokens: SELFIES at the token level without a vocabulary. Symbols are classified
(parse_token), the incremental decoder (GrammarState) is stepped by hand, SELFIES round trip
drugs exactly, and unsupported input is a one-phrase GrammarError.

The grammar's side (vocabulary, actions, masks, encode_smiles's reasons, every prefix against
selfies.decoder) is in tests/mdp/test_grammar.py."""

from __future__ import annotations

import pytest
import selfies as sf

from dt.chem.molecules import canonical_smiles
from dt.mdp.tokens import (
    GrammarError,
    GrammarState,
    Token,
    decode_symbols,
    parse_token,
    selfies_orderings,
    token_roles,
)

DRUGS = [
    "CC(=O)Oc1ccccc1C(=O)O",  # aspirin
    "Cn1c(=O)c2c(ncn2C)n(C)c1=O",  # caffeine
    "CC(C)Cc1ccc(cc1)C(C)C(=O)O",  # ibuprofen
    "CC(=O)Nc1ccc(O)cc1",  # paracetamol
    "C[N+](C)(C)CC(=O)[O-]",  # a zwitterion: charges are kept
    "C1CCC2(CC1)OCCO2",  # a spiro ketal
]


@pytest.mark.parametrize("symbol, token", [
    ("[C]", Token("atom", order=1, element="C", capacity=4)),
    ("[=C]", Token("atom", order=2, element="C", capacity=4)),
    ("[#N]", Token("atom", order=3, element="N", capacity=3)),
    ("[F]", Token("atom", order=1, element="F", capacity=1)),
    ("[N+1]", Token("atom", order=1, element="N", capacity=4, charge=1, h_count=0)),
    ("[O-1]", Token("atom", order=1, element="O", capacity=1, charge=-1, h_count=0)),
    ("[NH1]", Token("atom", order=1, element="N", capacity=2, h_count=1)),
    ("[Branch1]", Token("branch", order=1, n_index=1)),
    ("[=Branch2]", Token("branch", order=2, n_index=2)),
    ("[Ring1]", Token("ring", order=1, n_index=1)),
    ("[=Ring1]", Token("ring", order=2, n_index=1)),
])
def test_parse_token_classifies_symbols(symbol, token):
    assert parse_token(symbol) == token


@pytest.mark.parametrize("symbol", ["[C@@H1]", "[/C]", "[-/Ring1]", "[Xx]", "[nop]"])
def test_stereo_and_unknown_symbols_are_not_supported(symbol):
    assert parse_token(symbol) is None


def test_an_empty_state_has_no_molecule():
    state = GrammarState()
    assert state.grammar is None and state.actions == []
    assert (state.num_atoms, state.depth, state.free_bonds) == (0, 0, 0)
    assert not state.done and not state.reading_index and not state.stopped
    assert state.mol() is None and state.smiles() == ""


def _consume(state: GrammarState, symbol: str) -> bool:
    return state.consume(parse_token(symbol), symbol)


def test_the_decoder_stepped_by_hand():
    """[C][C][Branch1][C][O][C]: a branch opener and its index change nothing until the
    branch's one atom (O) is read; the last C bonds to the branch point: CC(O)C."""
    state = GrammarState()
    trace = []
    for s in ["[C]", "[C]", "[Branch1]", "[C]", "[O]", "[C]"]:
        changed = _consume(state, s)
        trace.append((s, changed, state.num_atoms, state.depth, state.free_bonds,
                      state.reading_index, state.smiles()))
    assert trace == [
        ("[C]", True, 1, 0, 4, False, "C"),
        ("[C]", True, 2, 0, 3, False, "CC"),
        ("[Branch1]", False, 2, 0, 2, True, "CC"),  # its index comes next
        ("[C]", False, 2, 1, 1, False, "CC"),  # the index: a branch of one token opens
        ("[O]", True, 3, 0, 2, False, "CCO"),  # the branch's atom; its budget spent, it closes
        ("[C]", True, 4, 0, 3, False, "CC(C)O"),
    ]
    assert state.actions == []  # consume records no action: that is Grammar.apply's job
    assert state.mol().GetNumAtoms() == 4


def test_a_saturated_main_chain_ignores_the_rest_as_selfies_does():
    state = GrammarState()
    assert _consume(state, "[C]") and _consume(state, "[F]")
    assert state.done and state.free_bonds == 0
    assert not _consume(state, "[C]") and state.smiles() == "CF"
    assert canonical_smiles(sf.decoder("[C][F][C]")) == "CF"


def test_a_ring_closes_when_its_index_is_read():
    ring = ["[C]", "[=C]", "[C]", "[=C]", "[C]", "[=C]", "[Ring1]", "[=Branch1]"]
    state = GrammarState()
    for s in ring[:-1]:
        _consume(state, s)
    assert state.reading_index and state.smiles() == "C=CC=CC=C"  # the ring is pending
    assert _consume(state, ring[-1]) and state.rings == [(0, 5, 1)]
    assert state.smiles() == "c1ccccc1"  # closing the ring makes it aromatic


@pytest.mark.parametrize("smiles", DRUGS)
def test_selfies_round_trip_of_drugs(smiles):
    canonical = canonical_smiles(smiles)
    lists = selfies_orderings(canonical, 3, seed=11)
    assert 1 <= len(lists) <= 3 and len({tuple(x) for x in lists}) == len(lists)  # distinct
    for symbols in lists:
        assert decode_symbols(symbols) == canonical
        assert canonical_smiles(sf.decoder("".join(symbols))) == canonical  # selfies agrees


def test_orderings_start_canonical_and_are_seeded():
    aspirin = canonical_smiles(DRUGS[0])
    a = selfies_orderings(aspirin, 4, seed=3)
    assert a == selfies_orderings(aspirin, 4, seed=3)
    assert a[0] == selfies_orderings(aspirin, 1, seed=99)[0]  # canonical order, whatever the seed
    assert selfies_orderings(aspirin, 4, seed=0) == selfies_orderings(aspirin, 4, seed=0)
    assert len(a) == 4 and a != selfies_orderings(aspirin, 4, seed=5)


def test_several_fragments_are_refused():
    with pytest.raises(GrammarError) as err:
        selfies_orderings("CCO.Cl", 1, 0)
    assert str(err.value) == "several fragments"


def test_token_roles_name_how_the_decoder_reads_each_token():
    symbols = ["[C]", "[Branch1]", "[C]", "[O]", "[C]", "[=C]", "[Ring1]", "[=Branch1]"]
    assert token_roles(symbols) == [
        ("[C]", "atom"), ("[Branch1]", "branch"), ("[C]", "index"), ("[O]", "atom"),
        ("[C]", "atom"), ("[=C]", "atom"), ("[Ring1]", "ring"), ("[=Branch1]", "index")]


@pytest.mark.parametrize("call", [token_roles, decode_symbols])
def test_an_unsupported_symbol_is_a_one_phrase_error(call):
    with pytest.raises(GrammarError) as err:
        call(["[C]", "[C@@H1]", "[O]"])
    assert str(err.value) == "unsupported token [C@@H1]"


def test_decode_symbols_known_answers():
    assert decode_symbols([]) == ""
    assert decode_symbols(["[C]", "[C]", "[O]"]) == "CCO"
    assert decode_symbols(["[O]", "[=C]", "[=O]"]) == "O=C=O"
    assert decode_symbols(["[C]", "[Branch1]"]) == "C"  # an incomplete opener: no change yet
    charged = ["[N+1]", "[Branch1]", "[C]", "[C]", "[C]", "[C]"]  # N+ (C) C C
    assert decode_symbols(charged) == "CC[N+]C" == canonical_smiles(sf.decoder("".join(charged)))
