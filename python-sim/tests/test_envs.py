"""The built-in envs, used directly through gymnasium (no bridge)."""

import gymnasium as gym
import numpy as np
import pytest

from anneal_sim import envs


def _step(env, a):
    return env.step(np.array([a], dtype=np.float32))


def test_counting_registered_with_time_limit_7():
    env = gym.make("anneal/Counting-v0")
    assert env.spec.max_episode_steps == 7
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
    assert env.action_space == gym.spaces.Box(-1e6, 1e6, (1,), np.float32)


def test_counting_semantics():
    env = envs.make("anneal/Counting-v0", term_len=3, trunc_len=4)
    assert env.spec.max_episode_steps == 4
    obs, _ = env.reset()
    assert obs.dtype == np.float32 and obs.tolist() == [0, 0, 0, 0]  # no seed yet: 0
    obs, _ = env.reset(seed=42)
    assert obs.tolist() == [42, 1, 0, 0]  # episode 1 now
    # Odd episode: never terminates, truncated by the TimeLimit at t == 4.
    for t in range(1, 5):
        obs, r, term, trunc, _ = _step(env, 0.5)
        assert obs.tolist() == [42, 1, t, 0.5]
        assert r == 100 + t + 0.5
        assert term is False or term == False  # noqa: E712
        assert bool(trunc) == (t == 4)
    obs, _ = env.reset()  # unseeded: the seed stays the last one given
    assert obs.tolist() == [42, 2, 0, 0]
    # Even episode: terminates at t == term_len.
    for t in range(1, 4):
        obs, r, term, trunc, _ = _step(env, -2.0)
        assert obs.tolist() == [42, 2, t, -2.0]
        assert r == 200 + t - 2.0
        assert bool(term) == (t == 3) and not trunc


def test_counting_even_episode_truncated_if_term_len_is_longer():
    env = envs.make("anneal/Counting-v0", term_len=10, trunc_len=2)
    env.reset(seed=1)
    _step(env, 0)
    _, _, term, trunc, _ = _step(env, 0)
    assert not term and trunc


def test_counting_default_term_len_5():
    env = gym.make("anneal/Counting-v0")
    env.reset(seed=3)
    ends = [bool(_step(env, 1.0)[2]) for _ in range(5)]
    assert ends == [False] * 4 + [True]


@pytest.mark.parametrize(
    "kwargs, obs_shape, obs_dtype, act",
    [
        ({}, (4,), np.float32, gym.spaces.Box(-1, 1, (1,), np.float32)),
        (
            {"obs_shape": [2, 3], "obs_dtype": "uint8", "act_dim": 0, "act_n": 5},
            (2, 3),
            np.uint8,
            gym.spaces.Discrete(5),
        ),
        ({"act_dim": 6}, (4,), np.float32, gym.spaces.Box(-1, 1, (6,), np.float32)),
    ],
)
def test_noop_shapes_and_dtypes(kwargs, obs_shape, obs_dtype, act):
    env = envs.make("anneal/Noop-v0", **kwargs)
    assert env.spec.max_episode_steps is None
    assert env.observation_space.shape == obs_shape and env.observation_space.dtype == obs_dtype
    assert env.action_space == act
    obs, info = env.reset(seed=0)
    assert obs.shape == obs_shape and obs.dtype == obs_dtype and not obs.any()
    for _ in range(3):
        obs, r, term, trunc, _ = env.step(env.action_space.sample())
        assert obs.shape == obs_shape and obs.dtype == obs_dtype and not obs.any()
        assert r == 0.0 and not term and not trunc


def test_noop_rejects_bad_dtype():
    with pytest.raises(ValueError):
        envs.make("anneal/Noop-v0", obs_dtype="float64")
