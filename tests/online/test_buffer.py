"""dt.online.buffer beyond what test_odt.py checks (relabelling, first-in-first-out and
distinct keeping): the ragged store of episodes, the legal-action masks along an episode,
the mean entropy over legal actions, and the windows a batch is drawn from, masks included."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dt.data.sequences import SequenceSpec
from dt.generate.rollout import Rollout
from dt.mdp.grammar import STOP, Grammar
from dt.mdp.objectives import ObjectiveSet
from dt.mdp.scorer import Scorer
from dt.online.buffer import ReplayBuffer, legal_masks, mean_entropy, relabel, to_episodes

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


def test_mean_entropy_over_legal_actions_only():
    legal = torch.tensor([[[True, True, True, False], [True, False, False, False]]])
    logits = torch.zeros(1, 2, 4, requires_grad=True)
    steps = torch.tensor([[1.0, 1.0]])
    h = mean_entropy(logits, legal, steps)
    assert h.item() == pytest.approx(np.log(3) / 2)  # uniform over 3, then one legal: 0
    h.backward()
    assert torch.isfinite(logits.grad).all()  # no NaN from the illegal actions
    only_first = mean_entropy(logits.detach(), legal, torch.tensor([[1.0, 0.0]]))
    assert only_first.item() == pytest.approx(np.log(3))  # a weight 0 step does not count
    peaked = torch.tensor([[[10.0, 0.0, 0.0, 99.0], [0.0, 0.0, 0.0, 0.0]]])
    assert mean_entropy(peaked, legal, steps).item() < h.item()
    assert mean_entropy(logits.detach(), legal, torch.zeros(1, 2)).item() == 0.0


def test_a_batch_draws_windows_of_the_buffer_with_their_masks(grammar, episodes):
    masks_made = []

    def masks(ep, fragment):
        masks_made.append(ep.smiles)
        return legal_masks(grammar, ep.actions, fragment)

    buffer = ReplayBuffer(10, distinct=True, masks=masks)
    buffer.add(episodes, fragment=1)
    buffer.add(episodes[:1])  # already held: moved, its masks not computed again
    assert len(masks_made) == len(episodes) and len(buffer) == len(episodes)
    assert buffer.episodes[-1].smiles == episodes[0].smiles
    spec = _spec(episodes, context=3)  # the 5-step episode gives two windows
    batch = buffer.sample(32, spec, np.random.default_rng(0))
    n, t = batch["actions"].shape
    assert n == 32 and t <= 3
    assert batch["legal_actions"].shape == (32, t, grammar.num_actions)
    assert batch["entropy_steps"].shape == (32, t)
    for row in range(n):
        live = batch["attention_mask"][row].bool()
        acts = batch["actions"][row][live]
        # each chosen action was legal where it was taken
        assert batch["legal_actions"][row][live].gather(1, acts[:, None]).all()
        assert (batch["entropy_steps"][row][~live] == 0).all()  # padding weighs nothing
    # the first step of every episode was forced (fragment=1): weight 0 where timestep is 0
    first = batch["timesteps"] == 0
    assert (batch["entropy_steps"][first & batch["attention_mask"].bool()] == 0).all()
    assert (batch["entropy_steps"][(batch["timesteps"] > 0) & batch["attention_mask"].bool()]
            == 1).all()
    same = buffer.sample(32, spec, np.random.default_rng(0))
    assert torch.equal(same["actions"], batch["actions"])  # the rng decides the draw


def test_a_batch_without_masks_and_the_returns_of_an_empty_buffer(episodes):
    buffer = ReplayBuffer(2)
    assert buffer.returns().shape == (0, 0) and len(buffer) == 0
    buffer.add(episodes)
    batch = buffer.sample(4, _spec(episodes, 64), np.random.default_rng(1))
    assert "legal_actions" not in batch and batch["returns_to_go"].shape[-1] == 1
    np.testing.assert_allclose(buffer.returns(), np.stack([e.final for e in episodes[-2:]]))
