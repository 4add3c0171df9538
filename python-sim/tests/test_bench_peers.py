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
