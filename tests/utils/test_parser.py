"""dt.utils.parser: a command line made from settings dataclasses. Boolean forms, negative
numbers as values, did-you-mean, --config FILE.json under the flags, one-line UsageError,
the help flags, and subcommands."""

from __future__ import annotations

import dataclasses
import json
from typing import Literal

import pytest

from dt.utils.parser import (Commands, Group, Parser, UsageError, answer_early, parse_bool,
                             usage_error)


@dataclasses.dataclass
class Knobs:
    """Knobs of a test script."""

    steps: int = dataclasses.field(default=13, metadata={"help": "Steps."})
    rate: float | None = dataclasses.field(default=None, metadata={"help": "Rate."})
    bar: bool = dataclasses.field(default=True, metadata={"help": "A bar."})
    quiet: bool = dataclasses.field(default=False, metadata={"help": "Say less."})
    mode: Literal["a", "b"] = dataclasses.field(default="a", metadata={"help": "Mode."})
    names: list[str] = dataclasses.field(default_factory=list, metadata={"help": "Names."})
    learning_rate: float = dataclasses.field(default=0.1, metadata={"help": "Learning rate."})


@dataclasses.dataclass
class Checked:
    """Settings with a check of their own."""

    count: int = dataclasses.field(default=1, metadata={"help": "Count."})

    def __post_init__(self):
        if self.count < 1:
            raise ValueError(f"--count must be at least 1, got {self.count}\nsecond line")


@dataclasses.dataclass
class Where:
    """Where things go."""

    out: str = dataclasses.field(metadata={"help": "Output."})


def _knobs(*argv: str) -> Knobs:
    (knobs,) = Parser("t.py", [Knobs]).parse(list(argv))
    return knobs


def test_defaults_come_back_as_the_dataclass_s_own():
    assert _knobs() == Knobs()


@pytest.mark.parametrize("argv, bar", [
    ([], True), (["--bar"], True), (["--bar", "false"], False), (["--bar", "no"], False),
    (["--bar", "0"], False), (["--bar", "True"], True), (["--no_bar"], False),
    (["--bar=f"], False), (["--no_bar", "--bar"], True),  # the last one given wins
])
def test_a_boolean_takes_flag_alone_true_false_and_no_flag(argv, bar):
    assert _knobs(*argv).bar is bar


def test_no_flag_exists_only_for_a_boolean_that_defaults_to_true():
    assert _knobs("--quiet").quiet is True
    with pytest.raises(UsageError, match="--no_quiet"):
        _knobs("--no_quiet")


def test_a_bad_boolean_value_is_a_usage_error():
    with pytest.raises(UsageError, match="expected true or false"):
        _knobs("--bar", "maybe")
    assert parse_bool(" YES ") is True and parse_bool("n") is False and parse_bool(False) is False


@pytest.mark.parametrize("text, value", [("-1e3", -1000.0), ("-2.5E-1", -0.25), ("-5", -5.0),
                                         ("-.5", -0.5), ("-3.", -3.0), ("1e-3", 0.001)])
def test_negative_numbers_in_any_form_are_values_not_flags(text, value):
    assert _knobs("--rate", text).rate == value
    assert _knobs(f"--rate={text}").rate == value


def test_a_negative_number_works_among_several_values():
    @dataclasses.dataclass
    class Many:
        xs: list[float] = dataclasses.field(default_factory=list, metadata={"help": "Xs."})

    (many,) = Parser("m.py", [Many]).parse(["--xs", "-1e3", "2", "-0.5"])
    assert many.xs == [-1000.0, 2.0, -0.5]


def test_types_choices_lists_and_hyphenated_spellings():
    k = _knobs("--steps", "7", "--mode", "b", "--names", "x", "y", "--learning-rate", "0.5")
    assert (k.steps, k.mode, k.names, k.learning_rate) == (7, "b", ["x", "y"], 0.5)
    with pytest.raises(UsageError, match="invalid choice"):
        _knobs("--mode", "c")
    with pytest.raises(UsageError, match="invalid int value"):
        _knobs("--steps", "1.5")


@pytest.mark.parametrize("flag, meant", [("--stpes", "--steps"), ("--learning_rat", "--learning_rate"),
                                          ("--no-bar", "--no_bar"), ("--learning-rat", "--learning_rate")])
def test_an_unknown_flag_names_the_closest_one(flag, meant):
    with pytest.raises(UsageError) as err:
        _knobs(flag, "1")
    text = str(err.value)
    assert text.startswith(f"unrecognized argument {flag}") and f"(did you mean {meant}?)" in text
    assert "\n" not in text


def test_an_unknown_flag_far_from_any_and_a_stray_value():
    with pytest.raises(UsageError, match=r"unrecognized argument --zzzzzz \(see --help\)"):
        _knobs("--zzzzzz")
    with pytest.raises(UsageError, match="unexpected argument 'stray'"):
        _knobs("stray")
    with pytest.raises(UsageError, match="--stpes"):  # the name, not its value
        _knobs("--stpes=4")


def test_abbreviations_are_not_accepted():
    with pytest.raises(UsageError, match="did you mean --steps"):
        _knobs("--ste", "4")


def test_a_required_field_and_a_settings_check_are_one_line():
    with pytest.raises(UsageError, match="--out"):
        Parser("w.py", [Where]).parse([])
    assert Parser("w.py", [Where]).parse(["--out", "x"]) == (Where("x"),)
    with pytest.raises(UsageError) as err:
        Parser("c.py", [Checked]).parse(["--count", "0"])
    assert str(err.value) == "--count must be at least 1, got 0"


def test_config_file_sets_the_config_class_and_flags_win(tmp_path):
    path = tmp_path / "k.json"
    path.write_text(json.dumps({"steps": 5, "rate": 0.25, "bar": False}))
    parser = Parser("t.py", [Where, Knobs], config=Knobs)
    where, knobs = parser.parse(["--out", "o", "--config", str(path), "--steps", "9"])
    assert where == Where("o")
    assert (knobs.steps, knobs.rate, knobs.bar) == (9, 0.25, False)  # the flag won
    where, knobs = parser.parse(["--steps", "9", "--config", str(path), "--out", "o"])  # order does not matter
    assert knobs.steps == 9


@pytest.mark.parametrize("text, message", [
    ('{"stepz": 3}', "no setting 'stepz' (did you mean steps?)"),
    ("[1, 2]", "not a JSON object"),
    ("{oops", "cannot read --config"),
])
def test_a_bad_config_file_is_one_line(tmp_path, text, message):
    path = tmp_path / "k.json"
    path.write_text(text)
    with pytest.raises(UsageError) as err:
        Parser("t.py", [Knobs], config=Knobs).parse(["--config", str(path)])
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_missing_config_file_and_config_without_a_config_class(tmp_path):
    with pytest.raises(UsageError, match="cannot read --config"):
        Parser("t.py", [Knobs], config=Knobs).parse(["--config", str(tmp_path / "none.json")])
    with pytest.raises(UsageError, match="unrecognized argument --config"):
        _knobs("--config", "x.json")


def test_a_config_class_with_from_dict_reads_the_file_through_it(tmp_path):
    @dataclasses.dataclass
    class Nested:
        depth: int = dataclasses.field(default=0, metadata={"help": "Depth."})

        @classmethod
        def from_dict(cls, data):
            return cls(depth=data["inner"]["depth"])

    path = tmp_path / "n.json"
    path.write_text('{"inner": {"depth": 4}}')
    assert Parser("n.py", [Nested], config=Nested).parse(["--config", str(path)]) == (Nested(4),)


def test_fields_declared_twice_are_refused():
    @dataclasses.dataclass
    class Again:
        steps: int = dataclasses.field(default=1, metadata={"help": "Steps again."})

    with pytest.raises(TypeError, match="flags declared twice: steps"):
        Parser("t.py", [Knobs, Again])


def test_help_lists_the_brief_options_and_help_all_every_one(capsys):
    parser = Parser("t.py", [Knobs], brief=["steps"])
    with pytest.raises(SystemExit) as stop:
        parser.parse(["--help"])
    out = capsys.readouterr().out
    assert stop.value.code == 0
    assert "--steps" in out and "--rate" not in out and "6 more options" in out
    full = parser.format_help(full=True)
    assert all(f"--{f.name}" in full for f in dataclasses.fields(Knobs))
    assert "(default: 13)" in full  # each default stated once


def test_only_and_unset_groups():
    parser = Parser("t.py", [Group(Knobs, only=("steps", "bar"), unset="Default: recorded.")])
    assert parser.names() == ["steps", "bar"]
    assert parser.parse([]) == ({"steps": None, "bar": None},)
    assert parser.parse(["--no_bar"]) == ({"steps": None, "bar": False},)
    with pytest.raises(UsageError, match="--rate"):
        parser.parse(["--rate", "1"])


def test_tolerated_flags_pass_their_values_unchecked():
    parser = Parser("t.py", [Knobs])
    assert parser.parse(["--steps", "2", "--warmup_ratio", "0.1"],
                        tolerate={"--warmup_ratio"})[0].steps == 2
    with pytest.raises(UsageError, match="--other"):
        parser.parse(["--warmup_ratio", "0.1", "--other", "1"], tolerate={"--warmup_ratio"})


def test_answer_early_exits_2_with_one_line_and_0_for_help(capsys):
    parser = Parser("t.py", [Knobs])
    with pytest.raises(SystemExit) as stop:
        answer_early(parser, ["--stpes", "3"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and err.startswith("error: ")
    answer_early(parser, ["--steps", "3"])  # a good command line: nothing happens
    answer_early(parser, ["--stpes", "3"], parse=False)  # help only
    with pytest.raises(SystemExit) as stop:
        answer_early(parser, ["--help"], parse=False)
    assert stop.value.code == 0 and "--steps" in capsys.readouterr().out
    assert usage_error("bad") == 2 and capsys.readouterr().err == "error: bad\n"


def test_commands_parse_one_command_and_refuse_a_misspelt_one(capsys):
    made = []

    def late() -> Parser:
        made.append(1)
        return Parser("w.py go", [Knobs])

    commands = Commands("w.py", {"go": ("Go.", late), "stop": ("Stop.", Parser("w.py stop",
                                                                              [Where]))})
    assert commands.parse(["stop", "--out", "x"]) == ("stop", (Where("x"),))
    assert made == []  # a command's parser is made when it is used
    name, (knobs,) = commands.parse(["go", "--steps", "4"])
    assert name == "go" and knobs.steps == 4 and made == [1]
    with pytest.raises(UsageError, match=r"unknown command 'stpo' \(did you mean stop\?\)"):
        commands.parse(["stpo"])
    with pytest.raises(UsageError, match=r"unknown command 'zz'; choose go, stop"):
        commands.parse(["zz"])
    with pytest.raises(UsageError, match="give a command: go, stop"):
        commands.parse([])
    with pytest.raises(SystemExit):
        commands.parse(["--help"])
    assert "Go." in capsys.readouterr().out
