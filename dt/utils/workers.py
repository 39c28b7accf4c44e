"""Worker processes: how work travels to other cores, behind small Future-like interfaces.

- :func:`pool_map`: an ordered, crash-tolerant map over chunks (dataset builds). RDKit can
  crash a process on a pathological molecule; the build goes on and its output does not
  depend on scheduling.
- :class:`WorkerPool`: persistent workers, one pipe each, for many small batches (scoring
  during rollouts); :meth:`WorkerPool.submit` returns a :class:`Pending` with ``result()``.

Workers of both die with the process that started them, however it ends (kill -9 included):
an orphan blocked on a pipe would otherwise hold its memory for ever (:func:`die_with_parent`).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Iterator
from itertools import islice
from typing import Any


def chunked(items: Iterable, size: int) -> Iterator[list]:
    """Consecutive lists of ``size`` items (the last one shorter). ValueError for a size
    below 1 (it would end the stream at once, as if it were empty)."""
    if size < 1:
        raise ValueError(f"chunk size must be at least 1, got {size}")
    it = iter(items)
    while chunk := list(islice(it, size)):
        yield chunk


class WorkerDied(RuntimeError):
    """A worker process died on one item (RDKit crashed on a molecule, say)."""


PARENT_POLL_S = 0.5  # how often a worker's watchdog looks for its parent
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent: int, parent_main_thread: int | None = None) -> None:
    """In a worker process: make it end when ``parent`` (the pid of the process that
    started it) dies, however that dies. Two ways, because neither covers every case:

    - Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, immediate even while the worker is busy in
      C code that holds the GIL. The kernel ties it to the parent *thread* that forked the
      worker, so it is set only when that was the parent's main thread (whose end is the
      process's end): ``parent_main_thread`` is that thread's ident, which a forked child
      keeps as its own.
    - Everywhere: a daemon thread that exits the worker once its parent pid changes (the
      orphan is re-parented), within :data:`PARENT_POLL_S` seconds.

    Exits at once if the parent is already gone."""
    if os.getppid() != parent:
        os._exit(1)
    if sys.platform.startswith("linux") and parent_main_thread == threading.get_ident():
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # no libc prctl: the watchdog alone
            pass
        if os.getppid() != parent:  # it died between the check above and prctl
            os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent,), name="parent-watchdog",
                     daemon=True).start()


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_S)
    os._exit(1)  # the whole worker, whatever its main thread is doing


def _start_pool_worker(parent: int, parent_main_thread: int, initializer: Callable | None,
                       initargs: tuple) -> None:
    """A ``pool_map`` worker's initializer: tie it to its parent, then the caller's."""
    die_with_parent(parent, parent_main_thread)
    if initializer is not None:
        initializer(*initargs)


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
        return ProcessPoolExecutor(max(1, workers), mp_context=ctx,
                                   initializer=_start_pool_worker,
                                   initargs=(os.getpid(), threading.main_thread().ident,
                                             initializer, initargs))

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


# -- persistent workers, one pipe each ---------------------------------------------------------
#
# For work that comes in many small batches (a rollout scores a few dozen molecules per step),
# the feeder and result threads of ``multiprocessing`` and ``concurrent.futures`` pools cost a
# round trip per batch that shows (BENCHMARKS.md, "Generation throughput"). Here each worker
# has its own pipe, tasks go round robin, and results come back in order on each pipe.

_DRAIN_ROWS = 1024  # rows in flight on one worker above which its results are read first


class WorkerError(RuntimeError):
    """A worker process died, or a task raised in it."""


def _serve(conn: Any, fn: Callable, state: Any, parent: int | None = None,
           parent_main_thread: int | None = None) -> None:
    """A worker's loop: a task tuple in, ("ok", fn(state, *task)) or ("error", message) out,
    until None or the pipe closes (the main process closed it, or died). With ``parent``, the
    worker also dies with that process (:func:`die_with_parent`), even mid-task."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    if parent is not None:
        die_with_parent(parent, parent_main_thread)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        try:
            answer = ("ok", fn(state, *task))
        except Exception as err:  # report, keep serving: the caller decides what to do
            answer = ("error", f"{type(err).__name__}: {err}")
        try:
            conn.send(answer)
        except OSError:  # the main process closed the pipe (it no longer wants the answer)
            return


_LIVE: weakref.WeakSet[WorkerPool] = weakref.WeakSet()  # pools of this process
_FORK_HOOK: list[bool] = []  # installed once, by the first pool (not at import)


def _close_inherited_ends() -> None:
    """After any fork, in the child: close its copies of the parent's ends of every pool's
    pipes. A worker sees its parent gone (or its pool dropped) only when every copy of that end
    is closed, and a copy held by another worker, or by any other forked child (a dataset
    build's pool), would keep it waiting for ever."""
    for pool in list(_LIVE):
        for conn in pool.conns:
            try:
                conn.close()
            except OSError:
                pass
        pool.conns, pool.procs = [], []  # not this process's to use or stop


class Pending:
    """The Future-like result of :meth:`WorkerPool.submit`."""

    def __init__(self, pool: WorkerPool, ticket: tuple[int, int]):
        self.pool, self._ticket = pool, ticket

    def done(self) -> bool:
        """True once the result has been read from its worker."""
        return self._ticket in self.pool.done

    def result(self) -> Any:
        """The task's value; blocks until its worker has sent it. Raises the pool's error
        class if the worker died or the task failed, or if the pool was closed first."""
        return self.pool.result(self._ticket)


class WorkerPool:
    """``n`` persistent worker processes that run ``fn(state, *task)``; ``state`` is given to
    each worker once, at start; ``error`` is the exception class raised on failure, ``what``
    names the workers in its messages and ``hint`` ends them. Any exception while talking to
    them (a dead worker, or Ctrl-C mid-message) leaves the pool unusable: close it and start
    another. Dropping the pool closes the pipes, and the workers exit; the death of this
    process ends them too, even mid-task (:func:`die_with_parent`)."""

    def __init__(self, n: int, fn: Callable, state: Any, error: type[Exception] = WorkerError,
                 what: str = "worker", hint: str = ""):
        if not _FORK_HOOK and hasattr(os, "register_at_fork"):  # POSIX
            os.register_at_fork(after_in_child=_close_inherited_ends)
            _FORK_HOOK.append(True)
        self.error, self.what, self.hint = error, what, hint
        # Linux: fork, so workers start in milliseconds and inherit ``state`` (scoring workers
        # never touch torch, so its thread pools do not matter to them). Elsewhere the
        # platform's default (spawn on macOS and Windows, where fork is unsafe or missing).
        fork = sys.platform.startswith("linux")
        ctx = multiprocessing.get_context("fork" if fork else None)
        self.conns: list[Any] = []
        self.procs: list[Any] = []
        self.closed = False
        _LIVE.add(self)  # before the first fork: its children must close our ends
        try:
            for _ in range(n):
                parent, child = ctx.Pipe()
                self.conns.append(parent)
                proc = ctx.Process(target=_serve, daemon=True,
                                   args=(child, fn, state, os.getpid(),
                                         threading.main_thread().ident))
                try:
                    proc.start()
                finally:
                    child.close()  # the worker holds it: its death closes the pipe, we notice
                self.procs.append(proc)
        except OSError as err:  # out of processes or memory
            self.close()
            raise error(f"could not start {n} {what} processes: {err}{hint}") from None
        self.sent = [0] * n
        self.received = [0] * n
        self.rows: list[dict[int, int]] = [{} for _ in range(n)]  # worker -> {seq: rows}
        self.done: dict[tuple[int, int], Any] = {}
        self.turn = 0

    @property
    def size(self) -> int:
        return len(self.sent)

    def submit(self, *task: Any, rows: int = 1) -> Pending:
        """Queue ``task`` on the next worker, round robin; ``rows`` is the size of its result,
        so that a worker holding many rows in flight has them read before it is sent more (a
        result must never wait on a full pipe while we wait on the worker)."""
        self._check_open()
        i = self.turn
        self.turn = (i + 1) % len(self.conns)
        if sum(self.rows[i].values()) > _DRAIN_ROWS:
            while self.received[i] < self.sent[i]:
                self._receive(i)
        try:
            self.conns[i].send(task)
        except OSError:
            raise self._died() from None
        ticket = (i, self.sent[i])
        self.rows[i][self.sent[i]] = rows
        self.sent[i] += 1
        return Pending(self, ticket)

    def result(self, ticket: tuple[int, int]) -> Any:
        """The value of a submitted task; blocks until its worker has sent it."""
        while ticket not in self.done:
            self._check_open()
            self._receive(ticket[0])
        return self.done.pop(ticket)

    def close(self, wait: float = 2.0) -> None:
        """Stop the workers: ask each to end, close the pipes, give them ``wait`` seconds in
        all (a worker finishing a task nobody needs any more), then terminate the rest."""
        self.closed = True
        for conn in self.conns:
            try:
                conn.send(None)
            except (OSError, ValueError):  # the worker is gone, or the pipe closed already
                pass
            conn.close()
        deadline = time.monotonic() + wait
        for proc in self.procs:
            proc.join(timeout=max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.terminate()
                proc.join()
        self.conns, self.procs = [], []

    def _check_open(self) -> None:
        if self.closed:
            raise self.error(f"the {self.what} processes were stopped (closed, or after a "
                             "failure) before these results were read")

    def _receive(self, i: int) -> None:
        try:
            status, value = self.conns[i].recv()
        except (EOFError, OSError):
            raise self._died() from None
        seq = self.received[i]
        self.received[i] += 1
        self.rows[i].pop(seq, None)
        if status != "ok":
            raise self.error(f"a task failed in a {self.what} process: {value}")
        self.done[(i, seq)] = value

    def _died(self) -> Exception:
        return self.error(f"a {self.what} process died{self.hint}")
