"""Closed-loop, return-conditioned generation: batched rollouts with a key/value cache.

A rollout starts from the empty molecule with the return-to-go set to the target. At each
step the model sees (R̂_t, s_t), the legal-action mask of the grammar is applied, an action
is sampled and applied, the new partial molecule is scored with the objectives the model
was trained on, and the return-to-go is decremented by the reward actually observed:
R̂_{t+1} = R̂_t − (f(s_{t+1}) − f(s_t)). STOP ends a rollout; a rollout still running at the
step limit is cut there (and reported as cut, not as stopped).

Only the new step goes through the model (its preallocated key/value cache,
:class:`dt.model.RolloutCache`, holds the history); finished rollouts are dropped from the
batch and from the cache, so they cost nothing further. Randomness
comes from one seeded generator that draws a [steps, batch] block of uniforms per batch, so a
rollout's actions do not depend on when its neighbours finish, and the uncached reference
path (``use_cache=False``, the whole history re-run every step) draws the same actions.

With scoring workers (``Scorer(workers=N)``, ``generate.py --workers``) a batch runs as two
lanes stepped in turn: one lane's new molecules are scored in the worker processes while this
process runs the model, the grammar and the featurisation of the other, so a rollout costs
little more than its scoring. Each lane does for its rows what one batch would, so the worker
count does not change the compounds in practice (the tests check it). It is not a bit-level
guarantee: the matmul kernels may round a lane of very few rows differently in the last bit,
which could in principle flip a sampled action, and a molecule reached by two atom orderings
may be scored from either (its scores then differ by about 1e-16).
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from dt.cli import bar_options
from dt.features import chem_features, state_features
from dt.grammar import STOP, Grammar, GrammarError, GrammarState
from dt.model import DecisionTransformerModel, load_model
from dt.objectives import ObjectiveSet
from dt.scoring import PendingScores, Scorer, available_cores, default_workers
from dt.sequences import SequenceSpec


class SamplingError(ValueError):
    """A user-facing, one-line error about generation input (model, target, start)."""


@dataclass
class SamplingConfig:
    """Sampling controls (temperature None = the model's calibrated default)."""

    temperature: float | None = None
    top_k: int = 0  # 0 = off
    top_p: float = 1.0  # 1 = off
    greedy: bool = False
    max_steps: int | None = None  # None = the model's (grammar max length + 1)
    batch_size: int = 256
    seed: int = 0
    start: str | None = None  # SMILES of a start fragment (scaffold decoration)
    use_cache: bool = True
    closed_loop: bool = True  # False: R̂ stays at the target (the no-decrement ablation)
    uniform: bool = False  # True: uniform over legal actions (the random-policy baseline)
    # Classifier-free guidance weight w: logits = uncond + w (cond - uncond). None = the
    # model's calibrated default when it was trained with --return_dropout, else off (w = 1
    # computed as the plain conditional policy, without the unconditional rows).
    guidance: float | None = None
    # Apply the corpus's ring sizes in the legal-action mask (when the grammar has them).
    ring_limits: bool = True


@dataclass
class Rollout:
    smiles: str
    target: np.ndarray  # [K]
    achieved: np.ndarray  # [K], the objective values of the final molecule
    steps: int  # actions taken, STOP included
    stopped: bool  # False: cut at the step limit
    actions: list[int] = field(default_factory=list)
    final_rtg: np.ndarray | None = None  # [K] R̂ after the last step (target − achieved)
    # Log-likelihood of the sampled actions under the model's own (masked, guided,
    # temperature-1) distribution, over the steps the model chose (a start fragment's are
    # forced): the sum, and that of the least likely step (-inf impossible; 0 if none).
    loglik: float = 0.0
    min_step_loglik: float = 0.0


@dataclass
class Policy:
    """A trained model with everything needed to run it: grammar, objectives, scaling."""

    model: DecisionTransformerModel
    grammar: Grammar
    objectives: ObjectiveSet
    spec: SequenceSpec
    metadata: dict
    path: str

    @classmethod
    def load(cls, path: str | Path) -> Policy:
        """Read a checkpoint directory; SamplingError (one line) if it is missing or not a
        molDT checkpoint with the metadata generation needs."""
        try:
            model = load_model(str(path))
        except (ValueError, OSError) as err:
            raise SamplingError(str(err)) from None
        meta = model.config.metadata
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
        return cls(model, grammar, objectives, spec, meta, str(path))

    @property
    def names(self) -> list[str]:
        return self.objectives.names

    @property
    def default_temperature(self) -> float:
        return float(self.metadata.get("sampling", {}).get("temperature", 1.0))

    @property
    def conditional(self) -> bool:
        """False for a prior (no return input: it samples unconditionally)."""
        return len(self.objectives) > 0

    @property
    def default_guidance(self) -> float | None:
        """The calibrated guidance weight, or None (no guidance) for a model trained without
        return dropout or not calibrated for it."""
        w = self.metadata.get("sampling", {}).get("guidance")
        return None if w is None else float(w)

    @property
    def default_max_steps(self) -> int:
        return int(self.metadata.get("sampling", {}).get("max_steps", self.grammar.max_length + 1))

    def return_range(self) -> dict[str, dict]:
        """Training return distribution per objective (min, p05 ... max)."""
        return self.metadata.get("return_range", {})

    def start_actions(self, smiles: str) -> list[int]:
        """Grammar actions of a start fragment (no STOP); SamplingError if it cannot be."""
        try:
            return self.grammar.encode(smiles)[0][:-1]
        except GrammarError as err:
            raise SamplingError(f"invalid --start {smiles!r}: {err}") from None


def _filter_logits(logits: torch.Tensor, cfg: SamplingConfig, temperature: float) -> torch.Tensor:
    """Temperature, top-k and top-p on masked logits [B, A] (-inf = illegal)."""
    logits = logits / max(temperature, 1e-6)
    if cfg.top_k and cfg.top_k < logits.shape[-1]:
        kth = torch.topk(logits, cfg.top_k, dim=-1).values[:, -1:]
        logits = logits.masked_fill(logits < kth, float("-inf"))
    if cfg.top_p < 1.0:
        sorted_logits, order = torch.sort(logits, descending=True, dim=-1)
        probs = sorted_logits.softmax(-1)
        # drop a token when the mass before it already exceeds top_p (the first always stays)
        drop = (probs.cumsum(-1) - probs) > cfg.top_p
        sorted_logits = sorted_logits.masked_fill(drop, float("-inf"))
        logits = torch.full_like(logits, float("-inf")).scatter(-1, order, sorted_logits)
    return logits


def _choose(logits: torch.Tensor, u: torch.Tensor, greedy: bool) -> torch.Tensor:
    """Inverse-CDF sampling with pre-drawn uniforms u [B] (deterministic given u)."""
    if greedy:
        return logits.argmax(-1)
    probs = logits.float().softmax(-1)
    cdf = probs.cumsum(-1)
    idx = torch.searchsorted(cdf, (u * cdf[:, -1]).unsqueeze(-1)).squeeze(-1)
    return idx.clamp_max(logits.shape[-1] - 1)


class _Batch:
    """Grammar states, objective values and returns-to-go of B lockstep rollouts."""

    def __init__(self, policy: Policy, targets: np.ndarray):
        self.policy = policy
        self.states: list[GrammarState] = [policy.grammar.new_state() for _ in targets]
        k = targets.shape[1]
        self.values = np.zeros((len(targets), k))  # f(empty molecule) = 0
        self.chem = [chem_features(self.states[0], self.values[0])] * len(targets)
        self.rtg = targets.astype(np.float64).copy()  # [B, K] raw returns-to-go

    def features(self, rows: np.ndarray) -> np.ndarray:
        return np.stack([state_features(self.states[i], self.chem[i]) for i in rows])

    def submit(self, rows: np.ndarray, actions: np.ndarray, scorer: Scorer) -> _Edit | None:
        """Apply actions[j] to rollout rows[j] and start scoring the molecules that changed,
        each distinct one once; returns what :meth:`finish` needs (None: nothing changed)."""
        grammar = self.policy.grammar
        changed, mols, keys = [], [], []
        # Rollouts in lockstep that took the same actions so far (common in the first steps)
        # hold the same molecule: build, canonicalise, score and featurise it once per step.
        first: dict[tuple[int, ...], int] = {}  # actions -> its position in `changed`
        twins: list[tuple[int, int]] = []  # (row, position of the row it copies)
        for i, a in zip(rows, actions):
            state = self.states[i]
            if grammar.apply(state, int(a)):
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
        if self.values.shape[1] == 0:  # a prior: nothing to score
            return _Edit(changed, twins, _NoScores(len(changed)))
        return _Edit(changed, twins, scorer.submit(mols, keys))  # cached by canonical SMILES

    def finish(self, edit: _Edit, closed_loop: bool = True) -> None:
        """Take the scores of a submitted edit: record the new objective values, (closed loop)
        decrement the returns-to-go by the observed reward, refresh the chemistry features."""
        new = edit.scores.result()  # [C, K]
        chem_from = list(range(len(edit.changed))) + [pos for _, pos in edit.twins]
        changed = edit.changed + [i for i, _ in edit.twins]
        new = new[chem_from]  # [C + twins, K]
        rewards = new - self.values[changed]  # [C, K]
        rewards[~np.isfinite(rewards)] = 0.0  # a failed score leaves R̂ as it is
        if closed_loop:
            self.rtg[changed] -= rewards
        self.values[changed] = new
        for j, i in enumerate(changed):
            source = chem_from[j]
            # a twin gets the very array of the row it copies (never modified in place)
            self.chem[i] = (chem_features(self.states[i], new[j]) if source == j
                            else self.chem[changed[source]])


class _NoScores:
    """The scores of K = 0 objectives: [n, 0], ready at once."""

    def __init__(self, n: int):
        self.n = n

    def result(self) -> np.ndarray:
        return np.zeros((self.n, 0))


@dataclass
class _Edit:
    changed: list[int]  # rows whose molecule changed, one per distinct new molecule
    twins: list[tuple[int, int]]  # (row, position in `changed` of the row it copies)
    scores: PendingScores | _NoScores  # [len(changed), K] once ready


@torch.no_grad()
def rollout(policy: Policy, targets: np.ndarray, cfg: SamplingConfig, scorer: Scorer,
            progress: bool = False) -> list[Rollout]:
    """Run one rollout per row of ``targets`` [N, K] (raw objective units).

    Returns N :class:`Rollout` in input order. Raises SamplingError for a bad start fragment,
    ScoringError if a scoring worker process died.
    """
    check_config(cfg)
    targets = np.asarray(targets, dtype=np.float64)
    if targets.ndim != 2:
        targets = targets.reshape(len(targets), -1)
    if targets.shape[1] != len(policy.names):
        raise SamplingError(f"targets have {targets.shape[1]} values, the model has "
                            f"{len(policy.names)} objectives ({', '.join(policy.names)})")
    start = policy.start_actions(cfg.start) if cfg.start else []
    gen = torch.Generator().manual_seed(cfg.seed)
    out: list[Rollout] = []
    bar = tqdm(total=len(targets), desc="rollouts", unit="mol", disable=not progress,
               **bar_options())
    threads = torch.get_num_threads()
    if scorer.workers > 0 and policy.conditional:  # a prior scores nothing
        # Leave the workers their cores: torch's OpenMP threads spin-wait, and one spinning on
        # a core a worker needs slows both several-fold (measured: 2 cores, 1 worker).
        torch.set_num_threads(max(1, min(threads, available_cores() - scorer.workers)))
    try:
        for lo in range(0, len(targets), cfg.batch_size):
            out += _rollout_batch(policy, targets[lo:lo + cfg.batch_size], cfg, scorer, gen,
                                  start)
            bar.update(min(cfg.batch_size, len(targets) - lo))
    finally:
        torch.set_num_threads(threads)
        bar.close()
    return out


def _rollout_batch(policy: Policy, targets: np.ndarray, cfg: SamplingConfig, scorer: Scorer,
                   gen: torch.Generator, start: list[int]) -> list[Rollout]:
    max_steps = cfg.max_steps or policy.default_max_steps
    b = len(targets)
    # [T, B]: row i's uniform at step t is u[t, i], whoever else has finished or in which lane
    # it runs (the same numbers as drawing a [B] block per step).
    u = torch.rand(max_steps, b, generator=gen)
    # With scoring workers the batch runs as two lanes, stepped in turn: while the workers
    # score one lane's new molecules, this process runs the model and grammar of the other.
    n_lanes = 2 if scorer.workers > 0 and b > 1 and policy.conditional else 1
    edges = np.linspace(0, b, n_lanes + 1).astype(int)
    lanes = {k: _lane(policy, targets[lo:hi], u[:, lo:hi], cfg, scorer, start, max_steps)
             for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:]))}
    results: dict[int, list[Rollout]] = {}
    while lanes:
        for k, lane in list(lanes.items()):
            try:
                next(lane)
            except StopIteration as done:
                results[k] = done.value
                del lanes[k]
    return [r for k in sorted(results) for r in results[k]]


def _lane(policy: Policy, targets: np.ndarray, u: torch.Tensor, cfg: SamplingConfig,
          scorer: Scorer, start: list[int], max_steps: int) -> Generator[None, None, list[Rollout]]:
    """Rollouts of ``targets`` [B, K] in lockstep, as a generator: it yields after each step
    has sent its new molecules to the scorer, and collects their scores when resumed.
    Returns the B rollouts."""
    model, grammar, spec = policy.model, policy.grammar, policy.spec
    temperature = policy.default_temperature if cfg.temperature is None else cfg.temperature
    guidance = policy.default_guidance if cfg.guidance is None else cfg.guidance
    if guidance is not None and not model.has_null_return:
        raise SamplingError("guidance needs a conditional model trained with --return_dropout "
                            "> 0" + ("; this one is a prior" if not policy.conditional else ""))
    b = len(targets)
    batch = _Batch(policy, targets)
    active = np.arange(b)  # rows still running, in cache order
    stopped = np.zeros(b, dtype=bool)
    loglik = np.zeros(b)
    min_loglik = np.zeros(b)
    # Preallocated for the longest rollout; finished rows are compacted out of it.
    past = model.new_cache(b, max_steps, guidance=guidance is not None) if cfg.use_cache else None
    prev = None
    edit: _Edit | None = None  # the last step's edit, being scored
    # Uncached reference path: the whole history [B, t+1, ...] re-run at every step.
    hist: dict[str, list[torch.Tensor]] = {"r": [], "s": [], "a": [], "t": []}
    for t in range(max_steps):
        if edit is not None:
            batch.finish(edit, cfg.closed_loop)
            edit = None
        if len(active) == 0:
            break
        feats = torch.from_numpy(spec.normalize_states(batch.features(active)))
        rtg = (torch.from_numpy(spec.scale_returns(batch.rtg[active])).float()
               if policy.conditional else None)
        steps = torch.full((len(active),), t, dtype=torch.long)
        if cfg.use_cache:
            logits = model.generation_step(rtg, feats, prev, steps, past, guidance=guidance)
        else:
            logits = _full_history_logits(model, hist, rtg, feats, steps, prev, guidance)
        mask = torch.from_numpy(np.stack([grammar.legal_mask(batch.states[i], cfg.ring_limits)
                                          for i in active]))
        if t < len(start):  # forced start fragment: its actions, whatever the model says
            actions = torch.full((len(active),), start[t], dtype=torch.long)
        else:
            if cfg.uniform:
                logits = torch.zeros_like(logits)
            masked = logits.float().masked_fill(~mask, float("-inf"))  # [B, A], after guidance
            actions = _choose(_filter_logits(masked, cfg, temperature), u[t, active], cfg.greedy)
            step_ll = masked.log_softmax(-1).gather(1, actions[:, None])[:, 0].numpy()
            loglik[active] += step_ll
            min_loglik[active] = np.minimum(min_loglik[active], step_ll)
        acts = actions.numpy()
        edit = batch.submit(active, acts, scorer)
        if t == len(start) - 1:
            for i in active:  # later edits may add to the fragment, never change it
                batch.states[i].protected = batch.states[i].num_atoms
        done = acts == STOP
        stopped[active[done]] = True
        if done.any():
            if cfg.use_cache:  # moves only as many cache rows as stopped; reorders the rest
                order = past.keep(~done)
            else:
                order = np.flatnonzero(~done)
            index = torch.from_numpy(order)
            for key in hist:  # empty unless uncached
                hist[key] = [h[index] for h in hist[key]]
            active = active[order]
            actions = actions[index]
        prev = actions
        yield  # the other lane runs while this step's molecules are scored
    if edit is not None:
        batch.finish(edit, cfg.closed_loop)
    results = []
    for i in range(b):
        st = batch.states[i]
        results.append(Rollout(smiles=st.smiles() or "", target=targets[i],
                               achieved=batch.values[i].copy(), steps=len(st.actions),
                               stopped=bool(stopped[i]), actions=list(st.actions),
                               final_rtg=batch.rtg[i].copy(), loglik=float(loglik[i]),
                               min_step_loglik=float(min_loglik[i])))
    return results


def _full_history_logits(model, hist, rtg, feats, steps, prev, guidance=None) -> torch.Tensor:
    """The usual Decision Transformer evaluation loop: append the new step to the history
    and run the whole sequence again. Returns logits [B, A] of the last step (with
    guidance: uncond + w (cond - uncond), the unconditional pass on null returns)."""
    if prev is not None:
        hist["a"].append(prev)
    hist["r"].append(rtg if rtg is not None else feats.new_zeros(len(feats), 0))
    hist["s"].append(feats)
    hist["t"].append(steps)
    n = len(hist["r"])
    a = hist["a"] + [torch.zeros_like(steps)]  # a_t is unknown: causal attention hides it
    inputs = dict(returns_to_go=torch.stack(hist["r"], 1), states=torch.stack(hist["s"], 1),
                  actions=torch.stack(a, 1), timesteps=torch.stack(hist["t"], 1))
    cond = model(**inputs).logits
    assert cond.shape[1] == n
    if guidance is None:
        return cond[:, -1]
    uncond = model(**inputs, drop_returns=torch.ones(len(feats), dtype=torch.bool)).logits
    return uncond[:, -1] + guidance * (cond[:, -1] - uncond[:, -1])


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
        return _finite_target(np.array([float(pairs[n]) for n in names]), text)
    except ValueError:
        raise SamplingError(f"cannot read --target {text!r}: values must be numbers") from None


def _finite_target(values: np.ndarray, text: str) -> np.ndarray:
    if not np.isfinite(values).all():
        raise SamplingError(f"--target {text!r}: values must be finite numbers")
    return values


def check_config(cfg: SamplingConfig) -> None:
    """SamplingError (one line) for sampling settings outside their meaning."""
    checks = [
        (cfg.temperature is not None and not (np.isfinite(cfg.temperature)
                                              and cfg.temperature > 0),
         f"--temperature must be a positive number (got {cfg.temperature}; --greedy takes "
         "the most likely action)"),
        (cfg.top_k < 0, f"--top_k must be at least 0 (0: off), got {cfg.top_k}"),
        (not 0 < cfg.top_p <= 1, f"--top_p must lie in (0, 1] (1: off), got {cfg.top_p}"),
        (cfg.max_steps is not None and cfg.max_steps < 1,
         f"--max_steps must be at least 1, got {cfg.max_steps}"),
        (cfg.batch_size < 1, f"--batch_size must be at least 1, got {cfg.batch_size}"),
        (cfg.guidance is not None and not np.isfinite(cfg.guidance),
         f"--guidance must be a finite number, got {cfg.guidance}"),
    ]
    for bad, message in checks:
        if bad:
            raise SamplingError(message)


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
