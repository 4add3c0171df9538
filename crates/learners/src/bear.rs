//! Bootstrapping error accumulation reduction (Kumar et al. 2019), the paper's BEAR baseline
//! (C.2.2), on the learner's critic ensemble, linear Gaussian policy, data and checkpoints.
//!
//! One update (after the official `BEAR.train`, github.com/aviralkumar2907/BEAR, `mode='auto'`,
//! `version='0'`):
//! 1. The VAE of the data's actions (`crate::models::Vae`), as in BCQ.
//! 2. Critics: N = `bcq_samples` actions `a'_j = μ(s') + σ ε_j` of π per next state,
//!    `y = r + γ (1 − terminal) max_j [λ min_k Q̄_k(s', a'_j) + (1 − λ) max_k Q̄_k(s', a'_j)]`
//!    (`crate::bcq::soft_clipped_max`, λ = `target_lambda`), on plain tensors; loss
//!    `Σ_k mean (Q_k(s, a) − y)²`.
//! 3. Actor π_θ: M = `bear_mmd_samples` reparameterised samples `y_j` of π(·|s) and M decoded
//!    VAE samples `x_j = D(s, z_j)` (latents clipped to `[−0.5, 0.5]`, detached); the support
//!    matching distance [`mmd`] per state (Laplacian or Gaussian kernel of width σ =
//!    `bear_mmd_sigma`, the official `mmd_loss_laplacian` / `mmd_loss_gaussian`); the value
//!    term `Q(s) = min_k mean_j Q_k(s, y_j)` (the official order: the mean over samples, then
//!    the minimum over the ensemble) through a no-grad view of the critics. The loss is
//!    `mean α·mmd` during the warm-up (`bear_warmup` updates, the official first 20 epochs)
//!    and `mean (−Q + α·mmd)` afterwards.
//! 4. β_ψ by maximum likelihood, as in every algorithm here (it feeds the KL figure).
//! 5. One backward pass over the sum of the losses; Adam steps of β, π, the critics (then
//!    their Polyak target) and the VAE (`vae_lr`).
//! 6. The Lagrange multiplier α = exp(log α), `bear_log_alpha` in `scalars.json`: the official
//!    `lagrange_loss = −(−Q + α (mmd − ε)).mean()` is descended in log α (Adam at `actor_lr`,
//!    the official 1e-3), i.e. the gradient `−α (mean mmd − ε)`: α rises while the MMD
//!    exceeds ε = `bear_epsilon`; log α is then clamped to `[−5, 10]` (the official
//!    `lagrange_thresh`). Every update, the warm-up included, as in the official code.
//!
//! The figures `q_mean` / `var_q` are the critics at π's first sample `a = μ(s) + σ ε`
//! (`Noise::eps`, the learner's usual a~π; the official `std_q` is also taken at the first
//! sample); `kl` is KL(π ‖ β_ψ).
//!
//! Where this differs from the official code: K = `num_critics` (4) critics instead of 2; the
//! actor is the paper's linear Gaussian policy (no tanh), so the MMD compares π's actions with
//! the VAE's decoded actions `b tanh(·)` in action space (the official code compares the
//! pre-tanh outputs of its tanh-Gaussian actor and of the decoder); the critics' target samples
//! the current π (the official code keeps a Polyak target of the actor); the ensemble-variance
//! penalty of the actor's loss (`_lambda · sqrt((1 − δ)/δ) · std_q`, `use_ensemble`) is not
//! used; log α starts at 0 (the official draws it from N(0, 1)); all losses take one backward
//! pass on this update's networks (the official code steps the VAE, the critics and the actor
//! in turn).

use crate::algorithm::{baseline_phase, warmup_schedule, Algorithm, Content, Noise, UpdateStats};
use crate::config::{Algo, MmdKernel, TrainConfig};
use crate::models::{clipped_latent, export, PolicyExport, Vae};
use crate::monitor::{Phase, TauSchedule};
use crate::parts::{
    concat_rows, floats_of, fused_td_step, policy_terms, read_figures, repeat_rows,
    soft_clipped_max, soft_clipped_max_numbers, to_vec, update_figures, CriticLoss, Critics, Ctx,
    Draws, NamedScalar, Policies, Trained, POLICY_FILES,
};
use crate::LearnerError;
use anneal_datasets::sample::Batch;
use burn::module::Module;
use burn::prelude::*;
use std::path::Path;

/// The name of log α in `scalars.json`.
pub const LOG_ALPHA: &str = "bear_log_alpha";

/// How many extra standard normals one update draws: the VAE's ε `[B, L]`, π's N target
/// samples at s' `[B·N, A]`, π's samples 2..M at s `[B, M − 1, A]` (the first is `Noise::eps`)
/// and the latents of the M VAE samples at s `[B·M, L]` (L = 2·dim A).
pub fn noise_len(cfg: &TrainConfig, batch: usize, act_dim: usize) -> usize {
    let (n, m, latent) = (cfg.bear.samples, cfg.bear.mmd_samples, 2 * act_dim);
    batch * (latent + n * act_dim + m.saturating_sub(1) * act_dim + m * latent)
}

/// The mean kernel value between the sample sets of each state: `mean_{j,j'} k(a_j, b_j')`
/// for `a [B, N, A]`, `b [B, M, A]`; `[B]`.
fn mean_kernel(a: Tensor<3>, b: Tensor<3>, kernel: MmdKernel, sigma: f64) -> Tensor<1> {
    let [bs, n, ad] = a.dims();
    let m = b.dims()[1];
    let diff = a.unsqueeze_dim::<4>(2).expand([bs, n, m, ad])
        - b.unsqueeze_dim::<4>(1).expand([bs, n, m, ad]); // [B, N, M, A]
    let dist = match kernel {
        MmdKernel::Laplacian => diff.abs(),
        MmdKernel::Gaussian => diff.square(),
    }
    .sum_dim(3); // [B, N, M, 1]
    dist.div_scalar(-2.0 * sigma)
        .exp()
        .reshape([bs, n * m])
        .mean_dim(1)
        .squeeze_dim::<1>(1)
}

/// BEAR's MMD between the sample sets of each state, `x [B, M, A]` (the VAE's) and
/// `y [B, M', A]` (π's): `sqrt(mean k(x, x') + mean k(y, y') − 2 mean k(x, y) + 1e−6)` with
/// the Laplacian kernel `exp(−‖x − y‖₁ / (2σ))` or the Gaussian `exp(−‖x − y‖² / (2σ))`
/// (the official `mmd_loss_laplacian` / `mmd_loss_gaussian`); `[B]`.
pub fn mmd(x: Tensor<3>, y: Tensor<3>, kernel: MmdKernel, sigma: f64) -> Tensor<1> {
    let kxx = mean_kernel(x.clone(), x.clone(), kernel, sigma);
    let kyy = mean_kernel(y.clone(), y.clone(), kernel, sigma);
    let kxy = mean_kernel(x, y, kernel, sigma);
    (kxx + kyy - kxy.mul_scalar(2.0)).add_scalar(1e-6).sqrt()
}

/// BEAR: π, β, the critic ensemble, the VAE of the data's actions and log α.
pub struct Bear {
    pub ctx: Ctx,
    pub pol: Policies,
    pub critics: Critics,
    pub vae: Trained<Vae>,
    pub log_alpha: NamedScalar,
    /// The warm-up of `bear_warmup` updates (the actor on the MMD alone).
    pub schedule: TauSchedule,
}

impl Bear {
    /// The VAE from seed + 11. With `fused` the critics run on the fused CPU engine.
    pub fn new(ctx: Ctx, seed: u64, fused: bool) -> Self {
        let cfg = &ctx.cfg;
        let vae = Vae::init(
            &cfg.bear.vae_hidden,
            cfg.action_bound,
            ctx.obs_dim,
            ctx.act_dim,
            seed.wrapping_add(11),
            &ctx.device,
        );
        Bear {
            pol: Policies::init(&ctx, seed),
            critics: Critics::init(&ctx, seed, fused),
            vae: Trained::new(&ctx, vae, cfg.bear.vae_lr),
            log_alpha: NamedScalar::new(LOG_ALPHA, 0.0),
            schedule: warmup_schedule(cfg.bear.warmup, cfg.tau_every),
            ctx,
        }
    }

    /// One BEAR update (module doc).
    fn step(&mut self, j: u64, batch: &Batch, noise: &Noise) -> UpdateStats {
        let (ctx, pol, critics) = (&self.ctx, &mut self.pol, &mut self.critics);
        let cfg = &ctx.cfg;
        let (b, od, ad) = (batch.size, ctx.obs_dim, ctx.act_dim);
        let (n, m) = (cfg.bear.samples, cfg.bear.mmd_samples);
        let p = ctx.plain.clone();
        let dev = ctx.device.clone();
        let terms = policy_terms(
            ctx,
            &pol.actor.module,
            &pol.behavior.module,
            batch,
            noise,
            true,
        );
        let vae = &self.vae.module;
        let lat = vae.latent;
        let mut d = Draws::new(&noise.extra);
        let log_alpha = self.log_alpha.adam.value.clamp(-5.0, 10.0);
        let alpha = log_alpha.exp();

        // ── 1. The VAE of the data's actions. ──
        let eps = ctx.tensor2(d.take(b * lat), b, lat, &dev);
        let vae_loss = vae.loss(terms.s.clone(), terms.a.clone(), eps);

        // ── 2. Critics: y = r + γ (1 − terminal) max_j soft-clipped Q̄(s', a'_j), a'_j ~ π. ──
        let actor_p = pol.actor.module.valid();
        let s2_rep = repeat_rows(ctx.tensor2(&batch.next_obs, b, od, &p), n);
        let e2 = ctx.tensor2(d.take(b * n * ad), b * n, ad, &p);
        let a2 = actor_p.mean(s2_rep.clone()) + actor_p.log_std().exp().unsqueeze::<2>() * e2;
        // ── 3. The actor: M samples of π (the first is terms.a_pi) against M of the VAE. ──
        let mut e = vec![ctx.tensor2(&noise.eps, b, ad, &dev).reshape([b, 1, ad])];
        if m > 1 {
            let rest = ctx.tensor2(d.take(b * (m - 1) * ad), b, (m - 1) * ad, &dev);
            e.push(rest.reshape([b, m - 1, ad]));
        }
        let e = Tensor::cat(e, 1); // [B, M, A]
        let y_pi = terms.mu.clone().unsqueeze_dim::<3>(1)
            + terms.log_std.clone().exp().reshape([1, 1, ad]) * e; // [B, M, A]
        let s_rep_p = repeat_rows(ctx.tensor2(&batch.obs, b, od, &p), m);
        let z = ctx.tensor2(&clipped_latent(d.take(b * m * lat)), b * m, lat, &p);
        let x_vae = Tensor::<3>::from_inner(vae.valid().decode(s_rep_p, z).reshape([b, m, ad]));
        let mmd_s = mmd(x_vae, y_pi.clone(), cfg.bear.kernel, cfg.bear.mmd_sigma); // [B]
        let warm = matches!(self.schedule.phase(j), Phase::BehaviorCloning);
        let lambda = cfg.bear.target_lambda;
        let side = critics.bear_side(ctx, batch, (s2_rep, a2), &terms.s, &y_pi, lambda, !warm);
        let actor_loss = if warm {
            mmd_s.clone().mul_scalar(alpha).mean()
        } else {
            (side.q_value.neg() + mmd_s.clone().mul_scalar(alpha)).mean()
        };

        let figures = update_figures(
            &terms.bc_loss,
            &side.critic_loss.figure(&dev),
            &actor_loss,
            side.q_first,
            terms.kl,
            vec![mmd_s.detach().mean()],
        );

        // ── 4–5. One backward pass over the sum; each loss reaches only its own parameters. ──
        // (The fused engine's critics have stepped already.)
        let mut grads = side
            .critic_loss
            .add_to(terms.bc_loss + vae_loss + actor_loss)
            .backward();
        pol.step(&mut grads);
        critics.step(&mut grads, cfg.polyak);
        self.vae.step(&mut grads);

        let (mut stats, [mmd_mean]) = read_figures::<1>(figures);
        if let (Some(q), false) = (side.mean_q_value, warm) {
            // The fused engine's value term in the graph is a surrogate with the gradient of
            // `min_k mean_j Q_k(s, y_j)`; the figure is the value of the real loss.
            stats.actor_loss = -q + alpha * mmd_mean;
        }
        // ── 6. The dual step: d(−lagrange_loss)/d log α = −α (mean mmd − ε). ──
        let (lr, adam_eps, thr) = (cfg.actor_lr, cfg.adam_eps, cfg.bear.epsilon);
        let la = &mut self.log_alpha.adam;
        la.step_within(-alpha * (mmd_mean - thr), lr, adam_eps, -5.0, 10.0);
        stats
    }
}

impl Algorithm for Bear {
    fn algo(&self) -> Algo {
        Algo::Bear
    }
    fn noise(&self) -> Noise {
        let cfg = &self.ctx.cfg;
        let ad = self.ctx.act_dim;
        Noise::with_extra(cfg.batch_size, ad, noise_len(cfg, cfg.batch_size, ad))
    }
    fn update(&mut self, j: u64, batch: &Batch, noise: &Noise) -> UpdateStats {
        self.step(j, batch, noise)
    }
    fn schedule(&self) -> &TauSchedule {
        &self.schedule
    }
    fn schedule_mut(&mut self) -> &mut TauSchedule {
        &mut self.schedule
    }
    fn phase_name(&self, phase: Phase) -> String {
        baseline_phase(Algo::Bear, phase)
    }
    fn save(&self, dir: &Path) -> Result<(), LearnerError> {
        self.pol.save(dir)?;
        self.critics.save(&self.ctx, dir)?;
        self.vae.save(dir, "vae")?;
        self.log_alpha.save(dir)
    }
    fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        self.pol.load(dir)?;
        self.critics.load(&self.ctx, dir)?;
        self.vae.load(dir, "vae")?;
        self.log_alpha.load(dir)
    }
    fn acting_files(&self) -> &'static [&'static str] {
        &POLICY_FILES
    }
    fn actor(&self) -> Option<PolicyExport> {
        Some(export(&self.pol.actor.module))
    }
    fn behavior(&self) -> PolicyExport {
        export(&self.pol.behavior.module)
    }
    fn content(&self) -> Content {
        let mut floats = Vec::new();
        self.pol.push_floats(&mut floats);
        self.critics.push_floats(&self.ctx, &mut floats);
        floats_of(&self.vae.module, &mut floats);
        Content {
            floats,
            scalars: vec![(LOG_ALPHA, self.log_alpha.adam.value)],
        }
    }
}

/// BEAR's critic side of one update.
struct BearSide {
    /// `Σ_k mean (Q_k(s, a) − y)²`: in the graph (burn), or its value (fused, stepped).
    critic_loss: CriticLoss,
    /// The actor's value term `min_k mean_j Q_k(s, y_j)` per state through a no-grad view
    /// (burn), or the surrogate `Σ_j y_j · ∂/∂y_j` of it with its gradient (fused), `[B]`.
    q_value: Tensor<1>,
    /// The fused engine's `mean_b min_k mean_j Q_k(s, y_j)`, the value its surrogate stands for.
    mean_q_value: Option<f64>,
    /// Every critic at π's first sample of each state, before the step, `[K, B]`.
    q_first: Tensor<2>,
}

impl Critics {
    /// BEAR's uses of the critics, on the weights before this update's step: the target
    /// `y = r + γ (1 − terminal) max_j soft-clipped Q̄(s′, a′_j)` from `next = (s′ rows, a′_j)`
    /// (plain, `[B·N, ·]`) and the TD step toward it; and the critics at π's M samples `y_pi`
    /// `[B, M, A]` at `s` (the value term's gradient only `with_grad`).
    #[allow(clippy::too_many_arguments)]
    fn bear_side(
        &mut self,
        ctx: &Ctx,
        batch: &Batch,
        next: (Tensor<2>, Tensor<2>),
        s: &Tensor<2>,
        y_pi: &Tensor<3>,
        lambda: f64,
        with_grad: bool,
    ) -> BearSide {
        let (b, od, ad) = (batch.size, ctx.obs_dim, ctx.act_dim);
        let n = next.0.dims()[0] / b;
        let m = y_pi.dims()[1];
        match self {
            Critics::Burn(c) => {
                let k = c.q().num_critics();
                let q2 = c.target.forward(next.0, next.1); // [K, B·N]
                let y = ctx.bootstrap(batch, soft_clipped_max(q2, lambda, n));
                let (s_t, a_t) = ctx.states_actions(batch);
                let (critic_loss, _) = c.td_loss(s_t, a_t, y);
                let q_pi = c
                    .no_grad()
                    .forward(repeat_rows(s.clone(), m), y_pi.clone().reshape([b * m, ad]))
                    .reshape([k, b, m]);
                let q_value = q_pi
                    .clone()
                    .mean_dim(2)
                    .reshape([k, b])
                    .min_dim(0)
                    .reshape([b]);
                BearSide {
                    critic_loss: CriticLoss::InGraph(critic_loss),
                    q_value,
                    mean_q_value: None,
                    q_first: q_pi.narrow(2, 0, 1).reshape([k, b]),
                }
            }
            Critics::Fused(f) => {
                let k = f.num_critics();
                let x2 = concat_rows(&to_vec(next.0), od, &to_vec(next.1), ad, b * n);
                let q2 = f.forward_all(&x2, b * n, true);
                let y = ctx.bootstrap_numbers(batch, &soft_clipped_max_numbers(&q2, k, lambda, n));
                // The actor's view at the B·M samples (row b·M + j), then the step.
                let s_rep: Vec<f32> = batch
                    .obs
                    .chunks_exact(od)
                    .flat_map(|r| std::iter::repeat_n(r, m).flatten().copied())
                    .collect();
                let y_rows = y_pi.clone().reshape([b * m, ad]);
                let x_pi = concat_rows(&s_rep, od, &to_vec(y_rows.clone().inner()), ad, b * m);
                let q_pi = f.forward_all(&x_pi, b * m, false); // k-major [K × B·M]
                let mut best = vec![0usize; b];
                let mut value = vec![0.0f64; b];
                for (r, (bk, v)) in best.iter_mut().zip(value.iter_mut()).enumerate() {
                    let mean = |c: usize| {
                        q_pi[c * b * m + r * m..c * b * m + (r + 1) * m]
                            .iter()
                            .sum::<f32>()
                            / m as f32
                    };
                    let (kbest, vbest) = (0..k)
                        .map(|c| (c, mean(c)))
                        .min_by(|x, y| x.1.total_cmp(&y.1))
                        .expect("K ≥ 1");
                    *bk = kbest;
                    *v = vbest as f64;
                }
                let q_value = if with_grad {
                    let mut w = vec![0.0f32; k * b * m];
                    for (r, &bk) in best.iter().enumerate() {
                        w[bk * b * m + r * m..bk * b * m + (r + 1) * m].fill(1.0 / m as f32);
                    }
                    let g = f.input_grad(&x_pi, b * m, od, &w);
                    ctx.actor_surrogate(&y_rows, &g)
                        .reshape([b, m])
                        .sum_dim(1)
                        .reshape([b])
                } else {
                    Tensor::zeros([b], &ctx.device)
                };
                let first: Vec<f32> = (0..k)
                    .flat_map(|c| (0..b).map(move |r| (c, r)))
                    .map(|(c, r)| q_pi[c * b * m + r * m])
                    .collect();
                let critic_loss = fused_td_step(f, ctx, batch, &y);
                BearSide {
                    critic_loss: CriticLoss::Stepped(critic_loss),
                    q_value,
                    mean_q_value: Some(value.iter().sum::<f64>() / b as f64),
                    q_first: Tensor::from_inner(Tensor::<2>::from_data(
                        TensorData::new(first, [k, b]),
                        &ctx.plain,
                    )),
                }
            }
        }
    }
}
