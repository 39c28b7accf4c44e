"""bench/sampling.py at a tiny size: the settings side by side; bad input is one line."""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.conftest import load_script, run_script

pytestmark = pytest.mark.slow  # rolls out the tiny model a few times


def run(*args: str) -> subprocess.CompletedProcess:
    return run_script("bench/sampling.py", *args)


def test_sampling_settings_smoke(tiny_guided_model, tiny_dataset, tmp_path):
    out = tmp_path / "s.json"
    args = ("--model", str(tiny_guided_model), "--dataset", str(tiny_dataset), "--targets", "2",
            "--per_target", "3", "--json", str(out))
    r = run(*args, "--settings=0.5:1:1,1.0:0.8:-,-:1:1:3x1,-:1:1:3:none", "--alerts", "5")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(out.read_text())
    # --alerts: a row has alerts exactly when some compound fails PAINS+Brenk, and no alert
    # is carried by more compounds than fail
    assert "| alert | T 0.5, k 1 |" in r.stdout and "data at the targets |" in r.stdout
    for row in res["rows"] + [{"alerts": res["at_targets_alerts"], **res["at_targets"]}]:
        fail = 1 - row["pass_all"]
        assert bool(row["alerts"]) == (fail > 0)
        assert all(0 < f <= fail + 1e-9 for f in row["alerts"].values())
    assert any(row["alerts"] for row in res["rows"])  # the tiny model's compounds carry some
    a, b, c, d = res["rows"]
    assert (a["temperature"], a["top_p"], a["guidance"], a["rerank"]) == (0.5, 1.0, 1.0, 1)
    assert (b["temperature"], b["top_p"]) == (1.0, 0.8)  # w "-": the model's own (none saved)
    assert (c["temperature"], c["rerank"]) == (0.7, 3)  # T "-": the model's own (uncalibrated)
    # the screen's preferences: generate.py's default unless the setting names them
    assert (a["prefers"], c["prefers"], d["prefers"]) == (None, "limits,novel", "none")
    # k 3x1: one draw of 3; k 3: generate.py's default, at most 4 draws of 3
    assert (a["draws"], a["rollouts_a_compound"]) == (1, 1.0)
    assert (c["draws"], c["rollouts_a_compound"]) == (1, 3.0)
    assert d["draws"] == 4 and 3 <= d["rollouts_a_compound"] <= 12
    for row in res["rows"]:
        assert row["n"] == 6 and 0 <= row["validity"] <= 1
        assert set(row["objectives"]) == {"qed"} and "novelty" in row
    assert "| T | top-p | w | k | prefers | rollouts a compound | MAD |" in r.stdout
    assert "| 0.7 | 1 | 1.0 | 3 | limits,novel | 3.00 |" in r.stdout
    assert "| 0.7 | 1 | 1.0 | 3x4 | none |" in r.stdout and "data at the targets: SA" in r.stdout
    assert 0 <= res["at_targets"]["pass_all"] <= 1 and res["at_targets"]["n"] == 6
    # the same seed gives the same rollouts: the first setting again, on its own
    again = tmp_path / "again.json"
    r2 = run(*args[:-1], str(again), "--settings", "0.5:1:1")
    assert r2.returncode == 0, r2.stderr[-2000:]
    assert json.loads(again.read_text())["rows"][0]["objectives"] == a["objectives"]


@pytest.mark.parametrize("settings, message", [("0.5:1", "is not T:top_p:w"),
                                               ("a:1:2", "is not T:top_p:w"),
                                               ("0.5:1:2:x", "k a whole number"),
                                               ("0.5:1:2:4xq", "k a whole number or KxD"),
                                               ("0.5:1:2:4:rings", "unknown rings"),
                                               ("0.5:1:2:4:none:x", "T:top_p:w[:k[:prefers]]"),
                                               ("", "no setting")])
def test_bad_settings_are_one_line(tiny_model, tiny_dataset, settings, message, capsys):
    # in-process (main's exit code and stderr); the real script's run is the test below
    code = load_script("bench/sampling.py").main(
        ["--model", str(tiny_model), "--dataset", str(tiny_dataset), f"--settings={settings}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0]


def test_negative_alerts_is_one_line(tiny_model, tiny_dataset, capsys):
    code = load_script("bench/sampling.py").main(
        ["--model", str(tiny_model), "--dataset", str(tiny_dataset), "--settings=0.5:1:1",
         "--alerts", "-1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--alerts must be at least 0" in err[0]


def test_a_bad_setting_through_the_real_script_has_no_traceback(tiny_model, tiny_dataset):
    r = run("--model", str(tiny_model), "--dataset", str(tiny_dataset), "--settings", "0.5:1")
    assert r.returncode == 2 and "is not T:top_p:w" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_a_model_without_surrogate_gets_one_for_a_single_draw_setting(tiny_model, tiny_dataset,
                                                                       tmp_path, capsys):
    # k 3x1 screens with one draw: the script must still fit the surrogate it needs
    import shutil
    old = tmp_path / "old"
    shutil.copytree(tiny_model, old, ignore=shutil.ignore_patterns("checkpoint-*"))
    shutil.rmtree(old / "surrogate")
    code = load_script("bench/sampling.py").main(
        ["--model", str(old), "--dataset", str(tiny_dataset), "--targets", "1",
         "--per_target", "2", "--settings=-:1:-:3x1"])
    out = capsys.readouterr().out
    assert code == 0 and "surrogate fitted from the dataset" in out
