"""Plain-Python peers that the Rust benchmarks compare the bridge against.

Each mode does what a user would do without the bridge, the standard way, and prints ONE JSON
object on stdout::

    python -m anneal_sim.bench_peers inproc --env Hopper-v5 --steps 20000 --seed 0
        -> {"steps_per_s": ..., "steps": ...}
    python -m anneal_sim.bench_peers async --env Hopper-v5 --num-envs 2 --steps 20000
        -> {"steps_per_s": ..., "steps": ...}        (env steps per second)
    python -m anneal_sim.bench_peers pipe --bytes 64 --iters 20000
        -> {"p50_us": ..., "p99_us": ..., "mean_us": ...}
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def _make(env_id: str, kwargs: dict):
    import gymnasium

    from . import envs  # noqa: F401  (registers the built-in envs)

    if env_id.startswith("ALE/"):
        import ale_py

        gymnasium.register_envs(ale_py)
    return gymnasium.make(env_id, **envs.make_kwargs(env_id, kwargs))


def inproc(env_id: str, steps: int, seed: int, kwargs: dict) -> dict:
    """One env in this process: ``gymnasium.make`` with its defaults (env checker on)."""
    env = _make(env_id, kwargs)
    env.reset(seed=seed)
    env.action_space.seed(seed)

    def run(n: int) -> None:
        for _ in range(n):
            a = env.action_space.sample()
            obs, r, term, trunc, info = env.step(a)
            if term or trunc:
                env.reset()

    run(min(1000, max(steps // 10, 1)))  # warm-up
    t0 = time.perf_counter()
    run(steps)
    dt = time.perf_counter() - t0
    env.close()
    return {"steps_per_s": steps / dt, "steps": steps}


def async_vec(env_id: str, num_envs: int, steps: int, seed: int, kwargs: dict) -> dict:
    """``gymnasium.vector.AsyncVectorEnv`` with ``num_envs`` worker processes."""
    import gymnasium

    from . import envs  # noqa: F401

    if env_id.startswith("ALE/"):
        import ale_py

        gymnasium.register_envs(ale_py)
    make_kw = envs.make_kwargs(env_id, kwargs)
    vec = gymnasium.vector.AsyncVectorEnv([lambda: gymnasium.make(env_id, **make_kw) for _ in range(num_envs)])
    vec.reset(seed=seed)
    vec.action_space.seed(seed)
    vec_steps = max(steps // num_envs, 1)

    def run(n: int) -> None:
        for _ in range(n):
            vec.step(vec.action_space.sample())

    run(min(200, max(vec_steps // 10, 1)))  # warm-up
    t0 = time.perf_counter()
    run(vec_steps)
    dt = time.perf_counter() - t0
    vec.close()
    return {"steps_per_s": vec_steps * num_envs / dt, "steps": vec_steps * num_envs}


def _echo(conn) -> None:
    while True:
        try:
            data = conn.recv_bytes()
        except EOFError:
            return
        conn.send_bytes(data)


def pipe(nbytes: int, iters: int) -> dict:
    """Round trip of ``nbytes`` through a ``multiprocessing.Pipe`` to a child that echoes it."""
    import multiprocessing as mp

    import numpy as np

    parent, child = mp.Pipe()
    proc = mp.Process(target=_echo, args=(child,), daemon=True)
    proc.start()
    child.close()
    payload = bytes(nbytes)
    warmup = min(1000, max(iters // 10, 1))
    times = np.empty(iters, dtype=np.float64)
    for i in range(warmup + iters):
        t0 = time.perf_counter_ns()
        parent.send_bytes(payload)
        parent.recv_bytes()
        t1 = time.perf_counter_ns()
        if i >= warmup:
            times[i - warmup] = (t1 - t0) / 1000.0
    parent.close()  # the child sees EOF and returns
    proc.join(timeout=5)
    return {
        "p50_us": float(np.percentile(times, 50)),
        "p99_us": float(np.percentile(times, 99)),
        "mean_us": float(times.mean()),
    }


def evalloop(policy_file: str, episodes: int, seed: int) -> dict:
    """A plain gymnasium evaluation of an anneal expert (``a = W s + b`` in numpy, mean
    action), one env, ``episodes`` episodes: the peer of ``anneal bench eval``."""
    import numpy as np

    doc = json.load(open(policy_file))
    th = doc["theta_opt"]
    W = np.asarray(th["w"], dtype=np.float64).reshape(th["act_dim"], th["obs_dim"])
    b = np.asarray(th["b"], dtype=np.float64)
    env = _make(doc["env_id"], {})
    steps, returns = 0, []
    t0 = time.perf_counter()
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done, ret = False, 0.0
        while not done:
            a = (W @ obs + b).astype(np.float32)
            obs, r, term, trunc, _ = env.step(a)
            ret += r
            steps += 1
            done = term or trunc
        returns.append(ret)
    secs = time.perf_counter() - t0
    return {
        "episodes": episodes,
        "steps": steps,
        "seconds": secs,
        "episodes_per_s": episodes / secs,
        "steps_per_s": steps / secs,
        "mean_return": float(np.mean(returns)),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anneal_sim.bench_peers")
    sub = p.add_subparsers(dest="mode", required=True)
    a = sub.add_parser("inproc", help="one env in-process, plain gymnasium loop")
    a.add_argument("--env", required=True)
    a.add_argument("--steps", type=int, default=20000)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--env-kwargs", default=None)
    b = sub.add_parser("async", help="gymnasium.vector.AsyncVectorEnv")
    b.add_argument("--env", required=True)
    b.add_argument("--num-envs", type=int, required=True)
    b.add_argument("--steps", type=int, default=20000, help="total env steps")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--env-kwargs", default=None)
    c = sub.add_parser("pipe", help="multiprocessing.Pipe round trip")
    c.add_argument("--bytes", type=int, default=64)
    c.add_argument("--iters", type=int, default=20000)
    d = sub.add_parser("evalloop", help="plain gymnasium evaluation of an expert, numpy policy")
    d.add_argument("--policy", required=True)
    d.add_argument("--episodes", type=int, default=100)
    d.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    kwargs = json.loads(args.env_kwargs) if getattr(args, "env_kwargs", None) else {}
    if args.mode == "inproc":
        out = inproc(args.env, args.steps, args.seed, kwargs)
    elif args.mode == "async":
        out = async_vec(args.env, args.num_envs, args.steps, args.seed, kwargs)
    elif args.mode == "evalloop":
        out = evalloop(args.policy, args.episodes, args.seed)
    else:
        out = pipe(args.bytes, args.iters)
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
