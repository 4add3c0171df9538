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
