#!/usr/bin/env python3
"""Mean forward velocity (gymnasium's ``info["x_velocity"]``) and return of an expert's θ_opt
mean action on a MuJoCo env, over N episodes with env seeds 0..N-1, in a plain gymnasium loop:
whether a Walker2d expert walks (issue 38's target: 0.5 m/s on average) or only stands.

Usage: .venv/bin/python scripts/expert-velocity.py EXPERT.json [N]   (prints one JSON line)
"""

import json
import sys

import gymnasium as gym
import numpy as np


def main() -> int:
    if len(sys.argv) not in (2, 3):
        print(__doc__, file=sys.stderr)
        return 2
    with open(sys.argv[1]) as f:
        doc = json.load(f)
    n = int(sys.argv[2]) if len(sys.argv) == 3 else 20
    if n < 1:
        print("error: N must be at least 1", file=sys.stderr)
        return 2
    th = doc["theta_opt"]
    w = np.asarray(th["w"], np.float64).reshape(th["act_dim"], th["obs_dim"])
    b = np.asarray(th["b"], np.float64)
    env = gym.make(doc["env_id"])
    vel, rets, lens = [], [], []
    for i in range(n):
        obs, _ = env.reset(seed=i)
        ret, v = 0.0, []
        while True:
            obs, r, term, trunc, info = env.step((w @ obs + b).astype(np.float32))
            ret += float(r)
            v.append(info["x_velocity"])
            if term or trunc:
                break
        vel.append(float(np.mean(v)))
        rets.append(ret)
        lens.append(len(v))
    out = {
        "env": doc["env_id"],
        "episodes": n,
        "mean_x_velocity": float(np.mean(vel)),
        "x_velocity_min": min(vel),
        "x_velocity_max": max(vel),
        "mean_return": float(np.mean(rets)),
        "mean_length": float(np.mean(lens)),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
