"""The one step of the edit MDP, batched: apply B actions through the grammar, score the
molecules that changed (one scorer submission a step, each distinct molecule once), and form
the rewards.

Everything that steps the MDP goes through :class:`EditStep`: the dataset builder and
calibration replay logged actions (:func:`replay`), rollouts step B rows in lockstep
(``dt.generate.rollout``, whose two lanes overlap one lane's pending scores with the other's
model), the Gymnasium environment steps one row (``dt.online.env``), and online fine-tuning
both rolls out and replays. So a reward form, or what a failed score does, is decided here.

Reward forms, per objective (``ObjectiveSet.forms``, ``ObjectiveSet.measured`` and a proxy):

* **dense** (a computed objective): r_t = f(s_{t+1}) - f(s_t), with f(empty molecule) = 0 and
  STOP leaving the molecule as it is, so an episode's rewards telescope to f(final).
* **terminal** (a computed objective with the terminal form): 0 on every step, then f(final)
  when the episode ends (on STOP, or on its last step when it is cut there). Its return-to-go
  is held and its state feature reads 0; where no objective is dense, only final molecules
  are scored.
* **held** (a measured objective: a value logged for the whole molecule): as terminal, with
  the logged value for f(final), which no scorer can compute (the scorer gives NaN).
* **proxy** (a measured objective a learned proxy p predicts): dense in p, with p(empty) = 0,
  the value less p(s_T) on the last step, so the rewards still sum to the value; its state
  feature is p(s_t).

A failed score has one rule: where a state RDKit rejects, or a NaN score (or proxy
prediction) where a value is due, the episode ends there. Its reason is recorded
(``EditStep.ended``, counted in ``EditStep.reasons``) and its values are left NaN: nothing is
kept from an earlier state or replaced by a number. A value is due where it is used: a
dense or proxied objective at every changed state, a terminal one at the final molecule.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple, Protocol

import numpy as np

from dt.mdp.features import CHEM_FEATURES, GRAMMAR_FEATURES, chem_features, state_features
from dt.mdp.grammar import STOP, Grammar, GrammarError
from dt.mdp.objectives import ObjectiveSet

if TYPE_CHECKING:
    from rdkit import Chem

    from dt.mdp.proxy import Proxy

__all__ = ["NAN_PROXY", "NAN_SCORE", "REJECTED", "Edit", "EditStep", "Ended", "Observed",
           "ReadyScores", "Replay", "replay"]

# The reasons an episode ends on a failed score (the builder's card counts them).
REJECTED = "RDKit rejects an intermediate state"
NAN_SCORE = "objective is NaN"
NAN_PROXY = "proxy prediction is NaN"

_OBJ_BASE = len(GRAMMAR_FEATURES) + len(CHEM_FEATURES)  # the first objective's state feature


class Pending(Protocol):
    def result(self) -> np.ndarray: ...


class SubmitScorer(Protocol):
    """What the step needs of a scorer: ``dt.mdp.scorer.Scorer``, the environment's oracle, or
    online fine-tuning's budgeted oracle."""

    def submit(self, mols: Sequence[Chem.Mol | None], keys: Sequence[str | None]) -> Pending: ...


class ReadyScores:
    """Scores known when submitted (the ``PendingScores`` interface): [N, K]."""

    def __init__(self, values: np.ndarray):
        self.values = values

    def result(self) -> np.ndarray:
        return self.values


@dataclass
class Edit:
    """One applied step of some rows, its scores pending (:meth:`EditStep.apply`)."""

    changed: list[int]  # rows whose molecule changed, one per distinct new molecule
    twins: list[tuple[int, int]]  # (row, position in `changed` of the row it copies)
    mols: list  # [C] the new molecules (None: RDKit rejects it)
    scores: Pending  # [C, K] once ready
    predicted: np.ndarray | None = None  # [C, M] the proxy's predictions, or None


class Observed(NamedTuple):
    """What :meth:`EditStep.observe` saw: the rows whose molecule changed [n], their rewards
    [n, K] (NaN where a failed score left one unknown) and whether the step ended them [n]."""

    rows: np.ndarray
    rewards: np.ndarray
    failed: np.ndarray


@dataclass
class Ended:
    """The end of some rows' episodes, its final scores pending (:meth:`EditStep.submit_end`)."""

    rows: np.ndarray  # [R] the rows ending
    scored: np.ndarray  # [S] those whose final molecule is being scored
    scores: Pending | None  # [S, K], or None when nothing is scored


class EditStep:
    """B episodes of the edit MDP stepped together (see the module doc).

    ``states`` [B] are the grammar states, ``values`` [B, K] the objective values of each
    row's molecule as far as they are known (0 for the empty molecule; NaN where nothing is
    observed: a measured objective without a proxy, a terminal one between its final
    scorings), ``chem`` [B] the molecule-dependent part of each row's state features (a held
    objective's entry reads 0). ``failed`` [B] marks the rows a failed score ended,
    ``ended`` [B] their reasons and ``reasons`` counts them.

    ``proxy`` predicts the measured objectives at every changed state (online; a replay
    predicts a whole episode at once, :func:`replay`). ``score_steps`` says whether changed
    states are scored; None: where some computed objective is dense (nothing else needs
    them). States are never scored when no objective is computable.
    """

    def __init__(self, grammar: Grammar, objectives: ObjectiveSet, n: int,
                 proxy: Proxy | None = None, score_steps: bool | None = None):
        self.grammar, self.objectives = grammar, objectives
        self.states = [grammar.new_state() for _ in range(n)]
        k = len(objectives)
        self.measured = objectives.measured()  # [K] values logged, never computed
        self.proxy = proxy if self.measured.any() else None
        self.proxied = self.measured & (self.proxy is not None)  # [K] predicted by the proxy
        self.held = objectives.held()  # [K] rewarded at the end: terminal or measured
        self.terminal = self.held & ~self.measured  # [K] computed, rewarded at the end
        self.hold = self.held & ~self.proxied  # [K] 0 until the end; R̂ held, feature 0
        computable = bool((~self.measured).any())
        dense = bool((~self.held).any())
        self.score_steps = computable and (dense if score_steps is None else bool(score_steps))
        self.values = np.zeros((n, k))  # f(empty molecule) = 0 (p(empty) = 0 too)
        self.values[:, self.hold & self.measured] = np.nan  # unobserved
        self.chem = [chem_features(self.states[0], self.values[0])] * n if n else []
        self.touched = np.zeros(n, dtype=bool)  # the molecule changed at least once
        self.failed = np.zeros(n, dtype=bool)
        self.ended: list[str | None] = [None] * n
        self.reasons: Counter = Counter()

    # -- a step ----------------------------------------------------------------------------

    def apply(self, rows: np.ndarray, actions: Sequence[int], scorer: SubmitScorer
              ) -> Edit | None:
        """Apply ``actions[j]`` to row ``rows[j]`` and start scoring the molecules that changed,
        each distinct one once (``scorer.submit``: with scoring workers it returns at once);
        :meth:`observe` takes the scores. None when no molecule changed."""
        grammar = self.grammar
        changed, mols, keys = [], [], []
        # Rows in lockstep that took the same actions so far (common in the first steps) hold
        # the same molecule: build, canonicalise, score and featurise it once per step.
        lockstep = len(rows) > 1
        first: dict[tuple[int, ...], int] = {}  # actions -> its position in `changed`
        twins: list[tuple[int, int]] = []
        for i, a in zip(rows, actions):
            state = self.states[i]
            if grammar.apply(state, int(a)):
                if lockstep:
                    pos = first.setdefault(tuple(state.actions), len(changed))
                    if pos < len(changed):
                        twins.append((i, pos))
                        continue
                changed.append(i)
                mols.append(state.mol())
                keys.append(state.smiles())
        if not changed:
            return None
        for i, pos in twins:
            self.states[i].share_molecule(self.states[changed[pos]])
        self.touched[changed] = True
        self.touched[[i for i, _ in twins]] = True
        return self._submit(changed, twins, mols, keys, scorer)

    def observe(self, edit: Edit) -> Observed:
        """Take the scores of an applied step: form the rewards of the rows whose molecule
        changed (0 for a held objective), record their values and chemistry features, and end
        the rows whose molecule RDKit rejects or whose due score is NaN."""
        new = edit.scores.result()  # [C, K]
        if edit.predicted is not None:  # [C, M] the proxy's predictions of the measured ones
            new[:, self.measured] = edit.predicted
        source = list(range(len(edit.changed))) + [pos for _, pos in edit.twins]
        rows = np.array(edit.changed + [i for i, _ in edit.twins], dtype=np.int64)
        new = new[source]  # [n, K]
        rewards = np.where(self.hold, 0.0, new - self.values[rows])  # [n, K]
        # due: a dense or proxied objective's value (a held one's is not used before the end)
        failed = ~np.isfinite(new[:, ~self.hold]).all(1)
        rejected = np.fromiter((m is None for m in edit.mols), bool, len(edit.mols))[source]
        failed |= rejected
        if failed.any():
            dense_nan = ~np.isfinite(new[:, ~self.held]).all(1)
            for j in np.flatnonzero(failed):
                self._end(int(rows[j]), REJECTED if rejected[j]
                          else NAN_SCORE if dense_nan[j] else NAN_PROXY)
        self.values[rows] = new
        for j, i in enumerate(rows):
            # a twin gets the very array of the row it copies (never modified in place)
            self.chem[i] = (chem_features(self.states[i], np.where(self.hold, np.nan, new[j]))
                            if source[j] == j else self.chem[rows[source[j]]])
        return Observed(rows, rewards, failed)

    def step(self, rows: np.ndarray, actions: Sequence[int], scorer: SubmitScorer
             ) -> Observed | None:
        """:meth:`apply` then :meth:`observe`, waiting for the scores (None: nothing changed)."""
        edit = self.apply(rows, actions, scorer)
        return None if edit is None else self.observe(edit)

    def step_one(self, row: int, action: int, scorer: SubmitScorer) -> np.ndarray:
        """One row's step (the environment's): [K] its rewards, 0 where the molecule did not
        change (a held objective's until the end, :meth:`end`), NaN where a failed score left
        one unknown (the row has then ended: ``failed[row]``, ``ended[row]``)."""
        seen = self.step(np.array([row], dtype=np.int64), (int(action),), scorer)
        return np.zeros(len(self.objectives)) if seen is None else seen.rewards[0]

    def features(self, rows: Sequence[int]) -> np.ndarray:
        """[n, D] float32 the state features of ``rows``, as the model and the datasets see
        them (``dt.mdp.features.state_features``)."""
        return np.stack([state_features(self.states[i], self.chem[i]) for i in rows])

    def start(self, rows: np.ndarray, actions: Sequence[int], scorer: SubmitScorer) -> None:
        """Build the start fragment ``actions`` in each of ``rows`` without scoring its
        prefixes, keep it (later edits may add to it, never change it) and observe it as the
        origin of the rewards (scored where changed states are). A failed score ends the row,
        as any step's."""
        for i in rows:
            state = self.states[i]
            for a in actions:
                self.grammar.apply(state, int(a))
            state.protected = state.num_atoms
        rows = [int(i) for i in rows if self.states[i].num_atoms]
        if rows:
            self.touched[rows] = True
            states = [self.states[i] for i in rows]
            self.observe(self._submit(rows, [], [s.mol() for s in states],
                                      [s.smiles() for s in states], scorer))

    # -- the end of an episode -------------------------------------------------------------

    def submit_end(self, rows: np.ndarray, scorer: SubmitScorer) -> Ended:
        """Rows ``rows`` end now (STOP, or their last step): where changed states were not
        scored, start scoring their final molecules for the terminal objectives (rows whose
        molecule never changed keep f(empty) = 0; rows a failed score ended are not scored);
        :meth:`finish_end` takes the scores."""
        rows = np.asarray(rows, dtype=np.int64)
        scored = rows[:0]
        if not self.score_steps and self.terminal.any():
            scored = rows[self.touched[rows] & ~self.failed[rows]]
        if not len(scored):
            return Ended(rows, scored, None)
        states = [self.states[i] for i in scored]
        return Ended(rows, scored, scorer.submit([s.mol() for s in states],
                                                 [s.smiles() for s in states]))

    def finish_end(self, end: Ended, measured: np.ndarray | None = None) -> np.ndarray:
        """[R, K] the terminal rewards of the rows of ``end``: f(final) for a terminal
        objective, the logged value (``measured`` [R, K]) for a measured one, less the proxy's
        p(s_T) for a proxied one; 0 for a dense objective (its rewards came along the way).
        Records the final values; ends a row whose final terminal score is NaN. Without
        ``measured``, a measured objective's value and reward stay NaN (unknown)."""
        rows = end.rows
        if end.scores is not None:
            self.values[np.ix_(end.scored, np.flatnonzero(self.terminal))] = \
                end.scores.result()[:, self.terminal]
        before = self.values[rows]  # [R, K]
        final = before.copy()
        if measured is not None:
            final[:, self.measured] = np.asarray(measured, dtype=np.float64)[:, self.measured]
        bad = ~np.isfinite(final[:, self.terminal]).all(1) & ~self.failed[rows]
        for i in rows[bad]:
            self._end(int(i), NAN_SCORE)
        rewards = np.where(self.held, final - np.where(self.hold, 0.0, before), 0.0)
        if measured is None:
            rewards[:, self.measured] = np.nan  # the value is not known here
        self.values[rows] = final
        return rewards

    def end(self, rows: np.ndarray, scorer: SubmitScorer, measured: np.ndarray | None = None
            ) -> np.ndarray:
        """:meth:`submit_end` then :meth:`finish_end`, waiting for the scores."""
        return self.finish_end(self.submit_end(rows, scorer), measured)

    # -- internals -------------------------------------------------------------------------

    def _submit(self, changed: list[int], twins: list[tuple[int, int]], mols: list,
                keys: list, scorer: SubmitScorer) -> Edit:
        predicted = self.proxy.predict_mols(mols)[0] if self.proxy is not None else None
        if self.score_steps:
            scores = scorer.submit(mols, keys)  # cached by SMILES
        else:  # nothing is due before the end (or nothing is computable)
            scores = ReadyScores(np.full((len(changed), len(self.objectives)), np.nan))
        return Edit(changed, twins, mols, scores, predicted)

    def _end(self, row: int, reason: str) -> None:
        if not self.failed[row]:
            self.failed[row] = True
            self.ended[row] = reason
            self.reasons[reason] += 1


# -- replaying logged actions ----------------------------------------------------------------


@dataclass
class Replay:
    """One episode replayed by :func:`replay`: T steps, D features, K objectives."""

    smiles: str | None  # canonical SMILES of the final molecule
    actions: list[int]  # [T], ending with STOP unless the episode ended early
    states: np.ndarray  # [T, D] float32, s_t is the state before a_t
    rewards: np.ndarray  # [T, K] float64
    final: np.ndarray  # [K] the final molecule's values (measured: the logged ones)
    closures: tuple[int, ...] = ()  # cycle sizes its ring closures made
    ended: str | None = None  # why a failed score ended it early (then it has no STOP)
    masks: np.ndarray | None = None  # [T, A] bool the legal actions before each a_t


def replay(grammar: Grammar, actions: Sequence[int], scorer: SubmitScorer,
           objectives: ObjectiveSet | None = None, measured: np.ndarray | None = None,
           proxy: Proxy | None = None, masks: bool = False) -> Replay:
    """Replay logged ``actions`` (ending with STOP) through one :class:`EditStep`, scoring
    each changed state where one is due (a dataset's episode, a validation molecule's, an
    online rollout's in hindsight).

    ``objectives`` (default ``scorer.objectives``) give the reward forms; ``measured`` [K]
    holds the logged value of each measured objective (other entries are ignored). With a
    ``proxy`` (predicting the measured objectives, in order) their rewards are the proxy's,
    predicted in one batch over the episode's changed states. ``masks`` also records the
    legal-action mask before each step. A failed score ends the episode where it happens:
    the Replay's ``ended`` says why, and it holds the steps up to and including the failed
    one. Raises GrammarError when ``actions`` do not end with STOP, ValueError when a measured
    objective has no finite value in ``measured``.
    """
    objectives = scorer.objectives if objectives is None else objectives
    if not len(actions) or actions[-1] != STOP:
        raise GrammarError("episode does not end with STOP")
    is_measured = objectives.measured()
    if is_measured.any():
        if measured is None or not np.isfinite(np.asarray(measured)[is_measured]).all():
            raise ValueError("replay needs a finite value of every measured objective")
        measured = np.where(is_measured, measured, 0.0)
    step = EditStep(grammar, objectives, 1)  # a proxy is predicted below, over the episode
    row = np.zeros(1, dtype=np.int64)
    state = step.states[0]
    zero = np.zeros(len(objectives))
    states, rewards, closures, legal = [], [], [], []
    defer = proxy is not None and is_measured.any()
    proxied: list = []  # the molecules the proxy predicts, one per change of the molecule
    at = [-1]  # [T + 1] which of them state s_t holds (-1: the empty molecule, p = 0)

    def done(ended: str | None = None) -> Replay:
        return Replay(state.smiles(), list(actions[:len(states)]), np.stack(states),
                      np.stack(rewards).reshape(len(states), len(objectives)),
                      step.values[0].copy(), tuple(closures), ended,
                      np.stack(legal) if masks else None)

    for a in actions:
        states.append(state_features(state, step.chem[0]))
        if masks:
            legal.append(grammar.legal_mask(state))
        if state.reading_index:
            size = grammar.closure_size(state, a)
            if size is not None:
                closures.append(size)
        seen = step.step(row, (a,), scorer)
        if seen is not None and seen.failed[0]:
            rewards.append(seen.rewards[0])
            return done(step.ended[0])
        if seen is not None and defer:
            proxied.append(state.mol())
        at.append(len(proxied) - 1)
        rewards.append(zero if seen is None else seen.rewards[0])
    states, rewards = np.stack(states), np.stack(rewards)  # [T, D], [T, K]
    end = step.end(row, scorer, None if measured is None else measured[None])[0]  # [K]
    if step.failed[0]:
        return Replay(state.smiles(), list(actions), states, rewards, step.values[0].copy(),
                      tuple(closures), step.ended[0], np.stack(legal) if masks else None)
    if proxied:  # dense measured rewards: p(s_{t+1}) - p(s_t), one batched prediction
        pred = proxy.predict_mols(proxied)[0]  # [C, M]
        if not np.isfinite(pred).all():
            step._end(0, NAN_PROXY)
            return Replay(state.smiles(), list(actions), states, rewards,
                          step.values[0].copy(), tuple(closures), NAN_PROXY,
                          np.stack(legal) if masks else None)
        p = np.vstack([pred, np.zeros((1, pred.shape[1]))])[at]  # [T + 1, M]; at = -1: p = 0
        rewards[:, is_measured] = np.diff(p, axis=0)
        states[:, _OBJ_BASE + np.flatnonzero(is_measured)] = p[:-1]  # feature: p(s_t)
        end[is_measured] -= p[-1]  # the value less what the proxy's rewards already gave
    rewards[-1] = np.where(step.held, rewards[-1] + end, rewards[-1])
    return Replay(state.smiles(), list(actions), states, rewards, step.values[0].copy(),
                  tuple(closures), None, np.stack(legal) if masks else None)
