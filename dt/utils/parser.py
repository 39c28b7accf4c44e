"""A script's command line from its settings dataclasses: :class:`Parser` (and
:class:`Commands`, for a script with subcommands) turns each dataclass field into a flag,
its type, default and ``help`` metadata into the flag's, by Hugging Face's
``HfArgumentParser`` conventions (``--output_dir``, ``--learning_rate``; ``--flag``, ``--flag
false`` and ``--no_flag`` for a boolean).

A misspelt or unknown flag is one line naming the closest valid one, exit code 2
(:class:`UsageError`, :func:`usage_error`). ``--help`` lists a script's own options,
``--help_all`` all of them, and the hidden ``--help_markdown`` the flag reference that
``scripts/cli_docs.py`` writes to docs/cli.md; scripts answer all three before their heavy
imports (:func:`answer_early`).

Imports only the standard library (and dt.utils.files and dt.utils.progress, which import
nothing else), so that ``--help`` and a bad flag are answered at once.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import enum
import re
import sys
import types
import typing
from collections.abc import Callable, Collection, Sequence
from typing import Any, NoReturn

from dt.utils.files import read_json
from dt.utils.progress import set_progress


class UsageError(Exception):
    """A bad command line: reported as one line, exit code 2."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose own errors raise :class:`UsageError` (the script prints one
    line and exits 2) instead of printing usage and exiting itself. A negative number in
    exponent form (``--target -1e3``) is read as a value, as ``-5`` and ``-0.5`` are: no
    molDT flag looks like a number."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        # argparse's own pattern (``^-\d+$|^-\d*\.\d+$``) misses "-1e3" and "-2.5E-1"
        self._negative_number_matcher = _NEGATIVE_NUMBER

    def error(self, message: str) -> NoReturn:
        raise UsageError(message)


_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def closest(name: str, names: Sequence[str]) -> str | None:
    """The one of ``names`` closest to a misspelt ``name`` (difflib's ratio at least 0.6), or
    None: every "did you mean" of the command lines and settings files."""
    close = difflib.get_close_matches(name, list(names), n=1, cutoff=0.6)
    return close[0] if close else None


def parse_bool(text: str | bool) -> bool:
    """A true/false flag value (true/t/yes/y/1, false/f/no/n/0, any case, as
    ``HfArgumentParser`` reads them); ArgumentTypeError else."""
    if isinstance(text, bool):
        return text
    low = text.strip().lower()
    if low in ("true", "t", "yes", "y", "1"):
        return True
    if low in ("false", "f", "no", "n", "0"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


# A help text that states its default: "Default: ...", "Default 0.1", "(default: ...)",
# "'auto' (default)", "Off by default".
_STATES_DEFAULT = re.compile(r"[Dd]efault( ?:| \d| is)|\(default\)|by default")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` with each flag's default, stated once: a help text that already says what
    its default is (it mentions "default") is left as it is, and so is one whose default is
    None (not set)."""

    def __init__(self, prog: str, indent_increment: int = 2, max_help_position: int = 30,
                 width: int | None = None):
        super().__init__(prog, indent_increment, max_help_position, width)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if _STATES_DEFAULT.search(text) or action.default is None:
            return text
        return super()._get_help_string(action)


def _brief(text: str) -> str:
    """A help text cut for ``--help``: its first sentence, and the one that states the
    default if there is one (``--help_all`` and docs/cli.md give it whole)."""
    sentences = re.split(r"(?<=[.!?])\s+(?=[A-Z('])", text.strip())
    default = next((t for t in sentences[1:] if t.startswith("Default")), None)
    return " ".join([sentences[0]] + ([default] if default else []))


def usage_error(err: Exception | str) -> int:
    """Print a bad command line's one line (``error: ...``) on stderr; returns exit code 2."""
    print(f"error: {err}", file=sys.stderr)
    return 2


HELP = ("-h", "--help")
HELP_ALL = "--help_all"
NO_PROGRESS = "--no_progress"  # every script: its progress bars off
# Hidden: each script's flag reference in Markdown, what scripts/cli_docs.py puts in docs/cli.md.
HELP_MARKDOWN = "--help_markdown"
CONFIG = "--config"


@dataclasses.dataclass
class Group:
    """One settings dataclass on a command line: each of its fields (``only``: those) is a
    flag. ``unset``: every flag of the group defaults to None (not given), and this text ends
    its help (workbench.py update: "Default: the value recorded at init.")."""

    cls: type
    title: str | None = None
    only: tuple[str, ...] | None = None
    unset: str | None = None

    @property
    def heading(self) -> str:
        """The title, else the first line of the class's docstring."""
        return self.title or (self.cls.__doc__ or self.cls.__name__).strip().splitlines()[0]

    def fields(self) -> list[tuple[dataclasses.Field, Any]]:
        """(field, its resolved type) of every flag of the group, in the class's order."""
        hints = typing.get_type_hints(self.cls)
        return [(f, hints[f.name]) for f in dataclasses.fields(self.cls)
                if f.init and (self.only is None or f.name in self.only)]


def _is_union(kind: Any) -> bool:
    return typing.get_origin(kind) in (typing.Union, types.UnionType)


def _choice_type(choices: Sequence) -> Callable[[str], Any]:
    """A flag's text to the choice it names (an Enum's value, a Literal's member)."""
    by_text = {str(c): c for c in choices}
    return lambda text: by_text.get(text, text)


_METAVARS = {int: "INT", float: "FLOAT", str: "TEXT", parse_bool: "BOOL"}
_TYPE_NAMES = {int: "int", float: "float", str: "text", parse_bool: "bool"}


def _type_name(kwargs: dict) -> str:
    """A flag's value type in docs/cli.md: int, float, text, bool, choice (its choices are
    listed in its help), followed by " ..." for a flag that takes several values."""
    name = "choice" if "choices" in kwargs else _TYPE_NAMES.get(kwargs.get("type"), "value")
    return f"{name} ..." if kwargs.get("nargs") in ("+", "*") else name


def _flag(f: dataclasses.Field, kind: Any) -> tuple[dict, Any, bool]:
    """(add_argument keywords without the default, the default, whether a --no_NAME flag
    turns it off) of one dataclass field, by ``HfArgumentParser``'s rules: X | None is X; a
    Literal or Enum gives choices; a bool takes an optional true/false; a list takes one or
    more values."""
    kwargs = {k: v for k, v in f.metadata.items() if k in ("help", "choices", "const", "nargs",
                                                             "metavar")}
    default = (f.default if f.default is not dataclasses.MISSING else
               f.default_factory() if f.default_factory is not dataclasses.MISSING else
               dataclasses.MISSING)
    if _is_union(kind):
        args = typing.get_args(kind)
        if str not in args and (len(args) != 2 or type(None) not in args):
            raise TypeError(f"{f.name}: a flag has one type (X or X | None), not {kind}")
        if type(None) not in args:  # str | Enum and the like: the non-str member
            kind = args[0] if args[1] is str else args[1]
        elif bool not in args:
            kind = args[0] if args[1] is type(None) else args[1]
    origin = typing.get_origin(kind) or kind
    optional_bool = _is_union(kind) and set(typing.get_args(kind)) == {bool, type(None)}
    off = False
    if origin is typing.Literal or (isinstance(kind, type) and issubclass(kind, enum.Enum)):
        choices = list(typing.get_args(kind)) if origin is typing.Literal else [x.value for x in kind]
        kwargs.update(choices=choices, type=_choice_type(choices))
    elif kind is bool or optional_bool:
        kwargs["type"] = parse_bool
        if kind is bool or default not in (None, dataclasses.MISSING):
            kwargs.update(nargs="?", const=True)  # --flag alone is true
            default = False if default is dataclasses.MISSING else default
        off = default is True
    elif isinstance(origin, type) and issubclass(origin, list):
        kwargs["type"] = typing.get_args(kind)[0]
        kwargs.setdefault("nargs", "+")
    else:
        kwargs["type"] = kind
    return kwargs, default, off


class Parser:
    """A script's command line over its settings dataclasses, one :class:`Group` each.

    :meth:`parse` returns one instance per group (a dict of the given values for an
    ``unset`` group). ``brief``: the fields ``--help`` shows (None: all), first the script's
    own; ``--help_all`` shows every one, and ``more`` is said after the brief list (e.g. that
    every Trainer flag works too). ``config``: the group class whose fields ``--config
    FILE.json`` may set (flags still win); the class reads the file's dict with
    ``from_dict`` when it has one. ``answers_help_all`` False: ``--help_all`` is left to a
    fuller parser (train.py's, once transformers is imported)."""

    def __init__(self, prog: str, groups: Sequence[Group | type], description: str = "",
                 brief: Sequence[str] | None = None, more: str = "", config: type | None = None,
                 answers_help_all: bool = True):
        self.prog, self.description, self.more = prog, description, more
        self.groups = [g if isinstance(g, Group) else Group(g) for g in groups]
        self.brief, self.config, self.answers_help_all = brief, config, answers_help_all
        names = [f.name for g in self.groups for f, _ in g.fields()]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise TypeError(f"{prog}: flags declared twice: {', '.join(twice)}")

    def names(self) -> list[str]:
        """Every field name, group by group."""
        return [f.name for g in self.groups for f, _ in g.fields()]

    def _argparser(self, for_help: bool, shown: Collection[str] | None = None
                   ) -> argparse.ArgumentParser:
        """The argparse parser: for parsing, every default suppressed (so that only the flags
        given come back) and the hyphenated spellings too; for help, the fields ``shown``."""
        positional = [f.name for g in self.groups for f, _ in g.fields()
                      if f.metadata.get("positional")]
        ap = OneLineParser(prog=self.prog, description=self.description, add_help=False,
                           formatter_class=HelpFormatter, allow_abbrev=False,
                           usage=" ".join([self.prog, "[options]", *positional]))
        for g in self.groups:
            section = ap.add_argument_group(g.heading + (f" (also from {CONFIG} FILE.json)"
                                                         if g.cls is self.config else ""))
            for f, kind in g.fields():
                if shown is not None and f.name not in shown:
                    continue
                kwargs, default, off = _flag(f, kind)
                if shown is not None and kwargs.get("help"):
                    kwargs["help"] = _brief(kwargs["help"])
                if g.unset:
                    default = None
                    kwargs["help"] = f"{kwargs.get('help', '')} {g.unset}".strip()
                if for_help and "choices" not in kwargs:  # the value's kind, not its name
                    kwargs.setdefault("metavar", _METAVARS.get(kwargs.get("type"), "VALUE"))
                if not for_help:
                    kwargs["default"] = argparse.SUPPRESS
                elif default is not dataclasses.MISSING:
                    kwargs["default"] = default
                if f.metadata.get("positional"):
                    if for_help:
                        kwargs.pop("default", None)
                    section.add_argument(f.name, **kwargs)
                    continue
                if default is dataclasses.MISSING:
                    kwargs["required"] = True
                spellings = [f"--{f.name}"]
                if "_" in f.name and not for_help:
                    spellings.append(f"--{f.name.replace('_', '-')}")
                section.add_argument(*spellings, dest=f.name, **kwargs)
                if off:
                    section.add_argument(*[s.replace("--", "--no_", 1) for s in spellings],
                                         action="store_false", dest=f.name,
                                         default=argparse.SUPPRESS,
                                         help=argparse.SUPPRESS if for_help else None)
        extra = ap.add_argument_group("help")
        extra.add_argument(*HELP, action="store_true", default=argparse.SUPPRESS,
                           help="These options.")
        extra.add_argument(HELP_ALL, action="store_true", default=argparse.SUPPRESS,
                           help="Every option, each help in full.")
        if self._own_no_progress():
            extra.add_argument(NO_PROGRESS, action="store_true", default=argparse.SUPPRESS,
                               help="No progress bars (for a log file): the same as "
                                    "MOLDT_NO_PROGRESS=1.")
        if self.config is not None:
            extra.add_argument(CONFIG, metavar="FILE.json", default=argparse.SUPPRESS,
                               help=f"{self.config.__name__} settings from a JSON file "
                                    "(docs/cli.md); flags given beside it win.")
        return ap

    def _own_no_progress(self) -> bool:
        """Whether the parser adds ``--no_progress``: every script has it, except one whose
        settings have a ``progress`` field (its ``--no_progress`` is that field's)."""
        return "progress" not in self.names()

    def format_help(self, full: bool = False) -> str:
        """``--help`` (the brief fields) or, ``full``, ``--help_all`` (every one)."""
        shown = None if full or self.brief is None else set(self.brief)
        ap = self._argparser(for_help=True, shown=shown)
        hidden = 0 if shown is None else sum(n not in shown for n in self.names())
        tail = []
        if hidden:
            tail.append(f"{hidden} more options: --help_all lists every one, each help in "
                        "full (docs/cli.md).")
        elif shown is not None:
            tail.append("--help_all gives each help in full (docs/cli.md).")
        if self.more and not full:
            tail.append(self.more)
        ap.epilog = " ".join(tail) or None
        return ap.format_help()

    def help_text(self, argv: Sequence[str]) -> str | None:
        """What a help flag in ``argv`` asks for (--help_markdown, --help_all, --help), or None."""
        if HELP_MARKDOWN in argv:
            return self.markdown()
        if HELP_ALL in argv:
            return self.format_help(full=True) if self.answers_help_all else None
        if any(a in HELP for a in argv):
            return self.format_help()
        return None

    def option_names(self) -> list[str]:
        """Every flag spelling a user might have meant (for "did you mean")."""
        out = ([*HELP[1:], HELP_ALL] + ([CONFIG] if self.config is not None else [])
               + ([NO_PROGRESS] if self._own_no_progress() else []))
        for g in self.groups:
            for f, kind in g.fields():
                if not f.metadata.get("positional"):
                    out.append(f"--{f.name}")
                    if _flag(f, kind)[2]:
                        out.append(f"--no_{f.name}")
        return out

    def unknown(self, extra: Sequence[str]) -> str:
        """The one line for arguments no flag takes: the first unknown flag and the closest
        valid one."""
        flag = next((a for a in extra if a.startswith("-")), None)
        if flag is None:
            return f"unexpected argument {extra[0]!r} (see --help)"
        name = flag.split("=", 1)[0]
        close = closest(name.replace("-", "_").replace("__", "--", 1), self.option_names())
        return (f"unrecognized argument {name} "
                + (f"(did you mean {close}?)" if close else "(see --help)"))

    def parse(self, argv: Sequence[str] | None = None, tolerate: Collection[str] = ()) -> tuple:
        """The settings of ``argv`` (default ``sys.argv[1:]``): one instance per group.
        A help flag prints its text and exits 0; a bad command line raises UsageError (one
        line: an unknown flag names the closest valid one). ``tolerate``: flags of a fuller
        parser that this one lets pass, their values unchecked (:func:`answer_early`)."""
        argv = list(sys.argv[1:] if argv is None else argv)
        text = self.help_text(argv)
        if text is not None:
            print(text, end="")
            raise SystemExit(0)
        given, extra = self._argparser(for_help=False).parse_known_args(argv)
        if tolerate:  # the fuller parser's flags, and the values after them
            extra = [a for a in extra if a.startswith("-") and a.split("=", 1)[0] not in tolerate]
        if extra:
            raise UsageError(self.unknown(extra))
        given = vars(given)
        for key in ("help", "help_all"):
            given.pop(key, None)
        if given.pop("no_progress", False) and self._own_no_progress():
            set_progress(False)
        from_file = self._read_config(given.pop("config")) if "config" in given else {}
        out = []
        for g in self.groups:
            names = [f.name for f, _ in g.fields()]
            if g.unset:
                out.append({n: given.get(n) for n in names})
                continue
            values = {**(from_file if g.cls is self.config else {}),
                      **{n: given[n] for n in names if n in given}}
            try:
                out.append(g.cls(**values))
            except (ValueError, TypeError) as err:  # a settings class's own checks
                raise UsageError(str(err).strip().splitlines()[0]) from None
        return tuple(out)

    def _read_config(self, path: str) -> dict:
        """The ``--config`` file's settings as field values; UsageError (one line) if it
        cannot be read or names something that is no setting."""
        data = read_json(path, UsageError, what=f"{CONFIG} {path}")
        try:
            if hasattr(self.config, "from_dict"):
                return dataclasses.asdict(self.config.from_dict(data))
            names = [f.name for f in dataclasses.fields(self.config)]
            bad = [k for k in data if k not in names]
            if bad:
                close = closest(bad[0], names)
                raise ValueError(f"no setting {bad[0]!r}"
                                 + (f" (did you mean {close}?)" if close else ""))
            return dict(data)
        except (ValueError, TypeError) as err:
            raise UsageError(f"{CONFIG} {path}: {err}") from None

    def markdown(self, level: int = 2) -> str:
        """The flag reference of docs/cli.md: per group a table of flag, type, default and
        help."""
        head = "#" * level
        lines = [f"{head} `{self.prog}`", ""]
        if self.description:
            lines += [self.description.strip(), ""]
        brief = set(self.brief) if self.brief is not None else None
        if brief is not None:
            lines += [f"`--help` shows the {len(brief)} flags in **bold**; `--help_all` shows "
                      "every one.", ""]
        for g in self.groups:
            lines += [f"{head}# {g.heading}", ""]
            if g.cls is self.config:
                lines += [f"Also settable from `{CONFIG} FILE.json` (flags given beside it win).",
                          ""]
            lines += ["| flag | type | default | meaning |", "|---|---|---|---|"]
            for f, kind in g.fields():
                kwargs, default, off = _flag(f, kind)
                flag = f.name if f.metadata.get("positional") else f"--{f.name}"
                flag = f"**`{flag}`**" if brief is not None and f.name in brief else f"`{flag}`"
                if off:
                    flag += f" / `--no_{f.name}`"
                shown = ("given at init" if g.unset else "required"
                         if default is dataclasses.MISSING else f"`{default}`")
                text = (kwargs.get("help") or "").replace("%%", "%")
                if g.unset:
                    text = f"{text} {g.unset}".strip()
                if kwargs.get("choices"):
                    text += " Choices: " + ", ".join(f"`{c}`" for c in kwargs["choices"]) + "."
                lines.append(f"| {flag} | {_type_name(kwargs)} | {shown} | "
                             f"{text.replace('|', '&#124;')} |")
            lines.append("")
        if self.more:
            lines += [self.more, ""]
        return "\n".join(lines)


class Commands:
    """A script with subcommands (workbench.py): ``PROG COMMAND [options]``, each command a
    :class:`Parser`, or a function that makes one when the command is used (its settings
    classes may take a heavy import). :meth:`parse` returns (command, its settings)."""

    def __init__(self, prog: str, commands: dict[str, tuple[str, Parser | Callable[[], Parser]]],
                 description: str = ""):
        self.prog, self.commands, self.description = prog, dict(commands), description

    def parser(self, name: str) -> Parser:
        """The parser of command ``name`` (made on first use)."""
        text, parser = self.commands[name]
        if not isinstance(parser, Parser):
            parser = parser()
            self.commands[name] = (text, parser)
        return parser

    def format_help(self) -> str:
        width = max(map(len, self.commands))
        return "\n".join([f"usage: {self.prog} COMMAND [options]", "", self.description, "",
                          "commands:",
                          *(f"  {name:<{width}}  {text}" for name, (text, _) in self.commands.items()),
                          "", f"{self.prog} COMMAND --help lists the options of one command.", ""])

    def help_text(self, argv: Sequence[str]) -> str | None:
        """What a help flag asks for: one command's help after its name, else the list."""
        if argv and argv[0] in self.commands:
            return self.parser(argv[0]).help_text(argv[1:])
        if HELP_MARKDOWN in argv:
            return self.markdown()
        if any(a in (*HELP, HELP_ALL) for a in argv):
            return self.format_help()
        return None

    def parse(self, argv: Sequence[str] | None = None) -> tuple[str, tuple]:
        """(command, its :meth:`Parser.parse`); help as there; UsageError (one line) for a
        missing or unknown command or a bad flag."""
        argv = list(sys.argv[1:] if argv is None else argv)
        names = ", ".join(self.commands)
        if not argv or argv[0].startswith("-"):
            text = self.help_text(argv)
            if text is not None:
                print(text, end="")
                raise SystemExit(0)
            raise UsageError(f"give a command: {names} (--help explains each)")
        name = argv[0]
        if name not in self.commands:
            close = closest(name, list(self.commands))
            raise UsageError(f"unknown command {name!r}"
                             + (f" (did you mean {close}?)" if close else f"; choose {names}"))
        return name, self.parser(name).parse(argv[1:])

    def markdown(self, level: int = 2) -> str:
        head = "#" * level
        out = [f"{head} `{self.prog}`", "", self.description.strip(), ""]
        for name, (text, _) in self.commands.items():
            parser = self.parser(name)
            out += [parser.markdown(level + 1).replace(f"`{parser.prog}`",
                                                       f"`{parser.prog}`: {text}", 1)]
        return "\n".join(out)


def answer_early(parser: Parser | Commands, argv: Sequence[str] | None = None,
                 parse: bool = True, tolerate: Collection[str] = ()) -> None:
    """Before a script's heavy imports (torch, RDKit, transformers, Ray): answer a help flag
    (print it, exit 0) and, with ``parse``, a bad command line (one line, exit 2), so that
    neither waits for them. Without ``parse`` only help is answered (a script whose full
    parser needs a heavy import and whose flags are not all known here). ``tolerate``: the
    flags of the full parser this one lacks (train.py: the Trainer's), left to it."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not parse:
        text = parser.help_text(argv)
        if text is not None:
            print(text, end="")
            sys.exit(0)
        return
    try:
        if isinstance(parser, Parser):
            parser.parse(argv, tolerate)
        else:
            parser.parse(argv)
    except UsageError as err:
        sys.exit(usage_error(err))
