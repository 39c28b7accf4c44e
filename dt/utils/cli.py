"""What the command-line scripts share: Ctrl-C ends them with one line, never a traceback;
progress bars that suit a terminal and a log file alike.

Each script calls :func:`quiet_interrupts` before its heavy imports (Ctrl-C while torch and
RDKit load just stops the process, there is nothing to clean up yet), and :func:`run` on its
``main``: from then on Ctrl-C raises ``KeyboardInterrupt`` as usual, so ``finally`` blocks run
(scoring workers are stopped, temporary files removed), and it ends as one line, exit 130.
This module imports only the standard library, so that it loads at once.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from collections.abc import Callable
from typing import NoReturn


def quiet_interrupts() -> None:
    """Until :func:`run` starts, let Ctrl-C stop the process at once, without a traceback."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill PID``), raised like Ctrl-C so that the same cleanup runs."""


def _terminate(signum, frame) -> None:
    raise Terminated()


def _default_sigterm() -> None:
    # A forked worker dies at once on SIGTERM, as before: a Python handler would wait for a
    # long RDKit call to return, and its parent does the cleanup.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


_fork_hook = False


def interrupt_code(err: KeyboardInterrupt) -> int:
    """The exit code of an interrupted script: 143 for SIGTERM, 130 for Ctrl-C."""
    return 143 if isinstance(err, Terminated) else 130


def run(main: Callable[[], int], interrupted: str = "interrupted") -> NoReturn:
    """``sys.exit(main())``; Ctrl-C prints ``interrupted`` on stderr and exits with 130, and
    SIGTERM the same with 143: ``finally`` blocks run either way (temporary outputs are
    removed, worker processes stopped)."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    global _fork_hook
    signal.signal(signal.SIGTERM, _terminate)
    if not _fork_hook:
        os.register_at_fork(after_in_child=_default_sigterm)
        _fork_hook = True
    try:
        code = main()
    except KeyboardInterrupt as err:
        print(interrupted, file=sys.stderr)
        code = interrupt_code(err)
    sys.exit(code)


LOG_INTERVAL_S = 30.0  # progress updates written to a file or pipe: one per 30 s


def bar_options() -> dict:
    """tqdm keyword arguments: none on a terminal; off a terminal (a log file, a pipe), a
    low update rate, so that a log gets a line every 30 s rather than kilobytes of carriage
    returns (tqdm's own convention for non-interactive output)."""
    try:
        interactive = sys.stderr.isatty()
    except (AttributeError, ValueError):  # closed or replaced stderr
        interactive = False
    return {} if interactive else {"mininterval": LOG_INTERVAL_S, "maxinterval": LOG_INTERVAL_S}


class UsageError(Exception):
    """A bad command line: reported as one line, exit code 2."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose own errors raise :class:`UsageError` (the script prints one
    line and exits 2) instead of printing usage and exiting itself."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(message)


def parse_bool(text: str) -> bool:
    """A true/false flag value (true/1/yes, false/0/no, any case); ArgumentTypeError else."""
    low = text.strip().lower()
    if low in ("true", "1", "yes"):
        return True
    if low in ("false", "0", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` with each flag's default, stated once: a help text that already says what
    its default is (it mentions "default") is left as it is."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        return text if "default" in text.lower() else super()._get_help_string(action)


def machine_info() -> dict:
    """What a benchmark or a model card records about the machine it ran on: processor,
    platform, CPU cores, Python, torch and its thread count, and the GPU if there is one."""
    import os
    import platform

    import torch

    info = {"processor": platform.processor() or platform.machine(),
            "platform": platform.platform(), "cpus": os.cpu_count(),
            "python": platform.python_version(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads()}
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name()
    return info


def machine_line(info: dict | None = None) -> str:
    """:func:`machine_info` as one line for a table caption."""
    m = info or machine_info()
    return (f"{m['processor']}, {m['cpus']} cpus, {m['platform']}, torch {m['torch']}, "
            f"{m['torch_threads']} threads" + (f", {m['gpu']}" if m.get("gpu") else ""))
