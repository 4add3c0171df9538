#!/usr/bin/env python3
"""PyTorch CPU peer of anneal's Atari (discrete) continuation update: the same update as
anneal-learners' `PolicyFamily::update` in crates/learners/src/discrete/policy.rs (Algorithm 1,
C.3.4, in the Regularised phase: after behavior cloning, τ = τ0 = 1), same networks, shapes,
optimisers, dtype (f32) and threads.

Every network is the Nature-DQN CNN of crates/learners/src/discrete/cnn.rs: [B, 4, 84, 84] u8
frames scaled to [0, 1], conv 8x8/4 -> 32, conv 4x4/2 -> 64, conv 3x3/1 -> 64 (ReLU), flatten
3136, dense 512 (ReLU), dense A; init U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases.

One update (policy.rs:64-158):
- s = u8 frames -> f32 / 255 (every update, as `frames_tensor`); log π(s), log β(s) (grad);
  β's cross-entropy on the data's actions.
- No grad: s' -> f32 / 255; log π(s'), log β(s'), the K target CNNs at s' (mean Q̄);
  y = clip(r, -1, 1) + γ (1 - d) Σ_a π(a|s')(Q̄(s', a) - τ log π/β).
- The K critic CNNs at s (grad; K separate networks, stacked [K, B, A]); Σ_k Huber(Q_k(s, a), y).
- π's loss Σ_a π(a|s)(τ log π/β - mean_k Q_k(s, a)) on the critics' forward at s, detached
  (no second forward), log β(s) detached; the figures anneal reports (KL, Σ_a π Q̄, var(Q^π)).
- One backward over the summed losses; three Adam optimisers (β, π, the K critics together;
  lr 6.25e-5, eps 1.5e-4, betas 0.9/0.999); one read-back of the figures. The targets' hard copy
  runs at its real frequency (every 8000 updates, learner.rs), so not in a short run.

With --algo bc, bcq, rem or cql: the Atari baselines' updates instead
(crates/learners/src/discrete/{policy,bcq,rem,cql}.rs; losses.rs), each one network (and its
hard-copied target, outside a short run), Adam as above, one backward and one read-back:
- bc: π by cross-entropy on the data's actions; no β, no critics (PolicyFamily without critics).
- bcq: discrete BCQ's network (nets.rs `BcqNet`): the shared torso, a Q head and an imitation
  head, each dense 3136 -> 512 (ReLU) -> A. No grad: the online network at s' (Q and imitation
  log-probabilities), a' = argmax of Q over the actions with G(a|s')/max G > 0.3 (others
  -1e8), the target's Q head at s'; y = clip(r) + γ (1 - d) Q_target(s', a'). Loss
  Huber(Q(s, a), y) + CE(G, a) + 0.01 mean(logits²); figures: both losses and Q at the BCQ
  action at s.
- rem: one CNN with rem_heads (200) × A outputs, heads [B, A, K]; α = u / Σ u, u ~ U(0, 1)
  fresh per update; y = clip(r) + γ (1 - d) max_a Σ_k α_k Q_target,k(s', a); loss
  Huber(Σ_k α_k Q_k(s, a), y); figures: the loss, max_a mean_k Q, var_k Q at the greedy action.
- cql: CQL(H) on the DQN loss: y = clip(r) + γ (1 - d) max_a Q_target(s', a); loss
  Huber(Q(s, a), y) + α (logsumexp Q(s, ·) - Q(s, a)), α = 1; figures: both terms, max_a Q.

With --parts: the seconds of one Nature CNN at the same batch for forward+backward (loss = the
outputs' sum, no input gradient, as the frames have none), forward alone (no grad), and one Adam
step over its parameters, and their sum over the update's passes, to show what bounds it.
Prints one JSON line.
"""

import argparse
import json
import math
import time

import torch
import torch.nn.functional as F
from torch import nn

STACK, SIDE = 4, 84


def init_uniform(*modules: nn.Module) -> None:
    """U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases (cnn.rs)."""
    with torch.no_grad():
        for m in modules:
            w = m.weight
            assert isinstance(w, torch.Tensor)
            bound = 1.0 / math.sqrt(w[0].numel())  # fan_in
            w.uniform_(-bound, bound)
            b = m.bias
            assert isinstance(b, torch.Tensor)
            b.uniform_(-bound, bound)


class Torso(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.c1 = nn.Conv2d(STACK, 32, 8, stride=4)
        self.c2 = nn.Conv2d(32, 64, 4, stride=2)
        self.c3 = nn.Conv2d(64, 64, 3, stride=1)
        init_uniform(self.c1, self.c2, self.c3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.c1(x))
        h = F.relu(self.c2(h))
        return F.relu(self.c3(h)).flatten(1)


class NatureCnn(nn.Module):
    def __init__(self, outputs: int) -> None:
        super().__init__()
        self.torso = Torso()
        self.fc = nn.Linear(64 * 7 * 7, 512)
        self.out = nn.Linear(512, outputs)
        init_uniform(self.fc, self.out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(F.relu(self.fc(self.torso(x))))


class BcqNet(nn.Module):
    """nets.rs `BcqNet`: the shared torso, a Q head and an imitation head."""

    def __init__(self, outputs: int) -> None:
        super().__init__()
        self.torso = Torso()
        self.q_fc = nn.Linear(64 * 7 * 7, 512)
        self.q_out = nn.Linear(512, outputs)
        self.i_fc = nn.Linear(64 * 7 * 7, 512)
        self.i_out = nn.Linear(512, outputs)
        init_uniform(self.q_fc, self.q_out, self.i_fc, self.i_out)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.torso(x)
        return self.q_out(F.relu(self.q_fc(h))), self.i_out(F.relu(self.i_fc(h)))

    def forward_q(self, x: torch.Tensor) -> torch.Tensor:
        return self.q_out(F.relu(self.q_fc(self.torso(x))))


def frames(u8: torch.Tensor) -> torch.Tensor:
    """`frames_tensor` (cnn.rs): u8 [B, 4, 84, 84] -> f32 in [0, 1]."""
    return u8.to(torch.float32).mul_(1.0 / 255.0)


def adam(params, lr: float, eps: float) -> torch.optim.Adam:
    return torch.optim.Adam(params, lr=lr, betas=(0.9, 0.999), eps=eps)


def bcq_action(q: torch.Tensor, logp: torch.Tensor, threshold: float) -> torch.Tensor:
    """losses.rs `bcq_action`: argmax of Q over the actions with G(a)/max G > threshold."""
    allowed = (logp - logp.max(1, keepdim=True).values).exp() > threshold
    return q.masked_fill(~allowed, -1e8).argmax(1)


def continuation_update(a: argparse.Namespace, lr: float, adam_eps: float):
    """One update of the continuation method past behavior cloning, as a closure of j."""
    K, B, A = a.critics, a.batch, a.actions
    # DiscreteConfig::default (config.rs) and the first τ after behavior cloning (τ0).
    gamma, tau, target_every = 0.99, 1.0, 8000

    actor = NatureCnn(A)
    beta = NatureCnn(A)
    critics = [NatureCnn(A) for _ in range(K)]
    targets = [NatureCnn(A).requires_grad_(False) for _ in range(K)]
    for t, c in zip(targets, critics, strict=True):
        t.load_state_dict(c.state_dict())
    opt_a = adam(actor.parameters(), lr, adam_eps)
    opt_b = adam(beta.parameters(), lr, adam_eps)
    opt_c = adam([q for c in critics for q in c.parameters()], lr, adam_eps)

    obs = torch.randint(0, 256, (B, STACK, SIDE, SIDE), dtype=torch.uint8)
    next_obs = torch.randint(0, 256, (B, STACK, SIDE, SIDE), dtype=torch.uint8)
    act = torch.randint(0, A, (B,))
    rew = torch.randn(B)
    done = torch.zeros(B)
    idx = act.view(1, B, 1).expand(K, B, 1)

    def update(j: int) -> list[float]:
        s = frames(obs)
        logp_pi = F.log_softmax(actor(s), 1)
        # Line 6: β by cross-entropy on the data's actions.
        logp_beta = F.log_softmax(beta(s), 1)
        bc_loss = -logp_beta.gather(1, act.view(B, 1)).mean()
        logp_beta = logp_beta.detach()
        # Lines 8-9: the soft TD target, no graph.
        with torch.no_grad():
            s2 = frames(next_obs)
            logp_pi2 = F.log_softmax(actor(s2), 1)
            logp_beta2 = F.log_softmax(beta(s2), 1)
            q2 = torch.stack([t(s2) for t in targets]).mean(0)
            v = (logp_pi2.exp() * (q2 - tau * (logp_pi2 - logp_beta2))).sum(1)
            y = rew.clamp(-1.0, 1.0) + gamma * (1 - done) * v
        q = torch.stack([c(s) for c in critics])  # [K, B, A]
        q_sa = q.gather(2, idx).view(K * B)
        critic_loss = F.huber_loss(q_sa, y.repeat(K), delta=1.0) * K
        # Line 11: π through the critics' values before their step, held fixed.
        q = q.detach()
        q_mean = q.mean(0)
        pi = logp_pi.exp()
        actor_loss = (pi * (tau * (logp_pi - logp_beta) - q_mean)).sum(1).mean()
        with torch.no_grad():
            pd = pi.detach()
            lp = logp_pi.detach()
            figures = torch.stack(
                [
                    critic_loss.detach(),
                    actor_loss.detach(),
                    bc_loss.detach(),
                    (pd * (lp - logp_beta)).sum(1).mean(),
                    (pd * q_mean).sum(1).mean(),
                    (pd * q.var(0, unbiased=False)).sum(1).mean(),
                ]
            )
        opt_b.zero_grad(set_to_none=True)
        opt_a.zero_grad(set_to_none=True)
        opt_c.zero_grad(set_to_none=True)
        (bc_loss + critic_loss + actor_loss).backward()
        opt_b.step()
        opt_a.step()
        opt_c.step()
        if (j + 1) % target_every == 0:
            with torch.no_grad():
                for t, c in zip(targets, critics, strict=True):
                    t.load_state_dict(c.state_dict())
        return figures.tolist()  # one read-back per update, like the Rust side

    return update


def baseline_update(algo: str, a: argparse.Namespace, lr: float, adam_eps: float):
    """One update of the Atari baseline `algo` (bc, bcq, rem, cql), as a closure of j."""
    B, A = a.batch, a.actions
    gamma, threshold, rem_heads, cql_alpha = 0.99, 0.3, 200, 1.0
    obs = torch.randint(0, 256, (B, STACK, SIDE, SIDE), dtype=torch.uint8)
    next_obs = torch.randint(0, 256, (B, STACK, SIDE, SIDE), dtype=torch.uint8)
    act = torch.randint(0, A, (B,))
    rew = torch.rand(B) * 2 - 1
    done = torch.zeros(B)
    col = act.view(B, 1)
    outputs = A * rem_heads if algo == "rem" else A
    net: nn.Module = BcqNet(A) if algo == "bcq" else NatureCnn(outputs)
    target = None
    if algo != "bc":
        target = BcqNet(A) if algo == "bcq" else NatureCnn(outputs)
        target.load_state_dict(net.state_dict())
        target.requires_grad_(False)
    opt = adam(net.parameters(), lr, adam_eps)

    def update(j: int) -> list[float]:
        s = frames(obs)
        r = rew.clamp(-1.0, 1.0)
        if algo == "bc":
            loss = -F.log_softmax(net(s), 1).gather(1, col).mean()
            figures = loss.detach().view(1)
        elif algo == "bcq":
            assert isinstance(net, BcqNet) and isinstance(target, BcqNet)
            with torch.no_grad():
                s2 = frames(next_obs)
                q2, logits2 = net(s2)
                a2 = bcq_action(q2, F.log_softmax(logits2, 1), threshold)
                qt = target.forward_q(s2)
                y = r + gamma * (1 - done) * qt.gather(1, a2.view(B, 1)).view(B)
            q, logits = net(s)
            td = F.huber_loss(q.gather(1, col).view(B), y, delta=1.0)
            imitation = F.nll_loss(F.log_softmax(logits, 1), act) + 0.01 * logits.pow(2).mean()
            loss = td + imitation
            with torch.no_grad():
                chosen = bcq_action(q, F.log_softmax(logits, 1), threshold)
                q_at = q.gather(1, chosen.view(B, 1)).mean()
                figures = torch.stack([td.detach(), imitation.detach(), q_at])
        elif algo == "rem":
            assert target is not None
            alpha = torch.rand(rem_heads).clamp_min(1.1920929e-07)
            alpha = alpha / alpha.sum()
            with torch.no_grad():
                qt = target(frames(next_obs)).view(B, A, rem_heads)
                y = r + gamma * (1 - done) * (qt * alpha).sum(2).max(1).values
            q = net(s).view(B, A, rem_heads)
            mixed = (q * alpha).sum(2)
            loss = F.huber_loss(mixed.gather(1, col).view(B), y, delta=1.0)
            with torch.no_grad():
                mean = q.mean(2)
                greedy = mean.argmax(1)
                at = q.gather(1, greedy.view(B, 1, 1).expand(B, 1, rem_heads)).view(B, rem_heads)
                figures = torch.stack(
                    [
                        loss.detach(),
                        mean.max(1).values.mean(),
                        at.var(1, unbiased=False).mean(),
                    ]
                )
        else:  # cql
            assert target is not None
            with torch.no_grad():
                y = r + gamma * (1 - done) * target(frames(next_obs)).max(1).values
            q = net(s)
            q_sa = q.gather(1, col).view(B)
            td = F.huber_loss(q_sa, y, delta=1.0)
            gap = (torch.logsumexp(q, 1) - q_sa).mean()
            loss = td + cql_alpha * gap
            figures = torch.stack([td.detach(), gap.detach(), q.detach().max(1).values.mean()])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return figures.tolist()  # one read-back per update, like the Rust side

    return update


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--actions", type=int, default=6)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--critics", type=int, default=4)
    p.add_argument("--updates", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument(
        "--algo",
        choices=["continuation", "bc", "bcq", "rem", "cql"],
        default="continuation",
    )
    p.add_argument("--parts", action="store_true", help="also time one CNN's parts")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    # DiscreteConfig::default (config.rs).
    lr, adam_eps = 6.25e-5, 1.5e-4
    if a.algo == "continuation":
        update = continuation_update(a, lr, adam_eps)
    else:
        update = baseline_update(a.algo, a, lr, adam_eps)
    j = 0
    for _ in range(a.warmup):
        update(j)
        j += 1
    t0 = time.perf_counter()
    for _ in range(a.updates):
        update(j)
        j += 1
    dt = time.perf_counter() - t0
    out: dict[str, object] = {
        "peer": "pytorch-eager",
        "algo": f"atari-{a.algo}",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "updates": a.updates,
        "seconds": dt,
        "updates_per_s": a.updates / dt,
        "seconds_per_update": dt / a.updates,
    }
    if a.parts:
        K, B, A = a.critics, a.batch, a.actions
        net = NatureCnn(A)
        opt = adam(net.parameters(), lr, adam_eps)
        x = frames(torch.randint(0, 256, (B, STACK, SIDE, SIDE), dtype=torch.uint8))

        def timed(f) -> float:
            for _ in range(a.warmup):
                f()
            t = time.perf_counter()
            for _ in range(a.updates):
                f()
            return (time.perf_counter() - t) / a.updates

        def fwd_bwd() -> None:
            net.zero_grad(set_to_none=True)
            net(x).sum().backward()

        def fwd() -> None:
            with torch.no_grad():
                net(x)

        fb = timed(fwd_bwd)
        fo = timed(fwd)
        st = timed(opt.step)  # the gradients of the last fwd_bwd stay in place
        # Trained: π, β, the K critics at s. Forward only: π, β, the K targets at s'.
        trained, forward_only = K + 2, K + 2
        out["cnn_fwd_bwd_s"] = fb
        out["cnn_fwd_s"] = fo
        out["cnn_adam_s"] = st
        out["parts_sum_s"] = trained * (fb + st) + forward_only * fo
    print(json.dumps(out))


if __name__ == "__main__":
    main()
