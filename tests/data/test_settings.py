"""dt.data.settings: BuildConfig, build_dataset.py's flags. Its defaults, the number checks
the build applies to it (dt.data.builder: BuildConfig itself checks nothing), and that it
loads without RDKit or torch (--help answers at once)."""

from __future__ import annotations

import dataclasses
import gzip
from pathlib import Path

import pytest

from tests.conftest import assert_loads_none_of
from dt.data.settings import DEFAULT_CORPUS, BuildConfig
from dt.utils.parser import Parser


def test_the_module_loads_no_rdkit_torch_or_numpy():
    assert_loads_none_of("import dt.data.settings",
                         ("rdkit", "torch", "numpy", "pyarrow", "datasets"))


def test_the_default_input_is_the_embedded_corpus_the_builder_reads():
    from dt.data import builder, corpus

    assert Path(BuildConfig().input) == DEFAULT_CORPUS == Path(corpus.DEFAULT_CORPUS)
    with gzip.open(DEFAULT_CORPUS, "rt") as f:
        assert f.readline().strip()  # a real, readable corpus
    assert builder.BuildConfig is BuildConfig  # the builder's is this one
    assert Path(BuildConfig().input).is_absolute()  # wherever the script is run from


def test_defaults_and_flags_through_the_scripts_parser():
    parser = Parser("data/build_dataset.py", [BuildConfig])
    (cfg,) = parser.parse([])
    assert cfg == BuildConfig()
    assert (cfg.objective, cfg.rewards, cfg.max_molecules, cfg.exclude) == ("qed", None, None, None)
    assert cfg.progress is True and cfg.overwrite is False and cfg.proxy is False
    assert 0 < cfg.val_fraction < 1 and cfg.workers >= 0
    (cfg,) = parser.parse(["--no_progress", "--max_molecules", "5", "--val_fraction", "0.25",
                           "--rewards", "terminal"])
    assert (cfg.progress, cfg.max_molecules, cfg.val_fraction, cfg.rewards) == (
        False, 5, 0.25, "terminal")
    assert all(f.metadata.get("help") for f in dataclasses.fields(BuildConfig))


def test_the_recorded_config_round_trips():
    """build.json records asdict(BuildConfig); a rebuild reads it back field by field."""
    cfg = BuildConfig(out="x", max_molecules=7, objective="logp,tpsa", seed=3)
    assert BuildConfig(**dataclasses.asdict(cfg)) == cfg


@pytest.mark.parametrize("change, flags", [
    (dict(val_fraction=1.0), "--val_fraction"), (dict(val_fraction=-0.1), "--val_fraction"),
    (dict(workers=-1), "--workers"), (dict(skip_molecules=-1), "--skip_molecules"),
    (dict(max_molecules=-2), "--max_molecules"), (dict(chunk_size=0), "--chunk_size"),
    (dict(engine="spark"), "--engine"), (dict(address="auto"), "--address needs --engine ray"),
])
def test_the_build_refuses_bad_numbers_in_one_line_before_any_work(tmp_path, change, flags):
    from dt.data.builder import BuildError, build_dataset

    cfg = BuildConfig(out=str(tmp_path / "o"), progress=False, **change)  # BuildConfig takes it
    with pytest.raises(BuildError) as err:
        build_dataset(cfg)
    assert flags in str(err.value) and "\n" not in str(err.value)
    assert not (tmp_path / "o").exists()
