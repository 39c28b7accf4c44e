"""Sweeps (dt/campaign/sweeps.py): the settings, made partly of train.py's, their checks, and
the outputs that need no Ray cluster (the sweep itself: tests/scripts/test_tune_script.py)."""

from __future__ import annotations

import dataclasses
import json
import math
import typing

import pytest


def test_the_trial_settings_are_train_pys():
    from dt.campaign.sweeps import SweepConfig
    from dt.train.trainer import DTTrainingArguments, ModelArguments

    ours = {f.name: f for f in dataclasses.fields(SweepConfig)}
    training = {f.name: f for f in dataclasses.fields(DTTrainingArguments)}
    model = {f.name: f for f in dataclasses.fields(ModelArguments)}
    batch = ours["per_device_train_batch_size"]
    assert batch.default == training[batch.name].default
    assert batch.metadata == training[batch.name].metadata
    hints = typing.get_type_hints(SweepConfig)
    assert hints["max_steps"] == typing.get_type_hints(DTTrainingArguments)["max_steps"]
    assert hints["init_from"] == typing.get_type_hints(ModelArguments)["init_from"]
    assert model["init_from"].default == "auto"
    cfg = SweepConfig()
    assert (cfg.max_steps, cfg.init_from, cfg.seed) == (600, "none", 0)  # the sweep's defaults


def test_tune_py_parses_the_borrowed_flags():
    from transformers import HfArgumentParser

    from dt.campaign.sweeps import SweepConfig

    (cfg,) = HfArgumentParser(SweepConfig).parse_args_into_dataclasses(
        args=["--max_steps", "5", "--init_from", "priors/moses", "--per_device_train_batch_size",
              "8", "--seed", "3"])
    assert (cfg.max_steps, cfg.init_from, cfg.per_device_train_batch_size, cfg.seed) == (
        5, "priors/moses", 8, 3)


@pytest.mark.parametrize("change, message", [
    ({"num_samples": 0}, "at least 1"),
    ({"evals_per_trial": 0}, "at least 1"),
    ({"cpus_per_trial": 0}, "--cpus_per_trial must be positive"),
    ({"gpus_per_trial": -1}, "--gpus_per_trial not negative"),
    ({"search": "grid"}, "unknown --search 'grid'"),
    ({"eval_episodes": 0}, "--eval_episodes must be at least 1"),
    ({"rank_top": 0}, "--rank_top and --calibration_targets must be at least 1"),
    ({"calibrate_rollouts": -1}, "--calibrate_rollouts not negative"),
])
def test_check_config_refuses_flags_outside_their_meaning(change, message):
    from dt.campaign.sweeps import SweepConfig, TuneError, check_config

    with pytest.raises(TuneError, match=message):
        check_config(SweepConfig(**change))
    check_config(SweepConfig())


def test_search_space_keeps_a_priors_architecture():
    pytest.importorskip("ray")
    from dt.campaign.sweeps import ARCHITECTURE_KEYS, MODEL_KEYS, search_space

    assert set(search_space()) == {"learning_rate", *MODEL_KEYS}
    assert set(search_space("priors/moses")) == {"learning_rate", *MODEL_KEYS} - set(
        ARCHITECTURE_KEYS)


def test_the_curves_and_the_best_line(tmp_path):
    from dt.campaign.sweeps import SweepResult, TrialRow, best_config_line, plot_curves

    rows = [TrialRow("a", "completed", 4, 0.5, {"n_layer": 2}, 0.12345, curve=[(2, 0.7), (4, 0.5)]),
            TrialRow("b", "stopped early", 2, 0.9, {"n_layer": 4}, curve=[(2, 0.9)]),
            TrialRow("c", "error", 0, math.nan, {"n_layer": 6})]
    plot_curves(rows, tmp_path / "curves.png", best="a")
    assert (tmp_path / "curves.png").read_bytes()[:4] == b"\x89PNG"
    line = json.loads(best_config_line(SweepResult(rows[0], rows, str(tmp_path))))
    assert line == {"trial_id": "a", "n_layer": 2, "eval_loss": 0.5, "calibration_mad": 0.1235}


def test_eval_steps_split_a_trial_evenly():
    from dt.campaign.sweeps import _eval_steps

    assert _eval_steps({"max_steps": 600, "evals_per_trial": 6}) == 100
    assert _eval_steps({"max_steps": 3, "evals_per_trial": 6}) == 1
