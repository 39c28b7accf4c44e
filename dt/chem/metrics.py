"""Metrics for sets of generated molecules and for return calibration, under one name.

The metrics live by concern: ``dt.chem.sets`` (validity, uniqueness, novelty, internal
diversity, top-k), ``dt.chem.realism`` (structural alerts, large rings, drift, FCD,
``summarize``, ``drift_profile``) and ``dt.chem.return_calibration`` (calibration,
calibration_table, spearman). This module re-exports their public names, so
``from dt.chem.metrics import NAME`` and ``metrics.NAME`` work for all of them.
"""

from __future__ import annotations

from dt.chem.realism import (
    DEFAULT_FILTERS,
    FILTER_CATALOGS,
    LARGE_RING,
    MAX_DRIFT_MOLECULES,
    FCDReference,
    alert_frequencies,
    alerts_of,
    drift,
    drift_profile,
    fcd,
    fcd_reference,
    filter_pass_rate,
    large_ring_fraction,
    largest_ring,
    passes_filters,
    summarize,
)
from dt.chem.return_calibration import calibration, calibration_table, spearman
from dt.chem.sets import (
    MAX_DIVERSITY_MOLECULES,
    Training,
    internal_diversity,
    is_novel,
    novelty,
    top_k,
    unique_at,
    uniqueness,
    validity,
)

__all__ = [
    "DEFAULT_FILTERS",
    "FILTER_CATALOGS",
    "LARGE_RING",
    "MAX_DIVERSITY_MOLECULES",
    "MAX_DRIFT_MOLECULES",
    "FCDReference",
    "Training",
    "alert_frequencies",
    "alerts_of",
    "calibration",
    "calibration_table",
    "drift",
    "drift_profile",
    "fcd",
    "fcd_reference",
    "filter_pass_rate",
    "internal_diversity",
    "is_novel",
    "large_ring_fraction",
    "largest_ring",
    "novelty",
    "passes_filters",
    "spearman",
    "summarize",
    "top_k",
    "unique_at",
    "uniqueness",
    "validity",
]
