"""The scripts' shared entry point: exit codes, Ctrl-C or SIGTERM as one line, and the
parser's names still importable from here."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from typing import Literal

import pytest

from tests.conftest import ROOT
from tests.processes import assert_gone, children
from dt.utils.cli import run
from dt.utils.parser import Parser


def test_cli_and_parser_load_only_the_standard_library():
    """Both load at once (a script's --help waits for nothing else), and the parser's names
    are still importable from dt.utils.cli."""
    code = ("import sys; import dt.utils.cli as cli, dt.utils.parser as parser; "
            "assert all(getattr(cli, n) is getattr(parser, n) for n in ('Parser', 'Commands', "
            "'Group', 'UsageError', 'answer_early', 'usage_error', 'HelpFormatter', "
            "'HELP_MARKDOWN')), 're-export'; "
            "extra = sorted({m.split('.')[0] for m in sys.modules} - set(sys.stdlib_module_names) "
            "- {'dt', '__main__', '_distutils_hack'} - {m for m in sys.modules if m.startswith('_')}); "
            "assert not extra, extra")
    proc = subprocess.run([sys.executable, "-S", "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_run_exits_with_main_s_code():
    previous = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        with pytest.raises(SystemExit) as stop:
            run(lambda: 2)
    finally:
        signal.signal(signal.SIGINT, previous[0])
        signal.signal(signal.SIGTERM, previous[1])
    assert stop.value.code == 2


def test_ctrl_c_is_one_line_and_exit_130(capsys):
    def main() -> int:
        raise KeyboardInterrupt

    previous = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        with pytest.raises(SystemExit) as stop:
            run(main, "interrupted: nothing written")
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, previous[0])
        signal.signal(signal.SIGTERM, previous[1])
    assert stop.value.code == 130
    assert capsys.readouterr().err == "interrupted: nothing written\n"


@pytest.mark.skipif(not os.path.exists("/proc/self/task"), reason="needs Linux's /proc")
def test_sigterm_during_a_build_cleans_up_like_ctrl_c(tmp_path):
    """kill PID while build_dataset.py works: one line, exit 143, no temporary directory and
    no worker process left behind."""
    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, str(ROOT / "data/build_dataset.py"), "--out",
                             str(out), "--max_molecules", "4000", "--workers", "2",
                             "--no_progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=tmp_path)
    deadline = time.time() + 120
    while time.time() < deadline and not (list(tmp_path.glob(".o.tmp-*"))
                                          and len(children(proc.pid)) >= 2):
        time.sleep(0.2)  # until the build has its temporary directory and its workers
    workers = children(proc.pid)
    assert workers and proc.poll() is None, "the build ended before it could be signalled"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143
    assert err.strip().count("\n") == 0 and "Traceback" not in err and "interrupted" in err
    assert not out.exists() and not list(tmp_path.glob(".o.*"))
    assert_gone(workers, "a terminated build", timeout=1)


@dataclasses.dataclass
class Odd:
    """Odd settings."""

    steps: int = dataclasses.field(default=13, metadata={"help": "Steps."})
    rate: float | None = dataclasses.field(default=None, metadata={"help": "Rate."})
    bar: bool = dataclasses.field(default=True, metadata={"help": "A bar."})
    mode: Literal["a", "b"] = dataclasses.field(default="a", metadata={"help": "Mode."})
    names: list[str] = dataclasses.field(default_factory=list, metadata={"help": "Names."})


def test_the_flag_reference_gives_each_flag_s_type_and_default():
    rows = [line for line in Parser("odd.py", [Odd]).markdown().splitlines()
            if line.startswith("| `")]
    assert rows == ["| `--steps` | int | `13` | Steps. |",
                    "| `--rate` | float | `None` | Rate. |",
                    "| `--bar` / `--no_bar` | bool | `True` | A bar. |",
                    "| `--mode` | choice | `a` | Mode. Choices: `a`, `b`. |",
                    "| `--names` | text ... | `[]` | Names. |"]
