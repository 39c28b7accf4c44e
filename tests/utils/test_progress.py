"""The progress switch: MOLDT_NO_PROGRESS, set by a script's --no_progress."""

from __future__ import annotations

import os
import subprocess
import sys

from dt.utils.progress import NO_PROGRESS_ENV, progress_enabled, set_progress
from tests.conftest import ROOT


def test_the_switch_reads_and_sets_the_environment(monkeypatch):
    monkeypatch.delenv(NO_PROGRESS_ENV, raising=False)
    assert progress_enabled()
    for value, on in (("1", False), ("0", True), ("", True), ("yes", False)):
        monkeypatch.setenv(NO_PROGRESS_ENV, value)
        assert progress_enabled() is on, value
    set_progress(False)
    assert os.environ[NO_PROGRESS_ENV] == "1" and not progress_enabled()
    set_progress(True)
    assert NO_PROGRESS_ENV not in os.environ and progress_enabled()


def test_no_progress_on_a_command_line_reaches_the_processes_a_script_starts(monkeypatch):
    """The parser's --no_progress sets the switch; a child process sees it."""
    monkeypatch.delenv(NO_PROGRESS_ENV, raising=False)
    code = ("import sys, subprocess; sys.path.insert(0, '.')\n"
            "from dt.utils.parser import Parser, Group\n"
            "from dt.generate.config import GenerationConfig\n"
            "Parser('x', [Group(GenerationConfig, 'g')]).parse(['--no_progress'])\n"
            "print(subprocess.run([sys.executable, '-c', 'from dt.utils.progress import "
            "progress_enabled; print(progress_enabled())'], capture_output=True, text=True)"
            ".stdout.strip())")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       timeout=60, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"
