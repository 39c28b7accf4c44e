"""The scorer: batched, cached and (optionally) parallel objective scoring of molecules.

Every molecule molDT scores (dataset building, closed-loop rollouts, generated compounds) goes
through a :class:`Scorer`. It holds an LRU cache keyed by canonical SMILES
(``dt.chem.molecules.canonical_smiles``), so a molecule is scored once however many rollouts or
trajectories reach it, and it can hand the work to worker processes:

* ``workers=0`` (the default): everything is scored in the calling process.
* ``workers=N``: N scoring processes beside the caller. Large synchronous batches are split
  across them, and :meth:`Scorer.submit` returns at once with a :class:`PendingScores` handle,
  so that the caller can do other work (a rollout runs its model and grammar for another lane
  of the batch, see ``dt.generate.rollout``) while the molecules are scored.

RDKit holds Python's GIL while it computes, so threads cannot overlap scoring with anything;
processes can. Molecules travel to workers as RDKit's binary form (``Mol.ToBinary``, far
cheaper than re-parsing SMILES), so a submitted molecule gets bit-identical scores whether it
is scored here or in a worker. How a batch travels is the business of the package's one pool,
``dt.utils.workers.WorkerPool``; this module chooses what to score and keeps the cache.

A measured objective (``dt.mdp.objectives.Measured``: a value read from a dataset's input) is not
computable: its entry is NaN for every molecule, never an error, and callers that know its
value (the dataset builder) take it from the input instead.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from rdkit import Chem

from dt.chem.molecules import canonical_smiles, quiet_rdkit, to_mol
from dt.mdp.objectives import ObjectiveSet
from dt.utils.workers import Pending, WorkerPool, available_cores  # noqa: F401 (re-exported)

if TYPE_CHECKING:
    from typing import Self

_POOL_MIN_MISSES = 256  # synchronous batches below this are scored here: IPC would cost more
_HINT = "; rerun with --workers 0 to score in the main process"


class ScoringError(RuntimeError):
    """A scoring worker process died or failed (a crash inside RDKit, or it was killed)."""


def default_workers() -> int:
    """Scoring workers for rollouts: one per core beside the main process, at most 8 (the main
    process, running the model and grammar, becomes the bottleneck well before that)."""
    return max(0, min(available_cores() - 1, 8))


# -- the task a worker runs ---------------------------------------------------------------------


def _score_task(objectives: ObjectiveSet, kind: str, payload: list) -> np.ndarray:
    """[n, K] scores of canonical SMILES ("keys"), RDKit binary molecules ("binaries") or Mol
    objects ("mols")."""
    with quiet_rdkit():
        if kind == "keys":
            mols = (to_mol(k) for k in payload)
        elif kind == "binaries":
            mols = (Chem.Mol(b) for b in payload)
        else:
            mols = iter(payload)
        rows = [objectives.score_mol(m) for m in mols]
    return np.stack(rows) if rows else np.zeros((0, len(objectives)))


# -- the scorer ------------------------------------------------------------------------------


class _Job:
    """Misses sent to the workers by one :meth:`Scorer.submit` call: its keys, and the pending
    result of each part (one part per worker)."""

    def __init__(self, scorer: Scorer, keys: list[str], parts: list[Pending]):
        self.scorer, self.keys, self.parts = scorer, keys, parts
        self._values: np.ndarray | None = None

    def values(self) -> np.ndarray:
        """[len(keys), K] scores; waits for the workers, then caches them (once).

        Raises ScoringError if the workers failed, or were closed before this was read.
        """
        if self._values is None:
            try:
                self._values = np.concatenate([p.result() for p in self.parts])
            except BaseException:  # a dead worker, or Ctrl-C mid-message: the pool is unusable
                if self.scorer._pool is self.parts[0].pool:  # not a newer pool of the scorer
                    self.scorer.close()
                raise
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

        Raises ScoringError if a worker process died or failed.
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
    work is done in the calling process; at most the cores available); they are started on
    first need and kept until :meth:`close` (or the end of a ``with`` block). Strings (:meth:`score`,
    :meth:`score_canonical`) are scored from their canonical SMILES, so a cached value depends
    only on its key; Mol objects (:meth:`score_mols`, :meth:`submit`) are scored as given.
    """

    def __init__(self, objectives: ObjectiveSet, workers: int = 0, cache_size: int = 200_000):
        if workers < 0:
            raise ValueError(f"workers must be >= 0, got {workers}")
        self.objectives = objectives
        self.workers = min(int(workers), available_cores())
        self.cache_size = int(cache_size)
        self._cache: OrderedDict[str, np.ndarray] = OrderedDict()
        self._inflight: dict[str, tuple[_Job, int]] = {}  # key -> (job scoring it, index)
        self._pool: WorkerPool | None = None
        self.hits = 0
        self.misses = 0

    @property
    def names(self) -> list[str]:
        return self.objectives.names

    def score(self, smiles: Sequence[str]) -> np.ndarray:
        """[N, K] float64 scores of arbitrary SMILES; a NaN row for each unparseable one."""
        return self.score_canonical([canonical_smiles(s) if s else None for s in smiles])

    def score_canonical(self, keys: Sequence[str | None]) -> np.ndarray:
        """[N, K] scores of SMILES already in ``dt.chem.molecules.canonical_smiles`` form (None -> NaN).

        Synchronous: it does not wait for pending submissions, so a key one of them is scoring
        is scored again (and counted as a miss). Raises ScoringError if a worker died or failed.
        """
        out, todo = self._lookup(keys)
        if todo:
            self.misses += len(todo)
            missed = list(todo)
            if self.workers > 0 and len(missed) >= _POOL_MIN_MISSES:
                rows = self._run_parts("keys", missed)
            else:
                rows = _score_task(self.objectives, "keys", missed)
            for key, row in zip(missed, rows):
                out[todo[key]] = row
                self._store(key, row)
        return out

    def score_mols(self, mols: Sequence[Chem.Mol | None], keys: Sequence[str | None]) -> np.ndarray:
        """[N, K] scores of molecules whose canonical SMILES are ``keys``; cached.

        Saves re-parsing when the caller already holds the Mol objects; ``keys[i]`` must be
        ``canonical_smiles(mols[i])`` (a None mol or key gives a NaN row). Raises ValueError
        when the lengths differ, ScoringError if a worker process died or failed.
        """
        return self.submit(mols, keys).result()

    def submit(self, mols: Sequence[Chem.Mol | None], keys: Sequence[str | None]) -> PendingScores:
        """Start scoring molecules (as :meth:`score_mols`); returns a :class:`PendingScores`.

        With ``workers=0`` the misses are scored before this returns. Otherwise they are sent
        to the workers (one part per worker) and this returns at once; a key that an earlier,
        unfinished submission is scoring is not sent again.
        """
        if len(mols) != len(keys):
            raise ValueError(f"{len(mols)} mols but {len(keys)} keys")
        by_key = {k: m for m, k in zip(mols, keys) if k is not None and m is not None}
        out, todo = self._lookup([k if k in by_key else None for k in keys])
        fills: list[tuple[list[int], _Job, int]] = []
        new = []
        for key, rows in todo.items():
            if key in self._inflight:
                job, j = self._inflight[key]
                fills.append((rows, job, j))
            else:
                new.append(key)
        self.hits += len(todo) - len(new)
        self.misses += len(new)
        if not new:
            return PendingScores(out, fills)
        if self.workers == 0:
            rows = _score_task(self.objectives, "mols", [by_key[k] for k in new])
            for key, row in zip(new, rows):
                out[todo[key]] = row
                self._store(key, row)
            return PendingScores(out, fills)
        job = _Job(self, new, self._send_parts("binaries", [by_key[k].ToBinary() for k in new]))
        for j, key in enumerate(new):
            self._inflight[key] = (job, j)
            fills.append((todo[key], job, j))
        return PendingScores(out, fills)

    def start(self) -> None:
        """Start the worker processes now (otherwise they start on first need) and wait until
        each answers, so that a timing or a first rollout does not include their start-up."""
        if self.workers > 0:
            pool = self._get_pool()
            try:
                for pending in [pool.submit("keys", []) for _ in range(self.workers)]:
                    pending.result()
            except BaseException:
                self.close()
                raise

    def close(self) -> None:
        """Stop the worker processes (the cache is kept); pending submissions fail."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None
        self._inflight.clear()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------------

    def _lookup(self, keys: Sequence[str | None]) -> tuple[np.ndarray, dict[str, list[int]]]:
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

    def _send_parts(self, kind: str, payload: list) -> list[Pending]:
        """Send ``payload`` (non-empty) to the workers, one part per worker; returns the
        pending result of each part, in order."""
        pool = self._get_pool()
        parts = np.array_split(np.arange(len(payload)), min(self.workers, len(payload)))
        try:
            return [pool.submit(kind, [payload[i] for i in p]) for p in parts]
        except BaseException:  # after any failure mid-message the pool is unusable: start afresh
            self.close()
            raise

    def _run_parts(self, kind: str, payload: list) -> np.ndarray:
        """Score a large synchronous batch in the workers: [len(payload), K]."""
        parts = self._send_parts(kind, payload)
        try:
            return np.concatenate([p.result() for p in parts])
        except BaseException:
            self.close()
            raise

    def _store(self, key: str, row: np.ndarray) -> None:
        if self.cache_size <= 0:
            return
        self._cache[key] = row
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)

    def _get_pool(self) -> WorkerPool:
        if self._pool is None:
            self._pool = WorkerPool(self.workers, _score_task, self.objectives, error=ScoringError,
                                    what="scoring worker", hint=_HINT)
        return self._pool
