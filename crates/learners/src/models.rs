//! The networks (appendix C.2): a Gaussian policy with a linear mean (the paper's) or an MLP
//! mean and a state-independent learned log-std, used for both π_θ and the behavior model
//! β_ψ; and the ensemble of K critics on concat(s, a).
//!
//! The ensemble is one module whose weights are stacked `[K, in, out]`: one batched matmul per
//! layer evaluates all K critics, instead of K small ones (the ensemble's layout is the hot
//! path's main lever). Initialisation is PyTorch's `nn.Linear` default,
//! `U(-1/√in, 1/√in)` for weights and biases, drawn from our own seeded RNG so that a run is a
//! function of its seed.

use crate::config::{PolicyKind, TrainConfig};
use burn::module::{Module, ModuleMapper, Param, ParamId};
use burn::prelude::*;
use rand::{Rng, SeedableRng};

/// `module` with parameter ids that depend only on `seed` and the parameters' order, in place
/// of burn's random ones. Records and optimiser states carry these ids, so with them two runs
/// with the same settings write byte-identical checkpoints (and a user can compare runs by
/// hash). Ids only need to be distinct within one module (each has its own optimiser); every
/// network's `init` ends with this.
pub fn stable_ids<M: Module>(module: M, seed: u64) -> M {
    struct Ids {
        base: u64,
        next: u64,
    }
    impl Ids {
        fn id(&mut self) -> ParamId {
            self.next += 1;
            ParamId::from(anneal_datasets::collect::splitmix64_finish(
                self.base ^ self.next.wrapping_mul(0x9E37_79B9_7F4A_7C15),
            ))
        }
    }
    impl ModuleMapper for Ids {
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (_, t, m) = p.consume();
            Param::from_mapped_value(self.id(), t, m)
        }
        fn map_int<const D: usize>(&mut self, p: Param<Tensor<D, Int>>) -> Param<Tensor<D, Int>> {
            let (_, t, m) = p.consume();
            Param::from_mapped_value(self.id(), t, m)
        }
        fn map_bool<const D: usize>(
            &mut self,
            p: Param<Tensor<D, Bool>>,
        ) -> Param<Tensor<D, Bool>> {
            let (_, t, m) = p.consume();
            Param::from_mapped_value(self.id(), t, m)
        }
    }
    module.map(&mut Ids {
        base: anneal_datasets::collect::splitmix64_finish(seed),
        next: 0,
    })
}

fn uniform(rng: &mut rand::rngs::StdRng, n: usize, bound: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-bound..bound)).collect()
}

/// An affine layer `x W + b`, `W: [in, out]`.
#[derive(Module, Debug)]
pub struct Dense {
    pub w: Param<Tensor<2>>,
    pub b: Param<Tensor<1>>,
}

impl Dense {
    pub(crate) fn init(
        rng: &mut rand::rngs::StdRng,
        inp: usize,
        out: usize,
        device: &Device,
    ) -> Self {
        let bound = 1.0 / (inp as f32).sqrt();
        let w = Tensor::from_data(
            TensorData::new(uniform(rng, inp * out, bound), [inp, out]),
            device,
        );
        let b = Tensor::from_data(TensorData::new(uniform(rng, out, bound), [out]), device);
        Dense {
            w: Param::from_tensor(w),
            b: Param::from_tensor(b),
        }
    }
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        x.matmul(self.w.val()) + self.b.val().unsqueeze::<2>()
    }
}

/// `N(μ(s), diag exp(log_std)²)` with μ linear (one layer) or an MLP; log_std is a learned
/// vector, independent of the state.
#[derive(Module, Debug)]
pub struct GaussianPolicy {
    pub layers: Vec<Dense>,
    pub log_std: Param<Tensor<1>>,
    #[module(skip)]
    log_std_min: f64,
    #[module(skip)]
    log_std_max: f64,
    /// The log-std is held where it is (`TrainConfig::actor_log_std`): no gradient reaches it.
    #[module(skip)]
    fixed: bool,
}

impl GaussianPolicy {
    pub fn init(
        cfg: &TrainConfig,
        obs_dim: usize,
        act_dim: usize,
        seed: u64,
        device: &Device,
    ) -> Self {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut sizes = vec![obs_dim];
        if cfg.policy == PolicyKind::Mlp {
            sizes.extend(&cfg.policy_hidden);
        }
        sizes.push(act_dim);
        let layers = sizes
            .windows(2)
            .map(|w| Dense::init(&mut rng, w[0], w[1], device))
            .collect();
        let log_std = Tensor::from_data(
            TensorData::new(vec![cfg.init_log_std as f32; act_dim], [act_dim]),
            device,
        );
        let p = GaussianPolicy {
            layers,
            log_std: Param::from_tensor(log_std),
            log_std_min: cfg.log_std_min,
            log_std_max: cfg.log_std_max,
            fixed: false,
        };
        stable_ids(p, seed)
    }

    /// This policy with its log-std set to `v` in every dimension and held there (the same
    /// parameter, so its id and optimiser state stay; no gradient reaches it from now on).
    pub fn with_fixed_log_std(mut self, v: f64) -> Self {
        let dims = self.log_std.val().dims();
        self.log_std = self.log_std.map(|t| {
            let device = t.device();
            Tensor::from_data(TensorData::new(vec![v as f32; dims[0]], dims), &device)
        });
        self.fixed = true;
        self
    }

    /// Whether the log-std is held fixed ([`GaussianPolicy::with_fixed_log_std`]).
    pub fn log_std_fixed(&self) -> bool {
        self.fixed
    }

    /// The mean `[B, A]` for observations `[B, S]`.
    pub fn mean(&self, obs: Tensor<2>) -> Tensor<2> {
        let n = self.layers.len();
        let mut x = obs;
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(x);
            if i + 1 < n {
                x = burn::tensor::activation::relu(x);
            }
        }
        x
    }

    /// The log-std `[A]`, clamped to the configured range.
    pub fn log_std(&self) -> Tensor<1> {
        if self.fixed {
            // Detached before anything is computed from it: a node on the parameter that no
            // backward pass reaches would pile up in the graph and slow every later update.
            return self.log_std.val().detach();
        }
        self.log_std.val().clamp(self.log_std_min, self.log_std_max)
    }
}

/// K critics `Q_k(s, a)`, MLPs on concat(s, a) with ReLU, weights stacked `[K, in, out]`.
#[derive(Module, Debug)]
pub struct CriticEnsemble {
    pub w: Vec<Param<Tensor<3>>>,
    pub b: Vec<Param<Tensor<3>>>,
}

impl CriticEnsemble {
    pub fn init(
        cfg: &TrainConfig,
        obs_dim: usize,
        act_dim: usize,
        seed: u64,
        device: &Device,
    ) -> Self {
        let k = cfg.num_critics;
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let mut sizes = vec![obs_dim + act_dim];
        sizes.extend(&cfg.critic_hidden);
        sizes.push(1);
        let (mut w, mut b) = (Vec::new(), Vec::new());
        for s in sizes.windows(2) {
            let (i, o) = (s[0], s[1]);
            let bound = 1.0 / (i as f32).sqrt();
            let wt = Tensor::from_data(
                TensorData::new(uniform(&mut rng, k * i * o, bound), [k, i, o]),
                device,
            );
            let bt = Tensor::from_data(
                TensorData::new(uniform(&mut rng, k * o, bound), [k, 1, o]),
                device,
            );
            w.push(Param::from_tensor(wt));
            b.push(Param::from_tensor(bt));
        }
        stable_ids(CriticEnsemble { w, b }, seed)
    }

    pub fn num_critics(&self) -> usize {
        self.w[0].val().dims()[0]
    }

    /// All K values for each row: `[K, B]`.
    pub fn forward(&self, obs: Tensor<2>, act: Tensor<2>) -> Tensor<2> {
        let x = Tensor::cat(vec![obs, act], 1);
        let [bsz, inp] = x.dims();
        let k = self.num_critics();
        let mut h: Tensor<3> = x.unsqueeze::<3>().expand([k, bsz, inp]);
        let n = self.w.len();
        for i in 0..n {
            h = h.matmul(self.w[i].val()) + self.b[i].val();
            if i + 1 < n {
                h = burn::tensor::activation::relu(h);
            }
        }
        h.reshape([k, bsz])
    }

    /// Polyak averaging `target ← (1 − ρ) target + ρ online`, on plain (non-autodiff) tensors.
    pub fn polyak_toward(self, online: &CriticEnsemble, rho: f64) -> Self {
        let mix = |t: Vec<Param<Tensor<3>>>, o: &[Param<Tensor<3>>]| -> Vec<Param<Tensor<3>>> {
            t.into_iter()
                .zip(o)
                .map(|(t, o)| {
                    let src = o.val().inner();
                    t.map(|x| x.mul_scalar(1.0 - rho) + src.mul_scalar(rho))
                })
                .collect()
        };
        CriticEnsemble {
            w: mix(self.w, &online.w),
            b: mix(self.b, &online.b),
        }
    }
}

/// A ReLU MLP `in → hidden… → out` (no activation on the output), PyTorch's default init.
#[derive(Module, Debug)]
pub struct Mlp {
    pub layers: Vec<Dense>,
}

impl Mlp {
    pub fn init(sizes: &[usize], seed: u64, device: &Device) -> Self {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let m = Mlp {
            layers: sizes
                .windows(2)
                .map(|w| Dense::init(&mut rng, w[0], w[1], device))
                .collect(),
        };
        crate::models::stable_ids(m, seed)
    }
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let n = self.layers.len();
        let mut h = x;
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(h);
            if i + 1 < n {
                h = burn::tensor::activation::relu(h);
            }
        }
        h
    }
}

/// The conditional VAE of the data's actions of BCQ and BEAR (both official codes): encoder
/// `(s, a) → (μ_z, log σ_z)`, decoder `(s, z) → b · tanh(·)`, latent size 2·dim(A); trained on
/// `‖D(s, z) − a‖² + ½ KL(N(μ_z, σ_z²) ‖ N(0, I))`, `z = μ_z + σ_z ε`. Sampling draws
/// `z ~ N(0, I)` clipped to `[−0.5, 0.5]`.
#[derive(Module, Debug)]
pub struct Vae {
    pub encoder: Mlp,
    pub decoder: Mlp,
    #[module(skip)]
    pub latent: usize,
    #[module(skip)]
    pub bound: f64,
}

impl Vae {
    /// `hidden` layers for the encoder and the decoder alike; actions in `[−bound, bound]`.
    pub fn init(
        hidden: &[usize],
        bound: f64,
        obs_dim: usize,
        act_dim: usize,
        seed: u64,
        device: &Device,
    ) -> Self {
        let latent = 2 * act_dim;
        let sizes = |i: usize, o: usize| {
            let mut v = vec![i];
            v.extend(hidden);
            v.push(o);
            v
        };
        Vae {
            encoder: Mlp::init(&sizes(obs_dim + act_dim, 2 * latent), seed, device),
            decoder: Mlp::init(
                &sizes(obs_dim + latent, act_dim),
                seed.wrapping_add(1),
                device,
            ),
            latent,
            bound,
        }
    }

    /// `(μ_z, log σ_z)`, log σ_z clamped to `[−4, 15]` as in both official codes.
    pub fn encode(&self, s: Tensor<2>, a: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let h = self.encoder.forward(Tensor::cat(vec![s, a], 1));
        let l = self.latent;
        let [b, _] = h.dims();
        let mu = h.clone().slice([0..b, 0..l]);
        let ls = h.slice([0..b, l..2 * l]).clamp(-4.0, 15.0);
        (mu, ls)
    }

    pub fn decode(&self, s: Tensor<2>, z: Tensor<2>) -> Tensor<2> {
        self.decoder
            .forward(Tensor::cat(vec![s, z], 1))
            .tanh()
            .mul_scalar(self.bound)
    }

    /// The training loss (mean over the batch) for standard normals `eps [B, latent]`.
    pub fn loss(&self, s: Tensor<2>, a: Tensor<2>, eps: Tensor<2>) -> Tensor<1> {
        let (mu, ls) = self.encode(s.clone(), a.clone());
        let z = mu.clone() + ls.clone().exp() * eps;
        let recon = (self.decode(s, z) - a).square().mean();
        let kl = vae_kl(mu, ls);
        recon + kl.mul_scalar(0.5)
    }
}

/// `−½ mean(1 + log σ² − μ² − σ²)` over all entries (the official codes' `KL_loss`).
pub fn vae_kl(mu: Tensor<2>, log_std: Tensor<2>) -> Tensor<1> {
    let var = log_std.clone().mul_scalar(2.0).exp();
    (log_std.mul_scalar(2.0).add_scalar(1.0) - mu.square() - var)
        .mean()
        .mul_scalar(-0.5)
}

/// The latent of a sample: `clamp(ε, −0.5, 0.5)` for standard normals ε (both official codes).
pub fn clipped_latent(eps: &[f32]) -> Vec<f32> {
    eps.iter().map(|e| e.clamp(-0.5, 0.5)).collect()
}

/// `target ← (1 − ρ) target + ρ online` for an [`Mlp`], on plain tensors.
pub fn polyak(target: Mlp, online: &Mlp, rho: f64) -> Mlp {
    let online = online.valid();
    let layers = target
        .layers
        .into_iter()
        .zip(online.layers)
        .map(|(t, o)| Dense {
            w: t.w
                .map(|x| x.mul_scalar(1.0 - rho) + o.w.val().mul_scalar(rho)),
            b: t.b
                .map(|x| x.mul_scalar(1.0 - rho) + o.b.val().mul_scalar(rho)),
        })
        .collect();
    Mlp { layers }
}

/// A policy as plain numbers: its layers (`w` row-major `[in, out]`, `b`) and its log-std;
/// with `tanh`, its action is `tanh` of the last layer (BC with `bc_objective = "mse"`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PolicyExport {
    pub layers: Vec<(usize, usize, Vec<f32>, Vec<f32>)>,
    pub log_std: Vec<f32>,
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub tanh: bool,
}

impl PolicyExport {
    /// The linear policy `W s + b` (`W` `[act, obs]`), if the policy has one layer.
    pub fn linear(&self) -> Option<anneal_datasets::policy::LinearPolicy> {
        if self.layers.len() != 1 || self.tanh {
            return None;
        }
        let (inp, out, w, b) = &self.layers[0];
        let mut wt = vec![0.0f64; inp * out];
        for i in 0..*inp {
            for o in 0..*out {
                wt[o * inp + i] = w[i * out + o] as f64;
            }
        }
        Some(anneal_datasets::policy::LinearPolicy {
            obs_dim: *inp,
            act_dim: *out,
            w: wt,
            b: b.iter().map(|&x| x as f64).collect(),
        })
    }

    /// The mean action for one observation.
    pub fn mean(&self, obs: &[f32]) -> Vec<f32> {
        let mut x = obs.to_vec();
        let n = self.layers.len();
        for (k, (inp, out, w, b)) in self.layers.iter().enumerate() {
            let mut y = b.clone();
            for i in 0..*inp {
                for o in 0..*out {
                    y[o] += x[i] * w[i * out + o];
                }
            }
            if k + 1 < n {
                y.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            x = y;
        }
        if self.tanh {
            x.iter_mut().for_each(|v| *v = v.tanh());
        }
        x
    }
}

/// A Gaussian policy module as plain numbers.
pub fn export(p: &GaussianPolicy) -> PolicyExport {
    let vec = |t: Tensor<2>| t.into_data().try_into_vec::<f32>().expect("f32");
    PolicyExport {
        layers: p
            .layers
            .iter()
            .map(|l| {
                let [i, o] = l.w.val().dims();
                (
                    i,
                    o,
                    vec(l.w.val().inner()),
                    l.b.val()
                        .inner()
                        .into_data()
                        .try_into_vec::<f32>()
                        .expect("f32"),
                )
            })
            .collect(),
        log_std: p
            .log_std()
            .inner()
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32"),
        tanh: false,
    }
}
