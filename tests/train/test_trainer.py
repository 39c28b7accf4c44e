"""Training: the real script as a subprocess, resume, NaN stop, bad datasets, two processes."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from safetensors.torch import load_file
from transformers import TrainerCallback

from dt.train.checkpoint import load_model
from dt.data.dataset import load_training_molecules, load_trajectories
from dt.train.trainer import (PRIOR_LEARNING_RATE, SCRATCH_DROPOUT, SCRATCH_LEARNING_RATE,
                         DTTrainingArguments, ModelArguments, train)

from tests.conftest import load_script

ROOT = Path(__file__).resolve().parents[2]
TINY = ["--hidden_size", "32", "--n_layer", "1", "--n_head", "2",
        "--per_device_train_batch_size", "16", "--disable_tqdm", "true", "--logging_steps", "1",
        "--calibrate_rollouts", "0", "--init_from", "none"]


def _train(*args, cmd=None, timeout=300):
    env = {**os.environ, "HF_DATASETS_OFFLINE": "1", "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    cmd = cmd or [sys.executable, str(ROOT / "train.py")]
    return subprocess.run([*cmd, *TINY, *args], capture_output=True, text=True, cwd=ROOT,
                          env=env, timeout=timeout)


@pytest.mark.slow
def test_train_script_smoke(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    r = _train("--dataset", str(tiny_dataset), "--output_dir", str(out), "--max_steps", "4",
               "--eval_steps", "2", "--save_steps", "2", "--calibrate_rollouts", "3")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "validation: loss" in r.stdout and "sampling temperature" in r.stdout
    model = load_model(out)
    meta = model.config.metadata
    assert {"grammar", "objectives", "features", "sequence", "return_range", "sampling"} <= set(meta)
    assert meta["sampling"]["calibrated"]
    assert str(meta["sampling"]["temperature"]) in meta["sampling"]["calibration_mad"]
    assert "mean |achieved - target| qed" in r.stdout
    assert (out / "model.safetensors").is_file() and (out / "loss_curve.png").is_file()
    assert (out / "surrogate" / "surrogate.json").is_file()  # the screen's regressor
    assert "surrogate screen: validation R² qed" in r.stdout
    assert not (out / "training_args.bin").exists()  # no pickle in a model to hand out
    recorded = json.loads((out / "training_args.json").read_text())
    assert recorded["max_steps"] == 4
    # from scratch, unset --learning_rate and --dropout take the scratch defaults
    assert recorded["learning_rate"] == SCRATCH_LEARNING_RATE == 6e-4
    assert model.config.dropout == SCRATCH_DROPOUT == 0.1
    log = [json.loads(x) for x in (out / "training_log.jsonl").read_text().splitlines()]
    assert any("eval_loss" in row and "eval_stop_accuracy" in row for row in log)
    hashes = load_training_molecules(out)
    assert hashes is not None and len(hashes) > 0
    assert load_training_molecules(out / "checkpoint-2") is not None  # every checkpoint complete
    assert not (out / "checkpoint-2" / "training_args.bin").exists()  # its arguments as JSON
    assert json.loads((out / "checkpoint-2" / "training_args.json").read_text())["max_steps"] == 4


def test_a_short_prior_record_makes_a_short_record_and_records_can_be_shortened(tmp_path):
    from dt.chem.molecules import canonical_smiles, molecule_hashes, short_hashes
    from dt.data.dataset import save_training_molecules, shorten_training_molecules
    from dt.chem.metrics import novelty

    ours, prior = ["CCO", "CCN"], ["c1ccccc1", "CCO"]
    key = [canonical_smiles(s) for s in ours + prior]
    save_training_molecules(tmp_path / "long", ours, np.unique(molecule_hashes(key[2:])))
    long = load_training_molecules(tmp_path / "long")
    assert long.dtype == np.int64 and len(long) == 3  # ethanol once
    save_training_molecules(tmp_path / "short", ours, np.unique(short_hashes(
        molecule_hashes(key[2:]))))
    short = load_training_molecules(tmp_path / "short")
    assert short.dtype == np.int32 and short.tolist() == sorted(short_hashes(long).tolist())
    generated = ["OCC", "c1ccccc1", "CCCl", "CCBr"]  # two known, two new
    assert novelty(generated, long) == novelty(generated, short) == 0.5
    assert shorten_training_molecules(tmp_path / "long") == 3
    np.testing.assert_array_equal(load_training_molecules(tmp_path / "long"), short)
    with pytest.raises(FileNotFoundError, match="no training_molecules.safetensors"):
        shorten_training_molecules(tmp_path)


def test_same_seed_same_model_whatever_came_before(tiny_dataset, tmp_path):
    # Each run starts from a different global RNG state, as two fresh processes would: the
    # seed alone must decide the weights (they are drawn before Trainer seeds anything).
    from dt.data.dataset import load_trajectories
    from dt.train.trainer import DTTrainingArguments, ModelArguments, train

    weights = []
    for k, noise in enumerate((123, 456)):
        torch.manual_seed(noise)
        args = DTTrainingArguments(output_dir=str(tmp_path / str(k)), max_steps=2,
                                   eval_strategy="no", save_strategy="no", seed=5,
                                   disable_tqdm=True, report_to="none")
        train(load_trajectories(str(tiny_dataset)), ModelArguments(hidden_size=16, n_layer=1,
                                                                   n_head=2, init_from="none"),
              args)
        weights.append(load_file(tmp_path / str(k) / "model.safetensors"))
    assert weights[0].keys() == weights[1].keys()
    for name in weights[0]:
        assert torch.equal(weights[0][name], weights[1][name]), name


@pytest.mark.slow
def test_resume_continues_exactly(tiny_dataset, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    common = ["--dataset", str(tiny_dataset), "--max_steps", "4", "--save_steps", "2",
              "--eval_strategy", "no", "--seed", "3"]
    r = _train(*common, "--output_dir", str(a))
    assert r.returncode == 0, r.stderr[-2000:]
    # "Killed" after step 2: only its checkpoint survives; resume it in another directory.
    b.mkdir()
    shutil.copytree(a / "checkpoint-2", b / "checkpoint-2")
    r = _train(*common, "--output_dir", str(b), "--resume_from_checkpoint", "last")
    assert r.returncode == 0, r.stderr[-2000:]
    wa, wb = load_file(a / "model.safetensors"), load_file(b / "model.safetensors")
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.allclose(wa[k], wb[k], atol=1e-6), k
    state = json.loads((b / "checkpoint-4" / "trainer_state.json").read_text())
    assert state["global_step"] == 4


@pytest.mark.slow
def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(tiny_dataset, tmp_path):
    bad = tmp_path / "bad-ds"
    shutil.copytree(tiny_dataset, bad)
    for shard in (bad / "data").glob("train-*.parquet"):
        t = pq.read_table(shard)
        states = [[[float("nan")] * len(s) for s in row] for row in t.column("states").to_pylist()]
        t = t.set_column(t.schema.get_field_index("states"), "states",
                         pa.array(states, type=t.schema.field("states").type))
        pq.write_table(t, shard)
        # a dataset that says what it holds: the shard's name carries its new digest
        digest = hashlib.blake2b(shard.read_bytes(), digest_size=4).hexdigest()
        renamed = shard.with_name(shard.name.rsplit("-", 1)[0] + f"-{digest}.parquet")
        shard.rename(renamed)
        card = bad / "README.md"
        card.write_text(card.read_text().replace(shard.name, renamed.name))
    out = tmp_path / "run"
    r = _train("--dataset", str(bad), "--output_dir", str(out), "--max_steps", "3")
    assert r.returncode == 2
    assert "loss became nan" in r.stderr and "Traceback" not in r.stderr
    assert not (out / "model.safetensors").exists()


@pytest.mark.parametrize("case, message", [
    ("missing", "dataset not found"),
    ("no_meta", "lacks grammar.json"),
    ("no_rows", "cannot load dataset"),
])
def test_bad_dataset_is_one_line_error(tiny_dataset, tmp_path, capsys, case, message):
    d = tmp_path / "ds"
    if case == "no_meta":
        shutil.copytree(tiny_dataset, d)
        (d / "grammar.json").unlink()
    elif case == "no_rows":
        shutil.copytree(tiny_dataset, d)
        shutil.rmtree(d / "data")
    code = load_script("train.py").main(
        [*TINY, "--dataset", str(d), "--output_dir", str(tmp_path / "o"), "--max_steps", "1"])
    err = capsys.readouterr().err
    assert code == 2, err[-2000:]
    lines = err.strip().splitlines()
    assert lines[-1].startswith("error:") and message in lines[-1], err[-2000:]


@pytest.mark.slow
def test_unknown_flag_is_one_line_error(capsys, tmp_path):
    # in-process; the real script's --help (its parser) is run as a subprocess below
    code = load_script("train.py").main(["--no_such_flag", "1", "--output_dir",
                                         str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error:") and "no_such_flag" in err[0]
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("flags, message", [
    (["--context_steps", "0"], "--context_steps must be at least 1"),
    (["--n_head", "3"], "divisible"),
    (["--return_dropout", "1.5"], "--return_dropout must lie in [0, 1)"),
])
def test_out_of_range_model_flags_are_one_line_errors(capsys, tmp_path, flags, message):
    code = load_script("train.py").main([*flags, "--output_dir", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and err.strip() == f"error: {err.strip().removeprefix('error: ')}"
    assert message in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("flags, message", [
    (["--max_steps", "0"], "--max_steps must be at least 1 (or -1: train for --num_train_epochs)"),
    (["--max_minutes", "-1"], "--max_minutes must be positive, got -1"),
    (["--max_minutes", "nan"], "--max_minutes must be positive, got nan"),
    (["--eval_episodes", "0"], "cannot sample 0 episodes: need at least 1 (--eval_episodes"),
])
def test_out_of_range_training_numbers_are_one_line_errors(tiny_dataset, capsys, tmp_path,
                                                          flags, message):
    out = tmp_path / "o"
    code = load_script("train.py").main([*TINY, "--dataset", str(tiny_dataset),
                                         "--output_dir", str(out), *flags])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0] == f"error: {lines[0][7:]}", lines
    assert message in lines[0], lines
    assert not (out / "model.safetensors").exists()  # refused before any training


def test_time_budget_and_max_steps_are_checked_where_they_are_used(tiny_dataset, tmp_path):
    from dt.train.trainer import TimeBudgetCallback, TrainingError

    for minutes in (0, -1, float("nan")):
        with pytest.raises(TrainingError, match="--max_minutes must be positive"):
            TimeBudgetCallback(60 * minutes)
    assert TimeBudgetCallback(0.5).seconds == 0.5
    args = DTTrainingArguments(output_dir=str(tmp_path / "o"), max_steps=0, report_to="none")
    with pytest.raises(TrainingError, match="--max_steps must be at least 1"):
        train(load_trajectories(str(tiny_dataset)), ModelArguments(), args)


def test_resuming_from_a_damaged_checkpoint_names_the_file_and_an_earlier_one(
        tiny_model, tiny_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(tiny_model, run)
    optimizer = run / "checkpoint-6" / "optimizer.pt"
    optimizer.write_bytes(optimizer.read_bytes()[:100])  # truncated, as by a full disk
    code = load_script("train.py").main([*TINY, "--dataset", str(tiny_dataset),
                                         "--output_dir", str(run),
                                         "--resume_from_checkpoint", "last"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1, lines
    assert f"cannot resume from {run / 'checkpoint-6'}: its optimizer.pt is damaged" in lines[0]
    assert f"--resume_from_checkpoint {run / 'checkpoint-3'} resumes from an earlier one" in lines[0]


@pytest.mark.slow
def test_help_works():
    r = subprocess.run([sys.executable, str(ROOT / "train.py"), "--help"], capture_output=True,
                       text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0 and "--init_from" in r.stdout and "10%" in r.stdout


@pytest.mark.slow
def test_two_processes_with_torchrun(tiny_dataset, tmp_path):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_port", "29731", str(ROOT / "train.py")]
    r = _train("--dataset", str(tiny_dataset), "--output_dir", str(out), "--max_steps", "3",
               "--eval_strategy", "no", "--save_strategy", "no", "--ddp_backend", "gloo",
               cmd=cmd, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.count("trained ") == 1  # only rank 0 reports
    model = load_model(out)
    assert model.config.metadata["grammar"]["tokens"][0] == "[STOP]"


def test_a_default_dataset_built_before_auto_rewards_gets_a_note():
    """data/default-traj built with dense QED (the default before --rewards auto) is still
    trained on, with a note saying how to rebuild it; a current build gets none."""
    from dt.mdp.objectives import ObjectiveSet

    stale_default_note = load_script("train.py").stale_default_note
    dense = ObjectiveSet.parse("qed").to_json()
    note = stale_default_note(dense)
    assert note.startswith("note: data/default-traj has dense rewards")
    assert "terminal ones (--rewards auto)" in note and "--overwrite" in note
    assert stale_default_note(ObjectiveSet.parse("qed").with_rewards("auto").to_json()) is None
    assert stale_default_note(ObjectiveSet.parse("logp").to_json()) is None  # another objective


class _Rates(TrainerCallback):
    """Records each parameter's peak learning rate (its group's initial_lr) at the start."""

    def on_train_begin(self, args, state, control, model=None, optimizer=None, **kwargs):
        peak = {id(p): g.get("initial_lr", g["lr"]) for g in optimizer.param_groups
                for p in g["params"]}
        self.rates = {n: peak[id(p)] for n, p in model.named_parameters() if id(p) in peak}


def test_unset_rates_keep_the_prior_and_teach_a_new_return_input_faster(
        tiny_conditional_prior, tiny_dataset, tmp_path_factory):
    """Fine-tuned with --learning_rate and --return_lr_scale unset: the trunk at
    PRIOR_LEARNING_RATE; the return input too when the prior conditions on every objective
    (terminal QED), at SCRATCH_LEARNING_RATE when one is new (dense QED); an explicit rate
    is taken as given."""
    from tests.conftest import _build

    terminal = _build(tmp_path_factory, "qed-term-rates", max_molecules=20, objective="qed",
                      rewards="terminal")
    out = tmp_path_factory.mktemp("runs")
    cases = [(terminal, None, PRIOR_LEARNING_RATE, PRIOR_LEARNING_RATE),
             (tiny_dataset, None, PRIOR_LEARNING_RATE, SCRATCH_LEARNING_RATE),
             (tiny_dataset, 1e-3, 1e-3, 1e-3)]
    for i, (dataset, lr, trunk, ret) in enumerate(cases):
        rates = _Rates()
        args = DTTrainingArguments(output_dir=str(out / str(i)), max_steps=1,
                                   eval_strategy="no", save_strategy="no", learning_rate=lr,
                                   per_device_train_batch_size=8, disable_tqdm=True,
                                   report_to="none")
        result = train(load_trajectories(str(dataset)),
                       ModelArguments(init_from=str(tiny_conditional_prior)), args,
                       callbacks=[rates])
        trunk_rates = [r for n, r in rates.rates.items() if n.startswith("blocks.")]
        assert trunk_rates and trunk_rates == pytest.approx([trunk] * len(trunk_rates))
        assert rates.rates["embed_return.weight"] == pytest.approx(ret)
        assert f"peak learning rate {trunk:g}" in result.init
        assert ("return input" in result.init) == (ret != trunk)
