#!/usr/bin/env python
"""Dataset-build throughput: trajectories/s for 1 and 2 workers, against scoring alone.

    python bench/build.py --molecules 2000 --objective qed

Runs, side by side in one process tree:
  (a) the full build (encode, replay, score, featurise, write Parquet) with 1 and 2 workers;
  (b) RDKit scoring alone of exactly the states the build scored (same objective, the same
      distinct canonical states, one process, cache included as in the build);
  (c) peak resident memory of the 1-worker build at two corpus sizes (child processes).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from itertools import islice
from pathlib import Path

from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dt.mdp.grammar import Grammar  # noqa: E402
from dt.mdp.objectives import ObjectiveSet  # noqa: E402
from dt.mdp.scorer import Scorer  # noqa: E402
from dt.data.corpus import DEFAULT_CORPUS, read_smiles  # noqa: E402
from dt.data.builder import BuildConfig, build_dataset, encode_molecule  # noqa: E402
from dt.utils.cli import bar_options  # noqa: E402


def timed_build(n: int, workers: int, objective: str, out: Path) -> float:
    # dense rewards: every state scored, the workload the figures in BENCHMARKS.md measure
    cfg = BuildConfig(max_molecules=n, workers=workers, objective=objective, out=str(out),
                      overwrite=True, progress=False, rewards="dense")
    t = time.perf_counter()
    build_dataset(cfg)
    return time.perf_counter() - t


def scoring_alone(n: int, objective: str, grammar: Grammar) -> tuple[float, int]:
    """Time to score (cached, one process) every changed state of the same trajectories."""
    mols, keys = [], []
    for smi in islice(read_smiles(DEFAULT_CORPUS), n):
        try:
            _, symbols = encode_molecule(smi, grammar.max_length)
        except Exception:
            continue
        state = grammar.new_state()
        for a in grammar.encode_symbols(symbols):
            if grammar.apply(state, a):
                mols.append(state.mol())
                keys.append(state.smiles())
    scorer = Scorer(ObjectiveSet.parse(objective))
    t = time.perf_counter()
    for m, k in zip(mols, keys):  # one at a time, as the build does
        scorer.score_mols([m], [k])
    return time.perf_counter() - t, len(mols)


def peak_rss_mb(n: int, objective: str) -> float:
    """Peak RSS (MB) of a fresh 1-worker build of n molecules, measured in a child."""
    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).resolve().parent.parent)!r});"
            "import tempfile; from dt.data.builder import BuildConfig, build_dataset;"
            f"d = tempfile.mkdtemp(); build_dataset(BuildConfig(max_molecules={n}, "
            f"objective={objective!r}, out=d + '/o', progress=False, rewards='dense'));"
            # VmHWM, not ru_maxrss: ru_maxrss survives exec, so a child would report the
            # parent's peak; VmHWM is this process image's own high-water mark.
            "print([int(l.split()[1]) for l in open('/proc/self/status') "
            "if l.startswith('VmHWM')][0] / 1024)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--molecules", type=int, default=2000)
    ap.add_argument("--objective", default="qed")
    ap.add_argument("--memory_sizes", default="1000,4000", help="two corpus sizes for peak RSS")
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args()
    n = args.molecules
    sizes = [int(x) for x in args.memory_sizes.split(",")]
    # one bar over the measurements, advanced between them (never inside a timed one)
    bar = tqdm(total=len(sizes) + 3, desc="build bench", unit="run", **bar_options())
    rss = {}
    for size in sizes:  # first, from a small parent
        rss[size] = peak_rss_mb(size, args.objective)
        bar.update()
    with tempfile.TemporaryDirectory() as d:
        t1 = timed_build(n, 1, args.objective, Path(d) / "w1")
        bar.update()
        t2 = timed_build(n, 2, args.objective, Path(d) / "w2")
        bar.update()
        meta = json.loads((Path(d) / "w1" / "build.json").read_text())["summary"]
        trajs = sum(meta["trajectories"].values())
        grammar = Grammar.load(Path(d) / "w1" / "grammar.json")
    ts, n_states = scoring_alone(n, args.objective, grammar)
    bar.update()
    bar.close()
    res = {
        "molecules": n, "objective": args.objective, "trajectories": trajs,
        "build_1_worker_s": round(t1, 2), "build_2_workers_s": round(t2, 2),
        "traj_per_s_1_worker": round(trajs / t1, 1), "traj_per_s_2_workers": round(trajs / t2, 1),
        "speedup_2_vs_1": round(t1 / t2, 2), "scored_states": n_states,
        "scoring_alone_s": round(ts, 2), "build_1_worker_over_scoring": round(t1 / ts, 2),
        "peak_rss_mb": {str(k): round(v, 1) for k, v in rss.items()},
    }
    print("| measure | value |\n|---|---|")
    for k, v in res.items():
        print(f"| {k} | {v} |")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
