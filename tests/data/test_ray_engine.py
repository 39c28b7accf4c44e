"""The Ray engine of the dataset builder: the same rows as the local engine, failures counted
in order, a bad --address as one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from dt.data.ray_engine import ray_connection, ray_mapper  # noqa: E402
from dt.data.builder import BuildConfig, build_dataset  # noqa: E402
from dt.utils.workers import WorkerDied  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray of 2 CPUs for the module: the builder joins it instead of starting its own."""
    # Ray's workers import this module to run the functions below: send them by value
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with ray_connection(None, 2):
        yield


def _rows(path: Path) -> dict:
    import datasets

    ds = datasets.load_dataset(str(path))  # every shard of a split, in order
    return {split: ds[split].to_dict() for split in ds}


@pytest.mark.slow
def test_ray_and_local_engines_give_the_same_rows(tmp_path, local_ray):
    outs = {}
    for engine in ("local", "ray"):
        out = tmp_path / engine
        build_dataset(BuildConfig(max_molecules=70, workers=2, chunk_size=4,
                                  shard_rows=37, val_fraction=0.2, objective="logp",
                                  out=str(out), engine=engine, progress=False))
        outs[engine] = out
    assert _rows(outs["local"]) == _rows(outs["ray"])
    builds = [json.loads((outs[e] / "build.json").read_text()) for e in outs]
    for b in builds:  # the output paths differ; nothing else may (the engine is not recorded)
        del b["config"]["out"], b["summary"]["out"]
    assert builds[0] == builds[1]
    assert (outs["local"] / "grammar.json").read_text() == (outs["ray"] / "grammar.json").read_text()


@pytest.mark.slow
def test_a_bad_line_in_a_ray_build_is_counted_not_fatal(tmp_path, local_ray):
    corpus = tmp_path / "c.smi"
    corpus.write_text("CCO\nnot_a_smiles\nc1ccccc1O\n\nCCN.Cl\nCC(=O)O\n")
    summary = build_dataset(BuildConfig(input=str(corpus), out=str(tmp_path / "o"),
                                        val_fraction=0.0, engine="ray", progress=False))
    assert summary.molecules_read == 5 and summary.molecules_accepted == 3  # no blank line
    assert summary.rejected == {"unparseable SMILES": 1, "several fragments": 1}


def _fails_on_x_and_e(chunk: list[str]) -> list[str]:
    if "X" in chunk:
        os._exit(1)  # a worker dying as RDKit would in a segfault
    if "E" in chunk:
        raise ValueError("no E")
    return [c.lower() for c in chunk]


def _init(value: int) -> None:
    # process-wide state: functions sent by value do not share their module's globals
    key = "MOLDT_TEST_INIT_RUNS"
    os.environ[key] = str(int(os.environ.get(key, "0")) + value)


def _initialized(chunk: list[str]) -> list[int]:
    return [int(os.environ["MOLDT_TEST_INIT_RUNS"])] * len(chunk)  # 1: it ran once here


@pytest.mark.slow
def test_a_dead_worker_or_an_error_costs_only_its_item_in_order(local_ray):
    chunks = [["A", "B"], ["C", "X", "D"], ["E", "F"], ["G"]]
    with ray_mapper(None, 2, progress=False) as mapper:
        out = list(mapper(_fails_on_x_and_e, chunks, 2, on_death=lambda item: f"died:{item}"))
        assert out == [["a", "b"], ["c", "died:X", "d"], ["died:E", "f"], ["g"]]
        with pytest.raises(WorkerDied, match="on X"):
            list(mapper(_fails_on_x_and_e, chunks, 2))
        ran = list(mapper(_initialized, [["a"]] * 9, 2, _init, (1,)))
        assert ran == [[1]] * 9


def test_a_bad_address_is_a_one_line_error(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "data" / "build_dataset.py"), "--engine", "ray",
                        "--address", "10.255.255.1:6379", "--out", str(tmp_path / "o"),
                        "--max_molecules", "5", "--progress", "false"],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "10.255.255.1:6379" in lines[0]
    assert "Traceback" not in r.stderr and not (tmp_path / "o").exists()
