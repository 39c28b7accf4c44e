"""Online fine-tuning's data (``dt.online.odt``): hindsight relabelling of rollouts into
logged episodes through the edit MDP's replay, and the replay buffer of trajectories the
training windows are drawn from, with each trajectory's legal-action masks for ODT's entropy
constraint."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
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

__all__ = ["ReplayBuffer", "legal_masks", "mean_entropy", "offline_episodes", "relabel",
           "to_episodes"]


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


def legal_masks(grammar: Grammar, actions: Sequence[int], fragment: int = 0,
                ring_limits: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The rollouts' legal-action masks along an episode: [T, A] bool, row t the actions
    legal before a_t (``Grammar.legal_mask``, the fragment protected after its ``fragment``
    actions, as ``dt.generate.rollout`` does), and [T] bool, True at the steps the policy chose
    (t >= ``fragment``: a start fragment's actions are forced, not sampled)."""
    state = grammar.new_state()
    masks = []
    for t, a in enumerate(actions):
        if fragment and t == fragment:
            state.protected = state.num_atoms  # later edits add to the fragment
        masks.append(grammar.legal_mask(state, ring_limits))
        grammar.apply(state, int(a))
    return np.stack(masks), np.arange(len(actions)) >= fragment


def mean_entropy(logits: torch.Tensor, legal: torch.Tensor, steps: torch.Tensor
                 ) -> torch.Tensor:
    """The policy's mean entropy (nats) over the weighted steps: logits [B, T, A], legal
    [B, T, A] bool (every row with at least one True), steps [B, T] float weights (0: a
    padded or forced step). A scalar, differentiable in ``logits``."""
    logp = torch.log_softmax(logits.float().masked_fill(~legal, float("-inf")), dim=-1)
    # p log p with log p set to 0 where illegal: 0 * -inf would be NaN, in the forward and
    # (through a mask applied after the product) in the gradient
    h = -(logp.exp() * logp.masked_fill(~legal, 0.0)).sum(-1)  # [B, T]
    return (h * steps).sum() / steps.sum().clamp_min(1.0)


class ReplayBuffer:
    """The ``capacity`` most recent trajectories (first in, first out), and batches of
    training windows drawn from them. With ``distinct`` it holds each action sequence once:
    a trajectory already there is moved to the newest end rather than added again. With
    ``masks`` (a function of an episode and its forced-step count, :func:`legal_masks`) each
    added episode's legal-action masks are computed once and every batch carries them."""

    def __init__(self, capacity: int, distinct: bool = False,
                 masks: Callable[[Episode, int], tuple[np.ndarray, np.ndarray]] | None = None):
        self.capacity, self.distinct, self.masks = capacity, distinct, masks
        # key -> (episode, its masks or None), oldest first; the key is the action sequence
        # (distinct) or a count
        self._items: OrderedDict[tuple[int, ...] | int, tuple] = OrderedDict()
        self._added = 0

    def __len__(self) -> int:
        return len(self._items)

    @property
    def episodes(self) -> list[Episode]:
        """The trajectories, oldest first."""
        return [ep for ep, _ in self._items.values()]

    def add(self, episodes: Iterable[Episode], fragment: int = 0) -> None:
        """Append ``episodes`` (oldest first), whose first ``fragment`` actions were forced (a
        start fragment); the oldest in the buffer leave to make room."""
        for ep in episodes:
            key = tuple(ep.actions) if self.distinct else self._added
            self._added += 1
            old = self._items.pop(key, None)
            masks = (old[1] if old is not None else self.masks(ep, fragment)) \
                if self.masks is not None else None
            self._items[key] = (ep, masks)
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
        attention_mask [n, T], scaled and normalised by ``spec``; with masks also
        legal_actions [n, T, A] bool and entropy_steps [n, T] float (1 at a chosen step)."""
        from dt.data.sequences import TrajectoryCollator, TrajectoryWindows

        ds = TrajectoryWindows(to_episodes(self.episodes), spec)  # every window of the buffer
        picks = rng.integers(len(ds), size=n)
        batch = TrajectoryCollator()([ds[int(j)] for j in picks])
        if self.masks is not None:
            stored = [m for _, m in self._items.values()]
            t, a = batch["actions"].shape[1], stored[0][0].shape[1]
            legal = torch.ones(n, t, a, dtype=torch.bool)  # padding: any row, weight 0
            steps = torch.zeros(n, t)
            for row, j in enumerate(picks):
                i, start = ds.index[j]
                length = ds.lengths[j]
                mask, free = stored[i]
                legal[row, :length] = torch.from_numpy(mask[start:start + length])
                steps[row, :length] = torch.from_numpy(free[start:start + length]).float()
            batch["legal_actions"], batch["entropy_steps"] = legal, steps
        return batch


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
