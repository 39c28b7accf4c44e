"""How generation samples: one :class:`GenerationConfig`, and the one place where each of its
defaults is decided (:meth:`GenerationConfig.resolved`).

Three layers, as in transformers' ``GenerationConfig``, the later ones winning:

1. the checkpoint's own defaults (:func:`checkpoint_config`): the sampling temperature and
   guidance weight chosen by train.py's calibration, the step limit, and the surrogate screen
   where the model has a surrogate. train.py writes them to ``generation_config.json`` beside
   the weights; a checkpoint without that file (written before it existed, or by the library
   rather than train.py) gives the same values from what its ``config.json`` recorded;
2. a ``--config FILE.json`` (:meth:`GenerationConfig.from_dict`: the fields below, with the
   screen's settings nested under ``"screen"``);
3. the flags given.

A field left at None is decided by the checkpoint; :meth:`~GenerationConfig.resolved` turns
the result into the settings a rollout runs with. The screen (``rerank`` above 1) draws its
candidates at max(calibrated temperature, ``screen_temperature``) and, for a guided model, at
guidance ``screen_guidance``, unless the temperature or guidance is given.

Imports only the standard library (and :mod:`dt.utils`' light modules): ``generate.py --help`` reads
this class before torch or RDKit load.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from dt.utils.files import read_json, write_text_atomic
from dt.utils.parser import closest

GENERATION_CONFIG = "generation_config.json"  # beside a checkpoint's config.json

DEFAULT_PREFERENCES = "limits,novel"  # the screen's (dt.data.limits)
# The screen's defaults, each chosen by its study in docs/screen.md: k candidates a compound
# (more meet more targets, for proportionally more rollouts), further draws where the kept
# one is predicted far (in training sd), and the surrogate's uncertainty left out of the
# choice (weighing it calibrates better where the surrogate is weak but prefers the simple
# molecules the training set covers densely, against the realism the project asks for).
DEFAULT_RERANK = 8
DEFAULT_SCREEN_TOLERANCE = 0.3
DEFAULT_SCREEN_DRAWS = 4
DEFAULT_SCREEN_UNCERTAINTY = 0.0
# The screen's candidates are drawn hotter and unguided unless --temperature / --guidance say
# otherwise: the calibration sharpens the policy so that one rollout meets its target, and the
# screen does that by choice, so its candidates are better drawn nearer the model's own
# distribution.
DEFAULT_SCREEN_TEMPERATURE = 0.7
DEFAULT_SCREEN_GUIDANCE = 1.0
UNCALIBRATED_TEMPERATURE = 1.0  # a checkpoint that records no temperature samples its own
# distribution
# Calibration targets by default (train.py, tune.py, the benchmarks): evenly spaced ones, as
# many as choose the same (T, w) from draw to draw; fewer drawn at random made the choice
# noise (docs/levers.md, "Calibration targets").
CALIBRATION_MOLECULES = 256

# The fields the checkpoint decides (None in a GenerationConfig: "the model's").
MODEL_FIELDS = ("temperature", "guidance", "max_steps")
# The screen's settings: nested under "screen" in a JSON file, by these names.
SCREEN_FIELDS = {"rerank": "rerank", "tolerance": "screen_tolerance", "draws": "screen_draws",
                 "uncertainty": "screen_uncertainty", "temperature": "screen_temperature",
                 "guidance": "screen_guidance", "prefers": "screen_prefers"}
# What a checkpoint's generation_config.json says beside its values: whether calibration chose
# them, and config.json's record when the file was written (a later recalibration of config.json
# makes the file stale; then config.json's record wins).
CALIBRATED, RECORDED = "calibrated", "recorded_in_config_json"


class ConfigError(ValueError):
    """A generation config file or value that cannot be used: one line."""


def _arg(default, help: str):
    """A dataclass field with its --help text (generate.py makes a flag of each)."""
    return field(default=default, metadata={"help": help})


@dataclass
class GenerationConfig:
    """How rollouts sample, and the surrogate screen: one field per control, each also a
    ``generate.py`` flag (None: the checkpoint decides, :meth:`resolved`)."""

    temperature: float | None = _arg(None, "Sampling temperature. Default: the model's, "
                                     "chosen by train.py's calibration on validation "
                                     "molecules.")
    top_k: int = _arg(0, "Sample from the k most likely actions (0: off).")
    top_p: float = _arg(1.0, "Nucleus sampling mass (1: off).")
    greedy: bool = _arg(False, "Take the most likely action.")
    max_steps: int | None = _arg(None, "Step limit per rollout (default: the grammar's max "
                                 "length + 1).")
    batch_size: int = _arg(256, "Rollouts run together.")
    seed: int = _arg(0, "Seed: the same seed gives the same compounds.")
    start: str | None = _arg(None, "SMILES of a start fragment: every compound begins with "
                             "its actions (scaffold decoration).")
    closed_loop: bool = _arg(True, "Decrement the return-to-go by the observed reward after "
                             "each edit (false: hold it at the target, an ablation).")
    uniform: bool = _arg(False, "Sample uniformly over the legal actions (the random-policy "
                         "baseline).")
    guidance: float | None = _arg(None, "Classifier-free guidance weight w (1: the "
                                  "conditional policy, 0: the unconditional one). Logits = "
                                  "uncond + w (cond - uncond), for models trained with "
                                  "--return_dropout. Default: the model's calibrated one, "
                                  "else off.")
    target_map: bool = _arg(True, "Condition on the return that reached the target on "
                            "validation molecules, for a model whose calibration saved a "
                            "target map (train.py --target_map); false: condition on the "
                            "target itself.")
    rerank: int | None = _arg(None, "The screen: each compound the best of this many "
                              "rollouts by the model's surrogate (1: off). The surrogate, a "
                              "fingerprint regressor fitted by train.py on the training "
                              "molecules, predicts each candidate's values and the one nearest "
                              "the target is kept, a molecule once per call where the "
                              "candidates allow; no objective is called. Default: "
                              f"{DEFAULT_RERANK} for a model with a surrogate, else 1.")
    screen_tolerance: float = _arg(DEFAULT_SCREEN_TOLERANCE, "The screen draws --rerank "
                                   "more candidates for a compound whose kept candidate is "
                                   "predicted farther than this from its target, in the "
                                   "objectives' training sd (root of the summed squares), up "
                                   "to --screen_draws draws; inf: never.")
    screen_draws: int = _arg(DEFAULT_SCREEN_DRAWS, "Draws of --rerank candidates a compound "
                             "at most (1: one draw, k candidates for every compound).")
    screen_uncertainty: float = _arg(DEFAULT_SCREEN_UNCERTAINTY, "The weight of the "
                                     "surrogate's uncertainty (its posterior sd) in the "
                                     "screen's choice: each candidate is ranked by the sum of "
                                     "its squared predicted distance from the target and this "
                                     "times its squared sd, in training sd (1: the expected "
                                     "squared distance; 0, the default: the predictions "
                                     "alone). It calibrates better where the surrogate is "
                                     "weak, and prefers simpler molecules.")
    screen_temperature: float = _arg(DEFAULT_SCREEN_TEMPERATURE, "With the screen and no "
                                     "--temperature, candidates are drawn at the calibrated "
                                     "temperature or this, whichever is higher (0: the "
                                     "calibrated one).")
    screen_guidance: float = _arg(DEFAULT_SCREEN_GUIDANCE, "With the screen and no "
                                  "--guidance, the guidance weight of a guided model's "
                                  "candidates (1: the conditional policy, one row a rollout).")
    screen_prefers: str = _arg(DEFAULT_PREFERENCES, "What the screen ranks before the "
                               "predicted distance, comma-separated, first first: 'limits' "
                               "(no PAINS/Brenk alert fewer than 1 in 1,000 training molecules "
                               "carry, no ring size the corpus lacks), 'novel' (not a training "
                               "or prior molecule); 'none': the distance alone.")

    # -- resolution: the one place where a default is decided -----------------------------------

    def screened(self, model: GenerationConfig) -> GenerationConfig:
        """With the screen on (``rerank`` above 1): the temperature and guidance left to the
        model (None) filled with the screen's, max(the model's temperature,
        ``screen_temperature``) and, for a guided model (``model.guidance`` set),
        ``screen_guidance``. Without the screen, or where they are given, unchanged."""
        if (self.rerank or 1) <= 1:
            return self
        t = (max(model.temperature, self.screen_temperature) if self.temperature is None
             else self.temperature)
        w = (self.screen_guidance if self.guidance is None and model.guidance is not None
             else self.guidance)
        return replace(self, temperature=t, guidance=w)

    def resolved(self, model: GenerationConfig) -> GenerationConfig:
        """Every setting decided, against the checkpoint's defaults ``model``
        (:func:`checkpoint_config`): the screen as the model's (``rerank``; 1: off), then
        :meth:`screened`, then the model's temperature, guidance (None after this: no
        guidance) and step limit wherever they are still left to it. Resolving twice changes
        nothing."""
        cfg = self if self.rerank is not None else replace(self, rerank=model.rerank or 1)
        cfg = cfg.screened(model)
        return replace(cfg,
                       temperature=model.temperature if cfg.temperature is None else cfg.temperature,
                       guidance=model.guidance if cfg.guidance is None else cfg.guidance,
                       max_steps=cfg.max_steps or model.max_steps)

    # -- the JSON form ----------------------------------------------------------------------------

    def to_dict(self) -> dict:
        """The JSON form: every field, the screen's nested under "screen"."""
        flat = dataclasses.asdict(self)
        screen = {short: flat.pop(name) for short, name in SCREEN_FIELDS.items()}
        return {**flat, "screen": screen}

    @classmethod
    def from_dict(cls, data: Any) -> GenerationConfig:
        """A config from its JSON form (:meth:`to_dict`; a partial one: the rest default).
        Flag names work as keys too (``screen_draws`` beside ``"screen": {"draws": ...}``).
        ConfigError (one line) for a key that is no setting, a value of the wrong type, or a
        setting given twice."""
        if not isinstance(data, dict):
            raise ConfigError("a generation config is a JSON object")
        data = {k: v for k, v in data.items() if k not in (CALIBRATED, RECORDED)}
        values = {}
        screen = data.pop("screen", {})
        if not isinstance(screen, dict):
            raise ConfigError('"screen" must be a JSON object of the screen\'s settings')
        for short, value in screen.items():
            if short not in SCREEN_FIELDS:
                raise ConfigError(_unknown(f"screen.{short}", [f"screen.{k}" for k in SCREEN_FIELDS]))
            values[SCREEN_FIELDS[short]] = value
        names = [f.name for f in dataclasses.fields(cls)]
        for key, value in data.items():
            if key not in names:
                raise ConfigError(_unknown(key, names + ["screen"]))
            if key in values:
                raise ConfigError(f"{key} is given twice (once in \"screen\")")
            values[key] = value
        hints = typing.get_type_hints(cls)
        return cls(**{k: _checked(k, v, hints[k]) for k, v in values.items()})

    @classmethod
    def from_file(cls, path: str | Path) -> GenerationConfig:
        """:meth:`from_dict` of a JSON file; ConfigError (one line) if it cannot be read."""
        return cls.from_dict(read_json(path, ConfigError))


def _unknown(key: str, names: list[str]) -> str:
    close = closest(key, names)
    return f"no setting {key!r}" + (f" (did you mean {close}?)" if close else "")


def _checked(name: str, value: Any, kind: Any) -> Any:
    """``value`` as field ``name`` of type ``kind`` takes it (an int where a float goes);
    ConfigError when it is of another type."""
    args = set(typing.get_args(kind)) or {kind}
    if value is None and type(None) in args:
        return None
    if bool in args and isinstance(value, bool):
        return value
    if int in args and isinstance(value, int) and not isinstance(value, bool):
        return value
    if float in args and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if str in args and isinstance(value, str):
        return value
    want = " or ".join(sorted(getattr(a, "__name__", str(a)).replace("NoneType", "null")
                              for a in args))
    raise ConfigError(f"{name} must be {want}, got {json.dumps(value)}")


# -- the checkpoint's defaults ------------------------------------------------------------------


def recorded_defaults(metadata: dict, max_length: int) -> dict:
    """What a checkpoint's ``config.json`` records of its sampling defaults
    (``metadata["sampling"]``, written by training and calibration): {"temperature",
    "guidance" (None: no guidance), "max_steps"}; a value it lacks: temperature 1, no
    guidance, the grammar's ``max_length`` + 1 steps."""
    s = metadata.get("sampling", {})
    return {"temperature": float(s.get("temperature", UNCALIBRATED_TEMPERATURE)),
            "guidance": None if s.get("guidance") is None else float(s["guidance"]),
            "max_steps": int(s.get("max_steps", max_length + 1))}


def model_file(metadata: dict, max_length: int) -> dict:
    """The ``generation_config.json`` train.py writes beside a checkpoint: its defaults
    (:func:`recorded_defaults`), whether calibration chose them, and the record they came
    from (which tells a stale file: :func:`checkpoint_config`)."""
    values = recorded_defaults(metadata, max_length)
    calibrated = bool(metadata.get("sampling", {}).get("calibrated", False))
    return {**values, CALIBRATED: calibrated, RECORDED: values}


def save_model_file(directory: str | Path, metadata: dict, max_length: int) -> Path:
    """Write :func:`model_file` to ``directory/generation_config.json`` (atomically)."""

    path = Path(directory) / GENERATION_CONFIG
    write_text_atomic(path, json.dumps(model_file(metadata, max_length), indent=2) + "\n")
    return path


def read_model_file(directory: str | Path) -> dict | None:
    """A checkpoint's ``generation_config.json`` (its defaults: :data:`MODEL_FIELDS`, and
    what :func:`model_file` writes beside them), or None without one. ConfigError (one line)
    for a file that cannot be read or sets another setting (those go in ``--config``)."""
    path = Path(directory) / GENERATION_CONFIG
    if not path.is_file():
        return None
    data = read_json(path, ConfigError)
    other = [k for k in data if k not in (*MODEL_FIELDS, CALIBRATED, RECORDED)]
    if other:
        raise ConfigError(f"{path} sets {other[0]!r}: a checkpoint's file holds its "
                          f"{', '.join(MODEL_FIELDS)} only (give other settings with --config)")
    try:
        hints = typing.get_type_hints(GenerationConfig)
        return {**{k: _checked(k, data[k], hints[k]) for k in MODEL_FIELDS if k in data},
                CALIBRATED: data.get(CALIBRATED), RECORDED: data.get(RECORDED)}
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


def checkpoint_config(metadata: dict, max_length: int, has_surrogate: bool,
                      saved: dict | None = None) -> GenerationConfig:
    """The checkpoint's defaults as a GenerationConfig: temperature, guidance and step limit
    from its ``generation_config.json`` (``saved``, :func:`read_model_file`) or, without one
    or when config.json's record changed since it was written (a recalibration), from
    ``config.json`` (:func:`recorded_defaults`); the screen (``rerank``) on where the model
    has a surrogate."""
    recorded = recorded_defaults(metadata, max_length)
    values = recorded
    if saved is not None and saved.get(RECORDED) == recorded:
        values = {**recorded, **{k: saved[k] for k in MODEL_FIELDS if k in saved}}
    return GenerationConfig(**values, rerank=DEFAULT_RERANK if has_surrogate else 1)
