"""dt.data.episodes: one molecule's work in a build. Encoding (its cheap rejections before
RDKit, the canonical form), the replay into a logged Episode (one per molecule, its canonical
ordering) with its failed-score count, and
the chunk functions the builder's workers run, in this process. The replay's reward forms
themselves are tested in tests/mdp/test_step.py."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from rdkit import Chem

from dt.chem.scores import describe
from dt.data import episodes
from dt.data.dataset import Episode
from dt.data.episodes import encode_molecule, max_chars, rollout_episode, split_of
from dt.mdp.grammar import STOP, Grammar, GrammarError
from dt.mdp.objectives import ObjectiveSet
from dt.mdp.scorer import Scorer
from dt.mdp.step import ReadyScores

MOLECULES = ["OCC", "c1ccccc1O", "CC(=O)N", "CCCN"]


@pytest.fixture(scope="module")
def grammar() -> Grammar:
    return Grammar.from_token_sequences(
        [encode_molecule(s, 60)[1] for s in MOLECULES])


@pytest.fixture
def worker():
    """The worker state the chunk functions read, cleared afterwards."""
    yield episodes._WORKER
    episodes.clear_worker()


class _NanAt(Scorer):
    """Scores NaN for one state."""

    def __init__(self, objectives, smiles: str):
        super().__init__(objectives)
        self.bad = smiles

    def submit(self, mols, keys):
        out = super().submit(mols, keys).result()
        out[[k == self.bad for k in keys]] = np.nan
        return ReadyScores(out)


def test_encoding_canonicalises_and_gives_a_symbol_list_that_decodes(grammar):
    canonical, symbols = encode_molecule("OCC", 60)
    assert canonical == "CCO" == Chem.MolToSmiles(Chem.MolFromSmiles("OCC"))
    assert all(isinstance(s, str) and s.startswith("[") for s in symbols)
    assert grammar.decode(grammar.encode_symbols(symbols)) == "CCO"
    assert encode_molecule("C(O)C", 60) == (canonical, symbols)  # same molecule, same symbols


@pytest.mark.parametrize("smiles, reason", [
    ("", "empty SMILES cell"), (None, "unparseable SMILES"), ("not a smiles", "unparseable SMILES"),
    ("C" * (max_chars(10) + 1), f"SMILES longer than {max_chars(10)} characters"),
    ("C" * 20, "longer than 10 tokens"),
])
def test_a_rejected_molecule_says_why(smiles, reason):
    with pytest.raises(GrammarError) as err:
        encode_molecule(smiles, 10)
    assert str(err.value) == reason


def test_the_character_limit_is_only_a_cheap_first_check():
    """A line of exactly max_chars characters is not refused by it: the token limit decides,
    and a molecule within both is accepted."""
    with pytest.raises(GrammarError, match="^longer than 10 tokens$"):
        encode_molecule("C" * max_chars(10), 10)
    assert max_chars(11) > max_chars(10) >= 3 * 10  # room for about 3 characters a token
    assert encode_molecule("BrC(Br)(Br)Br", 12)[0] == "BrC(Br)(Br)Br"


def test_split_of_is_all_train_at_0_and_all_validation_at_1():
    names = [f"C{'C' * i}O" for i in range(50)]
    assert {split_of(n, 0.0, 3) for n in names} == {"train"}
    assert {split_of(n, 1.0, 3) for n in names} == {"validation"}
    assert [split_of(n, 0.5, 0) for n in names] != [split_of(n, 0.5, 1) for n in names]


def test_rollout_episode_is_the_replay_as_a_logged_episode(grammar):
    qed = ObjectiveSet.parse("qed")
    actions = grammar.encode_symbols(encode_molecule("c1ccccc1O", 60)[1])
    ep = rollout_episode(grammar, actions, Scorer(qed))
    assert isinstance(ep, Episode) and ep.smiles == "Oc1ccccc1"
    assert list(ep.actions) == actions and ep.actions[-1] == STOP
    assert ep.states.shape[0] == ep.rewards.shape[0] == len(actions)
    assert ep.rewards.shape[1] == 1 and ep.rewards[-1, 0] == 0.0  # STOP changes nothing
    want = describe(Chem.MolFromSmiles("Oc1ccccc1"))["qed"]
    assert ep.final[0] == pytest.approx(want, abs=1e-9)
    assert ep.rewards.sum() == pytest.approx(want, abs=1e-9)  # they telescope
    assert ep.closures  # the ring's closure is recorded
    with pytest.raises(GrammarError):
        rollout_episode(grammar, actions[:-1], Scorer(qed))  # no STOP


def test_a_failed_score_is_counted_and_gives_no_episode(grammar):
    qed = ObjectiveSet.parse("qed")
    actions = grammar.encode_symbols(encode_molecule("CCCN", 60)[1])
    ended = Counter()
    assert rollout_episode(grammar, actions, _NanAt(qed, "CC"), ended=ended) is None
    assert sum(ended.values()) == 1
    assert rollout_episode(grammar, actions, _NanAt(qed, "CC")) is None  # no counter: fine


def test_a_measured_objective_needs_its_value_and_pays_it_at_stop(grammar):
    objectives = ObjectiveSet.parse("column=pIC50")
    actions = grammar.encode_symbols(encode_molecule("CCO", 60)[1])
    ep = rollout_episode(grammar, actions, Scorer(objectives), measured=np.array([6.5]))
    assert ep.rewards[:-1, 0].tolist() == [0.0] * (len(actions) - 1) and ep.rewards[-1, 0] == 6.5
    with pytest.raises(ValueError):
        rollout_episode(grammar, actions, Scorer(objectives), measured=np.array([np.nan]))


def test_the_chunk_functions_keep_order_and_report_rejections(grammar, worker):
    episodes._init_encode_worker(60)
    encoded = episodes._encode_chunk([("OCC", (1.0,)), ("", (2.0,)), ("CCCN", (3.0,))])
    assert [e[0] for e in encoded] == ["ok", "reject", "ok"]
    assert encoded[0][1] == "CCO" and encoded[0][3] == (1.0,)
    assert encoded[1] == ("reject", "empty SMILES cell", "", None)

    objectives = ObjectiveSet.parse("qed,column=pIC50")
    episodes._init_rollout_worker(grammar.to_json(), objectives.to_json())
    assert worker["measured"].tolist() == [False, True]
    chunk = [(c, symbols, [v[0]]) for _, c, symbols, v in (encoded[0], encoded[2])]
    chunk.append(("CCS", ["[C]", "[C]", "[S]"], [1.0]))  # [S] is not in the grammar
    out = episodes._rollout_chunk(chunk)
    assert [o[0] for o in out] == ["ok", "ok", "reject"]
    assert out[0][1] == "CCO" and isinstance(out[0][2], Episode)
    assert out[0][2].final[1] == 1.0 and out[1][2].final[1] == 3.0  # the measured values
    assert out[2][1] and out[2][2] == "CCS"


def test_a_molecule_whose_episode_ends_is_rejected_with_the_reason(grammar, worker):
    episodes._init_rollout_worker(grammar.to_json(), ObjectiveSet.parse("qed").to_json())
    worker["scorer"] = _NanAt(ObjectiveSet.parse("qed"), "CC")
    symbols = encode_molecule("CCCN", 60)[1]
    (out,) = episodes._rollout_chunk([("CCCN", symbols, [])])
    assert out[0] == "reject" and out[1].startswith("episode ended: ") and out[2] == "CCCN"
    episodes.clear_worker()
    assert episodes._WORKER == {}
