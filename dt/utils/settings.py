"""Settings dataclasses: the one helper that declares a field with its ``--help`` text, and
the helpers that let one settings class take fields declared by another.

A setting is declared once, in the class of the stage it belongs to (``ModelArguments``,
``BuildConfig``, ...). A class that gathers settings of several stages for one command (the
workbench's ``UpdateSettings``, the sweeps' ``SweepConfig``) borrows those fields rather
than declaring them again, so a type, a help text or a default cannot drift between the two::

    @dataclass
    @borrowing(hidden_size=borrow(ModelArguments, "hidden_size"),
               val_fraction=borrow(BuildConfig, "val_fraction", default=0.1))
    class UpdateSettings:
        steps: int = arg(300, "Optimiser steps per update.")

Command lines read the ``help`` metadata (``HfArgumentParser``, ``dt.utils.cli``).
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable
from typing import Any

__all__ = ["arg", "borrow", "borrowing"]


def arg(default: Any, help: str, **metadata: Any) -> Any:
    """A dataclass field with ``default`` and its ``--help`` text (and any further metadata a
    parser reads, such as ``choices``)."""
    return dataclasses.field(default=default, metadata={"help": help, **metadata})


def borrow(source: type, name: str, *, default: Any = dataclasses.MISSING,
           help: str | None = None) -> dataclasses.Field:
    """The field ``name`` of the settings dataclass ``source`` as a new field (for
    :func:`borrowing`): its type, its metadata (help text, choices) and its default, unless
    ``default`` replaces it; ``help`` replaces the help where the borrowing class's default
    changes what it says. Raises KeyError for a field ``source`` lacks."""
    fields = {f.name: f for f in dataclasses.fields(source)}
    if name not in fields:
        raise KeyError(f"{source.__name__} has no field {name!r}")
    f = fields[name]
    metadata = dict(f.metadata)
    if help is not None:
        metadata["help"] = help
    if default is not dataclasses.MISSING:
        new = dataclasses.field(default=default, metadata=metadata)
    elif f.default_factory is not dataclasses.MISSING:
        new = dataclasses.field(default_factory=f.default_factory, metadata=metadata)
    else:
        new = dataclasses.field(default=f.default, metadata=metadata)
    # the resolved type, so that typing.get_type_hints of the borrowing class finds it
    # without the names of the source's module
    new.type = typing.get_type_hints(source)[name]
    return new


def borrowing(**fields: dataclasses.Field) -> Callable[[type], type]:
    """A class decorator, applied below ``@dataclass``: adds the fields made by
    :func:`borrow` to the class after its own, in the order given, each under its keyword's
    name. Raises TypeError for a name the class declares itself."""

    def add(cls: type) -> type:
        own = dict(cls.__dict__.get("__annotations__", {}))
        for name, f in fields.items():
            if name in own:
                raise TypeError(f"{cls.__name__} declares {name!r} itself and borrows it")
            own[name] = f.type
            setattr(cls, name, f)
        cls.__annotations__ = own
        return cls

    return add
