"""Advantage actor-critic (A2C; Mnih et al. 2016, synchronous) with an entropy bonus, in the
style of cleanrl: one dataclass of arguments, one training loop.

``num_envs`` environments step together; every ``n_steps`` steps the policy and the critic
are updated from the n-step returns R_t = r_t + gamma r_{t+1} + ... + gamma^k V(s_{t+k}),
bootstrapped from the critic at the end of the segment (and at a truncation: V of the last
observation), cut at a STOP. The advantage R_t - V(s_t) drives the policy gradient, an entropy
bonus over the legal actions keeps it exploring, and the critic is fitted to R_t divided by a
running scale of the returns (so that objectives of any size give targets of order one). An
environment whose episode ends is reset at once, so a segment may span episodes.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import closing

import numpy as np
import torch

from dt.online.agents import (Budget, TrainResult, actor_critic_update, mean_or_nan,
                       one_thread, sample, start_run)
from dt.online.env import MolEditEnv


from dt.online.settings import A2CArgs as Args  # noqa: E402  (online.py --help reads it before torch)


def train(make_env: Callable[[], MolEditEnv], args: Args, seed: int, budget: Budget,
          progress: bool = False) -> TrainResult:
    """Train until the budget is spent; ``make_env`` builds environments sharing one oracle
    (its log holds every molecule scored). Returns the run's :class:`TrainResult`.

    Raises ValueError for bad ``args``, EnvError for environments that do not fit.
    """
    args.check()
    run = start_run(make_env, args, seed, budget, progress, "a2c")
    envs, oracle, net, opt, gen = run.envs, run.oracle, run.net, run.opt, run.gen
    obs_rms, ret_rms, meter, result = run.obs_rms, run.ret_rms, run.meter, run.result
    n, t_max = args.num_envs, args.n_steps
    obs, masks = [None] * n, [None] * n
    for i, env in enumerate(envs):
        obs[i], info = env.reset(seed=seed + i)
        masks[i] = info["action_mask"]
    ep_return = np.zeros(n)
    iteration, spent = 0, False
    with one_thread(), closing(meter):  # the bar closes however the loop ends
        while not spent:
            # -- one segment: n_steps steps of every environment -------------------------------
            xs, ms, acts = [], [], []  # per step: [N, D], [N, A], [N]
            rews = np.zeros((t_max, n))
            ended = np.zeros((t_max, n), dtype=bool)  # the episode ended at this step
            boot = np.zeros((t_max, n))  # V of the last observation where it was truncated
            finished: list[float] = []
            for t in range(t_max):
                raw = np.stack(obs)
                obs_rms.update(raw)
                x = torch.from_numpy(obs_rms.normalize(raw))
                m = torch.from_numpy(np.stack(masks))
                with torch.no_grad():
                    a = sample(net.dist(x, m), gen)
                xs.append(x)
                ms.append(m)
                acts.append(a)
                truncated_obs = {}
                for i, env in enumerate(envs):
                    obs[i], r, terminated, truncated, info = env.step(int(a[i]))
                    rews[t, i] = r
                    ep_return[i] += r
                    if terminated or truncated:
                        ended[t, i] = True
                        if truncated:
                            truncated_obs[i] = obs[i]
                        finished.append(float(ep_return[i]))
                        ep_return[i] = 0.0
                        obs[i], info = env.reset()
                    masks[i] = info["action_mask"]
                    if meter.step():
                        spent = True  # the budget ends mid-segment: that segment is not used
                        break
                if spent:
                    break
                if truncated_obs:
                    rows = sorted(truncated_obs)
                    with torch.no_grad():
                        v = net.value(torch.from_numpy(obs_rms.normalize(
                            np.stack([truncated_obs[i] for i in rows]))))
                    boot[t, rows] = v.numpy() * float(ret_rms.std)
            result.episode_returns += finished
            if spent:
                break
            # -- n-step returns, bootstrapped from the critic ---------------------------------
            with torch.no_grad():
                last = net.value(torch.from_numpy(obs_rms.normalize(np.stack(obs)))).numpy()
            ret = np.zeros((t_max, n))
            running = last * float(ret_rms.std)  # [N] raw units
            for t in range(t_max - 1, -1, -1):
                # at an episode's end the return restarts: 0 after a STOP, V(s_T) after a cut
                running = rews[t] + args.gamma * np.where(ended[t], boot[t], running)
                ret[t] = running
            # -- the update --------------------------------------------------------------------
            g = torch.from_numpy(ret.reshape(-1)).float()  # [T * N], step-major
            x, m, a = torch.cat(xs), torch.cat(ms), torch.cat(acts)
            losses = actor_critic_update(net, opt, x, m, a, g, ret_rms, args)
            result.history.append({
                "iteration": iteration, "env_steps": meter.env_steps,
                "oracle_calls": oracle.calls, "episodes": len(finished),
                "mean_return": mean_or_nan(finished), **losses})
            iteration += 1
    result.env_steps, result.stopped_by = meter.env_steps, meter.stopped_by
    return result
