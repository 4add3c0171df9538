//! Training softmax policies: behavior policies by cross-entropy on positively rated pairs,
//! logged bandit datasets drawn from them, and target policies on logged data by
//! Cross-Entropy, IPS or Ours (IPS − τ KL, τ = τ0 λ^epoch), with the epoch chosen by
//! precision@k on validation users and tested on test users.

use crate::features::{Catalog, RewardTable};
use crate::objective::{Method, Sample};
use crate::policy::{precision_at_k, Adagrad, SoftmaxPolicy, Workspace};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Optimisation of a softmax policy (appendix C.4 for the target policies).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub epochs: usize,
    pub batch: usize,
    /// Adagrad's learning rate.
    pub lr: f32,
    /// Embedding dimension of `A x_u` and `B y_a`.
    pub dim: usize,
    /// Embeddings start as `N(0, init_std²)`, biases at 0.
    pub init_std: f32,
    /// Ours: the KL weight in epoch `e` (0-based) is `tau0 · decay^e`.
    pub tau0: f32,
    pub decay: f32,
    /// Precision at `top_k`.
    pub top_k: usize,
    /// Adagrad's initial accumulator: 0.1, TensorFlow's default (the paper's authors' and
    /// [25]'s framework); 0 is Duchi et al.'s and PyTorch's.
    pub adagrad_init_acc: f32,
}

impl Default for TrainConfig {
    /// The paper's values (appendix C.4): 400 epochs, batch 256, Adagrad lr 0.05, τ0 = 1,
    /// λ = 0.9 per epoch, precision at 10.
    fn default() -> Self {
        TrainConfig {
            epochs: 400,
            batch: 256,
            lr: 0.05,
            dim: 32,
            init_std: 0.05,
            tau0: 1.0,
            decay: 0.9,
            top_k: 10,
            adagrad_init_acc: 0.1,
        }
    }
}

impl TrainConfig {
    /// τ during epoch `e` (0-based).
    pub fn tau(&self, epoch: usize) -> f32 {
        self.tau0 * self.decay.powi(epoch as i32)
    }
}

/// One epoch of Adagrad over `data` in a fresh random order. Returns the mean loss.
#[allow(clippy::too_many_arguments)]
fn epoch(
    policy: &mut SoftmaxPolicy,
    opt: &mut Adagrad,
    cat: &Catalog,
    data: &mut [Sample],
    method: Method,
    tau: f32,
    log_beta: Option<&[f32]>,
    batch: usize,
    rng: &mut StdRng,
    ws: &mut Workspace,
) -> f64 {
    data.shuffle(rng);
    let mut grads = policy.zero_grads();
    let mut total = 0.0;
    for b in data.chunks(batch.max(1)) {
        let l = policy.batch_grad(cat, b, method, tau, log_beta, ws, &mut grads);
        opt.step(policy, &grads);
        total += l * b.len() as f64;
    }
    total / data.len().max(1) as f64
}

/// A behavior policy: cross-entropy (softmax over all movies) on `positives`, (user, movie)
/// pairs, for `cfg.epochs` epochs.
pub fn train_behavior(
    cat: &Catalog,
    positives: &[(u32, u32)],
    cfg: &TrainConfig,
    seed: u64,
) -> SoftmaxPolicy {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut policy = SoftmaxPolicy::new(cat, cfg.dim, cfg.init_std, &mut rng);
    let mut opt = Adagrad::new(&policy, cfg.lr, cfg.adagrad_init_acc);
    let mut data: Vec<Sample> = positives
        .iter()
        .map(|&(u, a)| Sample {
            user: u,
            action: a,
            reward: 1.0,
            beta: 1.0,
        })
        .collect();
    if data.is_empty() {
        return policy;
    }
    let mut ws = Workspace::default();
    for _ in 0..cfg.epochs {
        epoch(
            &mut policy,
            &mut opt,
            cat,
            &mut data,
            Method::CrossEntropy,
            0.0,
            None,
            cfg.batch,
            &mut rng,
            &mut ws,
        );
    }
    policy
}

/// A logged bandit dataset: for every user of `users`, `per_user` movies drawn from `β(·|u)`
/// with replacement (so `β(a|u)` is exact), and a reward for each drawn from the table
/// ([`RewardTable::draw`]). `log_beta` is `[all users × movies]`. Actions come from
/// `actions`, feedback from `feedback`: two streams, so that the same actions are logged
/// whatever the feedback model (paired datasets), and threshold feedback draws nothing.
pub fn log_dataset(
    log_beta: &[f32],
    rewards: &RewardTable,
    per_user: usize,
    users: &[u32],
    actions: &mut impl Rng,
    feedback: &mut impl Rng,
) -> Vec<Sample> {
    let n = rewards.n_items();
    let mut out = Vec::with_capacity(users.len() * per_user);
    let mut cdf = vec![0.0f64; n];
    for &u in users {
        let lb = &log_beta[u as usize * n..(u as usize + 1) * n];
        let mut c = 0.0;
        for (o, &l) in cdf.iter_mut().zip(lb) {
            c += (l as f64).exp();
            *o = c;
        }
        for _ in 0..per_user {
            let x = actions.random::<f64>() * c;
            let a = cdf.partition_point(|&v| v <= x).min(n - 1);
            out.push(Sample {
                user: u,
                action: a as u32,
                reward: rewards.draw(u as usize, a, feedback),
                beta: lb[a].exp(),
            });
        }
    }
    out
}

/// The mean reward of a logged dataset.
pub fn average_reward(data: &[Sample]) -> f64 {
    data.iter().map(|s| s.reward as f64).sum::<f64>() / data.len().max(1) as f64
}

/// What one training run of a target policy gives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    /// Validation precision@k after each epoch (index 0 = after epoch 1).
    #[serde(serialize_with = "round6")]
    pub val_curve: Vec<f64>,
    /// Mean training loss of each epoch.
    #[serde(serialize_with = "round6")]
    pub loss_curve: Vec<f64>,
    /// The epoch (1-based) with the best validation precision (the first of ties).
    pub best_epoch: usize,
    pub best_val: f64,
    /// Test precision@k of the policy after `best_epoch`.
    pub test: f64,
}

/// Curves are written with 6 decimals (they are means of 0/1 hits or losses; more digits
/// only make `results.json` longer).
fn round6<S: serde::Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
    use serde::ser::SerializeSeq;
    let mut seq = s.serialize_seq(Some(v.len()))?;
    for x in v {
        seq.serialize_element(&((x * 1e6).round() / 1e6))?;
    }
    seq.end()
}

/// Who is scored, and against what.
pub struct Eval<'a> {
    pub rewards: &'a RewardTable,
    pub val_users: &'a [u32],
    pub test_users: &'a [u32],
}

/// Trains a target policy on logged `data` with `method` and returns its validation curve and
/// the test precision of its best validation epoch. `log_beta` (`[users × movies]`) is needed
/// by [`Method::Ours`]. `on_epoch` is called after every epoch (progress).
#[allow(clippy::too_many_arguments)]
pub fn train_target(
    cat: &Catalog,
    data: &[Sample],
    log_beta: Option<&[f32]>,
    method: Method,
    cfg: &TrainConfig,
    seed: u64,
    eval: &Eval,
    on_epoch: &(dyn Fn() + Sync),
) -> RunResult {
    train_target_policy(cat, data, log_beta, method, cfg, seed, eval, on_epoch).0
}

/// [`train_target`], also returning the policy of the best validation epoch.
#[allow(clippy::too_many_arguments)]
pub fn train_target_policy(
    cat: &Catalog,
    data: &[Sample],
    log_beta: Option<&[f32]>,
    method: Method,
    cfg: &TrainConfig,
    seed: u64,
    eval: &Eval,
    on_epoch: &(dyn Fn() + Sync),
) -> (RunResult, SoftmaxPolicy) {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut policy = SoftmaxPolicy::new(cat, cfg.dim, cfg.init_std, &mut rng);
    let mut opt = Adagrad::new(&policy, cfg.lr, cfg.adagrad_init_acc);
    let mut data = data.to_vec();
    let mut ws = Workspace::default();
    let mut best = policy.clone();
    let (mut best_val, mut best_epoch) = (f64::NEG_INFINITY, 0);
    let (mut val_curve, mut loss_curve) = (Vec::new(), Vec::new());
    for e in 0..cfg.epochs {
        let tau = if method == Method::Ours {
            cfg.tau(e)
        } else {
            0.0
        };
        let loss = epoch(
            &mut policy,
            &mut opt,
            cat,
            &mut data,
            method,
            tau,
            log_beta,
            cfg.batch,
            &mut rng,
            &mut ws,
        );
        let v = precision_at_k(&policy, cat, eval.rewards, eval.val_users, cfg.top_k);
        if v > best_val {
            best_val = v;
            best_epoch = e + 1;
            best.clone_from(&policy);
        }
        val_curve.push(v);
        loss_curve.push(loss);
        on_epoch();
    }
    let test = precision_at_k(&best, cat, eval.rewards, eval.test_users, cfg.top_k);
    let r = RunResult {
        val_curve,
        loss_curve,
        best_epoch,
        best_val,
        test,
    };
    (r, best)
}
