"""The scorer: batched, cached and (optionally) parallel objective scoring of molecules.

Every molecule molDT scores (dataset building, closed-loop rollouts, generated compounds) goes
through a :class:`Scorer`. It holds an LRU cache keyed by canonical SMILES
(``dt.chem.canonical_smiles``), so a molecule is scored once however many rollouts or
trajectories reach it, and it can hand the work to worker processes:

* ``workers=0`` (the default): everything is scored in the calling process.
* ``workers=N``: N scoring processes beside the caller. Large synchronous batches are split
  across them, and :meth:`Scorer.submit` returns at once with a :class:`PendingScores` handle,
  so that the caller can do other work (a rollout runs its model and grammar for another lane
  of the batch, see ``dt.sampling``) while the molecules are scored.

RDKit holds Python's GIL while it computes, so threads cannot overlap scoring with anything;
processes can. Molecules travel to workers as RDKit's binary form (``Mol.ToBinary``, about
15 µs each, far cheaper than re-parsing SMILES), so a submitted molecule gets bit-identical
scores whether it is scored here or in a worker.
"""

from __future__ import annotations

import multiprocessing
import os
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TYPE_CHECKING

import numpy as np
from rdkit import Chem

from dt.chem import canonical_smiles, quiet_rdkit, to_mol
from dt.objectives import ObjectiveSet

if TYPE_CHECKING:
    from typing import Self

_POOL_MIN_MISSES = 256  # synchronous batches below this are scored here: IPC would cost more
_WORKER_OBJECTIVES: ObjectiveSet | None = None


class ScoringError(RuntimeError):
    """A scoring worker process died (a crash inside RDKit, or the process was killed)."""


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def default_workers() -> int:
    """Scoring workers for rollouts: one per core beside the main process, at most 8 (the main
    process, running the model and grammar, becomes the bottleneck well before that)."""
    return max(0, min(available_cores() - 1, 8))


def _worker_died() -> ScoringError:
    return ScoringError("a scoring worker process died; rerun with --workers 0 to score in the "
                        "main process")


def _worker_init(objectives: ObjectiveSet) -> None:
    global _WORKER_OBJECTIVES
    _WORKER_OBJECTIVES = objectives


def _score_keys(keys: list[str]) -> np.ndarray:
    """[n, K] scores of canonical SMILES, in a worker process."""
    assert _WORKER_OBJECTIVES is not None
    with quiet_rdkit():
        return np.stack([_WORKER_OBJECTIVES.score_mol(to_mol(k)) for k in keys])


def _score_binaries(blobs: list[bytes]) -> np.ndarray:
    """[n, K] scores of molecules in RDKit's binary form, in a worker process."""
    assert _WORKER_OBJECTIVES is not None
    with quiet_rdkit():
        return np.stack([_WORKER_OBJECTIVES.score_mol(Chem.Mol(b)) for b in blobs])


def _ready() -> None:
    """A no-op task: returns once a worker is up."""


class _Job:
    """Misses sent to the workers by one :meth:`Scorer.submit` call."""

    def __init__(self, scorer: Scorer, keys: list[str], futures: list[Future]):
        self.scorer, self.keys, self.futures = scorer, keys, futures
        self._values: np.ndarray | None = None

    def values(self) -> np.ndarray:
        """[len(keys), K] scores; waits for the workers, then caches them (once)."""
        if self._values is None:
            try:
                self._values = np.concatenate([f.result() for f in self.futures])
            except BrokenProcessPool:
                self.scorer.close()
                raise _worker_died() from None
            for key, row in zip(self.keys, self._values):
                self.scorer._store(key, row)
                self.scorer._inflight.pop(key, None)
        return self._values


class PendingScores:
    """The result of :meth:`Scorer.submit`: call :meth:`result` when the scores are needed."""

    def __init__(self, out: np.ndarray, fills: list[tuple[list[int], _Job, int]]):
        self._out = out
        self._fills = fills  # (rows wanting a key, the job scoring it, its index in the job)

    def result(self) -> np.ndarray:
        """[N, K] float64 scores, in submission order; blocks until the workers are done.

        Raises ScoringError if a worker process died.
        """
        for rows, job, j in self._fills:
            self._out[rows] = job.values()[j]
        self._fills = []
        return self._out


class Scorer:
    """Batched scoring with an LRU cache keyed by canonical SMILES.

    Only cache misses are computed, each unique key once (``misses`` counts those; ``hits``
    counts every other parseable input, including keys another pending submission is already
    scoring). ``workers`` is the number of scoring processes beside the caller (0: none, all
    work is done in the calling process); the pool is created on first need and kept until
    :meth:`close` (or the end of a ``with`` block). Strings (:meth:`score`,
    :meth:`score_canonical`) are scored from their canonical SMILES, so a cached value depends
    only on its key; Mol objects (:meth:`score_mols`, :meth:`submit`) are scored as given.
    """

    def __init__(self, objectives: ObjectiveSet, workers: int = 0, cache_size: int = 200_000):
        if workers < 0:
            raise ValueError(f"workers must be >= 0, got {workers}")
        self.objectives = objectives
        self.workers = int(workers)
        self.cache_size = int(cache_size)
        self._cache: OrderedDict[str, np.ndarray] = OrderedDict()
        self._inflight: dict[str, tuple[_Job, int]] = {}  # key -> (job scoring it, index)
        self._pool: ProcessPoolExecutor | None = None
        self.hits = 0
        self.misses = 0

    @property
    def names(self) -> list[str]:
        return self.objectives.names

    def score(self, smiles: Sequence[str]) -> np.ndarray:
        """[N, K] float64 scores of arbitrary SMILES; a NaN row for each unparseable one."""
        return self.score_canonical([canonical_smiles(s) if s else None for s in smiles])

    def score_canonical(self, keys: Sequence[str | None]) -> np.ndarray:
        """[N, K] scores of SMILES already in ``dt.chem.canonical_smiles`` form (None -> NaN)."""
        out, todo = self._lookup(keys, inflight=False)
        if todo:
            self.misses += len(todo)
            for key, row in zip(todo, self._compute_keys(list(todo))):
                out[todo[key]] = row
                self._store(key, row)
        return out

    def score_mols(self, mols: Sequence[Chem.Mol | None], keys: Sequence[str | None]) -> np.ndarray:
        """[N, K] scores of molecules whose canonical SMILES are ``keys``; cached.

        Saves re-parsing when the caller already holds the Mol objects; ``keys[i]`` must be
        ``canonical_smiles(mols[i])`` (a None mol or key gives a NaN row). Raises ValueError
        when the lengths differ, ScoringError if a worker process died.
        """
        return self.submit(mols, keys).result()

    def submit(self, mols: Sequence[Chem.Mol | None], keys: Sequence[str | None]) -> PendingScores:
        """Start scoring molecules (as :meth:`score_mols`); returns a :class:`PendingScores`.

        With ``workers=0`` the misses are scored before this returns. Otherwise they are sent
        to the workers (split into one part per worker) and this returns at once; a key that
        an earlier, unfinished submission is scoring is not sent again.
        """
        if len(mols) != len(keys):
            raise ValueError(f"{len(mols)} mols but {len(keys)} keys")
        by_key = {k: m for m, k in zip(mols, keys) if k is not None and m is not None}
        out, todo = self._lookup([k if k in by_key else None for k in keys], inflight=True)
        fills: list[tuple[list[int], _Job, int]] = []
        new = [k for k in todo if k not in self._inflight]
        for key in todo:
            if key in self._inflight:
                job, j = self._inflight[key]
                fills.append((todo[key], job, j))
        self.hits += len(todo) - len(new)
        self.misses += len(new)
        if not new:
            return PendingScores(out, fills)
        if self.workers == 0:
            with quiet_rdkit():
                for key in new:
                    row = self.objectives.score_mol(by_key[key])
                    out[todo[key]] = row
                    self._store(key, row)
            return PendingScores(out, fills)
        pool = self._get_pool()
        parts = np.array_split(np.arange(len(new)), min(self.workers, len(new)))
        blobs = [by_key[k].ToBinary() for k in new]
        try:
            futures = [pool.submit(_score_binaries, [blobs[i] for i in part]) for part in parts]
        except BrokenProcessPool:
            self.close()
            raise _worker_died() from None
        job = _Job(self, new, futures)
        for j, key in enumerate(new):
            self._inflight[key] = (job, j)
            fills.append((todo[key], job, j))
        return PendingScores(out, fills)

    def start(self) -> None:
        """Start the worker processes now (otherwise they start on first need) and wait until
        each is up, so that a timing or a first rollout does not include their start-up."""
        if self.workers > 0:
            pool = self._get_pool()
            for f in [pool.submit(_ready) for _ in range(self.workers)]:
                f.result()

    def _lookup(self, keys: Sequence[str | None], inflight: bool
                ) -> tuple[np.ndarray, dict[str, list[int]]]:
        """NaN-initialised [N, K] output with the cache hits filled in, and the missed keys
        with the rows that want each. Counts hits (a repeated miss is a hit)."""
        out = np.full((len(keys), len(self.objectives)), np.nan, dtype=np.float64)
        todo: dict[str, list[int]] = {}  # missed key -> rows wanting it
        for i, key in enumerate(keys):
            if key is None:
                continue
            row = self._cache.get(key)
            if row is not None:
                self._cache.move_to_end(key)
                out[i] = row
                self.hits += 1
            elif key in todo:
                todo[key].append(i)
                self.hits += 1
            else:
                todo[key] = [i]
        return out, todo

    def _compute_keys(self, keys: list[str]) -> list[np.ndarray]:
        if self.workers > 0 and len(keys) >= _POOL_MIN_MISSES:
            parts = np.array_split(np.array(keys, dtype=object), self.workers * 4)
            futures = [self._get_pool().submit(_score_keys, list(p)) for p in parts if len(p)]
            try:
                return list(np.concatenate([f.result() for f in futures]))
            except BrokenProcessPool:
                self.close()
                raise _worker_died() from None
        with quiet_rdkit():
            return [self.objectives.score_mol(to_mol(k)) for k in keys]

    def _store(self, key: str, row: np.ndarray) -> None:
        if self.cache_size <= 0:
            return
        self._cache[key] = row
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)

    def _get_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            methods = multiprocessing.get_all_start_methods()
            # fork: workers start in milliseconds and inherit the objectives; they never touch
            # torch, so the parent's thread pools do not matter to them.
            ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
            self._pool = ProcessPoolExecutor(self.workers, mp_context=ctx,
                                             initializer=_worker_init,
                                             initargs=(self.objectives,))
        return self._pool

    def close(self) -> None:
        """Shut the worker processes down (the cache is kept); pending work is finished."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self._inflight.clear()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

