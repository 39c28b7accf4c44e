"""Reading a saved model back safely: a checkpoint directory loads completely or not at all,
and nothing in it is unpickled; a Trainer checkpoint is checked whole before training resumes
from it."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import torch
from safetensors.torch import load_file

from dt.model import MODEL_TYPE, MODEL_VERSION, DecisionTransformerConfig, DecisionTransformerModel


def load_model(path: str, device: str | torch.device = "cpu") -> DecisionTransformerModel:
    """Load a molDT checkpoint directory (config.json + model.safetensors) in eval mode.

    The checkpoint loads completely or not at all: every weight the config implies must be
    in ``model.safetensors`` with its shape, nothing else may be, and every value must be
    finite. Raises ValueError with a one-line message when the directory is missing, lacks
    either file, holds another model type or the older GPT2Model layout, or when the config
    or the weights are unreadable (a truncated file, a pickle in its place), incomplete,
    mis-shaped or not finite. Nothing is unpickled.
    """
    path = os.fspath(path)
    if not os.path.isdir(path):
        raise ValueError(f"model directory not found: {path}")
    config_path = os.path.join(path, "config.json")
    if not os.path.isfile(config_path):
        raise ValueError(f"not a molDT checkpoint: {path} has no config.json")
    try:
        with open(config_path, encoding="utf-8") as f:
            config = json.load(f)
        model_type = config.get("model_type")
    except (OSError, ValueError, AttributeError) as err:
        raise ValueError(f"unreadable config.json in {path}: {err}") from None
    if model_type != MODEL_TYPE:
        raise ValueError(
            f"not a molDT checkpoint: {path} has model_type {model_type!r}, expected {MODEL_TYPE!r}"
        )
    if config.get("model_version", 1) != MODEL_VERSION:
        raise ValueError(f"{path} is a molDT checkpoint of model version "
                         f"{config.get('model_version', 1)} (this molDT reads version "
                         f"{MODEL_VERSION}): retrain it with this molDT")
    weights = os.path.join(path, "model.safetensors")
    if not os.path.isfile(weights):
        raise ValueError(f"not a molDT checkpoint: {path} has no model.safetensors")
    try:
        cfg = DecisionTransformerConfig.from_dict(config)
        model = DecisionTransformerModel(cfg)
    except (TypeError, ValueError) as err:
        raise ValueError(f"invalid config.json in {path}: {str(err).splitlines()[0]}") from None
    try:
        state = load_file(weights)  # safetensors: a header and raw tensors, never a pickle
    except Exception as err:  # SafetensorError, OSError, ...: a truncated or foreign file
        raise ValueError(f"{weights} is not a readable safetensors file "
                         f"({type(err).__name__}: {str(err).splitlines()[0][:120]})") from None
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        parts = ([f"missing {', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''}"]
                 if missing else [])
        parts += ([f"unexpected {', '.join(unexpected[:4])}"
                   f"{' ...' if len(unexpected) > 4 else ''}"] if unexpected else [])
        raise ValueError(f"{weights} does not match its config: {'; '.join(parts)}")
    for name, tensor in state.items():
        if tensor.shape != expected[name].shape:
            raise ValueError(f"{weights}: {name} has shape {tuple(tensor.shape)}, the config "
                             f"implies {tuple(expected[name].shape)}")
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            raise ValueError(f"{weights}: {name} holds NaN or infinite values")
    model.load_state_dict(state, strict=True)
    return model.to(device).eval()


# What Trainer reads when it resumes, besides the weights: the JSON state it cannot go on
# without, and the torch files it loads if present (weights_only=True, as it does).
TRAINER_STATE = "trainer_state.json"
TORCH_STATE_FILES = ("optimizer.pt", "scheduler.pt", "rng_state.pth")


def resume_problem(path: str | os.PathLike) -> str | None:
    """Why Trainer cannot resume from the checkpoint directory ``path`` (a ``checkpoint-N``),
    in a few words naming the damaged file, or None when it can: its trainer_state.json must
    be a JSON object with a global_step, its config and weights must load as
    :func:`load_model` loads them, and each of optimizer.pt, scheduler.pt and rng_state.pth
    present must load as Trainer loads it: ``torch.load(weights_only=True)``, which builds
    only tensors and plain containers (nothing is unpickled into code)."""
    from transformers.trainer_pt_utils import safe_globals  # Trainer's numpy allowlist

    path = os.fspath(path)
    if not os.path.isdir(path):
        return "no such directory"
    state = os.path.join(path, TRAINER_STATE)
    if not os.path.isfile(state):
        return f"it has no {TRAINER_STATE}"
    try:
        with open(state, encoding="utf-8") as f:
            if not isinstance(json.load(f).get("global_step"), int):
                raise ValueError("no global_step")
    except (OSError, ValueError, AttributeError) as err:
        return f"its {TRAINER_STATE} is damaged ({str(err).splitlines()[0][:80]})"
    try:
        load_model(path)
    except ValueError as err:
        return str(err)
    for name in TORCH_STATE_FILES:
        file = os.path.join(path, name)
        if not os.path.isfile(file):
            continue  # Trainer starts that part afresh (save_only_model checkpoints lack them)
        try:
            with safe_globals():
                torch.load(file, map_location="cpu", weights_only=True)
        except Exception as err:  # truncated zip, foreign pickle (refused), ...: all damage
            why = (str(err).strip().splitlines() or [type(err).__name__])[0][:80]
            return f"its {name} is damaged ({type(err).__name__}: {why})"
    return None


def check_resumable(path: str | os.PathLike) -> None:
    """ValueError (one line) unless Trainer can resume from the checkpoint ``path``
    (:func:`resume_problem`): it names the damaged file and, when there is one, the newest
    earlier checkpoint beside it that can be resumed from instead."""
    problem = resume_problem(path)
    if problem is None:
        return
    path = Path(path)
    step = _step(path)
    earlier = sorted((p for p in path.parent.glob("checkpoint-*")
                      if _step(p) is not None and step is not None and _step(p) < step),
                     key=_step, reverse=True)
    good = next((p for p in earlier if resume_problem(p) is None), None)
    instead = (f"; --resume_from_checkpoint {good} resumes from an earlier one" if good else
               "; no earlier checkpoint beside it can be resumed from: train afresh (without "
               "--resume_from_checkpoint)")
    raise ValueError(f"cannot resume from {path}: {problem}{instead}")


def _step(path: Path) -> int | None:
    m = re.fullmatch(r"checkpoint-(\d+)", path.name)
    return int(m.group(1)) if m else None
