"""dt.generate.outputs without a model: the compound table's columns (one prediction per
measured objective, from the regressor of higher validation R²), CSV and SDF written whole
or not at all, and the grid: compounds spanning the achieved range, one cell each, labelled
with their spreadsheet row."""

from __future__ import annotations

import csv
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image, ImageDraw
from rdkit import Chem

from dt.generate.outputs import (GRID_CELL, compound_rows, grid_compounds, write_csv, write_grid,
                                 write_sdf)
from dt.generate.rollout import Rollout
from dt.surrogates.minmax import featurize

TRAIN = ["CCO", "CCCO", "c1ccccc1O", "CC(=O)Nc1ccc(O)cc1"]
MADE = ["CCO", "", "CCCCCCCCCCCCCCCCCCCCCl", "c1ccccc1O"]


class _Regressor:
    """A surrogate or proxy stand-in: predictions 1, 2, 3... per molecule, by SMILES."""

    def __init__(self, names, r2, offset=0.0):
        self.names, self.validation = names, {"r2": r2}
        self.offset = offset
        self.train = featurize(TRAIN).counts

    def predict(self, smiles):
        n = len(smiles)
        pred = np.arange(1, n + 1, dtype=float)[:, None] + self.offset + np.zeros(len(self.names))
        pred[[not s for s in smiles]] = np.nan
        return pred, np.where(np.isnan(pred), np.nan, 0.25)

    def similarity(self, smiles):
        return np.array([np.nan if not s else 1.0 if s in TRAIN else 0.1 for s in smiles])


def _policy(surrogate=None, proxy=None, measured=True):
    names = ["pIC50", "qed"] if measured else ["qed"]
    return SimpleNamespace(names=names, measured_names=["pIC50"] if measured else [],
                           surrogate=surrogate, proxy=proxy)


def _results(k: int, smiles=MADE, predicted=False):
    out = []
    for i, s in enumerate(smiles):
        achieved = np.array([np.nan, 0.1 * i])[-k:] if k == 2 else np.array([0.1 * i])
        out.append(Rollout(s, np.full(k, 0.5), achieved, 3 + i, True, [],
                           min_step_loglik=-1.23456,
                           predicted=np.full(k, 0.4) if predicted else None,
                           predicted_sd=np.full(k, 0.05) if predicted else None))
    return out


def test_a_measured_objective_gets_one_prediction_and_a_blank_achieved_value():
    policy = _policy(surrogate=_Regressor(["pIC50", "qed"], {"pIC50": 0.5}))
    rows = compound_rows(policy, _results(2), training=None)
    cols = list(rows[0])
    assert cols[:6] == ["smiles", "target_pIC50", "target_qed", "pIC50", "qed", "unmeasured"]
    assert cols[6:9] == ["pIC50_predicted", "pIC50_predicted_sd", "pIC50_in_domain"]
    assert not any(c.startswith("qed_predicted") for c in cols)  # computed: achieved instead
    assert all(r["pIC50"] == "" and r["unmeasured"] == "pIC50" for r in rows)
    assert [r["pIC50_predicted"] for r in rows] == [1.0, "", 3.0, 4.0]
    assert rows[0]["pIC50_predicted_sd"] == 0.25 and rows[1]["pIC50_predicted_sd"] == ""
    # in domain: similarity to the surrogate's training molecules of at least 0.3
    assert [r["pIC50_in_domain"] for r in rows] == [True, "", False, True]
    assert rows[0]["novel"] == "" and rows[2]["steps"] == 5 and rows[0]["min_step_loglik"] == -1.235
    assert {"mw", "logp", "sa"} <= set(rows[0]) and rows[1]["qed"] == 0.1


def test_the_regressor_of_higher_validation_r2_is_the_one_reported():
    surrogate = _Regressor(["pIC50", "qed"], {"pIC50": 0.5})
    proxy = _Regressor(["pIC50"], {"pIC50": 0.8}, offset=10.0)
    rows = compound_rows(_policy(surrogate, proxy), _results(2), training=None)
    assert rows[0]["pIC50_predicted"] == 11.0  # the proxy's
    assert [r["pIC50_in_domain"] for r in rows] == [True, "", False, True]  # its similarity
    tie = compound_rows(_policy(surrogate, _Regressor(["pIC50"], {"pIC50": 0.5}, 10.0)),
                        _results(2), training=None)
    assert tie[0]["pIC50_predicted"] == 1.0  # the surrogate on a tie
    no_r2 = compound_rows(_policy(_Regressor(["pIC50", "qed"], {}),
                                  _Regressor(["pIC50"], {"pIC50": float("nan")}, 10.0)),
                          _results(2), training=None)
    assert no_r2[0]["pIC50_predicted"] == 1.0  # neither recorded one: the surrogate


def test_the_screen_s_prediction_is_used_and_a_computed_objective_gets_surrogate_columns():
    policy = _policy(surrogate=_Regressor(["pIC50", "qed"], {"pIC50": 0.5}))
    rows = compound_rows(policy, _results(2, predicted=True), training=None)
    assert rows[0]["pIC50_predicted"] == 0.4 and rows[0]["pIC50_predicted_sd"] == 0.05
    assert rows[0]["surrogate_qed"] == 0.4 and rows[0]["surrogate_qed_sd"] == 0.05
    assert "surrogate_pIC50" not in rows[0]  # its one prediction is pIC50_predicted


def test_a_table_without_measured_objectives_keeps_its_columns():
    rows = compound_rows(_policy(measured=False), _results(1), training=None)
    assert "unmeasured" not in rows[0] and not any("_predicted" in c for c in rows[0])
    assert rows[0]["qed"] == 0.0 and rows[3]["qed"] == 0.3


def test_write_csv_is_complete_and_atomic(tmp_path):
    rows = compound_rows(_policy(measured=False), _results(1), training=None)
    path = tmp_path / "sub" / "hits.csv"
    write_csv(str(path), rows)
    back = list(csv.DictReader(path.open()))
    assert len(back) == len(rows) and list(back[0]) == list(rows[0])
    assert [r["smiles"] for r in back] == MADE
    write_csv(str(tmp_path / "empty.csv"), [], ["smiles", "qed"])
    assert (tmp_path / "empty.csv").read_text().strip() == "smiles,qed"
    write_csv(str(tmp_path / "none.csv"), [])
    assert not (tmp_path / "none.csv").exists()
    before = path.read_bytes()
    with pytest.raises(ValueError):  # a row with a column the header lacks: nothing replaced
        write_csv(str(path), rows + [{"smiles": "C", "unknown": 1}], list(rows[0]))
    assert path.read_bytes() == before
    assert sorted(p.name for p in path.parent.iterdir()) == ["hits.csv"]  # no temporary left


def test_write_sdf_holds_every_parseable_compound_with_its_columns(tmp_path):
    rows = compound_rows(_policy(measured=False), _results(1), training=None)
    rows.append({**rows[0], "smiles": "not a smiles"})
    path = tmp_path / "hits.sdf"
    write_sdf(str(path), rows)
    mols = [m for m in Chem.SDMolSupplier(str(path)) if m is not None]
    assert [Chem.MolToSmiles(m) for m in mols] == [Chem.CanonSmiles(s) for s in MADE if s]
    assert mols[0].GetProp("qed") == str(rows[0]["qed"])
    assert mols[1].GetProp("steps") == str(rows[2]["steps"])
    assert path.read_text().count("$$$$") == 3


def _table(n: int) -> list[dict]:
    smis = [f"C{'C' * i}O" for i in range(n)]
    qed = np.random.default_rng(0).permutation(np.linspace(0.1, 0.9, n))
    rows = [{"smiles": s, "target_qed": 0.5, "qed": round(float(q), 4), "mw": 50.0,
             "logp": 0.1, "sa": 2.0} for s, q in zip(smis, qed)]
    return rows + [dict(rows[0], qed=0.95), {"smiles": "", "target_qed": 0.5, "qed": ""}]


def test_grid_compounds_span_the_achieved_range_lowest_first_each_molecule_once():
    rows = _table(30)
    picked, key = grid_compounds(rows, ["qed"], n=6)
    assert key == "qed" and len(picked) == 6
    values = [r["qed"] for _, r in picked]
    assert values == sorted(values)
    distinct = [r["qed"] for r in rows[:30]]
    assert values[0] == min(distinct) and values[-1] == max(distinct)  # the whole range
    assert len({r["smiles"] for _, r in picked}) == 6
    assert all(rows[i] is r for i, r in picked)  # table indices
    assert 0.95 not in values  # a repeated SMILES counts at its first row only
    few, _ = grid_compounds(rows[:3], ["qed"], n=6)
    assert len(few) == 3
    assert grid_compounds(rows, [], n=4)[1] == "qed"  # a prior's table: by qed
    unscored = [{"smiles": s} for s in ("CC", "CO", "CC")]
    assert grid_compounds(unscored, ["pIC50"], n=4) == ([(0, unscored[0]), (1, unscored[1])], None)


def test_grid_compounds_span_a_measured_objective_by_its_prediction():
    rows = [{"smiles": f"C{'C' * i}O", "pIC50": "", "pIC50_predicted": 9 - i} for i in range(8)]
    picked, key = grid_compounds(rows, ["pIC50"], n=3)
    assert key == "pIC50_predicted"
    assert [r["pIC50_predicted"] for _, r in picked] == [2, 6, 9]  # quantiles 0, 0.5, 1


@pytest.mark.parametrize("n, cells", [(6, 6), (12, 12), (2, 2)])
def test_write_grid_draws_one_cell_a_compound_labelled_with_its_spreadsheet_row(
        tmp_path, monkeypatch, n, cells):
    drawn = []
    text = ImageDraw.ImageDraw.text
    monkeypatch.setattr(ImageDraw.ImageDraw, "text",
                        lambda self, xy, t, *a, **k: (drawn.append((xy, t)), text(self, xy, t, *a, **k))[1])
    pasted = []
    paste = Image.Image.paste
    monkeypatch.setattr(Image.Image, "paste",
                        lambda self, im, box=None, *a, **k: (pasted.append(box), paste(self, im, box, *a, **k))[1])
    rows = _table(30)
    path = tmp_path / "grid.png"
    write_grid(str(path), rows, ["qed"], n=n)
    img = Image.open(path)
    assert img.format == "PNG"
    assert len(pasted) == cells  # one drawing a compound
    per_row = 4
    assert img.width == GRID_CELL[0] * max(2, min(per_row, cells))
    assert img.height > 60 + -(-cells // per_row) * GRID_CELL[1]
    texts = [t for _, t in drawn]
    picked, _ = grid_compounds(rows, ["qed"], n)
    for i, r in picked:  # "row N": the CSV's line N, the header being line 1
        assert any(t.startswith(f"row {i + 2}") for t in texts), (i, texts)
    write_csv(str(tmp_path / "t.csv"), rows)
    lines = (tmp_path / "t.csv").read_text().splitlines()
    for i, r in picked:
        assert lines[i + 2 - 1].startswith(r["smiles"] + ",")
    title = texts[0]
    assert f"{cells} of {len(rows)} compounds spanning the achieved qed" in title
    if cells >= 6:  # a narrower grid cuts its title
        assert "(target 0.5)" in title
