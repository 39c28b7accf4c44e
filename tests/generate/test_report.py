"""dt.generate.report: an evaluation result as markdown and as strict JSON, on hand-made
results. tests/generate/test_evaluation.py checks the one-objective tables (fmt, markdown,
objective/set/summary/targets tables of a qed task, json_safe of arrays); this file checks
the training and extrapolation tables, a vector task's report, several tasks' targets, and
what strict JSON does with NaN, numpy values and a value JSON cannot hold."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dt.generate import report


def _method(names=("qed",), mads=None, validity=1.0) -> dict:
    """An evaluate_set result with every key the tables read; MAD per objective."""
    m = {k: 0.5 for k in ("uniqueness", "unique@1000", "novelty", "internal_diversity",
                          "pass_all", "stopped", "qed_mean", "qed_sd", "sa_mean", "sa_sd",
                          "ref_qed_mean", "ref_qed_sd", "ref_sa_mean", "ref_sa_sd")}
    m.update(validity=validity, heavy_atoms_mean=20.0, ref_heavy_atoms_mean=21.0, fcd=None,
             ring8_fraction=0.0, ref_ring8_fraction=0.0, ref_pass_all=0.9)
    m["objectives"] = {n: {"top1": 0.9, "top10": 0.8, "top100": math.nan,
                           "mad": (mads or {}).get(n, 0.1), "spearman": 0.95,
                           "within_tol": 0.25} for n in names}
    return m


TRAIN_DT = {"steps": 100, "best_step": 80, "train_runtime_s": 12.5, "train_loss": 1.234,
            "eval": {"eval_loss": 1.1, "eval_accuracy": 0.6, "eval_stop_accuracy": 0.9}}


def _vector_result() -> dict:
    """A logp,tpsa task with both models' training records; BC's loss still falling."""
    names = ("logp", "tpsa")
    return {
        "task": "logp,tpsa", "objectives": list(names),
        "dataset": {"train_molecules": 90, "validation_molecules": 10, "reused": False,
                    "build_s": 3.4},
        "models": {
            "dt": {"train": TRAIN_DT,
                   "eval_trajectory": {"first_eval_loss": 2.0, "last_eval_loss": 1.0,
                                       "still_falling": False, "eval_losses": [2.0, 1.0]},
                   "calibration": {"temperature": {"best": 0.7}, "guidance": {"best": 2.0}}},
            "bc": {"train": {"steps": 50, "train_runtime_s": 5.0, "train_loss": 2.0},
                   "eval_trajectory": {"first_eval_loss": 2.5, "last_eval_loss": 2.4,
                                       "still_falling": True,
                                       "eval_losses": [2.6, 2.5, 2.45, 2.4]},
                   "reused": True}},
        "targets": {"how": "3 held-out", "per_target": 2, "n": 6},
        "tolerance": {"logp": 0.5, "tpsa": 5.0},
        "methods": {"DT": _method(names, {"logp": 0.2, "tpsa": 4.0}),
                    "no conditioning": _method(names, {"logp": 1.0, "tpsa": 10.0})},
        "extrapolation": None, "warnings": ["warning: made up"]}


def test_the_training_table_has_one_row_per_model():
    lines = report.training_table(_vector_result()).splitlines()
    assert lines[0] == ("| model | steps run | weights of step | train s | train loss | first val "
                        "loss | last val loss | kept val loss | val acc | val STOP acc | "
                        "temperature | still falling | checkpoint |")
    assert lines[2:] == [
        "| DT | 100 | 80 | 12.50 | 1.234 | 2.000 | 1.000 | 1.100 | 0.600 | 0.900 | 0.700 | no "
        "| trained |",
        # no best step: the steps run; no eval record or calibration: dashes
        "| BC top 10% | 50 | 50 | 5.000 | 2.000 | 2.500 | 2.400 | — | — | — | — | yes | reused |"]


def test_a_vector_tasks_report():
    text = report.task_report(_vector_result())
    assert text.startswith("\n## logp,tpsa\n\nDataset: 90 training / 10 validation molecules "
                           "(built in 3 s).\nTargets: 3 held-out; 2 unfiltered rollouts each "
                           "(6 per method). Tolerance: logp ±0.5, tpsa ±5.\n")
    assert "Training (same budget for both; validation = held-out molecules' trajectories):" in text
    assert ("note: BC's validation loss was still falling at the end (2.500 -> 2.450 -> 2.400)"
            in text) and "note: DT's" not in text
    assert "\nBeyond the best: not run for a vector objective (no single 'best')." in text
    assert text.endswith("warning: made up")
    res = _vector_result()
    res["dataset"]["reused"] = True
    assert "10 validation molecules (reused)." in report.task_report(res)


def test_the_extrapolation_table_and_its_place_in_the_report():
    res = _vector_result()
    res["objectives"], res["task"] = ["qed"], "qed"
    res["tolerance"] = {"qed": 0.05}
    res["methods"] = {"DT": _method(), "no conditioning": _method()}
    res["extrapolation"] = {
        "target": 0.95, "rollouts": 20, "dataset": {"top1": 0.93, "top10": 0.9},
        "methods": {"DT": {"top1": 0.96, "top10": 0.91, "mean_achieved": 0.7,
                           "beyond_dataset_best": 0.05, "validity": 1.0, "novelty": 1.0}}}
    table = report.extrapolation_table(res).splitlines()
    assert table == [
        "| method | top1 | top10 | mean achieved | beyond dataset best | validity | novelty |",
        "|---|---|---|---|---|---|---|",
        "| best of dataset | 0.930 | 0.900 | — | — | — | — |",
        "| DT | 0.960 | 0.910 | 0.700 | 0.050 | 1.000 | 1.000 |"]
    text = report.task_report(res)
    assert "\nBeyond the best: target 0.95 (20 rollouts):\n" in text
    assert "not run for a vector objective" not in text


def test_the_summary_row_of_a_vector_task_joins_its_objectives():
    (row,) = report.summary_table({"logp,tpsa": _vector_result()}).splitlines()[2:]
    # MAD, floor, MolGPT's joint MAD, Spearman and within, "/"-joined; T and w calibrated
    assert row == ("| logp,tpsa | 0.200 / 4.000 | 1.000 / 10.00 | 0.268 / 3.800 | 0.950 / 0.950 "
                   "| 0.250 / 0.250 | 0.50 (0.50; —) | 0.500 (0.900; —) | 0.000 | — | 0.500 "
                   "| 0.500 | 1.100 | 12.50 | 0.7, 2 |")
    res = _vector_result()
    res["methods"]["DT"]["drawn_at"] = {"temperature": 1.0, "guidance": 3.0}  # the screen's own
    assert report.summary_table({"t": res}).splitlines()[2].endswith("| 1.0, 3 |")


def test_targets_of_several_tasks():
    qed = {"task": "qed", "objectives": ["qed"],
           "methods": {"DT": _method(mads={"qed": 0.03}, validity=0.99),
                       "no conditioning": _method(mads={"qed": 0.02})}}
    joint = _vector_result()
    joint["methods"]["DT"]["validity"] = math.nan  # a task without the metric is passed over
    rows = {r["metric"]: r for r in report.targets_table({"qed": qed, "logp,tpsa": joint})}
    assert rows["validity (worst task)"]["ours"] == 0.99
    assert not rows["validity (worst task)"]["met"]  # 0.99 < 1.0
    assert rows["MAD qed"]["met"]  # 0.03 < MolGPT's 0.056 ...
    assert not rows["MAD qed below the no-conditioning floor"]["met"]  # ... but not below 0.02
    tpsa = rows["MAD tpsa (logp,tpsa jointly)"]
    assert tpsa["molgpt"] == 3.8 and tpsa["target"] == "< 3.8" and not tpsa["met"]  # 4.0
    assert rows["MAD logp (logp,tpsa jointly)"]["met"]  # 0.2 < 0.268
    assert rows["Spearman logp (logp,tpsa jointly)"]["target"] == ">= 0.9"
    assert {"SA mean (qed)", "SA mean (logp,tpsa)", "PAINS+Brenk pass (logp,tpsa)"} <= set(rows)


def test_an_objective_molgpt_did_not_report_is_never_met():
    res = _vector_result()
    res["objectives"], res["task"] = ["qed", "logp"], "qed,logp"
    res["methods"] = {k: _method(("qed", "logp"), {"qed": 0.0, "logp": 0.0})
                      for k in ("DT", "no conditioning")}
    rows = {r["metric"]: r for r in report.targets_table({"qed,logp": res})}
    qed = rows["MAD qed (qed,logp jointly)"]
    assert qed["molgpt"] is None and not qed["met"]  # MolGPT's joint task had no QED
    all_nan = {"qed,logp": {**res, "methods": {**res["methods"],
                                               "DT": _method(("qed", "logp"), validity=math.nan)}}}
    worst = {r["metric"]: r for r in report.targets_table(all_nan)}["validity (worst task)"]
    assert math.isnan(worst["ours"]) and not worst["met"]


def test_targets_markdown_says_yes_or_no():
    rows = [{"metric": "m", "ours": math.nan, "molgpt": None, "target": "< 1", "met": False},
            {"metric": "n", "ours": 0.5, "molgpt": 0.9, "target": "< 1", "met": True}]
    assert report.targets_markdown(rows).splitlines() == [
        "| metric | ours | MolGPT | target | met |", "|---|---|---|---|---|",
        "| m | — | — | < 1 | no |", "| n | 0.500 | 0.900 | < 1 | yes |"]


def test_fmt_digits_and_signs():
    assert report.fmt(0.5, 1) == "0.5" and report.fmt(2.0, 0) == "2"
    assert report.fmt(-0.1234) == "-0.123" and report.fmt(-123.45) == "-123.5"
    assert report.fmt(np.float32(0.25)) == "0.250" and report.fmt(np.int64(7)) == "7"
    assert report.fmt(np.bool_(False)) == "no" and report.fmt(-math.inf) == "—"


def test_json_safe_makes_strict_json_of_numpy_and_nan():
    obj = {"nan": math.nan, "f32": np.float32(np.nan), "inf": -np.inf, "ok": np.float32(0.5),
           "flag": np.bool_(True), "n": np.int32(4), "nested": ({1: (np.float64(2.0),)},),
           "text": "x", "none": None}
    safe = report.json_safe(obj)
    assert safe == {"nan": None, "f32": None, "inf": None, "ok": 0.5, "flag": True, "n": 4,
                    "nested": [{"1": [2.0]}], "text": "x", "none": None}
    assert type(safe["flag"]) is bool and type(safe["n"]) is int and type(safe["ok"]) is float
    assert json.loads(json.dumps(safe, allow_nan=False)) == safe


def test_write_json_is_strict_and_keeps_the_old_file_when_it_cannot(tmp_path):
    out = tmp_path / "result.json"
    report.write_json(out, {"mad": np.float64(np.nan), "steps": np.int64(3)})
    text = out.read_text()
    assert text == '{\n "mad": null,\n "steps": 3\n}\n' and "NaN" not in text
    with pytest.raises(TypeError):
        report.write_json(out, {"a set": {1, 2}})  # JSON holds no set
    assert out.read_text() == text  # the old file, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]  # no temporary left
