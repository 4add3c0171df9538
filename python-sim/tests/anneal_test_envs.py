"""Envs for the end-to-end tests, registered when this module is imported (``--import``).

``annealtest/DiscreteStart-v0``: ``Discrete(3, start=-1)`` actions, uint8 observations of shape
(2, 3) filled with ``action + 1`` (0 after reset); action 1 raises ``ValueError("boom")``.
"""

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class DiscreteStartEnv(gym.Env):
    def __init__(self):
        self.observation_space = spaces.Box(0, 255, (2, 3), np.uint8)
        self.action_space = spaces.Discrete(3, start=-1)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros((2, 3), np.uint8), {}

    def step(self, action):
        if action == 1:
            raise ValueError("boom")
        return np.full((2, 3), action + 1, np.uint8), float(action), False, False, {}


if "annealtest/DiscreteStart-v0" not in gym.registry:
    gym.register(id="annealtest/DiscreteStart-v0", entry_point=DiscreteStartEnv)
