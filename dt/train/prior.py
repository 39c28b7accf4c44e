"""Priors: models of a large corpus, and fine-tuning that starts from one.

A prior is an ordinary molDT checkpoint of one of two kinds:

- return-free, trained on a ``build_dataset.py --objective none`` dataset: ``return_dim`` 0,
  states and actions only. It knows what molecules look like; a logged dataset then teaches
  the conditioning.
- conditional (STGG+-style), trained on a scored corpus with ``--objective_dropout``: each
  objective of each training sequence is masked at random, so the model conditions on any
  subset of its objectives. It also knows how those objectives follow from the molecule.

Fine-tuning (:func:`init_from_prior`) builds a conditional model that starts out as the prior:

- the grammar is the prior's, and the dataset's action ids are mapped onto it; a dataset
  whose grammar uses a token (or a token in a role) the prior lacks is refused with a
  one-line error naming them (molDT does not extend a prior's vocabulary: new action rows
  would start untrained, and the prior's masks would not know their roles);
- the state features the prior knows keep its normalisation and its input weights; the
  dataset's extra features (the objectives' current values) get zero input weights;
- the return embedding and the null return start at zero, so at the first training step the
  model gives the prior's logits for any return (the tests check it);
- from a conditional prior, a dataset objective that is one of the prior's (the same score
  and parameters, and the same reward form, dense or terminal: their returns-to-go mean
  different things) keeps the prior's return weights and return scale; the prior's
  objectives the dataset lacks stay masked, their null vectors folded into the return
  bias; the null return starts as the prior's with every objective masked. At the first
  step the model gives the prior's logits conditioned on the shared objectives, and its
  unconditional half the prior's unconditional ones. Objectives the prior lacks start at
  zero, as from a return-free prior.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from dt.train.checkpoint import load_model
from dt.model import DecisionTransformerConfig, DecisionTransformerModel
from dt.data.dataset import Episodes
from dt.mdp.objectives import ObjectiveSet
from dt.data.sequences import SequenceSpec

DEFAULT_PRIOR = Path(__file__).resolve().parents[2] / "priors" / "moses"
# The conditional prior of the same molecules (QED, SA, logP, TPSA; terminal rewards):
# ``--init_from auto`` prefers it whenever a dataset's grammar fits (:func:`resolve_prior`).
CONDITIONAL_PRIOR = DEFAULT_PRIOR.parent / "moses-cond"


class PriorError(ValueError):
    """A user-facing, one-line error: the prior cannot be read or does not fit the data."""


def load_prior(path: str | Path) -> DecisionTransformerModel:
    """A prior checkpoint in eval mode; PriorError if unreadable, or trained with returns
    but without objective masking (a fine-tuned model, not a prior)."""
    try:
        model = load_model(str(path))
    except (ValueError, OSError) as err:
        raise PriorError(f"cannot use {path} as a prior: {err}") from None
    if model.config.return_dim != 0 and not model.has_null_objectives:
        raise PriorError(f"{path} is not a prior: it was trained with returns "
                         f"({model.config.return_dim} objectives) and without "
                         "--objective_dropout")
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


def resolve_prior(init_from: str, objectives: int, grammar: dict | None = None,
                  priors: Sequence[Path] = (CONDITIONAL_PRIOR, DEFAULT_PRIOR)
                  ) -> tuple[DecisionTransformerModel | None, Path | None, str]:
    """What ``--init_from`` means for a dataset with ``objectives`` objectives and the grammar
    ``grammar``: the prior (loaded), its path and "", or (None, None, why) from scratch. The
    one place that answers it (training, the workbench and the sweeps ask here).

    "none": from scratch. A path: that prior; PriorError if it cannot be read, if the dataset
    has no objectives (a return-free dataset trains a prior) or if ``grammar`` does not fit it.
    "auto": from scratch for a return-free dataset; else the first of ``priors`` (the
    conditional priors/moses-cond, then the return-free priors/moses) that exists, loads and
    fits ``grammar``, any but the last passed over silently; the last one missing, or not
    fitting, is from scratch with the reason, unreadable a PriorError. ``grammar`` None (no
    dataset yet) checks no fit: it names the prior that a dataset's molecules must fit.
    """
    if init_from == "none":
        return None, None, "from scratch (--init_from none)"
    if init_from != "auto":
        if objectives == 0:
            raise PriorError("--init_from needs a dataset with objectives: a return-free dataset "
                             "trains a prior from scratch (--init_from none)")
        path = Path(init_from)
        prior = load_prior(path)
        problems = [] if grammar is None else grammar_misfit(grammar,
                                                             prior.config.metadata["grammar"])
        if problems:
            raise PriorError(f"the dataset's grammar does not fit the prior {path}: the prior "
                             f"lacks {'; '.join(problems)} (rebuild the dataset from molecules "
                             "the prior's corpus covers, or train with --init_from none)")
        return prior, path, ""
    if objectives == 0:
        return None, None, "from scratch (a return-free dataset trains a prior)"
    *preferred, last = [Path(p) for p in priors]
    for path in preferred:
        if not (path / "model.safetensors").is_file():
            continue
        try:
            prior = load_prior(path)
        except PriorError:
            continue  # unreadable: the next prior decides
        if grammar is None or not grammar_misfit(grammar, prior.config.metadata["grammar"]):
            return prior, path, ""
    if not (last / "model.safetensors").is_file():
        return None, None, f"from scratch (no prior at {last})"
    prior = load_prior(last)
    problems = [] if grammar is None else grammar_misfit(grammar,
                                                         prior.config.metadata["grammar"])
    if problems:
        return None, None, (f"from scratch: the dataset's grammar does not fit the prior {last} "
                            f"(it lacks {'; '.join(problems)})")
    return prior, last, ""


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


def objective_slots(dataset_objectives: dict, prior: DecisionTransformerModel
                    ) -> list[int | None]:
    """For each dataset objective, the prior's objective slot that means the same thing
    (equal score and parameters, equal reward form), or None. All None for a return-free
    prior."""
    if not prior.config.return_dim:
        return [None] * len(dataset_objectives.get("objectives", []))
    ours = ObjectiveSet.from_json(dataset_objectives)
    theirs = ObjectiveSet.from_json(prior.config.metadata["objectives"])
    our_held, their_held = ours.held(), theirs.held()
    slots: list[int | None] = []
    for j, objective in enumerate(ours.objectives):
        match = [k for k, other in enumerate(theirs.objectives)
                 if other == objective and their_held[k] == our_held[j]]
        slots.append(match[0] if match else None)
    return slots


def _constant_features(prior: DecisionTransformerModel) -> set[str]:
    """The prior's state features that were always 0 in its data (a terminal objective's
    current value): a dataset may lack them, and their statistics mean nothing."""
    spec = SequenceSpec.from_json(prior.config.metadata["sequence"])
    names = prior.config.metadata["features"]["names"]
    return {n for n, m, s in zip(names, spec.state_mean, spec.state_std)
            if n.startswith("obj_") and m == 0.0 and s == 1.0}


def merge_normalization(spec: SequenceSpec, dataset_names: list[str], prior: DecisionTransformerModel,
                        slots: list[int | None] | None = None) -> SequenceSpec:
    """``spec`` with the prior's mean and std for every state feature the prior knows (but
    those always 0 in the prior's data), and the prior's return scale and shift for every
    objective ``slots`` maps onto one of the prior's (see :func:`objective_slots`)."""
    prior_spec = SequenceSpec.from_json(prior.config.metadata["sequence"])
    prior_pos = {n: i for i, n in enumerate(prior.config.metadata["features"]["names"])}
    constant = _constant_features(prior)
    mean, std = list(spec.state_mean), list(spec.state_std)
    for j, name in enumerate(dataset_names):
        if name in prior_pos and name not in constant:
            mean[j] = prior_spec.state_mean[prior_pos[name]]
            std[j] = prior_spec.state_std[prior_pos[name]]
    scale = list(spec.return_scale)
    shift = list(spec.return_shift) if spec.return_shift is not None else [0.0] * len(scale)
    for j, k in enumerate(slots or []):
        if k is not None:  # the prior's units: its return weights were learned in them
            scale[j] = prior_spec.return_scale[k]
            shift[j] = prior_spec.return_shift[k] if prior_spec.return_shift is not None else 0.0
    return SequenceSpec(scale, mean, std, spec.context_steps, spec.state_clip, spec.condition,
                        shift if spec.return_shift is not None or any(shift) else None)


def init_from_prior(prior: DecisionTransformerModel, dataset_features: dict,
                    dataset_objectives: dict, dropout: float, return_dropout: float,
                    metadata: dict, objective_dropout: float = 0.0
                    ) -> DecisionTransformerModel:
    """A conditional model with the prior's architecture and weights that starts out as it.

    ``dataset_features`` is the dataset's ``features.json`` (its ``names`` must include every
    feature the prior was trained on, in any order, but those always 0 in the prior's data);
    ``dataset_objectives`` its ``objectives.json``; ``metadata`` goes into the new config.
    Raises PriorError if a prior feature is missing from the dataset.
    """
    pc = prior.config
    constant = _constant_features(prior)
    prior_names = [n for n in pc.metadata["features"]["names"] if n not in constant]
    names = dataset_features["names"]
    position = {n: j for j, n in enumerate(names)}
    slots = objective_slots(dataset_objectives, prior)
    return_dim = len(slots)
    lacking = [n for n in prior_names if n not in position]
    if lacking:
        raise PriorError(f"the dataset lacks state features the prior was trained on: "
                         f"{', '.join(lacking[:5])}{' ...' if len(lacking) > 5 else ''}")
    config = DecisionTransformerConfig(
        state_dim=len(names), num_actions=pc.num_actions, return_dim=return_dim,
        hidden_size=pc.hidden_size, n_layer=pc.n_layer, n_head=pc.n_head,
        max_timestep=pc.max_timestep, context_steps=pc.context_steps,
        token_layout=pc.token_layout, dropout=dropout, attn_dropout=pc.attn_dropout,
        return_dropout=return_dropout, objective_dropout=objective_dropout,
        initializer_range=pc.initializer_range, metadata=metadata)
    model = DecisionTransformerModel(config)
    state = prior.state_dict()
    w = state.pop("embed_state.weight")  # [H, D_prior]
    prior_columns = [i for i, n in enumerate(pc.metadata["features"]["names"])
                     if n not in constant]
    new_w = torch.zeros(config.hidden_size, len(names), dtype=w.dtype)
    new_w[:, [position[n] for n in prior_names]] = w[:, prior_columns]  # new columns stay 0
    state["embed_state.weight"] = new_w
    h = config.hidden_size
    r_w = torch.zeros(h, return_dim)
    bias, unconditional = torch.zeros(h), torch.zeros(h)
    if pc.return_dim:  # a conditional prior: embed(R̂) = b + Σ_kept W_k r_k + Σ_masked n_k
        p_w, p_b = state.pop("embed_return.weight"), state.pop("embed_return.bias")
        nulls = state.pop("null_objectives")  # [K_prior, H]
        state.pop("null_return", None)
        shared = {k for k in slots if k is not None}
        for j, k in enumerate(slots):
            if k is not None:
                r_w[:, j] = p_w[:, k]
        bias = p_b + sum((nulls[k] for k in range(pc.return_dim) if k not in shared),
                         torch.zeros(h))
        unconditional = p_b + nulls.sum(0)
    state["embed_return.weight"] = r_w
    state["embed_return.bias"] = bias
    if model.has_null_return:
        state["null_return"] = unconditional
    if model.has_null_objectives:  # a conditional prior trained on from a prior
        state["null_objectives"] = torch.zeros(return_dim, h)
        for j, k in enumerate(slots):
            if k is not None:
                state["null_objectives"][j] = nulls[k]
    model.load_state_dict(state, strict=True)
    return model


def restrict(prior: DecisionTransformerModel, names: list[str]) -> DecisionTransformerModel:
    """A conditional prior as an ordinary conditional model of some of its objectives.

    The others stay masked (their null vectors folded into the return bias). The model has a
    null return, the prior with every objective masked, so that guidance w = 0 samples the
    prior unconditionally and w = 1 conditioned on ``names``; nothing is trained (it is
    :func:`init_from_prior` on the prior's own features). Its metadata is the prior's, with
    the objectives, return scale and return range of ``names`` only. Raises PriorError for a
    return-free prior or a name that is not one of its objectives.
    """
    meta = prior.config.metadata
    objectives = meta["objectives"]
    have = [o["name"] for o in objectives.get("objectives", [])]
    unknown = [n for n in names if n not in have]
    if not prior.config.return_dim or unknown:
        raise PriorError(f"the prior's objectives are {', '.join(have) or 'none'}; "
                         f"cannot condition it on {', '.join(unknown or names)}")
    keep = [have.index(n) for n in names]
    subset = {**objectives, "objectives": [objectives["objectives"][k] for k in keep]}
    # the masked objectives' state features (always 0, terminal rewards) go, as a dataset of
    # ``names`` would not have them
    dropped = {f"obj_{n}" for n in have if n not in names}
    features = meta["features"]
    columns = [j for j, n in enumerate(features["names"]) if n not in dropped]
    features = {**features, "names": [features["names"][j] for j in columns],
                "dim": len(columns)}
    spec = SequenceSpec.from_json(meta["sequence"])
    spec.return_scale = [spec.return_scale[k] for k in keep]
    if spec.return_shift is not None:
        spec.return_shift = [spec.return_shift[k] for k in keep]
    spec.state_mean = [spec.state_mean[j] for j in columns]
    spec.state_std = [spec.state_std[j] for j in columns]
    metadata = {**meta, "objectives": subset, "sequence": spec.to_json(), "features": features,
                "return_range": {n: meta.get("return_range", {})[n] for n in names
                                 if n in meta.get("return_range", {})},
                "sampling": {**meta["sampling"], "temperature": 1.0, "calibrated": False}}
    model = init_from_prior(prior, features, subset, 0.0, 0.1, metadata)
    return model.eval()
