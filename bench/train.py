#!/usr/bin/env python
"""Training throughput and peak memory: molDT's Decision Transformer against Hugging Face's.

    python bench/train.py                      # CPU, 2 threads, batch 64, 20 timed iterations
    python bench/train.py --iters 10 --rounds 2 --json /tmp/train_bench.json
    python bench/train.py --device cuda --bf16 --batch 256
    python bench/train.py --compile            # also ours under torch.compile (compiling adds to the run)

Measured side by side in one run, on the same seeded synthetic batch, at the same size
(4 layers, hidden 128, 4 heads, 50 steps per trajectory, 32-float states, 64 actions, 1 return,
dropout 0.1, AdamW lr 1e-4):

  hf      transformers.DecisionTransformerModel, triple layout (150 tokens per trajectory). The
          action ids go in one-hot as its continuous ``actions`` input (act_dim 64) and
          ``action_preds`` (``action_tanh=False``) is trained as logits with cross-entropy.
  single  ours, one token per step (50 tokens per trajectory), its defaults (attention
          dropout 0; embedding/residual dropout 0.1 as HF).
  single-compile  ours under torch.compile (only with --compile).

Each timed iteration is forward + backward + optimizer step. The models are interleaved in
rounds (the order rotates every round) and each model's median round is reported, because the
machine may be shared. tokens/s counts the tokens a model actually processes; steps/s counts
trajectory steps (batch * 50 * iters / time) and is the fair single number across layouts; the
"×3 equivalent" column is steps/s * 3, i.e. what the single layout would be in triple tokens.

Peak memory is measured per model in a fresh child process (this script with ``--only MODEL``):
the peak resident set (``ru_maxrss``) after a few iterations, minus the resident set after the
imports and the data (on CUDA: ``torch.cuda.max_memory_allocated`` above the data).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.append(str(Path(__file__).resolve().parent))  # train_models

import torch  # noqa: E402
import transformers  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402  (transformers has loaded it already: costs nothing)

from dt.utils.cli import bar_options, machine_info  # noqa: E402
from train_models import (DROPOUT, HEADS, HIDDEN, LAYERS, LR, MODELS, NUM_ACTIONS,  # noqa: E402
                          RETURN_DIM, STATE_DIM, STEPS, TOKENS_PER_STEP, Trainer, make_data)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--iters", type=int, default=20, help="timed iterations per model per round")
    p.add_argument("--warmup", type=int, default=3, help="untimed iterations per model first")
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds (median is kept)")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--bf16", action="store_true", help="bf16 autocast (meant for --device cuda)")
    p.add_argument("--compile", action="store_true", help="also time ours compiled")
    p.add_argument("--hf-activation", choices=("match", "default"), default="match",
                   help="HF MLP activation: 'match' = ours (GPT-2's gelu_new), "
                        "'default' = the HF Decision Transformer's own default (relu)")
    p.add_argument("--mem-iters", type=int, default=3, help="iterations before reading the peak")
    p.add_argument("--no-memory", action="store_true", help="skip the memory child processes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    p.add_argument("--only", help=argparse.SUPPRESS)  # child process: memory of one model
    return p.parse_args(argv)


def sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def rss_mb() -> float:
    """Peak resident set so far. On Linux a child inherits, through exec, the peak of the
    process it was forked from, so the memory children are started before this process grows."""
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kilobytes on Linux
    return kb / 1024 if sys.platform != "darwin" else kb / 2**20


def hwm_mb() -> float | None:
    """VmHWM of /proc/self/status (this process's own peak, nothing inherited), as a check."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


# -- memory (child process) --------------------------------------------------------------------


def only(args) -> None:
    """Child process: peak memory of one model, printed as one JSON line."""
    cuda = torch.device(args.device).type == "cuda"
    data = make_data(args.batch, args.seed, torch.device(args.device))
    if cuda:
        sync(args.device)
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
    else:
        base, base_hwm = rss_mb(), hwm_mb()
    t = Trainer(args.only, args, data)
    for _ in range(args.warmup + args.mem_iters):
        t.step()
    sync(args.device)
    res = {"model": args.only}
    if cuda:
        peak = torch.cuda.max_memory_allocated() / 2**20
        base /= 2**20
    else:
        peak = rss_mb()
        hwm = hwm_mb()
        if hwm is not None and base_hwm is not None:
            res.update(vmhwm_peak_mb=hwm, vmhwm_increase_mb=hwm - base_hwm)
    res.update(peak_mb=peak, baseline_mb=base, increase_mb=peak - base, loss=float(t.loss))
    print(json.dumps(res))


def child_argv(args, name: str) -> list[str]:
    argv = [sys.executable, os.path.abspath(__file__), "--only", name,
            "--batch", str(args.batch), "--threads", str(args.threads), "--device", args.device,
            "--seed", str(args.seed), "--warmup", str(args.warmup),
            "--mem-iters", str(args.mem_iters), "--hf-activation", args.hf_activation]
    return argv + (["--bf16"] if args.bf16 else [])


def memory(args, name: str) -> dict:
    out = subprocess.run(child_argv(args, name), capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"memory child for {name} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


# -- main --------------------------------------------------------------------------------------


def machine(args) -> dict:
    return {**machine_info(), "transformers": transformers.__version__, "device": args.device,
            "dtype": "bf16 autocast" if args.bf16 else "fp32"}


def main(args) -> dict:
    load_before = os.getloadavg()
    t_start = time.perf_counter()
    names = list(MODELS) + (["single-compile"] if args.compile else [])
    # one bar over the measurements (memory children, warm-ups, rounds), advanced between them
    bar = tqdm(total=(0 if args.no_memory else len(names)) + len(names) + args.rounds,
               desc="train bench", unit="run", **bar_options())
    # Memory first, one fresh child per model, while this process is still small (see rss_mb).
    mem = {}
    for name in ([] if args.no_memory else names):
        mem[name] = memory(args, name)
        bar.update()

    data = make_data(args.batch, args.seed, torch.device(args.device))

    trainers, warmup_s = {}, {}
    for name in names:
        trainers[name] = Trainer(name, args, data)
        sync(args.device)
        t = time.perf_counter()
        for _ in range(args.warmup):
            trainers[name].step()
        sync(args.device)
        warmup_s[name] = time.perf_counter() - t
        bar.update()

    times = {name: [] for name in names}  # seconds for args.iters iterations, one per round
    for r in range(args.rounds):
        order = names[r % len(names):] + names[:r % len(names)]  # rotate: no fixed position
        for name in order:
            tr = trainers[name]
            sync(args.device)
            t = time.perf_counter()
            for _ in range(args.iters):
                tr.step()
            sync(args.device)
            times[name].append(time.perf_counter() - t)
        bar.write(f"round {r + 1}/{args.rounds}: "
                  + ", ".join(f"{n} {times[n][-1] / args.iters * 1e3:.0f} ms/it" for n in order),
                  file=sys.stderr)
        bar.update()
    bar.close()

    results = {}
    for name in names:
        tr = trainers[name]
        sec = statistics.median(times[name])
        tokens = args.batch * STEPS * TOKENS_PER_STEP[name] * args.iters
        steps = args.batch * STEPS * args.iters
        results[name] = {
            "tokens_per_trajectory": STEPS * TOKENS_PER_STEP[name],
            "params": tr.params,
            "trained_params": tr.trained_params(),
            "ms_per_iter": sec / args.iters * 1e3,
            "ms_per_iter_rounds": [s / args.iters * 1e3 for s in times[name]],
            "tokens_per_s": tokens / sec,
            "steps_per_s": steps / sec,
            "equiv_triple_tokens_per_s": 3 * steps / sec,
            "warmup_s": warmup_s[name],
            "final_loss": float(tr.loss),
        }
    hf = results["hf"]
    for name, r in results.items():
        r["tokens_per_s_vs_hf"] = r["tokens_per_s"] / hf["tokens_per_s"]
        r["steps_per_s_vs_hf"] = r["steps_per_s"] / hf["steps_per_s"]
        # Robustness checks for a shared machine: the best round of each (least disturbed) and
        # the median over rounds of the paired ratio (HF and this model timed in the same round).
        r["best_ms_per_iter"] = min(r["ms_per_iter_rounds"])
        r["steps_per_s_vs_hf_best"] = hf["best_ms_per_iter"] / r["best_ms_per_iter"] \
            if "best_ms_per_iter" in hf else 1.0
        r["steps_per_s_vs_hf_paired"] = statistics.median(
            h / m for h, m in zip(hf["ms_per_iter_rounds"], r["ms_per_iter_rounds"]))
        if name in mem:
            r["memory"] = mem[name]
    del trainers

    load_after = os.getloadavg()
    report = {
        "command": " ".join(shlex.quote(a) for a in [sys.executable] + sys.argv),
        "machine": machine(args),
        "settings": {"batch": args.batch, "steps": STEPS, "state_dim": STATE_DIM,
                     "num_actions": NUM_ACTIONS, "return_dim": RETURN_DIM, "hidden": HIDDEN,
                     "layers": LAYERS, "heads": HEADS, "dropout": DROPOUT, "lr": LR,
                     "iters": args.iters, "warmup": args.warmup, "rounds": args.rounds,
                     "hf_activation": args.hf_activation},
        "load_avg_before": load_before,
        "load_avg_after": load_after,
        "runtime_s": time.perf_counter() - t_start,
        "results": results,
    }
    print_table(report, args)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return report


def print_table(report: dict, args) -> None:
    cuda = torch.device(args.device).type == "cuda"
    mem_kind = "CUDA alloc" if cuda else "RSS"
    print(f"\n### Training throughput ({report['machine']['dtype']}, batch {args.batch}, "
          f"{args.iters} iters x {args.rounds} rounds, median round)\n")
    print("| model | tokens/traj | params (trained) | ms/iter (rounds) | tokens/s | steps/s "
          f"| x3 equiv tokens/s | tokens/s vs HF | steps/s vs HF | peak {mem_kind} MB "
          "| increase MB | VmHWM increase MB |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, r in report["results"].items():
        rounds = "/".join(f"{x:.0f}" for x in r["ms_per_iter_rounds"])
        mem = r.get("memory")
        peak = f"{mem['peak_mb']:.0f}" if mem else "-"
        inc = f"{mem['increase_mb']:.0f}" if mem else "-"
        hwm = f"{mem['vmhwm_increase_mb']:.0f}" if mem and "vmhwm_increase_mb" in mem else "-"
        print(f"| {name} | {r['tokens_per_trajectory']} | {r['params']:,} "
              f"({r['trained_params']:,}) | {r['ms_per_iter']:.0f} ({rounds}) "
              f"| {r['tokens_per_s']:,.0f} | {r['steps_per_s']:,.0f} "
              f"| {r['equiv_triple_tokens_per_s']:,.0f} | {r['tokens_per_s_vs_hf']:.2f}x "
              f"| {r['steps_per_s_vs_hf']:.2f}x | {peak} | {inc} | {hwm} |")
    m = report["machine"]
    print("\nnoise checks (steps/s vs HF): "
          + "; ".join(f"{n}: best round {r['best_ms_per_iter']:.0f} ms/iter -> "
                      f"{r['steps_per_s_vs_hf_best']:.2f}x, median paired per-round "
                      f"{r['steps_per_s_vs_hf_paired']:.2f}x"
                      for n, r in report["results"].items() if n != "hf")
          + "; a large spread between rounds means the machine was contended.")
    print(f"\ncommand: `{report['command']}`")
    print(f"machine: {m['processor']}, {m['cpus']} CPUs, {m['platform']}, "
          f"python {m['python']}, torch {m['torch']}, transformers {m['transformers']}, "
          f"{m['torch_threads']} threads, device {m['device']}" + (f" ({m['gpu']})" if "gpu" in m else ""))
    lb, la = report["load_avg_before"], report["load_avg_after"]
    print(f"load average before: {lb[0]:.2f} {lb[1]:.2f} {lb[2]:.2f}; "
          f"after: {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")
    print(f"runtime: {report['runtime_s']:.0f} s (warm-up: "
          + ", ".join(f"{n} {r['warmup_s']:.1f} s" for n, r in report["results"].items()) + ")")
    print("HF: one-hot actions, action_tanh=False, cross-entropy on action_preds; HF MLP "
          f"activation: {'gelu_new (as ours)' if args.hf_activation == 'match' else 'relu (HF default)'}"
          "; memory baseline = after imports and data, in a fresh process per model; "
          "target: ours >= 1.2x HF steps/s.")


if __name__ == "__main__":
    _args = parse_args()
    torch.set_num_threads(_args.threads)
    if _args.only:
        only(_args)
    else:
        main(_args)
