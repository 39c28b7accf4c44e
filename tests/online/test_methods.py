"""dt.online.methods: the online methods by name. The table loads no torch, and each name's
module has its settings (Args, a dataclass) and train."""

from __future__ import annotations

import dataclasses
import importlib

import pytest

from tests.conftest import assert_loads_none_of
from dt.online import methods


def test_the_names_load_without_torch():
    assert_loads_none_of("from dt.online.methods import METHODS; assert METHODS",
                         ("torch", "stable_baselines3", "gymnasium", "numpy"))


@pytest.mark.parametrize("name", sorted(methods.METHODS))
def test_each_method_s_module_has_its_settings_and_train(name):
    if name == "ppo":
        pytest.importorskip("sb3_contrib")
    module = methods.method_module(name)
    assert module is importlib.import_module(methods.METHODS[name])
    assert dataclasses.is_dataclass(module.Args) and callable(module.train)
    assert all(f.metadata.get("help") for f in dataclasses.fields(module.Args)), name


def test_an_unknown_method_is_a_key_error_naming_it():
    with pytest.raises(KeyError, match="dqn"):
        methods.method_module("dqn")


def test_the_agents_table_is_this_one():
    from dt.online import agents

    assert agents.METHODS is methods.METHODS and agents.method_module is methods.method_module
