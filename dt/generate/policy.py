"""A trained model ready to generate: its checkpoint loaded with grammar, objectives and
scaling (:class:`Policy`), and targets read and checked against it."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dt.mdp.grammar import Grammar, GrammarError
from dt.train.checkpoint import load_model
from dt.data.limits import CorpusLimits, corpus_alerts
from dt.data.dataset import load_training_molecules
from dt.model import DecisionTransformerModel
from dt.mdp.objectives import ObjectiveSet
from dt.mdp.proxy import Proxy, ProxyError, load_proxy
from dt.data.sequences import SequenceSpec
from dt.surrogates.surrogate import Surrogate, load_surrogate
from dt.generate.config import ConfigError, GenerationConfig, checkpoint_config, read_model_file
from dt.generate.target_map import TargetMap


class SamplingError(ValueError):
    """A user-facing, one-line error about generation input (model, target, start)."""


# metadata.sampling.calibration of a checkpoint: "started" while a calibration runs
# (dt.generate.calibration writes it first), "finished" once it has saved its choices. A
# checkpoint without the key was never calibrated (train.py --calibrate_rollouts 0, or
# dt.train.trainer.train alone): that is deliberate, and it loads.
CALIBRATION_STARTED, CALIBRATION_FINISHED = "started", "finished"


def unfinished_calibration(path: str | Path) -> str:
    """The one-line refusal of a checkpoint whose calibration was interrupted, with the
    command that finishes it."""
    from dt.train.trainer import last_checkpoint  # only on this error path: it imports Trainer

    ckpt = last_checkpoint(path)
    finish = (f"run the same train.py command again with --resume_from_checkpoint last "
              f"added: it goes on from {ckpt} and calibrates" if ckpt is not None else
              "run the same command that trained it again (it has no checkpoint-N to resume "
              "from)")
    return (f"model {path} is unfinished: it was stopped while calibrating (its sampling "
            f"defaults were never chosen); {finish} (train.py --calibrate_rollouts 0 trains "
            "a model meant to go uncalibrated)")


@dataclass
class Policy:
    """A trained model with everything needed to run it: grammar, objectives, scaling."""

    model: DecisionTransformerModel
    grammar: Grammar
    objectives: ObjectiveSet
    spec: SequenceSpec
    metadata: dict
    path: str
    proxy: Proxy | None = None
    """The learned proxy of the measured objectives (``proxy/`` in the model directory, copied
    from a ``--proxy`` dataset), or None: their return-to-go is then held."""
    surrogate: Surrogate | None = None
    """The surrogate of every objective (``surrogate/``, fitted by train.py) that
    ``--rerank`` screens candidates with (:mod:`dt.surrogates.surrogate`), or None."""
    saved_generation: dict | None = None
    """The checkpoint's ``generation_config.json`` (:func:`dt.generate.config.read_model_file`),
    or None; :attr:`generation_config` reads it."""

    @classmethod
    def load(cls, path: str | Path, unfinished_ok: bool = False) -> Policy:
        """Read a checkpoint directory (and its ``proxy/`` and ``surrogate/``, if any);
        SamplingError (one line) if it is missing or not a molDT checkpoint with the metadata
        generation needs, or its proxy or surrogate is corrupt or predicts other objectives
        than the model's (measured ones, for the proxy), or its record of training molecules
        (``training_molecules.safetensors``, what novelty is checked against) is missing or
        damaged, or its calibration was interrupted (:func:`unfinished_calibration`; unless
        ``unfinished_ok``, as calibration itself loads it)."""
        try:
            model = load_model(str(path))
        except (ValueError, OSError) as err:
            raise SamplingError(str(err)) from None
        meta = model.config.metadata
        sampling = meta.get("sampling")
        calibration = sampling.get("calibration") if isinstance(sampling, dict) else None
        if calibration == CALIBRATION_STARTED and not unfinished_ok:
            raise SamplingError(unfinished_calibration(path))
        missing = [k for k in ("grammar", "objectives", "sequence", "features") if k not in meta]
        if missing:
            raise SamplingError(f"model {path} lacks metadata: {', '.join(missing)}")
        try:
            grammar = Grammar.from_json(meta["grammar"])
            objectives = ObjectiveSet.from_json(meta["objectives"])
            spec = SequenceSpec.from_json(meta["sequence"])
        except (GrammarError, ValueError, TypeError) as err:
            raise SamplingError(f"model {path} has incompatible metadata: {err}") from None
        if model.config.num_actions != grammar.num_actions:
            raise SamplingError(f"model {path}: {model.config.num_actions} actions but the "
                                f"grammar has {grammar.num_actions}")
        try:  # only a model trained with a proxy has one (metadata["proxy"] says so)
            proxy = load_proxy(path) if "proxy" in meta else None
        except ProxyError as err:
            raise SamplingError(str(err)) from None
        if "proxy" in meta and proxy is None:
            raise SamplingError(f"model {path} was trained with a learned proxy, but its "
                                "proxy/ directory is missing")
        measured = [n for n, m in zip(objectives.names, objectives.measured()) if m]
        if proxy is not None and proxy.names != measured:
            raise SamplingError(f"model {path}: its proxy predicts {', '.join(proxy.names)}, "
                                f"the model's measured objectives are {', '.join(measured)}")
        try:
            surrogate = load_surrogate(path)
        except ProxyError as err:
            raise SamplingError(str(err)) from None
        if surrogate is not None and surrogate.names != objectives.names:
            raise SamplingError(f"model {path}: its surrogate predicts "
                                f"{', '.join(surrogate.names)}, the model's objectives are "
                                f"{', '.join(objectives.names)}")
        # Read (and so checked) here, not at the first novelty check: a model without its
        # record would otherwise generate with a blank novelty column and no word of why.
        try:
            training = load_training_molecules(path)
        except ValueError as err:  # BuildError: a damaged record
            raise SamplingError(str(err)) from None
        if training is None:
            raise SamplingError(f"model {path} lacks training_molecules.safetensors, the record "
                                "of its training molecules that novelty is checked against: "
                                "copy it from one of the run's checkpoint-N directories, or "
                                "retrain")
        try:
            saved = read_model_file(path)
        except ConfigError as err:
            raise SamplingError(str(err)) from None
        policy = cls(model, grammar, objectives, spec, meta, str(path), proxy, surrogate, saved)
        policy.__dict__["training"] = training  # the cached property, already read
        try:
            policy.target_map  # noqa: B018 -- a corrupt map is an error at load, not mid-run
        except (KeyError, TypeError, ValueError) as err:
            raise SamplingError(f"model {path} has a corrupt target map: {err}") from None
        return policy

    @functools.cached_property
    def limits(self) -> CorpusLimits:
        """What the training corpus allows (:mod:`dt.data.limits`): its alerts and ring
        sizes, as far as the model records them."""
        return CorpusLimits.of(self.metadata, self.grammar.ring_sizes)

    def ensure_corpus_alerts(self, smiles: list[str], seed: int = 0) -> bool:
        """For a model saved before train.py recorded its corpus's alerts: record them (in
        memory) from ``smiles``, its training molecules. True when they were computed."""
        if "corpus_alerts" in self.metadata:
            return False
        self.metadata["corpus_alerts"] = corpus_alerts(smiles, seed)
        self.__dict__.pop("limits", None)  # recomputed from the new record
        return True

    @functools.cached_property
    def training(self) -> np.ndarray | None:
        """The record of the training (and prior) molecules, sorted hashes, or None."""
        return load_training_molecules(self.path)

    @property
    def names(self) -> list[str]:
        return self.objectives.names

    @property
    def generation_config(self) -> GenerationConfig:
        """The checkpoint's sampling defaults (:func:`dt.generate.config.checkpoint_config`:
        its generation_config.json, else what config.json records; the screen where it has a
        surrogate), read afresh from :attr:`metadata` each time."""
        return checkpoint_config(self.metadata, self.grammar.max_length,
                                 self.surrogate is not None, self.saved_generation)

    @property
    def default_temperature(self) -> float:
        return self.generation_config.temperature

    @property
    def measured_names(self) -> list[str]:
        """Objectives read from the dataset's input (``dt.mdp.objectives.Measured``): generation
        cannot observe them, so their value is unmeasured, and their return-to-go is held
        (or, with a :attr:`proxy`, decremented by its predicted change).
        [] for a model trained before measured objectives existed."""
        return [n for n, m in zip(self.names, self.objectives.measured()) if m]

    @property
    def is_conditional_prior(self) -> bool:
        """True for a conditional prior (trained with ``--objective_dropout``): it conditions
        on any subset of its objectives through :meth:`restricted`."""
        return self.model.has_null_objectives

    def restricted(self, names: list[str]) -> Policy:
        """A conditional prior conditioned on ``names`` only, the others masked
        (:func:`dt.train.prior.restrict`): an ordinary one-objective-set policy whose guidance w = 0
        is the prior with every objective masked. SamplingError for an unknown name."""
        from dt.train.prior import PriorError, restrict

        try:
            model = restrict(self.model, names)
        except PriorError as err:
            raise SamplingError(str(err)) from None
        meta = model.config.metadata
        return Policy(model, self.grammar, ObjectiveSet.from_json(meta["objectives"]),
                      SequenceSpec.from_json(meta["sequence"]), meta, self.path)

    @property
    def conditional(self) -> bool:
        """False for a prior (no return input: it samples unconditionally)."""
        return len(self.objectives) > 0

    @property
    def default_guidance(self) -> float | None:
        """The calibrated guidance weight, or None (no guidance) for a model trained without
        return dropout or not calibrated for it."""
        return self.generation_config.guidance

    @property
    def target_map(self) -> TargetMap | None:
        """The calibrated map from a requested target to the return conditioned on
        (:mod:`dt.generate.target_map`), or None when calibration kept none."""
        record = self.metadata.get("sampling", {}).get("target_map")
        return None if record is None else TargetMap.from_json(record, len(self.names))

    @property
    def default_max_steps(self) -> int:
        return self.generation_config.max_steps

    def return_range(self) -> dict[str, dict]:
        """Training return distribution per objective (min, p05 ... max)."""
        return self.metadata.get("return_range", {})

    def start_actions(self, smiles: str) -> list[int]:
        """Grammar actions of a start fragment (no STOP); SamplingError if it cannot be."""
        try:
            return self.grammar.encode(smiles)[0][:-1]
        except GrammarError as err:
            raise SamplingError(f"invalid --start {smiles!r}: {err}") from None


def parse_target(text: str, names: list[str]) -> np.ndarray:
    """'0.9' (one objective) or 'qed=0.9,logp=2.5' -> [K] in the model's objective order.

    Raises SamplingError for an unknown name, a missing objective or a non-number.
    """
    text = text.strip()
    try:
        if "=" not in text:
            values = [float(x) for x in text.split(",")]
        else:
            items = [p.split("=", 1) for p in text.split(",")]
            pairs = {k.strip(): v for k, v in items}
    except ValueError:
        raise SamplingError(f"cannot read --target {text!r}: use 0.9 or "
                            f"{names[0]}=0.9{',...' if len(names) > 1 else ''}") from None
    if "=" not in text:
        if len(values) != len(names):
            raise SamplingError(f"--target has {len(values)} value(s); this model has "
                                f"{len(names)} objectives: give name=value for each of "
                                f"{', '.join(names)}")
        return _finite_target(np.array(values), text)
    keys = [k.strip() for k, _ in items]
    twice = sorted({k for k in keys if keys.count(k) > 1})
    if twice:
        raise SamplingError(f"--target gives {', '.join(twice)} more than once")
    unknown = set(pairs) - set(names)
    if unknown:
        raise SamplingError(f"--target names unknown objective(s) {', '.join(sorted(unknown))};"
                            f" this model knows {', '.join(names)}")
    missing = [n for n in names if n not in pairs]
    if missing:
        raise SamplingError(f"--target lacks a value for {', '.join(missing)}")
    try:
        values = [float(pairs[n]) for n in names]
    except ValueError:
        raise SamplingError(f"cannot read --target {text!r}: values must be numbers") from None
    return _finite_target(np.array(values), text)


def target_names(text: str) -> list[str]:
    """The objective names of a 'qed=0.9,logp=2.5' target, in its order (a conditional
    prior conditions on those). SamplingError for a target without names."""
    if "=" not in text:
        raise SamplingError(f"--target {text!r}: a conditional prior needs name=value for each "
                            "objective to condition on (e.g. qed=0.9 or qed=0.9,logp=2.5)")
    return [p.split("=", 1)[0].strip() for p in text.split(",")]


def _finite_target(values: np.ndarray, text: str) -> np.ndarray:
    if not np.isfinite(values).all():
        raise SamplingError(f"--target {text!r}: values must be finite numbers")
    if (np.abs(values) > np.finfo(np.float32).max).any():  # the model computes in float32
        raise SamplingError(f"--target {text!r}: values must lie within float32's range "
                            f"(±{np.finfo(np.float32).max:.1e})")
    return values


FAR_OUTSIDE = 10.0  # widths of the training return range: a target farther outside it is refused


def target_error(policy: Policy, target: np.ndarray) -> str | None:
    """Why ``target`` [K] cannot be asked of the model, or None: a value farther outside its
    training return range than :data:`FAR_OUTSIDE` times the range's width (the return input
    would be tens of training sd from anything the model saw; a value merely outside the
    range gets :func:`extrapolation_warning`)."""
    for name, value in zip(policy.names, target):
        q = policy.return_range().get(name)
        if not q or q.get("min") is None or q.get("max") is None:
            continue
        lo, hi = float(q["min"]), float(q["max"])
        width = (hi - lo) or max(abs(hi), 1.0)
        if not lo - FAR_OUTSIDE * width <= value <= hi + FAR_OUTSIDE * width:
            return (f"--target {name}={value:g} is far outside the training range "
                    f"[{lo:g}, {hi:g}] (more than {FAR_OUTSIDE:g} times its width): the model "
                    "cannot be conditioned on it")
    return None


def extrapolation_warning(policy: Policy, target: np.ndarray) -> str | None:
    """A warning text when a target lies outside the training return range, else None."""
    out = []
    for name, value in zip(policy.names, target):
        q = policy.return_range().get(name)
        if q and not q["min"] <= value <= q["max"]:
            out.append(f"{name}={value:g} is outside the training range "
                       f"[{q['min']:g}, {q['max']:g}]")
    if not out:
        return None
    return "; ".join(out) + ": this asks the model to extrapolate"
