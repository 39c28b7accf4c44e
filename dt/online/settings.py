"""The online methods' settings (``online.py --method M``'s flags): one ``Args`` dataclass per
method, each algorithm module's ``Args``.

Imports only the standard library and ``dt.utils.settings``, so that ``online.py --method M
--help`` answers before torch, Gymnasium and stable-baselines3 load; the algorithms
themselves stay one file each (``dt.online.reinforce``, ``a2c``, ``ppo``, ``reinvent``,
``odt``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dt.utils.settings import arg

# The return-free prior REINVENT starts from: dt.train.prior.DEFAULT_PRIOR (a test checks
# they agree), named here without importing dt.train.prior (torch, transformers).
DEFAULT_PRIOR = Path(__file__).resolve().parents[2] / "priors" / "moses"


def check_common(a: Any) -> None:
    """ValueError (one line) for the settings every actor-critic method has (learning_rate,
    num_envs, hidden_size, gamma, ent_coef, vf_coef, max_grad_norm) outside their meaning."""
    if not (a.learning_rate > 0 and math.isfinite(a.learning_rate)):
        raise ValueError(f"--learning_rate must be a positive number, got {a.learning_rate}")
    if a.num_envs < 1 or a.hidden_size < 1:
        raise ValueError("--num_envs and --hidden_size must be at least 1")
    if not 0 < a.gamma <= 1:
        raise ValueError(f"--gamma must lie in (0, 1], got {a.gamma}")
    if a.ent_coef < 0 or a.vf_coef < 0 or not a.max_grad_norm > 0:
        raise ValueError("--ent_coef and --vf_coef must be >= 0, --max_grad_norm > 0")


@dataclass
class ReinforceArgs:
    """REINFORCE's settings (each is also an ``online.py --method reinforce`` flag)."""

    learning_rate: float = arg(1e-3, "Adam learning rate of the policy and the baseline.")
    num_envs: int = arg(16, "Episodes per update, run in lockstep in as many environments.")
    hidden_size: int = arg(64, "Width of the two hidden layers of the policy and the baseline.")
    gamma: float = arg(1.0, "Discount. 1 keeps the telescoping sum: the return from s_t is "
                       "the objective still to gain.")
    ent_coef: float = arg(0.0, "Weight of an entropy bonus over the legal actions (0: plain "
                          "REINFORCE).")
    vf_coef: float = arg(0.5, "Weight of the baseline's squared error in the loss.")
    norm_adv: bool = arg(True, "Normalise the advantages G_t - V(s_t) over each batch.")
    max_grad_norm: float = arg(0.5, "Gradient-norm clip.")

    def check(self) -> None:
        """ValueError (one line) for a setting outside its meaning."""
        check_common(self)


@dataclass
class A2CArgs:
    """A2C's settings (each is also an ``online.py --method a2c`` flag)."""

    learning_rate: float = arg(1e-3, "Adam learning rate of the policy and the critic.")
    num_envs: int = arg(8, "Environments stepped together.")
    n_steps: int = arg(8, "Steps per environment between updates (the n of the n-step "
                       "returns); an update sees num_envs x n_steps transitions.")
    hidden_size: int = arg(64, "Width of the two hidden layers of the policy and the critic.")
    gamma: float = arg(1.0, "Discount. 1 keeps the telescoping sum: the return from s_t is "
                       "the objective still to gain.")
    ent_coef: float = arg(0.01, "Weight of the entropy bonus (over the legal actions).")
    vf_coef: float = arg(0.5, "Weight of the critic's squared error in the loss.")
    norm_adv: bool = arg(True, "Normalise the advantages over each update's transitions.")
    max_grad_norm: float = arg(0.5, "Gradient-norm clip.")

    def check(self) -> None:
        """ValueError (one line) for a setting outside its meaning."""
        check_common(self)
        if self.n_steps < 1:
            raise ValueError(f"--n_steps must be at least 1, got {self.n_steps}")


@dataclass
class PPOArgs:
    """PPO's settings (each is also an ``online.py --method ppo`` flag)."""

    learning_rate: float = arg(3e-4, "Adam learning rate.")
    num_envs: int = arg(4, "Environments stepped together (SB3 DummyVecEnv).")
    n_steps: int = arg(128, "Steps per environment per rollout; a rollout is num_envs x "
                       "n_steps transitions.")
    batch_size: int = arg(64, "Minibatch size of the PPO epochs.")
    n_epochs: int = arg(4, "Passes over each rollout.")
    hidden_size: int = arg(64, "Width of the two hidden layers of the policy and value nets.")
    gamma: float = arg(1.0, "Discount. 1 keeps the telescoping sum: the return from s_t is "
                       "the objective still to gain.")
    gae_lambda: float = arg(0.95, "GAE lambda.")
    clip_range: float = arg(0.2, "PPO's clipping range.")
    ent_coef: float = arg(0.01, "Weight of the entropy bonus (over the legal actions).")
    vf_coef: float = arg(0.5, "Weight of the value loss.")
    max_grad_norm: float = arg(0.5, "Gradient-norm clip.")
    normalize: bool = arg(True, "VecNormalize: running normalisation of observations and of "
                          "rewards (by the running std of the returns).")

    def check(self) -> None:
        """ValueError (one line) for a setting outside its meaning."""
        check_common(self)
        if self.n_steps < 1 or self.batch_size < 1 or self.n_epochs < 1:
            raise ValueError("--n_steps, --batch_size and --n_epochs must be at least 1")
        if self.num_envs * self.n_steps < 2:
            raise ValueError("a rollout needs at least 2 transitions (num_envs x n_steps)")
        if not 0 <= self.gae_lambda <= 1 or not self.clip_range > 0:
            raise ValueError("--gae_lambda must lie in [0, 1] and --clip_range be > 0")


@dataclass
class ReinventArgs:
    """REINVENT's settings (each is also an ``online.py --method reinvent`` flag)."""

    prior: str = arg(str(DEFAULT_PRIOR), "A return-free molDT prior: the agent starts as it "
                     "and is held to it (default: the shipped priors/moses).")
    batch_size: int = arg(64, "Molecules sampled per round (PMO's REINVENT: 64).")
    sigma: float = arg(500.0, "Weight of the score in the augmented log-likelihood, log "
                       "P_prior + sigma S (PMO's tuned REINVENT: 500, for scores in [0, 1]).")
    learning_rate: float = arg(5e-4, "Adam learning rate of the agent (PMO's: 5e-4).")
    replay: int = arg(24, "Molecules from the memory of the best ones added to each round's "
                      "loss (0: no experience replay).")
    memory_size: int = arg(100, "Best distinct molecules the replay memory keeps.")
    likelihood_penalty: float = arg(5e3, "Weight of Olivecrona's penalty on likely sequences, "
                                    "the mean of -1 / log P_agent (0: off).")

    def check(self) -> None:
        """ValueError (one line) for a setting outside its meaning (the prior itself is read
        and checked by :func:`check_env`)."""
        if self.batch_size < 1 or self.memory_size < 1:
            raise ValueError("--batch_size and --memory_size must be at least 1")
        if self.replay < 0:
            raise ValueError(f"--replay must be >= 0, got {self.replay}")
        if not (self.likelihood_penalty >= 0 and math.isfinite(self.likelihood_penalty)):
            raise ValueError(f"--likelihood_penalty must be >= 0, got {self.likelihood_penalty}")
        if not (self.sigma > 0 and math.isfinite(self.sigma)):
            raise ValueError(f"--sigma must be a positive number, got {self.sigma}")
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise ValueError(f"--learning_rate must be a positive number, got "
                             f"{self.learning_rate}")


@dataclass
class ODTArgs:
    """The online fine-tuning's settings (each is also an ``online.py --method dt-online``
    flag)."""

    model: str | None = arg(None, "A trained molDT checkpoint directory to start from "
                            "(required), e.g. runs/default; --objective must be its objective.")
    dataset: str | None = arg(None, "The model's training dataset: seeds the replay buffer "
                              "with its buffer_size best training episodes (default: none, the "
                              "buffer holds the online episodes only).")
    buffer_size: int = arg(1000, "Trajectories the replay buffer keeps: the most recent ones "
                           "(first in, first out, as ODT).")
    distinct: bool = arg(True, "Keep each trajectory once in the buffer: a rollout that "
                         "repeats one moves it to the newest end instead of adding a copy, so "
                         "that the molecules the policy keeps remaking do not crowd the buffer "
                         "and feed its collapse (false: every rollout is added, as ODT).")
    rollouts_per_round: int = arg(8, "Rollouts per round, run together with one target.")
    updates_per_round: int = arg(4, "Gradient steps after each round's rollouts (0: no "
                                 "fine-tuning, the offline model sampled at the ODT targets).")
    batch_size: int = arg(32, "Windows per gradient step, drawn uniformly from the buffer.")
    learning_rate: float = arg(3e-5, "AdamW learning rate of the fine-tuning (default 3e-5, a "
                               "twentieth of the offline peak: at ODT's 1e-4, runs/default "
                               "without --dataset kept remaking its few best molecules after "
                               "about 2,000 QED oracle calls).")
    weight_decay: float = arg(5e-4, "AdamW weight decay (ODT's).")
    max_grad_norm: float = arg(0.25, "Gradient-norm clip (ODT's).")
    target_quantile: float = arg(1.0, "The rollouts' target starts from this quantile of the "
                                 "buffer's returns per objective, in the objective's direction "
                                 "(1: the best; with an empty buffer, the model's training "
                                 "return range gives it).")
    target_boost: float = arg(0.5, "Return scales (the sd of the model's training returns, "
                              "its SequenceSpec.return_scale) added to that quantile in the "
                              "better direction: the target lies above the best seen.")
    temperature: float | None = arg(None, "Sampling temperature (default: the model's "
                                    "calibrated one).")
    guidance: float | None = arg(None, "Classifier-free guidance weight (default: the model's "
                                 "calibrated one, else off).")

    def check(self) -> None:
        """ValueError (one line) for a setting outside its meaning or a missing --model (the
        checkpoint itself is read and checked by :func:`check_env`)."""
        if not self.model:
            raise ValueError("--method dt-online fine-tunes a trained model: pass --model DIR "
                             "(a molDT checkpoint, e.g. runs/default)")
        path = Path(self.model)
        if not path.is_dir():
            raise ValueError(f"--model {path}: no such directory")
        if not (path / "config.json").is_file():
            raise ValueError(f"--model {path} is not a molDT checkpoint (no config.json)")
        if min(self.buffer_size, self.rollouts_per_round, self.batch_size) < 1:
            raise ValueError("--buffer_size, --rollouts_per_round and --batch_size must be at "
                             "least 1")
        if self.updates_per_round < 0:
            raise ValueError(f"--updates_per_round must be at least 0, got "
                             f"{self.updates_per_round}")
        if not (self.learning_rate > 0 and math.isfinite(self.learning_rate)):
            raise ValueError(f"--learning_rate must be a positive number, got "
                             f"{self.learning_rate}")
        if not self.weight_decay >= 0 or not self.max_grad_norm > 0:
            raise ValueError("--weight_decay must be >= 0 and --max_grad_norm > 0")
        if not 0 <= self.target_quantile <= 1 or not math.isfinite(self.target_boost):
            raise ValueError("--target_quantile must lie in [0, 1] and --target_boost be a "
                             "finite number")
        if self.temperature is not None and not (self.temperature > 0
                                                 and math.isfinite(self.temperature)):
            raise ValueError(f"--temperature must be a positive number, got {self.temperature}")
        if self.guidance is not None and not math.isfinite(self.guidance):
            raise ValueError(f"--guidance must be a finite number, got {self.guidance}")
