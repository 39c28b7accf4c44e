"""Known-answer tests for dt/mdp/transforms.py (desirability transforms)."""

from __future__ import annotations

import math

import pytest

from dt.chem.scores import ObjectiveError
from dt.mdp.composite import Component
from dt.mdp.transforms import apply_transform, check_transform, is_number


def test_transforms_at_known_points():
    sig = {"type": "sigmoid", "low": 2, "high": 6}
    assert apply_transform(sig, 4.0) == pytest.approx(0.5)
    assert apply_transform(sig, 2.0) == pytest.approx(1 / (1 + math.exp(5)))
    assert apply_transform(sig, 6.0) == pytest.approx(1 / (1 + math.exp(-5)))
    assert apply_transform({**sig, "k": 2}, 6.0) == pytest.approx(1 / (1 + math.exp(-1)))
    rev = {"type": "reverse_sigmoid", "low": 2, "high": 6}
    assert apply_transform(rev, 3.0) == pytest.approx(1 - apply_transform(sig, 3.0))
    win = {"type": "window", "low": 200, "high": 500}
    assert apply_transform(win, 350.0) > 0.98
    assert apply_transform(win, 200.0) == pytest.approx(0.5, abs=1e-4)
    assert apply_transform(win, 1000.0) < 1e-6
    assert apply_transform({**win, "type": "double_sigmoid"}, 321.0) == apply_transform(win, 321.0)
    step = {"type": "step", "low": 1, "high": 3}
    assert [apply_transform(step, x) for x in (0.5, 1, 2, 3, 3.5)] == [0, 1, 1, 1, 0]
    assert apply_transform({"type": "step", "high": 3}, -1e9) == 1.0
    assert math.isnan(apply_transform(sig, math.nan))
    assert apply_transform(sig, 1e6) == 1.0 and apply_transform(sig, -1e6) == 0.0  # no overflow


@pytest.mark.parametrize(
    "transform, match",
    [
        ({"type": "cubic"}, "unknown"),
        ({"type": "sigmoid", "low": 1}, "needs 'high'"),
        ({"type": "sigmoid", "low": 5, "high": 1}, "low < high"),
        ({"type": "sigmoid", "low": 1, "high": "x"}, "number"),
        ({"type": "sigmoid", "low": 1, "high": 2, "k": -1}, "k > 0"),
        ({"type": "step"}, "low' and/or 'high"),
        ({"type": "window", "low": 1, "high": 2, "width": 3}, "unknown parameter"),
    ],
)
def test_malformed_transform(transform, match):
    with pytest.raises(ObjectiveError, match=match):
        check_transform(transform)
    with pytest.raises(ObjectiveError, match=match):  # a component checks its transform
        Component("logp", transform=transform)


def test_is_number_refuses_bools_and_nan():
    assert is_number(1) and is_number(2.5) and is_number(math.inf)
    assert not is_number(True) and not is_number(math.nan) and not is_number("1")
