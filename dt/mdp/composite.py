"""Computed objectives: an RDKit score (:class:`Component`, optionally through a desirability
transform, ``dt.mdp.transforms``) and the weighted aggregate of such scores that makes one
scalar objective (:class:`Objective`). The spec format that names them, and the vector of
objectives a reward has, are ``dt.mdp.objectives``'.

A failed score is NaN, never 0, and a composite with a NaN component is NaN.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from rdkit import Chem

from dt.chem.scores import (LOWER_IS_BETTER, UNIT_SCORES, ObjectiveError, check_name, raw_score,
                            reference_fingerprint)
from dt.mdp.transforms import apply_transform, check_transform, is_number

AGGREGATES: tuple[str, ...] = ("arithmetic", "geometric")


@dataclass
class Component:
    """One scored term of a composite objective."""

    name: str
    """One of SCORE_NAMES."""
    weight: float = 1.0
    """Positive weight in the aggregate (irrelevant for a single component)."""
    transform: dict | None = None
    """Desirability transform (see ``apply_transform``); None keeps the raw value."""
    reference: str | None = None
    """Reference SMILES; required by, and only allowed for, 'similarity'."""

    def __post_init__(self) -> None:
        check_name(self.name)
        if not is_number(self.weight) or not 0 < self.weight < math.inf:
            raise ObjectiveError(
                f"component {self.name!r}: weight must be > 0, got {self.weight!r}"
            )
        if self.transform is not None:
            check_transform(self.transform)
        if self.name == "similarity":
            if not isinstance(self.reference, str):
                raise ObjectiveError("component 'similarity' needs a 'reference' SMILES")
            reference_fingerprint(self.reference)  # raises on an unparseable reference
        elif self.reference is not None:
            raise ObjectiveError(f"component {self.name!r}: 'reference' is only for similarity")

    def __call__(self, mol: Chem.Mol) -> float:
        """Raw score, then transform; NaN on failure."""
        ref_fp = reference_fingerprint(self.reference) if self.name == "similarity" else None
        x = raw_score(self.name, mol, ref_fp)
        return x if self.transform is None else apply_transform(self.transform, x)

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"name": self.name}
        if self.weight != 1.0:
            d["weight"] = self.weight
        if self.transform is not None:
            d["transform"] = copy.deepcopy(self.transform)
        if self.reference is not None:
            d["reference"] = self.reference
        return d

    @classmethod
    def from_dict(cls, d: Any) -> Component:
        if not isinstance(d, dict):
            raise ObjectiveError(f"a component must be a table/object, got {d!r}")
        unknown = set(d) - {"name", "weight", "transform", "reference"}
        if unknown:
            raise ObjectiveError(f"component {d.get('name')!r}: unknown key(s) {sorted(unknown)}")
        if "name" not in d:
            raise ObjectiveError("a component needs a 'name'")
        return cls(
            name=d["name"],
            weight=d.get("weight", 1.0),
            transform=copy.deepcopy(d.get("transform")),
            reference=d.get("reference"),
        )


DIRECTIONS: tuple[str, ...] = ("higher", "lower")


def check_direction(direction: Any, what: str) -> None:
    if direction not in DIRECTIONS:
        raise ObjectiveError(f"{what}: direction must be 'higher' or 'lower', got {direction!r}")


@dataclass
class Objective:
    """One scalar objective: a single (transformed) score or a weighted aggregate.

    aggregate="arithmetic": sum(w_i v_i) / sum(w_i).
    aggregate="geometric": exp(sum(w_i log v_i) / sum(w_i)); every component must lie in
    [0, 1] (qed, similarity, or any transformed score), and one zero makes the whole 0.
    A NaN component makes the objective NaN.
    """

    name: str
    """Column name in datasets and reports, e.g. "qed" or "drug_likeness"."""
    components: list[Component]
    aggregate: str = "arithmetic"
    direction: str | None = None
    """Which value is the better molecule, "higher" or "lower"; None: the default (lower
    for LOWER_IS_BETTER names, else higher)."""

    measured = False  # computed from the structure (see Measured)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ObjectiveError(f"objective name must be a non-empty string, got {self.name!r}")
        if self.direction is not None:
            check_direction(self.direction, f"objective {self.name!r}")
        if not self.components:
            raise ObjectiveError(f"objective {self.name!r} has no components")
        if self.aggregate not in AGGREGATES:
            raise ObjectiveError(
                f"objective {self.name!r}: aggregate {self.aggregate!r} unknown; "
                f"known: {', '.join(AGGREGATES)}"
            )
        if self.aggregate == "geometric":
            for c in self.components:
                if c.transform is None and c.name not in UNIT_SCORES:
                    raise ObjectiveError(
                        f"objective {self.name!r}: geometric aggregate needs values in [0, 1]; "
                        f"give component {c.name!r} a transform"
                    )

    def __call__(self, mol: Chem.Mol) -> float:
        if mol is None:
            return math.nan
        values = np.array([c(mol) for c in self.components], dtype=np.float64)
        if len(values) == 1:
            return float(values[0])
        if np.isnan(values).any():
            return math.nan
        w = np.array([c.weight for c in self.components], dtype=np.float64)
        if self.aggregate == "arithmetic":
            return float(w @ values / w.sum())
        if (values == 0).any():
            return 0.0
        return float(math.exp(w @ np.log(values) / w.sum()))

    @property
    def sign(self) -> float:
        """+1.0 where a higher value is the better molecule, -1.0 where a lower one is."""
        lower = self.direction == "lower" or (self.direction is None
                                              and self.name in LOWER_IS_BETTER)
        return -1.0 if lower else 1.0

    def _is_single(self) -> bool:
        c = self.components[0]
        return len(self.components) == 1 and c.name == self.name and self.aggregate == "arithmetic"

    def to_dict(self) -> dict:
        """The compact entry ``{"name": "qed", ...}`` for a single score, else full form;
        "direction" only when one was given (older specs have none)."""
        if self._is_single():
            d = self.components[0].to_dict()
        else:
            d = {
                "name": self.name,
                "aggregate": self.aggregate,
                "components": [c.to_dict() for c in self.components],
            }
        if self.direction is not None:
            d["direction"] = self.direction
        return d

    @classmethod
    def from_dict(cls, d: Any) -> Objective:
        if not isinstance(d, dict):
            raise ObjectiveError(f"an objective must be a table/object, got {d!r}")
        direction = d.get("direction")
        if "components" not in d:  # compact single-score entry
            single = {k: v for k, v in d.items() if k != "direction"}
            return cls(name=d.get("name"), components=[Component.from_dict(single)],
                       direction=direction)
        unknown = set(d) - {"name", "aggregate", "components", "direction"}
        if unknown:
            raise ObjectiveError(f"objective {d.get('name')!r}: unknown key(s) {sorted(unknown)}")
        comps = d["components"]
        if not isinstance(comps, list):
            raise ObjectiveError(f"objective {d.get('name')!r}: 'components' must be a list")
        parsed = []
        for i, c in enumerate(comps):
            if isinstance(c, dict) and "column" in c:
                raise ObjectiveError(f"components[{i}]: a measured column cannot be a component "
                                     "of a composite (it has no value for a partial molecule)")
            try:
                parsed.append(Component.from_dict(c))
            except ObjectiveError as e:
                raise ObjectiveError(f"components[{i}]: {e}") from None
        return cls(
            name=d.get("name"), components=parsed, aggregate=d.get("aggregate", "arithmetic"),
            direction=direction,
        )
