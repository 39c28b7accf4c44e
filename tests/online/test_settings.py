"""The online methods' settings: each algorithm's Args, importable without torch."""

from __future__ import annotations

import dataclasses

import pytest

from dt.online import settings
from dt.online.methods import METHODS, SETTINGS, method_module, method_settings
from tests.conftest import assert_loads_none_of


def test_importing_the_settings_loads_no_heavy_library():
    assert_loads_none_of("import dt.online.settings, dt.online.methods",
                         ("torch", "rdkit", "gymnasium", "stable_baselines3"))


@pytest.mark.parametrize("name", sorted(METHODS))
def test_each_method_s_args_is_its_settings_class(name):
    assert set(SETTINGS) == set(METHODS)
    cls = method_settings(name)
    assert method_module(name).Args is cls
    assert dataclasses.is_dataclass(cls)
    for f in dataclasses.fields(cls):
        assert f.metadata.get("help"), f"{cls.__name__}.{f.name} has no --help text"


@pytest.mark.parametrize("name, field, value, message", [
    ("reinforce", "learning_rate", float("nan"), "--learning_rate must be a positive number"),
    ("a2c", "gamma", 1.5, "--gamma must lie in (0, 1]"),
    ("ppo", "num_envs", 0, "--num_envs and --hidden_size must be at least 1"),
    ("reinvent", "sigma", float("inf"), "sigma"),
])
def test_check_refuses_values_outside_their_meaning(name, field, value, message):
    args = dataclasses.replace(method_settings(name)(), **{field: value})
    with pytest.raises(ValueError, match=None) as err:
        args.check()
    assert message in str(err.value) and "\n" not in str(err.value)


def test_the_default_prior_is_the_training_one():
    from dt.train.prior import DEFAULT_PRIOR

    assert settings.DEFAULT_PRIOR.resolve() == DEFAULT_PRIOR.resolve()
    assert settings.ReinventArgs().prior == str(settings.DEFAULT_PRIOR)
