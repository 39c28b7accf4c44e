"""Worker processes: chunking, and workers that die with the process that started them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from dt.utils.workers import chunked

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


def _gone(pid: int) -> bool:
    """True when ``pid`` no longer runs (absent, or a zombie nobody reaped yet)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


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
        assert not any(_gone(p) for p in pids)
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and not all(_gone(p) for p in pids):
        time.sleep(0.1)
    left = [p for p in pids if not _gone(p)]
    for p in left:  # never leave them behind, even when the test fails
        os.kill(p, signal.SIGKILL)
    assert not left, f"workers {left} outlived their killed parent"
