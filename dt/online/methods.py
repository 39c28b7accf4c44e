"""The online methods by name (``online.py --method``): one module each, imported on use.

Imports only the standard library: ``online.py --help`` and ``online.py --method M --help``
answer before torch loads (dt.online.ppo needs stable-baselines3 and sb3-contrib, each
method torch).
"""

from __future__ import annotations

import importlib
from types import ModuleType

# method name -> module: each has ``Args`` (its settings) and ``train``
METHODS: dict[str, str] = {"reinforce": "dt.online.reinforce", "a2c": "dt.online.a2c",
                           "ppo": "dt.online.ppo", "reinvent": "dt.online.reinvent",
                           "dt-online": "dt.online.odt"}


# method name -> its settings class in dt.online.settings (the module's ``Args``)
SETTINGS: dict[str, str] = {"reinforce": "ReinforceArgs", "a2c": "A2CArgs", "ppo": "PPOArgs",
                            "reinvent": "ReinventArgs", "dt-online": "ODTArgs"}


def method_module(name: str) -> ModuleType:
    """The module of a method (it has ``Args`` and ``train``); KeyError for an unknown name."""
    return importlib.import_module(METHODS[name])


def method_settings(name: str) -> type:
    """A method's settings class (its module's ``Args``) without importing the method: torch
    and its libraries are not loaded. KeyError for an unknown name."""
    from dt.online import settings

    return getattr(settings, SETTINGS[name])
