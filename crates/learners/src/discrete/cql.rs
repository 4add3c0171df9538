//! CQL(H) (Kumar et al. 2020) on the DQN loss: one Q network (Nature CNN) and its target;
//! the Huber TD loss plus `cql_alpha` × `mean(logsumexp_a Q − Q(s, a))`.

use super::cnn::{frames_tensor, NatureCnn};
use super::losses as l;
use super::nets::{actions, constant, read, DiscreteAlgorithm, DiscreteStats, Shared, WithTarget};
use crate::monitor::Phase;
use crate::LearnerError;
use anneal_datasets::frames::FrameBatch;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;
use std::path::Path;

/// The Q network and its target (files `q.bpk`, `q-target.bpk`, `q-opt.bpk`).
pub struct Cql(pub WithTarget<NatureCnn>);

impl Cql {
    /// From seed + 3.
    pub fn new(sh: &Shared) -> Self {
        Cql(WithTarget::new(
            sh,
            NatureCnn::init(sh.n_actions, sh.seed.wrapping_add(3), &sh.device),
        ))
    }
}

impl DiscreteAlgorithm for Cql {
    fn update(&mut self, sh: &Shared, _j: u64, _: Phase, batch: &FrameBatch) -> DiscreteStats {
        let (gamma, lr, alpha) = (sh.cfg.gamma, sh.cfg.lr, sh.cfg.cql_alpha);
        let (ad, plain) = (sh.device.clone(), sh.plain.clone());
        let n = &mut self.0;
        let y = {
            let s2 = frames_tensor(&batch.next_obs, &plain);
            let r = sh.rewards(batch);
            let d = sh.terminal(batch);
            constant(l::dqn_target(n.target.forward(s2), r, d, gamma))
        };
        let s = frames_tensor(&batch.obs, &ad);
        let a = actions(&batch.actions, &ad);
        let q = n.online.forward(s);
        let td = l::huber(l::gather_actions(q.clone(), a.clone()), y);
        let gap = l::cql_regulariser(q.clone(), a);
        let figures = Tensor::cat(
            vec![
                td.clone().detach(),
                gap.clone().detach(),
                q.detach().max_dim(1).mean(),
            ],
            0,
        );
        let mut grads = (td + gap.mul_scalar(alpha)).backward();
        let g = GradientsParams::from_module(&mut grads, &n.online);
        n.online = n.opt.step(lr, n.online.clone(), g);
        let f = read(figures);
        DiscreteStats {
            critic_loss: f[0],
            bc_loss: f[1],
            q_mean: f[2],
            ..Default::default()
        }
    }

    fn copy_targets(&mut self) {
        self.0.copy();
    }

    /// Q.
    fn scores(&self, _: &Shared, x: Tensor<2>) -> Tensor<2> {
        self.0.online.valid().forward(x)
    }

    fn write_files(&self, dir: &Path) -> Result<(), LearnerError> {
        self.0.save_files(dir, "q")
    }

    fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        self.0.load_files(dir, "q")
    }
}
