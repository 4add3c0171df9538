//! Discrete BCQ (Fujimoto et al. 2019, official `discrete_BCQ.py`): one network with a shared
//! torso, a Q head and an imitation head (each dense 512 → A, C.3.1), and its target. The
//! next action is the argmax of the online Q among the actions the imitation head allows
//! (`bcq_threshold`); the target Q evaluates it.

use super::cnn::frames_tensor;
use super::losses as l;
use super::nets::{
    actions, constant, read, BcqNet, DiscreteAlgorithm, DiscreteStats, Shared, WithTarget,
};
use crate::monitor::Phase;
use crate::LearnerError;
use anneal_datasets::frames::FrameBatch;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;
use std::path::Path;

/// The network and its target (files `q.bpk`, `q-target.bpk`, `q-opt.bpk`).
pub struct Bcq(pub WithTarget<BcqNet>);

impl Bcq {
    /// From seed + 3.
    pub fn new(sh: &Shared) -> Self {
        Bcq(WithTarget::new(
            sh,
            BcqNet::init(sh.n_actions, sh.seed.wrapping_add(3), &sh.device),
        ))
    }
}

impl DiscreteAlgorithm for Bcq {
    /// One update (official `discrete_BCQ.train`).
    fn update(&mut self, sh: &Shared, _j: u64, _: Phase, batch: &FrameBatch) -> DiscreteStats {
        let (gamma, lr, thr) = (sh.cfg.gamma, sh.cfg.lr, sh.cfg.bcq_threshold);
        let (ad, plain) = (sh.device.clone(), sh.plain.clone());
        let n = &mut self.0;
        // a′ = argmax of the masked online Q at s′; y = r + γ (1 − d) Q_target(s′, a′).
        let y = {
            let s2 = frames_tensor(&batch.next_obs, &plain);
            let (q2, logits2) = n.online.valid().forward(s2.clone());
            let a2 = l::bcq_action(q2, l::log_softmax(logits2), thr);
            let qt = n.target.forward_q(s2);
            let r = sh.rewards(batch);
            let d = sh.terminal(batch);
            constant(l::bcq_target(qt, a2, r, d, gamma))
        };
        let s = frames_tensor(&batch.obs, &ad);
        let a = actions(&batch.actions, &ad);
        let (q, logits) = n.online.forward(s);
        let td = l::huber(l::gather_actions(q.clone(), a.clone()), y);
        let imitation = l::bcq_imitation_loss(logits.clone(), a);
        let (qd, ld) = (q.detach(), l::log_softmax(logits.detach()));
        let chosen = l::bcq_action(qd.clone(), ld, thr);
        let figures = Tensor::cat(
            vec![
                td.clone().detach(),
                imitation.clone().detach(),
                l::gather_actions(qd, chosen).mean(),
            ],
            0,
        );
        let mut grads = (td + imitation).backward();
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

    /// BCQ's Q with the disallowed actions at −1e8.
    fn scores(&self, sh: &Shared, x: Tensor<2>) -> Tensor<2> {
        let (q, logits) = self.0.online.valid().forward(x);
        let mask = l::bcq_mask(l::log_softmax(logits), sh.cfg.bcq_threshold);
        q.mask_fill(mask.bool_not(), -1e8)
    }

    fn write_files(&self, dir: &Path) -> Result<(), LearnerError> {
        self.0.save_files(dir, "q")
    }

    fn load(&mut self, dir: &Path) -> Result<(), LearnerError> {
        self.0.load_files(dir, "q")
    }
}
