//! The numbers every learner computes, pinned (issue 22's "same numbers" target): a short run of
//! each algorithm from a fixed seed on the toy task, on the engine `anneal train` uses (the fused
//! critics for the continuation family), its state hashed by content: every float of every
//! network, in a fixed order, and the learned scalars. A restructuring of the learners must
//! leave every hash as recorded here; a change that means to change the numbers records new
//! ones and says why.

use crate::util::learners::{Toy, ACT, OBS};
use anneal_learners::{registry, Algo, TrainConfig};
use burn::prelude::*;
use sha2::{Digest, Sha256};

/// SHA-256 over the learner's state (`Algorithm::content`: its networks in its fixed order,
/// then its learned scalars, each by name and value; CQL's two by value alone, as they were
/// recorded).
fn content_hash(algo: Algo, l: &dyn anneal_learners::algorithm::Algorithm) -> String {
    let c = l.content();
    let mut h = Sha256::new();
    for x in &c.floats {
        h.update(x.to_bits().to_le_bytes());
    }
    for (name, v) in &c.scalars {
        if algo != Algo::Cql {
            h.update(name.as_bytes());
        }
        h.update(v.to_bits().to_le_bytes());
    }
    format!("{:x}", h.finalize())[..16].to_string()
}

/// 60 updates of `algo` (cloning or warm-up for the first 30) with small networks.
fn short_run(algo: Algo) -> String {
    let mut cfg = TrainConfig {
        bc_updates: 30,
        var_window: 10,
        total_updates: 60,
        tau_every: 10,
        tau0: 4.0,
        tau_decay: 0.5,
        critic_hidden: vec![16, 16],
        batch_size: 32,
        ..TrainConfig::default()
    };
    cfg.bcq.vae_hidden = vec![16, 16];
    cfg.bear.vae_hidden = vec![16, 16];
    cfg.bcq.perturb_hidden = vec![16, 16];
    cfg.cql.bc_warmup = 30;
    cfg.bear.warmup = 30;
    cfg.brac.behavior_updates = 30;
    cfg.cql.samples = 4;
    let mut l = registry::build(&cfg, algo, OBS, ACT, 11, &Device::flex(), true);
    let mut toy = Toy::new(2000, 5);
    toy.train(l.as_mut(), cfg.total_updates, 7);
    content_hash(algo, l.as_ref())
}

#[test]
fn a_short_run_of_every_learner_gives_the_recorded_weights() {
    // Recorded at commit 2a4d182 (before issue 22's restructuring), the same with 1 and 2
    // threads; BC's and BCQ's at 63fada6 without the networks they never trained (BC's
    // critics, BCQ's π: the restructured learners do not hold them), by the hash of that
    // commit over the rest.
    let recorded: [(Algo, &str); 9] = [
        (Algo::Continuation, "6d2483cad690ab3e"),
        (Algo::Constant, "ed7cae0b5a1b779b"),
        (Algo::Bc, "9d133bc0376ad7f8"),
        (Algo::Cql, "e2abc7433bc6c363"),
        (Algo::Bcq, "0aa77ed62f3424be"),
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
