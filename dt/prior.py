"""Priors: return-free models of a large corpus, and fine-tuning that starts from one.

A prior is an ordinary molDT checkpoint trained on a return-free dataset
(``build_dataset.py --objective none``): ``return_dim`` 0, states and actions only. It knows
what molecules look like; a logged dataset then teaches the conditioning. Fine-tuning
(:func:`init_from_prior`) builds a conditional model that starts out as the prior:

- the grammar is the prior's, and the dataset's action ids are mapped onto it; a dataset
  whose grammar uses a token (or a token in a role) the prior lacks is refused with a
  one-line error naming them (molDT does not extend a prior's vocabulary: new action rows
  would start untrained, and the prior's masks would not know their roles);
- the state features the prior knows keep its normalisation and its input weights; the
  dataset's extra features (the objectives' current values) get zero input weights;
- the return embedding and the null return start at zero, so at the first training step the
  model gives the prior's logits for any return (the tests check it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dt.checkpoint import load_model
from dt.model import DecisionTransformerConfig, DecisionTransformerModel
from dt.dataset import Episodes
from dt.sequences import SequenceSpec

DEFAULT_PRIOR = Path(__file__).resolve().parent.parent / "priors" / "moses"


class PriorError(ValueError):
    """A user-facing, one-line error: the prior cannot be read or does not fit the data."""


def load_prior(path: str | Path) -> DecisionTransformerModel:
    """A prior checkpoint in eval mode; PriorError if unreadable or not return-free."""
    try:
        model = load_model(str(path))
    except (ValueError, OSError) as err:
        raise PriorError(f"cannot use {path} as a prior: {err}") from None
    if model.config.return_dim != 0:
        raise PriorError(f"{path} is not a prior: it was trained with returns "
                         f"({model.config.return_dim} objectives)")
    for key in ("grammar", "features", "sequence"):
        if key not in model.config.metadata:
            raise PriorError(f"prior {path} lacks metadata: {key}")
    return model


def grammar_misfit(dataset_grammar: dict, prior_grammar: dict) -> list[str]:
    """What keeps a dataset's grammar from fitting a prior's: tokens the prior lacks, and
    tokens the dataset uses in a role (atom, branch, ring, index) the prior never saw them in.
    An empty list means it fits. A dataset may have a longer ``max_length``; its longer
    episodes then share the prior's last timestep embedding."""
    problems = []
    prior_tokens = set(prior_grammar["tokens"])
    missing = [t for t in dataset_grammar["tokens"] if t not in prior_tokens]
    if missing:
        problems.append(f"tokens {' '.join(missing)}")
    for role, tokens in dataset_grammar["roles"].items():
        extra = sorted(set(tokens) - set(prior_grammar["roles"].get(role, [])) - set(missing))
        if extra:
            problems.append(f"{' '.join(extra)} as {role}")
    return problems


def action_map(dataset_grammar: dict, prior_grammar: dict) -> np.ndarray:
    """[dataset actions] int64: the prior's id of each dataset action id (STOP stays 0)."""
    index = {t: i for i, t in enumerate(prior_grammar["tokens"])}
    return np.array([index[t] for t in dataset_grammar["tokens"]], dtype=np.int64)


def remap_actions(episodes: Episodes | None, mapping: np.ndarray) -> Episodes | None:
    """The same episodes with their action ids mapped (a new store; the input is unchanged)."""
    if episodes is None:
        return None
    return Episodes(mapping[episodes.actions], episodes.rewards, episodes.states,
                    episodes.offsets, episodes.smiles, episodes.returns)


def merge_normalization(spec: SequenceSpec, dataset_names: list[str], prior: DecisionTransformerModel
                        ) -> SequenceSpec:
    """``spec`` with the prior's mean and std for every state feature the prior knows."""
    prior_spec = SequenceSpec.from_json(prior.config.metadata["sequence"])
    prior_pos = {n: i for i, n in enumerate(prior.config.metadata["features"]["names"])}
    mean, std = list(spec.state_mean), list(spec.state_std)
    for j, name in enumerate(dataset_names):
        if name in prior_pos:
            mean[j] = prior_spec.state_mean[prior_pos[name]]
            std[j] = prior_spec.state_std[prior_pos[name]]
    return SequenceSpec(spec.return_scale, mean, std, spec.context_steps, spec.state_clip,
                        spec.condition)


def init_from_prior(prior: DecisionTransformerModel, dataset_features: dict, return_dim: int,
                    dropout: float, return_dropout: float, metadata: dict
                    ) -> DecisionTransformerModel:
    """A conditional model with the prior's architecture and weights that starts out as it.

    ``dataset_features`` is the dataset's ``features.json`` (its ``names`` must include every
    feature the prior was trained on, in any order); ``metadata`` goes into the new config.
    Raises PriorError if a prior feature is missing from the dataset.
    """
    pc = prior.config
    prior_names = pc.metadata["features"]["names"]
    names = dataset_features["names"]
    position = {n: j for j, n in enumerate(names)}
    lacking = [n for n in prior_names if n not in position]
    if lacking:
        raise PriorError(f"the dataset lacks state features the prior was trained on: "
                         f"{', '.join(lacking[:5])}{' ...' if len(lacking) > 5 else ''}")
    config = DecisionTransformerConfig(
        state_dim=len(names), num_actions=pc.num_actions, return_dim=return_dim,
        hidden_size=pc.hidden_size, n_layer=pc.n_layer, n_head=pc.n_head,
        max_timestep=pc.max_timestep, context_steps=pc.context_steps,
        token_layout=pc.token_layout, dropout=dropout, attn_dropout=pc.attn_dropout,
        return_dropout=return_dropout, initializer_range=pc.initializer_range,
        metadata=metadata)
    model = DecisionTransformerModel(config)
    state = prior.state_dict()
    w = state.pop("embed_state.weight")  # [H, D_prior]
    new_w = torch.zeros(config.hidden_size, len(names), dtype=w.dtype)
    new_w[:, [position[n] for n in prior_names]] = w  # the objectives' columns stay 0
    state["embed_state.weight"] = new_w
    state["embed_return.weight"] = torch.zeros(config.hidden_size, return_dim)
    state["embed_return.bias"] = torch.zeros(config.hidden_size)
    if model.has_null_return:
        state["null_return"] = torch.zeros(config.hidden_size)
    model.load_state_dict(state, strict=True)
    return model
