"""Status (dt/campaign/status.py): rounds, the best per objective and per round, progress.png."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from tests.campaign.campaign_helpers import bare_workbench


def test_status_reports_the_best_and_top_means_by_round(tmp_path):
    wb = bare_workbench(tmp_path / "W", "column=clearance:lower")
    (tmp_path / "a.csv").write_text("smiles,clearance\nCCO,40\nCCCC,20\nCCN,30\n")
    wb.observe(tmp_path / "a.csv")
    pd.DataFrame({"round": [1, 1], "canonical": ["CCCl", "CCBr"]}).to_parquet(
        wb.dir / "suggestions.parquet")
    (tmp_path / "b.csv").write_text("smiles,clearance\nCCCl,10\nCCBr,50\n")
    wb.observe(tmp_path / "b.csv")
    st = wb.status()
    assert (st["rounds"], st["observations"], st["molecules"], st["suggested"]) == (1, 5, 5, 2)
    assert st["best"]["clearance"] == {"value": 10.0, "smiles": "CCCl", "round": 1}  # lower
    r0, r1 = st["per_round"]
    assert (r0["suggested"], r0["observed"], r1["suggested"], r1["observed"]) == (0, 3, 2, 2)
    assert r0["clearance"]["best"] == 20 and r0["clearance"]["top10_mean"] == 30
    assert r1["clearance"]["best"] == 10 and r1["clearance"]["best_so_far"] == 10
    assert r1["clearance"]["top10_so_far"] == 30  # all five, mean
    assert st["unsuggested_observations"] == 3 and st["model"] is None
    assert (wb.dir / "progress.png").stat().st_size > 0
    assert "png" not in wb.status(png=False)


def test_best_and_top_mean_skip_missing_values():
    from dt.campaign.status import best, top_mean

    v = np.array([1.0, np.nan, 3.0, 2.0])
    assert best(v, 1) == 3 and best(v, -1) == 1
    assert top_mean(v, 1, k=2) == 2.5 and top_mean(v, -1, k=2) == 1.5
    assert math.isnan(best(np.array([np.nan]), 1)) and math.isnan(top_mean(np.zeros(0), 1))
