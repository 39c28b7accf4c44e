"""The edit MDP as a Gymnasium environment: ``moldt/MolEdit-v0``.

One episode builds one molecule, one SELFIES token per step, exactly as the logged episodes
of a dataset do: each step is the edit MDP's one step (:class:`dt.mdp.step.EditStep`, one
row), so the grammar, the legal-action masks, the state features, the rewards and what a
failed score does are the datasets' and the rollouts'. Importing this module registers the
environment, so ``gymnasium.make("moldt/MolEdit-v0", objective="qed")`` works.

Conventions (docs/online.md has the user-facing version):

* **Grammar.** ``grammar=None`` takes the grammar of the shipped prior (``priors/moses``),
  read from the ``metadata`` of its ``config.json`` (JSON only: no weights, no corpus pass, so
  it is cheap and always the same). It is the grammar ``train.py`` fine-tunes into by default
  and it holds the corpus's ring-closure sizes. A path may also name a dataset directory
  (its ``grammar.json``) or any model checkpoint; a :class:`~dt.mdp.grammar.Grammar` is used as
  given.
* **Observation.** The state feature vector [D] of ``dt.mdp.features`` (float32, raw: the agent
  normalises), or with ``observation="dict"`` a Dict of it (``"features"``) and the token
  history (``"tokens"``: the actions taken so far, start fragment included, padded to
  ``max_steps`` with ``num_actions``, which is no action id).
* **Action.** ``Discrete(grammar.num_actions)``; id 0 is STOP. The legal-action mask
  (``Grammar.legal_mask``) is in ``info["action_mask"]`` and from :meth:`MolEditEnv.action_masks`
  (the protocol of sb3-contrib's ``MaskablePPO``).
* **Reward.** ``rewards="dense"`` (the default): r_t = f(s_{t+1}) - f(s_t) per objective,
  f(empty molecule) = 0, STOP 0, as in the datasets (``info["rewards"]`` holds that vector).
  ``rewards="terminal"``: 0 on every step, then f(final) when the episode ends (on STOP, or
  on the step that truncates it); only final molecules are scored (``info["scores"]`` is NaN
  in between). A list gives each objective its form. The scalar Gymnasium reward is
  ``weights @ r_t``; the default weights are ``ObjectiveSet.signs()`` (+1, or -1 for a
  lower-is-better score such as ``sa``), so the scalar is "higher is better" and, for one
  objective like ``qed``, the rewards of an episode sum to the final molecule's score. With a
  start fragment the fragment is built inside :meth:`reset`, so the dense rewards sum to
  f(final) - f(fragment) (``info["scores"]`` at reset holds f(fragment)).
* **A failed score** (a molecule RDKit rejects, a NaN score where one is due) ends the
  episode there, as it ends a dataset's episode: ``terminated``, ``info["ended"]`` names the
  reason, ``info["rewards"]`` and ``info["scores"]`` hold NaN where unknown and the scalar
  reward counts the unknown entries as 0 (an agent needs a number). A start fragment that
  cannot be scored is an EnvError at :meth:`MolEditEnv.reset`.
* **Episode end.** ``terminated`` on STOP; ``truncated`` once ``max_steps`` actions (start
  fragment included, as ``generate.py --max_steps`` counts them) are taken. The default
  ``max_steps`` is the grammar's max length + 1, and from max length on only STOP is legal, so
  by default an episode always terminates and is never truncated.
* **Illegal actions.** ``illegal_action="stop"`` (the default) ends the episode as STOP would
  (reward 0, ``info["illegal_action"] = True``, counted in ``env.illegal_actions``): a policy
  that ignores the mask learns that they end its molecule, and Gymnasium's ``check_env``,
  which steps with unmasked random actions, passes. ``illegal_action="raise"`` raises
  :class:`IllegalActionError` instead (the tests run the agents so).
* **Oracle calls.** Molecules are scored by a :class:`dt.mdp.scorer.Scorer` (cached) inside an
  :class:`Oracle`, which counts the distinct molecules scored (``env.oracle_calls``; the empty
  molecule is never scored) and logs each first call. Several environments (a vector env) may
  share one oracle, so that the count is the run's; it lives in one process (not for
  ``AsyncVectorEnv``).
* **Seeding.** The environment itself is deterministic: ``reset(seed=...)`` seeds
  ``self.np_random`` as Gymnasium asks, and nothing else is random.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from rdkit import Chem

from dt.mdp.features import CHEM_FEATURES, FP_BITS, GRAMMAR_FEATURES, feature_names
from dt.mdp.grammar import STOP, Grammar, GrammarError, GrammarState
from dt.mdp.objectives import ObjectiveError, ObjectiveSet
from dt.mdp.scorer import Scorer
from dt.mdp.step import EditStep, ReadyScores

__all__ = ["DEFAULT_GRAMMAR_SOURCE", "ENV_ID", "EnvError", "IllegalActionError", "MolEditEnv",
           "Oracle", "OracleCall", "load_grammar"]

ENV_ID = "moldt/MolEdit-v0"
# dt.train.prior.DEFAULT_PRIOR (a test checks they agree): importing dt.train.prior would load torch and
# transformers, which an environment does not need.
DEFAULT_GRAMMAR_SOURCE = Path(__file__).resolve().parents[2] / "priors" / "moses"
_FLOAT_MAX = float(np.finfo(np.float32).max)
_ROW = np.zeros(1, dtype=np.int64)  # the episode's one row of the MDP's step


class EnvError(ValueError):
    """A user-facing, one-line error about the environment's input (objective, grammar,
    start fragment, settings)."""


class IllegalActionError(ValueError):
    """An action the grammar's mask forbids, taken with ``illegal_action="raise"``."""


def load_grammar(source: Grammar | str | Path | None = None) -> Grammar:
    """The grammar of ``source``: a Grammar (as is), a dataset directory (``grammar.json``),
    a model checkpoint directory (``config.json`` metadata) or a ``grammar.json`` file; None is
    the shipped prior's (:data:`DEFAULT_GRAMMAR_SOURCE`).

    Raises EnvError (one line) when the path is missing or holds no readable grammar.
    """
    if isinstance(source, Grammar):
        return source
    path = Path(DEFAULT_GRAMMAR_SOURCE if source is None else source)
    if path.is_dir():
        if (path / "grammar.json").is_file():
            path = path / "grammar.json"
        elif (path / "config.json").is_file():
            path = path / "config.json"
        else:
            raise EnvError(f"no grammar in {path}: neither a dataset (grammar.json) nor a model "
                           "checkpoint (config.json)")
    elif not path.is_file():
        hint = " (the shipped prior is missing: pass a grammar)" if source is None else ""
        raise EnvError(f"grammar source not found: {path}{hint}")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeError, json.JSONDecodeError) as err:
        raise EnvError(f"cannot read {path}: {err}") from None
    if isinstance(data, dict) and path.name == "config.json":
        data = data.get("metadata", {}).get("grammar")
        if data is None:
            raise EnvError(f"{path} has no grammar in its metadata (not a molDT checkpoint)")
    try:
        return Grammar.from_json(data)
    except (GrammarError, AttributeError, TypeError) as err:
        raise EnvError(f"{path}: {err}") from None


@dataclass(frozen=True)
class OracleCall:
    """One molecule scored for the first time: its 1-based call index, canonical SMILES, its
    objective values [K] and the scalar score (``weights @ values``)."""

    call: int
    smiles: str
    values: np.ndarray
    score: float


class Oracle:
    """The objective as an online oracle: scores molecules through a cached
    :class:`~dt.mdp.scorer.Scorer` and counts the distinct molecules scored.

    ``weights`` [K] turn the objective vector into the scalar reward (default
    ``objectives.signs()``: higher is better). ``log`` holds one :class:`OracleCall` per
    distinct molecule, in the order they were first scored. Raises EnvError for a K = 0
    objective set or weights of the wrong length.
    """

    def __init__(self, objectives: ObjectiveSet, weights: Sequence[float] | None = None,
                 scorer: Scorer | None = None):
        if len(objectives) == 0:
            raise EnvError("the environment needs at least one objective (not 'none')")
        if objectives.measured().any():  # NaN rewards otherwise: RDKit cannot compute it
            raise EnvError("a measured objective (column=...) cannot be scored online: the "
                           "environment needs an objective RDKit computes")
        self.objectives = objectives
        w = objectives.signs() if weights is None else np.asarray(weights, dtype=np.float64)
        if w.shape != (len(objectives),) or not np.isfinite(w).all():
            raise EnvError(f"weights must be {len(objectives)} finite numbers (one per objective "
                           f"{', '.join(objectives.names)}), got {weights!r}")
        self.weights = w
        self.scorer = scorer if scorer is not None else Scorer(objectives, workers=0)
        self.log: list[OracleCall] = []
        self._seen: set[str] = set()

    @property
    def names(self) -> list[str]:
        return self.objectives.names

    @property
    def calls(self) -> int:
        """Distinct molecules scored so far."""
        return len(self.log)

    def scalar(self, values: np.ndarray) -> float:
        """``weights @ values`` (NaN if a value is NaN)."""
        return float(self.weights @ np.asarray(values, dtype=np.float64))

    def score(self, state: GrammarState) -> np.ndarray:
        """[K] float64 objective values of ``state``'s molecule; a first-time molecule is logged
        as an oracle call. NaN (and no call) when RDKit rejects the molecule."""
        return self.score_mol(state.mol(), state.smiles())

    def score_mol(self, mol: Chem.Mol | None, key: str | None) -> np.ndarray:
        """[K] float64 objective values of an RDKit molecule whose canonical SMILES is ``key``
        (the oracle's cache key: the same molecule must always get the same key); a
        first-time key is logged as an oracle call. NaN (and no call) for None or no key."""
        if mol is None or not key:
            return np.full(len(self.objectives), np.nan)
        values = self.scorer.score_mols([mol], [key])[0]
        if key not in self._seen:
            self._seen.add(key)
            self.log.append(OracleCall(len(self.log) + 1, key, values.copy(), self.scalar(values)))
        return values

    def submit(self, mols: Sequence[Chem.Mol | None], keys: Sequence[str | None]
               ) -> ReadyScores:
        """[N, K] :meth:`score_mol` of each molecule, ready at once (what the edit MDP's step,
        ``dt.mdp.step.EditStep``, asks of a scorer)."""
        k = len(self.objectives)
        return ReadyScores(np.stack([self.score_mol(m, key) for m, key in zip(mols, keys)])
                           if len(mols) else np.zeros((0, k)))


class MolEditEnv(gymnasium.Env):
    """Build a molecule token by token under the SELFIES edit grammar (see the module doc).

    Arguments: ``objective`` (a spec as for ``build_dataset.py --objective`` or an
    ObjectiveSet; default "qed"; with ``oracle`` it must be None or the oracle's),
    ``grammar`` (see :func:`load_grammar`), ``start`` (a start fragment SMILES, as
    ``generate.py --start``), ``max_steps``, ``observation`` ("box" or "dict"), ``oracle`` (an
    :class:`Oracle` shared with other environments), ``weights`` (the scalar reward's weights
    per objective; not with ``oracle``), ``rewards`` (the reward form: "dense", "terminal",
    or one per objective), ``illegal_action`` ("stop" or "raise") and ``render_mode`` (None
    or "ansi": the SMILES and the score as text).

    Raises EnvError (one line) for an unknown objective, an unreadable grammar, a start
    fragment the grammar cannot encode, an unknown reward form, or settings out of range.
    """

    # render_fps means nothing to a text render; declared so that Gymnasium's checker is quiet
    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, objective: str | ObjectiveSet | None = None,
                 grammar: Grammar | str | Path | None = None, start: str | None = None,
                 max_steps: int | None = None, observation: str = "box",
                 oracle: Oracle | None = None, weights: Sequence[float] | None = None,
                 illegal_action: str = "stop",
                 render_mode: str | None = None, rewards: str | Sequence[str] = "dense"):
        if oracle is None:
            objective = "qed" if objective is None else objective
            try:
                objectives = (objective if isinstance(objective, ObjectiveSet)
                              else ObjectiveSet.parse(objective))
            except ObjectiveError as err:
                raise EnvError(str(err)) from None
            oracle = Oracle(objectives, weights)
        else:
            if weights is not None:
                raise EnvError("weights belong to the oracle: pass them to Oracle(...)")
            if objective is not None and not isinstance(objective, ObjectiveSet):
                try:
                    objective = ObjectiveSet.parse(objective)
                except ObjectiveError as err:
                    raise EnvError(str(err)) from None
            if objective is not None and objective != oracle.objectives:
                raise EnvError(f"objective {objective.names} differs from the oracle's "
                               f"{oracle.names}")
        if observation not in ("box", "dict"):
            raise EnvError(f"observation must be 'box' or 'dict', got {observation!r}")
        if illegal_action not in ("stop", "raise"):
            raise EnvError(f"illegal_action must be 'stop' or 'raise', got {illegal_action!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise EnvError(f"render_mode must be None or 'ansi', got {render_mode!r}")
        self.oracle = oracle
        self.objectives = oracle.objectives
        try:  # the oracle's objectives with the episode's reward forms
            self.reward_objectives = oracle.objectives.with_rewards(rewards)
        except (ObjectiveError, ValueError) as err:
            raise EnvError(f"rewards: {err}") from None
        self.grammar = load_grammar(grammar)
        self.start = start
        if start:
            try:
                self.start_actions = self.grammar.encode(start)[0][:-1]  # as Policy.start_actions
            except GrammarError as err:
                raise EnvError(f"invalid start {start!r}: {err}") from None
        else:
            self.start_actions = []
        self.max_steps = int(self.grammar.max_length + 1 if max_steps is None else max_steps)
        if self.max_steps <= len(self.start_actions):
            raise EnvError(f"max_steps must exceed the start fragment's {len(self.start_actions)} "
                           f"actions, got {self.max_steps}")
        self.observation_mode = observation
        self.illegal_action = illegal_action
        self.render_mode = render_mode
        self.feature_names = feature_names(self.objectives.names)
        self.action_space = spaces.Discrete(self.grammar.num_actions)
        features = self._feature_space()
        if observation == "box":
            self.observation_space = features
        else:
            self.observation_space = spaces.Dict({
                "features": features,
                "tokens": spaces.MultiDiscrete(np.full(self.max_steps, self.grammar.num_actions + 1),
                                               dtype=np.int64)})
        self.illegal_actions = 0  # illegal actions taken, over all episodes
        self._step: EditStep | None = None  # the episode: one row of the MDP's step
        self._ended = True

    # -- spaces -------------------------------------------------------------------------------

    def _feature_space(self) -> spaces.Box:
        """Box [D] with bounds no state can leave: counts lie in [0, 4 L + 8] (L = max_steps;
        a step adds at most one atom, one ring or three bond orders, and a Morgan bin counts at
        most three environments per atom), flags in [0, 1]; an objective is unbounded in
        principle, so its entries get float32's range."""
        top = 4.0 * self.max_steps + 8.0
        k = len(self.objectives)
        high = np.concatenate([np.full(len(GRAMMAR_FEATURES), top), np.full(len(CHEM_FEATURES), top),
                               np.full(k, _FLOAT_MAX), np.full(FP_BITS, np.log1p(top))])
        high[GRAMMAR_FEATURES.index("reading_index")] = 1.0
        high[GRAMMAR_FEATURES.index("saturated")] = 1.0
        low = np.zeros_like(high)
        low[len(GRAMMAR_FEATURES) + len(CHEM_FEATURES):][:k] = -_FLOAT_MAX
        return spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)

    # -- the Gymnasium API --------------------------------------------------------------------

    @property
    def oracle_calls(self) -> int:
        """Distinct molecules the (possibly shared) oracle has scored."""
        return self.oracle.calls

    @property
    def smiles(self) -> str:
        """Canonical SMILES of the current molecule ('' when empty)."""
        return "" if self._step is None else (self._state.smiles() or "")

    @property
    def _state(self) -> GrammarState:
        return self._step.states[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[Any, dict]:
        """Start a new episode: the empty molecule, or the start fragment (scored once, so its
        value is where the dense rewards start from). Returns (observation, info). Raises
        EnvError when the start fragment cannot be scored."""
        super().reset(seed=seed)
        self._step = step = EditStep(self.grammar, self.reward_objectives, 1)
        if self.start_actions:  # protected: later edits may add to it, never change it
            step.start(_ROW, self.start_actions, self.oracle)
            if step.failed[0]:
                raise EnvError(f"the start fragment {self.start!r} cannot be scored: "
                               f"{step.ended[0]}")
        self._mask = self.grammar.legal_mask(step.states[0])
        self._ended = False
        return self._observation(), self._info(np.zeros(len(self.objectives)), illegal=False)

    def step(self, action: int) -> tuple[Any, float, bool, bool, dict]:
        """Apply one action. Returns (observation, reward, terminated, truncated, info).

        Raises RuntimeError before :meth:`reset` or after the episode ended, and
        IllegalActionError for an illegal action with ``illegal_action="raise"``.
        """
        if self._ended or self._step is None:
            raise RuntimeError("step() needs a running episode: call reset() first")
        step, grammar = self._step, self.grammar
        a = int(action)
        illegal = not (0 <= a < grammar.num_actions and self._mask[a])
        if illegal:
            if self.illegal_action == "raise":
                what = grammar.tokens[a] if 0 <= a < grammar.num_actions else "out of range"
                raise IllegalActionError(
                    f"action {a} ({what}) is not legal here; legal: "
                    f"{np.flatnonzero(self._mask).tolist()} (info['action_mask'])")
            self.illegal_actions += 1
            a = STOP  # ends the episode with the molecule as it is (module doc)
        rewards = step.step_one(0, a, self.oracle)  # [K]; scores the molecule if it changed
        failed = bool(step.failed[0])  # a failed score ends the episode here
        terminated = a == STOP or failed
        truncated = not terminated and len(step.states[0].actions) >= self.max_steps
        if (terminated or truncated) and not failed:  # the end: terminal rewards come now
            rewards = np.where(step.held, rewards + step.end(_ROW, self.oracle)[0], rewards)
        self._ended = terminated or truncated
        self._mask = grammar.legal_mask(step.states[0])
        reward = float(self.oracle.weights @ np.nan_to_num(rewards, nan=0.0))
        return self._observation(), reward, bool(terminated), bool(truncated), \
            self._info(rewards, illegal)

    def action_masks(self) -> np.ndarray:
        """[num_actions] bool: the actions legal now (sb3-contrib's MaskablePPO calls this)."""
        return self._mask.copy()

    def render(self) -> str | None:
        """With ``render_mode="ansi"``: the current SMILES and scalar score as a line."""
        if self.render_mode != "ansi":
            return None
        score = self.oracle.scalar(self._step.values[0]) if self._step is not None else 0.0
        return f"{self.smiles or '(empty)'}  score {score:.4f}\n"

    def close(self) -> None:
        """Stop the scorer's workers (none by default); the oracle's log is kept."""
        self.oracle.scorer.close()

    # -- internals ----------------------------------------------------------------------------

    def _observation(self) -> Any:
        feats = self._step.features(_ROW)[0]  # [D] float32, a new array each call
        if self.observation_mode == "box":
            return feats
        tokens = np.full(self.max_steps, self.grammar.num_actions, dtype=np.int64)
        acts = self._state.actions[:self.max_steps]
        tokens[:len(acts)] = acts
        return {"features": feats, "tokens": tokens}

    def _info(self, rewards: np.ndarray, illegal: bool) -> dict:
        return {"action_mask": self._mask.copy(), "smiles": self.smiles,
                "scores": np.array(self._step.values[0], dtype=np.float64),
                "rewards": np.array(rewards, dtype=np.float64),
                "oracle_calls": self.oracle.calls, "illegal_action": bool(illegal),
                "ended": self._step.ended[0]}


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="dt.online.env:MolEditEnv")
