"""Corpus readers: SMILES with the measured values logged beside them (CSV, SDF), bad input."""

from __future__ import annotations

import gzip
import math

import pytest
from rdkit import Chem

from dt.data.corpus import BuildError, parse_value, read_records, read_smiles, sdf_properties


def _sdf(path, entries):
    """An SDF file of (SMILES, {property: value}) entries, written with RDKit."""
    w = Chem.SDWriter(str(path))
    for smi, props in entries:
        m = Chem.MolFromSmiles(smi)
        for k, v in props.items():
            m.SetProp(k, str(v))
        w.write(m)
    w.close()
    return path


def test_csv_values_travel_with_their_smiles(tmp_path):
    path = tmp_path / "m.csv.gz"
    with gzip.open(path, "wt") as f:
        f.write("ID,SMILES,pIC50,clearance\n1,CCO,7.5,12\n2,CCN,,3\n3,c1ccccc1\n")
    rows = list(read_records(path, ["pIC50", "clearance"]))
    assert rows == [("CCO", ("7.5", "12")), ("CCN", ("", "3")), ("c1ccccc1", (None, None))]
    assert list(read_smiles(path)) == ["CCO", "CCN", "c1ccccc1"]


def test_sdf_properties_are_values(tmp_path):
    path = _sdf(tmp_path / "m.sdf", [("CCO", {"pIC50": 6.5, "ID": "a"}), ("CCN", {"ID": "b"})])
    assert list(read_records(path, ["pIC50"])) == [("CCO", ("6.5",)), ("CCN", (None,))]
    assert sdf_properties(path) == ["pIC50", "ID"]


@pytest.mark.parametrize("name, text, columns, match", [
    ("m.csv", "smiles,IC50,id\nCCO,1,2\n", ["pIC50"], "no column 'pIC50'.*columns: smiles, IC50, id"),
    ("m.smi", "CCO\n", ["pIC50"], "SMILES file, which has no columns"),
    ("m.csv", "a,b\n1,2\n", ["a"], "no 'smiles' column"),
    ("m.tsv", "x", [], "unknown input format"),
])
def test_bad_input_fails_before_the_first_row(tmp_path, name, text, columns, match):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(BuildError, match=match) as e:
        read_records(path, columns)  # eager: no next() needed
    assert "\n" not in str(e.value)


def test_parse_value():
    assert parse_value(" 7.25 ") == 7.25 and parse_value("-1e-3") == -0.001
    for missing in (None, "", "  ", "NA", "n/a", "NaN", "null", "None"):
        assert math.isnan(parse_value(missing)), missing
    for bad in (">10", "active", "inf", "1,5"):
        with pytest.raises(ValueError):
            parse_value(bad)
