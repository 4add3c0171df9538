#!/usr/bin/env python3
"""d3rlpy CPU peer of `anneal bench train`: one learner update of d3rlpy's own BC, BCQ, BEAR,
CQL or CRR (d3rlpy 2.8.1, PyTorch eager), set as close to anneal-learners' settings
(crates/learners/src/config.rs, paper appendix C.2) as d3rlpy's API permits. Same CLI and JSON
line as scripts/peers/bench_train_torch.py, so the Rust bench can call both alike.

It builds the algorithm on "cpu:0" with `create_impl` on the shapes (no dataset), makes one
fixed `TransitionMiniBatch` of `--batch` random transitions (observations, next observations,
actions and rewards uniform in [-1, 1], terminals 0, as `anneal bench train` fills its batch),
runs `--warmup` calls of the public `algo.update(batch)` and times `--updates` more, with
`torch.set_num_threads(--threads)`. `algo.update` includes d3rlpy's numpy-to-torch conversion of
the batch and its read-back of every loss as a float, as a d3rlpy training step does.

Settings (anneal's defaults, all algorithms): batch 100, gamma 0.99, Polyak 0.005 every update,
Adam (eps 1e-8) at lr 1e-3 for every network and scalar, K = `--critics` critics, each a ReLU
MLP `--hidden` (400-300) on concat(s, a) (`VectorEncoderFactory`), mean-Q (MSE) loss summed
over the critics. Per algorithm:
- bc: `policy_type="stochastic"` (a Gaussian, as anneal's π).
- bcq: VAE 750-750 (latent 2·dim A, KL weight 0.5), perturbation model 400-300 with
  `action_flexibility` Φ = 0.1, lam 0.75, N = `--cql-samples` (10) target samples,
  `rl_start_step` 0.
- bear: VAE 750-750 (KL weight 0.5), Laplacian MMD sigma 20 with 5 samples, epsilon
  (`alpha_threshold`) 0.05, initial alpha 1, lam 0.75, N = `--cql-samples` (10) target
  samples, `warmup_steps` 0 (the actor follows the critics, as the anneal bench times BEAR
  past its warm-up).
- cql: CQL(H) with a fixed weight: `alpha_learning_rate` 0 (no Lagrange step; alpha stays
  `initial_alpha` 1), `conservative_weight` 1 (anneal's `cql.alpha`), `alpha_threshold` 0,
  N = `--cql-samples` (10) samples of each proposal kind, SAC temperature learned (init 1),
  no soft/max Q backup.
- crr: 'mean exp', beta 1, max weight 20, 4 samples for the advantage's baseline, soft
  (Polyak) target updates every update.
The actor (bc, bear, cql, crr): d3rlpy's `NormalPolicy` needs an encoder with at least one
Linear layer (an empty one fails `compute_output_size`), so the smallest one is used: one
Linear dim(S) -> dim(S) with no activation, which keeps the mean affine in s like anneal's
linear Gaussian.

Where d3rlpy cannot match anneal (the JSON's "differences"), and which way each cuts the
ratio anneal / peer ("slower" = the peer does less work than anneal, so anneal looks slower):
- every algorithm: anneal also fits its behavior model β_ψ (a linear Gaussian, MLE) in each
  update; d3rlpy has none (tiny; anneal looks slower). anneal steps all losses after one
  backward pass; d3rlpy runs one backward and one optimiser step per part (VAE, critics,
  actor, scalars), with more Python dispatch (anneal looks faster). d3rlpy's K critics are K
  separate modules run one after another; anneal's are stacked (a property of the
  implementation, not of the work).
- the actor: one extra dim(S) x dim(S) Linear, and a state-dependent log-std head (a Linear
  dim(S) -> dim(A)) where anneal learns a state-independent log-std (tiny; anneal looks
  faster). bcq has no π in either.
- bc: d3rlpy's stochastic BC minimises the MSE of a reparameterised sample to the data's
  action, one network; anneal fits two linear Gaussians by likelihood (π and β): same order
  of work, both tiny, the update is dominated by overhead.
- bcq: d3rlpy's actor loss evaluates all K critics at (s, ξ(s, D(s, z))) and uses the first
  (anneal evaluates Q_1 only), its critics' weight gradients are computed in the actor's
  backward (anneal's actor sees a no-grad view of the critics), and the decoded action is not
  detached, so the backward runs through the VAE decoder too (anneal detaches it): anneal
  looks faster. anneal decodes N = 10 candidates at s, perturbs them and evaluates Q_1 on
  B·N rows and all K critics at the chosen action for its q_mean/var_q figures; d3rlpy
  decodes one action per state for its actor and computes no such figures: anneal looks
  slower (the larger of the two).
- bear: d3rlpy's BEAR actor is SAC's (tanh-squashed Gaussian, entropy term, learned
  temperature with its own backward) plus the MMD term; anneal's is a linear Gaussian with
  no tanh and no entropy (anneal looks faster). d3rlpy's actor value is min_k Q_k at one
  sample of π (K critics on B rows, weight gradients included); anneal's is min_k mean_j
  Q_k over M = 5 samples (K critics on 5·B rows, action gradients only): anneal does more
  critic rows, d3rlpy more gradient kinds (mostly anneal looks slower). d3rlpy's alpha step
  is one more backward through the MMD graph (anneal looks faster). d3rlpy's target
  subtracts temperature · log π of the chosen sample (tiny).
- cql: d3rlpy's actor is SAC's tanh-squashed Gaussian with a state-dependent log-std;
  anneal's a linear Gaussian, no tanh (tiny; anneal looks faster). d3rlpy's TD target uses
  the deterministic tanh(mean) of π at s' where anneal samples π (same cost). The actor's
  backward computes the critics' weight gradients in d3rlpy (anneal: a no-grad view), and
  the temperature has its own backward (anneal: a hand Adam step on log α): anneal looks
  faster. The regulariser is the same: 3·N·B proposal rows (N uniform, N of π at s, N of π
  at s', all at s) plus the data's B rows through the K critics, logsumexp, summed over the
  critics.
- crr: d3rlpy keeps a Polyak target actor (its forward at s' and its soft update per
  update; anneal samples the current π): anneal looks faster (tiny). d3rlpy's TD target is
  min_k Q̄_k, anneal's mean_k Q̄_k (same cost). The advantage is the same: K critics at
  4·B sampled rows and at the data's B rows, no gradient.

Prints one JSON line on stdout; everything d3rlpy, gym or structlog print goes to stderr.
"""

import argparse
import json
import os
import sys
import time

DIFFERENCES = {
    "all": (
        "anneal also fits its behavior model (linear Gaussian, MLE) each update, d3rlpy has "
        "none (tiny: anneal looks slower); d3rlpy runs one backward + optimiser step per part "
        "and K separate critic modules, anneal one backward over the summed losses and stacked "
        "critics (more dispatch in d3rlpy: anneal looks faster)"
    ),
    "actor": (
        "actor: d3rlpy's NormalPolicy needs >= 1 encoder layer, so its mean is "
        "Linear(S,S) -> Linear(S,A) without activation (affine in s like anneal's linear "
        "Gaussian, one extra SxS layer) and its log-std a Linear(S,A) head where anneal's is "
        "state-independent (tiny: anneal looks faster)"
    ),
    "bc": (
        "bc: d3rlpy fits one Gaussian by the MSE of a reparameterised sample, anneal two "
        "linear Gaussians (pi and beta) by likelihood (both tiny, overhead-bound)"
    ),
    "bcq": (
        "bcq: d3rlpy's actor loss runs all K critics (uses Q_1), computes the critics' weight "
        "gradients and backpropagates into the VAE decoder (anneal: Q_1 only, no-grad critic "
        "view, decoded action detached: anneal looks faster); anneal decodes, perturbs and "
        "scores N candidates at s (B*N rows through the decoder, perturbation net and Q_1, "
        "plus K critics at the chosen action) for its q_mean/var_q figures, d3rlpy decodes one "
        "action per state and computes no figures (anneal looks slower, the larger effect)"
    ),
    "bear": (
        "bear: d3rlpy's actor is SAC's (tanh-squashed, entropy term, learned temperature with "
        "its own backward) plus MMD, and its alpha step is an extra backward through the MMD "
        "graph (anneal looks faster); its actor value is min_k Q_k at 1 sample (K critics on "
        "B rows, weight grads too) where anneal's is min_k mean_j Q_k over M=5 samples (K "
        "critics on 5B rows, action grads only: anneal looks slower)"
    ),
    "cql": (
        "cql: d3rlpy's actor is SAC's tanh-squashed Gaussian; its TD target uses tanh(mean) "
        "of pi at s' where anneal samples (same cost); its actor backward computes the "
        "critics' weight gradients and its temperature has its own backward (anneal: no-grad "
        "critic view, hand Adam on log alpha): anneal looks faster; the regulariser is the "
        "same (3N*B proposal rows + B data rows through K critics)"
    ),
    "crr": (
        "crr: d3rlpy keeps a Polyak target actor (forward at s' + soft update; anneal "
        "samples the current pi: tiny, anneal looks faster); target min_k vs anneal's mean_k "
        "(same cost); advantage the same (K critics at 4B sampled + B data rows, no grad)"
    ),
}


def build(a, d3rlpy):
    """The d3rlpy config of `a.algo` and a short dict of what was set."""
    from d3rlpy.models.encoders import VectorEncoderFactory

    hidden = [int(h) for h in a.hidden.split(",")]
    lr = 1e-3
    n = a.cql_samples
    critic_enc = VectorEncoderFactory(hidden_units=hidden)
    # The smallest actor encoder d3rlpy accepts: one Linear S -> S, no activation (affine mean).
    actor_enc = VectorEncoderFactory(hidden_units=[a.obs], exclude_last_activation=True)
    vae_enc = VectorEncoderFactory(hidden_units=[750, 750])
    common = {"batch_size": a.batch}
    if a.algo == "bc":
        cfg = d3rlpy.algos.BCConfig(
            learning_rate=lr,
            policy_type="stochastic",
            encoder_factory=actor_enc,
            **common,
        )
        short = {"policy_type": "stochastic", "lr": lr, "actor_encoder": [a.obs]}
        return cfg, short
    q_common = {
        "critic_encoder_factory": critic_enc,
        "n_critics": a.critics,
        "gamma": 0.99,
        "tau": 0.005,
        "critic_learning_rate": lr,
        "actor_learning_rate": lr,
        **common,
    }
    if a.algo == "bcq":
        cfg = d3rlpy.algos.BCQConfig(
            actor_encoder_factory=VectorEncoderFactory(hidden_units=[400, 300]),
            imitator_encoder_factory=vae_enc,
            imitator_learning_rate=lr,
            lam=0.75,
            n_action_samples=n,
            action_flexibility=0.1,
            rl_start_step=0,
            beta=0.5,
            **q_common,
        )
        short = {
            "perturb_hidden": [400, 300],
            "vae_hidden": [750, 750],
            "action_flexibility": 0.1,
            "lam": 0.75,
            "n_action_samples": n,
            "vae_kl_weight": 0.5,
        }
    elif a.algo == "bear":
        cfg = d3rlpy.algos.BEARConfig(
            actor_encoder_factory=actor_enc,
            imitator_encoder_factory=vae_enc,
            imitator_learning_rate=lr,
            temp_learning_rate=lr,
            alpha_learning_rate=lr,
            initial_temperature=1.0,
            initial_alpha=1.0,
            alpha_threshold=0.05,
            lam=0.75,
            n_action_samples=n,
            n_target_samples=n,
            n_mmd_action_samples=5,
            mmd_kernel="laplacian",
            mmd_sigma=20.0,
            vae_kl_weight=0.5,
            warmup_steps=0,
            **q_common,
        )
        short = {
            "actor_encoder": [a.obs],
            "vae_hidden": [750, 750],
            "n_target_samples": n,
            "n_mmd_action_samples": 5,
            "mmd_kernel": "laplacian",
            "mmd_sigma": 20.0,
            "alpha_threshold": 0.05,
            "lam": 0.75,
            "warmup_steps": 0,
        }
    elif a.algo == "cql":
        cfg = d3rlpy.algos.CQLConfig(
            actor_encoder_factory=actor_enc,
            temp_learning_rate=lr,
            alpha_learning_rate=0.0,
            initial_temperature=1.0,
            initial_alpha=1.0,
            alpha_threshold=0.0,
            conservative_weight=1.0,
            n_action_samples=n,
            soft_q_backup=False,
            max_q_backup=False,
            **q_common,
        )
        short = {
            "actor_encoder": [a.obs],
            "conservative_weight": 1.0,
            "alpha_learning_rate": 0.0,
            "alpha_threshold": 0.0,
            "n_action_samples": n,
            "temp_learning_rate": lr,
        }
    else:  # crr
        cfg = d3rlpy.algos.CRRConfig(
            actor_encoder_factory=actor_enc,
            beta=1.0,
            n_action_samples=4,
            advantage_type="mean",
            weight_type="exp",
            max_weight=20.0,
            target_update_type="soft",
            update_actor_interval=1,
            **q_common,
        )
        short = {
            "actor_encoder": [a.obs],
            "beta": 1.0,
            "n_action_samples": 4,
            "advantage_type": "mean",
            "weight_type": "exp",
            "max_weight": 20.0,
            "target_update_type": "soft",
        }
    short = {
        "n_critics": a.critics,
        "critic_hidden": hidden,
        "lr": lr,
        "gamma": 0.99,
        "tau": 0.005,
        **short,
    }
    return cfg, short


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--obs", type=int, required=True)
    p.add_argument("--act", type=int, required=True)
    p.add_argument("--batch", type=int, default=100)
    p.add_argument("--critics", type=int, default=4)
    p.add_argument("--hidden", type=str, default="400,300")
    p.add_argument("--updates", type=int, default=30)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--algo", choices=["bc", "bcq", "bear", "cql", "crr"], default="cql")
    p.add_argument("--cql-samples", type=int, default=10)
    a = p.parse_args()

    # stdout carries the JSON line only: send fd 1 to stderr while d3rlpy (structlog, gym's
    # import warning, anything at the C level) runs, and restore it for the result.
    sys.stdout.flush()
    real_stdout = os.dup(1)
    os.dup2(2, 1)
    try:
        import d3rlpy
        import numpy as np
        import torch
        from d3rlpy.dataset import TransitionMiniBatch

        torch.set_num_threads(a.threads)
        torch.manual_seed(0)
        d3rlpy.seed(0)
        cfg, short = build(a, d3rlpy)
        algo = cfg.create(device="cpu:0")
        algo.create_impl((a.obs,), a.act)

        rng = np.random.default_rng(1)
        B = a.batch

        def u(*shape):
            return rng.uniform(-1.0, 1.0, size=shape).astype(np.float32)

        batch = TransitionMiniBatch(
            observations=u(B, a.obs),
            actions=u(B, a.act),
            rewards=u(B, 1),
            next_observations=u(B, a.obs),
            next_actions=u(B, a.act),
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

    parts = [DIFFERENCES["all"]]
    if a.algo != "bcq":
        parts.append(DIFFERENCES["actor"])
    parts.append(DIFFERENCES[a.algo])
    out = {
        "peer": "d3rlpy",
        "algo": a.algo,
        "d3rlpy": versions[0],
        "torch": versions[1],
        "threads": threads,
        "updates": a.updates,
        "seconds": dt,
        "updates_per_s": a.updates / dt,
        "config": {"batch_size": a.batch, **short},
        "differences": "; ".join(parts),
    }
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
