"""``anneal/GridWorld-v0``: the 9×9 grid world of the paper's appendix C.1.

The same MDP exists as an exact tabular model in Rust (``crates/gridworld/src/model.rs``);
``tests/gridworld.rs`` steps this env through the sim bridge and checks every
transition against that model. Layout (row 0 at the top; ``S`` the start, ``[r]`` terminals
with the reward for entering them)::

           0    1    2    3    4    5    6    7    8
      0    .    .    .    .    .    .   [0]   .    .
      1    .    .    .    .    .    .    .    .    .
      2    .    .    .    .    .    .    .    .    .
      3    .    .    .    .    .    .    .    .    .
      4   [1]   .    .    .    S    .    .    .   [0]
      5    .    .    .    .    .    .    .    .    .
      6    .    .    .    .    .    .    .    .    .
      7    .    .    .    .    .    .    .    .    .
      8    .    .    .  [0.9]  .    .    .    .    .

- Actions (``Discrete(4)``): 0 up, 1 down, 2 left, 3 right. A move off the grid leaves the
  agent in place.
- Observation: the state index ``row * 9 + col`` as a float32 array of shape ``(1,)``
  (``Box(0, 80)``); the start is 40. ``info`` carries ``row`` and ``col``.
- Reward: entering a terminal cell pays its reward (1 at (4, 0), 0.9 at (8, 3), 0 at (4, 8)
  and (0, 6)) and terminates the episode; every other step pays 0.
- No time limit: an episode ends only at a terminal (``truncated`` is always False).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

GRIDWORLD_ID = "anneal/GridWorld-v0"
SIZE = 9
START = (4, 4)
#: (row, col) -> reward for entering the terminal cell.
TERMINALS = {(4, 0): 1.0, (8, 3): 0.9, (4, 8): 0.0, (0, 6): 0.0}
#: Action index -> (row change, col change): up, down, left, right.
MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))


def state_index(row: int, col: int) -> int:
    return row * SIZE + col


class GridWorldEnv(gym.Env):
    """The grid world; see the module docstring for the layout and the conventions."""

    metadata: dict = {"render_modes": []}

    def __init__(self):
        self.observation_space = spaces.Box(0.0, float(SIZE * SIZE - 1), (1,), np.float32)
        self.action_space = spaces.Discrete(4)
        self._pos: tuple[int, int] | None = None

    def _obs(self) -> np.ndarray:
        assert self._pos is not None
        return np.array([state_index(*self._pos)], dtype=np.float32)

    def _info(self) -> dict:
        assert self._pos is not None
        return {"row": self._pos[0], "col": self._pos[1]}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._pos = START
        return self._obs(), self._info()

    def step(self, action):
        if self._pos is None:
            raise RuntimeError(f"{GRIDWORLD_ID}: step() before reset()")
        if self._pos in TERMINALS:
            raise RuntimeError(f"{GRIDWORLD_ID}: step() after the episode terminated; call reset()")
        a = int(np.asarray(action).reshape(-1)[0])
        if not 0 <= a < 4:
            raise ValueError(f"{GRIDWORLD_ID}: action must be 0 (up), 1 (down), 2 (left) or 3 (right), got {a}")
        dr, dc = MOVES[a]
        r, c = self._pos[0] + dr, self._pos[1] + dc
        if 0 <= r < SIZE and 0 <= c < SIZE:
            self._pos = (r, c)
        terminated = self._pos in TERMINALS
        reward = TERMINALS.get(self._pos, 0.0)
        return self._obs(), float(reward), terminated, False, self._info()


def register() -> None:
    """Registers ``anneal/GridWorld-v0`` (idempotent); no ``max_episode_steps``."""
    if GRIDWORLD_ID not in gym.registry:
        gym.register(id=GRIDWORLD_ID, entry_point="anneal_sim.gridworld:GridWorldEnv")


register()
