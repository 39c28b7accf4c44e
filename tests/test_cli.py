"""The scripts' shared entry point: exit codes, and Ctrl-C as one line."""

from __future__ import annotations

import signal

import pytest

from dt.cli import run


def test_run_exits_with_main_s_code():
    with pytest.raises(SystemExit) as stop:
        run(lambda: 2)
    assert stop.value.code == 2


def test_ctrl_c_is_one_line_and_exit_130(capsys):
    def main() -> int:
        raise KeyboardInterrupt

    previous = signal.getsignal(signal.SIGINT)
    try:
        with pytest.raises(SystemExit) as stop:
            run(main, "interrupted: nothing written")
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, previous)
    assert stop.value.code == 130
    assert capsys.readouterr().err == "interrupted: nothing written\n"
