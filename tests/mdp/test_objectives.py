"""Known-answer and behaviour tests for dt/mdp/objectives.py."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from rdkit.Chem import QED, Crippen

from dt.chem.molecules import to_mol
from dt.mdp import composite, transforms
from dt.mdp.objectives import ObjectiveError, ObjectiveSet
from dt.chem.scores import SCORE_NAMES, _sascorer, describe, score_mol

ASPIRIN = "CC(=O)Oc1ccccc1C(=O)O"
CAFFEINE = "Cn1c(=O)c2c(ncn2C)n(C)c1=O"
ERYTHROMYCIN = (
    "CCC1C(C(C(C(=O)C(CC(C(C(C(C(C(=O)O1)C)OC2CC(C(C(O2)C)O)(C)OC)C)"
    "OC3C(C(CC(O3)C)N(C)C)O)(C)O)C)C)O)(C)O"
)
DRUGS = [
    ASPIRIN,
    CAFFEINE,
    "CC(C)Cc1ccc(cc1)C(C)C(=O)O",  # ibuprofen
    "CC(=O)Nc1ccc(O)cc1",  # paracetamol
    "CN1CCC[C@H]1c1cccnc1",  # nicotine
    "OC(=O)c1ccccc1O",  # salicylic acid
    "c1ccc2ccccc2c1",
]
EXAMPLE_SPEC = Path(__file__).resolve().parents[2] / "examples" / "objective_spec.json"


def mol(smiles: str):
    m = to_mol(smiles)
    assert m is not None
    return m


# ----------------------------------------------------------------------------- raw scores


def test_qed_aspirin_matches_rdkit_and_literal():
    q = score_mol("qed", mol(ASPIRIN))
    assert q == pytest.approx(QED.qed(mol(ASPIRIN)), abs=1e-12)
    assert q == pytest.approx(0.550, abs=5e-4)


def test_descriptor_known_answers():
    assert score_mol("logp", mol(CAFFEINE)) == pytest.approx(-1.0293, abs=1e-4)
    assert score_mol("logp", mol(ASPIRIN)) == pytest.approx(1.3101, abs=1e-4)
    assert score_mol("tpsa", mol(ASPIRIN)) == pytest.approx(63.6, abs=1e-6)
    assert score_mol("mw", mol("CCO")) == pytest.approx(46.07, abs=5e-3)
    assert score_mol("hbd", mol(ASPIRIN)) == 1.0
    assert score_mol("hba", mol(ASPIRIN)) == 3.0
    assert score_mol("hbd", mol(CAFFEINE)) == 0.0
    assert score_mol("rotb", mol(ASPIRIN)) == 2.0
    assert score_mol("rings", mol("c1ccc2ccccc2c1")) == 2.0


def test_sa_simple_vs_complex():
    assert score_mol("sa", mol("c1ccccc1")) < 2.0
    assert score_mol("sa", mol(ERYTHROMYCIN)) > 5.0


@pytest.mark.parametrize("smiles", [ASPIRIN, "C1CCCCCCCC1"])  # the macrocycle gets a penalty
def test_plogp_hand_computation(smiles):
    m = mol(smiles)
    logp = Crippen.MolLogP(m)
    sa = _sascorer().calculateScore(m)
    largest = max(len(r) for r in m.GetRingInfo().AtomRings())
    cycle = max(0, largest - 6)
    expected = (
        (logp - 2.4570953396190123) / 1.434324401111988
        + (-sa + 3.0525811293166134) / 0.8335207024513095
        + (-cycle + 0.0485696876403053) / 0.2860212110245455
    )
    assert score_mol("plogp", m) == pytest.approx(expected, abs=1e-9)


def test_similarity():
    assert score_mol("similarity", mol(ASPIRIN), reference=mol(ASPIRIN)) == 1.0
    assert score_mol("similarity", mol(ASPIRIN), reference=mol("CCCCCCCCCC")) < 0.3
    with pytest.raises(ObjectiveError, match="reference"):
        score_mol("similarity", mol(ASPIRIN))


def test_failed_score_is_nan_not_zero():
    assert math.isnan(score_mol("qed", None))
    assert all(math.isnan(v) for v in describe("not a smiles").values())


def test_unknown_score_lists_known_names():
    with pytest.raises(ObjectiveError) as e:
        score_mol("potency", mol(ASPIRIN))
    assert all(n in str(e.value) for n in SCORE_NAMES)


def test_describe_keys_and_values():
    d = describe(ASPIRIN)
    assert list(d) == ["qed", "logp", "sa", "mw", "tpsa", "hbd", "hba"]
    assert d["tpsa"] == pytest.approx(63.6)
    assert describe(mol(ASPIRIN)) == d


# ----------------------------------------------------------------------------- spec parsing


def test_the_computed_objectives_and_transforms_are_importable_from_here_too():
    from dt.mdp import objectives

    assert objectives.Component is composite.Component
    assert objectives.Objective is composite.Objective
    assert objectives.apply_transform is transforms.apply_transform


def test_parse_names_and_similarity():
    assert ObjectiveSet.parse("qed").names == ["qed"]
    s = ObjectiveSet.parse("qed, logp,sa")
    assert s.names == ["qed", "logp", "sa"]
    sim = ObjectiveSet.parse(f"qed,similarity={ASPIRIN}")
    assert sim.names == ["qed", "similarity"]
    assert sim.objectives[1].components[0].reference == ASPIRIN  # '=' inside SMILES kept
    np.testing.assert_allclose(sim.score_mol(mol(ASPIRIN)), [QED.qed(mol(ASPIRIN)), 1.0])


@pytest.mark.parametrize(
    "spec, match",
    [
        ("qed,potency", "known scores: qed, logp"),
        ("qed,,logp", "empty"),
        ("qed,qed", "twice"),
        ("logp=3", "only 'similarity'"),
        ("similarity=C1CC", "not a valid SMILES"),
        ("similarity", "reference"),
        ("missing_file.json", "not found"),
    ],
)
def test_parse_errors(spec, match):
    with pytest.raises(ObjectiveError, match=match) as e:
        ObjectiveSet.parse(spec)
    assert "\n" not in str(e.value)


def test_example_json_spec():
    s = ObjectiveSet.parse(str(EXAMPLE_SPEC))
    assert s.names == ["drug_likeness", "logp", "similarity"]
    dl = s.objectives[0]
    assert dl.aggregate == "geometric"
    assert [c.name for c in dl.components] == ["qed", "sa", "mw"]
    assert [c.weight for c in dl.components] == [2, 1, 1]
    v = s.score_mol(mol(ASPIRIN))
    assert v.shape == (3,) and v.dtype == np.float64
    assert 0 < v[0] < 1 and v[1] == pytest.approx(1.3101) and v[2] == 1.0


TOML_SPEC = """
[[objectives]]
name = "drug_likeness"
aggregate = "geometric"

  [[objectives.components]]
  name = "qed"
  weight = 2

  [[objectives.components]]
  name = "sa"
  weight = 1
  transform = { type = "reverse_sigmoid", low = 2, high = 5 }

  [[objectives.components]]
  name = "mw"
  transform = { type = "window", low = 200, high = 500 }

[[objectives]]
name = "logp"

[[objectives]]
name = "similarity"
reference = "CC(=O)Oc1ccccc1C(=O)O"
"""


def test_toml_spec_equals_json_spec(tmp_path):
    path = tmp_path / "spec.toml"
    path.write_text(TOML_SPEC)
    assert ObjectiveSet.parse(str(path)) == ObjectiveSet.parse(str(EXAMPLE_SPEC))


@pytest.mark.parametrize(
    "text, match",
    [
        ('{"objectives": [{"name": "qed"}', "malformed JSON"),
        ('{"objective": []}', "'objectives' list"),
        ('{"objectives": [{"name": "qed", "wieght": 2}]}', r"objectives\[0\].*wieght"),
        (
            '{"objectives": [{"name": "x", "components": [{"name": "qed"}, {"name": "pot"}]}]}',
            r"objectives\[0\]: components\[1\]: unknown score 'pot'",
        ),
    ],
)
def test_malformed_json_file(tmp_path, text, match):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(ObjectiveError, match=match) as e:
        ObjectiveSet.parse(str(path))
    assert str(path) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("name, text, match", [
    ("deep.json", "[" * 100_000 + "]" * 100_000, "malformed JSON: nested too deeply"),
    ("deep.toml", "a = " + "[" * 100_000 + "]" * 100_000, "malformed TOML: nested too deeply"),
    # parsable, but deeper than any spec: refused before anything recurses into it
    ("deep2.json", '{"objectives": [{"name": "qed", "x": ' + "[" * 200 + "]" * 200 + "}]}",
     "nested deeper than 32 levels"),
    ("empty.json", '{"objectives": []}', "'objectives' is empty.*--objective none"),
    ("empty.toml", "objectives = []", "'objectives' is empty.*--objective none"),
])
def test_spec_files_nested_too_deep_or_listing_nothing_are_one_line_errors(tmp_path, name,
                                                                           text, match):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ObjectiveError, match=match) as e:
        ObjectiveSet.parse(str(path))
    assert str(path) in str(e.value) and "\n" not in str(e.value)


def test_an_empty_objective_list_is_still_a_saved_prior_set():
    # what a return-free dataset's objectives.json holds: only a user's spec file must not
    assert len(ObjectiveSet.from_json({"objectives": []})) == 0
    assert ObjectiveSet.parse("none") == ObjectiveSet.from_json({"objectives": []})


def test_a_spec_file_with_a_byte_order_mark_reads(tmp_path):
    path = tmp_path / "bom.json"
    path.write_bytes(b"\xef\xbb\xbf" + b'{"objectives": [{"name": "qed"}]}')
    assert ObjectiveSet.parse(str(path)).names == ["qed"]


def test_malformed_toml_file(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[[objectives]\nname = 'qed'\n")
    with pytest.raises(ObjectiveError, match="malformed TOML"):
        ObjectiveSet.parse(str(path))


def test_json_round_trip():
    s = ObjectiveSet.parse(str(EXAMPLE_SPEC))
    d = s.to_json()
    assert "_doc" not in d
    d2 = json.loads(json.dumps(d))
    assert ObjectiveSet.from_json(d2) == s
    assert ObjectiveSet.from_json(d2).to_json() == d
    assert ObjectiveSet.parse("qed,logp").to_json() == {
        "objectives": [{"name": "qed"}, {"name": "logp"}]
    }


def test_signs_mark_lower_is_better():
    np.testing.assert_array_equal(ObjectiveSet.parse("qed,sa,logp").signs(), [1.0, -1.0, 1.0])


# ----------------------------------------------------------------------------- measured


def test_measured_column_on_the_command_line():
    s = ObjectiveSet.parse("qed,column=pIC50,column=clearance:lower:mL/min/kg")
    assert s.names == ["qed", "pIC50", "clearance"]
    np.testing.assert_array_equal(s.measured(), [False, True, True])
    np.testing.assert_array_equal(s.signs(), [1.0, 1.0, -1.0])
    assert [o.units for o in s.measured_objectives] == [None, "mL/min/kg"]
    assert ObjectiveSet.parse("column=pIC50:higher:log units").objectives[0].units == "log units"
    v = s.score_mol(mol(ASPIRIN))  # not computable: NaN, never an error
    assert v[0] == pytest.approx(QED.qed(mol(ASPIRIN))) and np.isnan(v[1:]).all()
    assert np.isnan(ObjectiveSet.parse("column=pIC50").score_mol(None)).all()


def test_measured_spec_file_direction_and_round_trip(tmp_path):
    path = tmp_path / "spec.json"
    path.write_text(json.dumps({"objectives": [
        {"name": "sa", "direction": "higher"},  # a direction overrides the default
        {"name": "potency", "column": "pIC50 (nM)", "units": "log units"},
        {"column": "clearance", "direction": "lower"},
    ]}))
    s = ObjectiveSet.parse(str(path))
    assert s.names == ["sa", "potency", "clearance"]
    np.testing.assert_array_equal(s.signs(), [1.0, 1.0, -1.0])
    np.testing.assert_array_equal(s.measured(), [False, True, True])
    assert s.measured_objectives[0].column == "pIC50 (nM)"
    d = s.to_json()
    assert d["objectives"][1] == {"name": "potency", "column": "pIC50 (nM)",
                                  "direction": "higher", "units": "log units"}
    assert ObjectiveSet.from_json(json.loads(json.dumps(d))) == s
    # a spec without measured objectives or directions keeps its old JSON (old models load)
    assert ObjectiveSet.parse("qed,sa").to_json() == {"objectives": [{"name": "qed"},
                                                                      {"name": "sa"}]}
    assert not ObjectiveSet.parse("qed,sa").measured().any()


@pytest.mark.parametrize("spec, match", [
    ("column=", "give the column's name"),
    ("column=pIC50:up", "direction must be 'higher' or 'lower'"),
    ("column=logp", "an RDKit score's"),
    ("column=pIC50,column=pIC50", "twice"),
    ("pIC50=3", "'column' \\(=NAME\\)"),
])
def test_measured_parse_errors(spec, match):
    with pytest.raises(ObjectiveError, match=match) as e:
        ObjectiveSet.parse(spec)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("entry, match", [
    ({"name": "x", "components": [{"name": "qed"}, {"column": "pIC50"}]}, "composite"),
    ({"column": "pIC50", "unit": "nM"}, "unknown key"),
    ({"name": "qed", "direction": "down"}, "direction"),
])
def test_measured_spec_errors(tmp_path, entry, match):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"objectives": [entry]}))
    with pytest.raises(ObjectiveError, match=match):
        ObjectiveSet.parse(str(path))


def test_terminal_rewards_round_trip_and_hold_every_objective():
    dense = ObjectiveSet.parse("qed,column=pIC50")
    assert dense.rewards == "dense" and dense.held().tolist() == [False, True]
    assert "rewards" not in dense.to_json()  # older files read the same
    terminal = dense.with_rewards("terminal")
    assert terminal.held().tolist() == [True, True] and terminal != dense
    back = ObjectiveSet.from_json(terminal.to_json())
    assert back == terminal and back.rewards == "terminal"
    with pytest.raises(ObjectiveError, match="rewards must be one of dense, terminal, auto"):
        ObjectiveSet.from_json({"objectives": [{"name": "qed"}], "rewards": "sparse"})


def test_a_spec_files_own_rewards_win_over_the_default_setting(tmp_path):
    """parse(spec, rewards): the setting of named objectives and of a file without its own
    "rewards" key; a file's key wins (build_dataset.py applies an explicit --rewards after)."""
    own = tmp_path / "own.json"
    own.write_text(json.dumps({"objectives": [{"name": "logp"}], "rewards": "terminal"}))
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps({"objectives": [{"name": "logp"}]}))
    assert ObjectiveSet.parse(str(own), rewards="auto").forms == ("terminal",)
    assert ObjectiveSet.parse(str(plain), rewards="auto").forms == ("dense",)  # auto: logP dense
    assert ObjectiveSet.parse(str(plain), rewards="terminal").forms == ("terminal",)
    assert ObjectiveSet.parse("qed,logp", rewards="auto").forms == ("terminal", "dense")
    assert ObjectiveSet.parse(str(own)).forms == ("terminal",)


def test_auto_rewards_give_qed_and_sa_terminal_forms_and_round_trip():
    auto = ObjectiveSet.parse("qed,logp,sa,tpsa,column=pIC50").with_rewards("auto")
    assert auto.forms == ("terminal", "dense", "terminal", "dense", "dense")
    assert auto.held().tolist() == [True, False, True, False, True]  # measured: always held
    assert auto.rewards == ["terminal", "dense", "terminal", "dense", "dense"]
    back = ObjectiveSet.from_json(auto.to_json())
    assert back == auto and back != auto.with_rewards("terminal")
    assert ObjectiveSet.parse("qed").with_rewards("auto").rewards == "terminal"
    assert "rewards" not in ObjectiveSet.parse("logp").with_rewards("auto").to_json()
    # a transformed or aggregated QED is not the plain score: dense
    spec = {"objectives": [{"name": "q", "components": [
        {"name": "qed", "transform": {"type": "sigmoid", "low": 0.5, "high": 0.9}}]}],
        "rewards": "auto"}
    assert ObjectiveSet.from_json(spec).forms == ("dense",)
    with pytest.raises(ObjectiveError, match="or a list of 2 forms"):
        ObjectiveSet.parse("qed,logp").with_rewards(["terminal"])
    with pytest.raises(ObjectiveError, match="or a list of 1 forms"):
        ObjectiveSet.from_json({"objectives": [{"name": "qed"}], "rewards": ["sparse"]})
