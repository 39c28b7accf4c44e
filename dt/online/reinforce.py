"""REINFORCE with a learned state-value baseline (Williams 1992; Sutton & Barto, 2nd ed.,
section 13.4), in the style of cleanrl: one dataclass of arguments, one training loop.

Each update takes ``num_envs`` complete episodes, run in lockstep (an environment that has
finished waits for the others, so every episode is sampled from one policy). The policy
gradient uses the Monte Carlo return-to-go G_t = sum_{t' >= t} gamma^(t'-t) r_t' (with
gamma = 1, the default, G_t = f(final) - f(s_t): the objective still to gain from s_t) minus
the baseline V(s_t), normalised over the batch. The baseline is a separate MLP fitted to G_t
divided by a running scale of the returns, so that objectives of any size (QED in [0, 1],
molecular weight in the hundreds) give targets of order one. A truncated episode (only with
a ``max_steps`` below the grammar's default) is treated as ended: its return is what it got.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import closing

import numpy as np
import torch

from dt.online.agents import (Budget, TrainResult, actor_critic_update, mean_or_nan,
                       one_thread, sample, start_run)
from dt.online.env import MolEditEnv


from dt.online.settings import ReinforceArgs as Args  # noqa: E402  (online.py --help reads it before torch)


def returns_to_go(rewards: list[float], gamma: float) -> np.ndarray:
    """[T] G_t = r_t + gamma G_{t+1} of one episode's rewards [T]."""
    out = np.zeros(len(rewards))
    g = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        g = rewards[t] + gamma * g
        out[t] = g
    return out


def train(make_env: Callable[[], MolEditEnv], args: Args, seed: int, budget: Budget,
          progress: bool = False) -> TrainResult:
    """Train until the budget is spent; ``make_env`` builds environments sharing one oracle
    (its log holds every molecule scored). Returns the run's :class:`TrainResult`.

    Raises ValueError for bad ``args``, EnvError for environments that do not fit.
    """
    args.check()
    run = start_run(make_env, args, seed, budget, progress, "reinforce")
    envs, oracle, net, opt, gen = run.envs, run.oracle, run.net, run.opt, run.gen
    obs_rms, ret_rms, meter, result = run.obs_rms, run.ret_rms, run.meter, run.result
    n = args.num_envs
    iteration = 0
    with one_thread(), closing(meter):  # the bar closes however the loop ends
        while True:
            # -- one batch: every environment runs one complete episode ------------------------
            obs, masks = [None] * n, [None] * n
            for i, env in enumerate(envs):  # the first reset seeds each environment
                obs[i], info = env.reset(seed=seed + i if iteration == 0 else None)
                masks[i] = info["action_mask"]
            xs, ms, acts, rews = ([[] for _ in range(n)] for _ in range(4))
            active, spent = list(range(n)), False
            while active and not spent:
                raw = np.stack([obs[i] for i in active])  # [B, D]
                obs_rms.update(raw)
                x = torch.from_numpy(obs_rms.normalize(raw))
                m = torch.from_numpy(np.stack([masks[i] for i in active]))  # [B, A] bool
                with torch.no_grad():
                    a = sample(net.dist(x, m), gen)  # [B]
                still = []
                for j, i in enumerate(active):
                    obs[i], r, terminated, truncated, info = envs[i].step(int(a[j]))
                    masks[i] = info["action_mask"]
                    xs[i].append(x[j])
                    ms[i].append(m[j])
                    acts[i].append(a[j])
                    rews[i].append(r)
                    if not (terminated or truncated):
                        still.append(i)
                    if meter.step():
                        spent = True  # the budget ends mid-batch: that batch is not used
                        break
                active = still
            if spent:
                break
            # -- the update --------------------------------------------------------------------
            g = torch.from_numpy(np.concatenate([returns_to_go(r, args.gamma) for r in rews])
                                 ).float()  # [S]
            x = torch.stack([v for ep in xs for v in ep])  # [S, D]
            m = torch.stack([v for ep in ms for v in ep])  # [S, A]
            a = torch.stack([v for ep in acts for v in ep])  # [S]
            losses = actor_critic_update(net, opt, x, m, a, g, ret_rms, args)
            episode_returns = [float(sum(r)) for r in rews]
            result.episode_returns += episode_returns
            result.history.append({
                "iteration": iteration, "env_steps": meter.env_steps,
                "oracle_calls": oracle.calls, "episodes": n,
                "mean_return": mean_or_nan(episode_returns),
                **losses})
            iteration += 1
    result.env_steps, result.stopped_by = meter.env_steps, meter.stopped_by
    return result
