"""dt.campaign.sweep_settings: SweepConfig, tune.py's flags. The fields it borrows from
train.py's settings keep their type and help (or say what the sweep's default changes), its
own defaults, and that it loads no torch or Ray."""

from __future__ import annotations

import dataclasses
import typing

from tests.conftest import assert_loads_none_of
from dt.campaign.sweep_settings import DEFAULT_DATASET, SweepConfig
from dt.generate.config import CALIBRATION_MOLECULES
from dt.train.settings import ModelArguments, TrainingDefaults
from dt.utils.parser import Parser

BORROWED = {"max_steps": TrainingDefaults, "init_from": ModelArguments,
            "per_device_train_batch_size": TrainingDefaults}


def test_the_module_loads_no_torch_ray_or_transformers():
    assert_loads_none_of("import dt.campaign.sweep_settings",
                         ("torch", "ray", "transformers", "numpy", "rdkit"))


def test_borrowed_fields_keep_their_source_s_type_and_help():
    ours = {f.name: f for f in dataclasses.fields(SweepConfig)}
    hints = typing.get_type_hints(SweepConfig)
    for name, source in BORROWED.items():
        theirs = {f.name: f for f in dataclasses.fields(source)}[name]
        assert hints[name] == typing.get_type_hints(source)[name], name
        assert set(ours[name].metadata) == set(theirs.metadata), name
    # unchanged default: the source's help; changed default: a help that says so
    batch = "per_device_train_batch_size"
    assert ours[batch].metadata["help"] == {f.name: f for f in dataclasses.fields(
        TrainingDefaults)}[batch].metadata["help"]
    assert SweepConfig().per_device_train_batch_size == TrainingDefaults().per_device_train_batch_size
    for name in ("max_steps", "init_from"):
        assert getattr(SweepConfig(), name) != getattr(BORROWED[name](), name)
        assert ours[name].metadata["help"] != {f.name: f for f in dataclasses.fields(
            BORROWED[name])}[name].metadata["help"]
    assert (SweepConfig().max_steps, SweepConfig().init_from) == (600, "none")


def test_own_fields_come_first_then_the_borrowed_ones_in_order():
    names = [f.name for f in dataclasses.fields(SweepConfig)]
    assert names[-3:] == list(BORROWED)
    assert names[0] == "dataset" and "progress" in names[:-3]
    assert all(f.metadata.get("help") for f in dataclasses.fields(SweepConfig))


def test_defaults_and_flags_through_a_parser():
    cfg = SweepConfig()
    assert cfg.dataset == DEFAULT_DATASET and cfg.calibrate_rollouts == CALIBRATION_MOLECULES
    (cfg,) = Parser("tune.py", [SweepConfig]).parse(
        ["--num_samples", "2", "--max_steps", "10", "--init_from", "priors/moses",
         "--search", "random", "--no_progress"])
    assert (cfg.num_samples, cfg.max_steps, cfg.init_from, cfg.search, cfg.progress) == (
        2, 10, "priors/moses", "random", False)
