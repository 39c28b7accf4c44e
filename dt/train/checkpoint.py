"""Reading a saved model back safely: a checkpoint directory loads completely or not at all,
and nothing in it is unpickled."""

from __future__ import annotations

import json
import os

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
