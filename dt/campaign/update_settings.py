"""How an ``update`` builds and trains: :class:`UpdateSettings`, made of the scripts' own
settings classes.

The model fields are ``train.py``'s (:class:`dt.train.settings.ModelArguments`) and the build
fields ``data/build_dataset.py``'s (:class:`dt.data.settings.BuildConfig`), borrowed with
their types and help (``dt.utils.settings.borrow``), so they cannot drift from the
scripts'. The workbench's own fields are an update's budget (steps, minutes, batch size,
learning rate): they become ``DTTrainingArguments`` in :meth:`UpdateSettings.training_arguments`.
The settings are recorded in workbench.json at creation, flat, by field name.

Imports only settings modules (no torch, RDKit or pandas), so that ``workbench.py init --help``
answers at once; Trainer's arguments and the campaign's error load when they are used.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from typing import TYPE_CHECKING

from dt.data.settings import BuildConfig
from dt.train.settings import ModelArguments
from dt.utils.settings import arg, borrow, borrowing

if TYPE_CHECKING:
    from dt.train.trainer import DTTrainingArguments

MODEL_FIELDS = ("init_from", "hidden_size", "n_layer", "n_head", "return_dropout")
BUILD_FIELDS = ("val_fraction", "workers")
# Settings an earlier molDT recorded in workbench.json and this one retired (docs/levers.md),
# with the value that means what this molDT does (one atom ordering per molecule): that value
# is accepted and dropped, another is a one-line error.
RETIRED_FIELDS = {"augment": 1}


@dataclass
# a campaign's first rounds hold few molecules: a validation fraction of 5% would leave the
# validation loss one or two of them
@borrowing(val_fraction=borrow(BuildConfig, "val_fraction", default=0.1),
           workers=borrow(BuildConfig, "workers"))
@borrowing(**{name: borrow(ModelArguments, name) for name in MODEL_FIELDS})
class UpdateSettings:
    """How ``update`` (and the first training at creation) builds and trains: recorded in
    workbench.json at creation; ``steps`` and ``minutes`` may be overridden per update."""

    steps: int = arg(300, "Optimiser steps per update (with the default model about 1-2 "
                     "minutes on two busy CPU cores).")
    minutes: float = arg(3.0, "Wall-time cap of one update's training, in minutes.")
    batch_size: int = arg(32, "Training batch size.")
    learning_rate: float = arg(3e-4, "Peak AdamW learning rate of a fine-tuning update.")

    def check(self) -> None:
        """WorkbenchError (one line) for a setting outside its meaning."""
        from dt.campaign.state import WorkbenchError  # pandas: not for --help

        if self.steps < 1 or self.batch_size < 1 or self.workers < 1:
            raise WorkbenchError("--steps, --batch_size and --workers must be at least 1")
        if not self.minutes > 0 or not self.learning_rate > 0:
            raise WorkbenchError("--minutes and --learning_rate must be positive")
        if not 0 <= self.val_fraction < 1 or not 0 <= self.return_dropout < 1:
            raise WorkbenchError("--val_fraction and --return_dropout must lie in [0, 1)")

    def model_arguments(self) -> ModelArguments:
        """train.py's model settings, the workbench's fields over their defaults."""
        return ModelArguments(**{name: getattr(self, name) for name in MODEL_FIELDS})

    def training_arguments(self, output_dir: str, seed: int, progress: bool
                           ) -> DTTrainingArguments:
        """An update's Trainer settings: its budget, no evaluation or checkpoints (an update
        is short and its model is swapped in whole)."""
        from dt.train.trainer import DTTrainingArguments  # torch and transformers

        return DTTrainingArguments(
            output_dir=output_dir, max_steps=self.steps,
            per_device_train_batch_size=self.batch_size, learning_rate=self.learning_rate,
            eval_strategy="no", save_strategy="no", logging_steps=max(1, self.steps // 10),
            seed=seed, report_to="none", disable_tqdm=not progress)

    def build_config(self, **config) -> BuildConfig:
        """data/build_dataset.py's settings: ``config`` (input, objective, out, seed, ...)
        and the workbench's build fields."""
        return BuildConfig(**config, **{name: getattr(self, name) for name in BUILD_FIELDS})

    @classmethod
    def from_json(cls, data: dict) -> UpdateSettings:
        """The settings recorded in workbench.json; WorkbenchError for a field this molDT
        does not know (a workbench of another version), or a retired one recorded with a
        value other than the one this molDT's behaviour equals."""
        from dt.campaign.state import WorkbenchError

        data = dict(data)
        for name, value in RETIRED_FIELDS.items():
            recorded = data.pop(name, value)
            if recorded != value:
                raise WorkbenchError(f"workbench.json records {name} {recorded!r}, a setting "
                                     f"this molDT retired (it builds as {name} {value} did; "
                                     "docs/levers.md): create a new workbench")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise WorkbenchError(f"workbench.json records settings this molDT lacks: "
                                 f"{', '.join(unknown)}")
        return cls(**data)
