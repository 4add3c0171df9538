"""``--engine envpool`` against gymnasium, the reference (docs/sim-bridge.md, "Engines").

State sync: EnvPool exposes no qpos / qvel, but its observations are float64 and, for these
three tasks, are ``qpos[1:]`` and ``qvel`` (Hopper and Walker2d clip qvel to ±10, which no reset
state reaches), and ``info["x_position"]`` is ``qpos[0]``. So EnvPool's reset state is read off
its reset observation and written into gymnasium's env with ``set_state``; from there both get
the same actions (the shipped expert's mean action on gymnasium's observation, f32 like the
bridge's). The other direction (setting EnvPool's state) is impossible, so each synced episode
starts from an EnvPool reset.

Measured (this machine, 2 cores): the reset states agree exactly and the first steps to
rounding (about 1e-15); the gap then grows exponentially, as in any chaotic system fed two
rounding patterns (EnvPool bundles MuJoCo 3.6.0, python-sim pins 4.0.1): HalfCheetah passes the
tolerance after about 50 steps and ends episodes O(1) apart, Hopper and Walker2d usually hold
1e-6 for hundreds of steps and sometimes part (one engine terminating, the other running on). The expert's mean
return over 100 episodes agrees within the standard error on all three.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

envpool = pytest.importorskip("envpool")
gymnasium = pytest.importorskip("gymnasium")

from anneal_sim.client import Client, spawn, unique_service  # noqa: E402
from anneal_sim.protocol import BridgeError  # noqa: E402

TASKS = ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# Per-step tolerance of a synced trajectory: observations (float64 on both sides) and rewards
# (EnvPool's are float32, about 2e-7 off for rewards of a few units).
OBS_ATOL = 1e-6
REW_ATOL = 1e-5
# Steps of every synced episode that must agree within the tolerance.
PREFIX = 20
SYNCED_EPISODES = 3
STAT_EPISODES = 100
STAT_Z = 4.0  # |Δ mean return| within this many standard errors


def expert(task: str):
    doc = json.load(open(os.path.join(REPO, "assets", "experts", f"{task}.json")))
    th = doc["theta_opt"]
    W = np.asarray(th["w"], dtype=np.float64).reshape(th["act_dim"], th["obs_dim"])
    b = np.asarray(th["b"], dtype=np.float64)
    return lambda obs: (obs @ W.T + b).astype(np.float32)


def make_gym(task: str):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gymnasium.make(task, disable_env_checker=True)


def sync_from_envpool(g, obs: np.ndarray, x_position: float) -> np.ndarray:
    """Writes EnvPool's reset state (from its observation) into gymnasium's env ``g``."""
    u = g.unwrapped
    nq = u.model.nq
    u.set_state(np.concatenate([[x_position], obs[: nq - 1]]), obs[nq - 1 :])
    return u._get_obs()


def synced_episode(task: str, ep, g, policy, k: int) -> dict:
    """One episode of both engines from EnvPool's reset state, the same actions on both."""
    obs, info = ep.reset()
    g.reset(seed=k)
    gobs = sync_from_envpool(g, obs[0], float(info["x_position"][0]))
    d0 = float(np.abs(gobs - obs[0]).max())
    obs_gap, rew_gap, flags_equal, t = [], [], True, 0
    while True:
        a = policy(gobs)
        obs, r, te, tr, _ = ep.step(a[None].astype(np.float64))
        gobs, gr, gte, gtr, _ = g.step(a)
        t += 1
        obs_gap.append(float(np.abs(gobs - obs[0]).max()))
        rew_gap.append(abs(float(gr) - float(r[0])))
        if bool(te[0]) != gte or bool(tr[0]) != gtr:
            flags_equal = False
            break
        if gte or gtr:
            break
    og, rg = np.array(obs_gap), np.array(rew_gap)
    beyond = np.flatnonzero((og > OBS_ATOL) | (rg > REW_ATOL))
    return {
        "reset_gap": d0,
        "steps": t,
        "flags_equal": flags_equal,
        "first_beyond": int(beyond[0]) if beyond.size else None,
        "max_obs_gap": float(og.max()),
        "max_rew_gap": float(rg.max()),
        "within_tolerance": flags_equal and beyond.size == 0,
    }


@pytest.fixture(scope="module")
def synced():
    out = {}
    for task in TASKS:
        ep = envpool.make_gymnasium(task, num_envs=1, batch_size=1, num_threads=1, seed=17)
        g = make_gym(task)
        policy = expert(task)
        out[task] = [synced_episode(task, ep, g, policy, k) for k in range(SYNCED_EPISODES)]
        ep.close()
        g.close()
    return out


def _fmt(rows) -> str:
    return "; ".join(
        f"{r['steps']} steps, first beyond tolerance {r['first_beyond']}, max |Δobs| {r['max_obs_gap']:.2e}, "
        f"max |Δr| {r['max_rew_gap']:.2e}, flags {'equal' if r['flags_equal'] else 'differ'}"
        for r in rows
    )


@pytest.mark.parametrize("task", TASKS)
def test_reset_state_syncs_exactly_and_first_steps_agree(synced, task):
    rows = synced[task]
    assert all(r["reset_gap"] == 0.0 for r in rows), _fmt(rows)
    for r in rows:
        fb = r["first_beyond"]
        assert r["steps"] >= PREFIX and (fb is None or fb >= PREFIX), f"{task}: {_fmt(rows)}"


def test_whole_episodes_are_not_step_exact(synced):
    """What is true over whole episodes: the trajectories part (chaotic growth of rounding
    differences); HalfCheetah, with no termination, always ends its 1000 steps far apart.
    The measured gaps are in the message (``pytest -rA`` shows them)."""
    report = "\n".join(f"{task}: {_fmt(rows)}" for task, rows in synced.items())
    hc = synced["HalfCheetah-v5"]
    assert all(not r["within_tolerance"] and r["max_obs_gap"] > 1e-2 for r in hc), report
    print(report)


def expert_returns_envpool(task: str, episodes: int, num_envs: int, seed: int) -> np.ndarray:
    """The expert's mean-action returns on EnvPool: env ``i`` plays ``episodes / num_envs``
    whole episodes (a fixed count per env, so short episodes are not over-represented)."""
    per = episodes // num_envs
    policy = expert(task)
    ep = envpool.make_gymnasium(task, num_envs=num_envs, seed=seed)
    obs, _ = ep.reset()
    ret = np.zeros(num_envs)
    done_count = np.zeros(num_envs, dtype=np.int64)
    out: list[float] = []
    while (done_count < per).any():
        obs, r, te, tr, _ = ep.step(policy(obs).astype(np.float64))
        ret += r
        ended = np.flatnonzero(te | tr)
        for i in ended:
            if done_count[i] < per:
                out.append(float(ret[i]))
            done_count[i] += 1
            ret[i] = 0.0
        if ended.size:
            ro, _ = ep.reset(ended.astype(np.int32))
            obs = obs.copy()
            obs[ended] = ro
    ep.close()
    return np.array(out)


def expert_returns_gymnasium(task: str, episodes: int) -> np.ndarray:
    policy = expert(task)
    g = make_gym(task)
    out = []
    for i in range(episodes):
        obs, _ = g.reset(seed=i)
        ret, done = 0.0, False
        while not done:
            obs, r, te, tr, _ = g.step(policy(obs))
            ret += float(r)
            done = te or tr
        out.append(ret)
    g.close()
    return np.array(out)


@pytest.mark.parametrize("task", TASKS)
def test_expert_mean_return_agrees_statistically(task):
    ep = expert_returns_envpool(task, STAT_EPISODES, num_envs=10, seed=1000)
    gy = expert_returns_gymnasium(task, STAT_EPISODES)
    assert len(ep) == len(gy) == STAT_EPISODES
    se = float(np.sqrt(ep.var(ddof=1) / len(ep) + gy.var(ddof=1) / len(gy)))
    gap = float(ep.mean() - gy.mean())
    msg = (
        f"{task}: envpool {ep.mean():.1f} ± {ep.std(ddof=1):.1f}, gymnasium {gy.mean():.1f} ± {gy.std(ddof=1):.1f} "
        f"over {STAT_EPISODES} episodes each: Δ {gap:+.2f} = {gap / se:+.2f} standard errors ({se:.2f})"
    )
    print(msg)
    assert abs(gap) <= STAT_Z * se, msg


# --- the sidecar with --engine envpool -------------------------------------------------------


@pytest.fixture
def hopper3():
    svc = unique_service()
    car = spawn(svc, "Hopper-v5", num_envs=3, seed=4, extra_args=["--engine", "envpool"])
    client = Client(svc, proc=car)
    yield car, client
    client.delete()
    car.kill()


def test_sidecar_serves_envpool_batches_as_envpool_steps_them(hopper3):
    """The STEP replies are EnvPool's own results (seed 4 + i for env i), the true final
    observation at an episode end and the next episode's first one in ``reset_obs``."""
    _, c = hopper3
    spec = c.spec()
    assert spec.num_envs == 3 and spec.max_episode_steps == 1000 and spec.obs_shape == (11,)
    v = spec.info["versions"]
    assert spec.info["engine"] == "envpool" and v["envpool"] == "1.2.5" and v["mujoco"] == "3.6.0", spec.info
    ref = envpool.make_gymnasium("Hopper-v5", num_envs=3, seed=4)
    ref_obs, _ = ref.reset()
    _, obs = c.reset([0, 1, 2])
    np.testing.assert_array_equal(obs, ref_obs.astype(np.float32))
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(120):
        a = rng.uniform(-1, 1, (3, 3)).astype(np.float32)
        rep = c.step(a)
        o, r, te, tr, _ = ref.step(a.astype(np.float64))
        np.testing.assert_array_equal(rep.obs, o.astype(np.float32))
        np.testing.assert_array_equal(rep.reward, r.astype(np.float64))
        np.testing.assert_array_equal(rep.terminated, te)
        np.testing.assert_array_equal(rep.truncated, tr)
        ended = np.flatnonzero(te | tr)
        np.testing.assert_array_equal(rep.ended, ended)
        if ended.size:
            ends += 1
            ro, info = ref.reset(ended.astype(np.int32))
            assert (info["elapsed_step"] == 0).all()
            np.testing.assert_array_equal(rep.reset_obs, ro.astype(np.float32))
    assert ends > 0


def test_step_some_steps_only_the_active_envs_as_envpool_steps_a_subset(hopper3):
    """STEP_SOME under EnvPool: ``step(actions[active], active)``; held envs report reward 0
    and no end, and step on from where they were when next active."""
    _, c = hopper3
    c.spec()
    ref = envpool.make_gymnasium("Hopper-v5", num_envs=3, seed=4)
    ref.reset()
    c.reset([0, 1, 2])
    rng = np.random.default_rng(1)
    masks = [[1, 0, 1], [0, 1, 0], [1, 1, 1], [0, 0, 1]] * 10
    for mask in masks:
        a = rng.uniform(-1, 1, (3, 3)).astype(np.float32)
        active = np.flatnonzero(mask).astype(np.int32)
        rep = c.step_some(a, mask)
        o, r, te, tr, info = ref.step(a[active].astype(np.float64), active)
        np.testing.assert_array_equal(info["env_id"], active)
        np.testing.assert_array_equal(rep.obs[active], o.astype(np.float32))
        np.testing.assert_array_equal(rep.reward[active], r)
        held = np.flatnonzero(np.logical_not(mask))
        assert (rep.reward[held] == 0).all() and not rep.terminated[held].any() and not rep.truncated[held].any()
        ended = active[np.flatnonzero(te | tr)]
        np.testing.assert_array_equal(rep.ended, ended)
        if ended.size:
            ro, _ = ref.reset(ended)
            np.testing.assert_array_equal(rep.reset_obs, ro.astype(np.float32))


def test_sidecar_refuses_seeded_resets_unless_told_to_ignore_them(hopper3):
    _, c = hopper3
    c.reset([0, 1, 2])
    with pytest.raises(BridgeError) as e:
        c.reset([1], [5])
    assert "code 8" in str(e.value) and "--engine gymnasium" in str(e.value) and "take no seed" in str(e.value)
    svc = unique_service()
    car = spawn(svc, "Hopper-v5", num_envs=2, seed=0, extra_args=["--engine", "envpool", "--ignore-reset-seeds"])
    try:
        with Client(svc, proc=car) as c2:
            idx, obs = c2.reset([0, 1], [7, None])
            assert list(idx) == [0, 1] and obs.shape == (2, 11)
    finally:
        car.kill()


def refused_start(env_id: str, *extra: str) -> str:
    """Starts a sidecar that must refuse to start; returns its one ``error:`` line."""
    cmd = [sys.executable, "-m", "anneal_sim", "serve", "--service", unique_service(), "--env", env_id]
    cmd += ["--num-envs", "1", "--seed", "0", *extra]
    p = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "ANNEAL-SIM READY" not in p.stdout, (p.returncode, p.stdout, p.stderr)
    return p.stderr


@pytest.mark.parametrize(
    ("env_id", "extra", "words"),
    [
        ("Ant-v5", [], "serves only Hopper-v5, Walker2d-v5, HalfCheetah-v5"),
        ("Hopper-v4", [], "older versions"),
        ("ALE/Pong-v5", [], "own preprocessing"),
        ("Hopper-v5", ["--env-kwargs", '{"healthy_reward": 0}'], "takes no --env-kwargs"),
    ],
)
def test_sidecar_refuses_what_envpool_cannot_serve(env_id, extra, words):
    err = refused_start(env_id, "--engine", "envpool", *extra)
    assert words in err, err


def test_ignore_reset_seeds_needs_envpool():
    err = refused_start("Hopper-v5", "--ignore-reset-seeds")
    assert "is for --engine envpool" in err, err


def test_engine_threads_reach_envpool_and_need_it():
    svc = unique_service()
    car = spawn(svc, "Hopper-v5", num_envs=3, seed=0, extra_args=["--engine", "envpool", "--engine-threads", "1"])
    try:
        with Client(svc, proc=car) as c:
            assert c.spec().info["envpool_num_threads"] == 1
    finally:
        car.kill()
    err = refused_start("Hopper-v5", "--engine-threads", "2")
    assert "is for --engine envpool" in err, err
    err = refused_start("Hopper-v5", "--engine", "envpool", "--engine-threads", "-1")
    assert "--engine-threads must be >= 0" in err, err
