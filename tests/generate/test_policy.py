"""dt.generate.policy: targets read against a model's objectives (parse_target, target_names,
extrapolation_warning), a checkpoint loaded as a Policy, and every way Policy.load refuses a
checkpoint, each in one line. Checkpoints are the session's tiny model, copied and edited."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from dt.generate.policy import (
    Policy,
    SamplingError,
    extrapolation_warning,
    parse_target,
    target_names,
)
from dt.mdp.grammar import STOP

NAMES = ["qed", "logp"]


def _error(call, *args) -> str:
    with pytest.raises(SamplingError) as err:
        call(*args)
    message = str(err.value)
    assert "\n" not in message, message
    return message


# -- targets ------------------------------------------------------------------------------------


def test_a_target_is_read_in_the_models_objective_order():
    t = parse_target(" logp = 2.5 , qed=0.9 ", NAMES)
    assert t.shape == (2,) and t.dtype == np.float64 and t.tolist() == [0.9, 2.5]
    assert parse_target("0.9, 2.5", NAMES).tolist() == [0.9, 2.5]  # bare values: in order
    assert parse_target("-1e-1", ["logp"]).tolist() == [-0.1]
    assert parse_target("qed=0.7", ["qed"]).tolist() == [0.7]


@pytest.mark.parametrize("text, message", [
    ("0.9", "--target has 1 value(s); this model has 2 objectives: give name=value for each of "
            "qed, logp"),
    ("qed=0.9", "--target lacks a value for logp"),
    ("qed=0.9,sa=3", "--target names unknown objective(s) sa; this model knows qed, logp"),
    ("qed=0.9,qed=0.8,logp=1", "--target gives qed more than once"),
    ("qed=high,logp=1", "cannot read --target 'qed=high,logp=1': values must be numbers"),
    ("qed=0.9,2.5", "cannot read --target 'qed=0.9,2.5': use 0.9 or qed=0.9,..."),
    ("0.9,x", "cannot read --target '0.9,x': use 0.9 or qed=0.9,..."),
    ("qed=nan,logp=1", "--target 'qed=nan,logp=1': values must be finite numbers"),
    ("inf,1", "--target 'inf,1': values must be finite numbers"),
])
def test_a_bad_target_is_one_line(text, message):
    assert _error(parse_target, text, NAMES) == message


def test_the_one_objective_hint_has_no_ellipsis():
    assert _error(parse_target, "high", ["qed"]) == "cannot read --target 'high': use 0.9 or qed=0.9"


def test_target_names_are_the_named_objectives_in_the_targets_order():
    assert target_names("logp=2.5, qed = 0.9") == ["logp", "qed"]
    assert target_names("qed=0.9") == ["qed"]
    assert _error(target_names, "0.9") == (
        "--target '0.9': a conditional prior needs name=value for each objective to condition "
        "on (e.g. qed=0.9 or qed=0.9,logp=2.5)")


def test_extrapolation_warning_names_each_target_outside_the_training_range():
    ranges = {"qed": {"min": 0.1, "max": 0.9}, "logp": {"min": -1.0, "max": 4.0}}
    policy = SimpleNamespace(names=NAMES, return_range=lambda: ranges)
    assert extrapolation_warning(policy, np.array([0.9, -1.0])) is None  # the ends are inside
    assert extrapolation_warning(policy, np.array([0.95, 5.0])) == (
        "qed=0.95 is outside the training range [0.1, 0.9]; logp=5 is outside the training "
        "range [-1, 4]: this asks the model to extrapolate")
    no_range = SimpleNamespace(names=NAMES, return_range=lambda: {})
    assert extrapolation_warning(no_range, np.array([9.0, 9.0])) is None  # nothing to say


# -- a loaded checkpoint ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def policy(tiny_model) -> Policy:
    return Policy.load(tiny_model)


def test_a_loaded_policy_describes_its_model(policy, tiny_model):
    assert policy.path == str(tiny_model) and policy.names == ["qed"]
    assert policy.conditional and not policy.is_conditional_prior
    assert policy.measured_names == [] and policy.proxy is None
    assert policy.model.config.num_actions == policy.grammar.num_actions
    assert policy.default_max_steps == int(policy.metadata.get("sampling", {}).get(
        "max_steps", policy.grammar.max_length + 1))
    assert policy.default_temperature == float(policy.metadata.get("sampling", {}).get(
        "temperature", 1.0))
    q = policy.return_range()["qed"]
    assert 0.0 <= q["min"] <= q["max"] <= 1.0
    training = policy.training
    assert training is not None and len(training) > 0 and (np.diff(training) > 0).all()


def test_start_actions_encode_a_fragment_without_stop(policy):
    actions = policy.start_actions("c1ccccc1")
    assert actions and STOP not in actions
    assert policy.grammar.decode([*actions, STOP]) == "c1ccccc1"
    assert _error(policy.start_actions, "C1CC(") == "invalid --start 'C1CC(': unparseable SMILES"


def test_corpus_alerts_are_recorded_once_for_an_older_model(tiny_model):
    policy = Policy.load(tiny_model)
    policy.metadata.pop("corpus_alerts", None)  # as a model saved before they were recorded
    before = policy.limits
    assert policy.ensure_corpus_alerts(["CCO", "c1ccccc1O"], seed=0)
    assert "corpus_alerts" in policy.metadata and policy.limits is not before  # recomputed
    assert not policy.ensure_corpus_alerts(["CCO"])  # already there: left alone


# -- Policy.load refuses ------------------------------------------------------------------------


def _edited(tiny_model: Path, tmp_path: Path, edit) -> Path:
    """A copy of the tiny model whose config.json ``edit(config)`` changed in place."""
    path = tmp_path / "model"
    shutil.copytree(tiny_model, path)
    config = json.loads((path / "config.json").read_text())
    edit(config)
    (path / "config.json").write_text(json.dumps(config))
    return path


def test_a_missing_or_foreign_directory_is_one_line(tmp_path):
    assert _error(Policy.load, tmp_path / "nope") == f"model directory not found: {tmp_path / 'nope'}"
    assert _error(Policy.load, tmp_path) == f"not a molDT checkpoint: {tmp_path} has no config.json"


def test_metadata_generation_needs_is_named(tiny_model, tmp_path):
    def drop(config):
        del config["metadata"]["grammar"], config["metadata"]["features"]

    path = _edited(tiny_model, tmp_path, drop)
    assert _error(Policy.load, path) == f"model {path} lacks metadata: grammar, features"


def test_metadata_that_does_not_parse_is_incompatible(tiny_model, tmp_path):
    def unknown_objective(config):
        config["metadata"]["objectives"] = {"objectives": [{"name": "potency"}]}

    path = _edited(tiny_model, tmp_path, unknown_objective)
    message = _error(Policy.load, path)
    assert message.startswith(f"model {path} has incompatible metadata: ")
    assert "unknown score 'potency'" in message


def test_a_grammar_of_another_size_than_the_model_is_refused(tiny_model, tmp_path):
    def one_more_token(config):
        grammar = config["metadata"]["grammar"]
        grammar["tokens"].append("[Xe]")
        grammar["roles"]["atom"].append("[Xe]")

    path = _edited(tiny_model, tmp_path, one_more_token)
    n = Policy.load(tiny_model).grammar.num_actions
    assert _error(Policy.load, path) == (
        f"model {path}: {n} actions but the grammar has {n + 1}")


def test_a_model_trained_with_a_proxy_needs_its_proxy_directory(tiny_model, tmp_path):
    def with_proxy(config):
        config["metadata"]["proxy"] = {"objectives": ["pIC50"]}

    path = _edited(tiny_model, tmp_path, with_proxy)
    assert _error(Policy.load, path) == (
        f"model {path} was trained with a learned proxy, but its proxy/ directory is missing")


def test_a_surrogate_of_other_objectives_is_refused(tiny_model, tmp_path):
    if not (tiny_model / "surrogate").is_dir():
        pytest.skip("the tiny model has no surrogate/")

    def other_objective(config):
        config["metadata"]["objectives"] = {"objectives": [{"name": "logp"}]}

    path = _edited(tiny_model, tmp_path, other_objective)
    assert _error(Policy.load, path) == (
        f"model {path}: its surrogate predicts qed, the model's objectives are logp")


# -- side files and an interrupted calibration --------------------------------------------------


def _copy(tiny_model: Path, tmp_path: Path) -> Path:
    path = tmp_path / "copy"
    shutil.copytree(tiny_model, path)
    return path


def test_a_missing_or_damaged_training_record_is_refused_in_one_line(tiny_model, tmp_path):
    from safetensors.numpy import save_file

    path = _copy(tiny_model, tmp_path)
    record = path / "training_molecules.safetensors"
    good = record.read_bytes()
    record.unlink()  # generating on would leave the novelty column blank, unexplained
    message = _error(Policy.load, path)
    assert f"model {path} lacks training_molecules.safetensors" in message
    assert "novelty" in message and "checkpoint-N" in message
    record.write_bytes(good[:len(good) // 2])  # a truncated copy: SafetensorError before
    message = _error(Policy.load, path)
    assert message.startswith(f"{record} is damaged (") and "novelty" in message
    save_file({"other": np.zeros((2, 2), dtype=np.float32)}, str(record))
    assert "no vector of int64 or int32 hashes" in _error(Policy.load, path)
    record.write_bytes(good)
    assert len(Policy.load(path).training) > 0


def test_an_interrupted_calibration_is_refused_with_the_command_that_finishes_it(tiny_model,
                                                                                 tmp_path):
    from dt.generate.policy import CALIBRATION_STARTED

    def started(config):
        config["metadata"]["sampling"]["calibration"] = CALIBRATION_STARTED

    path = _edited(tiny_model, tmp_path, started)
    message = _error(Policy.load, path)
    assert message.startswith(f"model {path} is unfinished: it was stopped while calibrating")
    assert "--resume_from_checkpoint last" in message and str(path / "checkpoint-6") in message
    assert "--calibrate_rollouts 0" in message
    assert Policy.load(path, unfinished_ok=True).path == str(path)  # calibration's own load
    for ckpt in path.glob("checkpoint-*"):  # nothing to resume from: say what does finish it
        shutil.rmtree(ckpt)
    assert "run the same command that trained it again" in _error(Policy.load, path)


def test_a_model_trained_without_calibration_loads(tiny_model):
    # train() alone (train.py --calibrate_rollouts 0) never starts a calibration: deliberate
    sampling = Policy.load(tiny_model).metadata["sampling"]
    assert "calibration" not in sampling and not sampling["calibrated"]
