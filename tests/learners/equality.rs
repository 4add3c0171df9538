//! The numbers every learner computes, pinned (issue 22's "same numbers" target): a short run of
//! each algorithm from a fixed seed on the toy task, on the engine `anneal train` uses (the fused
//! critics for the continuation family), its state hashed by content: every float of every
//! network, in a fixed order, and the learned scalars. A restructuring of the learners must
//! leave every hash as recorded here; a change that means to change the numbers records new
//! ones and says why.

use crate::util::learners::{Toy, ACT, OBS};
use anneal_learners::algo::Learner;
use anneal_learners::{Algo, TrainConfig};
use burn::module::{Module, ModuleVisitor, Param};
use burn::prelude::*;
use sha2::{Digest, Sha256};

struct Floats(Vec<f32>);

impl ModuleVisitor for Floats {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let v: Vec<f32> = param.val().inner().into_data().try_into_vec().unwrap();
        self.0.extend(v);
    }
}

/// SHA-256 over the learner's networks (π, β, the critics and their targets, each baseline's
/// own modules) and learned scalars, in that order.
fn content_hash(l: &mut Learner) -> String {
    l.sync_critics();
    let mut f = Floats(Vec::new());
    l.actor.visit(&mut f);
    l.behavior.visit(&mut f);
    l.critic.visit(&mut f);
    l.target.visit(&mut f);
    if let Some(m) = &l.extra.vae {
        m.visit(&mut f);
    }
    if let Some(m) = &l.extra.perturb {
        m.visit(&mut f);
    }
    if let Some(m) = &l.extra.perturb_target {
        m.visit(&mut f);
    }
    if let Some(m) = &l.extra.prior {
        m.visit(&mut f);
    }
    let mut h = Sha256::new();
    for x in &f.0 {
        h.update(x.to_bits().to_le_bytes());
    }
    for (name, s) in &l.extra.scalars {
        h.update(name.as_bytes());
        h.update(s.value.to_bits().to_le_bytes());
    }
    if let Some(c) = &l.cql {
        h.update(c.log_alpha.value.to_bits().to_le_bytes());
        h.update(c.log_alpha_prime.value.to_bits().to_le_bytes());
    }
    format!("{:x}", h.finalize())[..16].to_string()
}

/// 60 updates of `algo` (cloning or warm-up for the first 30) with small networks.
fn short_run(algo: Algo) -> String {
    let cfg = TrainConfig {
        bc_updates: 30,
        var_window: 10,
        total_updates: 60,
        tau_every: 10,
        tau0: 4.0,
        tau_decay: 0.5,
        critic_hidden: vec![16, 16],
        vae_hidden: vec![16, 16],
        bcq_perturb_hidden: vec![16, 16],
        cql_bc_warmup: 30,
        bear_warmup: 30,
        brac_behavior_updates: 30,
        cql_samples: 4,
        batch_size: 32,
        ..TrainConfig::default()
    };
    let mut l = Learner::new(&cfg, algo, OBS, ACT, 11, &Device::flex());
    l.use_fused();
    let mut toy = Toy::new(2000, 5);
    toy.train(&mut l, cfg.total_updates, 7);
    content_hash(&mut l)
}

#[test]
fn a_short_run_of_every_learner_gives_the_recorded_weights() {
    // Recorded at commit 2a4d182 (before issue 22's restructuring), the same with 1 and 2
    // threads.
    let recorded: [(Algo, &str); 9] = [
        (Algo::Continuation, "6d2483cad690ab3e"),
        (Algo::Constant, "ed7cae0b5a1b779b"),
        (Algo::Bc, "32f4ab998feca84e"),
        (Algo::Cql, "e2abc7433bc6c363"),
        (Algo::Bcq, "509ea260883ab3a7"),
        (Algo::Bear, "45a24eac3f6dccbd"),
        (Algo::Crr, "54054ead00101c27"),
        (Algo::Abm, "c887c2051c3e15a9"),
        (Algo::Brac, "ac18fa8c1b1f213b"),
    ];
    let got: Vec<(Algo, String)> = recorded.iter().map(|(a, _)| (*a, short_run(*a))).collect();
    let table: Vec<String> = got
        .iter()
        .map(|(a, h)| format!("(Algo::{a:?}, \"{h}\"),"))
        .collect();
    for ((a, want), (_, h)) in recorded.iter().zip(&got) {
        assert_eq!(
            h,
            want,
            "{a}: the weights of its short run changed; every hash now:\n{}",
            table.join("\n")
        );
    }
}
