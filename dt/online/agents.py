"""Online agents on the edit MDP (``dt.online.env``) and what they share.

Five methods, one module each, all with the grammar's legal-action masks and counted against
an oracle budget (``online.py`` is the command): ``dt.online.reinforce`` (REINFORCE with a learned
baseline) and ``dt.online.a2c`` (advantage actor-critic with an entropy bonus), short torch modules in
the style of cleanrl, ``dt.online.ppo`` (sb3-contrib's MaskablePPO), ``dt.online.reinvent`` (REINVENT: a
chemistry prior fine-tuned by its augmented likelihood) and ``dt.online.odt`` (dt-online: online
fine-tuning of a trained Decision Transformer). The last two bring their own transformer and
share only the budget, meter and result record below. Each has an ``Args`` dataclass and a
``train(make_env, args, seed, budget, progress)`` function returning a :class:`TrainResult`;
:data:`METHODS` names them.

What they share lives here: the masked actor-critic MLP, running normalisers, the budget
(oracle calls, with a cap on environment steps) and its progress bar, and the result record.

The networks see the raw state features of ``dt.online.env`` through a running mean/std normaliser
updated at every step (as Gymnasium's ``NormalizeObservation`` does); the observation each
action was sampled from is stored normalised, so a gradient is always taken on the inputs
the policy acted on. Illegal actions get a logit of -1e9 (probability 0; an entropy over the
legal actions only). Training runs on one torch thread (:func:`one_thread`). Randomness
comes from a ``torch.Generator`` seeded by the run's seed and network weights are initialised
under a forked global RNG, so that REINFORCE and A2C change no global state (PPO is seeded by
SB3, which seeds the global RNGs) and the same seed gives the same run on a machine, whatever
its core count.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical
from tqdm.auto import tqdm

from dt.utils.cli import bar_options
from dt.online.settings import check_common  # noqa: F401 (the methods import it here)
from dt.utils.settings import arg  # noqa: F401
from dt.online.env import EnvError, MolEditEnv, Oracle
from dt.online.methods import METHODS, method_module  # noqa: F401 (the methods by name)

MASKED_LOGIT = -1e9  # an illegal action's logit: exp() underflows to exactly 0 in float32


class RunningMeanStd:
    """Running mean and variance of batches of vectors [N, *shape] (Chan et al.'s parallel
    update, float64); :meth:`normalize` gives (x - mean) / std clipped to +-``clip``."""

    def __init__(self, shape: tuple[int, ...] = (), clip: float = 10.0):
        self.mean = np.zeros(shape)
        self.var = np.ones(shape)
        self.count = 1e-4  # a tiny prior weight: the first batch sets the statistics
        self.clip = clip

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, dtype=np.float64)
        b_mean, b_var, b_count = x.mean(0), x.var(0), len(x)
        delta = b_mean - self.mean
        total = self.count + b_count
        self.mean = self.mean + delta * b_count / total
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / total
        self.var = m2 / total
        self.count = total

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.var + 1e-8)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """float32 [N, *shape]."""
        return np.clip((x - self.mean) / self.std, -self.clip, self.clip).astype(np.float32)


def _layer(n_in: int, n_out: int, std: float) -> nn.Linear:
    """An orthogonally initialised linear layer (cleanrl's ``layer_init``)."""
    lin = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(lin.weight, std)
    nn.init.zeros_(lin.bias)
    return lin


class ActorCritic(nn.Module):
    """Two tanh MLPs over the normalised state features: an actor [B, D] -> logits [B, A] and a
    critic [B, D] -> value [B] (in units of the running return scale, see the agents)."""

    def __init__(self, obs_dim: int, num_actions: int, hidden: int):
        super().__init__()
        self.actor = nn.Sequential(_layer(obs_dim, hidden, math.sqrt(2)), nn.Tanh(),
                                   _layer(hidden, hidden, math.sqrt(2)), nn.Tanh(),
                                   _layer(hidden, num_actions, 0.01))  # near-uniform at first
        self.critic = nn.Sequential(_layer(obs_dim, hidden, math.sqrt(2)), nn.Tanh(),
                                    _layer(hidden, hidden, math.sqrt(2)), nn.Tanh(),
                                    _layer(hidden, 1, 1.0))

    def dist(self, x: torch.Tensor, mask: torch.Tensor) -> Categorical:
        """The masked action distribution of observations x [B, D] with legal mask [B, A]."""
        return Categorical(logits=self.actor(x).masked_fill(~mask, MASKED_LOGIT))

    def value(self, x: torch.Tensor) -> torch.Tensor:
        """[B] values of observations x [B, D]."""
        return self.critic(x).squeeze(-1)


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Run the block with one torch thread (restored after): the networks are small and see a
    few rows at a time, so more threads only spin-wait against RDKit for the cores, and one
    thread keeps a seed's run the same whatever the machine's core count."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def build_network(obs_dim: int, num_actions: int, hidden: int, seed: int) -> ActorCritic:
    """An :class:`ActorCritic` initialised from ``seed`` without touching the global RNG (on
    one thread: the orthogonal initialisation's QR may round differently on several)."""
    with torch.random.fork_rng(devices=[]), one_thread():
        torch.manual_seed(seed)
        return ActorCritic(obs_dim, num_actions, hidden)


def sample(dist: Categorical, gen: torch.Generator) -> torch.Tensor:
    """[B] actions drawn from ``dist`` with the run's generator."""
    return torch.multinomial(dist.probs, 1, generator=gen).squeeze(-1)


def make_envs(make_env: Callable[[], MolEditEnv], n: int) -> tuple[list[MolEditEnv], Oracle]:
    """``n`` environments from ``make_env`` and the one oracle they share.

    Raises EnvError when they do not share one (the budget counts one run's oracle calls) or
    their observation is not the feature vector (``observation="box"``).
    """
    envs = [make_env() for _ in range(n)]
    oracle = envs[0].oracle
    if any(e.oracle is not oracle for e in envs):
        raise EnvError("make_env must build environments that share one Oracle")
    if envs[0].observation_mode != "box":
        raise EnvError("the agents read the feature vector: use observation='box'")
    return envs, oracle


@dataclass
class Budget:
    """When a run stops: at ``oracle_calls`` distinct molecules scored, or after
    ``env_steps`` environment steps (None: no cap), whichever comes first."""

    oracle_calls: int
    env_steps: int | None = None

    def spent(self, calls: int, steps: int) -> bool:
        return calls >= self.oracle_calls or (self.env_steps is not None
                                              and steps >= self.env_steps)


class Meter:
    """Counts environment steps against a :class:`Budget`, with a tqdm bar over oracle calls
    (its postfix: the best scalar score so far)."""

    def __init__(self, oracle: Oracle, budget: Budget, progress: bool, desc: str):
        self.oracle, self.budget = oracle, budget
        self.env_steps = 0
        self.best = -math.inf
        self._seen = 0  # oracle log entries already looked at for `best`
        self.bar = tqdm(total=budget.oracle_calls, desc=desc, unit="call", disable=not progress,
                        **bar_options())

    def step(self, n: int = 1) -> bool:
        """Count ``n`` environment steps; True once the budget is spent."""
        self.env_steps += n
        calls = self.oracle.calls
        if calls > self._seen:
            new = [c.score for c in self.oracle.log[self._seen:calls] if c.score == c.score]
            if new:
                self.best = max(self.best, max(new))
            self.bar.update(min(calls, self.budget.oracle_calls) - min(self._seen,
                                                                      self.budget.oracle_calls))
            self.bar.set_postfix(best=f"{self.best:.4g}", refresh=False)
            self._seen = calls
        return self.budget.spent(calls, self.env_steps)

    @property
    def stopped_by(self) -> str:
        return ("oracle budget" if self.oracle.calls >= self.budget.oracle_calls
                else "environment-step cap")

    def close(self) -> None:
        self.bar.close()


@dataclass
class TrainResult:
    """What a training run did. ``history``: one dict per update (iteration, env_steps,
    oracle_calls, episodes finished in it, their mean_return, and the losses);
    ``episode_returns``: the return of every finished episode, in the order they ended."""

    method: str
    history: list[dict] = field(default_factory=list)
    episode_returns: list[float] = field(default_factory=list)
    env_steps: int = 0
    stopped_by: str = ""
    save: Callable[[Path], None] | None = None
    """Writes the trained policy as a directory that outlives the run (dt-online: a molDT
    checkpoint ``generate.py`` reads); None for a method whose policy is not kept."""


def mean_or_nan(x: list[float]) -> float:
    return float(np.mean(x)) if len(x) else float("nan")


def actor_critic_update(net: ActorCritic, opt: torch.optim.Optimizer, x: torch.Tensor,
                        m: torch.Tensor, a: torch.Tensor, g: torch.Tensor,
                        ret_rms: RunningMeanStd, args: Any) -> dict[str, float]:
    """One policy-gradient step with a learned baseline (REINFORCE and A2C alike): states x
    [S, D] (normalised), masks m [S, A], actions a [S], returns g [S] (raw units: Monte-Carlo
    for REINFORCE, n-step for A2C). The critic predicts g / scale, the running sd of the
    returns, so that objectives of any size train alike. ``args`` gives ent_coef, vf_coef,
    norm_adv and max_grad_norm. Returns the losses, for the log."""
    ret_rms.update(g.numpy())
    scale = float(ret_rms.std)
    dist = net.dist(x, m)
    logp, entropy = dist.log_prob(a), dist.entropy()  # [S], [S]
    v = net.value(x)  # [S], in units of `scale`
    adv = g - v.detach() * scale
    if args.norm_adv and len(adv) > 1:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg_loss = -(adv * logp).mean()
    v_loss = ((v - g / scale) ** 2).mean()
    loss = pg_loss - args.ent_coef * entropy.mean() + args.vf_coef * v_loss
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), args.max_grad_norm)
    opt.step()
    return {"policy_loss": pg_loss.item(), "value_loss": v_loss.item(),
            "entropy": entropy.mean().item()}


@dataclass
class ActorCriticRun:
    """What REINFORCE and A2C set up alike, by name: ``num_envs`` environments sharing one
    oracle, the seeded network and its Adam optimizer, the sampling generator, running
    normalisers of states and returns, the budget meter and the result record."""

    envs: list[MolEditEnv]
    oracle: Oracle
    net: ActorCritic
    opt: torch.optim.Optimizer
    gen: torch.Generator
    obs_rms: RunningMeanStd
    ret_rms: RunningMeanStd
    meter: Meter
    result: TrainResult


def start_run(make_env: Callable[[], MolEditEnv], args: Any, seed: int, budget: Budget,
              progress: bool, name: str) -> ActorCriticRun:
    """Set up an actor-critic run (``args.num_envs``, ``args.hidden_size``,
    ``args.learning_rate``) seeded by ``seed``."""
    envs, oracle = make_envs(make_env, args.num_envs)
    obs_dim, n_actions = envs[0].observation_space.shape[0], int(envs[0].action_space.n)
    net = build_network(obs_dim, n_actions, args.hidden_size, seed)
    return ActorCriticRun(envs=envs, oracle=oracle, net=net,
                          opt=torch.optim.Adam(net.parameters(), lr=args.learning_rate),
                          gen=torch.Generator().manual_seed(seed),
                          obs_rms=RunningMeanStd((obs_dim,)), ret_rms=RunningMeanStd(()),
                          meter=Meter(oracle, budget, progress, name), result=TrainResult(name))
