"""What the command-line scripts share: Ctrl-C ends them with one line, never a traceback.

Each script calls :func:`quiet_interrupts` before its heavy imports (Ctrl-C while torch and
RDKit load just stops the process, there is nothing to clean up yet), and :func:`run` on its
``main``: from then on Ctrl-C raises ``KeyboardInterrupt`` as usual, so ``finally`` blocks run
(scoring workers are stopped, temporary files removed), and it ends as one line, exit 130.
This module imports only the standard library, so that it loads at once.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable
from typing import NoReturn


def quiet_interrupts() -> None:
    """Until :func:`run` starts, let Ctrl-C stop the process at once, without a traceback."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run(main: Callable[[], int], interrupted: str = "interrupted") -> NoReturn:
    """``sys.exit(main())``; Ctrl-C prints ``interrupted`` on stderr and exits with 130."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        code = main()
    except KeyboardInterrupt:
        print(interrupted, file=sys.stderr)
        code = 130
    sys.exit(code)
