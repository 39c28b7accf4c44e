"""dt.online.buffer beyond what test_odt.py checks (relabelling, first-in-first-out and
distinct keeping): the ragged store of episodes, the legal-action masks along an episode,
and the windows a batch is drawn from."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dt.data.sequences import SequenceSpec
from dt.generate.rollout import Rollout
from dt.mdp.grammar import STOP, Grammar
from dt.mdp.objectives import ObjectiveSet
from dt.mdp.scorer import Scorer
from dt.online.buffer import ReplayBuffer, legal_masks, relabel, to_episodes

SEQUENCES = [["[C]", "[C]", "[O]"], ["[C]", "[O]"], ["[C]", "[C]", "[C]", "[N]"], ["[N]"]]


@pytest.fixture(scope="module")
def grammar() -> Grammar:
    return Grammar.from_token_sequences(SEQUENCES)


@pytest.fixture(scope="module")
def episodes(grammar):
    qed, out = ObjectiveSet.parse("qed"), []
    for symbols in SEQUENCES:
        actions = grammar.encode_symbols(symbols)
        r = Rollout(grammar.decode(actions), np.array([0.5]), np.array([np.nan]), len(actions),
                    True, actions)
        out.append(relabel(grammar, r, Scorer(qed)))
    return out


def _spec(episodes, context: int) -> SequenceSpec:
    d = episodes[0].states.shape[1]
    return SequenceSpec(return_scale=[1.0], state_mean=[0.0] * d, state_std=[1.0] * d,
                        context_steps=context)


def test_to_episodes_keeps_each_episode_in_order(episodes):
    store = to_episodes(episodes)
    assert len(store) == len(episodes)
    assert store.lengths.tolist() == [len(e.actions) for e in episodes]
    assert store.smiles == [e.smiles for e in episodes]
    for i, e in enumerate(episodes):
        lo, hi = store.offsets[i], store.offsets[i + 1]
        assert store.actions[lo:hi].tolist() == list(e.actions)
        np.testing.assert_allclose(store.rewards[lo:hi], e.rewards, rtol=1e-6)
        np.testing.assert_allclose(store.states[lo:hi], e.states, rtol=1e-6)
        np.testing.assert_allclose(store.returns[i], e.final, rtol=1e-6)


def test_legal_masks_are_the_grammar_s_along_the_episode(grammar, episodes):
    ep = episodes[2]
    masks, chosen = legal_masks(grammar, ep.actions)
    assert masks.shape == (len(ep.actions), grammar.num_actions) and chosen.all()
    state = grammar.new_state()
    for t, a in enumerate(ep.actions):
        np.testing.assert_array_equal(masks[t], grammar.legal_mask(state))
        assert masks[t, a]  # the action taken was legal
        grammar.apply(state, a)
    assert masks[-1, STOP] and not (masks[:-1] == masks[-1]).all(-1).all()  # it changes
    _, forced = legal_masks(grammar, ep.actions, fragment=2)
    assert forced.tolist() == [False, False] + [True] * (len(ep.actions) - 2)


def test_a_batch_draws_windows_of_the_buffer(episodes):
    buffer = ReplayBuffer(10, distinct=True)
    buffer.add(episodes)
    buffer.add(episodes[:1])  # already held: moved to the newest end, not added again
    assert len(buffer) == len(episodes) and buffer.episodes[-1].smiles == episodes[0].smiles
    spec = _spec(episodes, context=3)  # the 5-step episode gives two windows
    batch = buffer.sample(32, spec, np.random.default_rng(0))
    n, t = batch["actions"].shape
    assert n == 32 and t <= 3 and set(batch) >= {"returns_to_go", "states", "actions",
                                                 "timesteps", "labels", "attention_mask"}
    assert "legal_actions" not in batch  # the training loss is the cross-entropy alone
    same = buffer.sample(32, spec, np.random.default_rng(0))
    assert torch.equal(same["actions"], batch["actions"])  # the rng decides the draw


def test_the_returns_of_an_empty_and_a_full_buffer(episodes):
    buffer = ReplayBuffer(2)
    assert buffer.returns().shape == (0, 0) and len(buffer) == 0
    buffer.add(episodes)
    batch = buffer.sample(4, _spec(episodes, 64), np.random.default_rng(1))
    assert batch["returns_to_go"].shape[-1] == 1
    np.testing.assert_allclose(buffer.returns(), np.stack([e.final for e in episodes[-2:]]))
