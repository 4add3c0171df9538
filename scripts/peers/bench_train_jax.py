#!/usr/bin/env python3
"""JAX-jit CPU peer of `anneal bench train`: the continuation update of
`scripts/peers/bench_train_torch.py` (and so of anneal-learners' `Continuation::update`), with
the whole update (three losses, their gradients, three Adam steps, the Polyak step) compiled
into one `jax.jit` function that donates its state.

One update: behavior MLE step (linear Gaussian β), TD target on the target critics
(V(s') = mean_k Q̄_k(s', a') − τ KL(π‖β), no gradient), K critics stacked [K, in, out],
actor step through the critics with ∂Q/∂a only (the critics' parameters stopped), Polyak step
of the target critics. Adam by hand (lr 1e-3, β 0.9/0.999, eps 1e-8), like torch.optim.Adam.
Prints one JSON line.

Threads: XLA's CPU client sizes its pool to the machine's cores; --threads sets
`intra_op_parallelism_threads` and is checked against the core count (the bench runs with one
thread per core on both sides).
"""

import argparse
import itertools
import json
import math
import os
import sys
import time


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--obs", type=int, required=True)
    p.add_argument("--act", type=int, required=True)
    p.add_argument("--batch", type=int, default=100)
    p.add_argument("--critics", type=int, default=4)
    p.add_argument("--hidden", type=str, default="400,300")
    p.add_argument("--updates", type=int, default=300)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--algo", choices=["continuation"], default="continuation")
    p.add_argument("--cql-samples", type=int, default=10)
    a = p.parse_args()
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + f" --xla_cpu_multi_thread_eigen=true intra_op_parallelism_threads={a.threads}"
    )
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp

    cores = os.cpu_count() or 1
    if a.threads != cores:
        print(
            f"note: XLA's CPU pool uses the machine's {cores} cores; --threads {a.threads} "
            "only sets intra_op_parallelism_threads",
            file=sys.stderr,
        )

    K, B, S, A = a.critics, a.batch, a.obs, a.act
    sizes = [S + A] + [int(h) for h in a.hidden.split(",")] + [1]
    key = jax.random.PRNGKey(0)

    def lin_init(key, i, o, k=None):
        bound = 1.0 / math.sqrt(i)
        kw, kb = jax.random.split(key)
        shape_w = (i, o) if k is None else (k, i, o)
        shape_b = (o,) if k is None else (k, 1, o)
        w = jax.random.uniform(kw, shape_w, minval=-bound, maxval=bound)
        b = jax.random.uniform(kb, shape_b, minval=-bound, maxval=bound)
        return w, b

    keys = jax.random.split(key, len(sizes) + 3)
    critic = [lin_init(keys[j], i, o, K) for j, (i, o) in enumerate(itertools.pairwise(sizes))]
    actor = (*lin_init(keys[-3], S, A), jnp.zeros(A))
    beh = (*lin_init(keys[-2], S, A), jnp.zeros(A))
    params = {"critic": critic, "actor": actor, "beh": beh}
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    state = {
        "params": params,
        "target": jax.tree_util.tree_map(lambda x: x + 0.0, critic),
        "m": zeros,
        "v": jax.tree_util.tree_map(jnp.zeros_like, params),
        "t": jnp.zeros((), jnp.int32),
        "key": keys[-1],
    }
    gamma, tau, rho, lr = 0.99, 1.0, 0.005, 1e-3
    log2pi = math.log(2 * math.pi)

    def q_all(cp, s, act):
        h = jnp.broadcast_to(jnp.concatenate([s, act], 1)[None], (K, B, S + A))
        for i, (w, b) in enumerate(cp):
            h = jnp.einsum("kbi,kio->kbo", h, w) + b
            if i + 1 < len(cp):
                h = jax.nn.relu(h)
        return h[..., 0]  # [K, B]

    def kl(m1, ls1, m2, ls2):
        return (
            ls2 - ls1 + (jnp.exp(2 * (ls1 - ls2)) + ((m1 - m2) * jnp.exp(-ls2)) ** 2) * 0.5 - 0.5
        ).sum(1)

    dk = jax.random.split(jax.random.PRNGKey(1), 4)
    s = jax.random.normal(dk[0], (B, S))
    act = jax.random.normal(dk[1], (B, A))
    r = jax.random.normal(dk[2], (B,))
    s2 = jax.random.normal(dk[3], (B, S))
    done = jnp.zeros(B)

    def loss(params, target, eps, eps2):
        bw, bb, bls_raw = params["beh"]
        aw, ab, als_raw = params["actor"]
        bm = s @ bw + bb
        bls = jnp.clip(bls_raw, -5, 2)
        z = (act - bm) * jnp.exp(-bls)
        bc_loss = -(-0.5 * z * z - bls - 0.5 * log2pi).sum(1).mean()
        # TD target: no gradient
        m2 = s2 @ aw + ab
        ls = jnp.clip(als_raw, -5, 2)
        a2 = m2 + jnp.exp(ls) * eps2
        qn = q_all(target, s2, a2).mean(0)
        v = qn - tau * kl(m2, ls, s2 @ bw + bb, bls)
        y = jax.lax.stop_gradient(r + gamma * (1 - done) * v)
        q = q_all(params["critic"], s, act)
        critic_loss = ((q - y) ** 2).mean(1).sum()
        # actor through the frozen critics
        mu = s @ aw + ab
        api = mu + jnp.exp(ls) * eps
        frozen = jax.tree_util.tree_map(jax.lax.stop_gradient, params["critic"])
        qpi = q_all(frozen, s, api)
        k = kl(mu, ls, jax.lax.stop_gradient(bm), jax.lax.stop_gradient(bls))
        actor_loss = (-qpi.mean(0) + tau * k).mean()
        var = qpi.var(0).mean()
        return bc_loss + critic_loss + actor_loss, (critic_loss, var)

    def update(state):
        key, k1, k2 = jax.random.split(state["key"], 3)
        eps = jax.random.normal(k1, (B, A))
        eps2 = jax.random.normal(k2, (B, A))
        grads, (critic_loss, _var) = jax.grad(loss, has_aux=True)(
            state["params"], state["target"], eps, eps2
        )
        t = state["t"] + 1
        m = jax.tree_util.tree_map(lambda m, g: 0.9 * m + 0.1 * g, state["m"], grads)
        v = jax.tree_util.tree_map(lambda v, g: 0.999 * v + 0.001 * g * g, state["v"], grads)
        c1 = 1 - 0.9 ** t.astype(jnp.float32)
        c2 = 1 - 0.999 ** t.astype(jnp.float32)
        params = jax.tree_util.tree_map(
            lambda p, m, v: p - lr * (m / c1) / (jnp.sqrt(v / c2) + 1e-8),
            state["params"],
            m,
            v,
        )
        target = jax.tree_util.tree_map(
            lambda tp, p: (1 - rho) * tp + rho * p, state["target"], params["critic"]
        )
        new = {"params": params, "target": target, "m": m, "v": v, "t": t, "key": key}
        return new, critic_loss

    step = jax.jit(update, donate_argnums=0)
    for _ in range(max(a.warmup, 1)):  # the first call compiles
        state, c = step(state)
        float(c)
    t0 = time.perf_counter()
    for _ in range(a.updates):
        state, c = step(state)
        float(c)  # one read-back per update, like the Rust side
    dt = time.perf_counter() - t0
    print(
        json.dumps(
            {
                "peer": "jax-jit",
                "algo": a.algo,
                "jax": jax.__version__,
                "threads": a.threads,
                "updates": a.updates,
                "seconds": dt,
                "updates_per_s": a.updates / dt,
            }
        )
    )


if __name__ == "__main__":
    main()
