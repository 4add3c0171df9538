//! Exact policy gradients on the tabular model (Section 3.1, Figure 1): a softmax policy
//! π_θ(a|s) ∝ exp θ(s,a), started from a bad initialisation that drifts right, optimised
//!
//! - by vanilla policy gradient on V^π(ρ), and
//! - by the continuation method: gradient ascent on the KL-regularised Ṽ^{π,τ}(ρ) with β random
//!   per state, while τ decays.
//!
//! Both gradients are analytic (Mei et al. 2020, Lemma 1 and its regularised form):
//! ∂Ṽ^{π,τ}(ρ)/∂θ(s,a) = d^π_ρ(s) · π(a|s) · [Q̃(s,a) − τ log(π(a|s)/β(a|s)) − Ṽ(s)], with
//! d^π_ρ(s) = Σ_t γ^t P(s_t = s) the (unnormalised) discounted visitation; τ = 0 is vanilla.

use crate::model::{softmax, GridWorld, Policy, SoftValues, A};
use crate::GridError;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Hyper-parameters of the exact-gradient experiment. The paper gives the learning-rate sweep
/// and the form of β; the rest it leaves open, and the comment says what was chosen.
#[derive(Debug, Clone)]
pub struct ExactConfig {
    /// Discount γ. Not given in the paper; 0.9 makes the four-step path worth γ³ = 0.729.
    pub gamma: f64,
    /// Gradient steps per run. Figure 1b runs vanilla PG past 7000 iterations.
    pub iterations: usize,
    /// Learning rates swept for each method; the best run of each is reported (Figure 1
    /// caption: {5, 1, 0.5, 0.1, 0.05, 0.01, 0.005, 0.001}).
    pub learning_rates: Vec<f64>,
    /// Bad initialisation (Figure 1a, "high tendency to go right"): θ(s, right) = this, the
    /// other logits 0, in every state; 3 gives π(right|s) = 0.87.
    pub init_right_logit: f64,
    /// Continuation schedule (Section 3.1, "as we decrease τ"; the paper gives no schedule for
    /// Figure 1): τ starts at `tau0` ...
    pub tau0: f64,
    /// ... and is multiplied by `tau_decay` every `tau_every` iterations. Halving every 100
    /// iterations; appendix C.1's ×0.1 every 100 is among `other_schedules`.
    pub tau_decay: f64,
    pub tau_every: usize,
    /// Seed of β: β(·|s) = [u1, u2, u3, u4] / Σ u, u_i ~ U[0, 1] drawn per state (Section 3.1).
    pub behavior_seed: u64,
    /// "Reached the optimum" means V^π(ρ) ≥ this fraction of V*(ρ).
    pub target_fraction: f64,
    /// Robustness: the continuation sweep is repeated for these other β draws ...
    pub robustness_seeds: Vec<u64>,
    /// ... and for these other schedules (τ0, decay, every) with the main β ...
    pub other_schedules: Vec<(f64, f64, usize)>,
    /// ... each for this many iterations (vanilla PG does not depend on β).
    pub robustness_iterations: usize,
}

impl Default for ExactConfig {
    fn default() -> Self {
        ExactConfig {
            gamma: 0.9,
            iterations: 20_000,
            learning_rates: vec![5.0, 1.0, 0.5, 0.1, 0.05, 0.01, 0.005, 0.001],
            init_right_logit: 3.0,
            tau0: 1.0,
            tau_decay: 0.5,
            tau_every: 100,
            behavior_seed: 0,
            target_fraction: 0.95,
            robustness_seeds: vec![1, 2, 3, 4],
            other_schedules: vec![(1.0, 0.1, 100), (1.0, 0.9, 20), (0.1, 0.5, 100)],
            robustness_iterations: 3000,
        }
    }
}

impl ExactConfig {
    pub fn validate(&self) -> Result<(), GridError> {
        if self.iterations == 0 {
            return Err(GridError::input("iterations must be at least 1"));
        }
        if self.learning_rates.is_empty()
            || self
                .learning_rates
                .iter()
                .any(|&l| !(l > 0.0 && l.is_finite()))
        {
            return Err(GridError::input(
                "learning rates must be a non-empty list of positive numbers",
            ));
        }
        if !(self.tau0 >= 0.0 && self.tau0.is_finite())
            || !(self.tau_decay > 0.0 && self.tau_decay <= 1.0)
        {
            return Err(GridError::input("need τ0 ≥ 0 and a decay in (0, 1]"));
        }
        if self.tau_every == 0 {
            return Err(GridError::input("tau_every must be at least 1"));
        }
        if self
            .other_schedules
            .iter()
            .any(|&(t, d, e)| !(t > 0.0) || !(d > 0.0 && d <= 1.0) || e == 0)
        {
            return Err(GridError::input(
                "other schedules need τ0 > 0, decay in (0, 1], every ≥ 1",
            ));
        }
        if !(self.target_fraction > 0.0 && self.target_fraction <= 1.0) {
            return Err(GridError::input("target fraction must lie in (0, 1]"));
        }
        Ok(())
    }
}

/// Which objective a run climbs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Method {
    /// V^π(ρ) (τ = 0 throughout).
    Vanilla,
    /// Ṽ^{π,τ}(ρ) with τ = τ0 · decay^⌊j / every⌋ at iteration j.
    Continuation { tau0: f64, decay: f64, every: usize },
}

impl Method {
    /// τ at iteration `j`.
    pub fn tau(&self, j: usize) -> f64 {
        match *self {
            Method::Vanilla => 0.0,
            Method::Continuation { tau0, decay, every } => tau0 * decay.powi((j / every) as i32),
        }
    }
    pub fn name(&self) -> &'static str {
        match self {
            Method::Vanilla => "vanilla PG",
            Method::Continuation { .. } => "continuation",
        }
    }
}

/// β(·|s) = [u1, u2, u3, u4] / Σ u with u_i ~ U[0, 1], per state (Section 3.1).
pub fn random_behavior(n_states: usize, seed: u64) -> Policy {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..n_states)
        .map(|_| {
            // U(0, 1]: a zero draw would make log β = −∞.
            let u: [f64; A] = std::array::from_fn(|_| 1.0 - rng.random::<f64>());
            let z: f64 = u.iter().sum();
            u.map(|x| x / z)
        })
        .collect()
}

/// The bad initial logits of Figure 1a: θ(s, right) = `right`, others 0.
pub fn bad_init(n_states: usize, right: f64) -> Vec<[f64; A]> {
    vec![[0.0, 0.0, 0.0, right]; n_states]
}

/// Ṽ^{π,τ}(ρ), V^π(ρ) and the exact gradient of Ṽ^{π,τ}(ρ) with respect to the logits.
pub struct Gradient {
    pub soft_value: f64,
    pub value: f64,
    pub grad: Vec<[f64; A]>,
}

/// The analytic gradient of Ṽ^{π_θ,τ}(ρ) at logits θ (see the module docs). With τ = 0 it is
/// the vanilla policy gradient of V^π(ρ) and `beta` is not read.
pub fn gradient(world: &GridWorld, logits: &[[f64; A]], beta: &Policy, tau: f64) -> Gradient {
    let pi = softmax(logits);
    let (soft, d) = world.soft_evaluate_and_visitation(&pi, beta, tau);
    let grad = (0..world.n_states())
        .map(|s| {
            let mut g = [0.0; A];
            if world.is_terminal(s) || d[s] == 0.0 {
                return g;
            }
            for (a, ga) in g.iter_mut().enumerate() {
                let log_ratio = if tau == 0.0 {
                    0.0
                } else {
                    tau * (pi[s][a] / beta[s][a]).ln()
                };
                *ga = d[s] * pi[s][a] * (soft.q[s][a] - log_ratio - soft.v[s]);
            }
            g
        })
        .collect();
    let value = if tau == 0.0 {
        soft.v[world.start()]
    } else {
        world.value(&pi)
    };
    Gradient {
        soft_value: soft.v[world.start()],
        value,
        grad,
    }
}

/// Soft policy iteration with the exact model (Section 3.2): soft policy evaluation in closed
/// form, then the improvement of Eq. 3, whose maximiser is π_new(a|s) ∝ β(a|s) exp(Q̃(s,a)/τ)
/// (the KKT step of Theorem 2's proof). With τ = 0 the improvement is greedy, ties shared in
/// proportion to β (Theorem 3's limit). Stops when the policy changes by less than `tol`.
/// Returns the policy, its soft values and the number of iterations.
pub fn soft_policy_iteration(
    world: &GridWorld,
    beta: &Policy,
    tau: f64,
    tol: f64,
    max_iterations: usize,
) -> (Policy, SoftValues, usize) {
    let mut pi = beta.clone();
    for it in 1..=max_iterations {
        let vals = world.soft_evaluate(&pi, beta, tau);
        let new: Policy = (0..world.n_states())
            .map(|s| improve(&vals.q[s], &beta[s], tau))
            .collect();
        let change = pi
            .iter()
            .zip(&new)
            .flat_map(|(p, q)| p.iter().zip(q).map(|(x, y)| (x - y).abs()))
            .fold(0.0, f64::max);
        pi = new;
        if change < tol {
            let vals = world.soft_evaluate(&pi, beta, tau);
            return (pi, vals, it);
        }
    }
    let vals = world.soft_evaluate(&pi, beta, tau);
    (pi, vals, max_iterations)
}

/// argmax_π E_π Q − τ KL(π ‖ β) at one state: β exp(Q/τ) normalised, or greedy for τ = 0.
pub fn improve(q: &[f64; A], beta: &[f64; A], tau: f64) -> [f64; A] {
    if tau == 0.0 {
        let best = q.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let w: [f64; A] = std::array::from_fn(|a| if q[a] >= best - 1e-12 { beta[a] } else { 0.0 });
        let z: f64 = w.iter().sum();
        return w.map(|x| x / z);
    }
    let m = q.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let w: [f64; A] = std::array::from_fn(|a| beta[a] * ((q[a] - m) / tau).exp());
    let z: f64 = w.iter().sum();
    w.map(|x| x / z)
}

/// One run: a method at one learning rate.
#[derive(Debug, Clone)]
pub struct Run {
    pub method: Method,
    pub lr: f64,
    /// V^π(ρ) before each update (index 0 is the initial policy) and after the last.
    pub values: Vec<f64>,
    /// τ in force at each entry of `values`.
    pub taus: Vec<f64>,
    /// First iteration whose policy reaches the target fraction of V*(ρ).
    pub hit: Option<usize>,
    pub final_logits: Vec<[f64; A]>,
}

impl Run {
    pub fn final_value(&self) -> f64 {
        *self.values.last().unwrap_or(&f64::NAN)
    }
}

/// Gradient ascent θ ← θ + η ∇_θ Ṽ^{π_θ,τ_j}(ρ) for `iterations` steps.
pub fn run(
    world: &GridWorld,
    cfg: &ExactConfig,
    beta: &Policy,
    method: Method,
    lr: f64,
    target: f64,
) -> Run {
    let mut theta = bad_init(world.n_states(), cfg.init_right_logit);
    let mut values = Vec::with_capacity(cfg.iterations + 1);
    let mut taus = Vec::with_capacity(cfg.iterations + 1);
    let mut hit = None;
    for j in 0..=cfg.iterations {
        let tau = method.tau(j);
        let g = gradient(world, &theta, beta, tau);
        if hit.is_none() && g.value >= target {
            hit = Some(j);
        }
        values.push(g.value);
        taus.push(tau);
        if j == cfg.iterations {
            break;
        }
        for (t, d) in theta.iter_mut().zip(&g.grad) {
            for a in 0..A {
                t[a] += lr * d[a];
            }
        }
    }
    Run {
        method,
        lr,
        values,
        taus,
        hit,
        final_logits: theta,
    }
}

/// The learning-rate sweep of one method, with the best run picked: the one that reaches the
/// target in the fewest iterations, else the highest final value.
#[derive(Debug, Clone)]
pub struct Sweep {
    pub method: Method,
    pub runs: Vec<Run>,
    pub best: usize,
}

impl Sweep {
    pub fn best(&self) -> &Run {
        &self.runs[self.best]
    }
}

/// The whole experiment of Figure 1.
#[derive(Debug, Clone)]
pub struct ExactResult {
    pub optimal_value: f64,
    pub initial_value: f64,
    pub target: f64,
    pub beta: Policy,
    pub vanilla: Sweep,
    pub continuation: Sweep,
    /// Continuation sweeps for other β draws: (seed, sweep).
    pub by_seed: Vec<(u64, Sweep)>,
    /// Continuation sweeps for other schedules with the main β.
    pub by_schedule: Vec<Sweep>,
}

impl ExactResult {
    /// Iterations to the target of the best vanilla run over those of the best continuation run.
    pub fn speedup(&self) -> Option<f64> {
        match (self.vanilla.best().hit, self.continuation.best().hit) {
            (Some(v), Some(c)) => Some(v as f64 / c.max(1) as f64),
            _ => None,
        }
    }
}

fn pick_best(runs: &[Run]) -> usize {
    let key = |r: &Run| (r.hit.unwrap_or(usize::MAX), -r.final_value());
    (0..runs.len())
        .min_by(|&a, &b| key(&runs[a]).partial_cmp(&key(&runs[b])).unwrap())
        .unwrap_or(0)
}

/// Runs both sweeps (learning rates in parallel on the available cores).
pub fn exact_experiment(cfg: &ExactConfig) -> Result<ExactResult, GridError> {
    cfg.validate()?;
    let world = GridWorld::paper(cfg.gamma)?;
    let beta = random_behavior(world.n_states(), cfg.behavior_seed);
    let optimal_value = world.optimal_value();
    let target = cfg.target_fraction * optimal_value;
    let initial_value = world.value(&softmax(&bad_init(world.n_states(), cfg.init_right_logit)));
    let methods = [
        Method::Vanilla,
        Method::Continuation {
            tau0: cfg.tau0,
            decay: cfg.tau_decay,
            every: cfg.tau_every,
        },
    ];
    let jobs: Vec<(Method, f64)> = methods
        .iter()
        .flat_map(|&m| cfg.learning_rates.iter().map(move |&lr| (m, lr)))
        .collect();
    let runs = crate::par_map(&jobs, |&(m, lr)| run(&world, cfg, &beta, m, lr, target));
    let n = cfg.learning_rates.len();
    let sweep = |method: Method, rs: &[Run]| Sweep {
        method,
        best: pick_best(rs),
        runs: rs.to_vec(),
    };
    // Robustness: other β draws and other schedules, continuation only, shorter runs.
    let short = ExactConfig {
        iterations: cfg.robustness_iterations.min(cfg.iterations),
        ..cfg.clone()
    };
    let betas: Vec<(u64, Policy)> = cfg
        .robustness_seeds
        .iter()
        .map(|&seed| (seed, random_behavior(world.n_states(), seed)))
        .collect();
    let seed_jobs: Vec<(usize, f64)> = (0..betas.len())
        .flat_map(|i| cfg.learning_rates.iter().map(move |&lr| (i, lr)))
        .collect();
    let seed_runs = crate::par_map(&seed_jobs, |&(i, lr)| {
        run(&world, &short, &betas[i].1, methods[1], lr, target)
    });
    let others: Vec<Method> = cfg
        .other_schedules
        .iter()
        .map(|&(tau0, decay, every)| Method::Continuation { tau0, decay, every })
        .collect();
    let sched_jobs: Vec<(usize, f64)> = (0..others.len())
        .flat_map(|i| cfg.learning_rates.iter().map(move |&lr| (i, lr)))
        .collect();
    let sched_runs = crate::par_map(&sched_jobs, |&(i, lr)| {
        run(&world, &short, &beta, others[i], lr, target)
    });
    Ok(ExactResult {
        optimal_value,
        initial_value,
        target,
        vanilla: sweep(methods[0], &runs[..n]),
        continuation: sweep(methods[1], &runs[n..2 * n]),
        by_seed: betas
            .iter()
            .enumerate()
            .map(|(i, (seed, _))| (*seed, sweep(methods[1], &seed_runs[i * n..(i + 1) * n])))
            .collect(),
        by_schedule: others
            .iter()
            .enumerate()
            .map(|(i, &m)| sweep(m, &sched_runs[i * n..(i + 1) * n]))
            .collect(),
        beta,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn world() -> GridWorld {
        GridWorld::paper(0.9).unwrap()
    }

    /// The analytic gradient against central finite differences of Ṽ^{π_θ,τ}(ρ).
    #[test]
    fn analytic_gradient_matches_finite_differences() {
        let w = world();
        let beta = random_behavior(w.n_states(), 3);
        let mut rng = StdRng::seed_from_u64(1);
        let theta: Vec<[f64; A]> = (0..w.n_states())
            .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
            .collect();
        for tau in [0.0, 0.2] {
            let g = gradient(&w, &theta, &beta, tau);
            let f = |th: &Vec<[f64; A]>| w.soft_evaluate(&softmax(th), &beta, tau).v[w.start()];
            for &(s, a) in &[
                (w.start(), 2),
                (w.state(4, 3), 0),
                (w.state(7, 2), 1),
                (w.state(0, 0), 3),
            ] {
                let h = 1e-5;
                let mut p = theta.clone();
                p[s][a] += h;
                let mut m = theta.clone();
                m[s][a] -= h;
                let fd = (f(&p) - f(&m)) / (2.0 * h);
                assert!(
                    (fd - g.grad[s][a]).abs() < 1e-7,
                    "τ {tau} state {s} action {a}: analytic {} finite difference {fd}",
                    g.grad[s][a]
                );
            }
        }
    }

    /// The largest |π(a|s) − β(a|s) exp(Q̃^{π,τ}(s,a)/τ) / Z(s)| over non-terminal states, and
    /// the same weighted by the discounted visitation d^π_ρ(s).
    fn theorem3_gap(w: &GridWorld, pi: &Policy, beta: &Policy, tau: f64) -> (f64, f64) {
        let (vals, d) = w.soft_evaluate_and_visitation(pi, beta, tau);
        let (mut worst, mut weighted) = (0.0f64, 0.0f64);
        for s in (0..w.n_states()).filter(|&s| !w.is_terminal(s)) {
            let form = improve(&vals.q[s], &beta[s], tau);
            for a in 0..A {
                let gap = (pi[s][a] - form[a]).abs();
                worst = worst.max(gap);
                weighted = weighted.max(gap * d[s]);
            }
        }
        (worst, weighted)
    }

    /// Theorem 3: at the fixed point of soft policy iteration for a given τ, the policy is
    /// π(a|s) ∝ β(a|s) exp(Q̃^{π,τ}(s,a)/τ) with Q̃ the soft Q of that same policy, and the soft
    /// value rose at every iteration on the way (Lemma 2).
    #[test]
    fn soft_policy_iteration_fixed_point_has_the_form_of_theorem_3() {
        let w = world();
        let beta = random_behavior(w.n_states(), 11);
        for tau in [1.0, 0.1] {
            // One improvement step from β is far from the form; the fixed point is on it.
            assert!(theorem3_gap(&w, &beta, &beta, tau).0 > 0.05);
            let mut pi = beta.clone();
            let mut last = f64::NEG_INFINITY;
            for _ in 0..200 {
                let vals = w.soft_evaluate(&pi, &beta, tau);
                assert!(
                    vals.v[w.start()] >= last - 1e-12,
                    "Lemma 2: soft value fell"
                );
                last = vals.v[w.start()];
                pi = (0..w.n_states())
                    .map(|s| improve(&vals.q[s], &beta[s], tau))
                    .collect();
            }
            let (fixed, _, iters) = soft_policy_iteration(&w, &beta, tau, 1e-13, 10_000);
            assert!(
                iters < 10_000,
                "τ {tau}: soft policy iteration did not converge"
            );
            let (gap, _) = theorem3_gap(&w, &fixed, &beta, tau);
            assert!(gap < 1e-9, "τ {tau}: max |π − β exp(Q/τ)/Z| = {gap}");
        }
    }

    /// The continuation's optimiser, gradient ascent on Ṽ^{π,τ}(ρ) at a fixed τ from the bad
    /// initialisation, heads for the same fixed point: the Theorem 3 form holds wherever the
    /// policy goes (visitation-weighted), and its soft value approaches that of soft policy
    /// iteration (Theorem 2: no policy does better).
    #[test]
    fn gradient_ascent_at_fixed_tau_reaches_the_theorem_3_form() {
        let w = world();
        let beta = random_behavior(w.n_states(), 11);
        let tau = 0.5;
        let (_, best, _) = soft_policy_iteration(&w, &beta, tau, 1e-12, 10_000);
        let mut theta = bad_init(w.n_states(), 3.0);
        let start_gap = theorem3_gap(&w, &softmax(&theta), &beta, tau).1;
        for _ in 0..1500 {
            let g = gradient(&w, &theta, &beta, tau);
            assert!(
                g.soft_value <= best.v[w.start()] + 1e-9,
                "Theorem 2 violated"
            );
            for (t, d) in theta.iter_mut().zip(&g.grad) {
                for a in 0..A {
                    t[a] += 5.0 * d[a];
                }
            }
        }
        let pi = softmax(&theta);
        let (_, weighted) = theorem3_gap(&w, &pi, &beta, tau);
        let value = w.soft_evaluate(&pi, &beta, tau).v[w.start()];
        assert!(
            start_gap > 0.3,
            "the bad start is far from the form ({start_gap})"
        );
        assert!(weighted < 5e-3, "visitation-weighted gap {weighted}");
        // From 3.3 below the optimum to within 1 %: linear-rate territory (Theorem 1).
        let start_value_gap = best.v[w.start()]
            - w.soft_evaluate(&softmax(&bad_init(w.n_states(), 3.0)), &beta, tau)
                .v[w.start()];
        assert!(start_value_gap > 1.0);
        assert!(
            best.v[w.start()] - value < 1e-2,
            "gradient ascent {value} vs soft policy iteration {}",
            best.v[w.start()]
        );
    }

    #[test]
    fn schedule_and_validation() {
        let m = Method::Continuation {
            tau0: 1.0,
            decay: 0.1,
            every: 100,
        };
        assert_eq!(m.tau(0), 1.0);
        assert!((m.tau(250) - 0.01).abs() < 1e-15);
        assert_eq!(Method::Vanilla.tau(5), 0.0);
        let bad = ExactConfig {
            learning_rates: vec![],
            ..Default::default()
        };
        assert!(bad.validate().is_err());
        let beta = random_behavior(5, 0);
        for d in &beta {
            assert!((d.iter().sum::<f64>() - 1.0).abs() < 1e-12 && d.iter().all(|&x| x > 0.0));
        }
        assert_ne!(beta[0], beta[1]);
    }
}
