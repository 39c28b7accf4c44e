"""The SELFIES edit grammar: exact incremental decoding, masks, round trips."""

from __future__ import annotations

from itertools import islice

import numpy as np
import pytest
import selfies as sf

from dt.chem.molecules import canonical_smiles
from dt.mdp.grammar import STOP, STOP_TOKEN, Grammar, GrammarError
from dt.mdp.tokens import selfies_orderings
from dt.mdp.tokens import encode_smiles
from dt.data.corpus import DEFAULT_CORPUS, read_smiles


@pytest.fixture(scope="module")
def corpus() -> list[str]:
    return [canonical_smiles(s) for s in islice(read_smiles(DEFAULT_CORPUS), 400)]


@pytest.fixture(scope="module")
def grammar(corpus) -> Grammar:
    return Grammar.from_token_sequences(s for c in corpus for s in selfies_orderings(c, 3, 0))


def _reference(symbols: list[str], state) -> str:
    """What selfies.decoder says of a prefix, minus a trailing incomplete opener."""
    k = len(symbols)
    if state.pending is not None:
        k -= 1 + len(state.pending[2])
    return canonical_smiles(sf.decoder("".join(symbols[:k]))) if k > 0 else ""


def test_vocabulary_starts_with_stop_and_roles_are_corpus_roles(grammar):
    assert grammar.tokens[0] == STOP_TOKEN and STOP == 0
    assert "[C]" in grammar.roles["atom"] and "[Branch1]" in grammar.roles["branch"]
    assert "[Ring1]" in grammar.roles["ring"]
    # MOSES uses [P] only as an index digit, never as an atom.
    assert "[P]" in grammar.roles["index"] and "[P]" not in grammar.roles["atom"]


@pytest.mark.slow
def test_every_prefix_matches_the_selfies_decoder(corpus, grammar):
    for smi in corpus[:150]:
        for symbols in selfies_orderings(smi, 2, 7):
            state = grammar.new_state()
            for i, a in enumerate(grammar.encode_symbols(symbols)[:-1]):
                assert grammar.legal_mask(state)[a], (smi, i)  # the data is always legal
                grammar.apply(state, a)
                assert state.smiles() == _reference(symbols[: i + 1], state)


def test_random_legal_rollouts_match_the_selfies_decoder(grammar):
    rng = np.random.default_rng(0)
    for _ in range(200):
        state, symbols = grammar.new_state(), []
        for _ in range(40):
            legal = np.flatnonzero(grammar.legal_mask(state))
            a = int(rng.choice(legal[legal != STOP] if len(legal) > 1 else legal))
            if a == STOP:
                break
            grammar.apply(state, a)
            symbols.append(grammar.tokens[a])
            assert state.smiles() == _reference(symbols, state)
            assert state.mol() is not None


def test_round_trip_of_every_corpus_molecule(corpus, grammar):
    for smi in corpus:
        for actions in grammar.encode(smi, orderings=3, seed=1):
            assert actions[-1] == STOP
            assert grammar.decode(actions) == smi


def test_random_orderings_differ_and_are_seeded(grammar):
    smi = "CC(=O)Nc1ccc(O)cc1"  # paracetamol
    a = grammar.encode(smi, orderings=4, seed=3)
    assert len({tuple(x) for x in a}) == len(a) > 1
    assert a == grammar.encode(smi, orderings=4, seed=3)
    assert a[0] == grammar.encode(smi)[0]  # canonical order first


def test_stereo_and_isotopes_are_dropped_charges_kept(grammar):
    # L-alanine and its enantiomer are one molecule to molDT.
    assert grammar.decode(grammar.encode("C[C@@H](N)C(=O)O")[0]) == "CC(N)C(=O)O"
    assert grammar.decode(grammar.encode("C[C@H](N)C(=O)O")[0]) == "CC(N)C(=O)O"
    charged = Grammar.from_token_sequences(selfies_orderings("C[N+](C)(C)C", 1, 0) +
                                           selfies_orderings("CC(=O)[O-]", 1, 0))
    assert charged.decode(charged.encode("C[N+](C)(C)C")[0]) == "C[N+](C)(C)C"
    assert charged.decode(charged.encode("CC(=O)[O-]")[0]) == "CC(=O)[O-]"


def test_masks(grammar):
    state = grammar.new_state()
    m = grammar.legal_mask(state)
    assert not m[STOP]  # STOP not on the empty molecule
    assert not any(m[grammar.token_to_id[t]] for t in grammar.roles["branch"] + grammar.roles["ring"])
    assert not m[grammar.token_to_id["[P]"]]  # never an atom in the corpus
    grammar.apply(state, grammar.token_to_id["[C]"])
    grammar.apply(state, grammar.token_to_id["[C]"])
    m = grammar.legal_mask(state)
    assert m[STOP] and m[grammar.token_to_id["[Branch1]"]]
    grammar.apply(state, grammar.token_to_id["[Branch1]"])
    assert state.reading_index
    m = grammar.legal_mask(state)  # an index token only where SELFIES reads an index
    assert set(np.flatnonzero(m)) == {grammar.token_to_id[t] for t in grammar.roles["index"]}
    assert not m[STOP]


def test_branch_masked_where_selfies_would_skip_it(grammar):
    # C=C: after [=C] the second carbon has 2 free bonds -> branch allowed; after [F] none.
    state = grammar.new_state()
    for t in ["[C]", "[F]"]:
        grammar.apply(state, grammar.token_to_id[t])
    assert state.done  # F saturates the main chain: every later token would be a no-op
    assert np.flatnonzero(grammar.legal_mask(state)).tolist() == [STOP]


def test_unchanged_steps_are_reported(grammar):
    state = grammar.new_state()
    changes = [grammar.apply(state, grammar.token_to_id[t])
               for t in ["[C]", "[C]", "[Branch1]", "[C]", "[O]", "[C]"]]
    assert changes == [True, True, False, False, True, True]
    assert state.smiles() == "CC(C)O"


def test_json_round_trip_and_errors(grammar, tmp_path):
    p = tmp_path / "g.json"
    grammar.save(p)
    g2 = Grammar.load(p)
    assert g2.tokens == grammar.tokens and g2.roles == grammar.roles
    p.write_text("{not json")
    with pytest.raises(GrammarError, match="cannot read"):
        Grammar.load(p)
    with pytest.raises(GrammarError):
        Grammar.from_json({"name": "something-else"})


def test_encode_rejections(grammar):
    with pytest.raises(GrammarError, match="unparseable"):
        grammar.encode("C1CC(")
    with pytest.raises(GrammarError, match="several fragments"):
        grammar.encode("CCO.Cl")
    with pytest.raises(GrammarError, match="vocabulary"):
        grammar.encode("C[Se]C")
    with pytest.raises(GrammarError, match="longer than 60 tokens"):
        grammar.encode("C" * 80)
    with pytest.raises(GrammarError, match="after STOP"):
        state = grammar.new_state()
        grammar.apply(state, grammar.token_to_id["[C]"])
        grammar.apply(state, STOP)
        grammar.apply(state, grammar.token_to_id["[C]"])



def test_encode_smiles_known_answers():
    assert encode_smiles("OCC", 1, 0, 60) == ("CCO", [["[C]", "[C]", "[O]"]])
    # seed 1, not 0: RDKit's randomSeed=0 means "not seeded"
    assert encode_smiles("OCC", 3, 1, 60) == ("CCO", [["[C]", "[C]", "[O]"],
                                                      ["[C]", "[Branch1]", "[C]", "[C]", "[O]"],
                                                      ["[O]", "[C]", "[C]"]])
    ring = ["[C]", "[=C]", "[C]", "[=C]", "[C]", "[=C]", "[Ring1]", "[=Branch1]"]
    assert encode_smiles("C1=CC=CC=C1", 1, 0, 60) == ("c1ccccc1", [ring])
    # a callable seed gets the canonical SMILES: the same seed gives the same orderings
    seen = []
    by_molecule = encode_smiles("OC(=O)c1ccccc1", 3, lambda c: seen.append(c) or 5, 60)
    assert seen == ["O=C(O)c1ccccc1"] and by_molecule == encode_smiles("OC(=O)c1ccccc1", 3, 5, 60)


def test_encode_smiles_rejection_reasons():
    for smiles, reason in [("C1CC(", "unparseable SMILES"), ("", "unparseable SMILES"),
                           ("CCO.Cl", "several fragments"), ("CCCCCC", "longer than 5 tokens")]:
        with pytest.raises(GrammarError) as err:
            encode_smiles(smiles, 1, 0, 5)
        assert str(err.value) == reason
    with pytest.raises(GrammarError, match=r"^token not in vocabulary: \[Se\]$"):
        encode_smiles("C[Se]C", 1, 0, 60, vocabulary={"[C]"})


def test_encode_is_encode_smiles_in_action_ids(corpus, grammar):
    for smi in corpus[:50]:
        canonical, symbol_lists = encode_smiles(smi, 3, 1, grammar.max_length)
        assert canonical == smi
        assert grammar.encode(smi, orderings=3, seed=1) == [grammar.encode_symbols(s)
                                                            for s in symbol_lists]

def test_share_molecule_needs_the_same_actions(grammar):
    actions = grammar.encode("CCO")[0][:-1]  # without STOP
    a, b, c = grammar.new_state(), grammar.new_state(), grammar.new_state()
    for act in actions:
        grammar.apply(a, act)
        grammar.apply(b, act)
    b.share_molecule(a)
    assert b.mol() is a.mol() and b.smiles() == "CCO"
    grammar.apply(c, actions[0])
    with pytest.raises(ValueError, match="same actions"):
        c.share_molecule(a)


def test_closure_size_limit_masks_closures_of_unseen_sizes(grammar):
    """A chain of 8 carbons, then [Ring1]: index q joins atom 7 to atom 7 - (q + 1) (0 at
    the least), a ring of 7 - (7 - (q + 1)) + 1 = q + 2 atoms. With ring sizes 3..7 known,
    q <= 5 is legal (q = 0 only raises the order of the existing bond 6-7), q >= 6 is not."""
    limited = Grammar.from_json({**grammar.to_json(), "closure_sizes": [3, 4, 5, 6, 7]})
    state = limited.new_state()
    for token in ["[C]"] * 8 + ["[Ring1]"]:
        limited.apply(state, limited.token_to_id[token])
    mask, free = limited.legal_mask(state), limited.legal_mask(state, ring_sizes=False)
    values = limited._index_value
    assert mask.any() and (mask <= free).all()
    for i in np.flatnonzero(free):
        assert mask[i] == (values[i] <= 5), (limited.tokens[i], values[i])
    # the 7-ring closure really makes a 7-ring; the unlimited grammar can make an 8-ring
    for q, size in ((5, 7), (6, 8)):
        s = limited.new_state()
        for token in ["[C]"] * 8 + ["[Ring1]"]:
            limited.apply(s, limited.token_to_id[token])
        limited.apply(s, int(np.flatnonzero(free & (values == q))[0]))
        assert max(len(r) for r in s.mol().GetRingInfo().AtomRings()) == size
    assert Grammar.from_json(limited.to_json()).closure_sizes == [3, 4, 5, 6, 7]
    s = limited.new_state()
    for token in ["[C]"] * 8 + ["[Ring1]"]:
        limited.apply(s, limited.token_to_id[token])
    sizes = [limited.closure_size(s, int(i)) for i in np.flatnonzero(free)]
    assert sorted({x for x in sizes if x}) == list(range(3, 9))  # q = 1..6+; q = 0: none


def test_ring_sizes_of_known_molecules():
    from dt.mdp.grammar import ring_sizes_of

    assert ring_sizes_of(["C1CCCCCCC1", "c1ccccc1", "C1CC1", "CCO", "xx"]) == [3, 6, 8]
