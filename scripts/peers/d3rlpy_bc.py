"""d3rlpy's default BC on an anneal dataset, evaluated on the same episodes as anneal's runs.

The reference row of the policy-class report (docs/results/policy-class, issue 42): what a user
coming from d3rlpy gets on our data with d3rlpy's own BC, next to anneal's "d3rlpy-style" BC
(`bc_objective = "mse"` with `policy = "mlp"`). d3rlpy 2.8's `BCConfig` defaults: a
deterministic policy (an MLP 256-256 with ReLU, tanh on the output), the mean squared error to
the logged actions, Adam at 1e-3, batch 100; no observation or action scaling.

The data are read with `anneal_sim.io.load_dataset` (python-sim; every column CRC-checked) and
handed to d3rlpy's `MDPDataset` whole: episodes end where the file says `terminated` or
`truncated`; the collection's last, cut episode is marked as a timeout. Every `--every` updates,
the policy is evaluated on `--episodes` episodes of the env as registered with its action
(d3rlpy's `predict`), episode i reset with `episode_seed(0, i)`: the episodes anneal's
evaluations run (`anneal eval`, a sweep's `[eval]`, evaluation seed 0). The last line of stdout
is the JSON; `--out` writes it too.

Usage (the peers' venv, with python-sim on the path):
    PYTHONPATH=python-sim .venv-peers/bin/python scripts/peers/d3rlpy_bc.py \
        --data runs/policy-class/data/Hopper-v5-a0.6.anneal --seed 0 --out d3rlpy-bc-s0.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np


def evaluate(algo, env_id: str, episodes: int) -> dict:
    from anneal_sim.bench_peers import episode_seed

    env = gym.make(env_id)
    returns, lengths = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=episode_seed(0, i))
        total, n, done = 0.0, 0, False
        while not done:
            a = algo.predict(obs[None].astype(np.float32))[0]
            obs, r, term, trunc, _ = env.step(a)
            total += float(r)
            n += 1
            done = term or trunc
        returns.append(total)
        lengths.append(n)
    env.close()
    r = np.asarray(returns)
    return {
        "mean": float(r.mean()),
        "std": float(r.std()),
        "min": float(r.min()),
        "max": float(r.max()),
        "mean_length": float(np.mean(lengths)),
        "returns": returns,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="an anneal dataset file (.anneal)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--updates", type=int, default=120_000, help="anneal's BC rows run 120K")
    p.add_argument("--every", type=int, default=20_000, help="evaluate every this many updates")
    p.add_argument("--batch", type=int, default=100)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    if a.updates <= 0 or a.every <= 0 or a.episodes <= 0 or a.batch <= 0:
        p.error("--updates, --every, --episodes and --batch must be positive")
    if not (a.lr > 0 and np.isfinite(a.lr)):
        p.error(f"--lr must be finite and positive, got {a.lr}")

    import d3rlpy
    import torch
    from anneal_sim.io import load_dataset

    torch.set_num_threads(a.threads)
    ds = load_dataset(a.data)
    env_id = ds.meta["env_id"]
    term = np.asarray(ds.terminated, dtype=np.float32)
    trunc = np.asarray(ds.truncated, dtype=np.float32).copy()
    if term[-1] == 0 and trunc[-1] == 0:
        trunc[-1] = 1.0  # the collection's last episode is cut at the sample count
    data = d3rlpy.dataset.MDPDataset(
        observations=np.asarray(ds.observations, dtype=np.float32),
        actions=np.asarray(ds.actions, dtype=np.float32),
        rewards=np.asarray(ds.rewards, dtype=np.float32),
        terminals=term,
        timeouts=trunc,
    )
    d3rlpy.seed(a.seed)
    algo = d3rlpy.algos.BCConfig(batch_size=a.batch, learning_rate=a.lr).create(device="cpu:0")
    curve = []
    t0 = time.perf_counter()

    def at_epoch(algo, epoch: int, step: int) -> None:
        ev = evaluate(algo, env_id, a.episodes)
        curve.append({"update": step, **{k: v for k, v in ev.items() if k != "returns"}})
        print(
            f"d3rlpy BC seed {a.seed}: u{step} return {ev['mean']:.1f} ± {ev['std']:.1f}",
            file=sys.stderr,
        )
        if step == a.updates:
            curve[-1]["returns"] = ev["returns"]

    algo.fit(
        data,
        n_steps=a.updates,
        n_steps_per_epoch=a.every,
        show_progress=False,
        save_interval=10**9,
        with_timestamp=True,
        experiment_name=f"d3rlpy-bc-s{a.seed}",
        logger_adapter=d3rlpy.logging.NoopAdapterFactory(),
        epoch_callback=at_epoch,
    )
    doc = {
        "peer": "d3rlpy BC (BCConfig defaults: deterministic MLP 256-256, tanh output, MSE)",
        "d3rlpy": d3rlpy.__version__,
        "torch": torch.__version__,
        "python": platform.python_version(),
        "data": str(a.data),
        "dataset_samples": int(len(ds)),
        "env_id": env_id,
        "seed": a.seed,
        "updates": a.updates,
        "batch": a.batch,
        "lr": a.lr,
        "episodes": a.episodes,
        "eval_seed": 0,
        "seconds": time.perf_counter() - t0,
        "curve": curve,
        "final": curve[-1] if curve else None,
    }
    text = json.dumps(doc)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(doc, indent=1) + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
