"""dt.online.odt and dt.online.buffer without a model: hindsight relabelling through the edit
MDP's replay (and its failed-score rule), the oracle's scorer for rollouts, the buffer's
first-in-first-out and distinct keeping. The runs with a model are in
tests/scripts/test_online_script.py."""

from __future__ import annotations

import numpy as np
import pytest
from rdkit import Chem

from dt.generate.rollout import Rollout
from dt.mdp.grammar import STOP, Grammar
from dt.mdp.objectives import ObjectiveSet
from dt.mdp.scorer import Scorer
from dt.online.agents import Budget, Meter
from dt.online.env import Oracle
from dt.online.odt import BudgetSpent, OracleScorer, ReplayBuffer, relabel

ETHANOL = ["[C]", "[C]", "[O]"]


@pytest.fixture(scope="module")
def grammar() -> Grammar:
    return Grammar.from_token_sequences([ETHANOL, ["[C]", "[O]"]])


def _rollout(grammar: Grammar, symbols, stopped=True) -> Rollout:
    actions = grammar.encode_symbols(symbols)
    return Rollout(grammar.decode(actions), np.array([0.9]), np.array([np.nan]), len(actions),
                   stopped, actions)


class _NanScorer(Scorer):
    def submit(self, mols, keys):
        out = super().submit(mols, keys).result()
        out[[k == "CC" for k in keys]] = np.nan
        from dt.mdp.step import ReadyScores

        return ReadyScores(out)


def test_relabel_replays_through_the_step_and_drops_what_a_failed_score_ends(grammar):
    qed = ObjectiveSet.parse("qed")
    ep = relabel(grammar, _rollout(grammar, ETHANOL), Scorer(qed))
    assert ep.actions[-1] == STOP and ep.smiles == "CCO"
    assert ep.rewards.sum() == pytest.approx(qed.score_mol(Chem.MolFromSmiles("CCO"))[0])
    assert relabel(grammar, _rollout(grammar, ETHANOL), _NanScorer(qed)) is None
    assert relabel(grammar, _rollout(grammar, ETHANOL, stopped=False), Scorer(qed)) is None
    terminal = relabel(grammar, _rollout(grammar, ETHANOL), Scorer(qed),
                       qed.with_rewards("terminal"))
    assert terminal.rewards[:-1].tolist() == [[0.0]] * 3
    assert terminal.rewards[-1, 0] == pytest.approx(ep.rewards.sum())


def test_the_oracle_scorer_counts_first_calls_and_stops_at_the_budget(grammar):
    oracle = Oracle(ObjectiveSet.parse("qed"))
    scorer = OracleScorer(oracle, Meter(oracle, Budget(2), False, "test"))
    state = grammar.new_state()
    grammar.apply(state, grammar.token_to_id["[C]"])
    out = scorer.submit([state.mol(), None], [state.smiles(), None]).result()
    assert oracle.calls == 1 and np.isfinite(out[0]).all() and np.isnan(out[1]).all()
    grammar.apply(state, grammar.token_to_id["[O]"])
    with pytest.raises(BudgetSpent):
        scorer.submit([state.mol()], [state.smiles()])
    assert oracle.calls == 2


def test_the_buffer_keeps_the_newest_and_each_trajectory_once(grammar):
    qed = ObjectiveSet.parse("qed")
    eps = [relabel(grammar, _rollout(grammar, s), Scorer(qed))
           for s in (ETHANOL, ["[C]", "[O]"], ETHANOL)]
    distinct = ReplayBuffer(5, distinct=True)
    distinct.add(eps)
    assert [e.smiles for e in distinct.episodes] == ["CO", "CCO"]  # the repeat moved to the end
    fifo = ReplayBuffer(2)
    fifo.add(eps)
    assert [e.smiles for e in fifo.episodes] == ["CO", "CCO"] and len(fifo) == 2
    assert fifo.returns().shape == (2, 1)
