"""anneal/GridWorld-v0 against its documented layout (appendix C.1; the picture in
anneal_sim/gridworld.py and crates/gridworld/src/model.rs)."""

from collections import deque

import gymnasium as gym
import numpy as np
import pytest

import anneal_sim.envs  # noqa: F401  (the sidecar's import registers the grid world too)
from anneal_sim import gridworld as gw

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
# The layout as documented, written out independently of the module's constants.
DOC_START = (4, 4)
DOC_TERMINALS = {(4, 0): 1.0, (8, 3): 0.9, (4, 8): 0.0, (0, 6): 0.0}


def make():
    return gym.make("anneal/GridWorld-v0", disable_env_checker=True)


def test_registered_with_spaces_and_no_time_limit():
    env = make()
    assert env.spec.max_episode_steps is None
    assert env.action_space == gym.spaces.Discrete(4)
    assert env.observation_space == gym.spaces.Box(0.0, 80.0, (1,), np.float32)
    assert gw.SIZE == 9 and gw.START == DOC_START and gw.TERMINALS == DOC_TERMINALS


def test_start_is_the_centre():
    env = make()
    obs, info = env.reset(seed=3)
    assert obs.dtype == np.float32 and obs.shape == (1,)
    assert obs[0] == 40.0 and (info["row"], info["col"]) == DOC_START


def path_to(target, blocked):
    """Shortest action sequence from the start to target, avoiding blocked cells."""
    prev = {DOC_START: None}
    q = deque([DOC_START])
    while q:
        cell = q.popleft()
        if cell == target:
            acts = []
            while prev[cell] is not None:
                cell, a = prev[cell]
                acts.append(a)
            return acts[::-1]
        if cell in blocked:
            continue
        for a, (dr, dc) in enumerate(gw.MOVES):
            r, c = cell[0] + dr, cell[1] + dc
            if 0 <= r < 9 and 0 <= c < 9 and (r, c) not in prev:
                prev[(r, c)] = (cell, a)
                q.append((r, c))
    raise AssertionError(f"no path to {target}")


@pytest.mark.parametrize("terminal,reward", sorted(DOC_TERMINALS.items()))
def test_each_terminal_pays_its_reward_and_ends_the_episode(terminal, reward):
    env = make()
    env.reset()
    acts = path_to(terminal, set(DOC_TERMINALS))
    for k, a in enumerate(acts):
        obs, r, term, trunc, info = env.step(a)
        last = k == len(acts) - 1
        assert trunc is False
        assert term == last
        assert r == (reward if last else 0.0)
    assert obs[0] == terminal[0] * 9 + terminal[1]
    with pytest.raises(RuntimeError):
        env.step(UP)


def test_walls_keep_the_agent_in_place_and_moves_are_one_cell():
    env = make()
    env.reset()
    for _ in range(4):
        env.step(UP)
    obs, r, term, _, info = env.step(UP)  # (0, 4): the top wall
    assert obs[0] == 4 and r == 0.0 and not term
    obs, *_ = env.step(RIGHT)
    assert obs[0] == 5
    obs, *_ = env.step(DOWN)
    assert obs[0] == 14
    obs, *_ = env.step(LEFT)
    assert obs[0] == 13


def test_bad_actions_are_refused():
    env = make()
    env.reset()
    with pytest.raises(ValueError, match="action must be"):
        env.step(4)
    with pytest.raises(ValueError):
        env.step(-1)
