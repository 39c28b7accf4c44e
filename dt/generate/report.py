"""An evaluation's result (:mod:`dt.generate.evaluation`) as markdown tables and as strict JSON.

The table functions read the result dict of ``dt.generate.evaluation.evaluate`` (one task) or a dict
of them keyed by task, and return markdown; nothing here computes a metric.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence

import numpy as np

from dt.utils.files import write_text_atomic

# MolGPT (Bagal et al. 2021), GuacaMol, as published: context, not a like-for-like reference.
MOLGPT = {
    "validity": 0.97, "uniqueness": 0.997, "novelty": 0.97,
    "mad": {"qed": 0.056, "logp": 0.230, "sa": 0.133, "tpsa": 3.56},
    "mad_multi": {"tpsa": 3.80, "logp": 0.268, "sa": 0.180},
}
PROJECT_TARGETS = {"validity": 1.0, "uniqueness": 0.99, "novelty": 0.9,
                   "mad": "below MolGPT's", "spearman": 0.9,
                   # drift on every task, against the training molecules: |SA mean - theirs|
                   # and |PAINS+Brenk pass rate - theirs| at most these
                   "sa_drift": 0.15, "pass_drift": 0.05}
MODEL_LABELS = {"dt": "DT", "bc": "BC top 10%"}  # a result's "models" keys, in tables
SHORT_LABELS = {"dt": "DT", "bc": "BC"}  # ... and in notes


def fmt(v, digits: int = 3) -> str:
    """One table cell: "—" for None/NaN, yes/no for booleans, 1-3 decimals by magnitude."""
    if v is None or isinstance(v, str):
        return "—" if v is None else v
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    v = float(v)
    if not math.isfinite(v):
        return "—"
    if abs(v) >= 100:
        return f"{v:.1f}"
    if abs(v) >= 10:
        return f"{v:.2f}"
    return f"{v:.{digits}f}"


def markdown(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A markdown table; each cell goes through :func:`fmt`."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def training_table(res: dict) -> str:
    """One row per trained model: steps, losses, accuracy, temperature, still falling.
    Needs each model's "train" record (``TrainResult`` as a dict) and "eval_trajectory"."""
    rows = []
    for kind, m in res["models"].items():
        tr, ev, cal = m["train"], m["eval_trajectory"], m.get("calibration") or {}
        final = (tr.get("eval") or {})
        rows.append([MODEL_LABELS.get(kind, kind), tr["steps"], tr.get("best_step") or tr["steps"],
                     tr.get("train_runtime_s"), tr.get("train_loss"), ev["first_eval_loss"],
                     ev["last_eval_loss"], final.get("eval_loss"), final.get("eval_accuracy"),
                     final.get("eval_stop_accuracy"), (cal.get("temperature") or {}).get("best"),
                     "yes" if ev["still_falling"] else "no",
                     "reused" if m.get("reused") else "trained"])
    return markdown(["model", "steps run", "weights of step", "train s", "train loss",
                     "first val loss", "last val loss", "kept val loss", "val acc",
                     "val STOP acc", "temperature", "still falling", "checkpoint"], rows)


def set_table(res: dict) -> str:
    """The set metrics of every row (validity ... FCD), then the training molecules'."""
    rows = []
    for method, m in res["methods"].items():
        rows.append([method, m["validity"], m["uniqueness"], m["unique@1000"], m["novelty"],
                     m["internal_diversity"], m["pass_all"], m["stopped"],
                     m["heavy_atoms_mean"], f"{fmt(m['qed_mean'])} ± {fmt(m['qed_sd'])}",
                     f"{fmt(m['sa_mean'])} ± {fmt(m['sa_sd'])}", m.get("ring8_fraction"),
                     m.get("fcd")])
    m = res["methods"]["DT"]
    rows.append(["(training molecules)", None, None, None, None, None, m.get("ref_pass_all"),
                 None, m["ref_heavy_atoms_mean"], f"{fmt(m['ref_qed_mean'])} ± {fmt(m['ref_qed_sd'])}",
                 f"{fmt(m['ref_sa_mean'])} ± {fmt(m['ref_sa_sd'])}",
                 m.get("ref_ring8_fraction"), None])
    return markdown(["method", "validity", "uniqueness", "unique@1000", "novelty", "IntDiv",
                     "PAINS+Brenk pass", "stopped", "heavy atoms", "QED mean ± sd",
                     "SA mean ± sd", "ring 8+", "FCD (MOSES test)"], rows)


def objective_table(res: dict) -> str:
    """Per objective and row: top-1/10/100, MAD, Spearman and within-tolerance."""
    names = res["objectives"]
    header = ["method"]
    for n in names:
        tol = fmt(res["tolerance"][n])
        header += [f"{n} top1", f"{n} top10", f"{n} top100", f"{n} MAD", f"{n} Spearman",
                   f"{n} within ±{tol}"]
    rows = []
    for method, m in res["methods"].items():
        row = [method]
        for n in names:
            o = m["objectives"][n]
            row += [o["top1"], o["top10"], o["top100"], o["mad"], o["spearman"], o["within_tol"]]
        rows.append(row)
    return markdown(header, rows)


def extrapolation_table(res: dict) -> str | None:
    """The beyond-the-best probe against the dataset's top-1/10 (None when not run)."""
    ex = res["extrapolation"]
    if not ex:
        return None
    rows = [["best of dataset", ex["dataset"]["top1"], ex["dataset"]["top10"], None, None, None,
             None]]
    for method, m in ex["methods"].items():
        rows.append([method, m["top1"], m["top10"], m["mean_achieved"], m["beyond_dataset_best"],
                     m["validity"], m["novelty"]])
    return markdown(["method", "top1", "top10", "mean achieved", "beyond dataset best",
                     "validity", "novelty"], rows)


def task_report(res: dict) -> str:
    """Everything printed for one task: dataset and targets, the training table (when the
    result has training records), the set, objective and extrapolation tables, warnings."""
    ds = res["dataset"]
    built = ""
    if "reused" in ds:
        built = " (reused)" if ds["reused"] else f" (built in {ds['build_s']:.0f} s)"
    out = [f"\n## {res['task']}\n",
           f"Dataset: {ds['train_molecules']} training / {ds['validation_molecules']} "
           f"validation molecules{built}.",
           f"Targets: {res['targets']['how']}; {res['targets']['per_target']} unfiltered "
           f"rollouts each ({res['targets']['n']} per method). Tolerance: "
           + ", ".join(f"{k} ±{v:g}" for k, v in res["tolerance"].items()) + ".\n"]
    if res["models"] and all("train" in m for m in res["models"].values()):
        out += ["Training (same budget for both; validation = held-out molecules' "
                "trajectories):\n", training_table(res)]
    for kind, m in res["models"].items():
        ev = m.get("eval_trajectory")
        if ev and ev["still_falling"]:
            out.append(f"\nnote: {SHORT_LABELS.get(kind, kind)}'s validation loss was still "
                       f"falling at the end ({' -> '.join(fmt(x) for x in ev['eval_losses'][-3:])}"
                       "): it has not plateaued, so its numbers say little about the method")
    out += ["\nMolecules (all rollouts, unfiltered):\n", set_table(res),
            "\nObjective (top-k over distinct molecules; MAD/Spearman/within against the "
            "requested target; sa: lower is better):\n", objective_table(res)]
    ext = extrapolation_table(res)
    if ext:
        ex = res["extrapolation"]
        out += [f"\nBeyond the best: target {ex['target']:.3g} ({ex['rollouts']} rollouts):\n",
                ext]
    elif len(res["objectives"]) > 1:
        out.append("\nBeyond the best: not run for a vector objective (no single 'best').")
    return "\n".join(out + list(res["warnings"]))


def _t_w(sampling: dict) -> str:
    """"0.5, 2": a row's temperature and guidance weight ("—" for none)."""
    return f"{fmt(sampling.get('temperature'), 1)}, {fmt(sampling.get('guidance'), 0)}"


def summary_table(tasks: dict, method: str = "DT") -> str:
    """One row per task of ``tasks`` {task: result}: the ``method`` row's (the DT's)
    calibration (per objective,
    "/"-joined for a joint task, beside the no-conditioning floor and MolGPT's MAD), its
    realism beside the training molecules' and the data at the targets', its molecule
    metrics, and its training (validation loss, seconds, calibrated T and w; the screen's
    own T and w for a row that records them, "drawn_at")."""
    rows = []
    for task, res in tasks.items():
        m, floor = res["methods"][method], res["methods"]["no conditioning"]
        near = res["methods"].get("data at the targets", {})
        names = res["objectives"]
        ref = MOLGPT["mad"] if len(names) == 1 else MOLGPT["mad_multi"]

        def joined(get) -> str:
            return " / ".join(fmt(get(n)) for n in names)
        dt = res["models"].get("dt", {})
        train, cal = dt.get("train") or {}, dt.get("calibration") or {}
        rows.append([
            task, joined(lambda n: m["objectives"][n]["mad"]),
            joined(lambda n: floor["objectives"][n]["mad"]), joined(ref.get),
            joined(lambda n: m["objectives"][n]["spearman"]),
            joined(lambda n: m["objectives"][n]["within_tol"]),
            f"{fmt(m['sa_mean'], 2)} ({fmt(m['ref_sa_mean'], 2)}; {fmt(near.get('sa_mean'), 2)})",
            f"{fmt(m['pass_all'])} ({fmt(m.get('ref_pass_all'))}; {fmt(near.get('pass_all'))})",
            m.get("ring8_fraction"), m.get("fcd"), m["uniqueness"], m["novelty"],
            (train.get("eval") or {}).get("eval_loss"), train.get("train_runtime_s"),
            _t_w(m.get("drawn_at") or {"temperature": (cal.get("temperature") or {}).get("best"),
                                        "guidance": (cal.get("guidance") or {}).get("best")})])
    return markdown(["task", "MAD", "floor", "MolGPT", "Spearman", "within ±tol",
                     "SA (data; at targets)", "PAINS+Brenk (data; at targets)", "ring 8+",
                     "FCD", "uniqueness", "novelty", "val loss", "train s", "T, w"], rows)


def targets_table(tasks: dict, method: str = "DT") -> list[dict]:
    """The project's targets, checked on the ``method`` rows (the DT's) of ``tasks`` {task:
    result}: one {"metric", "ours", "molgpt", "target", "met"} per check."""
    rows = []
    dts = {t: r["methods"][method] for t, r in tasks.items()}
    if dts:
        for metric in ("validity", "uniqueness", "novelty"):
            vals = [m[metric] for m in dts.values()
                    if m[metric] is not None and not math.isnan(m[metric])]
            ours = min(vals) if vals else math.nan
            goal = PROJECT_TARGETS[metric]
            rows.append({"metric": f"{metric} (worst task)", "ours": ours,
                         "molgpt": MOLGPT[metric], "target": f">= {goal}",
                         "met": bool(ours >= goal - 1e-12) if math.isfinite(ours) else False})
    for task, m in dts.items():
        rows += _drift_rows(task, m)
        names = task.split(",")
        ref = MOLGPT["mad"] if len(names) == 1 else MOLGPT["mad_multi"]
        for n in names:
            o = m["objectives"][n]
            label = f"MAD {n}" if len(names) == 1 else f"MAD {n} ({task} jointly)"
            mad = o["mad"]
            rows.append({"metric": label, "ours": mad, "molgpt": ref.get(n),
                         "target": f"< {ref.get(n)}",
                         "met": bool(math.isfinite(mad) and mad < ref[n]) if n in ref else False})
            floor = tasks[task]["methods"]["no conditioning"]["objectives"][n]["mad"]
            rows.append({"metric": f"{label} below the no-conditioning floor", "ours": mad,
                         "molgpt": None, "target": f"< {fmt(floor)}",
                         "met": bool(math.isfinite(mad) and math.isfinite(floor) and mad < floor)})
            rho = o["spearman"]
            rows.append({"metric": label.replace("MAD", "Spearman"), "ours": rho, "molgpt": None,
                         "target": f">= {PROJECT_TARGETS['spearman']}",
                         "met": bool(math.isfinite(rho) and rho >= PROJECT_TARGETS["spearman"])})
    return rows


def _drift_rows(task: str, m: dict) -> list[dict]:
    """The drift targets of one task's DT row: mean SA and PAINS+Brenk pass rate, each
    within its bound of the training molecules' (not met when either side is missing)."""
    rows = []
    for key, label, bound in (("sa_mean", "SA mean", PROJECT_TARGETS["sa_drift"]),
                              ("pass_all", "PAINS+Brenk pass", PROJECT_TARGETS["pass_drift"])):
        ours, ref = m.get(key), m.get(f"ref_{key}")
        known = all(v is not None and math.isfinite(v) for v in (ours, ref))
        rows.append({"metric": f"{label} ({task})", "ours": ours, "molgpt": None,
                     "target": f"{fmt(ref)} ± {bound:g} (training molecules)",
                     "met": bool(known and abs(ours - ref) <= bound + 1e-12)})
    return rows


def targets_markdown(rows: list[dict]) -> str:
    """:func:`targets_table` rows as markdown."""
    return markdown(["metric", "ours", "MolGPT", "target", "met"],
                    [[r["metric"], r["ours"], r["molgpt"], r["target"], "yes" if r["met"] else "no"]
                     for r in rows])


def json_safe(obj):
    """A JSON-safe copy of a result: NaN/inf -> None, numpy arrays and scalars -> Python,
    tuples -> lists, keys -> str."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_json(path: str | os.PathLike, obj) -> None:
    """Write :func:`json_safe` of ``obj`` as strict JSON (no NaN), atomically: ``path`` is
    the old file or the complete new one. Raises TypeError for a value JSON cannot hold."""
    write_text_atomic(path, json.dumps(json_safe(obj), indent=1, allow_nan=False) + "\n")
