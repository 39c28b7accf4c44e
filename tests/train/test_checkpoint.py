"""Tests for dt/train/checkpoint.py: a checkpoint loads completely or not at all, one-line errors."""

import json

import pytest
import torch

from dt.train.checkpoint import load_model
from tests.test_model import A, D, H, make_batch, make_model  # the tiny odd sizes of the model tests


def test_save_and_load_round_trip(tmp_path):
    metadata = {"grammar": {"vocab": ["[C]", "[O]", "STOP"]}, "return_scale": 0.5}
    model = make_model(metadata=metadata)
    model.save_pretrained(tmp_path)
    assert (tmp_path / "config.json").is_file()
    assert (tmp_path / "model.safetensors").is_file()

    loaded = load_model(str(tmp_path))
    assert not loaded.training
    assert loaded.config.metadata == metadata
    assert loaded.config.token_layout == "single"
    batch = make_batch()
    torch.testing.assert_close(loaded(**batch).logits, model(**batch).logits, atol=0, rtol=0)


def test_load_model_errors(tmp_path):
    with pytest.raises(ValueError, match="not found") as missing:
        load_model(str(tmp_path / "nope"))
    with pytest.raises(ValueError, match="config.json") as empty:
        load_model(str(tmp_path))

    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"model_type": "gpt2"}))
    with pytest.raises(ValueError, match="model_type 'gpt2'") as wrong:
        load_model(str(other))

    no_weights = tmp_path / "no_weights"
    make_model().config.save_pretrained(no_weights)
    with pytest.raises(ValueError, match="model.safetensors") as weightless:
        load_model(str(no_weights))

    for err in (missing, empty, wrong, weightless):
        assert "\n" not in str(err.value)


def _saved(tmp_path, name="m"):
    model = make_model()
    d = tmp_path / name
    model.save_pretrained(d)
    return model, d


def test_a_broken_weights_file_is_a_one_line_error(tmp_path):
    import pickle

    from safetensors.torch import load_file, save_file

    _, d = _saved(tmp_path)
    weights = d / "model.safetensors"
    good = weights.read_bytes()
    state = load_file(weights)
    cases = {
        "truncated": lambda: weights.write_bytes(good[:len(good) // 2]),
        "pickle": lambda: weights.write_bytes(pickle.dumps({"a": 1})),
        "wrong shape": lambda: save_file({**state, "embed_state.weight":
                                          torch.zeros(H, D + 1)}, str(weights)),
        "missing": lambda: save_file({k: v for k, v in state.items()
                                      if k != "blocks.1.fc.weight"}, str(weights)),
        "unexpected": lambda: save_file({**state, "extra": torch.zeros(2)}, str(weights)),
        "nan": lambda: save_file({**state, "action_head.bias": torch.full((A,), float("nan"))},
                                 str(weights)),
    }
    messages = {"truncated": "not a readable safetensors", "pickle": "not a readable safetensors",
                "wrong shape": "embed_state.weight has shape", "missing": "missing blocks.1.fc",
                "unexpected": "unexpected extra", "nan": "NaN or infinite"}
    for case, damage in cases.items():
        damage()
        with pytest.raises(ValueError, match=messages[case]) as err:
            load_model(str(d))
        assert "\n" not in str(err.value), case
        weights.write_bytes(good)
    load_model(str(d))  # the intact file still loads


def test_an_invalid_config_is_a_one_line_error(tmp_path):
    _, d = _saved(tmp_path)
    cfg = json.loads((d / "config.json").read_text())
    (d / "config.json").write_text(json.dumps({**cfg, "n_head": 5}))
    with pytest.raises(ValueError, match="invalid config.json.*divisible"):
        load_model(str(d))
    (d / "config.json").write_text(json.dumps({**cfg, "model_version": 1}))
    with pytest.raises(ValueError, match="model version 1"):
        load_model(str(d))
    # the retired three-tokens-a-step layout names the command that retrains the model
    (d / "config.json").write_text(json.dumps({**cfg, "token_layout": "triple"}))
    with pytest.raises(ValueError, match="token layout 'triple' is an older molDT's") as err:
        load_model(str(d))
    assert "python train.py" in str(err.value) and "\n" not in str(err.value)


@pytest.fixture
def run_copy(tiny_model, tmp_path):
    """A copy of a tiny training run (checkpoint-3 and checkpoint-6 beside the model)."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_model, run)
    assert (run / "checkpoint-3").is_dir() and (run / "checkpoint-6").is_dir()
    return run


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])


@pytest.mark.parametrize("damage, message", [
    (lambda c: _truncate(c / "optimizer.pt"), r"its optimizer\.pt is damaged"),
    (lambda c: _truncate(c / "scheduler.pt"), r"its scheduler\.pt is damaged"),
    (lambda c: _truncate(c / "rng_state.pth"), r"its rng_state\.pth is damaged"),
    (lambda c: _truncate(c / "model.safetensors"), r"model\.safetensors is not a readable"),
    (lambda c: (c / "trainer_state.json").unlink(), r"it has no trainer_state\.json"),
    (lambda c: (c / "trainer_state.json").write_text("{"), r"trainer_state\.json is damaged"),
])
def test_a_damaged_checkpoint_names_its_file_and_an_earlier_one_that_resumes(run_copy, damage,
                                                                            message):
    from dt.train.checkpoint import check_resumable, resume_problem

    ckpt = run_copy / "checkpoint-6"
    assert resume_problem(ckpt) is None
    damage(ckpt)
    with pytest.raises(ValueError, match=message) as err:
        check_resumable(ckpt)
    text = str(err.value)
    assert "\n" not in text and str(ckpt) in text
    assert f"--resume_from_checkpoint {run_copy / 'checkpoint-3'} resumes" in text
    damage(run_copy / "checkpoint-3")  # no good one left: say so
    with pytest.raises(ValueError, match="no earlier checkpoint beside it can be resumed"):
        check_resumable(ckpt)


def test_a_pickle_in_place_of_the_optimizer_is_refused_not_run(run_copy, tmp_path):
    from dt.train.checkpoint import resume_problem

    marker = tmp_path / "ran"

    class Payload:  # unpickling this would create the marker file
        def __reduce__(self):
            return (open, (str(marker), "w"))

    torch.save({"state": Payload()}, run_copy / "checkpoint-6" / "optimizer.pt")
    assert "its optimizer.pt is damaged" in resume_problem(run_copy / "checkpoint-6")
    assert not marker.exists()
