"""dt.generate.evaluation and dt.generate.report: known answers on hand-made data, and the entry
point on the tiny fixture model (the targets are in test_targets.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dt.generate import evaluation, report


def test_evaluate_set_known_answers():
    smiles = ["CCO", "OCC", "c1ccccc1", ""]  # "OCC" is "CCO"; "" is an invalid rollout
    achieved = np.array([[0.4], [0.4], [0.3], [np.nan]])
    targets = np.array([[0.4], [0.5], [0.3], [0.2]])
    m = evaluation.evaluate_set(smiles, achieved, ["qed"], np.array([1.0]), targets=targets,
                                stopped=np.array([True, True, False, True]),
                                training={"CCO"}, reference={"qed_mean": 0.5},
                                tolerance={"qed": 0.05})
    assert m["n"] == 4 and m["validity"] == 0.75 and m["uniqueness"] == pytest.approx(2 / 3)
    assert m["novelty"] == 0.5 and m["stopped"] == 0.75  # benzene is new, ethanol is not
    assert m["ref_qed_mean"] == 0.5 and math.isnan(m["ref_sa_mean"]) and math.isnan(m["fcd"])
    assert math.isnan(m["unique@1000"]) and m["ring8_fraction"] == 0.0
    o = m["objectives"]["qed"]
    assert o["top1"] == pytest.approx(0.4) and math.isnan(o["top10"])
    assert o["mad"] == pytest.approx(0.1 / 3) and o["within_tol"] == pytest.approx(2 / 3)
    assert o["n_nan"] == 1 and o["mean_achieved"] == pytest.approx(1.1 / 3)
    blind = evaluation.evaluate_set(smiles, achieved, ["qed"], np.array([1.0]))
    assert math.isnan(blind["objectives"]["qed"]["mad"]) and math.isnan(blind["novelty"])
    low = evaluation.evaluate_set(smiles, achieved, ["sa"], np.array([-1.0]))
    assert low["objectives"]["sa"]["top1"] == pytest.approx(0.3)  # lower is better


def test_baselines_pick_from_the_dataset():
    smiles = ["C", "CC", "CCC", "CCCC", "CCCCC"]
    returns = np.array([[3.0, 1.0], [1.0, 5.0], [np.nan, 0.0], [2.0, 2.0], [0.5, 4.0]])
    signs = np.array([-1.0, 1.0])  # the first objective is lower-is-better (as SA)
    best = evaluation.best_of_dataset(smiles, returns, ["sa", "qed"], signs, 2)
    assert best["n"] == 2 and best["rollout_s"] == 0.0  # the top 2 by sa: 0.5 and 1.0
    assert best["objectives"]["sa"]["mean_achieved"] == pytest.approx(0.75)
    assert best["objectives"]["sa"]["top1"] == 0.5 and best["objectives"]["qed"]["top1"] == 5.0
    assert math.isnan(best["objectives"]["qed"]["mad"])  # no target, no MAD
    rng = np.random.default_rng(0)
    run = evaluation.no_conditioning(smiles, returns, 7, rng)
    assert len(run["smiles"]) == 7 and run["stopped"] is None  # with replacement: 7 > 5
    rows = [smiles.index(s) for s in run["smiles"]]
    np.testing.assert_array_equal(run["achieved"], returns[rows])


def test_data_at_the_targets_are_the_nearest_training_molecules():
    smiles = ["C", "CC", "CCC", "CCCC", "CCCCC"]
    one = np.array([[0.1], [0.5], [np.nan], [0.9], [0.45]])
    run = evaluation.data_at_targets(smiles, one, np.array([[0.5], [1.0]]), 2)
    # nearest first, per target in the sweep's order; the NaN row is never picked
    assert run["smiles"] == ["CC", "CCCCC", "CCCC", "CC"] and run["stopped"] is None
    np.testing.assert_array_equal(run["achieved"], one[[1, 4, 3, 1]])
    assert evaluation.data_at_targets(smiles, one, np.array([[0.0]]), 6)["smiles"] == \
        ["C", "CCCCC", "CC", "CCCC", "C", "CCCCC"]  # fewer than asked: repeated in order
    # two objectives: distance in units of each one's sd, so that the wide one (tpsa-like)
    # does not decide alone. In raw units the first row is nearer (0.5, 30) (0.5² + 0.5²
    # against 3²); per sd (0.41 and 46) the second is
    two = np.array([[0.0, 30.5], [0.5, 33.0], [1.0, 130.0]])
    assert evaluation.data_at_targets(smiles[:3], two, np.array([[0.5, 30.0]]), 1)["smiles"] \
        == ["CC"]
    with pytest.raises(ValueError, match="no training molecule"):
        evaluation.data_at_targets(["C"], np.array([[np.nan]]), np.array([[0.5]]), 1)


def test_drift_warnings():
    m = {"sa_mean": 4.0, "ref_sa_mean": 3.0, "qed_mean": 0.7, "ref_qed_mean": 0.75,
         "heavy_atoms_mean": 40.0, "ref_heavy_atoms_mean": 25.0}
    (line,) = evaluation.drift_warnings(["qed"], "DT", m)
    assert line.startswith("warning: qed / DT: mean SA 4.00 vs 3.00") and "heavy atoms 40.0" in line
    assert evaluation.drift_warnings(["sa"], "DT", {**m, "heavy_atoms_mean": 26.0}) == []


def _method(validity, mad, spearman=0.5) -> dict:
    """A hand-made evaluate_set result: every key the tables read."""
    m = {k: 0.5 for k in ("uniqueness", "unique@1000", "novelty", "internal_diversity",
                          "pass_all", "stopped", "qed_mean", "qed_sd", "sa_mean", "sa_sd",
                          "ref_qed_mean", "ref_qed_sd", "ref_sa_mean", "ref_sa_sd")}
    m.update(validity=validity, heavy_atoms_mean=20.0, ref_heavy_atoms_mean=21.0, fcd=None,
             ring8_fraction=0.0, ref_ring8_fraction=0.0, ref_pass_all=0.9)
    m["objectives"] = {"qed": {"top1": 0.9, "top10": 0.8, "top100": math.nan, "mad": mad,
                               "spearman": spearman, "within_tol": 0.25}}
    return m


def _result() -> dict:
    return {"task": "qed", "objectives": ["qed"],
            "dataset": {"train_molecules": 90, "validation_molecules": 10},
            "models": {"dt": {"dir": "m", "eval_trajectory": {"still_falling": True,
                                                              "eval_losses": [2.0, 1.5, 1.0]}}},
            "targets": {"how": "2 given targets", "per_target": 3, "n": 6},
            "tolerance": {"qed": 0.05},
            "methods": {"DT": _method(1.0, 0.04, 0.95), "no conditioning": _method(1.0, 0.1)},
            "extrapolation": None, "warnings": ["warning: made up"]}


def rows_of(res: dict) -> dict:
    return {r["metric"]: r for r in report.targets_table({"qed": res})}


def test_tables_of_a_hand_made_result():
    assert [report.fmt(v) for v in (None, math.nan, True, 3, 0.12345, 12.345, 123.45, "x")] == \
        ["—", "—", "yes", "3", "0.123", "12.35", "123.5", "x"]
    assert report.markdown(["a", "b"], [[1, None]]) == "| a | b |\n|---|---|\n| 1 | — |"
    res = _result()
    lines = report.objective_table(res).splitlines()
    assert lines[0] == ("| method | qed top1 | qed top10 | qed top100 | qed MAD | qed Spearman "
                        "| qed within ±0.050 |")
    assert lines[2] == "| DT | 0.900 | 0.800 | — | 0.040 | 0.950 | 0.250 |"
    assert report.set_table(res).splitlines()[-1].startswith(
        "| (training molecules) | — | — | — | — | — | 0.900 | — | 21.00 | 0.500 ± 0.500 |")
    text = report.task_report(res)
    assert text.startswith("\n## qed\n\nDataset: 90 training / 10 validation molecules.\n")
    assert "Training (" not in text  # no training records: no training table
    assert "note: DT's validation loss was still falling at the end (2.000 -> 1.500 -> 1.000)" \
        in text
    assert text.endswith("warning: made up") and report.extrapolation_table(res) is None
    rows = {r["metric"]: r for r in report.targets_table({"qed": res})}
    assert rows["MAD qed"]["met"] and rows["MAD qed"]["molgpt"] == 0.056  # 0.04 < 0.056
    assert rows["MAD qed below the no-conditioning floor"]["target"] == "< 0.100"
    assert rows["Spearman qed"]["met"] and rows["validity (worst task)"]["met"]
    sa, alerts = rows["SA mean (qed)"], rows["PAINS+Brenk pass (qed)"]
    assert sa["met"] and sa["target"] == "0.500 ± 0.15 (training molecules)"  # 0.5 vs 0.5
    assert not alerts["met"] and alerts["ours"] == 0.5  # 0.5 vs 0.9: more than 0.05 apart
    summary = report.summary_table({"qed": res}).splitlines()
    assert summary[0].startswith("| task | MAD | floor | MolGPT | Spearman |")
    # no data-at-the-targets row and no training record in this result: dashes, not errors
    assert summary[2] == ("| qed | 0.040 | 0.100 | 0.056 | 0.950 | 0.250 | 0.50 (0.50; —) "
                          "| 0.500 (0.900; —) | 0.000 | — | 0.500 | 0.500 | — | — | —, — |")
    res["methods"]["DT"]["pass_all"] = 0.86
    assert rows_of(res)["PAINS+Brenk pass (qed)"]["met"]  # within 0.05 of 0.9
    res["methods"]["DT"]["ref_pass_all"] = math.nan  # a result without the reference's
    assert not rows_of(res)["PAINS+Brenk pass (qed)"]["met"]
    assert "| MAD qed | 0.040 | 0.056 | < 0.056 | yes |" in report.targets_markdown(
        list(rows.values()))


def test_json_safe(tmp_path):
    out = tmp_path / "r.json"
    report.write_json(out, {"levels": np.array([[1.0], [np.inf]]), 2: (np.int64(3),)})
    assert json.loads(out.read_text()) == {"levels": [[1.0], [None]], "2": [3]}


def test_evaluate_a_checkpoint(tiny_model, tiny_dataset, tiny_dataset_multi):
    lines = []
    res = evaluation.evaluate(tiny_model, tiny_dataset, per_target=2, n_targets=2,
                              extrapolate=2, log=lines.append)
    assert list(res) == ["task", "objectives", "dataset", "models", "targets", "tolerance",
                         "methods", "extrapolation", "warnings", "seconds"]  # the bench's order
    assert res["task"] == "qed" and res["targets"]["n"] == 4 and lines[0].startswith("  rollouts: 4")
    assert list(res["methods"]) == ["DT", "DT constant R̂", "uniform random", "no conditioning",
                                    "data at the targets", "best of dataset"]  # no BC row
    for name, m in res["methods"].items():
        assert m["n"] == 4 and 0 <= m["validity"] <= 1, name
    assert res["tolerance"] == {"qed": 0.05}
    near = res["methods"]["data at the targets"]
    assert near["objectives"]["qed"]["mad"] <= res["methods"]["no conditioning"]["objectives"][
        "qed"]["mad"] and near["novelty"] == 0.0  # looked up, not generated
    assert 0 <= res["methods"]["DT"]["ref_pass_all"] <= 1
    assert set(res["extrapolation"]["methods"]) == {"DT", "DT constant R̂"}
    assert res["extrapolation"]["target"] > res["dataset"]["returns"]["qed"]["max"]
    assert res["models"]["dt"]["eval_trajectory"]["eval_steps"] == [3, 6]
    assert "## qed" in report.task_report(res)
    json.dumps(report.json_safe(res), allow_nan=False)
    given = evaluation.evaluate(tiny_model, tiny_dataset, targets=[0.5], per_target=2,
                                extrapolate=0, bc_model_dir=tiny_model)
    assert given["targets"]["how"] == "1 given target" and given["extrapolation"] is None
    assert "BC top 10%" in given["methods"]
    np.testing.assert_array_equal(given["targets"]["levels"], [[0.5]])
    with pytest.raises(ValueError, match="not the dataset's"):
        evaluation.evaluate(tiny_model, tiny_dataset_multi, per_target=1)


def test_prepare_screen_fits_a_surrogate_only_where_the_model_has_none(tiny_model,
                                                                      tiny_dataset):
    from dt.data.dataset import load_trajectories
    from dt.generate.policy import Policy

    policy, data = Policy.load(tiny_model), load_trajectories(tiny_dataset)
    own = policy.surrogate
    assert own is not None
    assert not [line for line in evaluation.prepare_screen(policy, data) if "surrogate" in line]
    assert policy.surrogate is own
    policy.surrogate = None
    lines = evaluation.prepare_screen(policy, data)
    assert any(line.startswith("surrogate fitted from the dataset") for line in lines)
    assert policy.surrogate is not None and policy.surrogate.linear is not None
