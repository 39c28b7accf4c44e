"""What the command-line scripts share beyond reading their command line
(:mod:`dt.utils.parser`): Ctrl-C ending them with one line, never a traceback; progress bars
that suit a terminal and a log file alike; the checks made before any work (worker count,
output paths); and the machine a benchmark ran on.

Each script calls :func:`quiet_interrupts` before its heavy imports (Ctrl-C while torch and
RDKit load just stops the process, there is nothing to clean up yet), and :func:`run` on its
``main``: from then on Ctrl-C raises ``KeyboardInterrupt`` as usual, so ``finally`` blocks run
(scoring workers are stopped, temporary files removed), and it ends as one line, exit 130.

The parser's names (``Parser``, ``Group``, ``UsageError``, ...) are re-exported here, so that
``from dt.utils.cli import Parser`` keeps working. This module imports only the standard
library (and :mod:`dt.utils.files`), so that it loads at once.
"""

from __future__ import annotations

import errno
import functools
import os
import signal
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from dt.utils.parser import (CONFIG, HELP, HELP_ALL, HELP_MARKDOWN, Commands, Group,
                             HelpFormatter, OneLineParser, Parser, UsageError, answer_early,
                             parse_bool, usage_error)
from dt.utils.progress import NO_PROGRESS_ENV, progress_enabled, set_progress  # noqa: F401 (re-exported)

__all__ = [
    # the command line (dt.utils.parser)
    "CONFIG", "HELP", "HELP_ALL", "HELP_MARKDOWN", "Commands", "Group", "HelpFormatter",
    "OneLineParser", "Parser", "UsageError", "answer_early", "parse_bool", "usage_error",
    # interrupts, progress bars, resources and output paths, the machine
    "quiet_interrupts", "Terminated", "interrupt_code", "run", "storage_errors", "LOG_INTERVAL_S",
    "NO_PROGRESS_ENV", "set_progress", "progress_enabled", "bar_options", "available_cores",
    "cap_workers", "output_problem", "machine_info", "machine_line",
]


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


def storage_errors(main: Callable[..., int]) -> Callable[..., int]:
    """Decorate a script's ``main``: an OSError that storage raises mid-run (a full disk, a
    file-size or quota limit, an I/O error) becomes one line and exit code 2 instead of a
    traceback. Every writer is atomic (a temporary file renamed into place), so nothing the
    user had is lost or half-written."""

    @functools.wraps(main)
    def guarded(*args, **kwargs) -> int:
        try:
            return main(*args, **kwargs)
        except OSError as err:
            if err.errno not in _STORAGE_ERRORS:
                raise
            where = f" {err.filename}" if err.filename else ""
            print(f"error: cannot write{where}: {err.strerror or err}", file=sys.stderr)
            return 2
    return guarded


# What storage, rather than the program, can refuse mid-run
_STORAGE_ERRORS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EIO}


LOG_INTERVAL_S = 30.0  # progress updates written to a file or pipe: one per 30 s
class _Nowhere:
    """A text file that keeps nothing: where a bar switched off by :func:`set_progress` goes
    (its callers pass ``disable=`` themselves, so the switch cannot be a second one)."""

    def write(self, text: str) -> int:
        return len(text)

    def flush(self) -> None:
        pass


def bar_options() -> dict:
    """tqdm keyword arguments: none on a terminal; off a terminal (a log file, a pipe), a
    low update rate, so that a log gets a line every 30 s rather than kilobytes of carriage
    returns (tqdm's own convention for non-interactive output). With progress off
    (:func:`set_progress`), the bar is written nowhere."""
    if not progress_enabled():
        return {"file": _Nowhere(), "mininterval": LOG_INTERVAL_S, "maxinterval": LOG_INTERVAL_S}
    try:
        interactive = sys.stderr.isatty()
    except (AttributeError, ValueError):  # closed or replaced stderr
        interactive = False
    return {} if interactive else {"mininterval": LOG_INTERVAL_S, "maxinterval": LOG_INTERVAL_S}


# -- resources and output paths, checked before any work -------------------------------------------


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def cap_workers(n: int, flag: str = "--workers") -> int:
    """``n`` worker processes, or the cores available when ``n`` asks for more (with a
    one-line note on stderr): more processes than cores only add memory and switching."""
    cores = available_cores()
    if n > cores:
        print(f"note: {flag} {n} is more than the {cores} CPU cores available: using {cores}",
              file=sys.stderr)
        return cores
    return n


def output_problem(path: str | os.PathLike, directory: bool = False) -> str | None:
    """Why ``path`` cannot be written (as a file; ``directory``: as a directory to write
    into), checked before any work, or None. :mod:`dt.utils.files`' checks, then a probe: a
    temporary file created and removed in the nearest existing directory, which tells what
    permissions cannot (/proc and /sys refuse new files even to root; a read-only mount)."""
    from dt.utils.files import unwritable_dir_reason, unwritable_reason

    reason = (unwritable_dir_reason if directory else unwritable_reason)(path)
    if reason:
        return reason
    p = Path(path)
    where = p if directory and p.is_dir() else p.parent
    while not where.exists():
        where = where.parent
    try:
        fd, probe = tempfile.mkstemp(prefix=".moldt-probe-", dir=where)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        return f"{where} does not accept new files ({err.strerror or err})"
    return None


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
