"""PPO with invalid-action masking: sb3-contrib's ``MaskablePPO`` on the edit environment.

Nothing of PPO is written here: this module builds the vector environment (``num_envs``
environments sharing one oracle, each under SB3's ``Monitor`` for episode returns, and
optionally ``VecNormalize`` for running observation and reward normalisation), maps the
settings onto ``MaskablePPO`` (which reads the masks through ``env.action_masks()``), and stops
learning through a callback once the budget is spent. The budget is checked after each vector
step, so a run may score up to ``num_envs - 1`` molecules beyond it (``online.py`` reports the
first ``budget`` oracle calls only). Seeding is SB3's (``seed=``: Python, NumPy and torch's
global RNGs, the action space) plus the environments' seeded first reset.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

from torch import nn

from dt.online.agents import (Budget, Meter, TrainResult, make_envs, mean_or_nan,
                       one_thread)
from dt.online.env import MolEditEnv


from dt.online.settings import PPOArgs as Args  # noqa: E402  (online.py --help reads it before torch)


def train(make_env: Callable[[], MolEditEnv], args: Args, seed: int, budget: Budget,
          progress: bool = False) -> TrainResult:
    """Train MaskablePPO until the budget is spent; ``make_env`` builds environments sharing
    one oracle (its log holds every molecule scored). Returns the run's :class:`TrainResult`
    (``history``: one entry per rollout).

    Raises ValueError for bad ``args``, EnvError for environments that do not fit.
    """
    from sb3_contrib import MaskablePPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    args.check()
    envs, oracle = make_envs(make_env, args.num_envs)
    venv = DummyVecEnv([lambda e=e: Monitor(e) for e in envs])
    if args.normalize:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=args.gamma,
                            clip_obs=10.0)
    venv.seed(seed)  # environment i's first reset gets seed + i
    meter = Meter(oracle, budget, progress, "ppo")
    result = TrainResult("ppo")
    rollout = len(envs) * args.n_steps
    # SB3 warns when the minibatch does not divide the rollout; take the largest that does
    batch = max(d for d in range(1, min(args.batch_size, rollout) + 1) if rollout % d == 0)

    class _Stop(BaseCallback):
        """Counts steps against the budget, stops learning once it is spent, and records
        each rollout's finished episodes."""

        def __init__(self) -> None:
            super().__init__()
            self.finished: list[float] = []

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:  # Monitor's record of a finished episode (raw reward)
                    self.finished.append(float(info["episode"]["r"]))
            return not meter.step(len(envs))

        def _on_rollout_end(self) -> None:
            logger = self.model.logger.name_to_value  # the losses of the previous update
            result.history.append({
                "iteration": len(result.history), "env_steps": meter.env_steps,
                "oracle_calls": oracle.calls, "episodes": len(self.finished),
                "mean_return": mean_or_nan(self.finished),
                "policy_loss": logger.get("train/policy_gradient_loss", float("nan")),
                "value_loss": logger.get("train/value_loss", float("nan")),
                "entropy": -logger.get("train/entropy_loss", float("nan"))})
            result.episode_returns += self.finished
            self.finished = []

    with one_thread():  # as dt.online.agents.build_network: a thread-independent init
        model = MaskablePPO(
            "MlpPolicy", venv, learning_rate=args.learning_rate, n_steps=args.n_steps,
            batch_size=batch, n_epochs=args.n_epochs, gamma=args.gamma,
            gae_lambda=args.gae_lambda, clip_range=args.clip_range, ent_coef=args.ent_coef,
            vf_coef=args.vf_coef, max_grad_norm=args.max_grad_norm, seed=seed, device="cpu",
            verbose=0,
            policy_kwargs={"net_arch": [args.hidden_size] * 2, "activation_fn": nn.Tanh})
    callback = _Stop()
    try:
        with one_thread():
            model.learn(total_timesteps=budget.env_steps or sys.maxsize, callback=callback)
    finally:
        meter.close()
        venv.close()
    result.episode_returns += callback.finished  # the last, unfinished rollout's episodes
    result.env_steps, result.stopped_by = meter.env_steps, meter.stopped_by
    return result

