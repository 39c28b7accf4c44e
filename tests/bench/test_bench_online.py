"""bench/online.py: one end-to-end smoke run as a subprocess (every method, a tiny budget) and
the JSON it writes; its cache of finished runs; its bad-flag errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "bench" / "online.py"
METHODS = ("random", "reinforce", "a2c", "ppo", "reinvent", "dt-offline", "dt-offline+data",
           "dt-online")
FIELDS = ("calls", "auc_top10", "top1", "top10", "top100", "intdiv", "qed_mean", "sa_mean",
          "pass_all", "wall_s", "curve")


def _smoke(tmp_path, out, *flags):
    cmd = [sys.executable, str(SCRIPT), "--smoke", "--work_dir", str(tmp_path / "work"),
           "--json", str(out), "--plot_dir", str(tmp_path / "plots"), "--no_progress",
           "--random_corpus", str(ROOT / "data" / "default_corpus.smi.gz"), *flags]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc


def test_smoke_run_writes_every_method(tmp_path):
    out = tmp_path / "online.json"
    proc = _smoke(tmp_path, out)
    assert "| budget | method |" in proc.stdout
    res = json.loads(out.read_text())
    assert res["mode"] == "smoke" and res["objectives"] == {"qed": "qed"}
    runs = res["runs"]["qed"]["40"]
    assert set(runs) == set(METHODS)
    for method, recs in runs.items():
        assert len(recs) == 1 and recs[0]["seed"] == 0
        rec = recs[0]
        assert all(k in rec for k in FIELDS), method
        assert 0 < rec["calls"] <= (40 if method != "dt-offline+data" else 40 + rec["dataset_calls"])
        assert 0 <= rec["auc_top10"] <= rec["top10"] <= rec["top1"] <= 1  # QED, held curve
        assert rec["top100"] is None  # fewer than 100 molecules: NaN, written as null
        assert len(rec["curve"]["calls"]) == len(rec["curve"]["top10"])
    for method in ("dt-offline", "dt-online"):  # how much of the top 10 the dataset held
        assert 0 <= runs[method][0]["top10_in_data"] <= 1
    data = res["datasets"]["qed"]["40"]
    assert data["scored_states"] == runs["dt-offline+data"][0]["dataset_calls"] > 0
    assert set(res["summary"]["qed"]["40"]["ppo"]["top10"]) == {"mean", "sd", "n"}
    assert (tmp_path / "plots" / "online-smoke-qed.png").stat().st_size > 0
    assert res["reused_runs"] == 0

    # the same profile again: every finished run comes from the cache, record for record
    again = tmp_path / "again.json"
    proc = _smoke(tmp_path, again)
    res2 = json.loads(again.read_text())
    assert res2["reused_runs"] == 7 and "(7 reused from the cache)" in proc.stdout
    assert res2["runs"] == res["runs"] and res2["datasets"] == res["datasets"]


def test_bad_flags_are_one_line_errors():
    for flags in (["--tasks", "nope"], ["--budgets", "x"], ["--methods", "dqn"]):
        proc = subprocess.run([sys.executable, str(SCRIPT), "--smoke", *flags],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, flags
        assert "Traceback" not in proc.stderr and "error:" in proc.stderr
