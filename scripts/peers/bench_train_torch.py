#!/usr/bin/env python3
"""PyTorch CPU peer of `anneal bench train`: the same full update as anneal-learners'
`Continuation::update` in crates/learners/src/continuation.rs (Algorithm 1 after behavior cloning), same shapes, optimiser and threads.

One update: behavior MLE step (linear Gaussian β), TD target on no-grad snapshots
(V(s') = mean_k Q̄_k(s', a') − τ KL(π‖β)), K critics stacked [K, in, out] (one bmm per
layer), actor step through the critics with ∂Q/∂a only, Polyak step of the target critics.
Three Adam optimisers (lr 1e-3, eps 1e-8). Prints one JSON line.

With --algo cql: the CQL(H) update of anneal-learners' `crate::cql` instead (SAC actor on
min_k Q_k with a learned entropy weight, TD target min_k Q̄_k(s', a'), the log-sum-exp
regulariser over N uniform actions and N samples of π at s and at s', each evaluated at s).
"""
import argparse
import json
import math
import time

import torch


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--obs", type=int, required=True)
    p.add_argument("--act", type=int, required=True)
    p.add_argument("--batch", type=int, default=100)
    p.add_argument("--critics", type=int, default=4)
    p.add_argument("--hidden", type=str, default="400,300")
    p.add_argument("--updates", type=int, default=300)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--algo", choices=["continuation", "cql"], default="continuation")
    p.add_argument("--cql-samples", type=int, default=10)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    K, B, S, A = a.critics, a.batch, a.obs, a.act
    sizes = [S + A] + [int(h) for h in a.hidden.split(",")] + [1]

    def lin_init(i, o, k=None):
        bound = 1.0 / math.sqrt(i)
        shape_w = (i, o) if k is None else (k, i, o)
        shape_b = (o,) if k is None else (k, 1, o)
        w = torch.empty(shape_w).uniform_(-bound, bound).requires_grad_()
        b = torch.empty(shape_b).uniform_(-bound, bound).requires_grad_()
        return w, b

    critic = [lin_init(i, o, K) for i, o in zip(sizes[:-1], sizes[1:])]
    target = [(w.detach().clone(), b.detach().clone()) for w, b in critic]
    actor_w, actor_b = lin_init(S, A)
    actor_ls = torch.zeros(A, requires_grad=True)
    beh_w, beh_b = lin_init(S, A)
    beh_ls = torch.zeros(A, requires_grad=True)
    critic_params = [t for wb in critic for t in wb]
    opt_c = torch.optim.Adam(critic_params, lr=1e-3, eps=1e-8)
    opt_a = torch.optim.Adam([actor_w, actor_b, actor_ls], lr=1e-3, eps=1e-8)
    opt_b = torch.optim.Adam([beh_w, beh_b, beh_ls], lr=1e-3, eps=1e-8)
    gamma, tau, rho = 0.99, 1.0, 0.005
    LOG2PI = math.log(2 * math.pi)

    def q_all(params, s, act):
        h = torch.cat([s, act], 1).unsqueeze(0).expand(K, -1, -1)
        for i, (w, b) in enumerate(params):
            h = torch.baddbmm(b, h, w)
            if i + 1 < len(params):
                h = torch.relu(h)
        return h.squeeze(-1)  # [K, B]

    def kl(m1, ls1, m2, ls2):
        return (ls2 - ls1 + (torch.exp(2 * (ls1 - ls2)) + ((m1 - m2) * torch.exp(-ls2)) ** 2) * 0.5 - 0.5).sum(1)

    s = torch.randn(B, S)
    act = torch.randn(B, A)
    r = torch.randn(B)
    s2 = torch.randn(B, S)
    done = torch.zeros(B)

    def update():
        eps = torch.randn(B, A)
        eps2 = torch.randn(B, A)
        # behavior MLE
        bm = s @ beh_w + beh_b
        bls = beh_ls.clamp(-5, 2)
        z = (act - bm) * torch.exp(-bls)
        bc_loss = -(-0.5 * z * z - bls - 0.5 * LOG2PI).sum(1).mean()
        # TD target, no graph
        with torch.no_grad():
            m2 = s2 @ actor_w + actor_b
            ls2 = actor_ls.clamp(-5, 2)
            a2 = m2 + torch.exp(ls2) * eps2
            qn = q_all(target, s2, a2).mean(0)
            v = qn - tau * kl(m2, ls2, s2 @ beh_w + beh_b, bls)
            y = r + gamma * (1 - done) * v
        q = q_all(critic, s, act)
        critic_loss = ((q - y) ** 2).mean(1).sum()
        # actor through frozen critics
        mu = s @ actor_w + actor_b
        ls = actor_ls.clamp(-5, 2)
        api = mu + torch.exp(ls) * eps
        frozen = [(w.detach(), b.detach()) for w, b in critic]
        qpi = q_all(frozen, s, api)
        k = kl(mu, ls, bm.detach(), bls.detach())
        actor_loss = (-qpi.mean(0) + tau * k).mean()
        with torch.no_grad():
            _var = qpi.var(0, unbiased=False).mean()
        opt_b.zero_grad(set_to_none=True)
        opt_c.zero_grad(set_to_none=True)
        opt_a.zero_grad(set_to_none=True)
        (bc_loss + critic_loss + actor_loss).backward()
        opt_b.step()
        opt_c.step()
        opt_a.step()
        with torch.no_grad():
            for (tw, tb), (w, b) in zip(target, critic):
                tw.mul_(1 - rho).add_(w, alpha=rho)
                tb.mul_(1 - rho).add_(b, alpha=rho)
        return critic_loss.detach().item()  # one read-back per update, like the Rust side

    N, bound, cql_alpha = a.cql_samples, 1.0, 1.0
    log_alpha = [0.0, 0.0, 0.0, 0]  # value, m, v, t: Adam on SAC's log α by hand, as in Rust

    def log_prob(m, ls, x):
        z = (x - m) * torch.exp(-ls)
        return (-0.5 * z * z - ls - 0.5 * LOG2PI).sum(1)

    def update_cql():
        eps = torch.randn(B, A)
        eps2 = torch.randn(B, A)
        u = (torch.rand(B * N, A) * 2 - 1) * bound
        e_s = torch.randn(B * N, A)
        e_s2 = torch.randn(B * N, A)
        bm = s @ beh_w + beh_b
        bls = beh_ls.clamp(-5, 2)
        bc_loss = -log_prob(bm, bls, act).mean()
        ls = actor_ls.clamp(-5, 2)
        with torch.no_grad():
            m2 = s2 @ actor_w + actor_b
            a2 = m2 + torch.exp(ls) * eps2
            y = r + gamma * (1 - done) * q_all(target, s2, a2).min(0).values
            s_rep = s.repeat_interleave(N, 0)
            s2_rep = s2.repeat_interleave(N, 0)
            mu_s = s_rep @ actor_w + actor_b
            a_s = mu_s + torch.exp(ls) * e_s
            lp_s = log_prob(mu_s, ls, a_s)
            mu_s2 = s2_rep @ actor_w + actor_b
            a_s2 = mu_s2 + torch.exp(ls) * e_s2
            lp_s2 = log_prob(mu_s2, ls, a_s2)
            lp_u = torch.full((B * N,), -A * math.log(2 * bound))
            lp = torch.cat([lp_u, lp_s, lp_s2]).view(3, B, N).permute(1, 0, 2).reshape(B, 3 * N)
        q = q_all(critic, s, act)
        td = ((q - y) ** 2).mean(1).sum()
        q_cat = q_all(critic, torch.cat([s_rep, s_rep, s_rep]), torch.cat([u, a_s, a_s2]))
        q_cat = q_cat.view(K, 3, B, N).permute(0, 2, 1, 3).reshape(K, B, 3 * N)
        reg = (torch.logsumexp(q_cat - lp, dim=2) - q).mean(1)
        critic_loss = td + cql_alpha * reg.sum()
        mu = s @ actor_w + actor_b
        api = mu + torch.exp(ls) * eps
        lp_pi = log_prob(mu, ls, api)
        frozen = [(w.detach(), b.detach()) for w, b in critic]
        qpi = q_all(frozen, s, api)
        alpha_h = math.exp(log_alpha[0])
        actor_loss = (alpha_h * lp_pi - qpi.min(0).values).mean()
        opt_b.zero_grad(set_to_none=True)
        opt_c.zero_grad(set_to_none=True)
        opt_a.zero_grad(set_to_none=True)
        (bc_loss + critic_loss + actor_loss).backward()
        opt_b.step()
        opt_c.step()
        opt_a.step()
        with torch.no_grad():
            for (tw, tb), (w, b) in zip(target, critic):
                tw.mul_(1 - rho).add_(w, alpha=rho)
                tb.mul_(1 - rho).add_(b, alpha=rho)
        g = -(lp_pi.detach().mean().item() - A)  # d/d log α of −log α (log π + H̄), H̄ = −A
        log_alpha[3] += 1
        log_alpha[1] = 0.9 * log_alpha[1] + 0.1 * g
        log_alpha[2] = 0.999 * log_alpha[2] + 0.001 * g * g
        mh = log_alpha[1] / (1 - 0.9 ** log_alpha[3])
        vh = log_alpha[2] / (1 - 0.999 ** log_alpha[3])
        log_alpha[0] -= 1e-3 * mh / (math.sqrt(vh) + 1e-8)
        return critic_loss.detach().item()

    if a.algo == "cql":
        update = update_cql  # noqa: F811

    for _ in range(a.warmup):
        update()
    t0 = time.perf_counter()
    for _ in range(a.updates):
        update()
    dt = time.perf_counter() - t0
    print(json.dumps({
        "peer": "pytorch-eager",
        "algo": a.algo,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "updates": a.updates,
        "seconds": dt,
        "updates_per_s": a.updates / dt,
    }))


if __name__ == "__main__":
    main()
