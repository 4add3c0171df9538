#!/usr/bin/env python3
"""PyTorch CPU peer of `anneal expert train --algo ppo`: CleanRL's `ppo_continuous_action`
with anneal's PPO configuration (crates/datasets/src/ppo.rs, `PpoConfig::default()`).

- The policy: a Gaussian whose mean is linear in the normalised observation (one
  `nn.Linear`, orthogonal × 0.01, zero bias) with a fixed log-std of 0 (the identity
  variance of section 4.1) unless --learn-log-std.
- The value function: an MLP obs → 64 → 64 → 1 with tanh, orthogonal × √2 and × 1.
- The envs: `gymnasium.vector.AsyncVectorEnv` with --num-envs workers (anneal's pool has its
  envs in sidecar processes too), observations normalised by running statistics (unclipped),
  rewards scaled by the running std of the discounted return and clipped to ±10, time-limit
  truncations bootstrapped with γ V(s_final).
- The update: GAE(0.99, 0.95), 10 epochs of 32 minibatches, the clipped surrogate (0.2),
  0.5 × the value loss, Adam (lr 3e-4 annealed to 0, eps 1e-5), gradient norm 0.5.

One difference is kept on purpose: anneal resets every env at each iteration's start (so a
resumed run is exact); this peer runs its episodes on across iterations, as CleanRL does.
Prints one JSON line: env steps/s over the whole run, and the mean return of the training
episodes per iteration with the wall time, from which `anneal bench` reads the time to a
return.
"""

import argparse
import json
import math
import time

import gymnasium as gym
import numpy as np
import torch
from torch import nn


def layer(m: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(m.weight, gain)
    nn.init.zeros_(m.bias)
    return m


class RunningStat:
    def __init__(self, shape: tuple[int, ...]):
        self.count, self.mean, self.var = 1e-4, np.zeros(shape), np.ones(shape)

    def update(self, x: np.ndarray) -> None:
        bm, bv, n = x.mean(0), x.var(0), x.shape[0]
        delta, tot = bm - self.mean, self.count + n
        m2 = self.var * self.count + bv * n + delta**2 * self.count * n / tot
        self.mean = self.mean + delta * n / tot
        self.var, self.count = m2 / tot, tot


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--rollout-steps", type=int, default=1024)
    p.add_argument("--max-env-steps", type=int, default=200_000)
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--minibatches", type=int, default=32)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--learn-log-std", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    gamma, lam, clip, vf_coef, max_norm = 0.99, 0.95, 0.2, 0.5, 0.5

    envs = gym.vector.AsyncVectorEnv(
        [lambda: gym.make(a.env) for _ in range(a.num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    o_shape, a_shape = envs.single_observation_space.shape, envs.single_action_space.shape
    assert o_shape is not None and a_shape is not None
    o_dim, a_dim = o_shape[0], a_shape[0]
    h = 64
    mean_layer = layer(nn.Linear(o_dim, a_dim), 0.01)
    log_std = nn.Parameter(torch.zeros(a_dim), requires_grad=a.learn_log_std)
    value = nn.Sequential(
        layer(nn.Linear(o_dim, h), math.sqrt(2)),
        nn.Tanh(),
        layer(nn.Linear(h, h), math.sqrt(2)),
        nn.Tanh(),
        layer(nn.Linear(h, 1), 1.0),
    )
    params = list(mean_layer.parameters()) + list(value.parameters())
    if a.learn_log_std:
        params.append(log_std)
    opt = torch.optim.Adam(params, lr=a.lr, eps=1e-5)

    obs_rms, ret_rms = RunningStat((o_dim,)), RunningStat(())
    disc = np.zeros(a.num_envs)
    ep_ret = np.zeros(a.num_envs)

    def norm(o: np.ndarray) -> np.ndarray:
        return (o - obs_rms.mean) / np.sqrt(obs_rms.var + 1e-8)

    T, E = a.rollout_steps, a.num_envs
    per_iter = T * E
    iters = max(a.max_env_steps // per_iter, 1)
    mb = per_iter // a.minibatches
    raw, _ = envs.reset(seed=a.seed)
    curve = []
    t_start = time.perf_counter()
    for it in range(iters):
        for g in opt.param_groups:
            g["lr"] = a.lr * (1.0 - it / iters)
        obs_b = np.zeros((T, E, o_dim))
        act_b = np.zeros((T, E, a_dim))
        logp_b, val_b = np.zeros((T, E)), np.zeros((T, E))
        rew_b, done_b = np.zeros((T, E)), np.zeros((T, E))
        returns = []
        with torch.no_grad():
            for t in range(T):
                obs_rms.update(raw)
                x = torch.as_tensor(norm(raw), dtype=torch.float32)
                mu = mean_layer(x)
                std = log_std.exp()
                act = mu + std * torch.randn_like(mu)
                logp = torch.distributions.Normal(mu, std).log_prob(act).sum(-1)
                obs_b[t], act_b[t] = x.numpy(), act.numpy()
                logp_b[t], val_b[t] = logp.numpy(), value(x).squeeze(-1).numpy()
                raw, r, term, trunc, info = envs.step(act.numpy())
                ep_ret += r
                disc[:] = disc * gamma + r
                ret_rms.update(disc.copy())
                rn = np.clip(r / math.sqrt(ret_rms.var + 1e-8), -10, 10)
                ended = term | trunc
                cut = trunc & ~term
                if cut.any():
                    final = np.stack([info["final_obs"][i] for i in np.flatnonzero(cut)])
                    fv = value(torch.as_tensor(norm(final), dtype=torch.float32)).squeeze(-1)
                    rn[cut] += gamma * fv.numpy()
                for i in np.flatnonzero(ended):
                    returns.append(float(ep_ret[i]))
                ep_ret[ended], disc[ended] = 0.0, 0.0
                rew_b[t], done_b[t] = rn, ended
            last_v = value(torch.as_tensor(norm(raw), dtype=torch.float32)).squeeze(-1).numpy()
        adv = np.zeros((T, E))
        gl = np.zeros(E)
        for t in reversed(range(T)):
            nv = last_v if t == T - 1 else val_b[t + 1]
            cont = 1.0 - done_b[t]
            delta = rew_b[t] + gamma * nv * cont - val_b[t]
            gl = delta + gamma * lam * cont * gl
            adv[t] = gl
        ret = adv + val_b
        f = lambda z: torch.as_tensor(z.reshape(per_iter, *z.shape[2:]), dtype=torch.float32)  # noqa: E731
        bo, ba, bl, badv, bret = f(obs_b), f(act_b), f(logp_b), f(adv), f(ret)
        for _ in range(a.epochs):
            perm = torch.randperm(per_iter)
            for s in range(0, mb * a.minibatches, mb):
                i = perm[s : s + mb]
                mu = mean_layer(bo[i])
                lp = torch.distributions.Normal(mu, log_std.exp()).log_prob(ba[i]).sum(-1)
                ratio = (lp - bl[i]).exp()
                an = (badv[i] - badv[i].mean()) / (badv[i].std() + 1e-8)
                pg = torch.max(-an * ratio, -an * ratio.clamp(1 - clip, 1 + clip)).mean()
                vl = 0.5 * ((value(bo[i]).squeeze(-1) - bret[i]) ** 2).mean()
                loss = pg + vf_coef * vl
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(params, max_norm)
                opt.step()
        mean_ret = float(np.mean(returns)) if returns else float("nan")
        curve.append(
            {
                "iteration": it + 1,
                "env_steps": (it + 1) * per_iter,
                "seconds": time.perf_counter() - t_start,
                "train_return": mean_ret,
            }
        )
    secs = time.perf_counter() - t_start
    envs.close()
    steps = iters * per_iter
    print(
        json.dumps(
            {
                "env": a.env,
                "num_envs": E,
                "env_steps": steps,
                "seconds": secs,
                "env_steps_per_s": steps / secs,
                "torch": torch.__version__,
                "threads": a.threads,
                "curve": curve,
            }
        )
    )


if __name__ == "__main__":
    main()
