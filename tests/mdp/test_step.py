"""dt.mdp.step: the edit MDP's one step. The reward forms (dense, terminal, held, proxy), the
one failed-score rule (the episode ends there, its reason counted, its values NaN), lockstep
rows built once, single-row stepping and the replay of logged actions.

Expected values are RDKit's own scores of the molecules (Descriptors / QED), not the step's.
"""

from __future__ import annotations

import numpy as np
import pytest
from rdkit import Chem
from rdkit.Chem import QED, Crippen

from dt.mdp.features import CHEM_FEATURES, state_features
from dt.mdp.grammar import STOP, Grammar, GrammarError
from dt.mdp.objectives import ObjectiveSet
from dt.mdp.scorer import Scorer
from dt.mdp.step import NAN_PROXY, NAN_SCORE, REJECTED, EditStep, ReadyScores, replay

ETHANOL = ["[C]", "[C]", "[O]"]  # CCO: three changes of the molecule
ISOPROPANOL = ["[C]", "[C]", "[Branch1]", "[C]", "[C]", "[O]"]  # CC(C)O: a branch token too
MOLS = {"C": "C", "CC": "CC", "CCO": "CCO"}


@pytest.fixture(scope="module")
def grammar() -> Grammar:
    return Grammar.from_token_sequences([ETHANOL, ISOPROPANOL])


def qed(smiles: str) -> float:
    return QED.qed(Chem.MolFromSmiles(smiles))


def logp(smiles: str) -> float:
    return Crippen.MolLogP(Chem.MolFromSmiles(smiles))


class NanScorer:
    """A scorer that fails (NaN) on the molecules in ``bad``; counts the molecules it scored."""

    def __init__(self, objectives: ObjectiveSet, bad: set[str] = frozenset()):
        self.objectives, self.bad = objectives, bad
        self.inner = Scorer(objectives)
        self.scored: list[str] = []

    def submit(self, mols, keys):
        self.scored += list(keys)
        out = self.inner.score_mols(mols, keys)
        out[[k in self.bad for k in keys]] = np.nan
        return ReadyScores(out)


class FakeProxy:
    """Predicts [heavy atoms] for every molecule (NaN for the molecules in ``bad``)."""

    def __init__(self, bad: set[str] = frozenset()):
        self.bad = bad

    def predict_mols(self, mols):
        mean = np.array([[np.nan if Chem.MolToSmiles(m) in self.bad else m.GetNumAtoms()]
                         for m in mols], dtype=np.float64)
        return mean, np.zeros_like(mean)


# -- reward forms ------------------------------------------------------------------------------


def test_dense_rewards_are_the_changes_of_the_score_and_telescope_to_the_final(grammar):
    objectives = ObjectiveSet.parse("qed,logp")
    ep = replay(grammar, grammar.encode_symbols(ETHANOL), Scorer(objectives))
    assert ep.ended is None and ep.smiles == "CCO" and ep.actions[-1] == STOP
    expect = np.array([[qed(s), logp(s)] for s in ("C", "CC", "CCO")])
    np.testing.assert_allclose(ep.rewards[:3], np.diff(np.vstack([[0, 0], expect]), axis=0),
                               atol=1e-12)
    assert ep.rewards[3].tolist() == [0.0, 0.0]  # STOP leaves the molecule as it is
    np.testing.assert_allclose(ep.rewards.sum(0), expect[-1], atol=1e-12)
    np.testing.assert_allclose(ep.final, expect[-1])
    obj = len(CHEM_FEATURES) + 6  # the state feature f(s_t): 0, then each molecule's score
    assert ep.states[0, obj] == 0 and ep.states[2, obj] == pytest.approx(qed("CC"), abs=1e-6)


def test_terminal_rewards_come_at_the_end_and_only_the_final_molecule_is_scored(grammar):
    objectives = ObjectiveSet.parse("qed").with_rewards("terminal")
    scorer = NanScorer(objectives)
    ep = replay(grammar, grammar.encode_symbols(ETHANOL), scorer)
    assert scorer.scored == ["CCO"]  # no dense objective: the changed states are not scored
    assert ep.rewards[:-1].tolist() == [[0.0]] * 3
    assert ep.rewards[-1, 0] == pytest.approx(qed("CCO"), abs=1e-12)
    assert (ep.states[:, len(CHEM_FEATURES) + 6] == 0).all()  # a held feature reads 0
    # mixed: a dense logP scores every state, the terminal QED still pays at the end only
    mixed = ObjectiveSet.parse("qed,logp").with_rewards(["terminal", "dense"])
    ep = replay(grammar, grammar.encode_symbols(ETHANOL), Scorer(mixed))
    assert ep.rewards[:-1, 0].tolist() == [0.0] * 3
    assert ep.rewards[-1, 0] == pytest.approx(qed("CCO"), abs=1e-12)
    assert ep.rewards[:, 1].sum() == pytest.approx(logp("CCO"), abs=1e-12)


def test_a_held_measured_objective_pays_its_logged_value_at_the_end(grammar):
    objectives = ObjectiveSet.parse("qed,column=pIC50")
    ep = replay(grammar, grammar.encode_symbols(ETHANOL), Scorer(objectives),
                measured=np.array([0.0, 6.5]))
    assert ep.rewards[:-1, 1].tolist() == [0.0] * 3 and ep.rewards[-1, 1] == 6.5
    assert ep.final[1] == 6.5
    assert ep.rewards[:, 0].sum() == pytest.approx(qed("CCO"), abs=1e-12)
    with pytest.raises(ValueError):  # no logged value: nothing to pay
        replay(grammar, grammar.encode_symbols(ETHANOL), Scorer(objectives))
    # stepped online without the logged value, the held reward is unknown (NaN), not 0
    step = EditStep(grammar, objectives, 1)
    for a in grammar.encode_symbols(ETHANOL)[:-1]:
        step.step_one(0, a, Scorer(objectives))
    end = step.end(np.zeros(1, dtype=np.int64), Scorer(objectives))[0]
    assert end[0] == 0.0 and np.isnan(end[1])


def test_a_proxy_gives_dense_rewards_that_still_sum_to_the_logged_value(grammar):
    objectives = ObjectiveSet.parse("column=pIC50")
    ep = replay(grammar, grammar.encode_symbols(ETHANOL), Scorer(objectives),
                measured=np.array([6.5]), proxy=FakeProxy())
    np.testing.assert_allclose(ep.rewards[:, 0], [1.0, 1.0, 1.0, 6.5 - 3.0])
    assert ep.rewards.sum() == pytest.approx(6.5)
    obj = len(CHEM_FEATURES) + 6  # the feature is p(s_t)
    assert ep.states[:, obj].tolist() == [0.0, 1.0, 2.0, 3.0]
    # stepped online, the proxy predicts each changed state in the step
    step = EditStep(grammar, objectives, 1, proxy=FakeProxy())
    rewards = [step.step_one(0, a, Scorer(objectives))[0]
               for a in grammar.encode_symbols(ETHANOL)[:-1]]
    assert rewards == [1.0, 1.0, 1.0] and step.values[0, 0] == 3.0


# -- the one failed-score rule -----------------------------------------------------------------


def test_a_nan_dense_score_ends_the_episode_there_and_keeps_nothing(grammar):
    objectives = ObjectiveSet.parse("qed")
    scorer = NanScorer(objectives, bad={"CC"})
    ep = replay(grammar, grammar.encode_symbols(ETHANOL), scorer)
    assert ep.ended == NAN_SCORE and len(ep.actions) == 2  # up to and including the failure
    assert np.isnan(ep.rewards[1, 0]) and np.isnan(ep.final[0])  # not the last finite value
    step = EditStep(grammar, objectives, 3)
    rows = np.arange(3)
    a = grammar.encode_symbols(ETHANOL)
    step.step(rows, [a[0]] * 3, scorer)
    seen = step.step(rows[:2], [a[1], STOP], scorer)  # row 0 makes CC, row 1 stops
    assert seen.rows.tolist() == [0] and seen.failed.tolist() == [True]
    assert step.failed.tolist() == [True, False, False] and step.ended[0] == NAN_SCORE
    assert step.reasons == {NAN_SCORE: 1} and np.isnan(step.values[0, 0])


def test_a_state_rdkit_rejects_ends_the_episode(grammar, monkeypatch):
    from dt.mdp.tokens import GrammarState

    objectives = ObjectiveSet.parse("qed").with_rewards("terminal")  # even with nothing due
    step = EditStep(grammar, objectives, 1)
    step.step_one(0, grammar.encode_symbols(ETHANOL)[0], Scorer(objectives))
    monkeypatch.setattr(GrammarState, "mol", lambda self: None)  # RDKit rejects what follows
    rewards = step.step_one(0, grammar.encode_symbols(ETHANOL)[1], Scorer(objectives))
    assert step.failed[0] and step.ended[0] == REJECTED and rewards.tolist() == [0.0]
    end = step.submit_end(np.zeros(1, dtype=np.int64), Scorer(objectives))
    assert end.scores is None  # an ended row's final molecule is not scored


def test_a_nan_final_terminal_score_or_proxy_prediction_ends_the_episode(grammar):
    objectives = ObjectiveSet.parse("qed").with_rewards("terminal")
    ep = replay(grammar, grammar.encode_symbols(ETHANOL), NanScorer(objectives, {"CCO"}))
    assert ep.ended == NAN_SCORE and len(ep.actions) == 4
    # a terminal objective's intermediate NaN is not due: nothing fails along the way
    ep = replay(grammar, grammar.encode_symbols(ETHANOL), NanScorer(objectives, {"CC"}))
    assert ep.ended is None
    measured = ObjectiveSet.parse("column=pIC50")
    ep = replay(grammar, grammar.encode_symbols(ETHANOL), Scorer(measured),
                measured=np.array([6.5]), proxy=FakeProxy(bad={"CC"}))
    assert ep.ended == NAN_PROXY
    step = EditStep(grammar, measured, 1, proxy=FakeProxy(bad={"CC"}))
    for a in grammar.encode_symbols(ETHANOL)[:2]:
        rewards = step.step_one(0, a, Scorer(measured))
    assert step.ended[0] == NAN_PROXY and np.isnan(rewards[0])


# -- lockstep rows and single-row stepping -----------------------------------------------------


def test_lockstep_rows_are_built_and_scored_once_and_match_single_rows(grammar):
    objectives = ObjectiveSet.parse("qed,logp")
    scorer = NanScorer(objectives)
    batch = EditStep(grammar, objectives, 3)
    actions = grammar.encode_symbols(ISOPROPANOL)
    for a in actions:
        batch.step(np.arange(3), [a] * 3, scorer)
    assert scorer.scored[-1] == "CC(C)O"
    assert len(scorer.scored) == len(set(scorer.scored))  # each molecule once, for 3 rows
    single = EditStep(grammar, objectives, 1)
    total, last = np.zeros(2), None
    for a in actions:
        last = single.step_one(0, a, Scorer(objectives))
        total += last
    assert last.tolist() == [0.0, 0.0]  # STOP
    np.testing.assert_allclose(total, [qed("CC(C)O"), logp("CC(C)O")], atol=1e-12)
    np.testing.assert_array_equal(batch.values, np.tile(single.values, (3, 1)))
    feats = batch.features([0, 2])
    assert feats.shape == (2, 6 + len(CHEM_FEATURES) + 2 + 32) and feats.dtype == np.float32
    np.testing.assert_array_equal(feats[1], state_features(single.states[0], single.chem[0]))


def test_a_start_fragment_is_the_origin_of_the_rewards(grammar):
    objectives = ObjectiveSet.parse("qed")
    step = EditStep(grammar, objectives, 2)
    fragment = grammar.encode_symbols(ETHANOL[:2])[:-1]  # CC, its prefix C unscored
    scorer = NanScorer(objectives)
    step.start(np.arange(2), fragment, scorer)
    assert set(scorer.scored) == {"CC"} and all(s.protected == 2 for s in step.states)
    r = step.step_one(0, grammar.encode_symbols(ETHANOL)[2], scorer)
    assert r[0] == pytest.approx(qed("CCO") - qed("CC"), abs=1e-12)


def test_replay_needs_a_stop(grammar):
    with pytest.raises(GrammarError):
        replay(grammar, grammar.encode_symbols(ETHANOL)[:-1], Scorer(ObjectiveSet.parse("qed")))
