//! REM (Agarwal et al. 2020): one Nature CNN with `rem_heads × A` outputs (heads `[B, A, K]`)
//! and its target; a fresh random convex combination of the heads per update, drawn from
//! (seed, update) so a resumed run draws the same.

use super::cnn::{frames_tensor, NatureCnn};
use super::losses as l;
use super::nets::{
    actions, constant, read, vec1, DiscreteAlgorithm, DiscreteStats, Shared, WithTarget,
};
use crate::monitor::Phase;
use crate::LearnerError;
use anneal_datasets::frames::FrameBatch;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use std::path::Path;

/// The multi-head network and its target (files `q.bpk`, `q-target.bpk`, `q-opt.bpk`).
pub struct Rem(pub WithTarget<NatureCnn>);

impl Rem {
    /// From seed + 3.
    pub fn new(sh: &Shared) -> Self {
        Rem(WithTarget::new(
            sh,
            NatureCnn::init(
                sh.cfg.rem_heads * sh.n_actions,
                sh.seed.wrapping_add(3),
                &sh.device,
            ),
        ))
    }
}

/// REM's mixture weights of update `j`: `α_k = u_k / Σ u`, `u ~ U(0, 1)` drawn from
/// (seed, j), so a resumed run draws the same.
pub fn rem_alpha(sh: &Shared, j: u64) -> Vec<f32> {
    let mixed = sh.seed ^ j.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let mut rng = rand::rngs::StdRng::seed_from_u64(mixed);
    let u: Vec<f32> = (0..sh.cfg.rem_heads)
        .map(|_| rng.random_range(f32::EPSILON..1.0))
        .collect();
    l::rem_alpha(&u)
}

/// `[B, A, K]` heads of REM's network output `[B, K·A]` (Dopamine's layout: a-major).
fn heads(sh: &Shared, out: Tensor<2>) -> Tensor<3> {
    let b = out.dims()[0];
    out.reshape([b, sh.n_actions, sh.cfg.rem_heads])
}

impl DiscreteAlgorithm for Rem {
    fn update(&mut self, sh: &Shared, j: u64, _: Phase, batch: &FrameBatch) -> DiscreteStats {
        let (gamma, lr) = (sh.cfg.gamma, sh.cfg.lr);
        let (ad, plain) = (sh.device.clone(), sh.plain.clone());
        let alpha = rem_alpha(sh, j);
        let (s2, s) = (
            frames_tensor(&batch.next_obs, &plain),
            frames_tensor(&batch.obs, &ad),
        );
        let n = &mut self.0;
        let qt2 = heads(sh, n.target.forward(s2));
        let y = {
            let r = sh.rewards(batch);
            let d = sh.terminal(batch);
            constant(l::rem_target(qt2, vec1(&alpha, &plain), r, d, gamma))
        };
        let q = heads(sh, n.online.forward(s));
        let a = actions(&batch.actions, &ad);
        let loss = l::rem_loss(q.clone(), a, vec1(&alpha, &ad), y);
        let qd = q.detach();
        let mean = qd.clone().mean_dim(2).squeeze_dim::<2>(2); // [B, A]
        let greedy = mean.clone().argmax(1); // [B, 1]
        let k = sh.cfg.rem_heads;
        let b = batch.size;
        let at_greedy = qd.gather(1, greedy.unsqueeze_dim::<3>(2).repeat_dim(2, k)); // [B, 1, K]
        let figures = Tensor::cat(
            vec![
                loss.clone().detach(),
                mean.max_dim(1).mean(),
                at_greedy.reshape([b, k]).var_bias(1).mean(),
            ],
            0,
        );
        let mut grads = loss.backward();
        let g = GradientsParams::from_module(&mut grads, &n.online);
        n.online = n.opt.step(lr, n.online.clone(), g);
        let f = read(figures);
        DiscreteStats {
            critic_loss: f[0],
            q_mean: f[1],
            var_q: f[2],
            ..Default::default()
        }
    }

    fn copy_targets(&mut self) {
        self.0.copy();
    }

    /// The mean over the heads.
    fn scores(&self, sh: &Shared, x: Tensor<2>) -> Tensor<2> {
        heads(sh, self.0.online.valid().forward(x))
            .mean_dim(2)
            .squeeze_dim::<2>(2)
    }

    fn write_files(&self, dir: &Path) -> Result<(), LearnerError> {
        self.0.save_files(dir, "q")
    }

    fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        self.0.load_files(dir, "q")
    }
}
