"""bench/calibration.py at a tiny size: every draw chooses (T, w); bad input is one line."""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.conftest import load_script, run_script

pytestmark = pytest.mark.slow  # rolls out the tiny model a few dozen times


def run(*args: str) -> subprocess.CompletedProcess:
    return run_script("bench/calibration.py", *args)


def test_calibration_size_smoke(tiny_guided_model, tiny_dataset, tmp_path):
    out = tmp_path / "cal.json"
    r = run("--model", str(tiny_guided_model), "--dataset", str(tiny_dataset), "--sizes", "3,6",
            "--draws", "2", "--json", str(out), "--no_progress")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(out.read_text())
    assert set(res["schemes"]) == {"validation", "sweep"} and res["units"] == "objective"
    assert all(set(by_size) == {"3", "6"} for by_size in res["schemes"].values())
    for size in (s for by_size in res["schemes"].values() for s in by_size.values()):
        assert size["draws"] == 2 and len(size["choices"]) == 2
        mode = [size["mode"]["temperature"], size["mode"]["guidance"]]
        assert size["agree"] == size["choices"].count(mode) >= 1
        grid = {f"T={t:g},w={w:g}" for t in (0.5, 0.7, 1.0) for w in (1, 2, 4)}
        for draw in size["per_draw"]:
            assert draw["guidance"] in (1.0, 2.0, 4.0)
            # every pair of the grid measured, the chosen one among them
            assert grid <= set(draw["errors"])
            assert f"T={draw['temperature']:g},w={draw['guidance']:g}" in draw["errors"]
        # a setting every draw measured (each pair of the grid) has a spread
        every = set.intersection(*(set(d["errors"]) for d in size["per_draw"]))
        assert grid <= every <= set(size["error_sd"])
        assert set(size["error_sd"]) == set(size["error_mean"])
    assert "agree on" in r.stdout


@pytest.mark.parametrize("args, message", [
    (["--sizes", "0"], "--sizes"),
    (["--draws", "0"], "--draws"),
    (["--schemes", "grid"], "--schemes"),
])
def test_bad_input_is_one_line(args, message, tiny_guided_model, tiny_dataset, capsys):
    # in-process (main's exit code and stderr): a new interpreter per case costs seconds;
    # the real script's one-line errors are checked below
    code = load_script("bench/calibration.py").main(
        ["--model", str(tiny_guided_model), "--dataset", str(tiny_dataset), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0]


def test_a_prior_or_a_missing_model_is_one_line(tiny_prior, tiny_dataset, tmp_path, capsys):
    r = run("--model", str(tiny_prior), "--dataset", str(tiny_dataset))  # the real script
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1 and "no computed objective" in err[0], r.stderr
    code = load_script("bench/calibration.py").main(
        ["--model", str(tmp_path / "none"), "--dataset", str(tiny_dataset)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "not found" in err[0]
