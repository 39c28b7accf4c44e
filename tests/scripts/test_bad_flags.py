"""Every script, run as a user runs it: a misspelt flag is one line naming the flag meant
(exit code 2), and ``--help`` answers without loading torch, RDKit, transformers or Ray,
the script's own options first."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT

HEAVY = ("torch", "rdkit", "transformers", "ray")
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONDONTWRITEBYTECODE": "1"}
# A script whose parser needs a heavy import reads its command line after it: slow.
SLOW = pytest.mark.slow


def _run(*args: str, importtime: bool = False) -> subprocess.CompletedProcess:
    cmd = [sys.executable, *(["-X", "importtime"] if importtime else []), *args]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=300)


@pytest.mark.parametrize("args, meant", [
    (["data/build_dataset.py", "--objectiv", "qed"], "--objective"),
    (["train.py", "--max_stpes", "3"], "--max_steps"),
    (["generate.py", "--targt", "0.9"], "--target"),
    (["generate.py", "--temprature", "0.7"], "--temperature"),  # a GenerationConfig flag
    (["online.py", "--budgit", "10"], "--budget"),
    (["online.py", "--method", "reinforce", "--num_env", "2"], "--num_envs"),
    (["tune.py", "--num_sampels", "2"], "--num_samples"),
    (["workbench.py", "suggest", "--dir", "W", "--oversampel", "2"], "--oversample"),
    (["workbench.py", "sugest", "--dir", "W"], "suggest"),
])
def test_a_misspelt_flag_is_one_line_with_the_flag_meant(args, meant, tmp_path):
    r = _run(*args)
    lines = r.stderr.splitlines()
    assert r.returncode == 2, r.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr[-2000:]
    assert f"did you mean {meant}?" in lines[0], lines[0]
    assert r.stdout == ""


def _imported(stderr: str) -> set[str]:
    """The top-level packages in a ``python -X importtime`` log."""
    return {line.rsplit("|", 1)[1].strip().split(".")[0]
            for line in stderr.splitlines() if line.startswith("import time:") and "|" in line}


@pytest.mark.parametrize("args, first", [
    (["data/build_dataset.py"], "--input"),
    (["train.py"], "--dataset"),
    (["generate.py"], "--model"),
    (["online.py"], "--method"),
    (["online.py", "--method", "ppo"], "--method"),
    (["workbench.py", "suggest"], "--dir"),
    (["workbench.py", "status"], "--dir"),
    (["tune.py"], "--dataset"),
    (["workbench.py", "init"], "--dir"),
])
def test_help_is_the_script_s_own_options_first_without_heavy_imports(args, first):
    r = _run(*args, "--help", importtime=True)
    assert r.returncode == 0, r.stderr[-2000:]
    loaded = sorted(_imported(r.stderr) & set(HEAVY))
    assert not loaded, f"{' '.join(args)} --help imported {loaded}"
    options = [line.split()[0] for line in r.stdout.splitlines() if line.startswith("  -")]
    assert options and options[0] == first, options[:3]
    assert options.index("-h,") > options.index(first)  # help's own flags come after them


def test_workbench_help_lists_its_commands_without_heavy_imports():
    r = _run("workbench.py", "--help", importtime=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert not _imported(r.stderr) & set(HEAVY)
    commands = [line.split()[0] for line in r.stdout.split("commands:\n", 1)[1].splitlines()
                if line.startswith("  ")]
    assert commands == ["init", "suggest", "observe", "retract", "update", "status"]
