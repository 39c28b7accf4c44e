"""What the training corpus allows a compound: its ring sizes and the structural alerts its
molecules carry, and the order in which the surrogate screen prefers candidates by them.

A model's output carries PAINS/Brenk alerts its training molecules never do (imines, Michael
acceptors, O-N single bonds, thiols, polyenes: MOSES was built by filtering such patterns out;
docs/screen.md, "The preferences"), and rings of sizes the corpus lacks.
Those are the compounds a chemist would discard first. ``train.py`` records which alerts the
training molecules carry and how often (:func:`corpus_alerts`, ``metadata["corpus_alerts"]``);
an alert carried by fewer than :data:`FOREIGN_SHARE` of them is *foreign* to the corpus.

:class:`CorpusLimits` answers, per compound, whether it stays within the corpus: no foreign
alert, no ring size outside the grammar's ``ring_sizes``. The screen (``generate.py --rerank``,
:func:`dt.surrogates.surrogate.choose`) uses :func:`screen_tier` to prefer, among a request's k
candidates, those within the limits, then novel ones (absent from the model's record of its
training and prior molecules), and only then the nearest prediction; ``--screen_prefers``
says which of the two preferences apply. ``generate.py --filters alerts`` rejects compounds
with a foreign alert outright (and resamples), as ``--filters rings`` does for ring sizes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from dt.chem.molecules import quiet_rdkit, to_mol
from dt.mdp.grammar import mol_ring_sizes
from dt.chem.metrics import DEFAULT_FILTERS, Training, alert_frequencies, alerts_of, is_novel

FOREIGN_SHARE = 0.001  # an alert fewer than 1 in 1,000 training molecules carry is foreign
# training molecules matched (a seeded sample), so that recording a large corpus's alerts
# costs train.py seconds rather than minutes
ALERT_SAMPLE = 3000
PREFERENCES = ("limits", "novel")  # --screen_prefers names, in order of priority
PREFERRED = {"limits": "compounds within the corpus's alerts and ring sizes",
             "novel": "new molecules"}  # what each preference keeps, for printed lines


class LimitsError(ValueError):
    """A one-line error: an unknown ``--screen_prefers`` name."""


def corpus_alerts(smiles: Sequence[str], seed: int = 0, max_molecules: int = ALERT_SAMPLE
                  ) -> dict:
    """The record ``train.py`` saves: {"catalogs": [...], "molecules": n matched, "shares":
    {alert: fraction of those molecules carrying it}} over a seeded sample of at most
    ``max_molecules`` of ``smiles`` (PAINS and Brenk, the benchmark's filters)."""
    if len(smiles) > max_molecules:
        rows = np.sort(np.random.default_rng(seed).choice(len(smiles), max_molecules,
                                                          replace=False))
        smiles = [smiles[i] for i in rows]
    with quiet_rdkit():
        n = sum(to_mol(s) is not None for s in smiles)
        shares = alert_frequencies(smiles, DEFAULT_FILTERS)
    return {"catalogs": list(DEFAULT_FILTERS), "molecules": n,
            "shares": {a: round(v, 6) for a, v in shares.items()}}


class CorpusLimits:
    """Whether a compound stays within its model's training corpus (module docstring).

    ``alerts``: a :func:`corpus_alerts` record, or None (no alert limit); ``ring_sizes``: the
    corpus's ring sizes, or None (no ring limit). Answers are cached per SMILES.
    """

    def __init__(self, alerts: dict | None, ring_sizes: Sequence[int] | None,
                 min_share: float = FOREIGN_SHARE):
        self.catalogs = tuple(alerts["catalogs"]) if alerts else ()
        self.seen = ({a for a, s in alerts["shares"].items() if s >= min_share}
                     if alerts else None)
        self.ring_sizes = None if ring_sizes is None else set(ring_sizes)
        self._cache: dict[str, bool] = {}

    @classmethod
    def of(cls, metadata: dict, ring_sizes: Sequence[int] | None) -> CorpusLimits:
        """The limits of a model from its metadata and its grammar's ring sizes."""
        return cls(metadata.get("corpus_alerts"), ring_sizes)

    @property
    def known(self) -> bool:
        """True when the model records at least one of the two limits."""
        return self.seen is not None or self.ring_sizes is not None

    def foreign_alerts(self, smiles: str) -> list[str]:
        """The alerts of ``smiles`` that the corpus does not carry ([] without a record)."""
        with quiet_rdkit():
            mol = to_mol(smiles)
        return [] if mol is None else self._foreign_alerts(mol)

    def foreign_rings(self, smiles: str) -> bool:
        """True when ``smiles`` has a ring of a size the corpus lacks (False without a
        record of the corpus's ring sizes, or for no molecule)."""
        with quiet_rdkit():
            mol = to_mol(smiles)
        return mol is not None and self._foreign_rings(mol)

    def within(self, smiles: str) -> bool:
        """No foreign alert and no ring size the corpus lacks (False for no molecule)."""
        if smiles not in self._cache:
            with quiet_rdkit():
                mol = to_mol(smiles)  # parsed once for both checks: the screen's hot path
            self._cache[smiles] = (mol is not None and not self._foreign_rings(mol)
                                   and not self._foreign_alerts(mol))
        return self._cache[smiles]

    def _foreign_rings(self, mol) -> bool:
        return self.ring_sizes is not None and not mol_ring_sizes(mol) <= self.ring_sizes

    def _foreign_alerts(self, mol) -> list[str]:
        return [] if self.seen is None else sorted(alerts_of(mol, self.catalogs) - self.seen)


def parse_preferences(text: str | None) -> tuple[str, ...]:
    """``"limits,novel"`` / ``"none"`` as a tuple of :data:`PREFERENCES`; LimitsError for an
    unknown name."""
    names = [] if text is None else [p.strip().lower() for p in text.split(",") if p.strip()]
    if names == ["none"]:
        return ()
    unknown = [n for n in names if n not in PREFERENCES]
    if unknown:
        raise LimitsError(f"--screen_prefers: unknown {', '.join(unknown)}; use none or a "
                          f"comma-separated subset of {', '.join(PREFERENCES)}")
    return tuple(p for p in PREFERENCES if p in names)


def screen_tier(preferences: Sequence[str], limits: CorpusLimits | None,
                training: Training | None) -> Callable[[str], int] | None:
    """The screen's ranking of a candidate before its predicted distance: 0 the best, a
    candidate outside the corpus limits 2 more, a known molecule 1 more ("limits" outranks
    "novel"). None when no preference applies: a preference this model has no record for
    (limits without ``limits.known``, novel without ``training``) is skipped."""
    use_limits = "limits" in preferences and limits is not None and limits.known
    use_novel = "novel" in preferences and training is not None
    if not (use_limits or use_novel):
        return None

    def tier(smiles: str) -> int:
        out = 0
        if use_limits and not limits.within(smiles):
            out += 2
        if use_novel and not is_novel([smiles], training)[0]:
            out += 1
        return out
    return tier
