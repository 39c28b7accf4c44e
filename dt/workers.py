"""Worker processes: an ordered, crash-tolerant map over chunks for dataset builds.

A build's work per molecule runs RDKit, which can crash the process on a pathological
input; :func:`pool_map` keeps the build going and the output independent of scheduling.
"""

from __future__ import annotations

import multiprocessing
from collections.abc import Callable, Iterable, Iterator
from itertools import islice


def chunked(items: Iterable, size: int) -> Iterator[list]:
    """Consecutive lists of ``size`` items (the last one shorter)."""
    it = iter(items)
    while chunk := list(islice(it, size)):
        yield chunk


class WorkerDied(RuntimeError):
    """A worker process died on one item (RDKit crashed on a molecule, say)."""


def pool_map(fn: Callable[[list], list], chunks: Iterable[list], workers: int,
             initializer: Callable | None = None, initargs: tuple = (),
             on_death: Callable | None = None) -> Iterator[list]:
    """Ordered map over chunks in ``workers`` worker processes (also for one worker: a
    crash in RDKit must not take the build down with it).

    When a worker dies, the chunk it held is run again one item at a time in a fresh pool,
    and each item that kills a worker again is replaced by ``on_death(item)`` (its result
    for that item; without ``on_death``, WorkerDied is raised). The build goes on; nothing
    hangs. Results keep the input order, so the output does not depend on scheduling.
    """
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")

    def new_pool() -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max(1, workers), mp_context=ctx, initializer=initializer,
                                   initargs=initargs)

    def one_by_one(chunk: list) -> list:
        out = []
        for item in chunk:
            with new_pool() as single:
                try:
                    out += single.submit(fn, [item]).result()
                except BrokenProcessPool:
                    if on_death is None:
                        raise WorkerDied(f"a worker process died on {str(item)[:80]}") from None
                    out.append(on_death(item))
        return out

    pool = new_pool()
    pending: list = []  # (chunk, future), in input order
    it = iter(chunks)
    try:
        while True:
            while len(pending) < 2 * max(1, workers) + 2:
                chunk = next(it, None)
                if chunk is None:
                    break
                try:
                    pending.append((chunk, pool.submit(fn, chunk)))
                except BrokenProcessPool:
                    pending.append((chunk, None))
            if not pending:
                return
            chunk, future = pending.pop(0)
            try:
                if future is None:
                    raise BrokenProcessPool("pool broken before submission")
                yield future.result()
            except BrokenProcessPool:
                # the pool is gone: every chunk not yet collected is run again
                pool.shutdown(wait=False, cancel_futures=True)
                retry = [chunk] + [c for c, _ in pending]
                pending = []
                yield one_by_one(retry[0])
                pool = new_pool()
                pending = [(c, pool.submit(fn, c)) for c in retry[1:]]
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
