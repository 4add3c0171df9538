//! The grid world of appendix C.1 as an exact tabular MDP, and what can be computed from it
//! exactly: soft policy evaluation (Eq. 1–2, by solving the linear system), optimal values
//! (value iteration and policy iteration), discounted and finite-horizon visitation.
//!
//! The layout (row 0 at the top; `S` the start, digits the terminal rewards):
//!
//! ```text
//!        0    1    2    3    4    5    6    7    8
//!   0    .    .    .    .    .    .   [0]   .    .
//!   1    .    .    .    .    .    .    .    .    .
//!   2    .    .    .    .    .    .    .    .    .
//!   3    .    .    .    .    .    .    .    .    .
//!   4   [1]   .    .    .    S    .    .    .   [0]
//!   5    .    .    .    .    .    .    .    .    .
//!   6    .    .    .    .    .    .    .    .    .
//!   7    .    .    .    .    .    .    .    .    .
//!   8    .    .    .  [0.9]  .    .    .    .    .
//! ```
//!
//! Actions up / down / left / right move one cell; a move off the grid leaves the agent where
//! it is. Entering a terminal cell pays that cell's reward and ends the episode; every other
//! step pays 0. There is no time limit. The best path is the four steps left from `S` to the
//! reward 1; the 0.9 is five steps away; a policy that drifts right ends in the zero-reward
//! terminal four steps to the right (Figure 1a). This is `anneal/GridWorld-v0` of
//! `python-sim/anneal_sim/gridworld.py`; the bridge test checks that both agree.

use crate::linalg::Lu;
use crate::GridError;

/// The four actions, in the order of the env's `Discrete(4)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    Up = 0,
    Down = 1,
    Left = 2,
    Right = 3,
}

/// Number of actions.
pub const A: usize = 4;

impl Action {
    pub const ALL: [Action; A] = [Action::Up, Action::Down, Action::Left, Action::Right];

    /// (row, col) change of the move.
    pub fn delta(self) -> (isize, isize) {
        match self {
            Action::Up => (-1, 0),
            Action::Down => (1, 0),
            Action::Left => (0, -1),
            Action::Right => (0, 1),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Action::Up => "up",
            Action::Down => "down",
            Action::Left => "left",
            Action::Right => "right",
        }
    }
}

/// A terminal cell and the reward for entering it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Terminal {
    pub row: usize,
    pub col: usize,
    pub reward: f64,
}

/// Where things are on the board.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub size: usize,
    pub start: (usize, usize),
    pub terminals: Vec<Terminal>,
}

impl Layout {
    /// The 9 × 9 grid of appendix C.1 (see the module docs for the picture).
    pub fn paper() -> Layout {
        Layout {
            size: 9,
            start: (4, 4),
            terminals: vec![
                Terminal {
                    row: 4,
                    col: 0,
                    reward: 1.0,
                },
                Terminal {
                    row: 8,
                    col: 3,
                    reward: 0.9,
                },
                Terminal {
                    row: 4,
                    col: 8,
                    reward: 0.0,
                },
                Terminal {
                    row: 0,
                    col: 6,
                    reward: 0.0,
                },
            ],
        }
    }
}

/// A stochastic policy (or behavior policy): `p[s][a]`, one distribution per state. Terminal
/// states carry a distribution too; it is never used.
pub type Policy = Vec<[f64; A]>;

/// The uniform policy over `n` states.
pub fn uniform_policy(n: usize) -> Policy {
    vec![[1.0 / A as f64; A]; n]
}

/// The softmax of per-state logits, computed stably.
pub fn softmax(logits: &[[f64; A]]) -> Policy {
    logits
        .iter()
        .map(|l| {
            let m = l.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e = l.map(|x| (x - m).exp());
            let z: f64 = e.iter().sum();
            e.map(|x| x / z)
        })
        .collect()
}

/// Exact soft values of a policy (Eq. 1 and 2): `v[s]` = Ṽ^{π,τ}(s), `q[s][a]` = Q̃^{π,τ}(s,a).
/// Terminal states have value 0.
#[derive(Debug, Clone)]
pub struct SoftValues {
    pub v: Vec<f64>,
    pub q: Vec<[f64; A]>,
}

/// The grid world as a tabular MDP with a discount.
#[derive(Debug, Clone)]
pub struct GridWorld {
    layout: Layout,
    gamma: f64,
    next: Vec<[usize; A]>,
    reward: Vec<[f64; A]>,
    terminal: Vec<bool>,
    /// Index of each non-terminal state in the linear systems (`usize::MAX` for terminals).
    inner: Vec<usize>,
    n_inner: usize,
}

impl GridWorld {
    /// Builds the exact model. `gamma` must lie in (0, 1).
    pub fn new(layout: Layout, gamma: f64) -> Result<GridWorld, GridError> {
        if !(gamma > 0.0 && gamma < 1.0) {
            return Err(GridError::input(format!(
                "the discount γ must lie in (0, 1), got {gamma}"
            )));
        }
        let n = layout.size;
        if n < 2 {
            return Err(GridError::input("the grid must be at least 2 × 2"));
        }
        let inside = |(r, c): (usize, usize)| r < n && c < n;
        if !inside(layout.start) {
            return Err(GridError::input("the start lies outside the grid"));
        }
        let mut terminal = vec![false; n * n];
        let mut term_reward = vec![0.0; n * n];
        for t in &layout.terminals {
            if !inside((t.row, t.col)) || (t.row, t.col) == layout.start {
                return Err(GridError::input(format!(
                    "terminal ({}, {}) lies outside the grid or on the start",
                    t.row, t.col
                )));
            }
            terminal[t.row * n + t.col] = true;
            term_reward[t.row * n + t.col] = t.reward;
        }
        let mut next = vec![[0; A]; n * n];
        let mut reward = vec![[0.0; A]; n * n];
        for s in 0..n * n {
            let (r, c) = (s / n, s % n);
            for a in Action::ALL {
                let (dr, dc) = a.delta();
                let (nr, nc) = (r as isize + dr, c as isize + dc);
                let s2 = if nr < 0 || nc < 0 || nr >= n as isize || nc >= n as isize {
                    s
                } else {
                    nr as usize * n + nc as usize
                };
                next[s][a as usize] = s2;
                reward[s][a as usize] = if terminal[s2] { term_reward[s2] } else { 0.0 };
            }
        }
        let mut inner = vec![usize::MAX; n * n];
        let mut n_inner = 0;
        for s in 0..n * n {
            if !terminal[s] {
                inner[s] = n_inner;
                n_inner += 1;
            }
        }
        Ok(GridWorld {
            layout,
            gamma,
            next,
            reward,
            terminal,
            inner,
            n_inner,
        })
    }

    /// The paper's grid world with discount `gamma`.
    pub fn paper(gamma: f64) -> Result<GridWorld, GridError> {
        GridWorld::new(Layout::paper(), gamma)
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }
    pub fn size(&self) -> usize {
        self.layout.size
    }
    pub fn n_states(&self) -> usize {
        self.next.len()
    }
    pub fn gamma(&self) -> f64 {
        self.gamma
    }
    pub fn state(&self, row: usize, col: usize) -> usize {
        row * self.layout.size + col
    }
    pub fn coords(&self, s: usize) -> (usize, usize) {
        (s / self.layout.size, s % self.layout.size)
    }
    /// The start state (ρ is a point mass on it).
    pub fn start(&self) -> usize {
        self.state(self.layout.start.0, self.layout.start.1)
    }
    pub fn is_terminal(&self, s: usize) -> bool {
        self.terminal[s]
    }
    /// The deterministic successor of `s` under `a`.
    pub fn next(&self, s: usize, a: usize) -> usize {
        self.next[s][a]
    }
    /// r(s, a): the reward of the terminal entered, else 0.
    pub fn reward(&self, s: usize, a: usize) -> f64 {
        self.reward[s][a]
    }
    /// One step: (next state, reward, terminated).
    pub fn step(&self, s: usize, a: usize) -> (usize, f64, bool) {
        let s2 = self.next[s][a];
        (s2, self.reward[s][a], self.terminal[s2])
    }

    /// Checks that a policy has one distribution per state: finite, non-negative entries
    /// summing to 1.
    pub fn check_policy(&self, p: &Policy, what: &str) -> Result<(), GridError> {
        if p.len() != self.n_states() {
            return Err(GridError::input(format!(
                "{what} has {} states, the grid has {}",
                p.len(),
                self.n_states()
            )));
        }
        for (s, d) in p.iter().enumerate() {
            let sum: f64 = d.iter().sum();
            if d.iter().any(|x| !x.is_finite() || *x < 0.0) || (sum - 1.0).abs() > 1e-9 {
                return Err(GridError::input(format!(
                    "{what} at state {s} is not a distribution: {d:?}"
                )));
            }
        }
        Ok(())
    }

    /// I − γ P_π over the non-terminal states, row-major.
    fn system(&self, pi: &Policy) -> Vec<f64> {
        let m = self.n_inner;
        let mut a = vec![0.0; m * m];
        for s in 0..self.n_states() {
            let i = self.inner[s];
            if i == usize::MAX {
                continue;
            }
            a[i * m + i] += 1.0;
            for (act, &p) in pi[s].iter().enumerate() {
                let j = self.inner[self.next[s][act]];
                if j != usize::MAX && p != 0.0 {
                    a[i * m + j] -= self.gamma * p;
                }
            }
        }
        a
    }

    /// Soft policy evaluation in closed form: Ṽ = (I − γ P_π)⁻¹ r̃_π with the KL-regularised
    /// reward r̃_π(s) = Σ_a π(a|s) [r(s,a) − τ log(π(a|s)/β(a|s))] (Eq. 1), then
    /// Q̃(s,a) = r(s,a) + γ Ṽ(s') (Eq. 2). With τ = 0 this is ordinary evaluation and `beta`
    /// is not read.
    pub fn soft_evaluate(&self, pi: &Policy, beta: &Policy, tau: f64) -> SoftValues {
        self.soft_evaluate_with(pi, beta, tau).0
    }

    /// [`soft_evaluate`](Self::soft_evaluate), also returning the factorisation for visitation.
    fn soft_evaluate_with(&self, pi: &Policy, beta: &Policy, tau: f64) -> (SoftValues, Lu) {
        let lu = Lu::factor(self.system(pi), self.n_inner).expect("I − γP is invertible for γ < 1");
        let mut rhs = vec![0.0; self.n_inner];
        for s in 0..self.n_states() {
            let i = self.inner[s];
            if i == usize::MAX {
                continue;
            }
            rhs[i] = (0..A)
                .map(|a| {
                    let p = pi[s][a];
                    if p == 0.0 {
                        0.0
                    } else {
                        p * (self.reward[s][a] - kl_term(tau, p, beta[s][a]))
                    }
                })
                .sum();
        }
        let x = lu.solve(&rhs);
        let v: Vec<f64> = (0..self.n_states())
            .map(|s| match self.inner[s] {
                usize::MAX => 0.0,
                i => x[i],
            })
            .collect();
        let q = (0..self.n_states())
            .map(|s| {
                let mut row = [0.0; A];
                if !self.terminal[s] {
                    for (a, q) in row.iter_mut().enumerate() {
                        *q = self.reward[s][a] + self.gamma * v[self.next[s][a]];
                    }
                }
                row
            })
            .collect();
        (SoftValues { v, q }, lu)
    }

    /// Soft values and the discounted state visitation from ρ,
    /// `d(s) = Σ_t γ^t P(s_t = s)` (not normalised; 0 at terminals), from one factorisation.
    pub fn soft_evaluate_and_visitation(
        &self,
        pi: &Policy,
        beta: &Policy,
        tau: f64,
    ) -> (SoftValues, Vec<f64>) {
        let (vals, lu) = self.soft_evaluate_with(pi, beta, tau);
        let mut rho = vec![0.0; self.n_inner];
        rho[self.inner[self.start()]] = 1.0;
        let y = lu.solve_transposed(&rho);
        let d = (0..self.n_states())
            .map(|s| match self.inner[s] {
                usize::MAX => 0.0,
                i => y[i],
            })
            .collect();
        (vals, d)
    }

    /// V^π(ρ): the ordinary (unregularised) value of the start state.
    pub fn value(&self, pi: &Policy) -> f64 {
        self.soft_evaluate(pi, pi, 0.0).v[self.start()]
    }

    /// Optimal values by value iteration: V ← max_a r + γ V(s'), until the largest change is
    /// below `tol`.
    pub fn value_iteration(&self, tol: f64) -> Vec<f64> {
        let mut v = vec![0.0; self.n_states()];
        loop {
            let mut delta: f64 = 0.0;
            for s in 0..self.n_states() {
                if self.terminal[s] {
                    continue;
                }
                let best = (0..A)
                    .map(|a| self.reward[s][a] + self.gamma * v[self.next[s][a]])
                    .fold(f64::NEG_INFINITY, f64::max);
                delta = delta.max((best - v[s]).abs());
                v[s] = best;
            }
            if delta < tol {
                return v;
            }
        }
    }

    /// Optimal values and a deterministic optimal policy by policy iteration, each policy
    /// evaluated exactly (the linear system). Ties go to the lower action index.
    pub fn policy_iteration(&self) -> (Vec<f64>, Policy) {
        let mut greedy = vec![Action::Right as usize; self.n_states()];
        loop {
            let pi = one_hot(&greedy);
            let vals = self.soft_evaluate(&pi, &pi, 0.0);
            let mut changed = false;
            for s in 0..self.n_states() {
                if self.terminal[s] {
                    continue;
                }
                let q = vals.q[s];
                let best = (0..A).fold(0, |b, a| if q[a] > q[b] + 1e-12 { a } else { b });
                if q[best] > q[greedy[s]] + 1e-12 {
                    greedy[s] = best;
                    changed = true;
                }
            }
            if !changed {
                return (vals.v, pi);
            }
        }
    }

    /// The optimal value of the start state, V*(ρ).
    pub fn optimal_value(&self) -> f64 {
        self.policy_iteration().0[self.start()]
    }

    /// Expected number of visits to each state within the first `horizon` steps from ρ
    /// (terminal cells count the arrival). What running the policy in the env would show.
    pub fn visits(&self, pi: &Policy, horizon: usize) -> Vec<f64> {
        let mut p = vec![0.0; self.n_states()];
        p[self.start()] = 1.0;
        let mut count = vec![0.0; self.n_states()];
        for _ in 0..horizon {
            let mut q = vec![0.0; self.n_states()];
            for s in 0..self.n_states() {
                if p[s] == 0.0 {
                    continue;
                }
                count[s] += p[s];
                if self.terminal[s] {
                    continue;
                }
                for a in 0..A {
                    q[self.next[s][a]] += p[s] * pi[s][a];
                }
            }
            p = q;
        }
        count
    }

    /// A text picture of the board: `S` start, `[r]` terminals with their reward, and an
    /// optional glyph per state (e.g. the greedy action).
    pub fn ascii(&self, glyph: Option<&dyn Fn(usize) -> String>) -> String {
        let n = self.size();
        let mut out = String::from("     ");
        for c in 0..n {
            out.push_str(&format!("{c:^6}"));
        }
        out.push('\n');
        for r in 0..n {
            out.push_str(&format!("{r:>3}  "));
            for c in 0..n {
                let s = self.state(r, c);
                let cell = if self.terminal[s] {
                    format!("[{}]", fmt_reward(self.terminal_reward(s)))
                } else if s == self.start() {
                    "S".to_string()
                } else if let Some(g) = glyph {
                    g(s)
                } else {
                    ".".to_string()
                };
                out.push_str(&format!("{cell:^6}"));
            }
            out.push('\n');
        }
        out
    }

    /// The reward for entering terminal `s` (0 for other states).
    pub fn terminal_reward(&self, s: usize) -> f64 {
        self.layout
            .terminals
            .iter()
            .find(|t| self.state(t.row, t.col) == s)
            .map(|t| t.reward)
            .unwrap_or(0.0)
    }

    /// Shortest path (in actions) from `from` to `to` through non-terminal cells, by
    /// breadth-first search; `to` itself may be terminal.
    pub fn path(&self, from: usize, to: usize) -> Option<Vec<usize>> {
        let n = self.n_states();
        let mut prev = vec![usize::MAX; n];
        let mut seen = vec![false; n];
        let mut queue = std::collections::VecDeque::from([from]);
        seen[from] = true;
        while let Some(s) = queue.pop_front() {
            if s == to {
                let mut acts = Vec::new();
                let mut cur = to;
                while cur != from {
                    let a = prev[cur];
                    let (pr, pc) = {
                        let (dr, dc) = Action::ALL[a].delta();
                        let (r, c) = self.coords(cur);
                        ((r as isize - dr) as usize, (c as isize - dc) as usize)
                    };
                    cur = self.state(pr, pc);
                    acts.push(a);
                }
                acts.reverse();
                return Some(acts);
            }
            if self.terminal[s] {
                continue;
            }
            for a in 0..A {
                let s2 = self.next[s][a];
                if !seen[s2] {
                    seen[s2] = true;
                    prev[s2] = a;
                    queue.push_back(s2);
                }
            }
        }
        None
    }
}

/// τ π-weighted log-ratio term of the KL-regularised reward, τ log(π/β); 0 when τ = 0.
fn kl_term(tau: f64, p: f64, b: f64) -> f64 {
    if tau == 0.0 {
        0.0
    } else {
        tau * (p / b).ln()
    }
}

/// KL(π(·|s) ‖ β(·|s)).
pub fn kl(p: &[f64; A], b: &[f64; A]) -> f64 {
    (0..A)
        .filter(|&a| p[a] > 0.0)
        .map(|a| p[a] * (p[a] / b[a]).ln())
        .sum()
}

/// The deterministic policy taking `acts[s]` in state `s`.
pub fn one_hot(acts: &[usize]) -> Policy {
    acts.iter()
        .map(|&a| {
            let mut d = [0.0; A];
            d[a] = 1.0;
            d
        })
        .collect()
}

fn fmt_reward(r: f64) -> String {
    if r == r.round() {
        format!("{r:.0}")
    } else {
        format!("{r}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    fn world() -> GridWorld {
        GridWorld::paper(0.9).unwrap()
    }

    fn random_policy(n: usize, rng: &mut StdRng) -> Policy {
        (0..n)
            .map(|_| {
                let u: [f64; A] = std::array::from_fn(|_| rng.random_range(0.05..1.0));
                let z: f64 = u.iter().sum();
                u.map(|x| x / z)
            })
            .collect()
    }

    #[test]
    fn layout_is_the_documented_one() {
        let w = world();
        assert_eq!(w.n_states(), 81);
        assert_eq!(w.start(), 40);
        let terminals: Vec<usize> = (0..81).filter(|&s| w.is_terminal(s)).collect();
        assert_eq!(terminals, vec![6, 36, 44, 75]);
        // Entering the reward-1 cell from its right neighbour pays 1 and terminates.
        assert_eq!(
            w.step(w.state(4, 1), Action::Left as usize),
            (36, 1.0, true)
        );
        assert_eq!(
            w.step(w.state(7, 3), Action::Down as usize),
            (75, 0.9, true)
        );
        assert_eq!(
            w.step(w.state(4, 7), Action::Right as usize),
            (44, 0.0, true)
        );
        // Walls keep the agent in place.
        assert_eq!(w.step(0, Action::Up as usize), (0, 0.0, false));
        assert_eq!(w.step(80, Action::Right as usize), (80, 0.0, false));
        assert!(GridWorld::paper(1.0).is_err());
        assert!(w.ascii(None).contains("[0.9]"));
    }

    /// Exact soft policy evaluation against Monte-Carlo returns of the same policy, at the
    /// start state and for one state-action pair.
    #[test]
    fn soft_evaluation_matches_monte_carlo() {
        let w = world();
        let mut rng = StdRng::seed_from_u64(7);
        let pi = random_policy(w.n_states(), &mut rng);
        let beta = random_policy(w.n_states(), &mut rng);
        let tau = 0.3;
        let exact = w.soft_evaluate(&pi, &beta, tau);
        // Monte-Carlo: Σ_t γ^t (r_t − τ log π/β), episodes cut when γ^t < 1e-10.
        let episode = |s0: usize, first: Option<usize>, rng: &mut StdRng| {
            let (mut s, mut g, mut disc) = (s0, 0.0, 1.0);
            let mut t = 0;
            loop {
                let a = match (t, first) {
                    (0, Some(a)) => a,
                    _ => crate::batch::sample_action(&pi[s], rng),
                };
                // The first action of a Q estimate is given, so it carries no log-ratio.
                let pen = if t == 0 && first.is_some() {
                    0.0
                } else {
                    tau * (pi[s][a] / beta[s][a]).ln()
                };
                let (s2, r, done) = w.step(s, a);
                g += disc * (r - pen);
                disc *= w.gamma();
                t += 1;
                if done || disc < 1e-10 {
                    return g;
                }
                s = s2;
            }
        };
        let n = 20_000;
        for (s0, first, expect) in [
            (w.start(), None, exact.v[w.start()]),
            (
                w.state(4, 2),
                Some(Action::Left as usize),
                exact.q[w.state(4, 2)][2],
            ),
        ] {
            let xs: Vec<f64> = (0..n).map(|_| episode(s0, first, &mut rng)).collect();
            let mean = xs.iter().sum::<f64>() / n as f64;
            let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            let se = (var / n as f64).sqrt();
            assert!(
                (mean - expect).abs() < 4.0 * se + 1e-9,
                "state {s0}: Monte-Carlo {mean:.5} ± {se:.5}, exact {expect:.5}"
            );
            assert!(se < 0.02, "the check must be sharp, se {se}");
        }
        // And the exact values satisfy the soft Bellman equation (Lemma 1's fixed point).
        for s in 0..w.n_states() {
            if w.is_terminal(s) {
                continue;
            }
            let v: f64 = (0..A)
                .map(|a| pi[s][a] * (exact.q[s][a] - tau * (pi[s][a] / beta[s][a]).ln()))
                .sum();
            assert!((v - exact.v[s]).abs() < 1e-10);
        }
    }

    /// The optimal value from exact policy iteration equals value iteration's, and both equal
    /// the closed form γ^(d−1) R of the best terminal at distance d.
    #[test]
    fn optimal_value_equals_value_iteration() {
        let w = world();
        let (v_pi, pi) = w.policy_iteration();
        let v_vi = w.value_iteration(1e-13);
        for s in 0..w.n_states() {
            assert!(
                (v_pi[s] - v_vi[s]).abs() < 1e-10,
                "state {s}: policy iteration {} value iteration {}",
                v_pi[s],
                v_vi[s]
            );
            if w.is_terminal(s) {
                continue;
            }
            let closed = w
                .layout()
                .terminals
                .iter()
                .map(|t| {
                    let d = w.path(s, w.state(t.row, t.col)).unwrap().len() as i32;
                    w.gamma().powi(d - 1) * t.reward
                })
                .fold(0.0, f64::max);
            assert!((v_vi[s] - closed).abs() < 1e-10, "state {s}");
        }
        assert!((w.optimal_value() - 0.9f64.powi(3)).abs() < 1e-12);
        assert!((w.value(&pi) - w.optimal_value()).abs() < 1e-12);
    }

    #[test]
    fn visitation_sums_and_discounted_occupancy() {
        let w = world();
        let pi = uniform_policy(w.n_states());
        let visits = w.visits(&pi, 50);
        assert!((visits[w.start()] - 1.0).abs() > 0.0 && visits[w.start()] >= 1.0);
        // Σ_s visits over the horizon ≤ horizon, and equals it minus the mass absorbed early.
        let total: f64 = visits.iter().sum();
        assert!(total <= 50.0 + 1e-9);
        // Discounted occupancy: Σ_s d(s) r_π(s) = V(ρ).
        let (vals, d) = w.soft_evaluate_and_visitation(&pi, &pi, 0.0);
        let r_pi: f64 = (0..w.n_states())
            .map(|s| d[s] * (0..A).map(|a| pi[s][a] * w.reward(s, a)).sum::<f64>())
            .sum();
        assert!((r_pi - vals.v[w.start()]).abs() < 1e-12);
        assert!(d[w.start()] >= 1.0);
    }
}
