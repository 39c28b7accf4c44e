"""dt.data.limits: the corpus's alert record by known answers, which compounds stay within
a corpus, the screen's preference tiers and their parsing."""

from __future__ import annotations

import numpy as np
import pytest

from dt.chem.molecules import canonical_smiles, molecule_hashes
from dt.data.limits import (CorpusLimits, LimitsError, corpus_alerts, parse_preferences,
                              screen_tier)

# 1,000 molecules: 10 anilines (1%), one thiol (0.1%), the rest ethanol and benzene
CORPUS = ["Nc1ccccc1"] * 10 + ["CCS"] + ["CCO", "c1ccccc1"] * 494 + ["CCN"]


def test_corpus_alerts_counts_each_alert_by_its_share():
    record = corpus_alerts(CORPUS)
    assert record["catalogs"] == ["PAINS", "BRENK"] and record["molecules"] == 1000
    assert record["shares"] == {"aniline": 0.01, "thiol_2": 0.001}
    # a seeded sample of at most max_molecules, the same for one seed
    small = corpus_alerts(CORPUS, seed=3, max_molecules=200)
    assert small["molecules"] == 200 and small == corpus_alerts(CORPUS, seed=3, max_molecules=200)


def test_within_rejects_alerts_the_corpus_lacks_and_its_missing_ring_sizes():
    limits = CorpusLimits(corpus_alerts(CORPUS), ring_sizes=[6])
    assert limits.within("Nc1cccc(C)c1")  # an aniline: the corpus has them (1%)
    assert limits.within("CCCS")  # a thiol: 1 in 1,000, at the threshold, seen
    assert not limits.within("CC=NC")  # an imine: foreign
    assert limits.foreign_alerts("CC=NC") == ["imine_1"]
    assert not limits.within("C=CC(=O)C")  # a Michael acceptor: foreign
    assert not limits.within("C1CCCCCCC1")  # an 8-ring: a ring size the corpus lacks
    assert not limits.within("not a molecule")
    # a stricter threshold makes the rare thiol foreign too
    assert not CorpusLimits(corpus_alerts(CORPUS), [6], min_share=0.002).within("CCCS")
    # no record: no limit of that kind
    assert CorpusLimits(None, None).within("CC=NC") and not CorpusLimits(None, None).known
    assert CorpusLimits(None, [6]).within("CC=NC") and not CorpusLimits(None, [6]).within(
        "C1CCCCCCC1")
    assert CorpusLimits.of({"corpus_alerts": corpus_alerts(CORPUS)}, None).foreign_alerts(
        "CCON") == ["Oxygen-nitrogen_single_bond"]


def test_parse_preferences():
    assert parse_preferences("limits,novel") == ("limits", "novel")
    assert parse_preferences("novel, LIMITS") == ("limits", "novel")  # priority order
    assert parse_preferences("novel") == ("novel",)
    assert parse_preferences("none") == () and parse_preferences("") == ()
    with pytest.raises(LimitsError, match="unknown alerts; use none or a comma-separated "
                       "subset of limits, novel"):
        parse_preferences("limits,alerts")


def test_screen_tier_ranks_limits_before_novelty():
    limits = CorpusLimits(corpus_alerts(CORPUS), ring_sizes=[6])
    training = np.unique(molecule_hashes([canonical_smiles(s) for s in ["CCO", "CC=NC"]]))
    tier = screen_tier(("limits", "novel"), limits, training)
    assert [tier(s) for s in ["CCCO", "CCO", "CC=NCC", "CC=NC"]] == [0, 1, 2, 3]
    assert [screen_tier(("novel",), limits, training)(s) for s in ["CCO", "CC=NCC"]] == [1, 0]
    assert [screen_tier(("limits",), limits, None)(s) for s in ["CCO", "CC=NCC"]] == [0, 2]
    # nothing to prefer by: no tier at all
    assert screen_tier((), limits, training) is None
    assert screen_tier(("limits", "novel"), CorpusLimits(None, None), None) is None
