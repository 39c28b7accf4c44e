"""The one switch for every molDT progress bar: on unless ``MOLDT_NO_PROGRESS`` says off (a
script's ``--no_progress`` sets it), so that the processes a script starts follow it too.

Imports only the standard library: the command-line parser (``dt.utils.parser``) and the
bars (``dt.utils.cli.bar_options``) both read it.
"""

from __future__ import annotations

import os

__all__ = ["NO_PROGRESS_ENV", "progress_enabled", "set_progress"]

NO_PROGRESS_ENV = "MOLDT_NO_PROGRESS"  # "1": every progress bar off (a script's --no_progress)


def set_progress(on: bool) -> None:
    """Turn every molDT progress bar on or off (a script's ``--no_progress``: off), in this
    process and the processes it starts, through the environment (:data:`NO_PROGRESS_ENV`)."""
    if on:
        os.environ.pop(NO_PROGRESS_ENV, None)
    else:
        os.environ[NO_PROGRESS_ENV] = "1"


def progress_enabled() -> bool:
    """Whether progress bars are on: :data:`NO_PROGRESS_ENV` is unset, empty or "0"."""
    return os.environ.get(NO_PROGRESS_ENV, "").strip() in ("", "0")
