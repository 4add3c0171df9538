//! Sparse one-hot features of users and movies, shared by the simulator and the policies.
//!
//! A user's features are the one-hots of gender (2), age bucket (7) and occupation, and the
//! one-hot of its id; a movie's are its genre flags and the one-hot of its id. Every active
//! feature has value 1, so an embedding `P x` is the sum of the rows of `P` that the entity
//! activates, and a feature vector is stored as the list of its active columns (CSR).

use crate::data::{MovieLens, AGE_CODES};

/// Rows of 0/1 features, each row the list of its active columns.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SparseRows {
    offsets: Vec<usize>,
    idx: Vec<u32>,
    n_cols: usize,
}

impl SparseRows {
    /// From one list of active columns per row; panics on a column `>= n_cols`.
    pub fn new(rows: Vec<Vec<u32>>, n_cols: usize) -> Self {
        let mut offsets = Vec::with_capacity(rows.len() + 1);
        let mut idx = Vec::new();
        offsets.push(0);
        for r in rows {
            for &c in &r {
                assert!((c as usize) < n_cols, "feature column {c} >= {n_cols}");
            }
            idx.extend_from_slice(&r);
            offsets.push(idx.len());
        }
        SparseRows {
            offsets,
            idx,
            n_cols,
        }
    }
    /// Only the one-hot of the row's own index (`n` rows, `n` columns).
    pub fn identity(n: usize) -> Self {
        Self::new((0..n as u32).map(|i| vec![i]).collect(), n)
    }
    pub fn row(&self, i: usize) -> &[u32] {
        &self.idx[self.offsets[i]..self.offsets[i + 1]]
    }
    pub fn n_rows(&self) -> usize {
        self.offsets.len() - 1
    }
    pub fn n_cols(&self) -> usize {
        self.n_cols
    }
}

/// The features of every user and every movie.
#[derive(Debug, Clone)]
pub struct Catalog {
    pub users: SparseRows,
    pub items: SparseRows,
}

impl Catalog {
    /// `x_u = [gender | age bucket | occupation | user id]`, `y_m = [genres | movie id]`.
    pub fn from_movielens(ml: &MovieLens) -> Self {
        let n_occ = ml.occupations.len();
        let (g0, a0, o0, id0) = (0u32, 2u32, 2 + AGE_CODES.len() as u32, 0u32);
        let id0 = id0 + o0 + n_occ as u32;
        let users = ml
            .users
            .iter()
            .enumerate()
            .map(|(i, u)| {
                vec![
                    g0 + u.gender as u32,
                    a0 + u.age_bucket as u32,
                    o0 + u.occupation as u32,
                    id0 + i as u32,
                ]
            })
            .collect();
        let n_g = ml.genres.len() as u32;
        let items = ml
            .movies
            .iter()
            .enumerate()
            .map(|(i, m)| {
                let mut r: Vec<u32> = m.genres.iter().map(|&g| g as u32).collect();
                r.push(n_g + i as u32);
                r
            })
            .collect();
        Catalog {
            users: SparseRows::new(users, id0 as usize + ml.users.len()),
            items: SparseRows::new(items, n_g as usize + ml.movies.len()),
        }
    }
    /// Ids only (for synthetic problems).
    pub fn ids_only(n_users: usize, n_items: usize) -> Self {
        Catalog {
            users: SparseRows::identity(n_users),
            items: SparseRows::identity(n_items),
        }
    }
    pub fn n_users(&self) -> usize {
        self.users.n_rows()
    }
    pub fn n_items(&self) -> usize {
        self.items.n_rows()
    }
}

/// The probability of positive feedback for every (user, movie) pair, row-major by user.
///
/// Under [`Feedback::Threshold`] every entry is 0 or 1 (`1[p ≥ 0.5]`); under
/// [`Feedback::Bernoulli`] it is the simulator's `p`, and a logged reward is a draw from it.
/// Either way an entry is the *expected* feedback, so precision@k and expected rewards read
/// the table directly, with no sampling noise from the environment in any score.
#[derive(Debug, Clone, PartialEq)]
pub struct RewardTable {
    n_items: usize,
    data: Vec<f32>,
}

impl RewardTable {
    /// `data` holds `n_users × n_items` probabilities in [0, 1].
    pub fn new(n_users: usize, n_items: usize, data: Vec<f32>) -> Self {
        assert_eq!(data.len(), n_users * n_items, "reward table size");
        assert!(
            data.iter().all(|p| (0.0..=1.0).contains(p)),
            "reward table entries are probabilities"
        );
        RewardTable { n_items, data }
    }
    /// The same table from 0/1 feedback.
    pub fn binary(n_users: usize, n_items: usize, data: &[u8]) -> Self {
        Self::new(
            n_users,
            n_items,
            data.iter().map(|&x| (x != 0) as u8 as f32).collect(),
        )
    }
    /// `P(r = 1 | user, item)`.
    pub fn get(&self, user: usize, item: usize) -> f32 {
        self.data[user * self.n_items + item]
    }
    pub fn row(&self, user: usize) -> &[f32] {
        &self.data[user * self.n_items..(user + 1) * self.n_items]
    }
    pub fn n_items(&self) -> usize {
        self.n_items
    }
    pub fn n_users(&self) -> usize {
        self.data.len() / self.n_items.max(1)
    }
    /// Mean probability of positive feedback over all pairs (a uniformly random policy's
    /// expected reward).
    pub fn positive_rate(&self) -> f64 {
        self.data.iter().map(|&x| x as f64).sum::<f64>() / self.data.len().max(1) as f64
    }
    /// One feedback draw for `(user, item)`: `1` with probability `get(user, item)`. Entries
    /// of exactly 0 or 1 draw nothing from `rng`, so threshold feedback is deterministic.
    pub fn draw(&self, user: usize, item: usize, rng: &mut impl rand::Rng) -> f32 {
        let p = self.get(user, item);
        if p <= 0.0 {
            0.0
        } else if p >= 1.0 {
            1.0
        } else {
            (rng.random::<f32>() < p) as u8 as f32
        }
    }
}

/// How the simulator's probability `p(u, m)` becomes feedback.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Feedback {
    /// `r = 1[p ≥ 0.5]`: the same answer every time (anneal's first protocol).
    #[serde(rename = "threshold")]
    Threshold,
    /// `r ~ Bernoulli(p)`, seeded: a simulated user who answers by the model's probability.
    #[serde(rename = "bernoulli")]
    Bernoulli,
}

impl Feedback {
    pub fn key(self) -> &'static str {
        match self {
            Feedback::Threshold => "threshold",
            Feedback::Bernoulli => "bernoulli",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "threshold" | "deterministic" => Some(Feedback::Threshold),
            "bernoulli" | "sampled" => Some(Feedback::Bernoulli),
            _ => None,
        }
    }
}
