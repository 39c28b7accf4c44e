"""Which generated compounds to keep: a tolerance around the target and structural filters,
with resampling until enough compounds pass (``generate.py --tolerance``, ``--filters``)."""

from __future__ import annotations

import sys
from collections import Counter
from dataclasses import replace

import numpy as np

from dt.chem.molecules import canonical_smiles, to_mol
from dt.chem.metrics import FILTER_CATALOGS, Training, is_novel, passes_filters
from dt.generate.policy import Policy, SamplingError
from dt.generate.config import GenerationConfig
from dt.generate.rollout import Rollout, rollout
from dt.mdp.scorer import Scorer


OWN_FILTERS = ("RINGS", "ALERTS", "NOVEL", "UNIQUE")  # --filters names that are not RDKit catalogs


class Acceptance:
    """Which compounds a tolerance and structural filters keep, and why the others were
    rejected (``rejected``, counted by reason). Called on a Rollout.

    ``filters``: comma-separated RDKit FilterCatalog names (pains, brenk, nih, zinc),
    ``rings`` (every ring of a size the training corpus has), ``alerts`` (no PAINS/Brenk
    alert foreign to the training corpus, :mod:`dt.data.limits`), ``novel`` (not one of the
    ``training`` molecules: the model's novelty record, sorted hashes or canonical SMILES)
    and ``unique`` (not a compound this object has already kept, by canonical SMILES). Raises
    SamplingError, or ValueError for an unknown filter name, when a setting cannot be applied
    to ``policy``.
    """

    def __init__(self, policy: Policy, tolerance: float | None = None,
                 filters: str | None = None, training: Training | None = None):
        self.tolerance = tolerance
        names = [f.strip().upper() for f in filters.split(",")] if filters else []
        # not catalogs: the corpus's ring sizes, the training record, the kept compounds
        self.rings, self.alerts, self.novel, self.unique = (f in names for f in OWN_FILTERS)
        self.filters = [f for f in names if f not in OWN_FILTERS]
        if self.filters:
            unknown = [f for f in self.filters if f not in FILTER_CATALOGS]
            if unknown:
                known = [c.lower() for c in (*FILTER_CATALOGS, *OWN_FILTERS)]
                raise ValueError(f"unknown filter(s) {', '.join(f.lower() for f in unknown)}; "
                                 f"known: {', '.join(known)}")
        self.limits = policy.limits  # the corpus's ring sizes and alerts
        if self.rings and not self.limits.ring_sizes:
            raise SamplingError(f"--filters rings: model {policy.path} does not know its "
                                "corpus's ring sizes (its dataset predates them)")
        if self.alerts and self.limits.seen is None:
            raise SamplingError(f"--filters alerts: model {policy.path} has no record of its "
                                "corpus's alerts (trained before train.py kept one; retrain)")
        if self.novel and training is None:
            raise SamplingError(f"--filters novel: model {policy.path} has no record of its "
                                "training molecules (training_molecules.safetensors)")
        self.training = training
        self.kept: set[str] = set()  # canonical SMILES of the compounds accepted so far
        self.rejected = Counter()

    @property
    def active(self) -> bool:
        return (self.tolerance is not None or bool(self.filters) or self.rings or self.alerts
                or self.novel or self.unique)

    def __call__(self, r: Rollout) -> bool:
        if not r.smiles:
            self.rejected["empty"] += 1
        elif self.tolerance is not None and not np.all(np.abs(r.achieved - r.target)
                                                       <= self.tolerance):
            self.rejected[f"outside --tolerance {self.tolerance}"] += 1
        elif self.filters and not passes_filters(to_mol(r.smiles), self.filters):
            self.rejected[f"fails {'+'.join(self.filters)}"] += 1
        elif self.rings and self.limits.foreign_rings(r.smiles):
            self.rejected["a ring size the corpus lacks"] += 1
        elif self.alerts and self.limits.foreign_alerts(r.smiles):
            self.rejected["an alert the corpus lacks"] += 1
        elif self.novel and not is_novel([r.smiles], self.training)[0]:
            self.rejected["a training molecule"] += 1
        elif not self.unique:
            return True
        elif (key := canonical_smiles(r.smiles)) in self.kept:  # last: only a compound
            self.rejected["a duplicate"] += 1  # that passed everything else counts as kept
        else:
            self.kept.add(key)
            return True
        return False


def draw(policy: Policy, target: np.ndarray, num: int, cfg: GenerationConfig, scorer: Scorer,
         accept: Acceptance, max_draws: int | None = None, progress: bool = True
         ) -> tuple[list[Rollout], int, Counter]:
    """``num`` rollouts for one target vector [K]; when ``accept`` is active, sample more
    (new seeds each round) until ``num`` are kept or ``max_draws`` (default 20 x num) are
    drawn, with a warning on stderr if fewer were kept. Returns (kept, rollouts, rejections):
    ``rollouts`` counts every rollout, a screen's candidates included."""
    if not accept.active:
        results = rollout(policy, np.tile(target, (num, 1)), cfg, scorer, progress=progress)
        return results, sum(r.candidates for r in results), accept.rejected
    cap = max_draws or 20 * num
    kept, drawn, rollouts, rnd = [], 0, 0, 0
    while len(kept) < num and drawn < cap:
        n = min(max(cfg.batch_size, num), cap - drawn)
        cfg_r = replace(cfg, seed=cfg.seed + 1_000_003 * rnd)
        # the screen, if any, keeps this round's compounds apart from those kept before
        batch = rollout(policy, np.tile(target, (n, 1)), cfg_r, scorer, progress=progress,
                        exclude={r.smiles for r in kept})
        drawn += n
        rollouts += sum(r.candidates for r in batch)
        rnd += 1
        kept += [r for r in batch if accept(r)]
    if len(kept) < num:
        print(f"warning: only {len(kept)} of {drawn} drawn compounds were kept "
              f"(cap --max_draws {cap})", file=sys.stderr)
    return kept[:num], rollouts, accept.rejected
