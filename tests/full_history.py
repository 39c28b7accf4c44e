"""The uncached reference loop of rollouts, for the tests: the usual Decision Transformer
evaluation, which appends each new step to the history and runs the whole sequence again.

It has the interface of :class:`dt.generate.rollout.CachedSteps` (pass it as ``rollout(...,
steps=FullHistorySteps)``), so the cached path can be checked against it action for action.
"""

from __future__ import annotations

import numpy as np
import torch

from dt.model import DecisionTransformerModel


class FullHistorySteps:
    """The whole history [B, t+1, ...] re-run at every step."""

    def __init__(self, model: DecisionTransformerModel, batch: int, max_steps: int,
                 guidance: float | None):
        self.model, self.guidance = model, guidance
        self.hist: dict[str, list[torch.Tensor]] = {"r": [], "s": [], "a": [], "t": []}

    def logits(self, rtg: torch.Tensor | None, states: torch.Tensor, prev: torch.Tensor | None,
               t: torch.Tensor) -> torch.Tensor:
        """[B, A] logits of the last step (with guidance: uncond + w (cond - uncond), the
        unconditional pass on null returns)."""
        hist = self.hist
        if prev is not None:
            hist["a"].append(prev)
        hist["r"].append(rtg if rtg is not None else states.new_zeros(len(states), 0))
        hist["s"].append(states)
        hist["t"].append(t)
        n = len(hist["r"])
        a = hist["a"] + [torch.zeros_like(t)]  # a_t is unknown: causal attention hides it
        inputs = dict(returns_to_go=torch.stack(hist["r"], 1), states=torch.stack(hist["s"], 1),
                      actions=torch.stack(a, 1), timesteps=torch.stack(hist["t"], 1))
        cond = self.model(**inputs).logits  # [B, n, A]
        assert cond.shape[1] == n
        if self.guidance is None:
            return cond[:, -1]
        uncond = self.model(**inputs, drop_returns=torch.ones(len(states), dtype=torch.bool)).logits
        return uncond[:, -1] + self.guidance * (cond[:, -1] - uncond[:, -1])

    def keep(self, alive: np.ndarray) -> np.ndarray:
        """Drop the rows not ``alive``; the rest keep their order."""
        order = np.flatnonzero(alive)
        index = torch.from_numpy(order)
        self.hist = {k: [h[index] for h in v] for k, v in self.hist.items()}
        return order
