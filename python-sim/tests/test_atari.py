"""Atari preprocessing on the sidecar (``"preprocess": "dqn"``, PROTOCOL.md "Atari preprocessing"):
through a real sidecar, every frame, reward and episode-end flag equals gymnasium's own
``AtariPreprocessing`` over the frameskip-1 ALE env, stepped in this process with the same seeds
and actions; bad ``preprocess`` values are refused at start-up."""

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

from anneal_sim import protocol as P
from anneal_sim.client import Client, spawn, unique_service

ale_py = pytest.importorskip("ale_py")
pytest.importorskip("cv2")
gym.register_envs(ale_py)


def in_process(env_id: str, **make_kwargs):
    """The reference, written the way a gymnasium user writes it (env checker on)."""
    from gymnasium.wrappers import AtariPreprocessing

    return AtariPreprocessing(
        gym.make(env_id, frameskip=1, **make_kwargs),
        noop_max=30,
        frame_skip=4,
        screen_size=84,
        terminal_on_life_loss=False,
        grayscale_obs=True,
        scale_obs=False,
    )


@pytest.mark.parametrize(
    "env_id, n_actions, max_frames, steps",
    [
        # Short time limits (emulator frames: the TimeLimit wraps the frameskip-1 env) so
        # that every env crosses episode ends inside the test.
        ("ALE/Pong-v5", 6, 240, 160),
        ("ALE/Breakout-v5", 4, 300, 160),
    ],
)
def test_frames_equal_in_process_atari_preprocessing(env_id, n_actions, max_frames, steps):
    n, seeds = 2, [11, 12]
    svc = unique_service()
    kwargs = {"preprocess": "dqn", "max_episode_steps": max_frames}
    car = spawn(svc, env_id, num_envs=n, seed=0, env_kwargs=kwargs)
    rng = np.random.default_rng(5)
    actions = rng.integers(0, n_actions, size=(steps, n))
    with car, Client(svc, proc=car) as c:
        spec = c.spec()
        assert spec.obs_dtype == P.OBS_U8 and spec.obs_shape == (84, 84)
        assert spec.obs_low.min() == 0.0 and spec.obs_high.max() == 255.0
        assert (spec.act_kind, spec.act_n, spec.act_start) == (P.ACT_DISCRETE, n_actions, 0)
        assert spec.max_episode_steps == max_frames
        assert spec.info["env_kwargs"]["preprocess"] == "dqn"
        idx, first = c.reset(list(range(n)), seeds)
        replies = [c.step(actions[t]) for t in range(steps)]
        c.close()
        assert car.wait(timeout=10) == 0

    assert first.dtype == np.uint8 and first.shape == (n, 84, 84)
    for g in range(n):
        env = in_process(env_id, max_episode_steps=max_frames)
        assert env.observation_space == gym.spaces.Box(0, 255, (84, 84), np.uint8)
        obs, _ = env.reset(seed=seeds[g])
        np.testing.assert_array_equal(first[g], obs, err_msg=f"{env_id} env {g}: first frame")
        ends = 0
        for t in range(steps):
            rep = replies[t]
            obs, r, term, trunc, _ = env.step(int(actions[t, g]))
            where = f"{env_id} env {g} step {t}"
            assert rep.obs.dtype == np.uint8
            np.testing.assert_array_equal(rep.obs[g], obs, err_msg=f"{where}: frame after the step")
            assert rep.reward[g] == r, where
            assert (bool(rep.terminated[g]), bool(rep.truncated[g])) == (term, trunc), where
            ended = list(rep.ended)
            assert (g in ended) == (term or trunc), where
            if term or trunc:
                ends += 1
                obs, _ = env.reset()  # the sidecar resets ended envs itself, unseeded
                np.testing.assert_array_equal(
                    rep.reset_obs[ended.index(g)], obs, err_msg=f"{where}: first frame of the next episode"
                )
        env.close()
        assert ends >= 2, f"{env_id} env {g}: the test should cross episode ends, saw {ends}"
    # The frames are real pictures, not a constant.
    assert len(np.unique(first[0])) > 2


def _serve(env_id, kwargs):
    cmd = [
        sys.executable,
        "-m",
        "anneal_sim",
        "serve",
        "--service",
        unique_service(),
        "--env",
        env_id,
        "--num-envs",
        "1",
        "--seed",
        "0",
        "--env-kwargs",
        json.dumps(kwargs),
    ]
    return subprocess.run(cmd, stdin=subprocess.PIPE, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    "env_id, kwargs, text",
    [
        ("ALE/Pong-v5", {"preprocess": "nature"}, "unknown preprocess value 'nature'"),
        ("ALE/Pong-v5", {"preprocess": None}, "unknown preprocess value None"),
        ("anneal/Noop-v0", {"preprocess": "dqn"}, "needs an Atari (ALE) env id"),
        ("ALE/Pong-v5", {"preprocess": "dqn", "frameskip": 4}, "remove 'frameskip'"),
    ],
)
def test_bad_preprocess_is_refused_at_startup(env_id, kwargs, text):
    r = _serve(env_id, kwargs)
    assert r.returncode != 0
    assert "ANNEAL-SIM READY" not in r.stdout
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, r.stderr
    assert text in lines[0], lines[0]
