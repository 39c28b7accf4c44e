"""dt.train.progress: training's one tqdm bar. Step/total from the Trainer's state (a resumed
run starts at its step), the last losses as its postfix, a transient evaluation bar, and on
or off by the Trainer's disable_tqdm, MOLDT_NO_PROGRESS and dt.utils.cli.set_progress."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

pytest.importorskip("transformers")

from transformers import PrinterCallback, ProgressCallback  # noqa: E402

from dt.train.progress import TrainingProgress, use_progress_bar  # noqa: E402
from dt.utils.cli import NO_PROGRESS_ENV, set_progress  # noqa: E402


@pytest.fixture
def progress_on(monkeypatch):
    """Progress bars on for the test, and MOLDT_NO_PROGRESS as it was afterwards."""
    monkeypatch.delenv(NO_PROGRESS_ENV, raising=False)


def _state(step: int = 0, total: int = 10, main: bool = True) -> SimpleNamespace:
    return SimpleNamespace(global_step=step, max_steps=total, is_world_process_zero=main)


def test_the_bar_counts_steps_from_a_resumed_step_to_the_total(progress_on, capsys):
    cb = TrainingProgress()
    state = _state(step=4, total=10)
    cb.on_train_begin(None, state, None)
    assert (cb.bar.n, cb.bar.total) == (4, 10)
    state.global_step = 7
    cb.on_step_end(None, state, None)
    assert cb.bar.n == 7
    cb.on_log(None, state, None, logs={"loss": 1.23456, "epoch": 0.5, "grad_norm": "x"})
    cb.on_evaluate(None, state, None, metrics={"eval_loss": 0.5})
    assert cb.postfix == {"loss": "1.2346", "eval loss": "0.5000"}
    state.global_step = 10
    cb.on_step_end(None, state, None)
    cb.on_train_end(None, state, None)
    assert cb.bar is None
    err = capsys.readouterr().err
    assert "training" in err and "10/10" in err and "loss=1.2346" in err


def test_evaluation_batches_get_a_bar_that_closes_with_the_evaluation(progress_on):
    cb = TrainingProgress()
    cb.on_prediction_step(None, _state(), None, eval_dataloader=[1, 2, 3])
    assert cb.eval_bar is None  # no training bar: nothing drawn
    cb.on_train_begin(None, _state(), None)
    for _ in range(2):
        cb.on_prediction_step(None, _state(), None, eval_dataloader=[1, 2, 3])
    assert (cb.eval_bar.n, cb.eval_bar.total) == (2, 3)
    cb.on_evaluate(None, _state(), None, metrics={})
    assert cb.eval_bar is None
    cb.on_prediction_step(None, _state(), None, eval_dataloader=iter([]))  # no length
    assert cb.eval_bar.total is None
    cb.on_train_end(None, _state(), None)
    assert cb.eval_bar is None and cb.bar is None


def test_only_the_main_process_draws_and_disable_draws_nothing(progress_on, capsys):
    for cb, state in ((TrainingProgress(), _state(main=False)),
                      (TrainingProgress(disable=True), _state())):
        cb.on_train_begin(None, state, None)
        cb.on_step_end(None, state, None)
        cb.on_log(None, state, None, logs={"loss": 1.0})
        cb.on_train_end(None, state, None)
        assert cb.bar is None and cb.postfix == {}
    assert capsys.readouterr().err == ""


def test_progress_off_writes_the_bar_nowhere(monkeypatch, capsys):
    monkeypatch.setenv(NO_PROGRESS_ENV, "1")
    cb = TrainingProgress()
    cb.on_train_begin(None, _state(), None)
    cb.on_step_end(None, _state(step=3), None)
    cb.on_train_end(None, _state(step=3), None)
    assert capsys.readouterr().err == ""


def _trainer(tmp_path, disable_tqdm: bool):
    import torch
    from transformers import Trainer, TrainingArguments

    args = TrainingArguments(output_dir=str(tmp_path), report_to="none",
                             disable_tqdm=disable_tqdm)
    return Trainer(model=torch.nn.Linear(2, 2), args=args)


def _callbacks(trainer) -> list:
    return trainer.callback_handler.callbacks


def test_use_progress_bar_replaces_the_trainers_bar_and_printed_logs(tmp_path, monkeypatch):
    monkeypatch.delenv(NO_PROGRESS_ENV, raising=False)
    for disable_tqdm in (False, True):
        trainer = _trainer(tmp_path, disable_tqdm)
        cb = use_progress_bar(trainer)
        kinds = [type(c) for c in _callbacks(trainer)]
        assert ProgressCallback not in kinds and PrinterCallback not in kinds
        assert kinds.count(TrainingProgress) == 1 and cb in _callbacks(trainer)
        assert cb.disable is disable_tqdm
    set_progress(False)  # a script's --no_progress (the environment is restored afterwards)
    assert use_progress_bar(_trainer(tmp_path, False)).disable is True
    set_progress(True)
    assert use_progress_bar(_trainer(tmp_path, False)).disable is False
    monkeypatch.setenv(NO_PROGRESS_ENV, "0")  # "0": on
    assert use_progress_bar(_trainer(tmp_path, False)).disable is False
