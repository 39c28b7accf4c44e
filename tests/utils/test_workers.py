"""Worker processes: chunking, and workers that die with the process that started them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from dt.utils.workers import chunked
from tests.processes import assert_gone, gone

ROOT = Path(__file__).resolve().parents[2]


def test_chunked_rejects_a_size_below_one():
    assert list(chunked(range(5), 2)) == [[0, 1], [2, 3], [4]]
    for size in (0, -1):
        with pytest.raises(ValueError, match="chunk size must be at least 1"):
            list(chunked(range(5), size))


# A build-like pool in a process of its own: it prints its workers' pids once they have work
# queued and done, then waits, leaving them blocked on the pool's pipe (as a build's are while
# the main process writes shards). From a thread, the kernel's parent-death signal does not
# apply (it follows the forking thread), so the watchdog alone must end the workers.
_POOL = """
import multiprocessing, os, sys, threading, time
from dt.utils.workers import WorkerPool, pool_map

def pid_of(chunk):
    return [os.getpid() for _ in chunk]

def pool_state(state, x):
    return os.getpid()

def run():
    if sys.argv[1] == "pool_map":
        results = pool_map(pid_of, ([i] for i in range(10**9)), 2)
        for _ in range(8):
            next(results)
        pids = [p.pid for p in multiprocessing.active_children()]
    else:
        pool = WorkerPool(2, pool_state, None)
        pids = [pool.submit(i).result() for i in range(2)]
    print(" ".join(map(str, pids)), flush=True)
    time.sleep(600)

if sys.argv[2] == "thread":
    worker_thread = threading.Thread(target=run)
    worker_thread.start()
    worker_thread.join()
else:
    run()
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("kind", ["pool_map", "WorkerPool"])
@pytest.mark.parametrize("started_from", ["main", "thread"])
def test_workers_die_with_a_killed_parent(kind, started_from):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    parent = subprocess.Popen([sys.executable, "-c", textwrap.dedent(_POOL), kind, started_from],
                              stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    try:
        pids = [int(p) for p in parent.stdout.readline().split()]
        assert len(pids) >= 1 and parent.pid not in pids
        assert not any(gone(p) for p in pids)
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    assert_gone(pids, "their killed parent")


# -- the pool's map: order, failures, worker counts ------------------------------------------

_STATE: dict = {}


def _init(offset):
    _STATE["offset"] = offset


def _add_offset(chunk):
    """Items plus the initializer's offset; raises on "bad", dies (as RDKit would) on "die"."""
    out = []
    for x in chunk:
        if x == "die":
            os._exit(1)
        if x == "bad":
            raise ValueError("a bad item")
        out.append(x + _STATE["offset"])
    return out


@pytest.mark.parametrize("workers", [0, 1, 2])
def test_pool_map_is_ordered_and_the_same_for_any_worker_count(workers):
    from dt.utils.workers import pool_map

    chunks = list(chunked(range(200), 7))
    out = list(pool_map(_add_offset, chunks, workers, _init, (1000,)))
    assert out == [[x + 1000 for x in c] for c in chunks]


@pytest.mark.parametrize("workers", [0, 1, 2])
def test_an_item_that_raises_costs_only_itself(workers):
    from dt.utils.workers import WorkerDied, pool_map

    chunks = [[1, 2], [3, "bad", 4], [5]]
    out = list(pool_map(_add_offset, chunks, workers, _init, (10,),
                        on_death=lambda item: f"lost:{item}"))
    assert out == [[11, 12], [13, "lost:bad", 14], [15]]
    with pytest.raises(WorkerDied, match="failed on bad: ValueError: a bad item"):
        list(pool_map(_add_offset, chunks, workers, _init, (10,)))


@pytest.mark.parametrize("workers", [1, 2])
def test_a_dead_worker_is_started_again_and_its_other_chunks_rerun(workers):
    from dt.utils.workers import WorkerPool, _chunk_task

    chunks = [[i, i + 1] for i in range(0, 40, 2)]
    chunks[3] = [6, "die", 7]
    chunks[11] = ["die"]
    pool = WorkerPool(workers, _chunk_task, _add_offset, initializer=_init, initargs=(0,))
    try:
        first = [p.pid for p in pool.procs]
        out = list(pool.map(iter(chunks), on_death=lambda item: None))
        assert [p.pid for p in pool.procs] != first and len(pool.procs) == workers
    finally:
        pool.close()
    assert out == [[None if x == "die" else x for x in c] for c in chunks]


def _failing_init():
    raise RuntimeError("no model here")


def test_a_failing_initializer_is_raised_not_counted_as_lost_items():
    from dt.utils.workers import WorkerError, pool_map

    with pytest.raises(WorkerError, match="failed to start: RuntimeError: no model here"):
        list(pool_map(_add_offset, [[1], [2]], 1, _failing_init, (),
                      on_death=lambda item: None))


# Ctrl-C of a process mapping over a long stream: SIGINT to its whole process group, as a
# terminal sends it. The main process stops with KeyboardInterrupt and its workers (which
# ignore SIGINT) end with the pool.
_CTRL_C = """
import os, sys, time
from dt.utils.workers import pool_map

def slow(chunk):
    time.sleep(0.05)
    return [os.getpid() for _ in chunk]

pids = set()
try:
    for out in pool_map(slow, ([i] for i in range(10**9)), 2):
        pids.update(out)
        if len(pids) == 2 and not sys.argv[1:]:
            print(" ".join(map(str, sorted(pids))), flush=True)
            sys.argv.append("printed")
except KeyboardInterrupt:
    print("interrupted", flush=True)
    sys.exit(130)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_ctrl_c_stops_a_map_and_its_workers():
    from dt.utils.workers import available_cores

    if available_cores() < 2:
        pytest.skip("needs 2 cores for 2 workers")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(_CTRL_C)],
                            stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT,
                            start_new_session=True)
    try:
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert len(pids) == 2
        os.killpg(proc.pid, signal.SIGINT)
        rest, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130 and "interrupted" in rest
    assert_gone(pids, "an interrupted map", timeout=2)


# Tasks and results far larger than a pipe's buffers, many sent before any is read: a worker
# answers its tasks in order and cannot read the next one while its answer waits to be read,
# so a plain blocking send would leave both processes waiting on each other for ever.
_BIG = """
from dt.utils.workers import WorkerPool

def echo(state, blob):
    return blob * 2

pool = WorkerPool(2, echo, None)
blobs = [bytes([i]) * 1_500_000 for i in range(8)]
pending = [pool.submit(b) for b in blobs]
assert all(p.result() == b * 2 for p, b in zip(reversed(pending), reversed(blobs)))
pool.close()
print("ok")
"""


def test_big_tasks_and_results_never_deadlock():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", _BIG], capture_output=True, text=True, env=env,
                         cwd=ROOT, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
