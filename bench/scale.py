#!/usr/bin/env python
"""Scaling on Ray: the dataset builder's engine and Tune's schedulers.

    python bench/scale.py            # the full measurement (about 40 minutes on 2 idle cores)
    python bench/scale.py --quick    # a few hundred molecules and two tiny sweeps (3-4 min)

Measures, each build in a fresh child process (so that timings and memory are its own):
  (a) the Ray build on 1 vs 2 CPUs, same corpus (target: speed-up >= 1.8x);
  (b) the Ray build against the local builder, both with 2 workers (target: <= 1.15x);
  (c) the driver's peak memory (VmHWM of the build's own process; Ray's workers are other
      processes) for two corpus sizes (target: flat);
  (d) ASHA against random search at equal total trial-steps: the best validation loss
      found (ASHA runs first; random search then gets as many whole trials as ASHA's
      trials took steps in all).
Prints what was measured and writes it as JSON to bench/out/scale.json (or --json).
"""

from __future__ import annotations

import importlib.util
import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from dt.utils.cli import HelpFormatter, machine_line  # noqa: E402
from dt.data.corpus import DEFAULT_CORPUS  # noqa: E402
from dt.generate.report import write_json  # noqa: E402

MOSES = ROOT.parent / "shared" / "data" / "moses_train.csv.gz"  # as priors/train_moses.sh

# A build in a child: Ray started first and timed on its own, so that the build's time and
# Ray's start-up can be told apart; the driver's peak RSS is this process's VmHWM (not
# ru_maxrss, which a child started by exec inherits from its parent).
_CHILD = """
import json, sys, time
sys.path.insert(0, {root!r})
from contextlib import nullcontext
from dt.data.builder import BuildConfig, build_dataset
t0 = time.perf_counter()
if {engine!r} == "ray":
    from dt.data.ray_engine import ray_connection
    ray = ray_connection(None, {workers})
else:
    ray = nullcontext()
with ray:
    t1 = time.perf_counter()
    s = build_dataset(BuildConfig(input={input!r}, max_molecules={n}, workers={workers},
                                  engine={engine!r}, objective={objective!r}, out={out!r},
                                  overwrite=True, progress=False, rewards="dense"))
    t2 = time.perf_counter()
hwm = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")][0]
print(json.dumps({{"start_s": t1 - t0, "build_s": t2 - t1, "total_s": t2 - t0,
                  "driver_peak_rss_mb": hwm / 1024, "molecules": s.molecules_read,
                  "accepted": s.molecules_accepted}}))
"""


def child_build(input: str, n: int, engine: str, workers: int, objective: str, out: Path
                ) -> dict:
    """One build in a fresh Python process; its timings and driver peak RSS."""
    code = _CHILD.format(root=str(ROOT), input=input, n=n, engine=engine, workers=workers,
                         objective=objective, out=str(out))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"error: the {engine} build of {n} molecules failed: "
                         f"{(r.stderr.strip().splitlines() or ['?'])[-1]}")
    res = json.loads(r.stdout.strip().splitlines()[-1])
    print(f"  {engine} engine, {workers} worker(s), {n} molecules: build {res['build_s']:.1f} s "
          f"(+ {res['start_s']:.1f} s starting Ray), driver peak RSS "
          f"{res['driver_peak_rss_mb']:.0f} MB", flush=True)
    return {k: round(v, 2) if isinstance(v, float) else v for k, v in res.items()}


def sweep(dataset: Path, out: Path, search: str, num_samples: int, max_steps: int,
          evals: int, seed: int) -> dict:
    """One tune.py sweep in a child; the best validation loss and the steps its trials took."""
    cmd = [sys.executable, str(ROOT / "tune.py"), "--dataset", str(dataset), "--output_dir",
           str(out), "--search", search, "--num_samples", str(num_samples), "--max_steps",
           str(max_steps), "--evals_per_trial", str(evals), "--seed", str(seed),
           "--rank_top", "1", "--calibration_targets", "4", "--calibrate_rollouts", "0",
           "--progress", "false"]
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"error: the {search} sweep failed: "
                         f"{(r.stderr.strip().splitlines() or ['?'])[-1]}")
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    losses = [float(x["eval_loss"]) for x in rows if x["eval_loss"] not in ("", "nan")]
    done = [float(x["eval_loss"]) for x in rows if x["status"] == "completed"]
    res = {"search": search, "trials": len(rows), "completed": len(done),
           "total_trial_steps": sum(int(x["steps"]) for x in rows),
           "best_final_eval_loss_completed": round(min(done), 4) if done else None,
           "best_eval_loss_any_trial": round(min(losses), 4) if losses else None,
           "wall_s": round(time.perf_counter() - t, 1)}
    print(f"  {search}: {res['trials']} trials ({res['completed']} ran all {max_steps} steps), "
          f"{res['total_trial_steps']} trial-steps, best validation loss "
          f"{res['best_final_eval_loss_completed']} ({res['wall_s']:.0f} s)", flush=True)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=HelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny sizes, to check it runs")
    ap.add_argument("--input", default=None, help="corpus (default: MOSES train if it is at "
                    f"{MOSES}, else the embedded corpus, 20,000 molecules)")
    ap.add_argument("--molecules", type=int, default=None,
                    help="corpus size of (a) and (b) (default 20000; quick 300)")
    ap.add_argument("--memory_sizes", default=None,
                    help="two corpus sizes of (c) (default 10000,40000; quick 300,1200)")
    ap.add_argument("--objective", default="qed")
    ap.add_argument("--asha_samples", type=int, default=None, help="ASHA's trials (default 8)")
    ap.add_argument("--max_steps", type=int, default=None, help="steps per whole trial "
                    "(default 600; quick 8)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=str(ROOT / "bench" / "out" / "scale.json"))
    args = ap.parse_args()
    q = args.quick
    n = args.molecules or (300 if q else 20_000)
    sizes = [int(x) for x in (args.memory_sizes or ("300,1200" if q else "10000,40000")).split(",")]
    samples = args.asha_samples or (2 if q else 8)
    max_steps = args.max_steps or (8 if q else 600)
    evals = 2 if q else 6
    corpus = args.input or str(MOSES if MOSES.exists() else DEFAULT_CORPUS)
    if not Path(corpus).exists():
        print(f"error: no corpus at {corpus}", file=sys.stderr)
        return 2
    if importlib.util.find_spec("ray") is None:
        print('error: bench/scale.py needs Ray: pip install -e ".[ray]"', file=sys.stderr)
        return 2
    res: dict = {"machine": machine_line(), "cpus": os.cpu_count(), "corpus": corpus,
                 "objective": args.objective, "quick": q}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        print(f"(a, b) builds of {n} molecules from {corpus}", flush=True)
        ray1 = child_build(corpus, n, "ray", 1, args.objective, tmp / "ray1")
        ray2 = child_build(corpus, n, "ray", 2, args.objective, tmp / "ray2")
        local2 = child_build(corpus, n, "local", 2, args.objective, tmp / "local2")
        res["a_ray_1_vs_2_cpus"] = {
            "molecules": n, "ray_1_cpu": ray1, "ray_2_cpus": ray2,
            "speedup_build": round(ray1["build_s"] / ray2["build_s"], 3),
            "speedup_total": round(ray1["total_s"] / ray2["total_s"], 3), "target": ">= 1.8"}
        res["b_ray_vs_local_2_workers"] = {
            "molecules": n, "local_2_workers": local2, "ray_2_cpus": ray2,
            "overhead_build": round(ray2["build_s"] / local2["build_s"], 3),
            "overhead_total": round(ray2["total_s"] / local2["total_s"], 3), "target": "<= 1.15"}
        print(f"(c) the driver's peak memory at {sizes[0]} and {sizes[1]} molecules", flush=True)
        mem = [child_build(corpus, s, "ray", 2, args.objective, tmp / f"mem{s}") for s in sizes]
        res["c_driver_peak_memory"] = {
            "sizes": sizes, "driver_peak_rss_mb": [m["driver_peak_rss_mb"] for m in mem],
            "ratio": round(mem[1]["driver_peak_rss_mb"] / mem[0]["driver_peak_rss_mb"], 3),
            "builds": mem, "target": "flat (ratio about 1)"}
        print(f"(d) ASHA vs random search on the {n}-molecule dataset of (b)", flush=True)
        asha = sweep(tmp / "local2", tmp / "asha", "asha", samples, max_steps, evals, args.seed)
        n_random = max(1, round(asha["total_trial_steps"] / max_steps))
        rand = sweep(tmp / "local2", tmp / "random", "random", n_random, max_steps, evals,
                     args.seed)
        res["d_asha_vs_random"] = {"max_steps": max_steps, "asha": asha, "random": rand}
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    a, b, c = res["a_ray_1_vs_2_cpus"], res["b_ray_vs_local_2_workers"], res["c_driver_peak_memory"]
    print("\n| measure | value | target |\n|---|---|---|")
    print(f"| Ray build, 2 CPUs over 1 (build / with Ray's start) | {a['speedup_build']}x / "
          f"{a['speedup_total']}x | >= 1.8x |")
    print(f"| Ray over local builder, 2 workers (build / with Ray's start) | "
          f"{b['overhead_build']}x / {b['overhead_total']}x | <= 1.15x |")
    print(f"| driver peak RSS at {sizes[0]} / {sizes[1]} molecules | "
          f"{c['driver_peak_rss_mb'][0]:.0f} / {c['driver_peak_rss_mb'][1]:.0f} MB | flat |")
    d_ = res["d_asha_vs_random"]
    print(f"| best validation loss, ASHA / random ({d_['asha']['total_trial_steps']} / "
          f"{d_['random']['total_trial_steps']} trial-steps) | "
          f"{d_['asha']['best_final_eval_loss_completed']} / "
          f"{d_['random']['best_final_eval_loss_completed']} | ASHA <= random |")
    print(f"\nwall time {res['wall_s']:.0f} s; {res['machine']}")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, res)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
