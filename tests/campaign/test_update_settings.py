"""The update settings (dt/campaign/update_settings.py): made of train.py's and build_dataset.py's
settings classes, recorded flat in workbench.json, turned back into them for an update."""

from __future__ import annotations

import dataclasses
import typing

import pytest


def test_the_model_and_build_fields_are_the_scripts_own():
    from dt.campaign.update_settings import BUILD_FIELDS, MODEL_FIELDS, UpdateSettings
    from dt.data.builder import BuildConfig
    from dt.train.trainer import ModelArguments

    ours = {f.name: f for f in dataclasses.fields(UpdateSettings)}
    hints = typing.get_type_hints(UpdateSettings)
    for source, names in ((ModelArguments, MODEL_FIELDS), (BuildConfig, BUILD_FIELDS)):
        theirs = {f.name: f for f in dataclasses.fields(source)}
        for name in names:
            assert ours[name].metadata["help"] == theirs[name].metadata["help"]
            assert hints[name] == typing.get_type_hints(source)[name]
            if name != "val_fraction":  # the workbench's one other default
                assert ours[name].default == theirs[name].default
    assert UpdateSettings().val_fraction == 0.1
    # the flags workbench.py makes of them, in the order they always had
    assert list(ours) == ["steps", "minutes", "batch_size", "learning_rate", "init_from",
                          "hidden_size", "n_layer", "n_head", "return_dropout",
                          "val_fraction", "workers"]


def test_an_update_trains_and_builds_with_these_settings(tmp_path):
    from dt.campaign.update_settings import UpdateSettings

    s = UpdateSettings(steps=40, batch_size=8, learning_rate=1e-3, init_from="none",
                       hidden_size=48, n_layer=3, n_head=2, return_dropout=0.2,
                       val_fraction=0.25, workers=1)
    m = s.model_arguments()
    assert (m.init_from, m.hidden_size, m.n_layer, m.n_head, m.return_dropout) == (
        "none", 48, 3, 2, 0.2)
    assert m.context_steps == 64  # train.py's default for what the workbench leaves alone
    t = s.training_arguments(str(tmp_path / "model"), seed=7, progress=False)
    assert (t.max_steps, t.per_device_train_batch_size, t.learning_rate, t.seed) == (
        40, 8, 1e-3, 7)
    assert (t.logging_steps, t.disable_tqdm, t.save_strategy, t.eval_strategy) == (
        4, True, "no", "no")
    b = s.build_config(input="obs.csv", objective="objective.json", out="data", seed=7,
                       progress=False, exclude="x.smi")
    assert (b.val_fraction, b.workers, b.seed, b.exclude) == (0.25, 1, 7, "x.smi")


def test_recorded_settings_come_back_and_unknown_ones_are_one_line():
    from dt.campaign.update_settings import UpdateSettings
    from dt.campaign.state import WorkbenchError

    recorded = {"steps": 300, "minutes": 3.0, "batch_size": 32, "learning_rate": 3e-4,
                "init_from": "auto", "hidden_size": 128, "n_layer": 4, "n_head": 4,
                "return_dropout": 0.1, "val_fraction": 0.1, "workers": 2}
    assert dataclasses.asdict(UpdateSettings.from_json(recorded)) == recorded
    with pytest.raises(WorkbenchError, match="settings this molDT lacks: colour"):
        UpdateSettings.from_json({**recorded, "colour": "blue"})
    # a workbench of a molDT that had --augment: its one ordering is what this one builds ...
    older = {**recorded, "augment": 1}
    assert dataclasses.asdict(UpdateSettings.from_json(older)) == recorded
    assert older["augment"] == 1  # the record itself is left alone
    # ... and more orderings, which it no longer builds, are a one-line error
    with pytest.raises(WorkbenchError, match="records augment 2, a setting this molDT retired"):
        UpdateSettings.from_json({**recorded, "augment": 2})


@pytest.mark.parametrize("change, message", [
    ({"steps": 0}, "--steps, --batch_size and --workers must be at least 1"),
    ({"workers": 0}, "at least 1"),
    ({"minutes": 0}, "--minutes and --learning_rate must be positive"),
    ({"learning_rate": -1.0}, "must be positive"),
    ({"val_fraction": 1.0}, r"must lie in \[0, 1\)"),
    ({"return_dropout": -0.1}, r"must lie in \[0, 1\)"),
])
def test_settings_outside_their_meaning_are_refused(change, message):
    from dt.campaign.update_settings import UpdateSettings
    from dt.campaign.state import WorkbenchError

    with pytest.raises(WorkbenchError, match=message):
        UpdateSettings(**change).check()
    UpdateSettings().check()
