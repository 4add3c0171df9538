"""The two built-in envs of PROTOCOL.md ("Built-in envs"), registered with gymnasium on import.

- ``anneal/Noop-v0``: does nothing; measures pure bridge overhead.
- ``anneal/Counting-v0``: deterministic, for exact protocol tests.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

NOOP_ID = "anneal/Noop-v0"
COUNTING_ID = "anneal/Counting-v0"
COUNTING_DEFAULT_TRUNC_LEN = 7


class NoopEnv(gym.Env):
    """Zero observations, reward 0, episodes never end.

    Kwargs: ``obs_shape`` (default ``[4]``), ``obs_dtype`` (``"float32"`` or ``"uint8"``),
    ``act_dim`` (default 1; 0 means ``Discrete(act_n)``), ``act_n`` (default 2).
    The returned observation is one read-only array shared by every step.
    """

    metadata: dict = {"render_modes": []}

    def __init__(self, obs_shape=(4,), obs_dtype: str = "float32", act_dim: int = 1, act_n: int = 2):
        shape = tuple(int(d) for d in obs_shape)
        if obs_dtype == "float32":
            self.observation_space = spaces.Box(-np.inf, np.inf, shape, np.float32)
        elif obs_dtype == "uint8":
            self.observation_space = spaces.Box(0, 255, shape, np.uint8)
        else:
            raise ValueError(f"anneal/Noop-v0: obs_dtype must be 'float32' or 'uint8', got {obs_dtype!r}")
        if int(act_dim) < 0:
            raise ValueError(f"anneal/Noop-v0: act_dim must be >= 0, got {act_dim}")
        if int(act_dim) == 0:
            self.action_space = spaces.Discrete(int(act_n))
        else:
            self.action_space = spaces.Box(-1.0, 1.0, (int(act_dim),), np.float32)
        self._obs = np.zeros(shape, dtype=self.observation_space.dtype)
        self._obs.flags.writeable = False
        self._info: dict = {}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return self._obs, {}

    def step(self, action):
        return self._obs, 0.0, False, False, {}


class CountingEnv(gym.Env):
    """Observation ``[seed, e, t, a]`` (f32); see PROTOCOL.md.

    ``seed`` is the last seed given to ``reset`` (0 if none), ``e`` the episode number (0 after
    the first reset), ``t`` the step within the episode, ``a`` the last action. The reward of
    the step that makes ``t`` is ``100·e + t + a``. Even episodes terminate at ``t == term_len``;
    odd episodes are truncated by gymnasium's TimeLimit at ``t == trunc_len`` (the registered
    ``max_episode_steps``; use :func:`make` so that a ``trunc_len`` kwarg also sets it).
    """

    metadata: dict = {"render_modes": []}

    def __init__(self, term_len: int = 5, trunc_len: int = COUNTING_DEFAULT_TRUNC_LEN):
        self.term_len = int(term_len)
        self.trunc_len = int(trunc_len)
        self.observation_space = spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.action_space = spaces.Box(-1e6, 1e6, (1,), np.float32)
        self._seed = 0
        self._e = -1
        self._t = 0
        self._a = 0.0

    def _obs(self) -> np.ndarray:
        return np.array([self._seed, self._e, self._t, self._a], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._seed = int(seed)
        self._e += 1
        self._t = 0
        self._a = 0.0
        return self._obs(), {}

    def step(self, action):
        if self._e < 0:
            raise RuntimeError("anneal/Counting-v0: step() before reset()")
        a = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        self._t += 1
        self._a = a
        reward = 100.0 * self._e + self._t + a
        terminated = self._e % 2 == 0 and self._t == self.term_len
        return self._obs(), reward, terminated, False, {}


def register() -> None:
    """Registers the built-in envs (idempotent)."""
    if NOOP_ID not in gym.registry:
        gym.register(id=NOOP_ID, entry_point="anneal_sim.envs:NoopEnv")
    if COUNTING_ID not in gym.registry:
        gym.register(
            id=COUNTING_ID,
            entry_point="anneal_sim.envs:CountingEnv",
            max_episode_steps=COUNTING_DEFAULT_TRUNC_LEN,
        )


def make_kwargs(env_id: str, kwargs: dict[str, Any]) -> dict[str, Any]:
    """The ``gymnasium.make`` kwargs for ``env_id`` and the user's env kwargs.

    For ``anneal/Counting-v0`` a ``trunc_len`` kwarg also becomes ``max_episode_steps``, since
    the truncation is gymnasium's TimeLimit.
    """
    kw = dict(kwargs)
    if env_id == COUNTING_ID and "trunc_len" in kw and "max_episode_steps" not in kw:
        kw["max_episode_steps"] = int(kw["trunc_len"])
    return kw


def make(env_id: str, **kwargs: Any) -> gym.Env:
    """``gymnasium.make(env_id, disable_env_checker=True, ...)`` as the sidecar does it."""
    return gym.make(env_id, disable_env_checker=True, **make_kwargs(env_id, kwargs))


register()

from anneal_sim import gridworld as _gridworld  # noqa: E402,F401  (registers anneal/GridWorld-v0)
