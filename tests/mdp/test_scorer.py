"""The cached, parallel scorer: known values, cache semantics, workers and asynchronous submits."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from dt.chem.molecules import canonical_smiles, to_mol
from dt.mdp.objectives import ObjectiveSet
from dt.mdp.scorer import Scorer, ScoringError, _score_task
from dt.utils.workers import WorkerPool, available_cores

from tests.mdp.test_objectives import ASPIRIN, CAFFEINE, DRUGS

# enough distinct molecules (>= 256) for a synchronous batch to use the workers
MANY = ["C" * n + suffix for n in range(1, 60) for suffix in ("O", "N", "c1ccccc1", "C(=O)O", "")]


def _mols(smiles: list[str]) -> tuple[list, list[str]]:
    keys = [canonical_smiles(s) for s in smiles]
    return [to_mol(k) for k in keys], keys


def test_scorer_shapes_nan_and_cache():
    scorer = Scorer(ObjectiveSet.parse("qed,logp"))
    smiles = [ASPIRIN, "not a smiles", CAFFEINE, "", "OC(=O)c1ccccc1OC(C)=O"]  # last: aspirin
    out = scorer.score(smiles)
    assert out.shape == (5, 2) and out.dtype == np.float64
    assert np.isnan(out[1]).all() and np.isnan(out[3]).all()
    np.testing.assert_array_equal(out[0], out[4])
    assert out[0, 1] == pytest.approx(1.3101)  # Crippen logP of aspirin
    assert (scorer.hits, scorer.misses) == (1, 2)  # the second aspirin is served from the batch
    again = scorer.score(smiles)
    np.testing.assert_array_equal(again, out)
    assert (scorer.hits, scorer.misses) == (4, 2)


def test_score_canonical_and_score_mols_agree():
    objs = ObjectiveSet.parse("qed,logp,rings")
    mols, keys = _mols(DRUGS)
    a = Scorer(objs).score(DRUGS)
    b = Scorer(objs).score_canonical(keys)
    c = Scorer(objs).score_mols(mols, keys)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    with pytest.raises(ValueError, match="2 mols but 1 keys"):
        Scorer(objs).score_mols(mols[:2], keys[:1])


def test_scorer_cache_is_bounded():
    scorer = Scorer(ObjectiveSet.parse("mw"), cache_size=3)
    scorer.score(["C", "CC", "CCC", "CCCC"])
    assert len(scorer._cache) == 3
    scorer.score(["C"])  # evicted first, so a miss again
    assert scorer.misses == 5


def test_parallel_matches_serial():
    smiles = MANY + DRUGS
    assert len(set(smiles)) >= 256
    objs = ObjectiveSet.parse("qed,logp,tpsa")
    serial = Scorer(objs).score(smiles)
    with Scorer(objs, workers=2) as par:
        parallel = par.score(smiles)
        assert par._pool is not None  # enough misses to use the workers
    assert par._pool is None
    np.testing.assert_array_equal(serial, parallel)


@pytest.mark.parametrize("workers", [1, 2])
def test_submit_in_workers_matches_in_process(workers):
    objs = ObjectiveSet.parse("qed,sa,tpsa")
    mols, keys = _mols(DRUGS + MANY[:40])
    here = Scorer(objs).submit(mols, keys).result()
    with Scorer(objs, workers=workers) as scorer:
        pending = scorer.submit(mols, keys)
        assert scorer._pool is not None  # even a small batch goes to the workers
        np.testing.assert_array_equal(pending.result(), here)  # bit-identical
        assert scorer.misses == len(set(keys))
        np.testing.assert_array_equal(scorer.score_mols(mols, keys), here)  # now cached
        assert scorer.misses == len(set(keys))


def test_a_key_in_flight_is_scored_once():
    objs = ObjectiveSet.parse("qed")
    mols, keys = _mols(DRUGS)
    with Scorer(objs, workers=1) as scorer:
        first = scorer.submit(mols[:4], keys[:4])
        second = scorer.submit(mols[2:], keys[2:])  # keys 2 and 3 are still being scored
        assert scorer.misses == len(DRUGS) and scorer.hits == 2
        b = second.result()  # resolving the later one first must work too
        a = first.result()
    np.testing.assert_array_equal(a[2:], b[:2])
    np.testing.assert_array_equal(np.concatenate([a, b[2:]]), Scorer(objs).score(DRUGS))
    assert not scorer._inflight


def test_none_rows_are_nan_and_not_sent():
    objs = ObjectiveSet.parse("mw")
    mols, keys = _mols([ASPIRIN])
    with Scorer(objs, workers=1) as scorer:
        out = scorer.submit([None, mols[0], mols[0]], [None, keys[0], None]).result()
    assert np.isnan(out[0]).all() and np.isnan(out[2]).all()
    assert out[1, 0] == pytest.approx(180.159, abs=1e-3)  # aspirin's average molecular weight
    assert scorer.misses == 1


def test_a_dead_worker_is_a_clear_error():
    objs = ObjectiveSet.parse("qed")
    scorer = Scorer(objs, workers=1)
    scorer.start()
    os.kill(scorer._pool.procs[0].pid, signal.SIGKILL)
    mols, keys = _mols(DRUGS)
    with pytest.raises(ScoringError, match="worker process died"):
        scorer.submit(mols, keys).result()
    assert scorer._pool is None


def test_negative_workers_are_refused():
    with pytest.raises(ValueError, match="workers must be >= 0"):
        Scorer(ObjectiveSet.parse("qed"), workers=-1)


def test_a_failing_task_is_a_clear_error_and_the_worker_lives_on():
    workers = WorkerPool(1, _score_task, ObjectiveSet.parse("mw"), error=ScoringError,
                         what="scoring worker")
    try:
        bad = workers.submit("binaries", [b"not an RDKit molecule"])
        with pytest.raises(ScoringError, match="a task failed in a scoring worker process"):
            bad.result()
        ok = workers.submit("keys", ["C"])
        assert ok.result()[0, 0] == pytest.approx(16.043, abs=1e-3)  # methane
    finally:
        workers.close()


def test_big_tasks_and_results_never_deadlock():
    # Three tasks whose results are larger than a pipe's buffers, all sent before any is
    # read, and read last first: a worker reads its tasks as they come (a thread of its own),
    # so neither side can wait on the other for ever.
    workers = WorkerPool(1, _score_task, ObjectiveSet.parse("mw"))
    try:
        pending = [workers.submit("keys", MANY * 20) for _ in range(3)]
        results = [p.result() for p in reversed(pending)]
    finally:
        workers.close()
    expected = Scorer(ObjectiveSet.parse("mw")).score_canonical(MANY * 20)
    for r in results:
        np.testing.assert_array_equal(r, expected)


def test_worker_counts_are_capped_at_the_cores_available():
    from dt.utils.workers import available_cores

    scorer = Scorer(ObjectiveSet.parse("mw"), workers=available_cores() + 5)
    assert scorer.workers == available_cores()
    workers = WorkerPool(available_cores() + 5, _score_task, ObjectiveSet.parse("mw"))
    try:
        assert workers.size == len(workers.procs) == available_cores()
    finally:
        workers.close()


def test_a_submission_pending_across_close_fails_and_the_scorer_restarts():
    objs = ObjectiveSet.parse("mw")
    (ethanol,), (k1,) = _mols(["CCO"])
    (benzoic,), (k2,) = _mols(["OC(=O)c1ccccc1"])
    scorer = Scorer(objs, workers=1)
    try:
        early = scorer.submit([ethanol], [k1])
        scorer.close()
        late = scorer.submit([benzoic], [k2])  # new workers, whose tickets restart at 0
        with pytest.raises(ScoringError, match="stopped .* before these results were read"):
            early.result()
        assert late.result()[0, 0] == pytest.approx(122.123, abs=1e-3)  # benzoic acid
        assert scorer.score_mols([ethanol], [k1])[0, 0] == pytest.approx(46.069, abs=1e-3)
    finally:
        scorer.close()


def _ended(pid: int, within: float = 10.0) -> bool:
    """True once process ``pid`` has exited (gone, or a zombie nobody reaped)."""
    import time

    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            state = open(f"/proc/{pid}/status").read().split("State:")[1].split()[0]
        except (OSError, IndexError):
            return True
        if state == "Z":
            return True
        time.sleep(0.05)
    return False


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads /proc")
def test_workers_end_when_their_scorer_is_dropped_or_its_process_dies():
    import gc
    import subprocess
    import sys
    from pathlib import Path

    scorer = Scorer(ObjectiveSet.parse("mw"), workers=2)
    scorer.start()
    pids = [p.pid for p in scorer._pool.procs]
    other = Scorer(ObjectiveSet.parse("mw"), workers=1)  # forked while the first one is open
    other.start()
    del scorer
    gc.collect()
    assert all(_ended(pid) for pid in pids)
    other.close()
    # a main process killed outright (no close, no atexit): its workers see the pipe close
    code = ("import os; from dt.mdp.objectives import ObjectiveSet; from dt.mdp.scorer import Scorer\n"
            "s = Scorer(ObjectiveSet.parse('mw'), workers=2); s.start()\n"
            "print(*[p.pid for p in s._pool.procs], flush=True); os._exit(0)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         cwd=str(Path(__file__).resolve().parents[2]))
    pids = [int(x) for x in out.stdout.split()]
    assert len(pids) == min(2, available_cores()) and all(_ended(pid) for pid in pids)
