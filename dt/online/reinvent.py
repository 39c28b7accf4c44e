"""REINVENT: reinforcement learning from a chemistry prior (Olivecrona et al. 2017, "Molecular
de-novo design through deep reinforcement learning", the form that PMO, Gao et al. 2022,
benchmarks), in the style of cleanrl: one dataclass of arguments, one training loop.

The agent is a copy of a return-free molDT prior (``--prior``, default ``priors/moses``), the
prior itself stays frozen beside it. Each round:

1. **Sampling.** ``batch_size`` complete molecules from the agent (``dt.generate.rollout``: the
   grammar's masks, temperature 1). A prior reads no objective, so no intermediate state is
   scored: **each finished molecule is one oracle call** (when it is new to the run), as for
   random search, where the environment's agents pay one call per new partial molecule. A
   rollout cut at the step limit is scored, and trained on, as it stands.
2. **The augmented likelihood.** For each molecule x with score S(x) (the environment's scalar
   reward of the final molecule, ``Oracle.scalar``; NaN counts as 0): log P_aug(x) =
   log P_prior(x) + sigma S(x), and the loss is the mean of (log P_aug(x) - log P_agent(x))^2
   over the batch's distinct molecules, plus Olivecrona's penalty on likely sequences,
   ``likelihood_penalty`` times the mean of -1 / log P_agent(x) (it grows as a sequence's
   likelihood nears 1: against collapse onto a few molecules).
   The agent moves towards molecules the prior finds likely *and* the objective rewards, so it
   keeps the prior's chemistry instead of collapsing onto whatever the score exploits; sigma
   sets the trade. Likelihoods are sums of the masked log-probabilities of the steps the
   policy chose (a start fragment's forced steps left out), the whole sequence in one causal
   forward (a prior's context holds its longest rollout).
3. **Experience replay.** The ``memory_size`` best distinct molecules so far are kept; once
   it holds more than ``replay``, that many of them, drawn without replacement with
   probability proportional to their score (shifted to be positive), join each round's loss
   (PMO's REINVENT replays 24).

The defaults are PMO's tuned REINVENT settings (batch 64, sigma 500, learning rate 5e-4,
replay 24, penalty 5e3), for scores in [0, 1] (QED, desirabilities, similarities). For an unbounded score
(penalised logP, molecular weight) scale sigma down by the score's range, or the squared loss
is dominated by sigma S(x).

Training runs on one torch thread (``dt.online.agents.one_thread``) with dropout off; the rollouts
draw from a generator seeded per round from the run's seed and the replay from a seeded NumPy
generator: the same seed gives the same run on a machine, and no global RNG state changes.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from dt.online.agents import Budget, Meter, TrainResult, mean_or_nan, one_thread
from dt.online.env import DEFAULT_GRAMMAR_SOURCE, EnvError, MolEditEnv

if TYPE_CHECKING:  # dt.generate.policy loads transformers: imported where used (see dt/online/odt.py)
    from dt.generate.policy import Policy

NAME = "reinvent"
# dt.train.prior.DEFAULT_PRIOR, through the environment's copy of it (importing dt.train.prior
# here would load transformers before online.py parses a flag).
DEFAULT_PRIOR = DEFAULT_GRAMMAR_SOURCE


from dt.online.settings import ReinventArgs as Args  # noqa: E402  (online.py --help reads it before torch)


def grammar_source(args: Args) -> str:
    """Where ``online.py`` reads the environment's grammar when --grammar is not given: the
    prior's (the agent acts in its action ids)."""
    return args.prior


def check_env(args: Args, env: MolEditEnv) -> Policy:
    """The prior of ``args.prior``, loaded and checked against the environment; returns it.

    Raises EnvError (one line) when the checkpoint cannot be read, is return-conditioned (not
    a prior), reads other state features, or when the environment's grammar is not its own.
    """
    from dt.generate.policy import Policy, SamplingError

    try:
        policy = Policy.load(args.prior)
    except SamplingError as err:
        raise EnvError(str(err)) from None
    if policy.conditional:
        raise EnvError(f"--prior {args.prior} is a return-conditioned model: REINVENT starts "
                       "from a return-free prior (train.py on an --objective none dataset)")
    if env.grammar.to_json() != policy.grammar.to_json():
        raise EnvError("the environment's grammar is not the prior's: leave --grammar out "
                       "with --method reinvent (it acts in its prior's grammar)")
    from dt.mdp.features import feature_names
    if policy.metadata["features"].get("names") != feature_names([]):
        raise EnvError(f"the prior {args.prior} reads other state features than this molDT "
                       "computes (retrain it with this molDT)")
    return policy


# -- likelihoods --------------------------------------------------------------------------------


@dataclass
class Sample:
    """One sampled molecule as the loss needs it: actions [T], normalised state features
    [T, D], legal-action masks [T, A] and the steps the policy chose [T] (bool), its score
    and its log-likelihood under the frozen prior."""

    actions: np.ndarray
    states: np.ndarray
    legal: np.ndarray
    chosen: np.ndarray
    score: float
    prior_ll: float = 0.0


def replay_actions(policy: Policy, actions: Sequence[int], fragment: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Replay a rollout's ``actions`` (ended by STOP or cut at the step limit) through the
    prior's grammar: the normalised state features [T, D] the model read (computed as
    ``dt.generate.rollout`` does, for a prior's K = 0 objectives), the legal masks [T, A] it sampled
    under and the chosen steps [T] (``dt.online.buffer.legal_masks``)."""
    from dt.mdp.features import chem_features, state_features
    from dt.online.buffer import legal_masks

    grammar, none = policy.grammar, np.zeros(0)
    state = grammar.new_state()
    chem = chem_features(state, none)
    feats = []
    for a in actions:
        feats.append(state_features(state, chem))
        if grammar.apply(state, int(a)):  # the features change only with the molecule
            chem = chem_features(state, none)
    legal, chosen = legal_masks(grammar, actions, fragment)
    return policy.spec.normalize_states(np.stack(feats)), legal, chosen


def sequence_logliks(model, seqs: Sequence[Sample]) -> torch.Tensor:
    """[N] the log-likelihood of each sequence under ``model`` (a return-free DT): the sum over
    its chosen steps of log softmax(logits masked to the legal actions)[action], every
    sequence in one right-padded causal forward. Differentiable in the model's parameters."""
    n, t = len(seqs), max(len(s.actions) for s in seqs)
    d, a = seqs[0].states.shape[1], seqs[0].legal.shape[1]
    states = torch.zeros(n, t, d)
    actions = torch.zeros(n, t, dtype=torch.long)
    attention = torch.zeros(n, t, dtype=torch.long)
    legal = torch.ones(n, t, a, dtype=torch.bool)  # padding: any row, weight 0
    chosen = torch.zeros(n, t, dtype=torch.bool)
    for i, s in enumerate(seqs):
        k = len(s.actions)
        states[i, :k] = torch.from_numpy(np.asarray(s.states, dtype=np.float32))
        actions[i, :k] = torch.from_numpy(np.asarray(s.actions, dtype=np.int64))
        attention[i, :k] = 1
        legal[i, :k] = torch.from_numpy(s.legal)
        chosen[i, :k] = torch.from_numpy(s.chosen)
    timesteps = torch.arange(t).expand(n, t)
    logits = model(returns_to_go=None, states=states, actions=actions, timesteps=timesteps,
                   attention_mask=attention).logits  # [N, T, A]
    logp = logits.float().masked_fill(~legal, float("-inf")).log_softmax(-1)
    step = logp.gather(2, actions[..., None])[..., 0]  # [N, T]
    return torch.where(chosen, step, torch.zeros_like(step)).sum(1)


class Memory:
    """The ``size`` best distinct molecules seen (by score; ties keep the earlier one)."""

    def __init__(self, size: int):
        self.size = size
        self.items: dict[str, Sample] = {}

    def __len__(self) -> int:
        return len(self.items)

    def add(self, smiles: Sequence[str], seqs: Sequence[Sample]) -> None:
        for smi, s in zip(smiles, seqs):
            self.items.setdefault(smi, s)
        if len(self.items) > self.size:
            best = sorted(self.items.items(), key=lambda kv: -kv[1].score)[:self.size]
            self.items = dict(best)

    def sample(self, n: int, rng: np.random.Generator) -> list[Sample]:
        """``n`` molecules drawn without replacement with probability proportional to their
        score shifted to be positive (score - min + 1e-10, PMO's draw for scores >= 0); none
        while the memory holds ``n`` or fewer."""
        items = list(self.items.values())
        if len(items) <= n or n == 0:
            return []
        score = np.array([s.score for s in items], dtype=np.float64)
        p = score - score.min() + 1e-10
        return [items[i] for i in sorted(rng.choice(len(items), n, replace=False, p=p / p.sum()))]


# -- the loop ---------------------------------------------------------------------------------


def train(make_env: Callable[[], MolEditEnv], args: Args, seed: int, budget: Budget,
          progress: bool = False) -> TrainResult:
    """Train the agent until the budget is spent; ``make_env`` builds an environment whose
    oracle counts and logs the run's calls (its start fragment, step limit and ring limits are
    the rollouts'). The returned :class:`~dt.online.agents.TrainResult`'s ``save`` writes the agent as
    a molDT checkpoint (``generate.py --model`` samples it); ``episode_returns``: each sampled
    molecule's score.

    Raises ValueError for bad ``args``, EnvError for a prior that does not fit.
    """
    from dt.chem.molecules import quiet_rdkit, to_mol
    from dt.online.odt import _round_seed, save_model
    from dt.generate.config import GenerationConfig
    from dt.generate.rollout import rollout
    from dt.mdp.scorer import Scorer

    args.check()
    env = make_env()
    policy = check_env(args, env)
    oracle, agent = env.oracle, policy.model
    prior = copy.deepcopy(agent).eval().requires_grad_(False)
    meter = Meter(oracle, budget, progress, NAME)
    result = TrainResult(NAME)
    memory = Memory(args.memory_size)
    rng = np.random.default_rng(seed)  # the replay's draws
    fragment = len(env.start_actions)
    no_objective = Scorer(policy.objectives)  # a prior scores nothing while it samples
    iteration = 0
    with one_thread(), closing(meter), quiet_rdkit():
        agent.eval()  # no dropout: the likelihoods are those of the policy that samples
        opt = torch.optim.Adam(agent.parameters(), lr=args.learning_rate)
        spent = False
        while not spent:
            # -- sample a batch of complete molecules from the agent -------------------------
            cfg = GenerationConfig(temperature=1.0, max_steps=env.max_steps,
                                 batch_size=args.batch_size, seed=_round_seed(seed, iteration),
                                 start=env.start)
            with torch.no_grad():
                outs = rollout(policy, np.zeros((args.batch_size, 0)), cfg, no_objective)
            # -- score the final molecules: one oracle call per new one ----------------------
            smiles, seqs, scores = [], [], []
            for r in outs:
                # r.smiles is the grammar state's canonical SMILES, the oracle's key as in
                # MolEditEnv; empty for a molecule RDKit rejects (no call, score NaN)
                mol = to_mol(r.smiles) if r.smiles else None
                score = oracle.scalar(oracle.score_mol(mol, r.smiles or None))
                scores.append(score)
                if meter.step(0):
                    spent = True  # the budget ends mid-batch: that batch is not trained on
                    break
                if mol is None or r.smiles in smiles:
                    continue  # nothing to fit, or a duplicate: each molecule once per round
                states, legal, chosen = replay_actions(policy, r.actions, fragment)
                smiles.append(r.smiles)
                seqs.append(Sample(np.asarray(r.actions), states, legal, chosen,
                                   score if score == score else 0.0))
            meter.step(sum(r.steps - fragment for r in outs))  # as MolEditEnv counts steps
            spent = spent or meter.budget.spent(oracle.calls, meter.env_steps)
            result.episode_returns += scores
            if spent:
                break
            if not seqs:  # nothing RDKit could read: sample the next round
                iteration += 1
                continue
            # -- fit log P_agent to log P_prior + sigma S, with replay -----------------------
            with torch.no_grad():
                prior_ll = sequence_logliks(prior, seqs)
            for s, ll in zip(seqs, prior_ll.tolist()):
                s.prior_ll = ll
            batch = seqs + memory.sample(args.replay, rng)
            memory.add(smiles, seqs)
            target = torch.tensor([s.prior_ll + args.sigma * s.score for s in batch])
            agent_ll = sequence_logliks(agent, batch)
            loss = ((target - agent_ll) ** 2).mean()
            if args.likelihood_penalty:  # -1 / log P grows as P nears 1 (log P < 0)
                loss = loss + args.likelihood_penalty * (-1.0 / agent_ll.clamp(max=-1e-6)).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            result.history.append({
                "iteration": iteration, "env_steps": meter.env_steps,
                "oracle_calls": oracle.calls, "episodes": len(outs),
                "mean_return": mean_or_nan([s for s in scores if s == s]),
                "loss": loss.item(), "agent_loglik": float(agent_ll[:len(seqs)].detach().mean()),
                "prior_loglik": float(prior_ll.mean()), "memory": len(memory)})
            iteration += 1
    result.env_steps, result.stopped_by = meter.env_steps, meter.stopped_by
    info = {"method": NAME, "source": str(args.prior),
            "objective": oracle.objectives.to_json(), "oracle_calls": oracle.calls,
            "rounds": iteration, "seed": seed, "sigma": args.sigma}
    result.save = lambda directory: save_model(agent, Path(args.prior), Path(directory), info)
    return result
