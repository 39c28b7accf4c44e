"""Sequences: logged trajectories -> padded (return-to-go, state, action) tensors.

This module is the one place where returns are scaled and states normalised; the
:class:`SequenceSpec` that does it is saved with the model (in its config metadata) and
used unchanged at generation time.

One training item is a whole episode when it fits ``context_steps``, otherwise a window
of ``context_steps`` steps (windows overlap by half). Returns-to-go are computed from the
rewards: R̂_t = Σ_{t' ≥ t} r_t' = f(final) − f(s_t), one entry per objective.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from dt.data.dataset import Episodes

IGNORE_INDEX = -100  # label of a step the loss skips (padding), as in PyTorch and transformers


@dataclass
class SequenceSpec:
    """How trajectories become model inputs; JSON-serialisable, saved with the model."""

    return_scale: list[float]  # [K] R̂ is divided by this (the std of final returns)
    state_mean: list[float]  # [D]
    state_std: list[float]  # [D]
    context_steps: int = 64
    state_clip: float = 10.0
    condition: bool = True  # False: the model never sees returns (behaviour cloning)
    # [K] subtracted before scaling (the mean of final returns), so that the model sees
    # returns centred on 0; None: no objective is centred (make_spec's centre mask is empty)
    return_shift: list[float] | None = None

    def scale_returns(self, rtg: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """[..., K] raw returns-to-go -> model units, (R̂ − shift) / scale (all zeros when not
        conditioning)."""
        scale = self.return_scale
        shift = self.return_shift if self.return_shift is not None else [0.0] * len(scale)
        if isinstance(rtg, torch.Tensor):
            out = ((rtg - torch.as_tensor(shift, dtype=rtg.dtype, device=rtg.device))
                   / torch.as_tensor(scale, dtype=rtg.dtype, device=rtg.device))
            return out if self.condition else torch.zeros_like(out)
        out = ((rtg - np.asarray(shift)) / np.asarray(scale)).astype(np.float32)
        return out if self.condition else np.zeros_like(out)

    def normalize_states(self, states: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        """[..., D] raw features -> standardised, clipped features."""
        c = self.state_clip
        if isinstance(states, torch.Tensor):
            mean = torch.as_tensor(self.state_mean, dtype=states.dtype, device=states.device)
            std = torch.as_tensor(self.state_std, dtype=states.dtype, device=states.device)
            return ((states - mean) / std).clamp(-c, c)
        out = (states - np.asarray(self.state_mean)) / np.asarray(self.state_std)
        return np.clip(out, -c, c).astype(np.float32)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> SequenceSpec:
        return cls(**d)


def make_spec(train: Episodes, features: dict, context_steps: int, condition: bool = True,
              center: bool | np.ndarray = False) -> SequenceSpec:
    """The scaling of a training split: the standard deviation of the final returns per
    objective (so a target one sd higher is one unit higher: the model sees the spread
    that conditioning must resolve, not the magnitude), and the state statistics recorded
    by the dataset builder.

    ``center`` (True, or a [K] bool mask) also subtracts the mean final return of those
    objectives first. Training centres the held ones (terminal and measured rewards, whose
    return-to-go is the final value on every step): a constant input far from 0 learns
    slowly, its offset dominating the gradient of the return weights. A dense return-to-go
    falls to 0 over an episode, so centring it on the final mean does not help (docs/priors.md,
    "How the conditional prior was trained")."""
    k = train.returns.shape[1]
    scale = train.returns.std(axis=0) if len(train) else np.ones(k)
    scale = np.where(scale > 1e-6, scale, 1.0)
    mask = np.broadcast_to(np.asarray(center, dtype=bool), (k,))
    shift = np.where(mask, train.returns.mean(axis=0), 0.0) if len(train) else np.zeros(k)
    condition = condition and k > 0  # a prior's data has no returns
    norm = features["normalization"]
    return SequenceSpec(return_scale=[float(s) for s in scale], state_mean=norm["mean"],
                        state_std=norm["std"], context_steps=context_steps, condition=condition,
                        return_shift=[float(s) for s in shift] if mask.any() else None)


class TrajectoryWindows(Dataset):
    """Torch dataset of model-ready windows over :class:`Episodes`.

    Item i is a dict of returns_to_go [T, K], states [T, D], actions [T], timesteps [T],
    labels [T] (T <= context_steps), already scaled and normalised by ``spec``.
    """

    def __init__(self, episodes: Episodes, spec: SequenceSpec):
        self.episodes, self.spec = episodes, spec
        k = spec.context_steps
        index = []
        for i, n in enumerate(episodes.lengths):
            if n <= k:
                index.append((i, 0))
            else:  # overlapping windows; the last one ends at the episode's end
                starts = list(range(0, n - k, max(k // 2, 1))) + [n - k]
                index += [(i, s) for s in starts]
        self.index = np.array(index, dtype=np.int64).reshape(-1, 2)
        self.lengths = [int(min(episodes.lengths[i], k)) for i, _ in self.index]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, j: int) -> dict[str, torch.Tensor]:
        i, start = self.index[j]
        ep, k = self.episodes, self.spec.context_steps
        lo = ep.offsets[i] + start
        hi = min(ep.offsets[i + 1], lo + k)
        rtg = ep.returns_to_go(i)[start:start + (hi - lo)]
        actions = torch.from_numpy(ep.actions[lo:hi])
        return {
            "returns_to_go": torch.from_numpy(self.spec.scale_returns(rtg)),
            "states": torch.from_numpy(self.spec.normalize_states(ep.states[lo:hi])),
            "actions": actions,
            "timesteps": torch.arange(start, start + (hi - lo), dtype=torch.long),
            "labels": actions.clone(),
        }


class TrajectoryCollator:
    """Right-pads a list of items to the longest: [B, T, ...] tensors plus attention_mask
    [B, T] (1 = real step). Padded labels are IGNORE_INDEX, so the loss skips them. Works as
    a DataLoader ``collate_fn`` and as a Hugging Face ``Trainer`` data collator."""

    def __call__(self, items: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        b, t = len(items), max(len(x["actions"]) for x in items)
        k = items[0]["returns_to_go"].shape[-1]
        d = items[0]["states"].shape[-1]
        out = {
            "returns_to_go": torch.zeros(b, t, k),
            "states": torch.zeros(b, t, d),
            "actions": torch.zeros(b, t, dtype=torch.long),
            "timesteps": torch.zeros(b, t, dtype=torch.long),
            "attention_mask": torch.zeros(b, t, dtype=torch.long),
            "labels": torch.full((b, t), IGNORE_INDEX, dtype=torch.long),
        }
        for row, x in enumerate(items):
            n = len(x["actions"])
            for key in ("returns_to_go", "states", "actions", "timesteps", "labels"):
                out[key][row, :n] = x[key]
            out["attention_mask"][row, :n] = 1
        return out
