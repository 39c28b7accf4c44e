"""dt.data.measured: measured values checked as rows stream by (skips by reason, the column
checks and their one-line errors), duplicate rows averaged (known answers), and the card's
sections on measured objectives and a learned proxy."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from rdkit import Chem

from dt.data.corpus import BuildError
from dt.data.measured import MeasuredValues, average_duplicates, measured_card, proxy_card
from dt.mdp.objectives import Measured, ObjectiveSet

PIC50 = Measured(name="pIC50", column="pIC50")
CLEARANCE = Measured(name="clearance", column="CL", direction="lower", units="mL/min")


def _stream(objectives, records):
    """Run ``records`` through MeasuredValues: (what went on, what was skipped, the checker)."""
    skipped = []
    values = MeasuredValues(objectives, lambda reason, example: skipped.append((reason, example)))
    return list(values(iter(records))), skipped, values


def test_numbers_go_on_as_floats_and_the_rest_is_skipped_by_reason():
    kept, skipped, values = _stream([PIC50, CLEARANCE], [
        ("CCO", ("5.5", " 12 ")),  # blanks around a number are no problem
        ("CCN", ("NA", "3")),  # a missing value
        ("CCC", (">10", "3")),  # a qualified value is not a number
        ("CCS", ("6", "active")),
        ("", ("7", "1")),  # no molecule: passed on for the SMILES's own reason
        ("c1ccccc1", ("1e1", "0")),
    ])
    assert kept == [("CCO", (5.5, 12.0)), ("", ()), ("c1ccccc1", (10.0, 0.0))]
    assert all(isinstance(v, float) for _, vs in kept for v in vs)
    assert skipped == [("missing pIC50", "CCN"), ("pIC50 not a number", "CCC (pIC50='>10')"),
                       ("clearance not a number", "CCS (CL='active')")]
    # per column: the rows with a number in the cell (a skipped row still counts its others)
    assert values.numeric == [3, 4]
    assert values.texts == [[">10"], ["active"]]


def test_a_row_is_skipped_once_for_its_first_problem():
    kept, skipped, values = _stream([PIC50, CLEARANCE], [("CCO", ("", "n/a")),
                                                         ("CCN", ("x", "y"))])
    assert kept == [] and skipped == [("missing pIC50", "CCO"),
                                      ("pIC50 not a number", "CCN (pIC50='x')")]
    assert values.numeric == [0, 0] and values.texts == [["x"], ["y"]]


def test_at_most_three_texts_are_kept_for_the_error():
    _, _, values = _stream([PIC50], [(f"C{i}", (f"t{i}",)) for i in range(6)])
    assert values.texts == [["t0", "t1", "t2"]]


def _check_error(values: MeasuredValues, path, rows: int) -> str:
    with pytest.raises(BuildError) as err:
        values.check(str(path), rows)
    message = str(err.value)
    assert "\n" not in message
    return message


def test_a_column_never_numeric_or_empty_stops_the_build_in_one_line(tmp_path):
    _, _, texts = _stream([PIC50], [("CCO", ("active",)), ("CCN", (">10",))])
    assert _check_error(texts, tmp_path / "assay.csv", 2) == (
        "assay.csv: column 'pIC50' is never numeric (e.g. 'active', '>10'; 2 rows read)")
    _, _, empty = _stream([PIC50], [("CCO", ("",)), ("CCN", (None,))])
    assert _check_error(empty, tmp_path / "assay.csv.gz", 2) == (
        "assay.csv.gz: column 'pIC50' is empty (2 rows read)")
    _, _, fine = _stream([PIC50], [("CCO", ("",)), ("CCN", ("4",))])
    fine.check(str(tmp_path / "assay.csv"), 2)  # one number is enough


def test_an_sdf_without_the_property_names_the_properties_it_has(tmp_path):
    sdf = tmp_path / "m.sdf"
    writer = Chem.SDWriter(str(sdf))
    for smi, value in (("CCO", "1.0"), ("CCN", "2.0")):
        m = Chem.MolFromSmiles(smi)
        m.SetProp("clearance", value)
        m.SetProp("source", "lab")
        writer.write(m)
    writer.close()
    _, _, values = _stream([PIC50], [("CCO", (None,)), ("CCN", (None,))])
    assert _check_error(values, sdf, 2) == (
        "m.sdf: no record has property 'pIC50' for column=pIC50 (properties: clearance, source)")


def test_average_duplicates_known_answers():
    keys = np.array([7, 3, 7, 9, 3, 7])
    values = np.array([[1.0, 10.0], [2.0, 0.1], [2.0, 10.0], [5.0, 5.0], [2.0, 0.1],
                       [6.0, 10.0]])
    keep, mean, counts = average_duplicates(keys, values)
    assert keep.tolist() == [True, True, False, True, False, False]  # the first row of each
    assert mean.shape == (6, 2)
    np.testing.assert_allclose(mean[[0, 2, 5]], [[3.0, 10.0]] * 3)  # (1 + 2 + 6) / 3
    assert (mean[[1, 4]] == [2.0, 0.1]).all()  # rows that agree keep their value exactly
    assert (mean[3] == [5.0, 5.0]).all()
    assert counts == {"rows": 3, "molecules": 2, "differing": 1}


def test_agreeing_rows_keep_a_value_a_sum_would_round():
    v = 0.1 + 0.2  # 0.30000000000000004: three of them sum and divide to another float
    keep, mean, counts = average_duplicates(np.array([1, 1, 1]), np.full((3, 1), v))
    assert (mean == v).all() and keep.tolist() == [True, False, False]
    assert counts == {"rows": 2, "molecules": 1, "differing": 0}


def test_no_duplicates_change_nothing():
    values = np.array([[1.0], [2.0], [3.0]])
    keep, mean, counts = average_duplicates(np.array([5, 1, 3]), values)
    assert keep.all() and (mean == values).all()
    assert counts == {"rows": 0, "molecules": 0, "differing": 0}


def _summary(proxy=None) -> SimpleNamespace:
    return SimpleNamespace(
        returns={"qed": {"min": 0.2, "p50": 0.5, "max": 0.9},
                 "pIC50": {"min": 4.5, "p50": 6.25, "max": 8.0}},
        duplicates={"rows": 3, "molecules": 2, "differing": 1}, proxy=proxy or {})


def test_no_measured_objective_no_card_section():
    assert measured_card(SimpleNamespace(input="m.smi"), ObjectiveSet.parse("qed,logp"),
                         _summary()) == []
    assert proxy_card({}) == []


@pytest.mark.parametrize("path, source", [("/x/assay.csv", "CSV column"),
                                          ("/x/assay.sdf.gz", "SDF property")])
def test_the_measured_section_names_source_direction_units_range_and_duplicates(path, source):
    objectives = ObjectiveSet.parse("qed,column=pIC50:higher:log units")
    lines = measured_card(SimpleNamespace(input=path), objectives, _summary())
    assert lines[:2] == ["", "## Measured objectives (read from the input, not computed)"]
    assert f"| pIC50 | {source} `pIC50` | higher | log units | 4.5 | 6.25 | 8.0 |" in lines
    assert not any(x.startswith("| qed |") for x in lines)  # computed objectives: not here
    assert lines[-1] == ("Duplicate molecules (one canonical SMILES on several rows): 3 rows "
                         "merged into 2 molecules, 1 of them with differing values (averaged).")
    assert "it holds its return-to-go at the target." in " ".join(lines)


def test_a_measured_objective_without_units_or_returns_gets_placeholders():
    lines = measured_card(SimpleNamespace(input="a.csv"),
                          ObjectiveSet.parse("column=CL:lower"),
                          SimpleNamespace(returns={}, duplicates={}, proxy={}))
    assert "| CL | CSV column `CL` | lower | - | None | None | None |" in lines
    assert lines[-1].startswith("Duplicate molecules (one canonical SMILES on several rows): "
                                "0 rows merged into 0 molecules, 0 of them")


PROXY = {"objectives": ["pIC50"], "training_molecules": 40,
         "fit": {"members": 8, "ridge": 1.0, "seed": 3},
         "validation": {"molecules": 10, "source": "validation split",
                        "r2": {"pIC50": 0.61}, "mae": {"pIC50": 0.42}},
         "domain": {"threshold": 0.35}}


def test_with_a_proxy_the_section_says_how_rewards_come_from_it():
    lines = measured_card(SimpleNamespace(input="a.csv"), ObjectiveSet.parse("column=pIC50"),
                          _summary(PROXY))
    text = " ".join(lines)
    assert "a learned proxy p (below) predicts it" in text
    assert "held" not in text and "holds its return-to-go" not in text
    assert lines[-len(proxy_card(PROXY)):] == proxy_card(PROXY)  # the proxy's section last


def test_the_proxy_section_records_the_fit_and_its_validation():
    lines = proxy_card(PROXY)
    assert lines[1] == "## Learned proxy (`proxy/`)"
    assert lines[3] == ("A bootstrap ensemble of 8 ridge regressions (penalty 1.0, seed 3) over "
                        "Morgan fingerprints (radius 2, 2048 bits),")
    assert lines[4] == ("fitted on 40 training molecules and scored on 10 molecules "
                        "(validation split):")
    assert "| pIC50 | 0.61 | 0.42 |" in lines
    assert any("under 0.35 is flagged as outside the proxy's domain" in x for x in lines)
    # a record missing its details: question marks, not a KeyError
    sparse = proxy_card({"objectives": ["pIC50"]})
    assert any("ensemble of ? ridge regressions (penalty ?, seed ?)" in x for x in sparse)
    assert "| pIC50 | None | None |" in sparse


def test_measured_values_are_nan_to_the_objective_itself():
    # the reason the build takes them from the input: no structure gives them
    assert math.isnan(PIC50(Chem.MolFromSmiles("CCO")))
