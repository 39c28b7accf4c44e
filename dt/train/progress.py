"""Training's progress bar: one tqdm line with step/total, time left, loss and eval loss.

``Trainer`` prints its logged dictionaries (``{'loss': ..., 'epoch': '2.273'}``) every
``logging_steps``, beside its own bar in a terminal (ProgressCallback) or alone off one
(PrinterCallback). :func:`use_progress_bar` replaces both with :class:`TrainingProgress`,
which shows the same figures as the bar's postfix: a terminal keeps one line, and a log file
gets one line every 30 s (``dt.utils.cli.bar_options``). Every logged value still reaches
``training_log.jsonl`` and ``loss_curve.png`` (``dt.train.trainer.write_log``).
"""

from __future__ import annotations

from tqdm.auto import tqdm
from transformers import PrinterCallback, ProgressCallback, Trainer, TrainerCallback
from transformers.trainer import DEFAULT_PROGRESS_CALLBACK  # a notebook's own, in a notebook

from dt.utils.cli import bar_options, progress_enabled


class TrainingProgress(TrainerCallback):
    """A tqdm bar over the optimiser steps (resumed runs start at their step), its postfix the
    last logged training loss and evaluation loss, and a transient bar over evaluation
    batches. Only the main process draws; nothing with ``disable`` True."""

    def __init__(self, disable: bool = False):
        self.disable = disable
        self.bar: tqdm | None = None
        self.eval_bar: tqdm | None = None
        self.postfix: dict[str, str] = {}

    def on_train_begin(self, args, state, control, **kwargs):
        if state.is_world_process_zero and not self.disable:
            self.bar = tqdm(total=state.max_steps, initial=state.global_step, desc="training",
                            unit="step", dynamic_ncols=True, **bar_options())

    def on_step_end(self, args, state, control, **kwargs):
        if self.bar is not None:
            self.bar.update(state.global_step - self.bar.n)

    def on_log(self, args, state, control, logs=None, **kwargs):
        if self.bar is None or not logs:
            return
        for key, label in (("loss", "loss"), ("eval_loss", "eval loss")):
            if isinstance(logs.get(key), (int, float)):
                self.postfix[label] = f"{logs[key]:.4f}"
        # shown with the next update: a refresh here would bypass a log's 30 s interval
        self.bar.set_postfix(self.postfix, refresh=False)

    def on_prediction_step(self, args, state, control, eval_dataloader=None, **kwargs):
        if self.bar is None:
            return
        if self.eval_bar is None:
            total = len(eval_dataloader) if hasattr(eval_dataloader, "__len__") else None
            self.eval_bar = tqdm(total=total, desc="evaluating", unit="batch", leave=False,
                                 dynamic_ncols=True, **bar_options())
        self.eval_bar.update(1)

    def on_evaluate(self, args, state, control, metrics=None, **kwargs):
        self._close_eval()
        if self.bar is not None and metrics and isinstance(metrics.get("eval_loss"), float):
            self.postfix["eval loss"] = f"{metrics['eval_loss']:.4f}"
            self.bar.set_postfix(self.postfix, refresh=False)

    def on_predict(self, args, state, control, **kwargs):
        self._close_eval()

    def on_train_end(self, args, state, control, **kwargs):
        self._close_eval()
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def _close_eval(self) -> None:
        if self.eval_bar is not None:
            self.eval_bar.close()
            self.eval_bar = None


def use_progress_bar(trainer: Trainer) -> TrainingProgress:
    """Replace ``trainer``'s printed logs and its own bar with :class:`TrainingProgress`,
    off with ``args.disable_tqdm`` or with progress switched off
    (``dt.utils.cli.set_progress``); returns the callback."""
    for cls in {ProgressCallback, DEFAULT_PROGRESS_CALLBACK}:
        trainer.remove_callback(cls)
    trainer.remove_callback(PrinterCallback)
    callback = TrainingProgress(disable=bool(trainer.args.disable_tqdm) or not progress_enabled())
    trainer.add_callback(callback)
    return callback
