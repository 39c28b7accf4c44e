"""Objectives: named RDKit scores, desirability transforms and composites.

A molDT reward is a vector with one entry per objective. Each objective is one scalar: a
single raw score ("qed") or a weighted aggregate of scored components, each optionally
mapped to [0, 1] by a desirability transform. The JSON form (``ObjectiveSet.to_json``) is
saved with every dataset and model, so a model always knows what its returns mean.

Spec formats accepted by ``ObjectiveSet.parse`` (see ``examples/objective_spec.json``)::

    "qed"                   one raw score
    "qed,logp"              several raw scores, in this order
    "similarity=<SMILES>"   Tanimoto similarity to a reference (combinable: "qed,similarity=CCO")
    "path/to/spec.json"     {"objectives": [<entry>, ...]}; ".toml" files hold the same tables;
                            keys starting with "_" are comments

An entry is either a single score, ``{"name": "qed"}`` (optionally with "weight",
"transform", "reference"), or a composite::

    {"name": "drug_likeness", "aggregate": "geometric",
     "components": [{"name": "qed", "weight": 2},
                    {"name": "sa", "transform": {"type": "reverse_sigmoid", "low": 2, "high": 5}}]}

A failed score is NaN, never 0, and a composite with a NaN component is NaN.
"""

from __future__ import annotations

import copy
import functools
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rdkit import Chem, DataStructs
from rdkit.Chem import QED, Crippen, Descriptors, rdFingerprintGenerator, rdMolDescriptors

from dt.chem import to_mol


class ObjectiveError(ValueError):
    """A user-facing, one-line error about an objective name or spec."""


SCORE_NAMES: tuple[str, ...] = (
    "qed",
    "logp",
    "sa",
    "plogp",
    "tpsa",
    "mw",
    "hbd",
    "hba",
    "rotb",
    "rings",
    "similarity",
)
# Scores that already lie in [0, 1] and may enter a geometric mean without a transform.
_UNIT_SCORES = frozenset({"qed", "similarity"})
AGGREGATES: tuple[str, ...] = ("arithmetic", "geometric")
DESCRIBE_NAMES: tuple[str, ...] = ("qed", "logp", "sa", "mw", "tpsa", "hbd", "hba")
# Scores for which a lower value is the better molecule (SA: 1 easy .. 10 hard to make). Every
# other score, and every composite, counts higher as better when "the best" is asked for.
LOWER_IS_BETTER = frozenset({"sa"})

# Penalised logP standardisation (ZINC250k statistics used by JT-VAE and GCPN).
_PLOGP_LOGP_MEAN, _PLOGP_LOGP_STD = 2.4570953396190123, 1.434324401111988
_PLOGP_SA_MEAN, _PLOGP_SA_STD = -3.0525811293166134, 0.8335207024513095  # of -SA
_PLOGP_CYCLE_MEAN, _PLOGP_CYCLE_STD = -0.0485696876403053, 0.2860212110245455  # of -cycle


# ----------------------------------------------------------------------------- raw scores


@functools.lru_cache(maxsize=1)
def _sascorer() -> Any:
    """The Ertl-Schuffenhauer SA scorer shipped in RDKit's Contrib folder, imported once."""
    try:
        from rdkit.Contrib.SA_Score import sascorer  # newer RDKit installs Contrib as a package

        return sascorer
    except ImportError:
        pass
    from rdkit.Chem import RDConfig

    folder = os.path.join(RDConfig.RDContribDir, "SA_Score")
    if not os.path.isfile(os.path.join(folder, "sascorer.py")):
        raise ObjectiveError(
            f"'sa'/'plogp' need RDKit's Contrib SA_Score, not found at {folder}; "
            "install an RDKit build that ships Contrib (e.g. the rdkit wheel from PyPI)"
        )
    if folder not in sys.path:
        sys.path.append(folder)
    import sascorer  # type: ignore[import-not-found]

    return sascorer


@functools.lru_cache(maxsize=1)
def _morgan() -> Any:
    return rdFingerprintGenerator.GetMorganGenerator(radius=2, fpSize=2048)


def _fingerprint(mol: Chem.Mol) -> Any:
    return _morgan().GetFingerprint(mol)


@functools.lru_cache(maxsize=64)
def _reference_fp(smiles: str) -> Any:
    """Fingerprint of a reference SMILES, computed once per process."""
    mol = to_mol(smiles)
    if mol is None:
        raise ObjectiveError(f"similarity reference {smiles!r} is not a valid SMILES")
    return _fingerprint(mol)


def _sa(mol: Chem.Mol) -> float:
    return float(_sascorer().calculateScore(mol))


def _plogp(mol: Chem.Mol) -> float:
    logp = Crippen.MolLogP(mol)
    sa = _sa(mol)
    largest_ring = max((len(r) for r in mol.GetRingInfo().AtomRings()), default=0)
    cycle = max(0, largest_ring - 6)
    return (
        (logp - _PLOGP_LOGP_MEAN) / _PLOGP_LOGP_STD
        + (-sa - _PLOGP_SA_MEAN) / _PLOGP_SA_STD
        + (-cycle - _PLOGP_CYCLE_MEAN) / _PLOGP_CYCLE_STD
    )


_SCORERS: dict[str, Callable[[Chem.Mol], float]] = {
    "qed": QED.qed,
    "logp": Crippen.MolLogP,
    "sa": _sa,
    "plogp": _plogp,
    "tpsa": rdMolDescriptors.CalcTPSA,
    "mw": Descriptors.MolWt,
    "hbd": rdMolDescriptors.CalcNumHBD,
    "hba": rdMolDescriptors.CalcNumHBA,
    "rotb": rdMolDescriptors.CalcNumRotatableBonds,
    "rings": rdMolDescriptors.CalcNumRings,
}


def _check_name(name: Any) -> None:
    if name not in SCORE_NAMES:
        raise ObjectiveError(f"unknown score {name!r}; known scores: {', '.join(SCORE_NAMES)}")
    if name in ("sa", "plogp"):
        _sascorer()  # fail now, loudly, rather than as a column of NaN


def _raw(name: str, mol: Chem.Mol | None, ref_fp: Any = None) -> float:
    """Score ``mol``; NaN when it is None or RDKit raises (a failed score is never 0)."""
    if mol is None:
        return math.nan
    try:
        if name == "similarity":
            return float(DataStructs.TanimotoSimilarity(_fingerprint(mol), ref_fp))
        return float(_SCORERS[name](mol))
    except Exception:  # noqa: BLE001 -- any RDKit failure is a missing score, by design
        return math.nan


def score_mol(name: str, mol: Chem.Mol, reference: Chem.Mol | None = None) -> float:
    """One named score of ``mol``; NaN (never 0) when it cannot be computed.

    - qed: ``rdkit.Chem.QED.qed`` (default weights), in [0, 1].
    - logp: Wildman-Crippen logP, ``Crippen.MolLogP``.
    - sa: Ertl-Schuffenhauer synthetic accessibility, RDKit Contrib ``sascorer``; 1 (easy)
      to 10 (hard).
    - plogp: penalised logP (JT-VAE; You et al. GCPN): standardised logP minus SA minus
      cycle penalty, cycle = max(0, largest ring size - 6), each term standardised with the
      ZINC250k statistics used there: (logP - 2.4570953396190123) / 1.434324401111988
      + (-SA - -3.0525811293166134) / 0.8335207024513095
      + (-cycle - -0.0485696876403053) / 0.2860212110245455.
      Ring sizes come from RDKit's SSSR (``GetRingInfo().AtomRings()``); the original code's
      networkx cycle basis agrees with it except on some fused macrocycles.
    - tpsa: topological polar surface area, ``rdMolDescriptors.CalcTPSA``.
    - mw: average molecular weight, ``Descriptors.MolWt``.
    - hbd / hba: Lipinski H-bond donors / acceptors, ``rdMolDescriptors.CalcNumHBD/HBA``
      (what ``Lipinski.NumHDonors/NumHAcceptors`` call).
    - rotb: ``rdMolDescriptors.CalcNumRotatableBonds``.
    - rings: SSSR ring count, ``rdMolDescriptors.CalcNumRings``.
    - similarity: Tanimoto on Morgan fingerprints (radius 2, 2048 bits,
      ``rdFingerprintGenerator.GetMorganGenerator``) to ``reference``, in [0, 1].

    Raises ObjectiveError for an unknown name, for 'similarity' without a reference, and
    for 'sa'/'plogp' when RDKit's Contrib SA_Score is missing.
    """
    _check_name(name)
    ref_fp = None
    if name == "similarity":
        if reference is None:
            raise ObjectiveError("score 'similarity' needs a reference molecule")
        ref_fp = _fingerprint(reference)
    return _raw(name, mol, ref_fp)


# ----------------------------------------------------------------------------- transforms

# type -> (required params, optional params with defaults)
_TRANSFORMS: dict[str, tuple[tuple[str, ...], dict[str, float]]] = {
    "sigmoid": (("low", "high"), {"k": 10.0}),
    "reverse_sigmoid": (("low", "high"), {"k": 10.0}),
    "double_sigmoid": (("low", "high"), {"k": 10.0}),
    "window": (("low", "high"), {"k": 10.0}),  # alias of double_sigmoid
    "step": ((), {"low": -math.inf, "high": math.inf}),
}


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and not math.isnan(x)


def _check_transform(t: Any) -> None:
    """Validate a transform dict; raises ObjectiveError saying what is wrong."""
    if not isinstance(t, dict):
        raise ObjectiveError(f"transform must be a table/object, got {t!r}")
    kind = t.get("type")
    if kind not in _TRANSFORMS:
        raise ObjectiveError(
            f"transform type {kind!r} unknown; known types: {', '.join(_TRANSFORMS)}"
        )
    required, optional = _TRANSFORMS[kind]
    unknown = set(t) - {"type", *required, *optional}
    if unknown:
        raise ObjectiveError(f"{kind} transform: unknown parameter(s) {sorted(unknown)}")
    for p in required:
        if p not in t:
            raise ObjectiveError(f"{kind} transform needs '{p}'")
    for p, v in t.items():
        if p != "type" and not _is_number(v):
            raise ObjectiveError(f"{kind} transform: '{p}' must be a number, got {v!r}")
    if kind == "step" and "low" not in t and "high" not in t:
        raise ObjectiveError("step transform needs 'low' and/or 'high'")
    low, high = t.get("low", -math.inf), t.get("high", math.inf)
    if not low < high:
        raise ObjectiveError(f"{kind} transform needs low < high, got low={low}, high={high}")
    if t.get("k", 1.0) <= 0:
        raise ObjectiveError(f"{kind} transform needs k > 0, got k={t['k']}")


def _sigmoid(z: float) -> float:
    if z >= 0:
        return 1.0 / (1.0 + math.exp(-z))
    e = math.exp(z)
    return e / (1.0 + e)


def apply_transform(t: dict, x: float) -> float:
    """Map a raw value to [0, 1] (NaN stays NaN). ``t`` must have passed validation.

    With w = high - low and k the steepness (default 10):
    - sigmoid: 1 / (1 + exp(-k (x - mid) / w)), mid = (low + high) / 2; rises through 0.5 at
      mid, ~0.007 at low, ~0.993 at high.
    - reverse_sigmoid: 1 - sigmoid; falls from ~1 at low to ~0 at high.
    - double_sigmoid / window: sig(k (x - low) / w) * sig(k (high - x) / w); ~1 well inside
      [low, high], ~0.5 at either edge, falling to 0 outside.
    - step: 1 if low <= x <= high (either bound may be omitted), else 0.
    """
    if math.isnan(x):
        return math.nan
    kind, low, high = t["type"], t.get("low", -math.inf), t.get("high", math.inf)
    if kind == "step":
        return 1.0 if low <= x <= high else 0.0
    k, w = t.get("k", 10.0), high - low
    if kind in ("double_sigmoid", "window"):
        return _sigmoid(k * (x - low) / w) * _sigmoid(k * (high - x) / w)
    s = _sigmoid(k * (x - (low + high) / 2) / w)
    return s if kind == "sigmoid" else 1.0 - s


# ----------------------------------------------------------------------------- objectives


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
        _check_name(self.name)
        if not _is_number(self.weight) or not 0 < self.weight < math.inf:
            raise ObjectiveError(
                f"component {self.name!r}: weight must be > 0, got {self.weight!r}"
            )
        if self.transform is not None:
            _check_transform(self.transform)
        if self.name == "similarity":
            if not isinstance(self.reference, str):
                raise ObjectiveError("component 'similarity' needs a 'reference' SMILES")
            _reference_fp(self.reference)  # raises on an unparseable reference
        elif self.reference is not None:
            raise ObjectiveError(f"component {self.name!r}: 'reference' is only for similarity")

    def __call__(self, mol: Chem.Mol) -> float:
        """Raw score, then transform; NaN on failure."""
        ref_fp = _reference_fp(self.reference) if self.name == "similarity" else None
        x = _raw(self.name, mol, ref_fp)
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

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ObjectiveError(f"objective name must be a non-empty string, got {self.name!r}")
        if not self.components:
            raise ObjectiveError(f"objective {self.name!r} has no components")
        if self.aggregate not in AGGREGATES:
            raise ObjectiveError(
                f"objective {self.name!r}: aggregate {self.aggregate!r} unknown; "
                f"known: {', '.join(AGGREGATES)}"
            )
        if self.aggregate == "geometric":
            for c in self.components:
                if c.transform is None and c.name not in _UNIT_SCORES:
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

    def _is_single(self) -> bool:
        c = self.components[0]
        return len(self.components) == 1 and c.name == self.name and self.aggregate == "arithmetic"

    def to_dict(self) -> dict:
        """The compact entry ``{"name": "qed", ...}`` for a single score, else full form."""
        if self._is_single():
            return self.components[0].to_dict()
        return {
            "name": self.name,
            "aggregate": self.aggregate,
            "components": [c.to_dict() for c in self.components],
        }

    @classmethod
    def from_dict(cls, d: Any) -> Objective:
        if not isinstance(d, dict):
            raise ObjectiveError(f"an objective must be a table/object, got {d!r}")
        if "components" not in d:  # compact single-score entry
            return cls(name=d.get("name"), components=[Component.from_dict(d)])
        unknown = set(d) - {"name", "aggregate", "components"}
        if unknown:
            raise ObjectiveError(f"objective {d.get('name')!r}: unknown key(s) {sorted(unknown)}")
        comps = d["components"]
        if not isinstance(comps, list):
            raise ObjectiveError(f"objective {d.get('name')!r}: 'components' must be a list")
        parsed = []
        for i, c in enumerate(comps):
            try:
                parsed.append(Component.from_dict(c))
            except ObjectiveError as e:
                raise ObjectiveError(f"components[{i}]: {e}") from None
        return cls(
            name=d.get("name"), components=parsed, aggregate=d.get("aggregate", "arithmetic")
        )


def _drop_comments(x: Any) -> Any:
    """Copy of a parsed spec without "_"-prefixed keys (JSON has no comment syntax)."""
    if isinstance(x, dict):
        return {k: _drop_comments(v) for k, v in x.items() if not str(k).startswith("_")}
    if isinstance(x, list):
        return [_drop_comments(v) for v in x]
    return x


NO_OBJECTIVE = "none"  # the spec of a return-free dataset (a prior's): K = 0


class ObjectiveSet:
    """An ordered vector of K objectives; one reward entry each.

    K = 0 (``ObjectiveSet([])``, spec ``"none"``) is the return-free set of a prior's
    dataset: no rewards, no returns, no objective features.
    """

    def __init__(self, objectives: Sequence[Objective]):
        self.objectives: list[Objective] = list(objectives)
        seen: set[str] = set()
        for o in self.objectives:
            if o.name in seen:
                raise ObjectiveError(f"objective name {o.name!r} appears twice")
            seen.add(o.name)

    @property
    def names(self) -> list[str]:
        return [o.name for o in self.objectives]

    def __len__(self) -> int:
        return len(self.objectives)

    def signs(self) -> np.ndarray:
        """[K] float: +1 where a higher value is better, -1 where lower is (LOWER_IS_BETTER)."""
        return np.array([-1.0 if n in LOWER_IS_BETTER else 1.0 for n in self.names])

    def __eq__(self, other: object) -> bool:
        return isinstance(other, ObjectiveSet) and self.objectives == other.objectives

    def __repr__(self) -> str:
        return f"ObjectiveSet({self.names})"

    @classmethod
    def parse(cls, spec: str) -> ObjectiveSet:
        """Objectives from a command-line spec: names, "similarity=<SMILES>", or a file path.

        Raises ObjectiveError (one line) for unknown names and malformed or missing files.
        """
        spec = spec.strip()
        if spec.lower() == NO_OBJECTIVE:
            return cls([])
        if spec.lower().endswith((".json", ".toml")):
            return cls._from_file(Path(spec))
        objectives = []
        for token in spec.split(","):
            token = token.strip()
            if not token:
                raise ObjectiveError(f"empty objective name in spec {spec!r}")
            name, sep, value = token.partition("=")  # split on the first '=' (SMILES may hold '=')
            name = name.strip()
            if sep and name != "similarity":
                raise ObjectiveError(f"only 'similarity' takes '=<SMILES>', got {token!r}")
            reference = value.strip() if sep else None
            objectives.append(Objective(name, [Component(name, reference=reference)]))
        return cls(objectives)

    @classmethod
    def _from_file(cls, path: Path) -> ObjectiveSet:
        if not path.is_file():
            raise ObjectiveError(f"objective spec file {str(path)!r} not found")
        try:
            if path.suffix.lower() == ".json":
                data = json.loads(path.read_text())
            else:
                try:
                    import tomllib
                except ModuleNotFoundError:  # Python 3.10
                    import tomli as tomllib  # type: ignore[no-redef]
                data = tomllib.loads(path.read_text())
        except ValueError as e:  # JSONDecodeError and TOMLDecodeError are ValueErrors
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise ObjectiveError(f"{path}: malformed {path.suffix[1:].upper()}: {msg}") from None
        try:
            return cls.from_json(data)
        except ObjectiveError as e:
            raise ObjectiveError(f"{path}: {e}") from None

    def to_json(self) -> dict:
        """A JSON-able dict, ``{"objectives": [entry, ...]}``; ``from_json`` inverts it."""
        return {"objectives": [o.to_dict() for o in self.objectives]}

    @classmethod
    def from_json(cls, d: Any) -> ObjectiveSet:
        """Inverse of ``to_json``; keys starting with "_" are comments and are dropped."""
        d = _drop_comments(d)
        if not isinstance(d, dict) or not isinstance(d.get("objectives"), list):
            raise ObjectiveError("spec must be an object with an 'objectives' list")
        unknown = set(d) - {"objectives"}
        if unknown:
            raise ObjectiveError(f"spec: unknown key(s) {sorted(unknown)}")
        objectives = []
        for i, entry in enumerate(d["objectives"]):
            try:
                objectives.append(Objective.from_dict(entry))
            except ObjectiveError as e:
                raise ObjectiveError(f"objectives[{i}]: {e}") from None
        return cls(objectives)

    def score_mol(self, mol: Chem.Mol | None) -> np.ndarray:
        """[K] float64 scores of one molecule; NaN where a score fails (all NaN for None)."""
        return np.array([o(mol) for o in self.objectives], dtype=np.float64)


def describe(smiles_or_mol: str | Chem.Mol | None) -> dict[str, float]:
    """The standard descriptors reported with every generated compound.

    Returns {"qed", "logp", "sa", "mw", "tpsa", "hbd", "hba"} as floats; NaN where a score
    fails, and all NaN when a SMILES does not parse.
    """
    mol = to_mol(smiles_or_mol) if isinstance(smiles_or_mol, str) else smiles_or_mol
    return {name: score_mol(name, mol) for name in DESCRIBE_NAMES}
