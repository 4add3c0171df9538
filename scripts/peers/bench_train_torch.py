#!/usr/bin/env python3
"""PyTorch CPU peer of `anneal bench train`: the same full update as anneal-learners'
`Continuation::update` in crates/learners/src/continuation.rs (Algorithm 1 after behavior
cloning), same shapes, optimiser and threads.

One update: behavior MLE step (linear Gaussian β), TD target on no-grad snapshots
(V(s') = mean_k Q̄_k(s', a') − τ KL(π‖β)), K critics stacked [K, in, out] (one bmm per
layer), actor step through the critics with ∂Q/∂a only, Polyak step of the target critics.
Three Adam optimisers (lr 1e-3, eps 1e-8). Prints one JSON line.

With --algo cql: the CQL(H) update of anneal-learners' `crate::cql` instead (SAC actor on
min_k Q_k with a learned entropy weight, TD target min_k Q̄_k(s', a'), the log-sum-exp
regulariser over N uniform actions and N samples of π at s and at s', each evaluated at s).

With --algo abm: the ABM+SVG update of anneal-learners' `crate::abm` (its critic side is
`crate::crr::critic_side`). β's MLE step; TD target mean_k Q̄_k(s', a') (K target critics
over B rows, no graph); the TD loss on the data's actions (B rows, trained); the advantage's
baseline, one no-grad pass of the online critics over m·B samples of π at s (m = 4), and
the binary weight 1[A ≥ 0]; the prior (π's linear Gaussian family) by the weighted MLE;
the actor by SVG(0) through a no-grad view of the critics at π's reparameterised sample
(B rows, ∂Q/∂a only) plus η KL(π‖prior), the prior detached. One backward pass over the
four losses, four Adams (β, π, critics, prior; lr 1e-3, eps 1e-8), the Polyak step, then
Adam on log η by hand on η (ε − mean KL(π‖prior)), ε = 0.2, log η kept in [−10, 10].

With --algo brac: the BRAC update of anneal-learners' `crate::brac` past its behavior
phase (the Rust bench starts at j0 = brac.behavior_updates), β frozen: no β loss in the
graph and no β step. The sampled (primal) KL D̂ = mean_j [log π(a_j|s) − log β(a_j|s)] over
n = 4 samples of π; TD target min_k Q̄_k(s', a') − α D̂(s') (K target critics over B rows,
no graph); the TD loss on the data's actions; the actor min_k Q_k(s, ã) through a no-grad
view of the critics (B rows) plus α D̂(s), the n samples at s reparameterised. One backward
pass, two Adams (π, critics), the Polyak step; α fixed at 1 (the default variant), or with
--brac-variant adaptive Adam on log α by hand on α (ε − mean D̂), ε = 0.05.
"""

import argparse
import itertools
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
    algos = ["continuation", "cql", "abm", "brac"]
    p.add_argument("--algo", choices=algos, default="continuation")
    p.add_argument("--cql-samples", type=int, default=10)
    # the defaults of AbmConfig and BracConfig (crates/learners/src/config.rs)
    p.add_argument("--abm-samples", type=int, default=4)
    p.add_argument("--abm-epsilon", type=float, default=0.2)
    p.add_argument("--brac-variant", choices=["fixed", "adaptive"], default="fixed")
    p.add_argument("--brac-alpha", type=float, default=1.0)
    p.add_argument("--brac-epsilon", type=float, default=0.05)
    p.add_argument("--brac-kl-samples", type=int, default=4)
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

    critic = [lin_init(i, o, K) for i, o in itertools.pairwise(sizes)]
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
        return (
            ls2
            - ls1
            + (torch.exp(2 * (ls1 - ls2)) + ((m1 - m2) * torch.exp(-ls2)) ** 2) * 0.5
            - 0.5
        ).sum(1)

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
            for (tw, tb), (w, b) in zip(target, critic, strict=True):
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
            for (tw, tb), (w, b) in zip(target, critic, strict=True):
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

    # actor_lr = critic_lr = behavior_lr = abm.prior_lr, and adam_eps
    lr, adam_eps = 1e-3, 1e-8

    def polyak():
        with torch.no_grad():
            for (tw, tb), (w, b) in zip(target, critic, strict=True):
                tw.mul_(1 - rho).add_(w, alpha=rho)
                tb.mul_(1 - rho).add_(b, alpha=rho)

    def figures(bc_loss, critic_loss, actor_loss, qpi, kl_beta, *extra):
        # update_figures (parts.rs:581): one tensor, read back once after the steps
        with torch.no_grad():
            q = qpi.detach()
            var = q.var(0, unbiased=False).mean()
            v = [bc_loss, critic_loss, actor_loss, q.mean(), kl_beta.mean(), var]
            return torch.stack([x.detach() for x in v + list(extra)])

    def scalar_adam(st, g, lo, hi):
        # ScalarAdam::step_within (parts.rs:641-654): Adam on one scalar, then kept in [lo, hi]
        st[3] += 1
        st[1] = 0.9 * st[1] + 0.1 * g
        st[2] = 0.999 * st[2] + 0.001 * g * g
        mh = st[1] / (1 - 0.9 ** st[3])
        vh = st[2] / (1 - 0.999 ** st[3])
        st[0] = min(max(st[0] - lr * mh / (math.sqrt(vh) + adam_eps), lo), hi)

    def make_update_abm():
        m, epsilon = a.abm_samples, a.abm_epsilon
        prior_w, prior_b = lin_init(S, A)  # the prior: π's linear Gaussian family
        prior_ls = torch.zeros(A, requires_grad=True)
        opt_p = torch.optim.Adam([prior_w, prior_b, prior_ls], lr=lr, eps=adam_eps)
        log_eta = [0.0, 0.0, 0.0, 0]  # value, m, v, t (abm_log_eta from 0)

        def update_abm():
            eps = torch.randn(B, A)
            eps2 = torch.randn(B, A)
            e_j = torch.randn(B * m, A)
            # policy_terms with β fitted
            bm = s @ beh_w + beh_b
            bls = beh_ls.clamp(-5, 2)
            bc_loss = -log_prob(bm, bls, act).mean()
            mu = s @ actor_w + actor_b
            ls = actor_ls.clamp(-5, 2)
            api = mu + torch.exp(ls) * eps
            with torch.no_grad():
                k_beta = kl(mu, ls, bm, bls)  # KL(π ‖ β): a figure only
            # critic_side: y = r + γ (1 − d) mean_k Q̄_k(s', a'), the TD loss on the data
            with torch.no_grad():
                m2 = s2 @ actor_w + actor_b
                a2 = m2 + torch.exp(ls) * eps2
                y = r + gamma * (1 - done) * q_all(target, s2, a2).mean(0)
            q = q_all(critic, s, act)
            critic_loss = ((q - y) ** 2).mean(1).sum()
            # the advantage's baseline: one plain pass of the online critics over m·B samples
            with torch.no_grad():
                s_rep = s.repeat_interleave(m, 0)
                a_j = (s_rep @ actor_w + actor_b) + torch.exp(ls) * e_j
                q_samples = q_all(critic, s_rep, a_j).mean(0).view(B, m)
                w = ((q.mean(0) - q_samples.mean(1)) >= 0).float()
            # the prior: maximum likelihood on the transitions with A ≥ 0
            pm = s @ prior_w + prior_b
            pls = prior_ls.clamp(-5, 2)
            prior_loss = -(log_prob(pm, pls, act) * w).sum() / w.sum().clamp_min(1.0)
            # the policy: SVG(0) through a no-grad view of the critics, η KL(π ‖ prior)
            eta = math.exp(min(max(log_eta[0], -10.0), 10.0))
            frozen = [(w_.detach(), b_.detach()) for w_, b_ in critic]
            qpi = q_all(frozen, s, api)
            k_prior = kl(mu, ls, pm.detach(), pls.detach())
            actor_loss = (-qpi.mean(0) + eta * k_prior).mean()
            fig = figures(bc_loss, critic_loss, actor_loss, qpi, k_beta, k_prior.mean())
            opt_b.zero_grad(set_to_none=True)
            opt_a.zero_grad(set_to_none=True)
            opt_c.zero_grad(set_to_none=True)
            opt_p.zero_grad(set_to_none=True)
            (bc_loss + prior_loss + actor_loss + critic_loss).backward()
            opt_b.step()
            opt_a.step()
            opt_c.step()
            polyak()
            opt_p.step()
            f = fig.tolist()  # read_figures: one read-back per update
            scalar_adam(log_eta, math.exp(log_eta[0]) * (epsilon - f[6]), -10.0, 10.0)
            return f[1]

        return update_abm

    def make_update_brac():
        n = a.brac_kl_samples
        adaptive = a.brac_variant == "adaptive"
        log_alpha = [math.log(max(a.brac_alpha, 1e-8)), 0.0, 0.0, 0]  # value, m, v, t

        def update_brac():
            alpha = math.exp(log_alpha[0]) if adaptive else a.brac_alpha
            eps = torch.randn(B, A)
            eps2 = torch.randn(B, A)
            e_next = torch.randn(B * n, A)
            e_now = torch.randn(B * n, A)
            # policy_terms with β frozen: β a constant, its loss a figure only
            with torch.no_grad():
                bm = s @ beh_w + beh_b
                bls = beh_ls.clamp(-5, 2)
                bc_loss = -log_prob(bm, bls, act).mean()
            mu = s @ actor_w + actor_b
            ls = actor_ls.clamp(-5, 2)
            api = mu + torch.exp(ls) * eps
            with torch.no_grad():
                k_beta = kl(mu, ls, bm, bls)  # KL(π ‖ β): a figure only
            # value penalty at s': y = r + γ (1 − d) (min_k Q̄_k(s', a') − α D̂(s'))
            with torch.no_grad():
                m2 = s2 @ actor_w + actor_b
                a2 = m2 + torch.exp(ls) * eps2
                s2_rep = s2.repeat_interleave(n, 0)
                mu2 = s2_rep @ actor_w + actor_b
                a2_n = mu2 + torch.exp(ls) * e_next
                lb2 = log_prob(s2_rep @ beh_w + beh_b, bls, a2_n)
                d2 = (log_prob(mu2, ls, a2_n) - lb2).view(B, n).mean(1)
                q2 = q_all(target, s2, a2).min(0).values
                y = r + gamma * (1 - done) * (q2 - alpha * d2)
            q = q_all(critic, s, act)
            critic_loss = ((q - y) ** 2).mean(1).sum()
            # policy regularisation: D̂(s) from n reparameterised samples of π at s
            s_rep = s.repeat_interleave(n, 0)
            mu_rep = mu.repeat_interleave(n, 0)
            a_n = mu_rep + torch.exp(ls) * e_now
            with torch.no_grad():
                b_rep = s_rep @ beh_w + beh_b
            lb = log_prob(b_rep, bls, a_n)
            d = (log_prob(mu_rep, ls, a_n) - lb).view(B, n).mean(1)
            frozen = [(w.detach(), b.detach()) for w, b in critic]
            qpi = q_all(frozen, s, api)
            actor_loss = (-qpi.min(0).values + alpha * d).mean()
            fig = figures(bc_loss, critic_loss, actor_loss, qpi, k_beta, d.mean())
            opt_a.zero_grad(set_to_none=True)
            opt_c.zero_grad(set_to_none=True)
            (critic_loss + actor_loss).backward()  # β frozen: no loss, no step
            opt_a.step()
            opt_c.step()
            polyak()
            f = fig.tolist()  # read_figures: one read-back per update
            if adaptive:
                scalar_adam(log_alpha, alpha * (a.brac_epsilon - f[6]), -10.0, 10.0)
            return f[1]

        return update_brac

    if a.algo == "cql":
        update = update_cql  # noqa: F811
    elif a.algo == "abm":
        update = make_update_abm()
    elif a.algo == "brac":
        update = make_update_brac()

    for _ in range(a.warmup):
        update()
    t0 = time.perf_counter()
    for _ in range(a.updates):
        update()
    dt = time.perf_counter() - t0
    print(
        json.dumps(
            {
                "peer": "pytorch-eager",
                "algo": a.algo,
                "torch": torch.__version__,
                "threads": torch.get_num_threads(),
                "updates": a.updates,
                "seconds": dt,
                "updates_per_s": a.updates / dt,
            }
        )
    )


if __name__ == "__main__":
    main()
