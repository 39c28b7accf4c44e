"""Worker processes: the package's one pool, and how work travels to other cores.

:class:`WorkerPool` is ``n`` persistent worker processes, one pipe each, that run
``fn(state, *task)``, for two kinds of caller:

- many small asynchronous batches (scoring during rollouts, ``dt.mdp.scorer``):
  :meth:`WorkerPool.submit` returns a :class:`Pending` at once, whose ``result()`` blocks; no
  thread stands between the caller and the pipes (it would cost a round trip per batch);
- an ordered, crash-tolerant map over chunks (dataset builds): :meth:`WorkerPool.map`, or
  :func:`pool_map` (a pool for one map). RDKit can crash a process on a pathological
  molecule: the worker is started again, the chunk it held runs again one item at a time, and
  an item that kills a worker again is replaced by ``on_death(item)``. Results keep the input
  order, so the output depends neither on the number of workers nor on scheduling.
  :class:`ChunkMap` is this map's interface, which ``dt.data.ray_engine`` also implements.

Every pool's workers die with the process that started them, however it ends, kill -9
included (:func:`die_with_parent`); number at most the cores available (:func:`available_cores`);
ignore Ctrl-C, which is the main process's to handle (closing the pool stops them, killing any
still busy after a short wait). Any pattern of submits and reads is free of deadlock, whatever
the sizes of tasks and results: a send that would wait on a worker reads that worker's
results meanwhile (the worker may be waiting for them to be read before it reads more tasks).
"""

from __future__ import annotations

import multiprocessing
import os
import select
import signal
import struct
import sys
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from itertools import islice
from multiprocessing.reduction import ForkingPickler
from typing import Any, Protocol


def chunked(items: Iterable, size: int) -> Iterator[list]:
    """Consecutive lists of ``size`` items (the last one shorter). ValueError for a size
    below 1 (it would end the stream at once, as if it were empty)."""
    if size < 1:
        raise ValueError(f"chunk size must be at least 1, got {size}")
    it = iter(items)
    while chunk := list(islice(it, size)):
        yield chunk


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


class WorkerError(RuntimeError):
    """A worker process died, or a task raised in it."""


class WorkerDied(RuntimeError):
    """A worker process died on one item (RDKit crashed on a molecule, say), or the work
    raised on it, and the map was given no ``on_death`` to stand in for its result."""


# -- dying with the parent ----------------------------------------------------------------------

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


# -- a chunk's work, the same on every engine ---------------------------------------------------


class Failed:
    """Stands in a chunk's results for item ``index``, on which the work raised ``message``."""

    def __init__(self, index: int, message: str):
        self.index, self.message = index, message


def run_chunk(fn: Callable[[list], list], chunk: list) -> list:
    """``fn(chunk)``; when it raises, ``fn`` of each item alone, with a :class:`Failed` for an
    item that raises again (so that one bad item costs only itself)."""
    try:
        return fn(chunk)
    except Exception:
        out: list = []
        for i, item in enumerate(chunk):
            try:
                out += fn([item])
            except Exception as err:  # resolved by the caller, like a crash
                out.append(Failed(i, f"{type(err).__name__}: {err}"))
        return out


def resolve(results: list, chunk: list, on_death: Callable | None) -> list:
    """A chunk's results with every :class:`Failed` replaced by ``on_death`` of its item
    (WorkerDied without ``on_death``)."""
    out = []
    for r in results:
        if isinstance(r, Failed):
            if on_death is None:
                raise WorkerDied(f"the work failed on {str(chunk[r.index])[:80]}: {r.message}")
            r = on_death(chunk[r.index])
        out.append(r)
    return out


class ChunkMap(Protocol):
    """An ordered map over chunks: ``fn(chunk)`` (a list of one result per item) for each
    chunk, yielded in input order; ``initializer(*initargs)`` runs once in each worker first.
    A worker that dies, or work that raises, costs only the items it was on: each is replaced
    by ``on_death(item)`` (WorkerDied without it). ``workers``: processes to use (0: this
    process; an engine on a cluster may use all of the cluster's instead)."""

    def __call__(self, fn: Callable[[list], list], chunks: Iterable[list], workers: int,
                 initializer: Callable | None = None, initargs: tuple = (),
                 on_death: Callable | None = None) -> Iterator[list]: ...


def pool_map(fn: Callable[[list], list], chunks: Iterable[list], workers: int,
             initializer: Callable | None = None, initargs: tuple = (),
             on_death: Callable | None = None) -> Iterator[list]:
    """The local :class:`ChunkMap`: ``workers`` worker processes of a :class:`WorkerPool`
    started for this map and stopped at its end (or when the iterator is dropped, or on
    Ctrl-C). ``workers=0`` runs everything in this process (no protection from a crash).
    Chunks are read ahead at most ``2 * workers + 2`` at a time."""
    if workers <= 0:
        if initializer is not None:
            initializer(*initargs)
        for chunk in chunks:
            yield resolve(run_chunk(fn, chunk), chunk, on_death)
        return
    pool = WorkerPool(workers, _chunk_task, fn, initializer=initializer, initargs=initargs)
    try:
        yield from pool.map(chunks, on_death)
    except BaseException:  # Ctrl-C, an error, or the map dropped early: no answer is wanted
        pool.close(wait=0.2)
        raise
    pool.close()


def _chunk_task(fn: Callable[[list], list], chunk: list) -> list:
    return run_chunk(fn, chunk)


# -- the pool -----------------------------------------------------------------------------------


def _serve(conn: Any, fn: Callable, state: Any, parent: int | None = None,
           parent_main_thread: int | None = None, initializer: Callable | None = None,
           initargs: tuple = ()) -> None:
    """A worker: ``initializer(*initargs)``, then a task tuple in, ("ok", fn(state, *task))
    or ("error", message) out, in order, until None or the pipe closes (the main process
    closed it, or died). With ``parent``, the worker also dies with that process
    (:func:`die_with_parent`), even mid-task."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    if parent is not None:
        die_with_parent(parent, parent_main_thread)
    failed = None
    if initializer is not None:
        try:
            initializer(*initargs)
        except Exception as err:  # every task answers it: the caller raises it
            failed = ("init", f"{type(err).__name__}: {err}")
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        if failed is not None:
            answer = failed
        else:
            try:
                answer = ("ok", fn(state, *task))
            except Exception as err:  # report, keep serving: the caller decides what to do
                answer = ("error", f"{type(err).__name__}: {err}")
        try:
            conn.send(answer)
        except OSError:  # the main process closed the pipe (it no longer wants the answer)
            return
        except Exception as err:  # a result that cannot be pickled (nothing was written)
            conn.send(("error", f"{type(err).__name__}: {err}"))


def _frame(obj: Any) -> list:
    """``obj`` as ``Connection.send`` writes it: a length header, then the pickle."""
    data = ForkingPickler.dumps(obj)
    n = len(data)
    if n > 0x7FFFFFFF:
        return [struct.pack("!i", -1) + struct.pack("!Q", n), data]
    if n > 16384:
        return [struct.pack("!i", n), data]
    return [struct.pack("!i", n) + bytes(data)]


# Sockets (Linux, macOS): sends are non-blocking writes that read results while the pipe is
# full. Elsewhere (Windows' named pipes) a plain blocking send.
_NONBLOCKING = hasattr(os, "set_blocking") and sys.platform != "win32"

_LIVE: weakref.WeakSet[WorkerPool] = weakref.WeakSet()  # pools of this process
_FORK_HOOK: list[bool] = []  # installed once, by the first pool (not at import)


def _close_inherited_ends() -> None:
    """After any fork, in the child: close its copies of the parent's ends of every pool's
    pipes. A worker sees its parent gone (or its pool dropped) only when every copy of that end
    is closed, and a copy held by another worker, or by any other forked child, would keep it
    waiting for ever."""
    for pool in list(_LIVE):
        for conn in pool.conns:
            if conn is None:
                continue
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
    """``n`` persistent worker processes (at most :func:`available_cores`) that run
    ``fn(state, *task)``; ``state`` is given to each worker once, at start, and
    ``initializer(*initargs)`` runs in each before its first task. ``error`` is the exception
    class raised on failure, ``what`` names the workers in its messages and ``hint`` ends
    them. Tasks go round robin; each worker answers its own in order.

    After a failure while talking to the workers (a dead worker, or Ctrl-C mid-message) a
    caller of :meth:`submit` should close the pool and start another; :meth:`map` instead
    starts a dead worker again itself. Dropping the pool closes the pipes, and the workers
    exit; the death of this process ends them too, even mid-task (:func:`die_with_parent`)."""

    def __init__(self, n: int, fn: Callable, state: Any, error: type[Exception] = WorkerError,
                 what: str = "worker", hint: str = "", initializer: Callable | None = None,
                 initargs: tuple = ()):
        if not _FORK_HOOK and hasattr(os, "register_at_fork"):  # POSIX
            os.register_at_fork(after_in_child=_close_inherited_ends)
            _FORK_HOOK.append(True)
        n = max(1, min(int(n), available_cores()))
        self.error, self.what, self.hint = error, what, hint
        self._target = (fn, state, initializer, initargs)
        # Linux: fork, so workers start in milliseconds and inherit ``state`` (scoring workers
        # never touch torch, so its thread pools do not matter to them). Elsewhere the
        # platform's default (spawn on macOS and Windows, where fork is unsafe or missing).
        self._ctx = multiprocessing.get_context("fork" if sys.platform.startswith("linux")
                                                else None)
        self.conns: list[Any] = [None] * n
        self.procs: list[Any] = [None] * n
        self.sent = [0] * n
        self.received = [0] * n  # tickets below this were read, or lost with their worker
        self.done: dict[tuple[int, int], Any] = {}
        self.dead: set[int] = set()  # workers that died (until started again)
        self.turn = 0
        self.closed = False
        _LIVE.add(self)  # before the first fork: its children must close our ends
        try:
            for i in range(n):
                self._start(i)
        except BaseException:
            self.close()
            raise

    @property
    def size(self) -> int:
        return len(self.sent)

    def submit(self, *task: Any) -> Pending:
        """Queue ``task`` on the next worker, round robin; returns at once."""
        self._check_open()
        i = self.turn
        self.turn = (i + 1) % self.size
        ticket = self._send(i, task)
        if i in self.dead:
            raise self._died()
        return Pending(self, ticket)

    def result(self, ticket: tuple[int, int]) -> Any:
        """The value of a submitted task; blocks until its worker has sent it."""
        while ticket not in self.done:
            self._check_open()
            if self._lost(ticket):  # with its worker (or read already)
                raise self._died()
            self._receive(ticket[0])
        status, value = self.done.pop(ticket)
        if status == "init":
            raise self.error(f"a {self.what} process failed to start: {value}")
        if status != "ok":
            raise self.error(f"a task failed in a {self.what} process: {value}")
        return value

    def map(self, chunks: Iterable[list], on_death: Callable | None = None,
            ahead: int | None = None) -> Iterator[list]:
        """The pool's ``fn`` (a :func:`run_chunk` of a chunk function, as :func:`pool_map`
        makes) over ``chunks``, in order, at most ``ahead`` (default ``2 * size + 2``) in
        flight. A worker that dies is started again: the chunk it died on runs again one item
        at a time, each item that kills it again is replaced by ``on_death(item)``
        (WorkerDied without it), and its other chunks run again whole."""
        ahead = ahead or 2 * self.size + 2
        pending: deque[list] = deque()  # [chunk, ticket], in input order
        it = iter(chunks)
        while True:
            while len(pending) < ahead:
                chunk = next(it, None)
                if chunk is None:
                    break
                pending.append([chunk, self._next_send((chunk,))])
            if not pending:
                return
            chunk, ticket = pending.popleft()
            try:
                yield resolve(self.result(ticket), chunk, on_death)
                continue
            except self.error:
                i = ticket[0]
                if i not in self.dead:  # a task failed as a whole, or the initializer did
                    raise
            self._restart(i)
            # The chunk it died on first, item by item, with nothing else queued on the new
            # worker (a death is then the item's); then the other chunks it lost, whole.
            out = self._one_by_one(i, chunk, on_death)
            for entry in pending:
                if self._lost(entry[1]):
                    entry[1] = self._next_send((entry[0],))
            yield out

    def close(self, wait: float = 2.0) -> None:
        """Stop the workers: close the pipes (an idle worker ends at once, a busy one when it
        has finished its task), give them ``wait`` seconds in all, then kill the rest."""
        self.closed = True
        for conn in self.conns:
            if conn is not None:
                conn.close()
        deadline = time.monotonic() + wait
        for proc in self.procs:
            if proc is None:
                continue
            proc.join(timeout=max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()
                proc.join()
        self.conns, self.procs = [], []

    # -- internals ---------------------------------------------------------------------------

    def _start(self, i: int) -> None:
        """Start worker ``i`` (again)."""
        fn, state, initializer, initargs = self._target
        parent, child = self._ctx.Pipe()
        self.conns[i] = parent  # before the fork: the child closes its copy (_close_inherited_ends)
        proc = self._ctx.Process(target=_serve, daemon=True,
                                 args=(child, fn, state, os.getpid(),
                                       threading.main_thread().ident, initializer, initargs))
        try:
            proc.start()
        except OSError as err:  # out of processes or memory
            parent.close()
            self.conns[i] = None
            raise self.error(f"could not start {self.what} processes: {err}{self.hint}") from None
        finally:
            child.close()  # the worker holds it: its death closes the pipe, we notice
        self.procs[i] = proc
        self.dead.discard(i)

    def _restart(self, i: int) -> None:
        """Replace dead worker ``i`` by a new one."""
        old_conn, old_proc = self.conns[i], self.procs[i]
        old_conn.close()
        old_proc.join(timeout=1.0)
        if old_proc.is_alive():
            old_proc.kill()
            old_proc.join()
        self._start(i)

    def _next_send(self, task: tuple) -> tuple[int, int]:
        i = self.turn
        self.turn = (i + 1) % self.size
        return self._send(i, task)

    def _send(self, i: int, task: tuple) -> tuple[int, int]:
        """Send ``task`` to worker ``i``; its ticket. A dead worker's ticket is lost at once."""
        ticket = (i, self.sent[i])
        self.sent[i] += 1
        if i in self.dead:
            self.received[i] = self.sent[i]
            return ticket
        try:
            if _NONBLOCKING:
                self._write(i, _frame(task))
            else:
                self.conns[i].send(task)
        except OSError:
            self._mark_dead(i)
        return ticket

    def _write(self, i: int, parts: list) -> None:
        """Write a framed message to worker ``i`` without ever waiting on it for good: while
        its pipe is full, read the results it is sending (it may be waiting for those to be
        read before it reads another task), and keep them for :meth:`result`."""
        fd = self.conns[i].fileno()
        os.set_blocking(fd, False)
        try:
            for part in parts:
                view = memoryview(part)
                while view:
                    try:
                        view = view[os.write(fd, view):]
                        continue
                    except BlockingIOError:
                        pass
                    readable, _, _ = select.select([fd], [fd], [])
                    if readable:
                        os.set_blocking(fd, True)
                        if not self._receive(i):
                            raise BrokenPipeError(f"worker {i} died")
                        os.set_blocking(fd, False)
        finally:
            if not self.conns[i].closed:
                os.set_blocking(fd, True)

    def _one_by_one(self, i: int, chunk: list, on_death: Callable | None) -> list:
        """``chunk`` on worker ``i``, one item at a time, after a worker died on it."""
        out = []
        for item in chunk:
            try:
                out += resolve(self.result(self._send(i, ([item],))), [item], on_death)
                continue
            except self.error:
                if i not in self.dead:
                    raise
            self._restart(i)
            if on_death is None:
                raise WorkerDied(f"a {self.what} process died on {str(item)[:80]}") from None
            out.append(on_death(item))
        return out

    def _lost(self, ticket: tuple[int, int]) -> bool:
        """True for a ticket whose worker died before its result was read."""
        return ticket not in self.done and ticket[1] < self.received[ticket[0]]

    def _mark_dead(self, i: int) -> None:
        self.dead.add(i)
        self.received[i] = self.sent[i]  # every ticket still unread on it is lost

    def _check_open(self) -> None:
        if self.closed:
            raise self.error(f"the {self.what} processes were stopped (closed, or after a "
                             "failure) before these results were read")

    def _receive(self, i: int) -> bool:
        """Read worker ``i``'s next answer into ``done``; False when the worker is dead."""
        try:
            answer = self.conns[i].recv()
        except (EOFError, OSError):
            self._mark_dead(i)
            return False
        self.done[(i, self.received[i])] = answer
        self.received[i] += 1
        return True

    def _died(self) -> Exception:
        return self.error(f"a {self.what} process died{self.hint}")
