"""The dataset on disk: its format, writing Parquet shards, and reading it back.

A trajectory dataset is a directory in the Hugging Face Hub layout (``datasets.load_dataset``
reads it)::

    DIR/README.md                    dataset card (YAML header names the splits)
    DIR/data/train-00000-of-0000N-<digest>.parquet, DIR/data/validation-....parquet
    DIR/grammar.json  objectives.json  features.json  build.json

One row is one :class:`Episode`. ``dt.data.builder`` writes datasets with
:class:`ShardWriter`; training reads them with :func:`load_trajectories` into
:class:`Episodes`, without importing the builder. A model keeps the hashes of its training
molecules (:func:`save_training_molecules`) so that generation can report novelty.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from safetensors.numpy import load_file, save_file

from dt.chem.molecules import molecule_hashes, short_hashes
from dt.data.corpus import BuildError
from dt.utils.files import write_atomic

DATASET_FORMAT = "moldt-trajectories"
DATASET_VERSION = 1
SPLITS = ("train", "validation")
META_FILES = ("grammar.json", "objectives.json", "features.json", "build.json")
TRAINING_MOLECULES = "training_molecules.safetensors"


# -- one row, and writing shards ----------------------------------------------------------------


@dataclass
class Episode:
    """One logged trajectory: T steps, D features, K objectives."""

    smiles: str
    actions: list[int]  # [T], ends with STOP
    states: np.ndarray  # [T, D] float32, s_t is the state before a_t
    rewards: np.ndarray  # [T, K] float64 (a measured objective's: 0 but on the STOP step)
    final: np.ndarray  # [K] objective values of the final molecule (measured: the input's)
    closures: tuple[int, ...] = ()  # cycle sizes its ring closures made (Grammar.closure_size)


def _nested(offsets: list[int], values: np.ndarray, inner: int | None = None) -> pa.Array:
    """A list<...> Arrow array from flat numpy values and row offsets (no Python floats):
    list<float> when ``inner`` is None, else list<list<float>> with ``inner`` per step."""
    if inner is not None:
        values = pa.ListArray.from_arrays(
            pa.array(np.arange(0, len(values) + 1, inner, dtype=np.int32)), pa.array(values))
    else:
        values = pa.array(values)
    return pa.ListArray.from_arrays(pa.array(np.asarray(offsets, dtype=np.int32)), values)


class ShardWriter:
    """Writes episodes of one split to numbered Parquet shards, rolling every ``shard_rows``.

    Episodes are buffered as numpy arrays and turned into Arrow columns in one go, so the
    buffer costs about 4 bytes per float and the main process does little per row.
    """

    def __init__(self, directory: Path, split: str, schema: pa.Schema, shard_rows: int):
        self.directory, self.split, self.schema, self.shard_rows = directory, split, schema, shard_rows
        self.rows: list[tuple[Episode, int]] = []
        self.files: list[Path] = []
        self.count = 0

    def add(self, ep: Episode, ordering: int) -> None:
        self.rows.append((ep, ordering))
        self.count += 1
        if len(self.rows) >= self.shard_rows:
            self.flush()

    def flush(self) -> None:
        if not self.rows:
            return
        eps = [ep for ep, _ in self.rows]
        offsets = np.concatenate([[0], np.cumsum([len(ep.actions) for ep in eps])]).tolist()
        k = eps[0].rewards.shape[1]
        d = eps[0].states.shape[1]
        rewards = np.concatenate([ep.rewards for ep in eps]).astype(np.float32)
        columns = {
            "smiles": pa.array([ep.smiles for ep in eps], pa.string()),
            "actions": _nested(offsets, np.concatenate([ep.actions for ep in eps]).astype(np.int32)),
            "states": _nested(offsets, np.concatenate([ep.states for ep in eps]).reshape(-1)
                              .astype(np.float32), inner=d),
            "length": pa.array([len(ep.actions) for ep in eps], pa.int32()),
            "ordering": pa.array([o for _, o in self.rows], pa.int32()),
        }
        if k:  # a return-free (prior) dataset has neither column
            columns["rewards"] = (_nested(offsets, rewards[:, 0]) if k == 1
                                  else _nested(offsets, rewards.reshape(-1), inner=k))
            columns["returns"] = _nested(list(range(0, k * len(eps) + 1, k)),
                                         np.concatenate([ep.final for ep in eps]).astype(np.float32))
        table = pa.Table.from_pydict({n: columns[n] for n in self.schema.names}).cast(self.schema)
        path = self.directory / f"{self.split}-{len(self.files):05d}.parquet"
        pq.write_table(table, path, compression="zstd")
        self.files.append(path)
        self.rows = []

    def finish(self) -> None:
        self.flush()
        n = len(self.files)
        for i, path in enumerate(self.files):
            # Hub shard names (train-00000-of-00003) plus a digest of the content: `datasets`
            # caches a local dataset by its file names, so a rebuild in place must rename.
            digest = hashlib.blake2b(path.read_bytes(), digest_size=4).hexdigest()
            final = path.with_name(f"{self.split}-{i:05d}-of-{n:05d}-{digest}.parquet")
            path.rename(final)
            self.files[i] = final


def shard_schema(k: int) -> pa.Schema:
    """The shard schema for K objectives; K = 0 (a prior's data) has no reward columns."""
    reward_type = pa.list_(pa.float32()) if k == 1 else pa.list_(pa.list_(pa.float32()))
    fields = [("smiles", pa.string()), ("actions", pa.list_(pa.int32()))]
    if k:
        fields.append(("rewards", reward_type))
    fields.append(("states", pa.list_(pa.list_(pa.float32()))))
    if k:
        fields.append(("returns", pa.list_(pa.float32())))
    return pa.schema([*fields, ("length", pa.int32()), ("ordering", pa.int32())])


def is_dataset_dir(path: Path) -> bool:
    """True for a directory built by build_dataset (its build.json names the format)."""
    try:
        return json.loads((path / "build.json").read_text()).get("format") == DATASET_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


# -- reading a dataset ------------------------------------------------------------------------


def verify_shards(directory: str | Path) -> None:
    """Check every Parquet shard under ``directory/data`` against the content digest in its
    name (``train-00000-of-00002-<blake2b-32>.parquet``): BuildError naming the first shard
    whose bytes changed since it was written (a corrupted copy would otherwise be read,
    or served stale from the ``datasets`` cache). Shards without a digest are not checked."""
    for path in sorted(Path(directory, "data").glob("*.parquet")):
        digest = path.stem.rsplit("-", 1)[-1]
        if len(digest) != 8 or path.stem.count("-") < 4:
            continue
        h = hashlib.blake2b(digest_size=4)
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        if h.hexdigest() != digest:
            raise BuildError(f"dataset shard {path} is corrupted: its content digest is "
                             f"{h.hexdigest()}, its name says {digest} (rebuild the dataset)")


@dataclass
class DatasetMeta:
    """The JSON metadata that makes a dataset directory self-describing."""

    grammar: dict
    objectives: dict
    features: dict
    build: dict


def load_meta(directory: str | Path) -> DatasetMeta:
    """Read grammar/objectives/features/build JSON of a dataset directory.

    Raises BuildError naming the first missing or unreadable file.
    """
    d = Path(directory)
    if not d.is_dir():
        raise BuildError(f"dataset not found: {d}")
    parts = {}
    for name in META_FILES:
        p = d / name
        if not p.is_file():
            raise BuildError(f"dataset {d} lacks {name} (was it built by data/build_dataset.py?)")
        try:
            parts[name.removesuffix(".json")] = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise BuildError(f"cannot read {p}: {err}") from None
    return DatasetMeta(**parts)


class Episodes:
    """A ragged, in-memory store of episodes read column-wise from Arrow (fast, no Python
    row objects): N episodes, S steps in all, D features, K objectives."""

    def __init__(self, actions: np.ndarray, rewards: np.ndarray, states: np.ndarray,
                 offsets: np.ndarray, smiles: list[str], returns: np.ndarray):
        self.actions = actions  # [S] int64
        self.rewards = rewards  # [S, K] float32
        self.states = states  # [S, D] float32
        self.offsets = offsets  # [N + 1] episode i is steps offsets[i]:offsets[i+1]
        self.smiles = smiles  # [N]
        self.returns = returns  # [N, K] final-molecule scores

    def __len__(self) -> int:
        return len(self.offsets) - 1

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    @classmethod
    def from_arrow(cls, table: pa.Table, num_objectives: int) -> Episodes:
        """Read a trajectory table (a `datasets` split's ``.data.table`` or a Parquet table)."""
        acts = table.column("actions").combine_chunks()
        offsets = acts.offsets.to_numpy().astype(np.int64)
        offsets = offsets - offsets[0]
        actions = acts.flatten().to_numpy().astype(np.int64)
        dim = len(table.column("states")[0][0]) if len(table) else 0
        states = table.column("states").combine_chunks().flatten().flatten().to_numpy()
        states = states.astype(np.float32).reshape(-1, dim)
        if num_objectives == 0:  # a return-free (prior) dataset: no reward columns
            rewards = np.zeros((len(actions), 0), dtype=np.float32)
            returns = np.zeros((len(table), 0), dtype=np.float32)
        else:
            rewards = table.column("rewards").combine_chunks().flatten()
            if num_objectives > 1:
                rewards = rewards.flatten()
            rewards = rewards.to_numpy().astype(np.float32).reshape(-1, num_objectives)
            returns = table.column("returns").combine_chunks().flatten().to_numpy()
            returns = returns.astype(np.float32).reshape(-1, num_objectives)
        return cls(actions, rewards, states, offsets, table.column("smiles").to_pylist(), returns)

    def subset(self, rows: np.ndarray) -> Episodes:
        """The episodes ``rows`` (sorted indices) as a new store."""
        lengths = self.lengths[rows]
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        steps = np.concatenate([np.arange(self.offsets[i], self.offsets[i + 1]) for i in rows])
        return Episodes(self.actions[steps], self.rewards[steps], self.states[steps], offsets,
                        [self.smiles[i] for i in rows], self.returns[rows])

    def sample(self, n: int, seed: int = 0) -> Episodes:
        """A seeded random subset of ``n`` episodes (all of them when n >= len), in order.
        BuildError for n < 1 (an evaluation on no episode has nothing to average)."""
        if n < 1:
            raise BuildError(f"cannot sample {n} episodes: need at least 1 (--eval_episodes "
                             "must be at least 1)")
        if n >= len(self):
            return self
        rows = np.random.default_rng(seed).choice(len(self), n, replace=False)
        return self.subset(np.sort(rows))

    def top_fraction(self, fraction: float, signs: np.ndarray | None = None) -> Episodes:
        """The best ``fraction`` of episodes by return, for behaviour cloning on the top.

        An episode's score is the mean over objectives of its return divided by that
        objective's p95 magnitude, times ``signs`` [K] (+1 higher is better, -1 lower is, as
        from ``ObjectiveSet.signs()``; default all +1). A NaN return ranks last.
        """
        scale = np.nanquantile(np.abs(self.returns), 0.95, axis=0)
        signs = np.ones(self.returns.shape[1]) if signs is None else np.asarray(signs)
        score = (self.returns * signs / np.where(scale > 1e-6, scale, 1.0)).mean(1)
        score = np.nan_to_num(score, nan=-np.inf)
        n = max(1, int(round(fraction * len(self))))
        return self.subset(np.sort(np.argsort(-score, kind="stable")[:n]))

    def returns_to_go(self, i: int) -> np.ndarray:
        """[T, K] R̂_t of episode i (reverse cumulative sum of its rewards)."""
        r = self.rewards[self.offsets[i]:self.offsets[i + 1]].astype(np.float64)
        return np.flip(np.cumsum(np.flip(r, 0), 0), 0).astype(np.float32)


def resolve_dataset(name: str) -> Path:
    """A local dataset directory, or a Hub dataset id downloaded into the local cache.

    Raises BuildError (one line) when it does not exist.
    """
    path = Path(name)
    if path.exists():
        return path
    if name.count("/") == 1 and not name.startswith((".", "/")):
        try:
            from huggingface_hub import snapshot_download
            return Path(snapshot_download(name, repo_type="dataset"))
        except Exception as err:  # offline, unknown repo, auth: one line either way
            raise BuildError(f"dataset {name!r} is neither a directory nor a reachable Hub "
                             f"dataset ({type(err).__name__})") from None
    raise BuildError(f"dataset not found: {name}")


@dataclass
class LoadedData:
    meta: DatasetMeta
    train: Episodes
    validation: Episodes | None
    path: Path | None = None  # the dataset directory (its proxy/, if any, goes with the model)


def load_trajectories(name: str) -> LoadedData:
    """Read a trajectory dataset's metadata and both splits into memory.

    Raises BuildError naming what is missing (directory, metadata file, training rows).
    """
    import datasets  # here, not at import: the builder, which writes the format, does not need it

    path = resolve_dataset(name)
    meta = load_meta(path)
    verify_shards(path)
    k = len(meta.objectives.get("objectives", []))
    try:
        ds = datasets.load_dataset(str(path))
    except Exception as err:  # datasets raises many types for a broken layout
        raise BuildError(f"cannot load dataset {path}: {str(err).splitlines()[0]}") from None
    if "train" not in ds or len(ds["train"]) == 0:
        raise BuildError(f"dataset {path} has no training rows")
    needed = {"actions", "states"} | ({"rewards", "returns"} if k else set())
    missing = needed - set(ds["train"].column_names)
    if missing:
        raise BuildError(f"dataset {path} lacks columns: {', '.join(sorted(missing))}")
    train = Episodes.from_arrow(ds["train"].data.table, k)
    val = ds.get("validation")
    val = Episodes.from_arrow(val.data.table, k) if val is not None and len(val) else None
    return LoadedData(meta, train, val, path)


# -- the training molecules of a model -----------------------------------------------------


def save_training_molecules(directory: str | Path, smiles: list[str],
                            extra: np.ndarray | None = None) -> None:
    """The compact novelty record: sorted unique 64-bit hashes of canonical SMILES (plus
    ``extra`` hashes: a prior's molecules, which a fine-tuned model has also seen). A short
    (int32, ``dt.chem.molecules.short_hashes``) ``extra``, as the shipped conditional prior's record
    is, makes the whole record short: one width per record."""
    hashes = molecule_hashes(smiles)
    if extra is not None:
        if extra.dtype == np.int32:
            hashes = short_hashes(hashes)
        hashes = np.concatenate([hashes, extra.astype(hashes.dtype, copy=False)])
    _write_record(directory, np.unique(hashes))


def shorten_training_molecules(directory: str | Path) -> int:
    """Rewrite ``directory``'s novelty record as short hashes (int32, half the bytes; how
    the shipped conditional prior keeps its 975,000 molecules under 5 MB) and return how
    many distinct hashes it holds. FileNotFoundError when there is no record."""
    hashes = load_training_molecules(directory)
    if hashes is None:
        raise FileNotFoundError(f"{directory} has no {TRAINING_MOLECULES}")
    short = np.unique(short_hashes(hashes))
    _write_record(directory, short)
    return len(short)


def _write_record(directory: str | Path, hashes: np.ndarray) -> None:
    write_atomic(Path(directory) / TRAINING_MOLECULES,
                 lambda tmp: save_file({"hashes": hashes}, tmp))


def load_training_molecules(directory: str | Path) -> np.ndarray | None:
    """Sorted hashes of the training molecules (int64, or int32 for a short record: see
    :func:`save_training_molecules`), or None if the record is absent. BuildError (one
    line, naming the file) for a record that is damaged: unreadable as safetensors (a
    truncated copy), or holding anything but one vector of hashes."""
    p = Path(directory) / TRAINING_MOLECULES
    if not p.is_file():
        return None
    try:
        hashes = load_file(str(p)).get("hashes")
    except Exception as err:  # SafetensorError, OSError, ...: a truncated or foreign file
        reason = f"{type(err).__name__}: {(str(err).splitlines() or [''])[0][:120]}"
    else:
        if hashes is not None and hashes.ndim == 1 and hashes.dtype in (np.int64, np.int32):
            return hashes
        reason = "no vector of int64 or int32 hashes in it"
    raise BuildError(f"{p} is damaged ({reason}): it is the record of the training molecules "
                     "that novelty is checked against; copy it from one of the run's "
                     "checkpoint-N directories, or retrain")
