"""Replays fixed actions on one env stepped in-process: the ground truth that the bridge must equal.

``python -m anneal_sim.replay --env ID --seed S --actions FILE --out FILE [--env-kwargs JSON]``

The env is made with ``gymnasium.make(ID, **kwargs)`` exactly as a user would, reset with
``seed=S``, stepped with the actions in FILE (raw little-endian: f32 ``[T, act_len]`` for a
Box action space, i64 ``[T]`` for Discrete) and reset without a seed whenever an episode ends,
which is what the sidecar does. The output file is raw little-endian, in this order:

- the first observation;
- then for every step: the observation after the step, f64 reward, u8 terminated,
  u8 truncated, and, if the episode ended, the first observation of the next episode.

Observations are written in the dtype the bridge sends (f32, or u8 for byte frames).
"""

from __future__ import annotations

import argparse
import json
import sys

import gymnasium as gym
import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anneal_sim.replay")
    p.add_argument("--env", required=True)
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--actions", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--env-kwargs", default="{}")
    p.add_argument("--import", dest="imports", action="append", default=[])
    a = p.parse_args(argv)
    import importlib

    import anneal_sim.envs  # noqa: F401  (registers the built-in envs)

    for m in a.imports:
        importlib.import_module(m)
    if a.env.startswith("ALE/"):
        import ale_py

        gym.register_envs(ale_py)
    # The user's way (env checker on), with the same make kwargs the sidecar derives.
    env = gym.make(a.env, **anneal_sim.envs.make_kwargs(a.env, json.loads(a.env_kwargs)))
    wire = np.uint8 if env.observation_space.dtype == np.uint8 else np.float32
    raw = open(a.actions, "rb").read()
    if isinstance(env.action_space, gym.spaces.Discrete):
        actions = np.frombuffer(raw, dtype="<i8")
    else:
        shape = env.action_space.shape
        actions = np.frombuffer(raw, dtype="<f4").reshape((-1,) + shape)
        actions = actions.astype(env.action_space.dtype)
    out = open(a.out, "wb")
    obs, _ = env.reset(seed=a.seed)
    out.write(np.asarray(obs, dtype=wire).tobytes())
    for act in actions:
        obs, r, term, trunc, _ = env.step(act if actions.ndim > 1 else int(act))
        out.write(np.asarray(obs, dtype=wire).tobytes())
        out.write(np.float64(r).tobytes())
        out.write(bytes([int(bool(term)), int(bool(trunc))]))
        if term or trunc:
            obs, _ = env.reset()
            out.write(np.asarray(obs, dtype=wire).tobytes())
    out.close()
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
