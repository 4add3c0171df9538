#!/usr/bin/env python3
"""d3rlpy CPU peer of `anneal bench train`'s Atari rows: one learner update of d3rlpy's own
DiscreteBC, DiscreteBCQ or DiscreteCQL (d3rlpy 2.8.1, PyTorch eager, `compile_graph` off), set
as close to anneal-learners' Atari baselines (crates/learners/src/discrete/{policy,bcq,cql}.rs,
losses.rs; the same updates as scripts/peers/bench_train_atari_torch.py --algo bc|bcq|cql) as
d3rlpy's API permits.

It builds the algorithm on "cpu:0" with `create_impl` on the shapes (4, 84, 84) and A =
`--actions` (no dataset), makes one fixed `TransitionMiniBatch` of `--batch` random transitions
(u8 frame stacks for observations and next observations, actions uniform in 0..A, rewards
uniform in [-1, 1], terminals 0, as `anneal bench train` fills its batch), runs `--warmup`
calls of the public `algo.update(batch)` and times `--updates` more, with
`torch.set_num_threads(--threads)`. `algo.update` includes d3rlpy's numpy-to-torch conversion of
the batch (and its observation / reward scalers) and its read-back of every loss as a float, as
a d3rlpy training step does (anneal also reads its figures back once per update).

Settings (all algorithms): batch 32; every network the Nature-DQN CNN, d3rlpy's
`PixelEncoderFactory()` with its defaults (filters [[32, 8, 4], [64, 4, 2], [64, 3, 1]], ReLU,
flatten 3136, dense 512 with ReLU, no batch norm, no dropout) and a Linear 512 -> A head
(`MeanQFunctionFactory` for Q, `CategoricalPolicy` for logits); frames scaled by 1/255
(`PixelObservationScaler`); Adam lr 6.25e-5, eps 1.5e-4, betas (0.9, 0.999)
(`AdamFactory(eps=1.5e-4)`); PyTorch's default init (U(+-1/sqrt(fan_in)) for weights and biases,
the distribution anneal uses). With a target (bcq, cql): gamma 0.99, one network
(`n_critics` 1), hard target copy every 8000 updates (`target_update_interval` 8000, so never
inside a short run), rewards clipped to [-1, 1] (`ClipRewardScaler(-1, 1)`, anneal's clip(r)),
Huber (delta 1) TD loss, d3rlpy's `compute_huber_loss`, as anneal (not MSE). Per algorithm:
- bc: `DiscreteBCConfig`, `beta` 0 (d3rlpy's logit regulariser beta * mean(logits^2), default
  0.5; anneal has none): NLL of log_softmax(logits) on the data's actions.
- bcq: `DiscreteBCQConfig(share_encoder=True, action_flexibility=0.3, beta=0.01)`: Huber(Q(s,
  a), y) + CE(imitation, a) + 0.01 mean(logits^2), y = clip(r) + gamma (1 - d) Q_target(s',
  a'), a' = argmax of the online Q at s' over the actions with G(a|s') / max G > 0.3.
- cql: `DiscreteCQLConfig(alpha=1.0)`: Huber(Q(s, a), y) + 1 * mean(logsumexp_a Q(s, .) -
  Q(s, a)), on d3rlpy's Double-DQN target (see below).

Where d3rlpy cannot match anneal (the JSON's "differences"), and which way each cuts the
ratio anneal / peer ("slower" = the peer does less work than anneal, so anneal looks slower;
"faster" = the peer does more):
- every algorithm: d3rlpy's `TransitionMiniBatch` asserts float32 arrays (its sampler's
  `from_transitions` casts the stored u8 frames to f32 when it builds a batch, outside
  `update`), so the fixed batch holds the u8 frames cast to f32 (values 0..255) and each
  `update` copies two f32 frame tensors (4 bytes a pixel; s' even for bc, which never uses it)
  into torch and divides them by 255 into new tensors; anneal converts u8 (1 byte a pixel) to
  f32 / 255 inside its update (s only for bc). Small against the CNN passes: anneal looks
  faster (more bytes copied by d3rlpy), except that the u8 -> f32 cast of d3rlpy's sampler is
  outside the timing (tiny: anneal looks slower).
- every algorithm: d3rlpy's per-update Python (train mode, the one-member ensemble wrappers,
  gamma ** intervals as a tensor, `zero_grad` filling the grads with zeros rather than
  dropping them, the grad-step counter and target check) and its read-back of each loss field
  as a float (bc: loss, imitation, regularisation; bcq: loss, td, imitator; cql: loss, td,
  conservative); anneal reads its figures back once per update (same order, tiny on CPU).
  d3rlpy also hard-copies the target at its first update (grad step 0 % 8000), which falls in
  the warm-up (keep `--warmup` >= 1).
- bc: the same network and loss; the zero-weighted logit penalty is still computed (tiny:
  anneal looks faster).
- bcq, head structure: d3rlpy's shared encoder is the whole PixelEncoder, its dense 3136 ->
  512 (ReLU) included, and the Q and imitation heads are each a Linear 512 -> A on that shared
  feature; anneal shares only the conv torso and gives each head its own dense 3136 -> 512
  (ReLU) -> A. anneal has one more 3136 x 512 layer (about 1.6M MACs a row, about a sixth of a
  CNN pass) wherever it evaluates the imitation head (anneal looks slower, per pass).
- bcq, passes: d3rlpy calls the shared encoder once per head. At s: once for the TD error and
  once for the imitation loss, two graphs, both backpropagated (the encoder's backward runs
  twice); at s' (no grad): once for the imitator and once for Q in the constrained argmax, and
  the target once. anneal: its torso once at s (both heads, one backward), once at s' (both
  heads), the target's Q head at s'. So d3rlpy does 2 CNN forward+backward and 3 no-grad CNN
  forwards where anneal does 1 and 2: anneal looks faster (the larger effect). The rest is the
  same (the 0.3 threshold: d3rlpy compares log G - max log G > log 0.3 and takes the argmax
  of (Q - min Q + 1e-5) * mask, anneal masks the others with -1e8, the same choice; Huber, CE,
  0.01 mean(logits^2)); anneal also computes its figure Q at the BCQ action at s (tiny, no
  extra pass).
- cql, target: d3rlpy's DiscreteCQL builds on DoubleDQN (`DiscreteCQLImpl(DoubleDQNImpl)`):
  a' = argmax_a of the ONLINE Q at s' (one more no-grad CNN forward at s'), y = clip(r) + gamma
  (1 - d) Q_target(s', a'); anneal's is plain DQN, max_a Q_target(s', a), the target alone:
  anneal looks faster (one forward fewer; the values differ too).
- cql, conservative term: d3rlpy's `_compute_conservative_loss` runs the online Q at s again
  rather than reusing the TD error's forward: a second CNN forward at s with grad, and the
  backward runs through both graphs; anneal uses one forward at s for both terms: anneal looks
  faster (the larger effect). So d3rlpy does 2 CNN forward+backward and 2 no-grad forwards
  where anneal does 1 and 1 (about twice the CNN work). The loss is the same (Huber delta 1,
  not MSE; alpha 1 times mean(logsumexp - Q(s, a))); anneal also computes its figure max_a Q
  (tiny).

Prints one JSON line on stdout; everything d3rlpy, gym or structlog print goes to stderr.
"""

import argparse
import json
import os
import sys
import time
from typing import Any

STACK, SIDE = 4, 84

DIFFERENCES = {
    "batch": (
        "d3rlpy's TransitionMiniBatch asserts float32 (its sampler casts the stored u8 "
        "frames to f32 outside update), so each update copies two f32 frame tensors (4 "
        "bytes/pixel; s' even for bc) into torch and divides by 255, where anneal converts "
        "u8 (1 byte/pixel) to f32/255 in its update (s only for bc): small next to the CNN "
        "passes, anneal looks faster; the u8->f32 cast is outside d3rlpy's timing (tiny, "
        "anneal looks slower)"
    ),
    "overhead": (
        "d3rlpy converts the numpy batch to torch tensors in each update and reads every "
        "loss back as a float (3 per update), plus its per-update Python (train mode, "
        "one-member ensemble wrappers, zero-filled grads, grad-step/target check), as a "
        "d3rlpy training step does; anneal reads its figures back once per update (same "
        "order, tiny); d3rlpy's step-0 target copy falls in the warm-up"
    ),
    "bc": (
        "bc: same network (PixelEncoder + Linear 512->A) and NLL loss; beta = 0, but "
        "d3rlpy still computes the zero-weighted mean(logits^2) penalty (tiny: anneal "
        "looks faster)"
    ),
    "bcq_heads": (
        "bcq heads: d3rlpy shares the whole encoder incl. its dense 3136->512 and puts a "
        "Linear 512->A on it for Q and for the imitator; anneal shares only the conv torso "
        "and gives each head its own dense 3136->512->A (about 1.6M MACs/row more per pass "
        "that computes the imitation head: anneal looks slower)"
    ),
    "bcq_passes": (
        "bcq passes: d3rlpy runs the shared encoder once per head: at s twice with grad "
        "(TD error, imitation loss; two backward graphs), at s' twice without (imitator, Q "
        "for the constrained argmax) plus the target once = 2 CNN fwd+bwd + 3 no-grad fwd; "
        "anneal: torso once at s (both heads, one backward), once at s', target Q head at "
        "s' = 1 + 2: anneal looks faster (the larger effect); threshold 0.3, Huber, CE + "
        "0.01 mean(logits^2) the same"
    ),
    "cql_target": (
        "cql target: d3rlpy's DiscreteCQL is DoubleDQN-based: a' = argmax of the online Q "
        "at s' (one more no-grad CNN forward), y = r + gamma(1-d) Q_target(s', a'); anneal "
        "uses plain DQN max_a Q_target(s', a), the target alone: anneal looks faster"
    ),
    "cql_conservative": (
        "cql conservative term: d3rlpy recomputes the online Q at s for logsumexp (a "
        "second CNN forward with grad, backward through both graphs) instead of reusing "
        "the TD forward; so 2 CNN fwd+bwd + 2 no-grad fwd vs anneal's 1 + 1: anneal looks "
        "faster (the larger effect); loss the same (Huber delta 1, not MSE; alpha 1)"
    ),
}

PARTS = {
    "bc": ["batch", "overhead", "bc"],
    "bcq": ["batch", "overhead", "bcq_heads", "bcq_passes"],
    "cql": ["batch", "overhead", "cql_target", "cql_conservative"],
}


def build(a: argparse.Namespace, d3rlpy: Any) -> Any:
    """The d3rlpy config of `a.algo`."""
    from d3rlpy.models.encoders import PixelEncoderFactory  # type: ignore[import-not-found]
    from d3rlpy.optimizers import AdamFactory  # type: ignore[import-not-found]
    from d3rlpy.preprocessing import (  # type: ignore[import-not-found]
        ClipRewardScaler,
        PixelObservationScaler,
    )

    common = {
        "batch_size": a.batch,
        "learning_rate": 6.25e-5,
        "optim_factory": AdamFactory(betas=(0.9, 0.999), eps=1.5e-4),
        "encoder_factory": PixelEncoderFactory(
            filters=[[32, 8, 4], [64, 4, 2], [64, 3, 1]],
            feature_size=512,
            activation="relu",
        ),
        "observation_scaler": PixelObservationScaler(),
    }
    if a.algo == "bc":
        return d3rlpy.algos.DiscreteBCConfig(beta=0.0, **common)
    q_common = {
        "gamma": 0.99,
        "n_critics": 1,
        "target_update_interval": 8000,
        "reward_scaler": ClipRewardScaler(low=-1.0, high=1.0),
        **common,
    }
    if a.algo == "bcq":
        return d3rlpy.algos.DiscreteBCQConfig(
            share_encoder=True, action_flexibility=0.3, beta=0.01, **q_common
        )
    return d3rlpy.algos.DiscreteCQLConfig(alpha=1.0, **q_common)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--algo", choices=["bc", "bcq", "cql"], required=True)
    p.add_argument("--actions", type=int, default=6)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--updates", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()

    # stdout carries the JSON line only: send fd 1 to stderr while d3rlpy (structlog, gym's
    # import warning, anything at the C level) runs, and restore it for the result.
    sys.stdout.flush()
    real_stdout = os.dup(1)
    os.dup2(2, 1)
    try:
        import d3rlpy  # type: ignore[import-not-found]
        import numpy as np
        import torch  # type: ignore[import-not-found]
        from d3rlpy.dataset import TransitionMiniBatch  # type: ignore[import-not-found]

        torch.set_num_threads(a.threads)
        torch.manual_seed(0)
        d3rlpy.seed(0)
        algo = build(a, d3rlpy).create(device="cpu:0")
        algo.create_impl((STACK, SIDE, SIDE), a.actions)

        rng = np.random.default_rng(1)
        B = a.batch

        def frames() -> Any:
            # u8 frame stacks, cast to f32 as d3rlpy's `from_transitions` does.
            u8 = rng.integers(0, 256, size=(B, STACK, SIDE, SIDE), dtype=np.uint8)
            return u8.astype(np.float32)

        actions = rng.integers(0, a.actions, size=(B, 1)).astype(np.float32)
        batch = TransitionMiniBatch(
            observations=frames(),
            actions=actions,
            rewards=rng.uniform(-1.0, 1.0, size=(B, 1)).astype(np.float32),
            next_observations=frames(),
            next_actions=actions.copy(),
            terminals=np.zeros((B, 1), np.float32),
            intervals=np.ones((B, 1), np.float32),
            transitions=[],
        )
        for _ in range(a.warmup):
            algo.update(batch)
        t0 = time.perf_counter()
        for _ in range(a.updates):
            algo.update(batch)
        dt = time.perf_counter() - t0
        threads = torch.get_num_threads()
        versions = (d3rlpy.__version__, torch.__version__)
    finally:
        sys.stdout.flush()
        os.dup2(real_stdout, 1)
        os.close(real_stdout)

    out = {
        "peer": "d3rlpy",
        "algo": a.algo,
        "d3rlpy": versions[0],
        "torch": versions[1],
        "threads": threads,
        "updates": a.updates,
        "seconds": dt,
        "updates_per_s": a.updates / dt,
        "seconds_per_update": dt / a.updates,
        "differences": [DIFFERENCES[k] for k in PARTS[a.algo]],
    }
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
