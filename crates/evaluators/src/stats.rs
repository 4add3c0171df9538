//! Statistics over seeds beyond mean ± std, after Agarwal et al. 2021, "Deep Reinforcement
//! Learning at the Edge of the Statistical Precipice" (the `rliable` package): the
//! interquartile mean, percentile bootstrap confidence intervals (stratified: seeds are
//! resampled within each dataset), and the probability of improvement.
//!
//! Conventions follow rliable's: the IQM is `scipy.stats.trim_mean(x, 0.25)` (⌊n/4⌋ values cut
//! from each end, so with 3 seeds it is their mean); the probability that X improves on Y is
//! `P(x > y) + ½ P(x = y)` over all pairs of runs (the Mann–Whitney statistic over n·m); the
//! intervals are percentile intervals of the statistic over bootstrap resamples, from a seeded
//! RNG so that a table is the same every time it is made.

use rand::{Rng, SeedableRng};

/// A point estimate with its confidence interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    pub point: f64,
    pub lo: f64,
    pub hi: f64,
}

/// The interquartile mean: the mean of the values left after cutting ⌊n/4⌋ from each end of
/// the sorted values (NaN for none).
pub fn iqm(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    let cut = v.len() / 4;
    let kept = &v[cut..v.len() - cut];
    kept.iter().sum::<f64>() / kept.len() as f64
}

/// `P(X > Y) + ½ P(X = Y)` for one run of each drawn at random (NaN if either is empty).
pub fn prob_improvement(x: &[f64], y: &[f64]) -> f64 {
    let mut s = 0.0;
    for a in x {
        for b in y {
            s += if a > b {
                1.0
            } else if a == b {
                0.5
            } else {
                0.0
            };
        }
    }
    s / (x.len() * y.len()) as f64
}

/// Bootstrap resamples and the interval's coverage.
#[derive(Debug, Clone, Copy)]
pub struct Bootstrap {
    pub reps: usize,
    /// 0.95: the 2.5 and 97.5 percentiles.
    pub confidence: f64,
    pub seed: u64,
}

impl Default for Bootstrap {
    fn default() -> Self {
        Bootstrap {
            reps: 10_000,
            confidence: 0.95,
            seed: 0,
        }
    }
}

impl Bootstrap {
    /// The percentile interval of `stat` over resamples of `strata` (each resampled with
    /// replacement within itself, to its own size), around `stat` of the data as given.
    pub fn interval(&self, strata: &[&[f64]], stat: impl Fn(&[Vec<f64>]) -> f64) -> Interval {
        let data: Vec<Vec<f64>> = strata.iter().map(|s| s.to_vec()).collect();
        let point = stat(&data);
        let mut rng = rand::rngs::StdRng::seed_from_u64(self.seed);
        let mut stats = Vec::with_capacity(self.reps);
        let mut sample: Vec<Vec<f64>> = data.iter().map(|s| vec![0.0; s.len()]).collect();
        for _ in 0..self.reps {
            for (dst, src) in sample.iter_mut().zip(&data) {
                for d in dst.iter_mut() {
                    *d = src[rng.random_range(0..src.len())];
                }
            }
            stats.push(stat(&sample));
        }
        stats.sort_by(f64::total_cmp);
        let q = |p: f64| {
            // Linear interpolation between order statistics (numpy's default percentile).
            let h = p * (stats.len() - 1) as f64;
            let (i, f) = (h.floor() as usize, h - h.floor());
            let j = (i + 1).min(stats.len() - 1);
            stats[i] + f * (stats[j] - stats[i])
        };
        let tail = (1.0 - self.confidence) / 2.0;
        Interval {
            point,
            lo: q(tail),
            hi: q(1.0 - tail),
        }
    }

    /// The IQM of `xs` with its interval.
    pub fn iqm(&self, xs: &[f64]) -> Interval {
        self.interval(&[xs], |s| iqm(&s[0]))
    }

    /// The probability that `x` improves on `y`, with its interval (both resampled).
    pub fn prob_improvement(&self, x: &[f64], y: &[f64]) -> Interval {
        self.interval(&[x, y], |s| prob_improvement(&s[0], &s[1]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iqm_and_improvement_match_their_definitions() {
        // scipy.stats.trim_mean(range(1, 9), 0.25) = mean(3, 4, 5, 6).
        assert_eq!(iqm(&[8.0, 1.0, 2.0, 7.0, 3.0, 6.0, 4.0, 5.0]), 4.5);
        // Three seeds: nothing is cut.
        assert_eq!(iqm(&[1.0, 2.0, 6.0]), 3.0);
        // A far outlier among 8 does not move it.
        assert_eq!(iqm(&[1e9, 1.0, 2.0, 7.0, 3.0, 6.0, 4.0, 5.0]), 4.5);
        assert_eq!(prob_improvement(&[1.0, 2.0, 3.0], &[2.0, 2.0, 2.0]), 0.5);
        assert_eq!(prob_improvement(&[5.0, 6.0], &[1.0, 2.0, 3.0]), 1.0);
        assert_eq!(prob_improvement(&[1.0], &[1.0]), 0.5);
    }

    #[test]
    fn bootstrap_intervals_cover_the_point_shrink_with_data_and_repeat() {
        let b = Bootstrap::default();
        let few = [10.0, 12.0, 14.0];
        let i = b.iqm(&few);
        assert_eq!(i.point, 12.0);
        assert!(
            i.lo >= 10.0 && i.lo < 12.0 && i.hi > 12.0 && i.hi <= 14.0,
            "{i:?}"
        );
        assert_eq!(b.iqm(&few), i, "the same seed, the same interval");
        let many: Vec<f64> = (0..60).map(|k| [10.0, 12.0, 14.0][k % 3]).collect();
        let j = b.iqm(&many);
        assert!(j.hi - j.lo < i.hi - i.lo, "{j:?} vs {i:?}");
        // No spread, no interval.
        let c = b.iqm(&[3.0, 3.0, 3.0]);
        assert_eq!((c.lo, c.point, c.hi), (3.0, 3.0, 3.0));
        // Separated samples: improvement is certain in every resample.
        let p = b.prob_improvement(&[5.0, 6.0, 7.0], &[1.0, 2.0, 3.0]);
        assert_eq!((p.lo, p.point, p.hi), (1.0, 1.0, 1.0));
    }
}
