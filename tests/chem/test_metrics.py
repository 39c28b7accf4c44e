"""dt/chem/metrics.py re-exports the public names of sets, realism and return_calibration."""

from __future__ import annotations

from dt.chem import metrics, realism, return_calibration, sets


def test_every_name_is_the_object_its_module_defines():
    for name in metrics.__all__:
        owners = [m for m in (sets, realism, return_calibration) if hasattr(m, name)]
        assert owners, name
        assert all(getattr(m, name) is getattr(metrics, name) for m in owners), name


def test_every_public_function_and_class_of_the_three_is_re_exported():
    for module in (sets, realism, return_calibration):
        defined = {n for n, v in vars(module).items()
                   if not n.startswith("_") and getattr(v, "__module__", None) == module.__name__}
        assert defined <= set(metrics.__all__), (module.__name__, defined - set(metrics.__all__))


def test_the_names_other_modules_import_are_there():
    # every name imported from dt.chem.metrics across dt/, bench/, priors/, tests/ and the scripts
    used = {"DEFAULT_FILTERS", "FILTER_CATALOGS", "FCDReference", "Training", "alert_frequencies",
            "alerts_of", "calibration", "calibration_table", "drift", "drift_profile", "fcd",
            "fcd_reference", "filter_pass_rate", "internal_diversity", "is_novel",
            "large_ring_fraction", "novelty", "passes_filters", "spearman", "summarize", "top_k",
            "uniqueness", "validity"}
    assert used <= set(metrics.__all__)
