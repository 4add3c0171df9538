"""Replays fixed actions on one env stepped in-process: the ground truth that the bridge must equal.

``python -m anneal_sim.replay --env ID --seed S --actions FILE --out FILE [--env-kwargs JSON] [--stack K]``

The env is made with ``gymnasium.make(ID, **kwargs)`` exactly as a user would, reset with
``seed=S``, stepped with the actions in FILE (raw little-endian: f32 ``[T, act_len]`` for a
Box action space, i64 ``[T]`` for Discrete) and reset without a seed whenever an episode ends,
which is what the sidecar does. The output file is raw little-endian, in this order:

- the first observation;
- then for every step: the observation after the step, f64 reward, u8 terminated,
  u8 truncated, and, if the episode ended, the first observation of the next episode.

Observations are written in the dtype the bridge sends (f32, or u8 for byte frames).

Atari: with ``"preprocess": "dqn"`` in the kwargs (what the sidecar understands, PROTOCOL.md
"Atari preprocessing") the env is built here, independently of the sidecar's code, as a user
would write it: ``AtariPreprocessing(gymnasium.make(ID, frameskip=1, **rest), noop_max=30,
frame_skip=4, screen_size=84, terminal_on_life_loss=False, grayscale_obs=True,
scale_obs=False)``. ``--stack K`` then wraps it in ``FrameStackObservation(env, K,
padding_type="reset")``, so every observation written is the stack ``[K, 84, 84]``, oldest
frame first: the ground truth of stacks rebuilt on the Rust side from single frames.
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
    p.add_argument(
        "--stack",
        type=int,
        default=0,
        help="wrap in FrameStackObservation(env, K, padding_type='reset') (0: no stacking)",
    )
    a = p.parse_args(argv)
    import importlib

    import anneal_sim.envs  # noqa: F401  (registers the built-in envs)

    for m in a.imports:
        importlib.import_module(m)
    if a.env.startswith("ALE/"):
        import ale_py

        gym.register_envs(ale_py)
    kwargs = dict(json.loads(a.env_kwargs))
    preprocess = kwargs.pop("preprocess", None)
    # The user's way (env checker on), with the same make kwargs the sidecar derives.
    make_kw = anneal_sim.envs.make_kwargs(a.env, kwargs)
    if preprocess is None:
        env = gym.make(a.env, **make_kw)
    elif preprocess == "dqn":
        from gymnasium.wrappers import AtariPreprocessing

        env = AtariPreprocessing(
            gym.make(a.env, frameskip=1, **make_kw),
            noop_max=30,
            frame_skip=4,
            screen_size=84,
            terminal_on_life_loss=False,
            grayscale_obs=True,
            scale_obs=False,
        )
    else:
        p.error(f"unknown preprocess value {preprocess!r} (known: 'dqn')")
    if a.stack > 0:
        from gymnasium.wrappers import FrameStackObservation

        env = FrameStackObservation(env, a.stack, padding_type="reset")
    wire = np.uint8 if env.observation_space.dtype == np.uint8 else np.float32
    raw = open(a.actions, "rb").read()
    if isinstance(env.action_space, gym.spaces.Discrete):
        actions = np.frombuffer(raw, dtype="<i8")
    else:
        shape = env.action_space.shape
        assert shape is not None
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
