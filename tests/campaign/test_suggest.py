"""Suggestions (dt/campaign/suggest.py): new, diverse and reproducible batches, one round each."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.campaign.campaign_helpers import results, trained_workbench


@pytest.fixture
def wb_dir(tmp_path_factory, tmp_path) -> Path:
    shutil.copytree(trained_workbench(tmp_path_factory), tmp_path / "W")
    return tmp_path / "W"


def test_suggest_is_new_diverse_and_reproducible(wb_dir, tmp_path):
    from dt.campaign.workbench import Workbench

    other = tmp_path / "W2"
    shutil.copytree(wb_dir, other)
    a = Workbench(wb_dir).suggest(6, oversample=2, out=str(tmp_path / "a.csv"), progress=False)
    b = Workbench(other).suggest(6, oversample=2, progress=False)
    assert [r["smiles"] for r in a] == [r["smiles"] for r in b]  # same seed, same state
    seen = set(Workbench(wb_dir).observations()["canonical"])
    assert len({r["smiles"] for r in a}) == len(a) and not seen & {r["smiles"] for r in a}
    # the same request again before any observation: the same round, the same batch
    again = Workbench(wb_dir).suggest(6, oversample=2, progress=False)
    assert [r["smiles"] for r in again] == [r["smiles"] for r in a] and again[0]["round"] == 1
    # once the batch is observed, the same request is a new round, with new molecules
    Workbench(wb_dir).observe(results(tmp_path / "a.csv", tmp_path / "ra.csv"))
    c = Workbench(wb_dir).suggest(6, oversample=2, progress=False)
    assert c[0]["round"] == 2 and not {r["smiles"] for r in c} & {r["smiles"] for r in a}


def test_bad_requests_are_one_line_before_the_lock(wb_dir, tmp_path):
    from dt.campaign.workbench import Workbench, WorkbenchError

    with pytest.raises(WorkbenchError, match="--n and --oversample must be at least 1"):
        Workbench(wb_dir).suggest(0)
    (tmp_path / "a-file").write_text("")
    with pytest.raises(WorkbenchError, match="cannot write --out"):
        Workbench(wb_dir).suggest(2, out=str(tmp_path / "a-file" / "b.csv"))
    assert Workbench(wb_dir).last_round() == 0


def test_diverse_subset_picks_valid_molecules_reproducibly():
    from dt.campaign.suggest import diverse_subset

    smiles = ["CCO", "not a smiles", "c1ccccc1", "CCCCCCCC", "c1ccncc1", "CC(=O)O", "CCN"]
    assert diverse_subset(smiles, 10, seed=0) == [0, 2, 3, 4, 5, 6]  # all valid, in order
    picks = diverse_subset(smiles, 3, seed=0)
    assert len(set(picks)) == 3 and 1 not in picks
    assert diverse_subset(smiles, 3, seed=0) == picks


def test_each_round_has_its_own_seed():
    from dt.campaign.suggest import round_seed

    seeds = {round_seed(0, r) for r in range(50)} | {round_seed(1, r) for r in range(50)}
    assert len(seeds) == 100 and round_seed(3, 2) == round_seed(3, 2)
