"""Plain-Python peers that the Rust benchmarks compare the bridge against.

Each mode does what a user would do without the bridge, the standard way, and prints ONE JSON
object on stdout::

    python -m anneal_sim.bench_peers inproc --env Hopper-v5 --steps 20000 --seed 0
        -> {"steps_per_s": ..., "steps": ...}
    python -m anneal_sim.bench_peers async --env Hopper-v5 --num-envs 2 --steps 20000
        -> {"steps_per_s": ..., "steps": ...}        (env steps per second)
    python -m anneal_sim.bench_peers pipe --bytes 64 --iters 20000
        -> {"p50_us": ..., "p99_us": ..., "mean_us": ...}
    python -m anneal_sim.bench_peers evalloop --policy assets/experts/Hopper-v5.json
        -> {"episodes_per_s": ..., "steps_per_s": ..., "mean_return": ...}
    python -m anneal_sim.bench_peers collectloop --policy ... --alpha 0.6 --samples N --out F.npz
        -> {"transitions_per_s": ..., "load_seconds": ...}

Atari: ``inproc`` and ``async`` take the sidecar's env kwargs, so ``--env-kwargs
'{"preprocess": "dqn"}'`` builds gymnasium's ``AtariPreprocessing`` over the frameskip-1 ALE env
exactly as the sidecar does (``anneal_sim.atari``), and ``--stack 4`` adds gymnasium's
``FrameStackObservation(env, 4, padding_type="reset")`` in each env (for ``async``: inside each
worker, so the stacks travel through AsyncVectorEnv's shared memory, the usual way).
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def _make(env_id: str, kwargs: dict, stack: int = 0):
    """``gymnasium.make`` with its defaults (env checker on) and the sidecar's kwargs, including
    ``"preprocess": "dqn"``; ``stack > 0`` adds ``FrameStackObservation(stack, "reset")``."""
    import gymnasium

    from . import atari, envs  # noqa: F401  (envs registers the built-in envs)

    if env_id.startswith("ALE/"):
        import ale_py

        gymnasium.register_envs(ale_py)
    preprocess, rest = atari.split_kwargs(env_id, kwargs)
    make_kw = envs.make_kwargs(env_id, rest)
    if preprocess is None:
        env = gymnasium.make(env_id, **make_kw)
    else:
        env = atari.make(env_id, preprocess, **make_kw)
    if stack > 0:
        from gymnasium.wrappers import FrameStackObservation

        env = FrameStackObservation(env, stack, padding_type="reset")
    return env


def inproc(env_id: str, steps: int, seed: int, kwargs: dict, stack: int = 0) -> dict:
    """One env in this process: ``gymnasium.make`` with its defaults (env checker on)."""
    env = _make(env_id, kwargs, stack)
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


def async_vec(env_id: str, num_envs: int, steps: int, seed: int, kwargs: dict, stack: int = 0) -> dict:
    """``gymnasium.vector.AsyncVectorEnv`` with ``num_envs`` worker processes."""
    import gymnasium

    _make(env_id, kwargs, stack).close()  # bad kwargs fail here, with their own message
    vec = gymnasium.vector.AsyncVectorEnv([lambda: _make(env_id, kwargs, stack) for _ in range(num_envs)])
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


def envpool_loop(env_id: str, num_envs: int, threads: int, steps: int, seed: int) -> dict:
    """EnvPool's own Python loop: one ``envpool.make_gymnasium`` instance of ``num_envs`` envs
    on ``threads`` C++ threads, synchronous steps of the whole batch with uniform random
    actions (drawn by numpy per batch, as AsyncVectorEnv's ``action_space.sample()``), its own
    auto-reset. The peer of the bridge's ``--engine envpool``."""
    import envpool
    import numpy as np

    pool = envpool.make_gymnasium(env_id, num_envs=num_envs, batch_size=num_envs, num_threads=threads, seed=seed)
    space = pool.action_space
    lo = np.broadcast_to(space.low, (num_envs, *space.shape)).astype(np.float32)
    hi = np.broadcast_to(space.high, (num_envs, *space.shape)).astype(np.float32)
    rng = np.random.default_rng(seed)
    pool.reset()
    batches = max(steps // num_envs, 1)

    def run(n: int) -> None:
        for _ in range(n):
            pool.step(rng.uniform(lo, hi).astype(np.float32))

    run(min(200, max(batches // 10, 1)))  # warm-up
    t0 = time.perf_counter()
    run(batches)
    dt = time.perf_counter() - t0
    pool.close()
    return {"steps_per_s": batches * num_envs / dt, "steps": batches * num_envs, "threads": threads}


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


_M64 = (1 << 64) - 1


def episode_seed(seed: int, k: int) -> int:
    """Episode ``k``'s reset seed under run seed ``seed``: ``anneal_datasets::collect::episode_seed``
    to the bit (SplitMix64's finish over one combined word), so the peer runs anneal's episodes."""
    z = (seed * 0x9E3779B97F4A7C15 + (k + 1) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return (z ^ (z >> 31)) & 0x7FFF_FFFF_FFFF_FFFF


def evalloop(policy_file: str, episodes: int, seed: int) -> dict:
    """A plain gymnasium evaluation of an anneal expert (``a = W s + b`` in numpy, mean
    action), one env, ``episodes`` episodes: the peer of ``anneal bench eval``. Episode ``i``
    resets with :func:`episode_seed` ``(seed, i)``, as ``anneal eval`` does, so both sides run
    the same episodes."""
    import numpy as np

    doc = json.load(open(policy_file))
    th = doc["theta_opt"]
    W = np.asarray(th["w"], dtype=np.float64).reshape(th["act_dim"], th["obs_dim"])
    b = np.asarray(th["b"], dtype=np.float64)
    env = _make(doc["env_id"], {})
    steps, returns = 0, []
    t0 = time.perf_counter()
    for i in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed, i))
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


def collectloop(policy_file: str, alpha: float, samples: int, seed: int, out: str) -> dict:
    """A plain gymnasium collection of ``samples`` transitions from the behavior mixture
    β = N(((1−α)θ_opt + αθ_0)ᵀs, 0.5·I) of an anneal expert, one env, into preallocated numpy
    arrays saved with ``np.savez`` (observation, action, reward, next observation, terminated,
    truncated): the peer of the collection figure of ``anneal bench all``."""
    import numpy as np

    doc = json.load(open(policy_file))

    def affine(th):
        W = np.asarray(th["w"], dtype=np.float64).reshape(th["act_dim"], th["obs_dim"])
        return W, np.asarray(th["b"], dtype=np.float64)

    (W1, b1), (W0, b0) = affine(doc["theta_opt"]), affine(doc["theta_0"])
    W, b = (1 - alpha) * W1 + alpha * W0, (1 - alpha) * b1 + alpha * b0
    std = np.sqrt(0.5)
    env = _make(doc["env_id"], {})
    od, ad = W.shape[1], W.shape[0]
    obs_a = np.empty((samples, od), np.float32)
    nxt_a = np.empty((samples, od), np.float32)
    act_a = np.empty((samples, ad), np.float32)
    rew_a = np.empty(samples, np.float32)
    term_a = np.empty(samples, np.bool_)
    trunc_a = np.empty(samples, np.bool_)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    episodes = 0
    for i in range(samples):
        a = (W @ obs + b + std * rng.standard_normal(ad)).astype(np.float32)
        nxt, r, term, trunc, _ = env.step(a)
        obs_a[i], act_a[i], rew_a[i], nxt_a[i] = obs, a, r, nxt
        term_a[i], trunc_a[i] = term, trunc
        if term or trunc:
            episodes += 1
            obs, _ = env.reset(seed=seed + episodes)
        else:
            obs = nxt
    collect_s = time.perf_counter() - t0
    np.savez(
        out,
        observations=obs_a,
        actions=act_a,
        rewards=rew_a,
        next_observations=nxt_a,
        terminals=term_a,
        timeouts=trunc_a,
    )
    secs = time.perf_counter() - t0
    t1 = time.perf_counter()
    with np.load(out) as z:
        for k in z.files:
            z[k]
    load_s = time.perf_counter() - t1
    return {
        "samples": samples,
        "episodes": episodes,
        "seconds": secs,
        "collect_seconds": collect_s,
        "transitions_per_s": samples / secs,
        "load_seconds": load_s,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m anneal_sim.bench_peers")
    sub = p.add_subparsers(dest="mode", required=True)
    a = sub.add_parser("inproc", help="one env in-process, plain gymnasium loop")
    a.add_argument("--env", required=True)
    a.add_argument("--steps", type=int, default=20000)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--env-kwargs", default=None)
    a.add_argument("--stack", type=int, default=0, help="FrameStackObservation of this many frames (0: none)")
    b = sub.add_parser("async", help="gymnasium.vector.AsyncVectorEnv")
    b.add_argument("--env", required=True)
    b.add_argument("--num-envs", type=int, required=True)
    b.add_argument("--steps", type=int, default=20000, help="total env steps")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--env-kwargs", default=None)
    b.add_argument("--stack", type=int, default=0, help="FrameStackObservation of this many frames (0: none)")
    g = sub.add_parser("envpool", help="EnvPool's own Python loop (one instance, synchronous batches)")
    g.add_argument("--env", required=True)
    g.add_argument("--num-envs", type=int, required=True)
    g.add_argument("--threads", type=int, required=True)
    g.add_argument("--steps", type=int, default=20000, help="total env steps")
    g.add_argument("--seed", type=int, default=0)
    c = sub.add_parser("pipe", help="multiprocessing.Pipe round trip")
    c.add_argument("--bytes", type=int, default=64)
    c.add_argument("--iters", type=int, default=20000)
    d = sub.add_parser("evalloop", help="plain gymnasium evaluation of an expert, numpy policy")
    d.add_argument("--policy", required=True)
    d.add_argument("--episodes", type=int, default=100)
    d.add_argument("--seed", type=int, default=0)
    e = sub.add_parser("collectloop", help="plain gymnasium collection from the behavior mixture")
    e.add_argument("--policy", required=True)
    e.add_argument("--alpha", type=float, default=0.6)
    e.add_argument("--samples", type=int, default=100000)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--out", required=True, help="the .npz file to write")
    args = p.parse_args(argv)
    kwargs = json.loads(args.env_kwargs) if getattr(args, "env_kwargs", None) else {}
    if args.mode == "inproc":
        out = inproc(args.env, args.steps, args.seed, kwargs, args.stack)
    elif args.mode == "async":
        out = async_vec(args.env, args.num_envs, args.steps, args.seed, kwargs, args.stack)
    elif args.mode == "envpool":
        out = envpool_loop(args.env, args.num_envs, args.threads, args.steps, args.seed)
    elif args.mode == "evalloop":
        out = evalloop(args.policy, args.episodes, args.seed)
    elif args.mode == "collectloop":
        out = collectloop(args.policy, args.alpha, args.samples, args.seed, args.out)
    else:
        out = pipe(args.bytes, args.iters)
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
