//! The simulator: a model of binary feedback (rating ≥ 4) for any (user, movie) pair,
//!
//! `logit(u, m) = <P x_u, Q y_m> + w·x_u + v·y_m + c`,
//!
//! with `x_u`, `y_m` the one-hot features of [`crate::features`] (demographics + user id,
//! genres + movie id), trained by logistic loss with per-example Adagrad and L2 on the rows
//! each example touches. Its feedback is either `r(u, m) = 1[p(u, m) ≥ 0.5]` or a Bernoulli
//! draw from `p(u, m)` ([`Feedback`]); every policy is scored by the expected feedback of the
//! movies it recommends, so precision@10 has no sampling noise from the environment.

use crate::data::Rating;
use crate::features::{Catalog, Feedback, RewardTable};
use crate::policy::normal;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

/// How the simulator is trained. The defaults were picked among a few settings (epochs 10-60,
/// L2 1e-4 to 3e-3, dim 16/32) by the held-out 10 % of ratings on MovieLens-100K.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    pub dim: usize,
    pub epochs: usize,
    pub lr: f32,
    /// L2 weight on every parameter row an example touches (per example).
    pub l2: f32,
    pub init_std: f32,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            dim: 16,
            epochs: 10,
            lr: 0.05,
            l2: 1e-3,
            init_std: 0.05,
        }
    }
}

/// A trained feedback model.
#[derive(Debug, Clone)]
pub struct Simulator {
    dim: usize,
    p: Vec<f32>,
    q: Vec<f32>,
    w: Vec<f32>,
    v: Vec<f32>,
    c: f32,
}

/// One labelled pair.
#[derive(Debug, Clone, Copy)]
pub struct Labelled {
    pub user: u32,
    pub movie: u32,
    pub positive: bool,
}

impl From<&Rating> for Labelled {
    fn from(r: &Rating) -> Self {
        Labelled {
            user: r.user,
            movie: r.movie,
            positive: r.positive(),
        }
    }
}

impl Simulator {
    /// Fits the model on `data` (shuffled each epoch with `seed`).
    pub fn fit(cat: &Catalog, data: &[Labelled], cfg: &SimConfig, seed: u64) -> Self {
        let d = cfg.dim;
        let mut rng = StdRng::seed_from_u64(seed);
        let (nu, ni) = (cat.users.n_cols(), cat.items.n_cols());
        let mut s = Simulator {
            dim: d,
            p: (0..nu * d)
                .map(|_| cfg.init_std * normal(&mut rng))
                .collect(),
            q: (0..ni * d)
                .map(|_| cfg.init_std * normal(&mut rng))
                .collect(),
            w: vec![0.0; nu],
            v: vec![0.0; ni],
            c: 0.0,
        };
        // Adagrad with accumulators from 0.1 (TensorFlow's default).
        let init = 0.1f32;
        let (mut ap, mut aq) = (vec![init; nu * d], vec![init; ni * d]);
        let (mut aw, mut av, mut ac) = (vec![init; nu], vec![init; ni], init);
        let mut order: Vec<usize> = (0..data.len()).collect();
        let (mut pu, mut qm) = (vec![0.0f32; d], vec![0.0f32; d]);
        let (lr, l2) = (cfg.lr, cfg.l2);
        let ada = |x: &mut f32, acc: &mut f32, g: f32| {
            *acc += g * g;
            *x -= lr * g / acc.sqrt();
        };
        for _ in 0..cfg.epochs {
            order.shuffle(&mut rng);
            for &i in &order {
                let ex = data[i];
                let (uf, mf) = (
                    cat.users.row(ex.user as usize),
                    cat.items.row(ex.movie as usize),
                );
                s.embed(uf, mf, &mut pu, &mut qm);
                let logit = s.logit_from(uf, mf, &pu, &qm);
                let y = if ex.positive { 1.0 } else { 0.0 };
                let g = sigmoid(logit) - y;
                for &f in uf {
                    let f = f as usize;
                    for k in 0..d {
                        let gi = g * qm[k] + l2 * s.p[f * d + k];
                        ada(&mut s.p[f * d + k], &mut ap[f * d + k], gi);
                    }
                    let gw = g + l2 * s.w[f];
                    ada(&mut s.w[f], &mut aw[f], gw);
                }
                for &f in mf {
                    let f = f as usize;
                    for k in 0..d {
                        let gi = g * pu[k] + l2 * s.q[f * d + k];
                        ada(&mut s.q[f * d + k], &mut aq[f * d + k], gi);
                    }
                    let gv = g + l2 * s.v[f];
                    ada(&mut s.v[f], &mut av[f], gv);
                }
                ada(&mut s.c, &mut ac, g);
            }
        }
        s
    }

    fn embed(&self, uf: &[u32], mf: &[u32], pu: &mut [f32], qm: &mut [f32]) {
        let d = self.dim;
        pu.fill(0.0);
        qm.fill(0.0);
        for &f in uf {
            let r = &self.p[f as usize * d..(f as usize + 1) * d];
            pu.iter_mut().zip(r).for_each(|(o, x)| *o += x);
        }
        for &f in mf {
            let r = &self.q[f as usize * d..(f as usize + 1) * d];
            qm.iter_mut().zip(r).for_each(|(o, x)| *o += x);
        }
    }

    fn logit_from(&self, uf: &[u32], mf: &[u32], pu: &[f32], qm: &[f32]) -> f32 {
        let dot: f32 = pu.iter().zip(qm).map(|(a, b)| a * b).sum();
        let lin: f32 = uf.iter().map(|&f| self.w[f as usize]).sum::<f32>()
            + mf.iter().map(|&f| self.v[f as usize]).sum::<f32>();
        dot + lin + self.c
    }

    /// `logit p(positive | user, movie)`.
    pub fn logit(&self, cat: &Catalog, user: usize, movie: usize) -> f32 {
        let (uf, mf) = (cat.users.row(user), cat.items.row(movie));
        let (mut pu, mut qm) = (vec![0.0; self.dim], vec![0.0; self.dim]);
        self.embed(uf, mf, &mut pu, &mut qm);
        self.logit_from(uf, mf, &pu, &qm)
    }

    /// The feedback of every pair: `1[p ≥ 0.5]` ([`Feedback::Threshold`]) or `p` itself
    /// ([`Feedback::Bernoulli`]).
    pub fn reward_table(&self, cat: &Catalog, feedback: Feedback) -> RewardTable {
        let (nu, ni, d) = (cat.n_users(), cat.n_items(), self.dim);
        let mut qs = vec![0.0f32; ni * d];
        let mut vs = vec![0.0f32; ni];
        for j in 0..ni {
            for &f in cat.items.row(j) {
                let r = &self.q[f as usize * d..(f as usize + 1) * d];
                qs[j * d..(j + 1) * d]
                    .iter_mut()
                    .zip(r)
                    .for_each(|(o, x)| *o += x);
                vs[j] += self.v[f as usize];
            }
        }
        let mut data = vec![0f32; nu * ni];
        let mut pu = vec![0.0f32; d];
        for u in 0..nu {
            pu.fill(0.0);
            let mut wu = self.c;
            for &f in cat.users.row(u) {
                let r = &self.p[f as usize * d..(f as usize + 1) * d];
                pu.iter_mut().zip(r).for_each(|(o, x)| *o += x);
                wu += self.w[f as usize];
            }
            for j in 0..ni {
                let dot: f32 = pu
                    .iter()
                    .zip(&qs[j * d..(j + 1) * d])
                    .map(|(a, b)| a * b)
                    .sum();
                let logit = dot + vs[j] + wu;
                data[u * ni + j] = match feedback {
                    Feedback::Threshold => (logit >= 0.0) as u8 as f32,
                    Feedback::Bernoulli => sigmoid(logit),
                };
            }
        }
        RewardTable::new(nu, ni, data)
    }

    /// Accuracy of `1[p ≥ 0.5]` and the AUC of `p` on `data`.
    pub fn evaluate(&self, cat: &Catalog, data: &[Labelled]) -> (f64, f64) {
        let scored: Vec<(f32, bool)> = data
            .iter()
            .map(|x| {
                (
                    self.logit(cat, x.user as usize, x.movie as usize),
                    x.positive,
                )
            })
            .collect();
        let acc = scored.iter().filter(|(s, y)| (*s >= 0.0) == *y).count() as f64
            / scored.len().max(1) as f64;
        (acc, auc(&scored))
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Area under the ROC curve (Mann–Whitney, ties counted half).
pub fn auc(scored: &[(f32, bool)]) -> f64 {
    let mut v: Vec<(f32, bool)> = scored.to_vec();
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    let n_pos = v.iter().filter(|x| x.1).count() as f64;
    let n_neg = v.len() as f64 - n_pos;
    if n_pos == 0.0 || n_neg == 0.0 {
        return f64::NAN;
    }
    // Sum of the positives' (average) ranks.
    let mut rank_sum = 0.0;
    let mut i = 0;
    while i < v.len() {
        let mut j = i;
        while j + 1 < v.len() && v[j + 1].0 == v[i].0 {
            j += 1;
        }
        let avg = (i + j) as f64 / 2.0 + 1.0;
        rank_sum += avg * v[i..=j].iter().filter(|x| x.1).count() as f64;
        i = j + 1;
    }
    (rank_sum - n_pos * (n_pos + 1.0) / 2.0) / (n_pos * n_neg)
}
