"""Objectives: specs of what a reward measures (named scores, desirability transforms,
composites, measured columns), parsed into an ObjectiveSet.

A molDT reward is a vector with one entry per objective. Each objective is one scalar: a
single raw score ("qed") or a weighted aggregate of scored components, each optionally
mapped to [0, 1] by a desirability transform. The JSON form (``ObjectiveSet.to_json``) is
saved with every dataset and model, so a model always knows what its returns mean.

Spec formats accepted by ``ObjectiveSet.parse`` (see ``examples/objective_spec.json``)::

    "qed"                   one raw score
    "qed,logp"              several raw scores, in this order
    "similarity=<SMILES>"   Tanimoto similarity to a reference (combinable: "qed,similarity=CCO")
    "column=NAME[:DIR[:UNITS]]"  a measured value read from the input, not computed (below)
    "path/to/spec.json"     {"objectives": [<entry>, ...]}; ".toml" files hold the same tables;
                            keys starting with "_" are comments

An entry is either a single score, ``{"name": "qed"}`` (optionally with "weight",
"transform", "reference"), or a composite::

    {"name": "drug_likeness", "aggregate": "geometric",
     "components": [{"name": "qed", "weight": 2},
                    {"name": "sa", "transform": {"type": "reverse_sigmoid", "low": 2, "high": 5}}]}

Any entry may carry "direction": "higher" or "lower" (which value is the better molecule;
default: lower for "sa", higher for everything else), read by ``ObjectiveSet.signs()``.

A *measured* objective is a value logged with the input molecules (an assay result: a CSV
column or an SDF property), not a function RDKit can compute. On the command line it is
``column=NAME``, optionally ``column=NAME:lower`` (DIR: ``higher``, the default, or
``lower``) and ``column=NAME:higher:UNITS`` (units, echoed in the dataset card); a column
name holding ":" or "," needs a spec file. In a spec file it is an entry with a "column"
key::

    {"column": "clearance", "direction": "lower", "units": "mL/min/kg"}
    {"name": "potency", "column": "pIC50 (nM)", "units": "log units"}

("name", the objective's name, defaults to the column's). Scoring a measured objective gives
NaN for every molecule (nothing is observed before a measurement): a dataset takes its
value from the input row, and generation holds its return-to-go. It cannot be a component
of a composite, and its name may not be one of SCORE_NAMES (the compound table has a column
of each).

A failed score is NaN, never 0, and a composite with a NaN component is NaN. The computed
objectives themselves (:class:`Component`, :class:`Objective`) are ``dt.mdp.composite``'s, the
desirability transforms ``dt.mdp.transforms``'; both are importable from here too.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rdkit import Chem

from dt.chem.scores import SCORE_NAMES, ObjectiveError
# re-exported: callers import the objectives' whole vocabulary from this module
from dt.mdp.composite import AGGREGATES, DIRECTIONS, Component, Objective, check_direction  # noqa: F401
from dt.mdp.transforms import apply_transform  # noqa: F401


@dataclass
class Measured:
    """A measured objective: a value logged with each input molecule (a CSV column or an SDF
    property), e.g. an assay's pIC50, that RDKit cannot compute from a structure.

    Calling it gives NaN for any molecule: nothing is observed before a measurement, so a
    dataset build takes the value from the input row (``dt.data.builder``) and generation
    holds its return-to-go (``dt.generate.rollout``). Raises ObjectiveError for an empty name or
    column, a name that is one of SCORE_NAMES, or a direction other than higher/lower.
    """

    name: str
    """The objective's name in datasets and reports (default: the column's)."""
    column: str
    """The CSV column or SDF property holding the value."""
    direction: str = "higher"
    units: str | None = None
    """Free text echoed in the dataset card, e.g. "log units"."""

    measured = True

    def __post_init__(self) -> None:
        for key in ("name", "column"):
            value = getattr(self, key)
            if not isinstance(value, str) or not value.strip():
                raise ObjectiveError(f"a measured objective needs a non-empty {key}, got "
                                     f"{value!r}")
        if self.name in SCORE_NAMES:
            # the compound table has a column per RDKit score; one name must mean one thing
            raise ObjectiveError(f"measured column {self.column!r}: the name {self.name!r} is "
                                 "an RDKit score's; give it another name in a spec file "
                                 '({"name": ..., "column": ...})')
        check_direction(self.direction, f"measured column {self.column!r}")
        if self.units is not None and not isinstance(self.units, str):
            raise ObjectiveError(f"measured column {self.column!r}: units must be text, got "
                                 f"{self.units!r}")

    def __call__(self, mol: Chem.Mol | None) -> float:
        return math.nan  # not computable from a structure, by definition

    @property
    def sign(self) -> float:
        return -1.0 if self.direction == "lower" else 1.0

    def to_dict(self) -> dict:
        d = {"name": self.name, "column": self.column, "direction": self.direction}
        if self.units is not None:
            d["units"] = self.units
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Measured:
        unknown = set(d) - {"name", "column", "direction", "units"}
        if unknown:
            raise ObjectiveError(f"measured column {d.get('column')!r}: unknown key(s) "
                                 f"{sorted(unknown)}")
        return cls(name=d.get("name", d.get("column")), column=d.get("column"),
                   direction=d.get("direction", "higher"), units=d.get("units"))

    @classmethod
    def parse(cls, text: str) -> Measured:
        """``NAME[:DIRECTION[:UNITS]]``, the part after ``column=`` on the command line."""
        column, _, rest = text.partition(":")
        direction, _, units = rest.partition(":")
        column, direction, units = column.strip(), direction.strip(), units.strip()
        if not column:
            raise ObjectiveError(f"column={text}: give the column's name, e.g. column=pIC50")
        return cls(name=column, column=column, direction=direction or "higher",
                   units=units or None)


MAX_SPEC_DEPTH = 32  # nesting a spec may have; a real one has about 5 levels


def _drop_comments(x: Any, depth: int = 0) -> Any:
    """Copy of a parsed spec without "_"-prefixed keys (JSON has no comment syntax).
    ObjectiveError for a spec nested deeper than MAX_SPEC_DEPTH (no spec is; recursing into
    one would end in a RecursionError)."""
    if isinstance(x, (dict, list)) and depth >= MAX_SPEC_DEPTH:
        raise ObjectiveError(f"spec is nested deeper than {MAX_SPEC_DEPTH} levels")
    if isinstance(x, dict):
        return {k: _drop_comments(v, depth + 1) for k, v in x.items()
                if not str(k).startswith("_")}
    if isinstance(x, list):
        return [_drop_comments(v, depth + 1) for v in x]
    return x


NO_OBJECTIVE = "none"  # the spec of a return-free dataset (a prior's): K = 0
FORMS = ("dense", "terminal")  # how one computed objective's reward is spread
REWARDS = FORMS + ("auto",)  # what --rewards takes (ObjectiveSet)
DEFAULT_REWARDS = "auto"  # an unset --rewards, for named objectives and spec files without one
SPEC_SUFFIXES = (".json", ".toml")  # an --objective ending so is a spec file


def is_spec_file(spec: str) -> bool:
    """Whether an --objective value names a spec file (rather than objectives)."""
    return spec.strip().lower().endswith(SPEC_SUFFIXES)


# --rewards auto gives these scores terminal rewards and every other one dense rewards. QED and
# SA are not sums over atoms: one edit can move them either way, so the change after each edit
# says little about the final value, and the conditional prior holds them terminal; an additive
# score (logP, TPSA: sums of atom or fragment contributions) is better served dense
# (docs/priors.md, "Reward forms").
AUTO_TERMINAL = frozenset({"qed", "sa"})


def auto_form(objective: Objective | Measured) -> str:
    """The reward form ``--rewards auto`` gives ``objective``: "terminal" for a plain QED or
    SA score (one untransformed component, :data:`AUTO_TERMINAL`), else "dense" (a measured
    objective's reward is terminal whatever its form says)."""
    if isinstance(objective, Objective) and len(objective.components) == 1:
        c = objective.components[0]
        if c.name in AUTO_TERMINAL and c.transform is None:
            return "terminal"
    return "dense"


class ObjectiveSet:
    """An ordered vector of K objectives; one reward entry each.

    K = 0 (``ObjectiveSet([])``, spec ``"none"``) is the return-free set of a prior's
    dataset: no rewards, no returns, no objective features.

    ``rewards`` says how a computed objective's reward is spread over an episode: "dense"
    (the default), r_t = f(s_{t+1}) − f(s_t), so the return-to-go is what is still to be
    gained and generation decrements it; or "terminal", as for a measured objective: 0 on
    every step but STOP, whose reward is f(final molecule), so the return-to-go is the final
    value on every step (the condition MolGPT prepends), generation holds it at the target,
    and the objective's state feature stays 0. One form for all, "auto" (:func:`auto_form`:
    terminal for QED and SA, dense for the rest), or a list of K forms, one per objective. A
    measured objective is always terminal (without a learned proxy). :meth:`held` gives the
    objectives whose return-to-go is held. Raises ObjectiveError for an unknown form.
    """

    def __init__(self, objectives: Sequence[Objective | Measured],
                 rewards: str | Sequence[str] = "dense"):
        self.objectives: list[Objective | Measured] = list(objectives)
        seen: set[str] = set()
        for o in self.objectives:
            if o.name in seen:
                raise ObjectiveError(f"objective name {o.name!r} appears twice")
            seen.add(o.name)
        if isinstance(rewards, str):
            if rewards not in REWARDS:
                raise ObjectiveError(f"rewards must be one of {', '.join(REWARDS)}, "
                                     f"got {rewards!r}")
            forms = [auto_form(o) if rewards == "auto" else rewards for o in self.objectives]
        else:
            forms = list(rewards)
            if len(forms) != len(self.objectives) or not all(f in FORMS for f in forms):
                raise ObjectiveError(f"rewards must be one of {', '.join(REWARDS)}, or a list "
                                     f"of {len(self.objectives)} forms ({', '.join(FORMS)}), "
                                     f"got {rewards!r}")
        self.forms: tuple[str, ...] = tuple(forms)  # [K] "dense" or "terminal"

    @property
    def rewards(self) -> str | list[str]:
        """The reward forms: "dense" or "terminal" when every objective has that form (and
        for K = 0, "dense"), else the list of K forms."""
        if len(set(self.forms)) <= 1:
            return self.forms[0] if self.forms else "dense"
        return list(self.forms)

    @property
    def names(self) -> list[str]:
        return [o.name for o in self.objectives]

    def __len__(self) -> int:
        return len(self.objectives)

    def signs(self) -> np.ndarray:
        """[K] float: +1 where a higher value is better, -1 where lower is: an objective's
        "direction" where the spec gives one, else -1 for LOWER_IS_BETTER names."""
        return np.array([o.sign for o in self.objectives], dtype=np.float64)

    def measured(self) -> np.ndarray:
        """[K] bool: True for a measured objective (read from the input, never computed)."""
        return np.array([o.measured for o in self.objectives], dtype=bool)

    def held(self) -> np.ndarray:
        """[K] bool: True where the reward is terminal (a measured objective, or one whose form
        is "terminal"): its return-to-go is the final value on every step and its state
        feature 0, in the datasets and in generation (without a learned proxy)."""
        return self.measured() | np.array([f == "terminal" for f in self.forms], dtype=bool)

    def with_rewards(self, rewards: str | Sequence[str]) -> ObjectiveSet:
        """The same objectives with another ``rewards`` setting (ObjectiveError if unknown)."""
        return ObjectiveSet(self.objectives, rewards)

    @property
    def measured_objectives(self) -> list[Measured]:
        """The measured objectives, in order."""
        return [o for o in self.objectives if isinstance(o, Measured)]

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, ObjectiveSet) and self.objectives == other.objectives
                and self.forms == other.forms)

    def __repr__(self) -> str:
        return f"ObjectiveSet({self.names})"

    @classmethod
    def parse(cls, spec: str, rewards: str | Sequence[str] = "dense") -> ObjectiveSet:
        """Objectives from a command-line spec: names, "similarity=<SMILES>",
        "column=NAME[:DIRECTION[:UNITS]]", or a file path.

        ``rewards`` is the reward setting of named objectives, and of a spec file that has no
        "rewards" key of its own (a file's own key wins). Raises ObjectiveError (one line)
        for unknown names and malformed or missing files.
        """
        spec = spec.strip()
        if spec.lower() == NO_OBJECTIVE:
            return cls([])
        if is_spec_file(spec):
            return cls._from_file(Path(spec), rewards)
        objectives = []
        for token in spec.split(","):
            token = token.strip()
            if not token:
                raise ObjectiveError(f"empty objective name in spec {spec!r}")
            name, sep, value = token.partition("=")  # split on the first '=' (SMILES may hold '=')
            name = name.strip()
            if sep and name == "column":
                objectives.append(Measured.parse(value))
                continue
            if sep and name != "similarity":
                raise ObjectiveError(f"only 'similarity' (=<SMILES>) and 'column' (=NAME) take "
                                     f"'=', got {token!r}")
            reference = value.strip() if sep else None
            objectives.append(Objective(name, [Component(name, reference=reference)]))
        return cls(objectives, rewards)

    @classmethod
    def _from_file(cls, path: Path, rewards: str | Sequence[str] = "dense") -> ObjectiveSet:
        if not path.is_file():
            raise ObjectiveError(f"objective spec file {str(path)!r} not found")
        try:
            if path.suffix.lower() == ".json":
                data = json.loads(path.read_text(encoding="utf-8-sig"))  # a BOM dropped
            else:
                try:
                    import tomllib
                except ModuleNotFoundError:  # Python 3.10
                    import tomli as tomllib  # type: ignore[no-redef]
                data = tomllib.loads(path.read_text(encoding="utf-8-sig"))
        except ValueError as e:  # JSONDecodeError and TOMLDecodeError are ValueErrors
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise ObjectiveError(f"{path}: malformed {path.suffix[1:].upper()}: {msg}") from None
        except RecursionError:  # both parsers recurse once per bracket
            raise ObjectiveError(f"{path}: malformed {path.suffix[1:].upper()}: nested too "
                                 "deeply to be an objective spec") from None
        except OSError as e:
            raise ObjectiveError(f"cannot read objective spec file {path}: {e}") from None
        if isinstance(data, dict) and data.get("objectives") == []:
            # from_json reads [] as a return-free set (a prior's dataset); a user's file that
            # lists nothing is more likely a mistake than a way to ask for that
            raise ObjectiveError(f"{path}: 'objectives' is empty; a return-free dataset (a "
                                 "prior's) is built with --objective none")
        try:
            return cls.from_json(data, rewards)
        except ObjectiveError as e:
            raise ObjectiveError(f"{path}: {e}") from None

    def to_json(self) -> dict:
        """A JSON-able dict, ``{"objectives": [entry, ...]}`` (plus ``"rewards"``, "terminal"
        or a list of K forms, when not all dense); ``from_json`` inverts it."""
        out: dict = {"objectives": [o.to_dict() for o in self.objectives]}
        if self.rewards != "dense":
            out["rewards"] = self.rewards
        return out

    @classmethod
    def from_json(cls, d: Any, rewards: str | Sequence[str] = "dense") -> ObjectiveSet:
        """Inverse of ``to_json``; keys starting with "_" are comments and are dropped.
        ``rewards``: the setting when ``d`` has no "rewards" key (``to_json`` leaves it out
        for all-dense objectives, so the default "dense" inverts it)."""
        d = _drop_comments(d)
        if not isinstance(d, dict) or not isinstance(d.get("objectives"), list):
            raise ObjectiveError("spec must be an object with an 'objectives' list")
        unknown = set(d) - {"objectives", "rewards"}
        if unknown:
            raise ObjectiveError(f"spec: unknown key(s) {sorted(unknown)}")
        rewards = d.get("rewards", rewards)
        objectives = []
        for i, entry in enumerate(d["objectives"]):
            try:
                measured = isinstance(entry, dict) and "column" in entry
                objectives.append(Measured.from_dict(entry) if measured
                                  else Objective.from_dict(entry))
            except ObjectiveError as e:
                raise ObjectiveError(f"objectives[{i}]: {e}") from None
        return cls(objectives, rewards)

    def score_mol(self, mol: Chem.Mol | None) -> np.ndarray:
        """[K] float64 scores of one molecule; NaN where a score fails (all NaN for None)
        and, always, for a measured objective (it is not computable)."""
        return np.array([o(mol) for o in self.objectives], dtype=np.float64)
