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


BOM = "\ufeff"


@pytest.mark.parametrize("name", ["m.csv", "m.csv.gz"])
@pytest.mark.parametrize("encoding", ["utf-8", "utf-16"])
def test_a_byte_order_mark_and_blank_rows_do_not_reach_the_records(tmp_path, name, encoding):
    # as spreadsheets save a table: a mark before the header, CRLF, blank rows among the rest
    text = f"{BOM}Smiles,name,pIC50\r\nCCO,a,7.5\r\n\r\n,,\r\nCCN,b,6\r\n\r\n"
    data = text.encode(encoding) if encoding == "utf-8" else text[1:].encode("utf-16")
    path = tmp_path / name
    path.write_bytes(gzip.compress(data) if name.endswith(".gz") else data)
    assert list(read_records(path, ["pIC50"])) == [("CCO", ("7.5",)), ("CCN", ("6",))]


def test_a_byte_order_mark_before_a_smiles_header_and_blank_lines_are_skipped(tmp_path):
    path = tmp_path / "m.smi"
    path.write_text(f"{BOM}smiles id\n\nCCO 1\n   \nc1ccccc1 2\n\n", encoding="utf-8")
    assert list(read_smiles(path)) == ["CCO", "c1ccccc1"]
    path.write_text(f"{BOM}CCO\n\nCCN\n", encoding="utf-8")  # no header: the mark goes alone
    assert list(read_smiles(path)) == ["CCO", "CCN"]
    path.write_text("\n\nsmiles\nCCO\n", encoding="utf-8")  # the header is the first line read
    assert list(read_smiles(path)) == ["CCO"]


def test_a_csv_header_after_blank_rows_and_an_empty_smiles_cell(tmp_path):
    path = tmp_path / "m.csv"
    path.write_text("\n\nsmiles,v\nCCO,1\n,2\n", encoding="utf-8")
    # a row with a value but no SMILES is a row (counted as such), not a blank one
    assert list(read_records(path, ["v"])) == [("CCO", ("1",)), ("", ("2",))]


def test_open_text_reads_every_corpus_encoding(tmp_path):
    from dt.data.corpus import open_text

    for data in (b"\xef\xbb\xbfsmiles\n", "smiles\n".encode("utf-16"), b"smiles\n"):
        (tmp_path / "x.csv").write_bytes(data)
        with open_text(tmp_path / "x.csv") as f:
            assert f.read() == "smiles\n"
