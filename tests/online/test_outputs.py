"""dt.online.outputs: what an online run writes, from a hand-made oracle log. The top-k curve
and its area (known answers, NaN handling), the best-compounds rows (order, columns, rounding)
and the call log's rows, and the curve's PNG written whole.

The k = 2 curve and the held-last-value area are in tests/scripts/test_online_script.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dt.chem.scores import describe
from dt.online.env import OracleCall
from dt.online.outputs import TOP_K, auc, best_rows, log_rows, plot_top_curve, top_k_curve

ASPIRIN = "CC(=O)Oc1ccccc1C(=O)O"


def _log() -> list[OracleCall]:
    """Four calls: two objectives (qed, logp), score = their sum; the third failed (NaN)."""
    rows = [("CCO", [0.41, -0.0014]), (ASPIRIN, [0.55, 1.3101]), ("C1CC1", [math.nan, 1.0]),
            ("c1ccccc1", [0.44, 1.6866])]
    return [OracleCall(call=i + 1, smiles=s, values=np.array(v), score=float(np.sum(v)))
            for i, (s, v) in enumerate(rows)]


def test_top_k_curve_is_the_mean_of_the_k_best_so_far():
    scores = [float(x) for x in range(1, 13)]  # 1 .. 12, increasing
    curve = top_k_curve(scores)  # k = 10 by default
    assert TOP_K == 10 and curve.shape == (12,)
    np.testing.assert_allclose(curve[:10], [np.mean(scores[:i + 1]) for i in range(10)])
    np.testing.assert_allclose(curve[10:], [np.mean(scores[1:11]), np.mean(scores[2:12])])
    assert (np.diff(curve) >= 0).all()  # the best so far never gets worse
    np.testing.assert_allclose(top_k_curve([3.0, 1.0, 2.0], k=1), [3.0, 3.0, 3.0])
    assert top_k_curve([]).shape == (0,)
    assert np.isnan(top_k_curve([math.nan, math.nan], k=3)).all()  # nothing found yet


def test_auc_cuts_at_the_budget_and_counts_nothing_found_as_zero():
    assert auc(np.array([1.0, 2.0, 3.0, 4.0]), 2) == pytest.approx(1.5)  # the budget's calls
    assert auc(np.array([math.nan, 1.0]), 2) == pytest.approx(0.5)
    assert math.isnan(auc(np.array([1.0]), 0)) and math.isnan(auc(np.array([]), 5))


def test_best_rows_rank_by_score_with_a_failed_score_last():
    rows = best_rows(_log(), ["qed", "logp"], n=4)
    assert [r["smiles"] for r in rows] == ["c1ccccc1", ASPIRIN, "CCO", "C1CC1"]
    assert [r["rank"] for r in rows] == [1, 2, 3, 4]
    assert [r["oracle_call"] for r in rows] == [4, 2, 1, 3]
    assert math.isnan(rows[-1]["score"]) and math.isnan(rows[-1]["qed"])
    # the objectives' own columns, then the descriptors they are not, then the call
    assert list(rows[0]) == ["rank", "smiles", "score", "qed", "logp", "sa", "mw", "tpsa",
                             "hbd", "hba", "oracle_call"]
    assert rows[0]["score"] == round(0.44 + 1.6866, 6) and rows[1]["logp"] == 1.3101
    assert rows[1]["mw"] == round(describe(ASPIRIN)["mw"], 4)
    assert len(best_rows(_log(), ["qed", "logp"], n=2)) == 2


def test_best_rows_break_ties_by_the_first_call():
    log = [OracleCall(call=i, smiles=s, values=np.array([0.5]), score=0.5)
           for i, s in ((1, "CCN"), (2, "CCO"))]
    assert [r["smiles"] for r in best_rows(log, ["qed"], 2)] == ["CCN", "CCO"]


def test_log_rows_add_each_objective_only_when_there_are_several():
    one = log_rows(_log()[:2], ["qed"])
    assert one == [{"call": 1, "smiles": "CCO", "score": round(0.41 - 0.0014, 6)},
                   {"call": 2, "smiles": ASPIRIN, "score": round(0.55 + 1.3101, 6)}]
    two = log_rows(_log(), ["qed", "logp"])
    assert list(two[0]) == ["call", "smiles", "score", "qed", "logp"]
    assert math.isnan(two[2]["qed"]) and two[2]["logp"] == 1.0


def test_the_curve_is_written_as_a_whole_png(tmp_path):
    out = tmp_path / "top10.png"
    plot_top_curve(str(out), top_k_curve([0.1, 0.5, math.nan, 0.7]), 10, "qed, seed 0")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["top10.png"]  # no temporary left
