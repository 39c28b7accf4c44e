"""Known-answer and behaviour tests for dt/mdp/composite.py (components and aggregates)."""

from __future__ import annotations

import math

import pytest
from rdkit.Chem import QED

from dt.chem import scores
from dt.chem.molecules import to_mol
from dt.chem.scores import ObjectiveError, score_mol
from dt.mdp.composite import Component, Objective

ASPIRIN = "CC(=O)Oc1ccccc1C(=O)O"


def mol(smiles: str):
    m = to_mol(smiles)
    assert m is not None
    return m


def test_aggregates_on_hand_numbers():
    # Transforms with known outputs on aspirin (logp 1.3101): sigmoid mid 1.3101 -> 0.5,
    # step -> 1, and qed ~0.5501 raw.
    m = mol(ASPIRIN)
    half = Component("logp", weight=3, transform={"type": "sigmoid", "low": 0.3101, "high": 2.3101})
    one = Component("logp", weight=1, transform={"type": "step", "low": 0})
    q = Component("qed", weight=2)
    qv = QED.qed(m)
    arith = Objective("a", [half, one, q])(m)
    geo = Objective("g", [half, one, q], aggregate="geometric")(m)
    assert arith == pytest.approx((3 * 0.5 + 1 * 1 + 2 * qv) / 6)
    assert geo == pytest.approx((0.5**3 * 1 * qv**2) ** (1 / 6))
    zero = Component("logp", transform={"type": "step", "high": 0})
    assert Objective("z", [q, zero], aggregate="geometric")(m) == 0.0


def test_nan_component_makes_aggregate_nan(monkeypatch):
    o = Objective("a", [Component("qed"), Component("logp")])
    assert math.isnan(o(None))

    def broken(m):
        raise RuntimeError("RDKit failed")

    monkeypatch.setitem(scores._SCORERS, "logp", broken)  # a score that raises -> NaN
    assert math.isnan(score_mol("logp", mol(ASPIRIN)))
    assert math.isnan(o(mol(ASPIRIN)))
    assert math.isnan(Objective("g", [Component("qed")] * 2, aggregate="geometric")(None))


def test_geometric_needs_unit_values():
    with pytest.raises(ObjectiveError, match="transform"):
        Objective("g", [Component("qed"), Component("mw")], aggregate="geometric")
    with pytest.raises(ObjectiveError, match="aggregate"):
        Objective("g", [Component("qed")], aggregate="harmonic")


def test_component_and_objective_round_trip_and_direction():
    c = Component("sa", weight=2, transform={"type": "reverse_sigmoid", "low": 2, "high": 5})
    assert Component.from_dict(c.to_dict()) == c
    o = Objective("drug_likeness", [Component("qed"), c], aggregate="geometric")
    assert Objective.from_dict(o.to_dict()) == o
    assert Objective("sa", [Component("sa")]).sign == -1.0  # SA: lower is better by default
    assert Objective("sa", [Component("sa")], direction="higher").sign == 1.0
    with pytest.raises(ObjectiveError, match="direction"):
        Objective("qed", [Component("qed")], direction="up")
    with pytest.raises(ObjectiveError, match="only for similarity"):
        Component("qed", reference="CCO")
