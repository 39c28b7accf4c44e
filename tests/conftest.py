"""Shared fixtures: a tiny dataset built once per test session from the embedded corpus."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")  # tests never reach a hub
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _build(tmp_path_factory, name: str, **cfg) -> Path:
    from dt.data.builder import BuildConfig, build_dataset

    out = tmp_path_factory.mktemp("ds") / name
    build_dataset(BuildConfig(out=str(out), progress=False, **cfg))
    return out


def _train_tiny(dataset: Path, out: Path, **model_kw) -> Path:
    from dt.data.dataset import load_trajectories
    from dt.train.trainer import DTTrainingArguments, ModelArguments, train

    args = DTTrainingArguments(output_dir=str(out), max_steps=6, eval_steps=3, save_steps=3,
                               logging_steps=1, per_device_train_batch_size=16, seed=0,
                               disable_tqdm=True, report_to="none")
    train(load_trajectories(str(dataset)),
          ModelArguments(hidden_size=32, n_layer=2, n_head=2, **model_kw), args)
    return out


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """60 molecules, objective qed with dense rewards, 20% validation."""
    return _build(tmp_path_factory, "qed", max_molecules=60, val_fraction=0.2,
                  rewards="dense")


@pytest.fixture(scope="session")
def tiny_dataset_multi(tmp_path_factory) -> Path:
    """40 molecules, objectives logp and tpsa (vector rewards)."""
    return _build(tmp_path_factory, "multi", max_molecules=40, objective="logp,tpsa",
                  val_fraction=0.2)


@pytest.fixture(scope="session")
def tiny_prior_dataset(tmp_path_factory) -> Path:
    """60 molecules, no objective (a return-free dataset, as a prior's), 20% validation."""
    return _build(tmp_path_factory, "prior", max_molecules=60, objective="none",
                  val_fraction=0.2)


@pytest.fixture(scope="session")
def tiny_model(tiny_dataset, tmp_path_factory) -> Path:
    """A small model trained for a few steps on ``tiny_dataset`` (chemistry-agnostic checks),
    from scratch and without return dropout (so without guidance): the tests of the shipped
    prior are in test_prior.py, those of guidance in test_model.py and test_sampling.py."""
    return _train_tiny(tiny_dataset, tmp_path_factory.mktemp("runs") / "tiny", init_from="none",
                       return_dropout=0.0)


@pytest.fixture(scope="session")
def tiny_guided_model(tiny_dataset, tmp_path_factory) -> Path:
    """Like ``tiny_model`` but trained with return dropout 0.3: it has a null return, so
    classifier-free guidance."""
    return _train_tiny(tiny_dataset, tmp_path_factory.mktemp("runs") / "guided",
                       init_from="none", return_dropout=0.3)


@pytest.fixture(scope="session")
def tiny_conditional_dataset(tmp_path_factory) -> Path:
    """60 molecules, objectives qed and logp with terminal rewards (a conditional prior's)."""
    return _build(tmp_path_factory, "cond", max_molecules=60, objective="qed,logp",
                  rewards="terminal", val_fraction=0.2)


@pytest.fixture(scope="session")
def tiny_conditional_prior(tiny_conditional_dataset, tmp_path_factory) -> Path:
    """A small conditional prior: qed and logp, each masked with probability 0.5."""
    return _train_tiny(tiny_conditional_dataset, tmp_path_factory.mktemp("runs") / "cprior",
                       init_from="none", return_dropout=0.0, objective_dropout=0.5)


@pytest.fixture(scope="session")
def tiny_prior(tiny_prior_dataset, tmp_path_factory) -> Path:
    """A small return-free model (a prior) trained for a few steps."""
    return _train_tiny(tiny_prior_dataset, tmp_path_factory.mktemp("runs") / "prior")


def load_script(name: str):
    """Import a top-level script (train.py, generate.py) as a module, to call its main()
    in-process: the bad-input checks need its exit code and stderr, not a new interpreter."""
    mod_name = f"_moldt_script_{name.removesuffix('.py')}"
    if mod_name in sys.modules:
        return sys.modules[mod_name]
    spec = importlib.util.spec_from_file_location(mod_name, ROOT / name)
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = module  # dataclasses look their module up while being built
    spec.loader.exec_module(module)
    return module


def run_script(path: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    """Run a script of the checkout (``path`` from its root, e.g. "bench/sampling.py") in a
    fresh interpreter from the root, as a user would; stdout and stderr captured as text."""
    return subprocess.run([sys.executable, str(ROOT / path), *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=timeout)


def assert_loads_none_of(statement: str, heavy: tuple[str, ...]) -> None:
    """Run ``statement`` (imports) in a fresh interpreter at the checkout and fail, naming
    them, if it loaded any of the modules ``heavy`` (the settings modules that ``--help``
    reads must not wait for torch or RDKit)."""
    import subprocess
    import sys

    code = (f"import sys; {statement}; "
            f"bad = sorted(m for m in {heavy!r} if m in sys.modules); assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
