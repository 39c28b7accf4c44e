"""Online fine-tuning of a trained Decision Transformer: the Online Decision Transformer
recipe (Zheng, Zhang & Grover 2022, "Online Decision Transformer"), in the style of cleanrl:
one dataclass of arguments, one training loop.

It starts from an offline checkpoint (``--model``) and repeats rounds of:

1. **Rollouts.** ``rollouts_per_round`` closed-loop rollouts of the model (``dt.generate.rollout``:
   its masks, temperature and guidance), all conditioned on one exploration target above the
   best return in the replay buffer (:func:`target_returns`; ODT's g_online). Every molecule
   scored for the first time in the run, intermediate states included, is one oracle call,
   counted and logged by the run's :class:`dt.online.env.Oracle` exactly as for the other methods
   (:class:`OracleScorer`): the budget stops a run at the very call that spends it, mid-round
   (that round's rollouts are not used, as REINFORCE drops its unfinished batch).
2. **Hindsight relabelling.** Each finished rollout's actions, replayed through the edit
   MDP's step (``dt.mdp.step.replay``, as the dataset builder replays; every state already
   scored: no oracle call), give the states and rewards a logged dataset would hold, so the
   episode is an ordinary :class:`dt.data.dataset.Episode` whose return-to-go is the return
   it actually reached (:func:`relabel`, ``dt.online.buffer``). A rollout cut at the step
   limit (only with a ``--max_steps`` below the grammar's) or ended by a failed score (a
   molecule RDKit rejects or cannot score) is left out.
3. **Replay buffer.** The episodes join a buffer of the ``buffer_size`` most recent
   trajectories (first in, first out, as ODT). With ``--dataset`` (the model's training data)
   it starts with that dataset's ``buffer_size`` best training episodes by score, ordered
   worst first, so that the online episodes replace the weakest logged ones first (ODT seeds
   its buffer with the top offline trajectories); without it the buffer holds online episodes
   only. Unlike ODT's, it holds each action sequence once by default (``distinct``): the
   rollouts are deterministic edits, and a policy that starts remaking its best molecules
   would otherwise fill the buffer with copies of them, train on nothing else (the loss goes
   to 0) and stop finding new molecules.
4. **Training.** ``updates_per_round`` AdamW steps on batches of ``batch_size`` windows drawn
   uniformly from the buffer's windows (``dt.data.sequences.TrajectoryWindows`` with the model's
   own ``SequenceSpec``, padded by ``TrajectoryCollator``): the offline training's
   cross-entropy on the next action, the model's dropout and return dropout on. The
   optimiser's state starts fresh (a checkpoint keeps only weights). ODT's entropy
   constraint is not used: it made no difference at 1,000 calls (docs/online.md,
   "Retired: ODT's entropy constraint").

Training runs on one torch thread (``dt.online.agents.one_thread``). The
rollouts draw from a generator seeded per round from the run's seed, the windows from a
seeded NumPy generator, dropout from torch's global RNG reseeded inside ``fork_rng`` (restored
after): the same seed gives the same run on a machine, and no global RNG state changes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from contextlib import closing
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from dt.mdp.grammar import Grammar
from dt.mdp.step import ReadyScores
from dt.online.agents import Budget, Meter, TrainResult, mean_or_nan, one_thread
from dt.online.buffer import ReplayBuffer, offline_episodes, relabel, to_episodes  # noqa: F401
from dt.online.env import EnvError, MolEditEnv, Oracle

# The model's modules are imported where they are used: dt.generate.policy loads transformers, which
# online.py's parsing (it reads Args), --help and its one-line errors should not wait for.
if TYPE_CHECKING:
    from dt.generate.policy import Policy

NAME = "dt-online"


from dt.online.settings import ODTArgs as Args  # noqa: E402  (online.py --help reads it before torch)


def grammar_source(args: Args) -> str | None:
    """Where ``online.py`` reads the environment's grammar when --grammar is not given: the
    model's (the rollouts act in its action ids)."""
    return args.model


def check_env(args: Args, env: MolEditEnv) -> Policy:
    """The model of ``args.model``, loaded and checked against the environment; returns it.

    Raises EnvError (one line) when the checkpoint cannot be read, is a prior (no return
    input), was trained on other objectives or state features, when the environment's grammar
    is not the model's, or when ``args.dataset`` is not a dataset the model can train on.
    """
    from dt.generate.policy import Policy, SamplingError

    try:
        policy = Policy.load(args.model)
    except SamplingError as err:
        raise EnvError(str(err)) from None
    if not policy.conditional:
        raise EnvError(f"--model {args.model} is a prior (no return input): dt-online "
                       "fine-tunes a return-conditioned model")
    # the reward forms may differ: the environment's rewards are dense, and a model trained
    # with terminal ones is relabelled with its own forms (relabel)
    if policy.objectives.with_rewards("dense") != env.objectives.with_rewards("dense"):
        model_says, env_says = ", ".join(policy.names), ", ".join(env.objectives.names)
        if model_says == env_says:  # same names, other settings (a similarity reference)
            model_says, env_says = policy.objectives.to_json(), env.objectives.to_json()
        raise EnvError(f"--objective must be the model's: {args.model} was trained on "
                       f"{model_says}, --objective gives {env_says}")
    if policy.metadata["features"].get("names") != env.feature_names:
        raise EnvError(f"the model {args.model} reads other state features than this molDT "
                       "computes (retrain it with this molDT)")
    if env.grammar.to_json() != policy.grammar.to_json():
        raise EnvError("the environment's grammar is not the model's: leave --grammar out "
                       "with --method dt-online (it acts in its model's grammar)")
    if args.dataset:
        _check_dataset(args.dataset, policy)
    return policy


def _check_dataset(path: str, policy: Policy) -> None:
    """EnvError (one line) unless the dataset at ``path`` has the model's objectives, state
    features and a grammar that maps onto the model's."""
    from dt.data.corpus import BuildError
    from dt.data.dataset import load_meta, resolve_dataset
    from dt.mdp.objectives import ObjectiveError, ObjectiveSet
    from dt.train.prior import grammar_misfit

    try:
        meta = load_meta(resolve_dataset(path))
        objectives = ObjectiveSet.from_json(meta.objectives)
    except (BuildError, ObjectiveError) as err:
        raise EnvError(f"--dataset: {err}") from None
    if objectives != policy.objectives:
        raise EnvError(f"--dataset {path} has objectives {', '.join(objectives.names) or 'none'}"
                       f", the model {', '.join(policy.names)}")
    if meta.features.get("names") != policy.metadata["features"].get("names"):
        raise EnvError(f"--dataset {path} has other state features than the model")
    misfit = grammar_misfit(meta.grammar, policy.metadata["grammar"])
    if misfit:
        raise EnvError(f"--dataset {path} does not fit the model's grammar (it lacks "
                       f"{'; '.join(misfit)})")


# -- oracle accounting ----------------------------------------------------------------------


class BudgetSpent(Exception):
    """Raised by :class:`OracleScorer` right after the oracle call that spends the budget."""


class OracleScorer:
    """What ``dt.generate.rollout.rollout`` needs of a :class:`~dt.mdp.scorer.Scorer` (``submit``,
    ``names``, ``workers``), scoring through the run's :class:`~dt.online.env.Oracle`: a molecule
    scored for the first time is one logged oracle call, as in ``MolEditEnv``. After each new
    call the ``meter`` checks the budget; :class:`BudgetSpent` stops the rollout once it is
    spent. Molecules in ``free`` (the proper prefixes of a start fragment, which the
    environment builds without scoring) are scored, uncounted, by the oracle's own scorer."""

    workers = 0  # everything is scored here, in the caller's process

    def __init__(self, oracle: Oracle, meter: Meter, free: Iterable[str] = ()):
        self.oracle, self.meter, self.free = oracle, meter, frozenset(free)

    @property
    def names(self) -> list[str]:
        return self.oracle.names

    def submit(self, mols: Sequence, keys: Sequence[str | None]) -> ReadyScores:
        """[N, K] objective values of ``mols`` (canonical SMILES ``keys``), NaN where RDKit
        rejects one; raises BudgetSpent right after the call that spends the budget."""
        out = np.full((len(mols), len(self.oracle.objectives)), np.nan)
        for i, (mol, key) in enumerate(zip(mols, keys)):
            if mol is None or not key:
                continue  # as Oracle.score: no value, no call
            if key in self.free:
                out[i] = self.oracle.scorer.score_mols([mol], [key])[0]
                continue
            before = self.oracle.calls
            out[i] = self.oracle.score_mol(mol, key)
            if self.oracle.calls > before and self.meter.step(0):
                raise BudgetSpent
        return ReadyScores(out)


def fragment_prefixes(grammar: Grammar, start_actions: Sequence[int]) -> set[str]:
    """Canonical SMILES of the molecules a start fragment passes through before it is
    complete (the complete fragment is scored, and counted, as the environment does)."""
    state, seen = grammar.new_state(), set()
    for a in list(start_actions)[:-1]:
        if grammar.apply(state, a) and state.smiles():
            seen.add(state.smiles())
    return seen


def target_returns(returns: np.ndarray, policy: Policy, direction: np.ndarray, args: Args
                   ) -> np.ndarray:
    """[K] the rollouts' return-to-go target: the ``target_quantile`` of the buffer's returns
    [N, K] per objective in its ``direction`` [K] (+1 higher is better, -1 lower is), plus
    ``target_boost`` return scales in that direction. An empty buffer starts from the model's
    training return range (its max, or min where lower is better)."""
    if len(returns):
        best = direction * np.nanquantile(direction * returns, args.target_quantile, axis=0)
    else:
        ranges = policy.return_range()
        best = np.array([float(ranges.get(name, {}).get("max" if d > 0 else "min", 0.0))
                         for name, d in zip(policy.names, direction)])
    return best + direction * args.target_boost * np.asarray(policy.spec.return_scale)


def _round_seed(seed: int, iteration: int) -> int:
    """The rollouts' seed of one round: independent streams per (run seed, round)."""
    return int(np.random.SeedSequence([seed, iteration]).generate_state(1)[0] & 0x7FFFFFFF)


# -- the loop ---------------------------------------------------------------------------------


def train(make_env: Callable[[], MolEditEnv], args: Args, seed: int, budget: Budget,
          progress: bool = False) -> TrainResult:
    """Fine-tune ``args.model`` online until the budget is spent; ``make_env`` builds an
    environment whose oracle counts and logs the run's calls (its start fragment, step limit
    and ring limits are the rollouts'). The model is trained in memory; the returned
    :class:`~dt.online.agents.TrainResult`'s ``save`` writes it as a checkpoint (:func:`save_model`;
    ``episode_returns``: each rollout's final score).

    Raises ValueError for bad ``args``, EnvError for a model or dataset that does not fit.
    """
    from dt.generate.config import GenerationConfig
    from dt.generate.rollout import rollout

    args.check()
    env = make_env()
    policy = check_env(args, env)
    oracle, model, spec = env.oracle, policy.model, policy.spec
    direction = np.where(oracle.weights < 0, -1.0, 1.0)  # [K] the better way per objective
    buffer = ReplayBuffer(args.buffer_size, args.distinct)
    if args.dataset:
        buffer.add(offline_episodes(args.dataset, policy, oracle.weights, args.buffer_size))
    meter = Meter(oracle, budget, progress, NAME)
    scorer = OracleScorer(oracle, meter, fragment_prefixes(policy.grammar, env.start_actions))
    result = TrainResult(NAME)
    n, fragment = args.rollouts_per_round, len(env.start_actions)
    rng = np.random.default_rng(seed)  # training windows
    iteration = 0
    with torch.random.fork_rng(devices=[]), one_thread(), closing(meter):
        torch.manual_seed(seed)  # dropout and return dropout, inside the fork
        opt = torch.optim.AdamW(model.parameters(), lr=args.learning_rate,
                                weight_decay=args.weight_decay)
        while True:
            # -- rollouts at a target above the best seen ------------------------------------
            target = target_returns(buffer.returns(), policy, direction, args)  # [K]
            # target_map off: the target is meant to lie beyond the best seen, where a map
            # (fitted on the offline weights, which this loop changes) would clip it
            cfg = GenerationConfig(temperature=args.temperature, guidance=args.guidance,
                                 max_steps=env.max_steps, batch_size=n,
                                 seed=_round_seed(seed, iteration), start=env.start,
                                 target_map=False)
            model.eval()  # no dropout while acting
            try:
                outs = rollout(policy, np.tile(target, (n, 1)), cfg, scorer)
            except BudgetSpent:
                break  # mid-round: these rollouts are not used
            # environment steps as MolEditEnv counts them: the start fragment is built in reset
            spent = meter.step(sum(r.steps - fragment for r in outs))
            # -- hindsight relabelling into the buffer ---------------------------------------
            relabelled = (relabel(policy.grammar, r, oracle.scorer, policy.objectives)
                          for r in outs)
            new = [ep for ep in relabelled if ep is not None]
            buffer.add(new)
            scores = [oracle.scalar(r.achieved) for r in outs]
            result.episode_returns += scores
            if spent:
                break
            # -- a few gradient steps on windows of the buffer -------------------------------
            model.train()
            losses = []
            for _ in range(args.updates_per_round if len(buffer) else 0):
                batch = buffer.sample(args.batch_size, spec, rng)
                loss = model(**batch).loss  # mean cross-entropy over the real steps
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), args.max_grad_norm)
                opt.step()
                losses.append(loss.item())
            result.history.append({
                "iteration": iteration, "env_steps": meter.env_steps,
                "oracle_calls": oracle.calls, "episodes": n, "relabelled": len(new),
                "mean_return": mean_or_nan(scores), "target": target.tolist(),
                "buffer": len(buffer), "loss": mean_or_nan(losses)})
            iteration += 1
    model.eval()
    result.env_steps, result.stopped_by = meter.env_steps, meter.stopped_by
    info = {"source": str(args.model), "objective": oracle.objectives.to_json(),
            "oracle_calls": oracle.calls, "rounds": iteration, "seed": seed,
            "dataset": args.dataset}
    result.save = lambda directory: save_model(model, Path(args.model), Path(directory), info)
    return result


def save_model(model, source: Path, directory: Path, info: dict) -> None:
    """Write the online fine-tuned ``model`` as a checkpoint at ``directory``, replaced as a
    whole: the files of the offline checkpoint ``source`` (its grammar, proxy, training
    molecules and card; not its checkpoint-N directories), the new weights and config, with
    ``info`` (the run) as ``metadata["online_fine_tuning"]`` and a line atop the card."""
    import shutil

    from dt.utils.files import write_dir_atomic

    def fill(tmp: Path) -> None:
        shutil.copytree(source, tmp, ignore=shutil.ignore_patterns("checkpoint-*"),
                        dirs_exist_ok=True)
        # the target map was fitted on the offline weights: it does not describe these
        sampling = {k: v for k, v in model.config.metadata.get("sampling", {}).items()
                    if k not in ("target_map", "target_map_mad")}
        model.config.metadata = {**model.config.metadata, "sampling": sampling,
                                 "online_fine_tuning": info}
        model.save_pretrained(tmp)
        card = tmp / "README.md"
        head = (f"# Fine-tuned online (molDT {info.get('method', NAME)})\n\nThe model "
                f"{info['source']}, fine-tuned online with {info['oracle_calls']} oracle calls "
                f"over {info['rounds']} rounds (seed {info['seed']}); `config.json` has the run "
                "under `metadata.online_fine_tuning`. The card below is the starting "
                "model's.\n\n")
        card.write_text(head + (card.read_text(encoding="utf-8") if card.is_file() else ""),
                        encoding="utf-8")

    write_dir_atomic(directory, fill)
