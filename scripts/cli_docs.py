#!/usr/bin/env python
"""Write docs/cli.md, the reference of every flag of every script, from the scripts' own
parsers: each section is what ``SCRIPT --help_markdown`` prints (``Parser.markdown``: per
settings group a table of flag, type, default and help text).

    python scripts/cli_docs.py           # rewrite docs/cli.md (atomically)
    python scripts/cli_docs.py --check   # exit 1, with one line, if docs/cli.md is stale

Each script is asked in a fresh interpreter, the way a user runs it: a script answers
``--help_markdown`` before its heavy imports where its parser allows it, and importing the
scripts here would load torch with them.
"""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run from a checkout

from dt.utils.cli import available_cores, quiet_interrupts, run  # noqa: E402
from dt.utils.files import write_text_atomic  # noqa: E402
from dt.utils.parser import HELP_MARKDOWN, Group, Parser, UsageError, usage_error  # noqa: E402
from dt.utils.settings import arg  # noqa: E402

DOCS = "docs/cli.md"
# In the order a user meets them: build a dataset, train, generate; then the other tools.
SCRIPTS = ("data/build_dataset.py", "train.py", "generate.py", "online.py", "tune.py",
           "workbench.py")
HEADER = f"""# Command-line reference

Every flag of every script, grouped as the script groups them, with its type, default and
help text. Generated from the scripts' settings dataclasses by `python scripts/cli_docs.py`;
do not edit it by hand (a test fails when it is stale).

Conventions, the same in every script (Hugging Face's `HfArgumentParser`): a boolean flag
takes `--flag`, `--flag true` or `--flag false`, and `--no_flag` where it defaults to true;
`--a_flag` may be spelt `--a-flag`; a misspelt flag is a one-line error naming the closest
valid one (exit code 2). `--help` lists a script's own options (in **bold** below where it
shows a selection), `--help_all` every one.

Scripts: {", ".join(f"`{s}`" for s in SCRIPTS)}.
"""


class DocsError(Exception):
    """A script that did not answer ``--help_markdown``: one line."""


@dataclass
class DocsArguments:
    """Where the reference goes."""

    check: bool = arg(False, "Write nothing: exit 1, with one line, if the file is not what "
                      "would be written.")
    out: str = arg(DOCS, "The file to write or check (relative paths: from the checkout's "
                   "root).")


def build_parser() -> Parser:
    """cli_docs.py's command line: DocsArguments."""
    return Parser("scripts/cli_docs.py", [Group(DocsArguments, "the reference")],
                  description=__doc__.split("\n\n")[0])


def section(script: str) -> str:
    """The Markdown section of one script: its ``--help_markdown``, with the checkout's own
    path taken out of defaults (the embedded corpus is a path under it); DocsError when the
    script fails."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    proc = subprocess.run([sys.executable, str(ROOT / script), HELP_MARKDOWN],
                          capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or [f"exit code {proc.returncode}"])[-1]
        raise DocsError(f"{script} {HELP_MARKDOWN} failed: {last}")
    return proc.stdout.replace(f"{ROOT}{os.sep}", "").strip()


def render() -> str:
    """docs/cli.md's text: the header, then each script's section (asked in parallel)."""
    with ThreadPoolExecutor(max_workers=max(1, min(3, available_cores()))) as pool:
        parts = list(pool.map(section, SCRIPTS))
    text = "\n\n".join([HEADER.strip(), *parts])
    return "\n".join(line.rstrip() for line in text.splitlines()) + "\n"


def stale_line(path: Path, expected: str) -> str | None:
    """Why ``path`` is not ``expected`` (one line, with the fix), or None when it is."""
    if not path.is_file():
        return f"{path} is missing: python scripts/cli_docs.py writes it"
    ours = path.read_text(encoding="utf-8")
    if ours == expected:
        return None
    old, new = ours.splitlines(), expected.splitlines()
    line = next((i for i, (a, b) in enumerate(zip(old, new), 1) if a != b),
                min(len(old), len(new)) + 1)
    return (f"{path} is stale (it differs from the scripts' flags at line {line}): "
            "python scripts/cli_docs.py rewrites it")


def main(argv: list[str] | None = None) -> int:
    try:
        (args,) = build_parser().parse(argv)
    except UsageError as err:
        return usage_error(err)
    path = Path(args.out) if Path(args.out).is_absolute() else ROOT / args.out
    try:
        text = render()
    except (DocsError, OSError, subprocess.TimeoutExpired) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.check:
        problem = stale_line(path, text)
        if problem:
            print(problem, file=sys.stderr)
            return 1
        return 0
    write_text_atomic(path, text)
    print(f"wrote {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}")
    return 0


if __name__ == "__main__":
    quiet_interrupts()
    run(main)
