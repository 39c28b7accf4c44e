"""dt.chem.scores: every named score computes on a drug, a failure is NaN (never a silent 0),
reference fingerprints, name checks and the missing-SA_Score error.

The per-score known answers (QED of aspirin 0.550, logP, TPSA, MW, HBD/HBA, penalised logP by
hand, similarity) are in tests/mdp/test_objectives.py; this file tests what they leave out.
"""

from __future__ import annotations

import math
import sys

import pytest
from rdkit import Chem, DataStructs
from rdkit.Chem import QED, RDConfig

from dt.chem import scores
from dt.chem.molecules import to_mol
from dt.chem.scores import (
    DESCRIBE_NAMES,
    LOWER_IS_BETTER,
    SCORE_NAMES,
    UNIT_SCORES,
    ObjectiveError,
    check_name,
    describe,
    raw_score,
    reference_fingerprint,
    score_mol,
)

ASPIRIN = "CC(=O)Oc1ccccc1C(=O)O"
# Known answers for aspirin (RDKit's own values): the ones test_objectives.py does not pin.
ASPIRIN_MW = 180.159
ASPIRIN_RINGS = 1.0


def test_every_named_score_is_a_finite_number_for_aspirin():
    m = to_mol(ASPIRIN)
    values = {n: score_mol(n, m, reference=m) for n in SCORE_NAMES}
    assert list(values) == list(SCORE_NAMES)
    assert all(isinstance(v, float) and math.isfinite(v) for v in values.values()), values
    assert values["qed"] == QED.qed(m)  # the named score is RDKit's, exactly
    assert values["mw"] == pytest.approx(ASPIRIN_MW, abs=1e-3)
    assert values["rings"] == ASPIRIN_RINGS
    assert 1.0 <= values["sa"] <= 10.0  # Ertl-Schuffenhauer's scale
    for name in UNIT_SCORES:
        assert 0.0 <= values[name] <= 1.0, name


def test_score_groups_name_known_scores():
    assert UNIT_SCORES <= set(SCORE_NAMES) and LOWER_IS_BETTER <= set(SCORE_NAMES)
    assert set(DESCRIBE_NAMES) <= set(SCORE_NAMES)
    assert LOWER_IS_BETTER == {"sa"}  # every other score counts higher as better
    # every score but similarity (which needs a reference) has its RDKit function
    assert set(scores._SCORERS) == set(SCORE_NAMES) - {"similarity"}


@pytest.mark.parametrize("name", SCORE_NAMES)
def test_no_molecule_is_nan_for_every_score(name):
    assert math.isnan(raw_score(name, None))
    ref = to_mol("CCO") if name == "similarity" else None
    assert math.isnan(score_mol(name, None, reference=ref))


def test_an_rdkit_failure_is_nan_not_zero():
    # pentavalent carbon, never sanitised: RDKit raises inside QED, logP, MW and SA
    broken = Chem.MolFromSmiles("C(C)(C)(C)(C)C", sanitize=False)
    assert broken is not None
    for name in ("qed", "logp", "mw", "sa", "plogp", "rings"):
        assert math.isnan(raw_score(name, broken)), name
    # similarity against no fingerprint: Tanimoto raises, the score is missing
    assert math.isnan(raw_score("similarity", to_mol("CCO"), None))


def test_describe_of_nothing_is_all_nan_with_every_key():
    for nothing in (None, "", "C1CC("):
        d = describe(nothing)
        assert list(d) == list(DESCRIBE_NAMES)
        assert all(math.isnan(v) for v in d.values()), (nothing, d)


def test_reference_fingerprint_is_the_one_similarity_uses_and_is_cached():
    fp = reference_fingerprint(ASPIRIN)
    assert reference_fingerprint(ASPIRIN) is fp  # computed once per process
    m = to_mol("OC(=O)c1ccccc1OC(C)=O")  # aspirin written another way
    assert raw_score("similarity", m, fp) == 1.0
    ethanol = to_mol("CCO")
    assert raw_score("similarity", ethanol, fp) == pytest.approx(
        score_mol("similarity", ethanol, reference=to_mol(ASPIRIN)), abs=0)
    assert fp.GetNumBits() == 2048
    assert DataStructs.TanimotoSimilarity(fp, reference_fingerprint("CCO")) < 0.2


def test_an_invalid_reference_is_one_line():
    with pytest.raises(ObjectiveError) as err:
        reference_fingerprint("C1CC(")
    assert str(err.value) == "similarity reference 'C1CC(' is not a valid SMILES"


@pytest.mark.parametrize("name", ["potency", "QED", None, 3])
def test_check_name_refuses_anything_but_a_known_name(name):
    with pytest.raises(ObjectiveError) as err:
        check_name(name)
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"unknown score {name!r}")
    assert "column=NAME" in message  # the way to a measured value


def test_check_name_accepts_every_known_name():
    for name in SCORE_NAMES:
        check_name(name)


def test_a_missing_sa_scorer_is_one_line_naming_where_it_looked(monkeypatch, tmp_path):
    # neither the packaged Contrib nor a Contrib folder: the uncached lookup must say so
    monkeypatch.setitem(sys.modules, "rdkit.Contrib.SA_Score", None)  # import -> ImportError
    monkeypatch.setattr(RDConfig, "RDContribDir", str(tmp_path))
    with pytest.raises(ObjectiveError) as err:
        scores._sascorer.__wrapped__()
    message = str(err.value)
    assert "\n" not in message and message.startswith("'sa'/'plogp' need RDKit's Contrib SA_Score")
    assert str(tmp_path / "SA_Score") in message
