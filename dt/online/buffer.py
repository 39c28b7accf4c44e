"""Online fine-tuning's data (``dt.online.odt``): hindsight relabelling of rollouts into
logged episodes through the edit MDP's replay, and the replay buffer of trajectories the
training windows are drawn from; the legal-action masks along an episode (REINVENT's
likelihoods)."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch

from dt.mdp.grammar import Grammar, GrammarError
from dt.mdp.step import replay

if TYPE_CHECKING:  # dt.generate and dt.data load torch models and datasets: where used
    from dt.data.dataset import Episode, Episodes
    from dt.data.sequences import SequenceSpec
    from dt.generate.policy import Policy
    from dt.generate.rollout import Rollout
    from dt.mdp.objectives import ObjectiveSet
    from dt.mdp.scorer import Scorer

__all__ = ["ReplayBuffer", "legal_masks", "offline_episodes", "relabel", "to_episodes"]


def relabel(grammar: Grammar, r: Rollout, scorer: Scorer,
            objectives: ObjectiveSet | None = None) -> Episode | None:
    """The rollout ``r`` as a logged episode: its actions replayed through the edit MDP's
    step (:func:`dt.mdp.step.replay`, as the dataset builder replays) give the states [T, D]
    and rewards [T, K] a dataset would hold, so its return-to-go is what it reached
    (hindsight), f(final) = ``r.achieved``. ``scorer`` holds every state already (the
    oracle's cache): no oracle call. ``objectives`` (the model's: the scorer's with the
    model's reward forms, dense or terminal) sets the forms. None for a rollout cut at the
    step limit or ended by a failed score (a molecule RDKit rejects or cannot score)."""
    from dt.data.dataset import Episode

    if not r.stopped:
        return None
    try:
        ep = replay(grammar, r.actions, scorer, objectives)
    except GrammarError:
        return None
    if ep.ended is not None:
        return None
    return Episode(ep.smiles, ep.actions, ep.states, ep.rewards, ep.final, ep.closures)


def to_episodes(episodes: Sequence[Episode]) -> Episodes:
    """A ragged :class:`Episodes` store of a list of episodes (in order)."""
    from dt.data.dataset import Episodes

    lengths = [len(e.actions) for e in episodes]
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    return Episodes(np.concatenate([np.asarray(e.actions, dtype=np.int64) for e in episodes]),
                    np.concatenate([e.rewards for e in episodes]).astype(np.float32),
                    np.concatenate([e.states for e in episodes]).astype(np.float32), offsets,
                    [e.smiles for e in episodes],
                    np.stack([e.final for e in episodes]).astype(np.float32))


def legal_masks(grammar: Grammar, actions: Sequence[int], fragment: int = 0
                ) -> tuple[np.ndarray, np.ndarray]:
    """The rollouts' legal-action masks along an episode: [T, A] bool, row t the actions
    legal before a_t (``Grammar.legal_mask``, the fragment protected after its ``fragment``
    actions, as ``dt.generate.rollout`` does), and [T] bool, True at the steps the policy chose
    (t >= ``fragment``: a start fragment's actions are forced, not sampled)."""
    state = grammar.new_state()
    masks = []
    for t, a in enumerate(actions):
        if fragment and t == fragment:
            state.protected = state.num_atoms  # later edits add to the fragment
        masks.append(grammar.legal_mask(state))
        grammar.apply(state, int(a))
    return np.stack(masks), np.arange(len(actions)) >= fragment


class ReplayBuffer:
    """The ``capacity`` most recent trajectories (first in, first out), and batches of
    training windows drawn from them. With ``distinct`` it holds each action sequence once:
    a trajectory already there is moved to the newest end rather than added again."""

    def __init__(self, capacity: int, distinct: bool = False):
        self.capacity, self.distinct = capacity, distinct
        # key -> episode, oldest first; the key is the action sequence (distinct) or a count
        self._items: OrderedDict[tuple[int, ...] | int, Episode] = OrderedDict()
        self._added = 0

    def __len__(self) -> int:
        return len(self._items)

    @property
    def episodes(self) -> list[Episode]:
        """The trajectories, oldest first."""
        return list(self._items.values())

    def add(self, episodes: Iterable[Episode]) -> None:
        """Append ``episodes`` (oldest first); the oldest in the buffer leave to make room."""
        for ep in episodes:
            key = tuple(ep.actions) if self.distinct else self._added
            self._added += 1
            self._items.pop(key, None)
            self._items[key] = ep
            if len(self._items) > self.capacity:
                self._items.popitem(last=False)

    def returns(self) -> np.ndarray:
        """[N, K] the final-molecule values of the buffer's trajectories."""
        return (np.stack([ep.final for ep in self.episodes]) if self._items
                else np.zeros((0, 0)))

    def sample(self, n: int, spec: SequenceSpec, rng: np.random.Generator
               ) -> dict[str, torch.Tensor]:
        """A collated batch of ``n`` windows, each drawn uniformly from all the windows of the
        buffer (as an offline epoch sees them: an episode longer than the context gives
        several): returns_to_go [n, T, K], states [n, T, D], actions, timesteps, labels and
        attention_mask [n, T], scaled and normalised by ``spec``."""
        from dt.data.sequences import TrajectoryCollator, TrajectoryWindows

        ds = TrajectoryWindows(to_episodes(self.episodes), spec)  # every window of the buffer
        picks = rng.integers(len(ds), size=n)
        return TrajectoryCollator()([ds[int(j)] for j in picks])


def offline_episodes(path: str, policy: Policy, weights: np.ndarray, n: int) -> list[Episode]:
    """The ``n`` best training episodes of the dataset at ``path`` by score (``weights`` @
    returns, NaN last), worst first, their actions in the model's ids (a model fine-tuned
    from a prior acts in the prior's grammar)."""
    from dt.data.dataset import Episode, load_trajectories
    from dt.train.prior import action_map

    data = load_trajectories(path)
    ep = data.train
    mapping = action_map(data.meta.grammar, policy.metadata["grammar"])
    score = np.nan_to_num(ep.returns.astype(np.float64) @ weights, nan=-np.inf)
    out = []
    for i in np.argsort(score, kind="stable")[-n:]:  # ascending: the worst of them first
        lo, hi = ep.offsets[i], ep.offsets[i + 1]
        out.append(Episode(ep.smiles[i], mapping[ep.actions[lo:hi]].tolist(), ep.states[lo:hi],
                           ep.rewards[lo:hi], ep.returns[i].astype(np.float64)))
    return out
