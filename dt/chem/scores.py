"""Named RDKit scores of a molecule (QED, logP, SA, penalised logP, TPSA, ...), each NaN
(never 0) when it cannot be computed, and the standard descriptors of a compound."""

from __future__ import annotations

import functools
import math
import os
import sys
from collections.abc import Callable
from typing import Any

from rdkit import Chem, DataStructs
from rdkit.Chem import QED, Crippen, Descriptors, rdFingerprintGenerator, rdMolDescriptors

from dt.chem.molecules import to_mol


class ObjectiveError(ValueError):
    """A user-facing, one-line error about an objective name or spec."""


SCORE_NAMES: tuple[str, ...] = (
    "qed",
    "logp",
    "sa",
    "plogp",
    "tpsa",
    "mw",
    "hbd",
    "hba",
    "rotb",
    "rings",
    "similarity",
)
# Scores that already lie in [0, 1] and may enter a geometric mean without a transform.
UNIT_SCORES = frozenset({"qed", "similarity"})
DESCRIBE_NAMES: tuple[str, ...] = ("qed", "logp", "sa", "mw", "tpsa", "hbd", "hba")
# Scores for which a lower value is the better molecule (SA: 1 easy .. 10 hard to make). Every
# other score, and every composite, counts higher as better when "the best" is asked for.
LOWER_IS_BETTER = frozenset({"sa"})

# Penalised logP standardisation (ZINC250k statistics used by JT-VAE and GCPN).
_PLOGP_LOGP_MEAN, _PLOGP_LOGP_STD = 2.4570953396190123, 1.434324401111988
_PLOGP_SA_MEAN, _PLOGP_SA_STD = -3.0525811293166134, 0.8335207024513095  # of -SA
_PLOGP_CYCLE_MEAN, _PLOGP_CYCLE_STD = -0.0485696876403053, 0.2860212110245455  # of -cycle


# ----------------------------------------------------------------------------- raw scores


@functools.lru_cache(maxsize=1)
def _sascorer() -> Any:
    """The Ertl-Schuffenhauer SA scorer shipped in RDKit's Contrib folder, imported once."""
    try:
        from rdkit.Contrib.SA_Score import sascorer  # newer RDKit installs Contrib as a package

        return sascorer
    except ImportError:
        pass
    from rdkit.Chem import RDConfig

    folder = os.path.join(RDConfig.RDContribDir, "SA_Score")
    if not os.path.isfile(os.path.join(folder, "sascorer.py")):
        raise ObjectiveError(
            f"'sa'/'plogp' need RDKit's Contrib SA_Score, not found at {folder}; "
            "install an RDKit build that ships Contrib (e.g. the rdkit wheel from PyPI)"
        )
    if folder not in sys.path:
        sys.path.append(folder)
    import sascorer  # type: ignore[import-not-found]

    return sascorer


@functools.lru_cache(maxsize=1)
def _morgan() -> Any:
    return rdFingerprintGenerator.GetMorganGenerator(radius=2, fpSize=2048)


def _fingerprint(mol: Chem.Mol) -> Any:
    return _morgan().GetFingerprint(mol)


@functools.lru_cache(maxsize=64)
def reference_fingerprint(smiles: str) -> Any:
    """Fingerprint of a reference SMILES, computed once per process."""
    mol = to_mol(smiles)
    if mol is None:
        raise ObjectiveError(f"similarity reference {smiles!r} is not a valid SMILES")
    return _fingerprint(mol)


def _sa(mol: Chem.Mol) -> float:
    return float(_sascorer().calculateScore(mol))


def _plogp(mol: Chem.Mol) -> float:
    logp = Crippen.MolLogP(mol)
    sa = _sa(mol)
    largest_ring = max((len(r) for r in mol.GetRingInfo().AtomRings()), default=0)
    cycle = max(0, largest_ring - 6)
    return (
        (logp - _PLOGP_LOGP_MEAN) / _PLOGP_LOGP_STD
        + (-sa - _PLOGP_SA_MEAN) / _PLOGP_SA_STD
        + (-cycle - _PLOGP_CYCLE_MEAN) / _PLOGP_CYCLE_STD
    )


_SCORERS: dict[str, Callable[[Chem.Mol], float]] = {
    "qed": QED.qed,
    "logp": Crippen.MolLogP,
    "sa": _sa,
    "plogp": _plogp,
    "tpsa": rdMolDescriptors.CalcTPSA,
    "mw": Descriptors.MolWt,
    "hbd": rdMolDescriptors.CalcNumHBD,
    "hba": rdMolDescriptors.CalcNumHBA,
    "rotb": rdMolDescriptors.CalcNumRotatableBonds,
    "rings": rdMolDescriptors.CalcNumRings,
}


def check_name(name: Any) -> None:
    if name not in SCORE_NAMES:
        raise ObjectiveError(f"unknown score {name!r}; known scores: {', '.join(SCORE_NAMES)}"
                             " (or column=NAME for a value measured in the input)")
    if name in ("sa", "plogp"):
        _sascorer()  # fail now, loudly, rather than as a column of NaN


def raw_score(name: str, mol: Chem.Mol | None, ref_fp: Any = None) -> float:
    """Score ``mol``; NaN when it is None or RDKit raises (a failed score is never 0)."""
    if mol is None:
        return math.nan
    try:
        if name == "similarity":
            return float(DataStructs.TanimotoSimilarity(_fingerprint(mol), ref_fp))
        return float(_SCORERS[name](mol))
    except Exception:  # noqa: BLE001 -- any RDKit failure is a missing score, by design
        return math.nan


def score_mol(name: str, mol: Chem.Mol, reference: Chem.Mol | None = None) -> float:
    """One named score of ``mol``; NaN (never 0) when it cannot be computed.

    - qed: ``rdkit.Chem.QED.qed`` (default weights), in [0, 1].
    - logp: Wildman-Crippen logP, ``Crippen.MolLogP``.
    - sa: Ertl-Schuffenhauer synthetic accessibility, RDKit Contrib ``sascorer``; 1 (easy)
      to 10 (hard).
    - plogp: penalised logP (JT-VAE; You et al. GCPN): standardised logP minus SA minus
      cycle penalty, cycle = max(0, largest ring size - 6), each term standardised with the
      ZINC250k statistics used there: (logP - 2.4570953396190123) / 1.434324401111988
      + (-SA - -3.0525811293166134) / 0.8335207024513095
      + (-cycle - -0.0485696876403053) / 0.2860212110245455.
      Ring sizes come from RDKit's SSSR (``GetRingInfo().AtomRings()``); the original code's
      networkx cycle basis agrees with it except on some fused macrocycles.
    - tpsa: topological polar surface area, ``rdMolDescriptors.CalcTPSA``.
    - mw: average molecular weight, ``Descriptors.MolWt``.
    - hbd / hba: Lipinski H-bond donors / acceptors, ``rdMolDescriptors.CalcNumHBD/HBA``
      (what ``Lipinski.NumHDonors/NumHAcceptors`` call).
    - rotb: ``rdMolDescriptors.CalcNumRotatableBonds``.
    - rings: SSSR ring count, ``rdMolDescriptors.CalcNumRings``.
    - similarity: Tanimoto on Morgan fingerprints (radius 2, 2048 bits,
      ``rdFingerprintGenerator.GetMorganGenerator``) to ``reference``, in [0, 1].

    Raises ObjectiveError for an unknown name, for 'similarity' without a reference, and
    for 'sa'/'plogp' when RDKit's Contrib SA_Score is missing.
    """
    check_name(name)
    ref_fp = None
    if name == "similarity":
        if reference is None:
            raise ObjectiveError("score 'similarity' needs a reference molecule")
        ref_fp = _fingerprint(reference)
    return raw_score(name, mol, ref_fp)


def describe(smiles_or_mol: str | Chem.Mol | None) -> dict[str, float]:
    """The standard descriptors reported with every generated compound.

    Returns {"qed", "logp", "sa", "mw", "tpsa", "hbd", "hba"} as floats; NaN where a score
    fails, and all NaN when a SMILES does not parse.
    """
    mol = to_mol(smiles_or_mol) if isinstance(smiles_or_mol, str) else smiles_or_mol
    return {name: score_mol(name, mol) for name in DESCRIBE_NAMES}
