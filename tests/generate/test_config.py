"""dt.generate.config: GenerationConfig's JSON form (the screen nested under "screen"), its
one-line errors, the three layers (checkpoint < --config file < flags) that resolved()
settles, the screen's own temperature and guidance, and a checkpoint's defaults with and
without generation_config.json."""

from __future__ import annotations

import dataclasses
import json

import pytest

from tests.conftest import assert_loads_none_of
from dt.generate.config import (CALIBRATED, DEFAULT_RERANK, DEFAULT_SCREEN_GUIDANCE,
                                DEFAULT_SCREEN_TEMPERATURE, GENERATION_CONFIG, RECORDED,
                                ConfigError, GenerationConfig, checkpoint_config, model_file,
                                read_model_file, recorded_defaults, save_model_file)
from dt.utils.parser import Parser, UsageError

# what a calibrated, guided checkpoint's config.json records (metadata.sampling)
METADATA = {"sampling": {"temperature": 0.6, "guidance": 1.5, "max_steps": 41,
                         "calibrated": True}}


def _one_line(err: pytest.ExceptionInfo) -> str:
    text = str(err.value)
    assert "\n" not in text, text
    return text


def test_from_dict_reads_the_nested_screen_and_flag_names():
    cfg = GenerationConfig.from_dict({"temperature": 0.8, "top_k": 5,
                                      "screen": {"rerank": 4, "draws": 2, "tolerance": 0.5,
                                                 "temperature": 0.9, "prefers": "none"},
                                      "screen_guidance": 0.5})
    assert (cfg.temperature, cfg.top_k, cfg.rerank, cfg.screen_draws) == (0.8, 5, 4, 2)
    assert (cfg.screen_tolerance, cfg.screen_temperature, cfg.screen_prefers) == (0.5, 0.9, "none")
    assert cfg.screen_guidance == 0.5
    assert cfg.guidance is None and cfg.top_p == 1.0  # the rest default
    assert GenerationConfig.from_dict({}) == GenerationConfig()


def test_to_dict_nests_the_screen_and_round_trips():
    cfg = GenerationConfig(temperature=0.7, rerank=3, screen_draws=2, screen_prefers="limits")
    data = cfg.to_dict()
    assert data["screen"]["rerank"] == 3 and data["screen"]["draws"] == 2
    assert "rerank" not in data and "screen_draws" not in data
    assert GenerationConfig.from_dict(json.loads(json.dumps(data))) == cfg


def test_an_int_is_taken_where_a_float_goes_and_null_where_none_is_allowed():
    cfg = GenerationConfig.from_dict({"temperature": 1, "guidance": None, "screen": {"tolerance": 2}})
    assert cfg.temperature == 1.0 and isinstance(cfg.temperature, float)
    assert cfg.screen_tolerance == 2.0 and cfg.guidance is None


@pytest.mark.parametrize("data, message", [
    ({"temprature": 0.5}, "no setting 'temprature' (did you mean temperature?)"),
    ({"screen": {"draw": 2}}, "no setting 'screen.draw' (did you mean screen.draws?)"),
    ({"screen": {"zzz": 2}}, "no setting 'screen.zzz'"),
    ({"screen": [1]}, '"screen" must be a JSON object'),
    ({"rerank": 2, "screen": {"rerank": 3}}, "rerank is given twice"),
    ({"top_k": 2.5}, "top_k must be int, got 2.5"),
    ({"top_k": True}, "top_k must be int, got true"),
    ({"greedy": 1}, "greedy must be bool, got 1"),
    ({"temperature": "hot"}, "temperature must be float or null, got \"hot\""),
    ({"seed": None}, "seed must be int, got null"),
    ([1, 2], "a generation config is a JSON object"),
])
def test_a_bad_config_is_one_line(data, message):
    with pytest.raises(ConfigError) as err:
        GenerationConfig.from_dict(data)
    assert message in _one_line(err)


def test_from_file_reports_an_unreadable_file_in_one_line(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        GenerationConfig.from_file(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{oops")
    with pytest.raises(ConfigError) as err:
        GenerationConfig.from_file(tmp_path / "bad.json")
    assert "cannot read" in _one_line(err)
    (tmp_path / "ok.json").write_text('{"screen": {"draws": 3}}')
    assert GenerationConfig.from_file(tmp_path / "ok.json").screen_draws == 3


def test_resolved_fills_what_is_left_to_the_model_and_is_idempotent():
    model = checkpoint_config(METADATA, max_length=40, has_surrogate=False)
    cfg = GenerationConfig().resolved(model)
    assert (cfg.temperature, cfg.guidance, cfg.max_steps, cfg.rerank) == (0.6, 1.5, 41, 1)
    assert cfg.resolved(model) == cfg
    given = GenerationConfig(temperature=0.3, guidance=0.0, max_steps=7).resolved(model)
    assert (given.temperature, given.guidance, given.max_steps) == (0.3, 0.0, 7)


def test_the_screen_draws_hotter_and_at_screen_guidance_unless_told_otherwise():
    model = checkpoint_config(METADATA, max_length=40, has_surrogate=True)
    assert model.rerank == DEFAULT_RERANK
    cfg = GenerationConfig().resolved(model)  # the screen on: the model has a surrogate
    assert cfg.rerank == DEFAULT_RERANK
    assert cfg.temperature == max(0.6, DEFAULT_SCREEN_TEMPERATURE)
    assert cfg.guidance == DEFAULT_SCREEN_GUIDANCE
    assert cfg.resolved(model) == cfg
    hot = checkpoint_config({"sampling": {"temperature": 1.3}}, 40, True)
    assert GenerationConfig().resolved(hot).temperature == 1.3  # the higher of the two
    assert GenerationConfig().resolved(hot).guidance is None  # an unguided model stays so
    told = GenerationConfig(temperature=0.2, guidance=2.0).resolved(model)
    assert (told.temperature, told.guidance) == (0.2, 2.0)
    off = GenerationConfig(rerank=1).resolved(model)  # --rerank 1: no screen, the model's own
    assert (off.rerank, off.temperature, off.guidance) == (1, 0.6, 1.5)


def test_screened_changes_nothing_without_the_screen():
    model = checkpoint_config(METADATA, 40, False)
    assert GenerationConfig(rerank=1).screened(model) == GenerationConfig(rerank=1)
    assert GenerationConfig().screened(model) == GenerationConfig()
    cfg = GenerationConfig(rerank=4, screen_temperature=0.0).screened(model)
    assert (cfg.temperature, cfg.guidance) == (0.6, DEFAULT_SCREEN_GUIDANCE)


def test_layers_checkpoint_then_config_file_then_flags(tmp_path):
    """As generate.py parses (dt.utils.parser with config=GenerationConfig) and resolves."""
    path = tmp_path / "gen.json"
    path.write_text(json.dumps({"temperature": 0.9, "top_k": 4, "screen": {"draws": 2,
                                                                           "rerank": 3}}))
    parser = Parser("generate.py", [GenerationConfig], config=GenerationConfig)
    (cfg,) = parser.parse(["--config", str(path), "--screen_draws", "3", "--seed", "5"])
    model = checkpoint_config(METADATA, 40, has_surrogate=True)
    out = cfg.resolved(model)
    assert out.temperature == 0.9  # the file's, over the checkpoint's
    assert (out.screen_draws, out.seed) == (3, 5)  # the flags', over the file's
    assert (out.top_k, out.rerank) == (4, 3)  # the file's
    assert out.max_steps == 41  # the checkpoint's: neither file nor flag set it
    assert out.guidance == DEFAULT_SCREEN_GUIDANCE  # left to the model, with the screen on
    (flags,) = parser.parse(["--config", str(path), "--temperature", "0.4"])
    assert flags.resolved(model).temperature == 0.4
    path.write_text('{"screen": {"draw": 2}}')
    with pytest.raises(UsageError, match="did you mean screen.draws"):
        parser.parse(["--config", str(path)])


def test_checkpoint_defaults_from_config_json_alone(tmp_path):
    """A checkpoint without generation_config.json (older, or saved by the library): what
    its config.json records, and the uncalibrated defaults where it records nothing."""
    (tmp_path / "config.json").write_text(json.dumps({"metadata": METADATA}))
    assert read_model_file(tmp_path) is None
    metadata = json.loads((tmp_path / "config.json").read_text())["metadata"]
    cfg = checkpoint_config(metadata, 40, False, read_model_file(tmp_path))
    assert (cfg.temperature, cfg.guidance, cfg.max_steps, cfg.rerank) == (0.6, 1.5, 41, 1)
    bare = checkpoint_config({}, 59, False, None)
    assert (bare.temperature, bare.guidance, bare.max_steps) == (1.0, None, 60)
    assert recorded_defaults({"sampling": {"guidance": None}}, 9)["guidance"] is None


def test_a_saved_file_wins_until_config_json_changes(tmp_path):
    save_model_file(tmp_path, METADATA, 40)
    saved = read_model_file(tmp_path)
    assert saved[CALIBRATED] is True and saved[RECORDED] == recorded_defaults(METADATA, 40)
    data = json.loads((tmp_path / GENERATION_CONFIG).read_text())
    data["temperature"] = 0.45  # edited by hand: the file's value is used
    (tmp_path / GENERATION_CONFIG).write_text(json.dumps(data))
    assert checkpoint_config(METADATA, 40, False, read_model_file(tmp_path)).temperature == 0.45
    recalibrated = {"sampling": {**METADATA["sampling"], "temperature": 0.8}}
    # config.json's record changed since the file was written: it is stale, config.json wins
    assert checkpoint_config(recalibrated, 40, False, read_model_file(tmp_path)).temperature == 0.8
    assert model_file({}, 10) == {"temperature": 1.0, "guidance": None, "max_steps": 11,
                                  CALIBRATED: False,
                                  RECORDED: {"temperature": 1.0, "guidance": None, "max_steps": 11}}


@pytest.mark.parametrize("text, message", [
    ('{"top_k": 3}', "sets 'top_k'"),
    ("[]", "is not a JSON object"),
    ("{oops", "cannot read"),
    ('{"temperature": "warm"}', "temperature must be float or null"),
])
def test_a_bad_checkpoint_file_is_one_line(tmp_path, text, message):
    (tmp_path / GENERATION_CONFIG).write_text(text)
    with pytest.raises(ConfigError) as err:
        read_model_file(tmp_path)
    assert message in _one_line(err)


def test_every_field_has_help_and_the_module_loads_no_torch_or_rdkit():
    assert all(f.metadata.get("help") for f in dataclasses.fields(GenerationConfig))
    assert_loads_none_of("import dt.generate.config", ("torch", "rdkit", "numpy", "transformers"))
