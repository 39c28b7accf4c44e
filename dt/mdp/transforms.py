"""Desirability transforms: a raw score mapped to [0, 1], as a composite objective's
component carries it (``{"type": "sigmoid", "low": 2, "high": 5}``, see ``dt.mdp.composite``).

A transform is the plain dict of an objective spec; :func:`check_transform` validates one and
:func:`apply_transform` applies it. NaN (a failed score) stays NaN.
"""

from __future__ import annotations

import math
from typing import Any

from dt.chem.scores import ObjectiveError


# type -> (required params, optional params with defaults)
TRANSFORMS: dict[str, tuple[tuple[str, ...], dict[str, float]]] = {
    "sigmoid": (("low", "high"), {"k": 10.0}),
    "reverse_sigmoid": (("low", "high"), {"k": 10.0}),
    "double_sigmoid": (("low", "high"), {"k": 10.0}),
    "window": (("low", "high"), {"k": 10.0}),  # alias of double_sigmoid
    "step": ((), {"low": -math.inf, "high": math.inf}),
}


def is_number(x: Any) -> bool:
    """A real number, not NaN (a bool is not one, though Python counts it as an int)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and not math.isnan(x)


def check_transform(t: Any) -> None:
    """Validate a transform dict; raises ObjectiveError saying what is wrong."""
    if not isinstance(t, dict):
        raise ObjectiveError(f"transform must be a table/object, got {t!r}")
    kind = t.get("type")
    if kind not in TRANSFORMS:
        raise ObjectiveError(
            f"transform type {kind!r} unknown; known types: {', '.join(TRANSFORMS)}"
        )
    required, optional = TRANSFORMS[kind]
    unknown = set(t) - {"type", *required, *optional}
    if unknown:
        raise ObjectiveError(f"{kind} transform: unknown parameter(s) {sorted(unknown)}")
    for p in required:
        if p not in t:
            raise ObjectiveError(f"{kind} transform needs '{p}'")
    for p, v in t.items():
        if p != "type" and not is_number(v):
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
