"""Settings fields (dt/utils/settings.py): one field helper, and fields borrowed from another
settings class with their type, help and default."""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field

import pytest

from dt.utils.settings import arg, borrow, borrowing


@dataclass
class Source:
    """A stage's settings (the source of borrowed fields)."""

    width: int = arg(128, "Width of the thing.")
    name: str | None = arg(None, "A name.", choices=["a", "b"])
    tags: list = field(default_factory=lambda: ["x"], metadata={"help": "Tags."})


def test_arg_declares_a_default_and_its_help():
    (width, name, _) = dataclasses.fields(Source)
    assert width.default == 128 and width.metadata["help"] == "Width of the thing."
    assert name.metadata == {"help": "A name.", "choices": ["a", "b"]}


def test_borrowed_fields_keep_type_help_and_default_after_the_own():
    @dataclass
    @borrowing(width=borrow(Source, "width"), name=borrow(Source, "name", default="a",
                                                          help="A name, 'a' by default."),
               tags=borrow(Source, "tags"))
    class Command:
        steps: int = arg(3, "Steps.")

    names = [f.name for f in dataclasses.fields(Command)]
    assert names == ["steps", "width", "name", "tags"]
    fields = {f.name: f for f in dataclasses.fields(Command)}
    assert fields["width"].metadata["help"] == "Width of the thing."
    assert fields["name"].metadata == {"help": "A name, 'a' by default.", "choices": ["a", "b"]}
    assert typing.get_type_hints(Command) == {"steps": int, "width": int, "name": str | None,
                                              "tags": list}
    c = Command()
    assert (c.steps, c.width, c.name, c.tags) == (3, 128, "a", ["x"])
    assert Command().tags is not c.tags  # a default factory stays a factory
    assert Command(width=7).width == 7


def test_a_field_the_source_lacks_or_the_class_declares_is_refused():
    with pytest.raises(KeyError, match="Source has no field 'height'"):
        borrow(Source, "height")
    with pytest.raises(TypeError, match="declares 'width' itself and borrows it"):
        @borrowing(width=borrow(Source, "width"))
        class Twice:
            width: int = 3
