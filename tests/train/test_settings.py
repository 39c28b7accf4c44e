"""dt.train.settings: ModelArguments and TrainingDefaults, train.py's own flags. They load
without torch or transformers, and DTTrainingArguments carries every default and help text
of TrainingDefaults over Hugging Face's TrainingArguments."""

from __future__ import annotations

import dataclasses

import pytest

from tests.conftest import assert_loads_none_of
from dt.train.settings import ModelArguments, TrainingDefaults


def test_the_module_loads_only_the_standard_library():
    assert_loads_none_of("import dt.train.settings",
                         ("torch", "transformers", "numpy", "rdkit", "accelerate"))


def test_every_setting_has_help_and_the_default_model_is_buildable():
    for cls in (ModelArguments, TrainingDefaults):
        assert all(f.metadata.get("help") for f in dataclasses.fields(cls)), cls
    m = ModelArguments()
    assert m.hidden_size % m.n_head == 0  # the attention heads divide the width
    assert 0 <= m.return_dropout < 1 and 0 <= m.objective_dropout < 1
    assert 0 < m.top_fraction <= 1 and m.context_steps >= 1
    choices = dataclasses.fields(TrainingDefaults)
    sampling = next(f for f in choices if f.name == "train_sampling_strategy")
    assert TrainingDefaults().train_sampling_strategy in sampling.metadata["choices"]


def test_a_help_text_with_a_percent_sign_survives_argparse():
    """argparse formats help with %: a literal one must be doubled (top_fraction's 10%%)."""
    from dt.utils.parser import Parser

    parser = Parser("train.py", [ModelArguments, TrainingDefaults])
    text = parser.format_help(full=True)
    assert "the top 10%" in text and "10%%" not in text


@pytest.mark.slow
def test_dt_training_arguments_carry_the_defaults_and_help_over_transformers():
    from transformers import TrainingArguments

    from dt.train import trainer

    assert trainer.ModelArguments is ModelArguments  # one class, re-exported
    args = trainer.DTTrainingArguments(output_dir="unused", report_to="none")
    theirs = {f.name: f for f in dataclasses.fields(trainer.DTTrainingArguments)}
    hf = {f.name for f in dataclasses.fields(TrainingArguments)}
    for f in dataclasses.fields(TrainingDefaults):
        if f.name != "output_dir":  # given above
            assert getattr(args, f.name) == f.default, f.name  # enums compare to their text
        assert theirs[f.name].metadata["help"] == f.metadata["help"], f.name
        assert theirs[f.name].default == f.default, f.name
    # every default lays over a Trainer setting of that name (a misspelt one would be a new,
    # unused flag); overwrite_output_dir is molDT's own (transformers 5 dropped it)
    assert {f.name for f in dataclasses.fields(TrainingDefaults)} - hf <= {"overwrite_output_dir"}
    assert args.learning_rate is None  # decided later: from scratch or fine-tuned
