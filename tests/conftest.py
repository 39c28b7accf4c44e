"""Shared fixtures: a tiny dataset built once per test session from the embedded corpus."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")  # tests never reach a hub
os.environ.setdefault("HF_HUB_OFFLINE", "1")


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """60 molecules, objective qed, 2 orderings each, 20% validation."""
    from dt.trajectories import BuildConfig, build_dataset

    out = tmp_path_factory.mktemp("ds") / "qed"
    build_dataset(BuildConfig(max_molecules=60, augment=2, val_fraction=0.2, out=str(out),
                              progress=False))
    return out


@pytest.fixture(scope="session")
def tiny_dataset_multi(tmp_path_factory) -> Path:
    """40 molecules, objectives logp and tpsa (vector rewards)."""
    from dt.trajectories import BuildConfig, build_dataset

    out = tmp_path_factory.mktemp("ds") / "multi"
    build_dataset(BuildConfig(max_molecules=40, objective="logp,tpsa", val_fraction=0.2,
                              out=str(out), progress=False))
    return out
