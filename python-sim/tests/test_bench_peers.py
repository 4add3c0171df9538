"""The plain-Python peers of the benchmarks measure what they claim: the collection peer stores
every transition of the behavior mixture, with episode ends where the env put them."""

import json
import pathlib

import numpy as np

from anneal_sim import bench_peers

ROOT = pathlib.Path(__file__).resolve().parents[2]
EXPERT = ROOT / "assets" / "experts" / "Hopper-v5.json"


def test_collectloop_stores_every_transition(tmp_path):
    out = tmp_path / "peer.npz"
    r = bench_peers.collectloop(str(EXPERT), 0.6, 500, 3, str(out))
    assert r["samples"] == 500 and r["transitions_per_s"] > 0 and r["load_seconds"] >= 0
    z = np.load(out)
    assert z["observations"].shape == (500, 11) and z["actions"].shape == (500, 3)
    assert z["next_observations"].shape == (500, 11) and z["rewards"].shape == (500,)
    ends = z["terminals"] | z["timeouts"]
    assert r["episodes"] == int(ends.sum()) > 0
    # Within an episode the next observation is the following row's observation.
    cont = np.flatnonzero(~ends[:-1])
    np.testing.assert_array_equal(z["next_observations"][cont], z["observations"][cont + 1])


def test_collectloop_actions_follow_the_mixture(tmp_path):
    doc = json.loads(EXPERT.read_text())
    out = tmp_path / "peer.npz"
    bench_peers.collectloop(str(EXPERT), 1.0, 2000, 0, str(out))
    z = np.load(out)
    th = doc["theta_0"]
    W = np.asarray(th["w"]).reshape(th["act_dim"], th["obs_dim"])
    mean = z["observations"] @ W.T + np.asarray(th["b"])
    noise = z["actions"] - mean
    # α = 1 is θ_0 alone; the noise has variance 0.5 in every dimension.
    assert np.all(np.abs(noise.var(axis=0) - 0.5) < 0.06)
    assert np.all(np.abs(noise.mean(axis=0)) < 0.06)


def test_envpool_loop_steps_the_whole_batch():
    r = bench_peers.envpool_loop("Hopper-v5", 4, 1, 400, 0)
    assert r["steps"] == 400 and r["threads"] == 1 and r["steps_per_s"] > 0


def test_evalloop_runs_anneals_episodes():
    """Episode i resets with anneal's episode seed (``episode_seed(seed, i)``, tested against the
    Rust one in tests/datasets/collect.rs): the returns are those of exactly those episodes."""
    import gymnasium

    r = bench_peers.evalloop(str(EXPERT), 2, 5)
    doc = json.loads(EXPERT.read_text())
    th = doc["theta_opt"]
    W = np.asarray(th["w"], dtype=np.float64).reshape(th["act_dim"], th["obs_dim"])
    b = np.asarray(th["b"], dtype=np.float64)
    env = gymnasium.make("Hopper-v5")
    rets = []
    for i in range(2):
        obs, _ = env.reset(seed=bench_peers.episode_seed(5, i))
        ret, done = 0.0, False
        while not done:
            obs, rew, te, tr, _ = env.step((W @ obs + b).astype(np.float32))
            ret += rew
            done = te or tr
        rets.append(ret)
    assert r["mean_return"] == float(np.mean(rets))


def test_profile_hotpath_prints_every_figure(tmp_path):
    from anneal_sim import profile_hotpath

    out = tmp_path / "p.json"
    assert profile_hotpath.main(["--env", "anneal/Noop-v0", "--reps", "1000", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    groups = doc["median_ns"]
    assert set(groups) == {"iceoryx2 (Python binding)", "STEP handler pieces", "env step"}
    assert all(ns > 0 for rows in groups.values() for ns in rows.values())
