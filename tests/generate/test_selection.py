"""dt.generate.selection: which compounds --tolerance and --filters keep, on hand-made rollouts, and
draw's rounds of resampling."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from dt.chem.molecules import canonical_smiles, molecule_hashes
from dt.data.limits import CorpusLimits, corpus_alerts
from dt.generate.policy import SamplingError
from dt.generate.config import GenerationConfig
from dt.generate.rollout import Rollout
from dt.generate.selection import Acceptance, draw

# all that Acceptance reads of a policy: a corpus of 6-rings, of
# 5-rings and a few anilines
ALERTS = corpus_alerts(["c1ccccc1", "C1CCCC1", "CCO"] * 33 + ["Nc1ccccc1"])
POLICY = SimpleNamespace(path=Path("m"), grammar=SimpleNamespace(ring_sizes=[5, 6]),
                         limits=CorpusLimits(ALERTS, [5, 6]))


def _r(smiles: str, achieved: float = 0.5) -> Rollout:
    return Rollout(smiles, np.array([0.5]), np.array([achieved]), steps=3, stopped=True)


def test_novel_and_unique_keep_new_distinct_compounds_and_count_the_rest():
    training = np.unique(molecule_hashes([canonical_smiles("CCO")]))  # the saved record's form
    accept = Acceptance(POLICY, filters="novel,unique", training=training)
    kept = [r.smiles for r in map(_r, ["OCC", "c1ccccc1", "C1=CC=CC=C1", "CCN", ""]) if accept(r)]
    # OCC is ethanol (a training molecule); the Kekulé benzene repeats the aromatic one
    assert kept == ["c1ccccc1", "CCN"]
    assert accept.rejected == {"a training molecule": 1, "a duplicate": 1, "empty": 1}
    assert Acceptance(POLICY, filters="unique").active  # no record needed without novel


def test_unique_counts_only_compounds_that_passed_everything_else():
    accept = Acceptance(POLICY, tolerance=0.1, filters="unique")
    assert not accept(_r("CCN", achieved=0.9))  # outside the tolerance: not kept ...
    assert accept(_r("CCN"))  # ... so the same molecule within it is not a duplicate
    assert not accept(_r("NCC")) and accept.rejected["a duplicate"] == 1


def test_rings_and_catalogs_and_their_errors():
    accept = Acceptance(POLICY, filters="rings,pains")
    assert accept(_r("c1ccccc1")) and not accept(_r("C1CCCCCCC1"))  # an 8-ring
    assert accept.rejected == {"a ring size the corpus lacks": 1}
    with pytest.raises(SamplingError, match="no record of its training molecules"):
        Acceptance(POLICY, filters="novel")
    with pytest.raises(ValueError, match="unknown filter.s. nosuch; known: pains, brenk, nih, "
                       "zinc, rings, alerts, novel, unique"):
        Acceptance(POLICY, filters="novel,nosuch", training=np.zeros(0, np.int64))
    assert not Acceptance(POLICY).active


def test_alerts_rejects_only_alerts_the_corpus_lacks():
    accept = Acceptance(POLICY, filters="alerts")
    # an aniline is a Brenk alert the corpus carries; an imine and a thiol it never does
    kept = [s for s in ["Nc1cccc(C)c1", "CC=NC", "CCS", "CCCO"] if accept(_r(s))]
    assert kept == ["Nc1cccc(C)c1", "CCCO"]
    assert accept.rejected == {"an alert the corpus lacks": 2}
    # brenk itself rejects the aniline too
    assert not Acceptance(POLICY, filters="brenk")(_r("Nc1cccc(C)c1"))
    bare = SimpleNamespace(path=Path("m"), grammar=POLICY.grammar, limits=CorpusLimits(None, None))
    with pytest.raises(SamplingError, match="no record of its corpus's alerts"):
        Acceptance(bare, filters="alerts")


def test_draw_tells_each_round_what_earlier_rounds_kept(monkeypatch):
    # a stand-in for rollout: two compounds a round, the second outside the tolerance
    rounds = iter([["CCN", "CCO"], ["CCC", "CCS"], ["CCF", "CCl"]])
    seen = []

    def fake_rollout(policy, targets, cfg, scorer, progress=False, exclude=()):
        seen.append((cfg.seed, set(exclude)))
        a, b = next(rounds)
        return [_r(a), _r(b, achieved=0.9)]
    monkeypatch.setattr("dt.generate.selection.rollout", fake_rollout)
    kept, drawn, _ = draw(POLICY, np.array([0.5]), 2, GenerationConfig(batch_size=2, seed=4),
                          None, Acceptance(POLICY, tolerance=0.1), progress=False)
    assert [r.smiles for r in kept] == ["CCN", "CCC"] and drawn == 4
    # the screen of round 2 avoids round 1's kept compound, not its rejected one
    assert seen == [(4, set()), (4 + 1_000_003, {"CCN"})]
