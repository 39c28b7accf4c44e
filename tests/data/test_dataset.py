"""dt.data.dataset: the on-disk format. Episodes written with ShardWriter read back exactly
(K = 0, 1 and 2 objectives), shards roll and carry their content digest, and a damaged or
foreign directory is refused with one line. Built in-process from hand-made episodes."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from dt.data.corpus import BuildError
from dt.data.dataset import (
    DATASET_FORMAT,
    META_FILES,
    Episode,
    Episodes,
    ShardWriter,
    is_dataset_dir,
    load_meta,
    load_training_molecules,
    load_trajectories,
    resolve_dataset,
    shard_schema,
    verify_shards,
)

D = 5  # state features, odd so that a reshape bug cannot hide


def _episodes(n: int, k: int, seed: int = 0) -> list[Episode]:
    """``n`` episodes of 3, 4, 5, ... steps with K = ``k`` objectives and random values."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        t = 3 + i
        rewards = rng.normal(size=(t, k)).astype(np.float32).astype(np.float64)
        out.append(Episode(smiles="C" * (i + 1), actions=[*rng.integers(1, 9, t - 1).tolist(), 0],
                           states=rng.normal(size=(t, D)).astype(np.float32),
                           rewards=rewards, final=rewards.sum(0).astype(np.float32)))
    return out


def _write(directory: Path, split: str, eps: list[Episode], k: int, shard_rows: int = 100
           ) -> ShardWriter:
    (directory / "data").mkdir(parents=True, exist_ok=True)
    w = ShardWriter(directory / "data", split, shard_schema(k), shard_rows)
    for i, ep in enumerate(eps):
        w.add(ep, ordering=i % 2)
    w.finish()
    return w


def _dataset(directory: Path, k: int, splits=("train", "validation")) -> dict:
    """A dataset directory by hand: its metadata and one shard per split (4 and 2 rows)."""
    names = ["qed", "logp"][:k]
    meta = {"grammar.json": {"tokens": ["[STOP]", "[C]"]},
            "objectives.json": {"objectives": [{"name": n} for n in names]},
            "features.json": {"dim": D},
            "build.json": {"format": DATASET_FORMAT, "version": 1}}
    directory.mkdir(parents=True, exist_ok=True)
    for name, content in meta.items():
        (directory / name).write_text(json.dumps(content))
    eps = {"train": _episodes(4, k, seed=1), "validation": _episodes(2, k, seed=2)}
    for s in splits:
        _write(directory, s, eps[s], k)
    return eps


def _check_equal(got: Episodes, eps: list[Episode], k: int) -> None:
    assert len(got) == len(eps) and got.smiles == [e.smiles for e in eps]
    assert got.lengths.tolist() == [len(e.actions) for e in eps]
    s = sum(len(e.actions) for e in eps)
    assert got.actions.shape == (s,) and got.actions.dtype == np.int64
    assert got.states.shape == (s, D) and got.rewards.shape == (s, k)
    assert got.returns.shape == (len(eps), k)
    for i, e in enumerate(eps):
        lo, hi = got.offsets[i], got.offsets[i + 1]
        assert got.actions[lo:hi].tolist() == e.actions
        np.testing.assert_array_equal(got.states[lo:hi], e.states)
        np.testing.assert_array_equal(got.rewards[lo:hi], e.rewards.astype(np.float32))
        np.testing.assert_array_equal(got.returns[i], e.final)


@pytest.mark.parametrize("k", [0, 1, 2])
def test_shards_read_back_exactly(tmp_path, k):
    eps = _episodes(4, k)
    w = _write(tmp_path, "train", eps, k)
    table = pq.read_table(w.files[0])
    assert table.schema == shard_schema(k)
    assert ("rewards" in table.column_names) == ("returns" in table.column_names) == (k > 0)
    assert table.column("ordering").to_pylist() == [0, 1, 0, 1]
    assert table.column("length").to_pylist() == [3, 4, 5, 6]
    _check_equal(Episodes.from_arrow(table, k), eps, k)


def test_shards_roll_every_shard_rows_and_are_named_by_their_content(tmp_path):
    eps = _episodes(5, 1)
    w = _write(tmp_path, "train", eps, 1, shard_rows=2)
    assert w.count == 5 and len(w.files) == 3
    for i, p in enumerate(w.files):  # Hub shard names plus an 8-digit content digest
        assert re.fullmatch(rf"train-0000{i}-of-00003-[0-9a-f]{{8}}\.parquet", p.name), p.name
    assert [pq.read_metadata(p).num_rows for p in w.files] == [2, 2, 1]
    verify_shards(tmp_path)  # every digest matches
    again = _write(tmp_path / "again", "train", eps, 1, shard_rows=2)
    assert [p.name for p in again.files] == [p.name for p in w.files]  # same rows, same names


def test_a_shard_whose_bytes_changed_is_refused_in_one_line(tmp_path):
    w = _write(tmp_path, "train", _episodes(3, 1), 1)
    shard = w.files[0]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(BuildError) as err:
        verify_shards(tmp_path)
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"dataset shard {shard} is corrupted")
    assert message.endswith("(rebuild the dataset)")
    shard.rename(shard.with_name("train.parquet"))  # no digest in the name: not checked
    verify_shards(tmp_path)


@pytest.mark.parametrize("k", [1, 2])
def test_a_dataset_directory_round_trips_through_load_trajectories(tmp_path, k):
    eps = _dataset(tmp_path / "ds", k)
    data = load_trajectories(str(tmp_path / "ds"))
    assert data.path == tmp_path / "ds" and data.meta.build["format"] == DATASET_FORMAT
    assert len(data.meta.objectives["objectives"]) == k
    _check_equal(data.train, eps["train"], k)
    _check_equal(data.validation, eps["validation"], k)
    assert is_dataset_dir(tmp_path / "ds")


def test_a_dataset_without_validation_rows_loads_with_none(tmp_path):
    _dataset(tmp_path / "ds", 1, splits=("train",))
    assert load_trajectories(str(tmp_path / "ds")).validation is None


def _one_line(call, *args) -> str:
    with pytest.raises(BuildError) as err:
        call(*args)
    message = str(err.value)
    assert "\n" not in message, message
    return message


def test_a_foreign_or_damaged_directory_is_one_line(tmp_path):
    assert _one_line(load_trajectories, str(tmp_path / "nope")) == \
        f"dataset not found: {tmp_path / 'nope'}"
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "cat.jpg").write_bytes(b"\xff\xd8")
    assert not is_dataset_dir(foreign)
    assert _one_line(load_trajectories, str(foreign)) == (
        f"dataset {foreign} lacks grammar.json (was it built by data/build_dataset.py?)")
    good = tmp_path / "good"
    _dataset(good, 1)
    for name in META_FILES:  # each metadata file, removed in turn, is named
        broken = tmp_path / f"no-{name}"
        shutil.copytree(good, broken)
        (broken / name).unlink()
        assert f"lacks {name}" in _one_line(load_meta, broken)
    bad_json = tmp_path / "bad-json"
    shutil.copytree(good, bad_json)
    (bad_json / "features.json").write_text("{oops")
    assert _one_line(load_meta, bad_json).startswith(f"cannot read {bad_json / 'features.json'}:")
    assert not is_dataset_dir(bad_json / "data")


def test_is_dataset_dir_reads_the_format_of_build_json(tmp_path):
    for content in ('{"format": "something-else"}', "[1, 2]", "not json", '"moldt"'):
        (tmp_path / "build.json").write_text(content)
        assert not is_dataset_dir(tmp_path), content
    (tmp_path / "build.json").write_text(json.dumps({"format": DATASET_FORMAT}))
    assert is_dataset_dir(tmp_path)
    assert not is_dataset_dir(tmp_path / "build.json")  # a file is no dataset directory


def test_missing_columns_and_missing_training_rows_are_one_line(tmp_path):
    only_val = tmp_path / "val-only"
    _dataset(only_val, 1, splits=("validation",))
    assert _one_line(load_trajectories, str(only_val)) == \
        f"dataset {only_val} has no training rows"
    # shards of a return-free dataset under metadata that says K = 1: no reward columns
    no_rewards = tmp_path / "no-rewards"
    _dataset(no_rewards, 0)
    (no_rewards / "objectives.json").write_text(json.dumps({"objectives": [{"name": "qed"}]}))
    assert _one_line(load_trajectories, str(no_rewards)) == \
        f"dataset {no_rewards} lacks columns: returns, rewards"
    no_data = tmp_path / "no-data"
    _dataset(no_data, 1)
    shutil.rmtree(no_data / "data")
    assert _one_line(load_trajectories, str(no_data)).startswith(
        f"cannot load dataset {no_data}: ")


def test_resolve_dataset_takes_a_directory_and_refuses_the_rest(tmp_path):
    assert resolve_dataset(str(tmp_path)) == tmp_path
    # a Hub id is tried (offline in the tests: not reachable), a deeper path is not a Hub id
    message = _one_line(resolve_dataset, "nobody-xyz/no-such-dataset")
    assert message.startswith("dataset 'nobody-xyz/no-such-dataset' is neither a directory nor "
                              "a reachable Hub dataset (")
    assert _one_line(resolve_dataset, "a/b/c") == "dataset not found: a/b/c"
    assert _one_line(resolve_dataset, "./x/y") == "dataset not found: ./x/y"


def test_episodes_subset_sample_and_returns_to_go_known_answers():
    # 3 episodes of 2, 3 and 1 steps, K = 1: rewards 1..6
    rewards = np.arange(1.0, 7.0, dtype=np.float32)[:, None]
    eps = Episodes(np.arange(6, dtype=np.int64), rewards, np.arange(6, dtype=np.float32)[:, None],
                   np.array([0, 2, 5, 6]), ["A", "B", "C"], np.array([[3.0], [12.0], [6.0]]))
    assert len(eps) == 3 and eps.lengths.tolist() == [2, 3, 1]
    np.testing.assert_array_equal(eps.returns_to_go(1), [[12.0], [9.0], [5.0]])  # 3+4+5, 4+5, 5
    assert eps.returns_to_go(1).shape == (3, 1) and eps.returns_to_go(1).dtype == np.float32
    sub = eps.subset(np.array([0, 2]))
    assert sub.smiles == ["A", "C"] and sub.offsets.tolist() == [0, 2, 3]
    assert sub.actions.tolist() == [0, 1, 5] and sub.states[:, 0].tolist() == [0.0, 1.0, 5.0]
    np.testing.assert_array_equal(sub.returns, [[3.0], [6.0]])
    assert eps.sample(3) is eps and eps.sample(10) is eps  # all of them: the store itself
    two = eps.sample(2, seed=4)
    assert len(two) == 2 and two.smiles == eps.sample(2, seed=4).smiles  # seeded
    assert two.smiles == sorted(two.smiles, key="ABC".index)  # in the store's order
    drawn = {tuple(eps.sample(2, seed=s).smiles) for s in range(20)}
    assert len(drawn) > 1  # the seed decides which


def test_no_novelty_record_reads_as_none(tmp_path):
    assert load_training_molecules(tmp_path) is None
