"""bench/screen_draws.py at a tiny size: the screen's settings on one pool; bad input is one
line."""

from __future__ import annotations

import json

import pytest

from tests.conftest import load_script, run_script

pytestmark = pytest.mark.slow  # rolls out the tiny model once


def test_screen_draws_smoke(tiny_model, tiny_dataset, tmp_path):
    out = tmp_path / "d.json"
    r = run_script("bench/screen_draws.py", "--model", str(tiny_model), "--dataset",
                   str(tiny_dataset), "--k", "2", "--pool", "6", "--targets", "2",
                   "--per_target", "3", "--tolerances", "0,0.3,inf", "--descriptor_weight", "0",
                   "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads(out.read_text())
    rows = {row["setting"]: row for row in report["rows"]}
    q = report["spread_quarters"]["qed"]  # the surrogate's error by quarter of its spread
    assert len(q["mae"]) == 4 and q["upper"] == sorted(q["upper"]) and min(q["mae"]) >= 0
    # the whole pool's mean |error| is a mean of the quarters', and bounds the mean error
    assert min(q["mae"]) - 1e-12 <= q["all_mae"] <= max(q["mae"]) + 1e-12
    assert abs(q["mean_error"]) <= q["all_mae"] + 1e-12
    assert "mean |error| on the pool by quarter of its spread" in r.stdout
    # refitted without descriptors, as asked
    assert "surrogate refitted from" in r.stdout and report["descriptor_weight"] == 0
    assert list(rows) == [f"{s} u {u}" for u in (0, 1)
                          for s in ("k 2", "k 4", "k 6", "tol 0", "tol 0.3", "tol inf")]
    for u in (0, 1):
        row = {s: rows[f"{s} u {u}"] for s in ("k 2", "k 4", "k 6", "tol 0", "tol 0.3", "tol inf")}
        assert all(r["uncertainty"] == u for r in row.values())
        for m in (2, 4, 6):  # one draw of m: m rollouts a compound
            assert row[f"k {m}"]["rollouts_a_compound"] == m
        # tolerance 0 draws the whole pool, inf never draws again: the fixed settings' choices
        assert row["tol 0"]["objectives"] == row["k 6"]["objectives"]
        assert row["tol inf"]["objectives"] == row["k 2"]["objectives"]
        assert row["tol 0"]["rollouts_a_compound"] == 6
        assert row["tol inf"]["rollouts_a_compound"] == 2
        assert 2 <= row["tol 0.3"]["rollouts_a_compound"] <= 6
    assert "| setting | rollouts a compound | MAD |" in r.stdout


@pytest.mark.parametrize("args, message", [(["--k", "3", "--pool", "8"], "a multiple of it"),
                                           (["--tolerances", "x"], "comma-separated numbers"),
                                           (["--tolerances", "-1"], "numbers >= 0"),
                                           (["--uncertainties", "-1"], "--uncertainties must"),
                                           (["--descriptor_weight", "-1"],
                                            "--descriptor_weight must")])
def test_bad_input_is_one_line(tiny_model, tiny_dataset, args, message, capsys):
    # in-process (main's exit code and stderr); the real script's run is the test above
    code = load_script("bench/screen_draws.py").main(
        ["--model", str(tiny_model), "--dataset", str(tiny_dataset), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0]
