"""Closed-loop, return-conditioned generation: batched rollouts with a key/value cache.

A rollout starts from the empty molecule with the return-to-go set to the target. At each
step the model sees (R̂_t, s_t), the legal-action mask of the grammar is applied, an action
is sampled and applied, the new partial molecule is scored with the objectives the model
was trained on, and the return-to-go is decremented by the reward actually observed:
R̂_{t+1} = R̂_t − (f(s_{t+1}) − f(s_t)). STOP ends a rollout; a rollout still running at the
step limit is cut there (and reported as cut, not as stopped). The step itself (grammar,
scoring, rewards) is the edit MDP's one step, :class:`dt.mdp.step.EditStep`, so a rollout's
rewards are a dataset's. Its one rule for a failed score holds here too: a rollout whose new
molecule RDKit rejects, or whose due score is NaN, ends there (``Rollout.ended`` says why;
not stopped, its achieved value NaN where unknown, its R̂ the one before that step).

A computed objective of a model trained with terminal rewards (``build_dataset.py``'s default
for QED and SA, or ``--rewards terminal``) is conditioned as in its data: its return-to-go is
held at the target (its only reward came at STOP) and its state feature reads 0. When every
objective of a model is held so (:func:`scores_final_only`: the main job's model), no score
taken along the way changes what the model sees, so only the final molecules are scored, in
one batch per lane; otherwise a terminal objective is scored at every step with the others.

A measured objective (``dt.mdp.objectives.Measured``, read from a dataset's input) cannot be
observed here: with no proxy its value is unknown until someone measures the compound. Its
return-to-go is held at the target, as in training, where its only reward comes at STOP, so
its return-to-go is its value on every step; its state feature stays 0 and its achieved
value is NaN. The computed objectives of the same model are decremented as above. With a
learned proxy (``Policy.proxy``, ``dt.mdp.proxy``) the measured objectives are treated as in its
``--proxy`` training data: f(s) is the proxy's prediction (0 for the empty molecule), which
is the state feature, and R̂ is decremented by its change, predicted in this process for the
new molecules of each step in one batch. The achieved value stays NaN (unmeasured); the
table reports the prediction beside it (``dt.generate.outputs``).

Only the new step goes through the model (its preallocated key/value cache,
:class:`dt.model.RolloutCache`, holds the history); finished rollouts are dropped from the
batch and from the cache, so they cost nothing further. Randomness
comes from one seeded generator that draws a [steps, batch] block of uniforms per batch, so a
rollout's actions do not depend on when its neighbours finish, and the uncached reference
loop of the tests (the whole history re-run every step) draws the same actions.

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

from collections.abc import Callable, Collection
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from tqdm.auto import tqdm

from dt.utils.cli import bar_options
from dt.data.limits import LimitsError, parse_preferences, screen_tier
from dt.mdp.grammar import STOP
from dt.mdp.step import Edit, EditStep, Observed
from dt.model import DecisionTransformerModel
from dt.generate.config import GenerationConfig
from dt.generate.policy import Policy, SamplingError
from dt.mdp.scorer import Scorer, available_cores
from dt.surrogates.surrogate import choose, predicted_distance




@dataclass
class Rollout:
    smiles: str
    target: np.ndarray  # [K]
    achieved: np.ndarray  # [K], the objective values of the final molecule (NaN: measured)
    steps: int  # actions taken, STOP included
    stopped: bool  # False: cut at the step limit
    actions: list[int] = field(default_factory=list)
    conditioned: np.ndarray | None = None  # [K] the return conditioned on, when the target
    # map (dt.generate.target_map) moved it from the target; None: the target itself
    final_rtg: np.ndarray | None = None  # [K] R̂ after the last step (conditioned − achieved;
    # the target itself for a measured objective, whose R̂ is held; with a proxy, the target
    # minus the final molecule's prediction)
    # Log-likelihood of the sampled actions under the model's own (masked, guided,
    # temperature-1) distribution, over the steps the model chose (a start fragment's are
    # forced): the sum, and that of the least likely step (-inf impossible; 0 if none).
    loglik: float = 0.0
    min_step_loglik: float = 0.0
    predicted: np.ndarray | None = None  # [K] with --rerank: the surrogate's prediction
    predicted_sd: np.ndarray | None = None  # [K] with --rerank: its spread (NaN: none known)
    candidates: int = 1  # with --rerank: the candidates its request drew (k per draw)
    ended: str | None = None  # why a failed score ended it early (dt.mdp.step; stopped False)


def _filter_logits(logits: torch.Tensor, cfg: GenerationConfig, temperature: float) -> torch.Tensor:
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
    # right=True: the first entry whose CDF exceeds u * total, so u == 0 (torch.rand can draw
    # it) never picks a leading zero-probability (illegal) entry
    idx = torch.searchsorted(cdf, (u * cdf[:, -1]).unsqueeze(-1), right=True).squeeze(-1)
    return idx.clamp_max(logits.shape[-1] - 1)


def _proxy(policy: Policy):
    """The learned proxy that predicts a policy's measured objectives, or None (getattr: a
    stand-in policy of the tests may lack it)."""
    return getattr(policy, "proxy", None) if policy.objectives.measured().any() else None


def scores_final_only(policy: Policy) -> bool:
    """True when a rollout's intermediate scores cannot change what the model sees: every
    objective's R̂ is held and its state feature reads 0 (computed objectives with terminal
    rewards, measured ones with no proxy), and at least one is computed. Such a policy's
    rollouts score their final molecules only."""
    measured = policy.objectives.measured()
    held = policy.objectives.held()
    return bool(held.all() and not measured.all()) and _proxy(policy) is None


class _Batch(EditStep):
    """B lockstep rollouts: the edit MDP's step (:class:`dt.mdp.step.EditStep`, which applies
    the actions, scores the changed molecules, forms the rewards and ends a row on a failed
    score) and the rows' returns-to-go [B, K], decremented (closed loop) by each observed
    reward (0 for a held objective, so its R̂ stays at the target)."""

    def __init__(self, policy: Policy, targets: np.ndarray, closed_loop: bool = True):
        # a final-only policy scores no changed state: nothing it sees depends on them
        super().__init__(policy.grammar, policy.objectives, len(targets), proxy=_proxy(policy),
                         score_steps=not scores_final_only(policy))
        self.rtg = targets.astype(np.float64).copy()  # [B, K] raw returns-to-go
        self.closed_loop = closed_loop

    def observe(self, edit: Edit) -> Observed:
        seen = super().observe(edit)
        if self.closed_loop:  # a row the step ended keeps the R̂ it had
            ok = ~seen.failed
            self.rtg[seen.rows[ok]] -= seen.rewards[ok]
        return seen


@torch.no_grad()
def rollout(policy: Policy, targets: np.ndarray, cfg: GenerationConfig, scorer: Scorer,
            progress: bool = False, steps: type | None = None,
            exclude: Collection[str] = ()) -> list[Rollout]:
    """Run one rollout per row of ``targets`` [N, K] (raw objective units). ``steps`` runs
    the model on each new step (default :class:`CachedSteps`; the tests pass an uncached
    reference with the same interface). With ``cfg.rerank`` above 1, the screen avoids
    keeping the canonical SMILES in ``exclude`` (an earlier round's compounds) as it avoids
    keeping one molecule twice, where a row's candidates allow.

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
    mapping = policy.target_map if cfg.target_map else None
    # [N, K] the returns the model is conditioned on; each Rollout keeps the requested target
    conditioned = mapping(targets) if mapping is not None else targets
    k = cfg.rerank or 1  # None (the library's default): no screen
    if k > 1 and policy.surrogate is None:
        raise SamplingError(f"--rerank needs the model's surrogate, and {policy.path} has "
                            "none (train.py fits one for a scored dataset; retrain)")
    cfg = screen_sampling(policy, cfg)
    gen = torch.Generator().manual_seed(cfg.seed)
    bar = tqdm(total=len(targets) * k, desc="rollouts", unit="mol", disable=not progress,
               **bar_options())
    threads = torch.get_num_threads()
    if scorer.workers > 0 and policy.conditional:  # a prior scores nothing
        # Leave the workers their cores: torch's OpenMP threads spin-wait, and one spinning on
        # a core a worker needs slows both.
        torch.set_num_threads(max(1, min(threads, available_cores() - scorer.workers)))

    def draw(rows: np.ndarray) -> list[Rollout]:  # one rollout per row of ``rows`` [B, K]
        got: list[Rollout] = []
        for lo in range(0, len(rows), cfg.batch_size):
            got += _rollout_batch(policy, rows[lo:lo + cfg.batch_size], cfg, scorer, gen,
                                  start, steps or CachedSteps)
            bar.update(min(cfg.batch_size, len(rows) - lo))
        return got

    try:
        out = (draw(conditioned) if k == 1
               else screen(policy, targets, cfg,
                           lambda rows: draw(np.repeat(conditioned[rows], k, axis=0)),
                           exclude, bar))
    finally:
        torch.set_num_threads(threads)
        bar.close()
    if mapping is not None:
        for r, t in zip(out, targets):
            r.conditioned, r.target = r.target, t
    return out


def screen_sampling(policy: Policy, cfg: GenerationConfig) -> GenerationConfig:
    """``cfg`` with the screen's temperature and guidance filled in where it leaves them to
    the model (:meth:`GenerationConfig.screened`: with ``cfg.rerank`` above 1, temperature
    max(calibrated, screen_temperature) and, for a guided model, guidance screen_guidance).
    Without the screen, or where ``cfg`` sets them, unchanged."""
    return cfg.screened(policy.generation_config)


def sampling_at(policy: Policy, cfg: GenerationConfig) -> tuple[float, float | None]:
    """The temperature and guidance weight the rollouts of ``cfg`` are drawn at
    (:meth:`GenerationConfig.resolved`; a ``rerank`` left at None is no screen here): cfg's
    own, else the screen's, else the model's calibrated ones (guidance None: none)."""
    cfg = replace(cfg, rerank=cfg.rerank or 1).resolved(policy.generation_config)
    return cfg.temperature, cfg.guidance


def screen(policy: Policy, targets: np.ndarray, cfg: GenerationConfig,
           draw: Callable[[np.ndarray], list[Rollout]], exclude: Collection[str] = (),
           bar: tqdm | None = None) -> list[Rollout]:
    """The surrogate screen: each of the N rows of ``targets`` [N, K] draws k = cfg.rerank
    candidates and keeps the one :func:`dt.surrogates.surrogate.choose` ranks first, a molecule no
    earlier row (nor ``exclude``) kept where it has one. A row whose kept candidate is
    predicted farther than ``cfg.screen_tolerance`` from its target draws k more, up to
    ``cfg.screen_draws`` draws, and all rows choose again from everything drawn (so a choice
    moved by another row's new candidates is rechecked).

    ``draw(rows)`` returns k new candidates for each row index in ``rows`` [R], row by row
    (:func:`rollout` draws them from the policy; ``bench/screen_draws.py`` serves them from a
    pool drawn once). ``bar``, if given, grows by the rollouts of each further draw. Returns
    N rollouts, each with ``predicted``, ``predicted_sd`` and ``candidates`` set."""
    k, n, m = cfg.rerank, len(targets), targets.shape[1]
    prefs = parse_preferences(cfg.screen_prefers)
    tier = screen_tier(prefs, policy.limits, policy.training if "novel" in prefs else None)
    scale = policy.surrogate.std
    # Row i's candidates sit at [i, :drawn[i]] of a pool padded to the most any row has drawn:
    # a padded slot's prediction is NaN, which choose never keeps (nor an unparsed molecule).
    pool: list[list[Rollout]] = [[] for _ in range(n)]
    pred: list[list[np.ndarray]] = [[] for _ in range(n)]
    sd: list[list[np.ndarray]] = [[] for _ in range(n)]
    rows = np.arange(n)
    for d in range(cfg.screen_draws):
        if d and bar is not None:
            bar.total += len(rows) * k
            bar.refresh()
        new = draw(rows)  # [len(rows) k]: row by row
        new_pred, new_sd = policy.surrogate.predict([r.smiles for r in new])  # [len(rows) k, K]
        for j, i in enumerate(rows):
            pool[i] += new[j * k:(j + 1) * k]
            pred[i] += list(new_pred[j * k:(j + 1) * k])
            sd[i] += list(new_sd[j * k:(j + 1) * k])
        width = max(len(c) for c in pool)
        padded, padded_sd = np.full((n, width, m), np.nan), np.full((n, width, m), np.nan)
        smiles = [""] * (n * width)
        for i, (cands, p, s) in enumerate(zip(pool, pred, sd)):
            padded[i, :len(cands)], padded_sd[i, :len(cands)] = p, s
            smiles[i * width:i * width + len(cands)] = [r.smiles for r in cands]
        keep = choose(padded.reshape(n * width, m), targets, scale, width, smiles, exclude, tier,
                      padded_sd.reshape(n * width, m), cfg.screen_uncertainty)
        far = predicted_distance(padded.reshape(n * width, m)[keep], targets, scale)
        rows = np.flatnonzero((far > cfg.screen_tolerance)
                              & (np.array([len(c) for c in pool]) < k * cfg.screen_draws))
        if not len(rows):
            break
    out = []
    for i, idx in enumerate(keep):
        r = pool[i][idx % width]
        r.predicted, r.predicted_sd = padded[i, idx % width], padded_sd[i, idx % width]
        r.candidates = len(pool[i])
        out.append(r)
    return out


def _rollout_batch(policy: Policy, targets: np.ndarray, cfg: GenerationConfig, scorer: Scorer,
                   gen: torch.Generator, start: list[int], steps: type) -> list[Rollout]:
    max_steps = cfg.max_steps or policy.default_max_steps
    b = len(targets)
    # [T, B]: row i's uniform at step t is u[t, i], whoever else has finished or in which lane
    # it runs (the same numbers as drawing a [B] block per step).
    u = torch.rand(max_steps, b, generator=gen)
    # With scoring workers the batch runs as two lanes, stepped in turn: while the workers
    # score one lane's new molecules, this process runs the model and grammar of the other.
    # (A final-only policy's lanes overlap only their final scoring; they are kept so that a
    # worker count gives the same lanes, and threads, for every conditional model.)
    n_lanes = 2 if scorer.workers > 0 and b > 1 and policy.conditional else 1
    edges = np.linspace(0, b, n_lanes + 1).astype(int)
    lanes = [_Lane(policy, targets[lo:hi], u[:, lo:hi], cfg, scorer, start, max_steps, steps)
             for lo, hi in zip(edges[:-1], edges[1:])]
    running = lanes
    while running:
        running = [lane for lane in running if lane.step()]
    # the end: a final-only policy's final molecules, every lane's sent before any is read
    ends = [lane.batch.submit_end(np.arange(len(lane.targets)), scorer) for lane in lanes]
    for lane, end in zip(lanes, ends):
        lane.batch.finish_end(end)
    return [r for lane in lanes for r in lane.results()]


class CachedSteps:
    """The model run on the new step only, the history in its key/value cache
    (:class:`dt.model.RolloutCache`, preallocated for the longest rollout)."""

    def __init__(self, model: DecisionTransformerModel, batch: int, max_steps: int,
                 guidance: float | None):
        self.model, self.guidance = model, guidance
        self.cache = model.new_cache(batch, max_steps, guidance=guidance is not None)

    def logits(self, rtg: torch.Tensor | None, states: torch.Tensor, prev: torch.Tensor | None,
               t: torch.Tensor) -> torch.Tensor:
        """[B, A] logits of step t from R̂ [B, K] (None for a prior), states [B, D] and the
        previous actions [B] (None at t = 0); with guidance, already mixed."""
        return self.model.generation_step(rtg, states, prev, t, self.cache, guidance=self.guidance)

    def keep(self, alive: np.ndarray) -> np.ndarray:
        """Drop the rows not ``alive`` [B] (bool); returns the old indices of the rows kept,
        in their new order (only as many cache rows move as stopped)."""
        return self.cache.keep(alive)


class _Lane:
    """B rollouts in lockstep. :meth:`step` collects the scores of the last step's molecules,
    then takes one step and sends its new molecules to the scorer; two lanes stepped in turn
    overlap one's scoring with the other's model and grammar work."""

    def __init__(self, policy: Policy, targets: np.ndarray, u: torch.Tensor,
                 cfg: GenerationConfig, scorer: Scorer, start: list[int], max_steps: int,
                 steps: type):
        self.policy, self.targets, self.u, self.cfg, self.scorer = policy, targets, u, cfg, scorer
        self.start, self.max_steps = start, max_steps
        self.temperature, guidance = sampling_at(policy, cfg)
        if guidance is not None and not policy.model.has_null_return:
            raise SamplingError("guidance needs a conditional model trained with "
                                "--return_dropout > 0"
                                + ("; this one is a prior" if not policy.conditional else ""))
        if guidance == 1.0:  # uncond + 1 (cond - uncond) is the conditional policy itself:
            guidance = None  # one row per rollout instead of two, and exactly cond's logits
        b = len(targets)
        self.batch = _Batch(policy, targets, cfg.closed_loop)
        self.active = np.arange(b)  # rows still running, in the stepper's row order
        self.stopped = np.zeros(b, dtype=bool)
        self.loglik = np.zeros(b)
        self.min_loglik = np.zeros(b)
        self.model_steps = steps(policy.model, b, max_steps, guidance)
        self.prev: torch.Tensor | None = None  # [len(active)] the last actions
        self.edit: Edit | None = None  # the last step's edit, being scored
        self.t = 0

    def step(self) -> bool:
        """One step of every running rollout; False once all have stopped or been cut."""
        batch, cfg = self.batch, self.cfg
        if self.edit is not None:
            seen = batch.observe(self.edit)
            self.edit = None
            if seen.failed.any():  # a failed score ends its rollout there (dt.mdp.step)
                self._keep(~batch.failed[self.active])
        active = self.active
        if len(active) == 0 or self.t >= self.max_steps:
            return False
        t, policy = self.t, self.policy
        feats = torch.from_numpy(policy.spec.normalize_states(batch.features(active)))
        rtg = (torch.from_numpy(policy.spec.scale_returns(batch.rtg[active])).float()
               if policy.conditional else None)
        logits = self.model_steps.logits(rtg, feats, self.prev,
                                         torch.full((len(active),), t, dtype=torch.long))
        # the grammar's legal actions, ring closures of the corpus's cycle sizes only
        mask = torch.from_numpy(np.stack([policy.grammar.legal_mask(batch.states[i])
                                          for i in active]))
        if t < len(self.start):  # forced start fragment: its actions, whatever the model says
            actions = torch.full((len(active),), self.start[t], dtype=torch.long)
        else:
            if cfg.uniform:
                logits = torch.zeros_like(logits)
            masked = logits.float().masked_fill(~mask, float("-inf"))  # [B, A], after guidance
            actions = _choose(_filter_logits(masked, cfg, self.temperature), self.u[t, active],
                              cfg.greedy)
            step_ll = masked.log_softmax(-1).gather(1, actions[:, None])[:, 0].numpy()
            self.loglik[active] += step_ll
            self.min_loglik[active] = np.minimum(self.min_loglik[active], step_ll)
        acts = actions.numpy()
        # the new molecules go to the scorer; the next call collects their scores
        self.edit = batch.apply(active, acts, self.scorer)
        if t == len(self.start) - 1:
            for i in active:  # later edits may add to the fragment, never change it
                batch.states[i].protected = batch.states[i].num_atoms
        done = acts == STOP
        self.stopped[active[done]] = True
        self.prev = actions
        if done.any():
            self._keep(~done)
        self.t += 1
        return True

    def _keep(self, alive: np.ndarray) -> None:
        """Drop the running rows not ``alive`` [len(active)] from the batch and the cache."""
        order = self.model_steps.keep(alive)
        self.active = self.active[order]
        if self.prev is not None:
            self.prev = self.prev[torch.from_numpy(order)]

    def results(self) -> list[Rollout]:
        """The B rollouts, in target order (after :meth:`step` has returned False and the
        batch's end, ``EditStep.finish_end``)."""
        batch = self.batch
        out = []
        for i in range(len(self.targets)):
            st = batch.states[i]
            achieved = batch.values[i].copy()
            achieved[batch.measured] = np.nan  # measured: unmeasured, even when predicted
            out.append(Rollout(smiles=st.smiles() or "", target=self.targets[i],
                               achieved=achieved, steps=len(st.actions),
                               stopped=bool(self.stopped[i]), actions=list(st.actions),
                               final_rtg=batch.rtg[i].copy(), loglik=float(self.loglik[i]),
                               min_step_loglik=float(self.min_loglik[i]),
                               ended=batch.ended[i]))
        return out


def check_config(cfg: GenerationConfig) -> None:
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
        (cfg.rerank is not None and cfg.rerank < 1,
         f"--rerank must be at least 1 (1: off), got {cfg.rerank}"),
        (not cfg.screen_tolerance >= 0,  # NaN fails too; inf: one draw
         f"--screen_tolerance must be a number >= 0 (inf: never draw again), got "
         f"{cfg.screen_tolerance}"),
        (cfg.screen_draws < 1, f"--screen_draws must be at least 1, got {cfg.screen_draws}"),
        (not (np.isfinite(cfg.screen_uncertainty) and cfg.screen_uncertainty >= 0),
         f"--screen_uncertainty must be a number >= 0 (0: the predictions alone), got "
         f"{cfg.screen_uncertainty}"),
        (not (np.isfinite(cfg.screen_temperature) and cfg.screen_temperature >= 0),
         f"--screen_temperature must be a number >= 0 (0: the calibrated temperature), got "
         f"{cfg.screen_temperature}"),
        (not np.isfinite(cfg.screen_guidance),
         f"--screen_guidance must be a finite number, got {cfg.screen_guidance}"),
    ]
    for bad, message in checks:
        if bad:
            raise SamplingError(message)
    try:
        parse_preferences(cfg.screen_prefers)
    except LimitsError as err:
        raise SamplingError(str(err)) from None


