"""The dataset builder's work on Ray: a local Ray on this machine, or a cluster.

:func:`ray_mapper` gives a :class:`dt.utils.workers.ChunkMap`, the interface of the package's
local worker pool (``pool_map``): ordered results; a chunk whose worker dies is run again item
by item, and an item that fails again is replaced by ``on_death(item)``. ``build_dataset``
runs unchanged on it (``data/build_dataset.py --engine ray [--address auto|HOST:PORT]``), and
the work on a chunk is the same on both (``dt.utils.workers.run_chunk``).

How the work travels: the builder hands over an iterator of chunks, read and streamed on the
driver (the corpus is read as a stream; reading is cheap next to encoding and scoring). The
chunks are cut into bounded windows; each window becomes a Ray Dataset (``from_items``, one
block per chunk) whose blocks are encoded and scored by ``map_batches`` tasks, and whose
results come back in input order (``preserve_order``). The next window runs while one is
read (so that no CPU waits at a window's end). The driver holds at most two windows, so its
memory does not grow with the corpus; the same input and seed give the same rows as the
local engine, only shard boundaries could differ.

This deviates from reading the corpus with Ray Data's own readers on purpose: the builder
owns reading (formats, --exclude, the checks of measured values), and reading is cheap next
to the encoding and scoring that Ray spreads.

Failures: an exception in the work is caught in the task and the chunk is run again item by
item there; an item that raises again is replaced by ``on_death(item)`` (counted in the
dataset card like any rejection). A worker process that dies (RDKit crashing on a molecule)
fails the window's Dataset (Ray Data's tasks run with ``max_retries=0``, so that a molecule
that crashes every time cannot be retried for ever): the window's chunks not yet collected
run again as single Ray tasks, and the items of a chunk that crashed again each in their own
task; an item that crashes alone is replaced by ``on_death(item)``.

Chunks and results travel as pickled bytes between this process and Ray's workers (as Ray
itself moves Python objects); nothing a user hands over is unpickled.
"""

from __future__ import annotations

import logging
import os
import pickle
import queue
import socket
import sys
import threading
import uuid
import warnings
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from itertools import islice
from pathlib import Path
from typing import Any

from dt.data.corpus import BuildError
from dt.utils.workers import ChunkMap, WorkerDied, resolve, run_chunk

CONNECT_TIMEOUT_S = 5.0
"""How long joining a cluster may take to reach its address before a one-line error."""

CHUNKS_PER_BLOCK = 4
BLOCKS_PER_CPU = 8
MAX_WINDOW_CHUNKS = 8192
"""A window is BLOCKS_PER_CPU blocks per CPU of the cluster (at least 8 blocks, at most
MAX_WINDOW_CHUNKS chunks), each block CHUNKS_PER_BLOCK chunks and one Ray task: a Ray Data
task costs about 20-40 ms, so one per chunk would show; with several blocks per CPU the tail
of a window, where CPUs wait for its last blocks, is short. The driver holds at most two
windows (their inputs, and at most that many results waiting to be read)."""

_ROOT = Path(__file__).resolve().parents[2]  # the checkout: workers import this dt
_INITIALIZED: set[str] = set()  # in a worker process: the maps whose initializer ran here


class _ChunkTask:
    """The work of one map (``fn`` over chunks), as Ray runs it: ``initializer(*initargs)``
    once per worker process and map (``token``) before the first chunk; ``__call__`` is the
    ``map_batches`` function over a numpy batch of pickled chunks."""

    def __init__(self, fn: Callable[[list], list], initializer: Callable | None,
                 initargs: tuple, token: str):
        self.fn, self.initializer, self.initargs, self.token = fn, initializer, initargs, token

    def run(self, chunk: list) -> list:
        """fn(chunk); when it raises, fn of each item alone, with a ``Failed`` for an item
        that raises again (:func:`dt.utils.workers.run_chunk`)."""
        if self.token not in _INITIALIZED:
            if self.initializer is not None:
                self.initializer(*self.initargs)
            _INITIALIZED.add(self.token)
        return run_chunk(self.fn, chunk)

    def __call__(self, batch: dict) -> dict:
        import numpy as np

        results = [pickle.dumps(self.run(pickle.loads(x))) for x in batch["x"]]
        return {"i": batch["i"], "y": np.array(results, dtype=object)}


def _run_remote(task: _ChunkTask, chunk: list) -> list:
    return task.run(chunk)


def check_address(address: str) -> None:
    """Raise BuildError (one line) unless something answers on ``address`` (HOST:PORT, or
    ray://HOST:PORT for Ray Client) within CONNECT_TIMEOUT_S; "auto" is left to Ray."""
    if address == "auto":
        return
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise BuildError(f"bad --address {address!r}: give 'auto' or HOST:PORT (e.g. the "
                         "address `ray start --head` printed)")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S):
            pass
    except TimeoutError:
        raise BuildError(f"cannot reach a Ray cluster at {address}: no answer within "
                         f"{CONNECT_TIMEOUT_S:g} s (is `ray start --head` running there?)") from None
    except OSError as err:
        raise BuildError(f"cannot reach a Ray cluster at {address}: "
                         f"{err.strerror or err}") from None


@contextmanager
def _environ(name: str, value: str, replace: bool = False) -> Iterator[None]:
    """``os.environ[name] = value`` inside the block; unless ``replace``, only where the
    user has not set it."""
    old = os.environ.get(name)
    if old is not None and not replace:
        yield
        return
    os.environ[name] = value
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = old


@contextmanager
def _stderr_muted() -> Iterator[None]:
    """File descriptor 2 to /dev/null inside the block (C++ logging writes there directly)."""
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


@contextmanager
def ray_connection(address: str | None, cpus: int) -> Iterator[bool]:
    """Ray, ready for tasks: the running one of this process if any; else a cluster joined at
    ``address`` ("auto", HOST:PORT), or with ``address`` None a local Ray of ``cpus`` CPUs
    started here. Yields whether this call started it; only then is it shut down on exit.
    Raises BuildError (one line) when Ray is missing or the cluster cannot be reached."""
    try:
        import ray
    except ImportError:
        raise BuildError("--engine ray needs Ray: pip install -e \".[ray]\"") from None
    if ray.is_initialized():
        yield False
        return
    if address is not None:
        check_address(address)
    kwargs: dict[str, Any] = dict(logging_level=logging.ERROR, log_to_driver=False)
    try:
        if address is None:
            # A local Ray's workers inherit this environment: with the checkout on their path
            # they import this molDT, installed or not. (A runtime_env would do the same but
            # keep Ray from using the workers it starts in advance.) "local": a new Ray here,
            # even where RAY_ADDRESS or a `ray start` names another.
            path = os.pathsep.join(p for p in (str(_ROOT), os.environ.get("PYTHONPATH")) if p)
            with _environ("PYTHONPATH", path, replace=True):
                ray.init(address="local", num_cpus=cpus, include_dashboard=False, **kwargs)
        else:
            # Something may answer at the address without being Ray (a proxy): Ray then
            # retries once a second, 20 times by default, each with a warning from its C++
            # core on stderr. Fewer tries, and stderr kept for our one line.
            with _environ("RAY_gcs_server_port_wait_time_s", str(int(CONNECT_TIMEOUT_S))), \
                    _stderr_muted():
                ray.init(address=address, **kwargs)
    except Exception as err:  # ConnectionError, a version mismatch, an auth error, ...
        line = (str(err).strip().splitlines() or [type(err).__name__])[0]
        if address is None:
            raise BuildError(f"could not start a local Ray: {line}") from None
        if line.startswith("Failed to connect to Ray cluster"):
            line = (f"no Ray answered within about {CONNECT_TIMEOUT_S:g} s (is `ray start "
                    "--head` running there, and is this the address it printed?)")
        raise BuildError(f"could not join a Ray cluster at {address}: {line}") from None
    try:
        yield True
    finally:
        ray.shutdown()


def _window_chunks() -> int:
    import ray

    cpus = int(ray.cluster_resources().get("CPU", 1))
    return min(MAX_WINDOW_CHUNKS, CHUNKS_PER_BLOCK * BLOCKS_PER_CPU * max(1, cpus))


def _window_dataset(task: _ChunkTask, window: list[list]):
    """The Ray Dataset of ``task`` over ``window``: one row per chunk, CHUNKS_PER_BLOCK rows
    per block. Built in the driver's main thread, where the DataContext was set."""
    import ray

    ds = ray.data.from_items([{"i": i, "x": pickle.dumps(c)} for i, c in enumerate(window)],
                             override_num_blocks=-(-len(window) // CHUNKS_PER_BLOCK))
    # One task per block, one CPU each. No retries (Ray's default for a map task is to retry
    # a dead worker without end, and a molecule that crashes RDKit crashes it every time):
    # a crash is handled below. Passing max_retries through the remote arguments is the
    # only way Ray Data offers; they warn of a deprecation.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return ds.map_batches(task, batch_format="numpy", batch_size=None, num_cpus=1,
                              max_retries=0)


def _map_window(ds, task: _ChunkTask, window: list[list], on_death: Callable | None
                ) -> Iterator[list]:
    """The results of ``task`` on each chunk of ``window`` (``ds``, its Dataset), in order
    (see the module docstring for what happens when a worker dies)."""
    import ray

    done = 0
    try:
        for batch in ds.iter_batches(batch_size=None, batch_format="numpy"):
            for i, y in zip(batch["i"], batch["y"]):
                if int(i) != done:  # preserve_order is set; a wrong order would corrupt rows
                    raise RuntimeError(f"Ray returned chunk {int(i)} where {done} was due")
                yield resolve(pickle.loads(y), window[done], on_death)
                done += 1
    except ray.exceptions.RayError:
        pass  # a worker process died: the rest of the window is run again below
    if done < len(window):
        yield from _rerun(task, window[done:], on_death)


def _rerun(task: _ChunkTask, chunks: list[list], on_death: Callable | None) -> Iterator[list]:
    """Chunks run again as single Ray tasks after a worker died; a chunk whose task dies
    again runs one item per task, and an item whose task dies is ``on_death(item)``."""
    import ray

    remote = ray.remote(num_cpus=1, max_retries=0)(_run_remote)
    ref = ray.put(task)
    pending = [remote.remote(ref, c) for c in chunks]
    for chunk, future in zip(chunks, pending):
        try:
            yield resolve(ray.get(future), chunk, on_death)
            continue
        except ray.exceptions.RayError:
            pass
        out: list = []
        for item, item_future in [(x, remote.remote(ref, [x])) for x in chunk]:
            try:
                out += resolve(ray.get(item_future), [item], on_death)
            except ray.exceptions.RayError:
                if on_death is None:
                    raise WorkerDied(f"a worker process died on {str(item)[:80]}") from None
                out.append(on_death(item))
        yield out


def _ahead(results: Iterator[list], maxsize: int) -> Iterator[list]:
    """``results``, computed in a thread of their own as soon as this is called, read in
    order from a queue of at most ``maxsize`` (an exception is raised where it is read)."""
    q: queue.Queue = queue.Queue(maxsize)

    def produce() -> None:
        try:
            for r in results:
                q.put((True, r))
            q.put((True, _END))
        except BaseException as err:  # handed to the reader
            q.put((False, err))

    threading.Thread(target=produce, name="moldt-ray-window", daemon=True).start()

    def read() -> Iterator[list]:
        while True:
            ok, r = q.get()
            if not ok:
                raise r
            if r is _END:
                return
            yield r
    return read()


_END = object()


@contextmanager
def ray_mapper(address: str | None, workers: int, progress: bool = True
               ) -> Iterator[ChunkMap]:
    """A :class:`dt.utils.workers.ChunkMap` on Ray, as the local pool's, for the duration of
    the ``with`` block: Ray is joined at ``address`` ("auto", HOST:PORT) or, with
    None, started here with ``workers`` CPUs (and shut down at the end); the ``workers``
    argument of the map itself is ignored (a cluster uses all its CPUs). ``progress``: Ray
    Data's progress bars. Raises BuildError (one line) when Ray is missing or the cluster
    cannot be reached."""
    with ray_connection(address, workers):
        import ray

        ctx = ray.data.DataContext.get_current()
        ctx.execution_options.preserve_order = True  # the same rows as the local engine
        ctx.enable_progress_bars = progress
        ctx.print_on_execution_start = False
        ctx.enable_auto_log_stats = False
        ctx.verbose_stats_logs = False
        # Ray Data logs a dead worker's traceback at ERROR; here that is handled (the
        # window runs again), and the dead worker is counted in the dataset card.
        data_log = logging.getLogger("ray.data")
        level = data_log.level
        data_log.setLevel(logging.CRITICAL)

        def mapper(fn: Callable[[list], list], chunks: Iterable[list], workers: int = 0,
                   initializer: Callable | None = None, initargs: tuple = (),
                   on_death: Callable | None = None) -> Iterator[list]:
            task = _ChunkTask(fn, initializer, initargs, uuid.uuid4().hex)
            it = iter(chunks)
            size = _window_chunks()
            windows = iter(lambda: list(islice(it, size)), [])

            def start(window: list[list] | None) -> Iterator[list] | None:
                if window is None:
                    return None
                ds = _window_dataset(task, window)
                return _ahead(_map_window(ds, task, window, on_death), len(window))

            # The next window runs while this one's results are read: no CPU waits at a
            # window's end for its last blocks, nor for the next Dataset to start.
            current = start(next(windows, None))
            while current is not None:
                following = start(next(windows, None))
                yield from current
                current = following

        try:
            yield mapper
        finally:
            data_log.setLevel(level)
