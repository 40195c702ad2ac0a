//! Statistics for paired runs. A clean and an attacked run of one episode (or the same episode
//! under a candidate and a baseline checkpoint) share their env seed, so two conditions on a
//! task form a paired 2x2 table and are compared with paired methods:
//!
//! * the exact conditional McNemar test (two-sided: twice the binomial(b + c, 1/2) tail of the
//!   smaller discordant count, at most 1) and its mid-P variant;
//! * Newcombe's hybrid score interval for the difference of paired proportions (Newcombe 1998,
//!   *Statistics in Medicine* 17:2635, method 10: Wilson intervals of both margins combined
//!   with a correction for their correlation);
//! * the Wilson score interval of one proportion; the mean and sample standard deviation of
//!   per-seed rates;
//! * Spearman's rank correlation (ties take their mean rank), for whether an attack objective
//!   ranks prefixes as their ASR does.
//!
//! The unit tests pin these to the worked examples of Fagerland, Lydersen and Laake,
//! *Statistical Analysis of Contingency Tables* (2017), chapter 8.

/// The standard normal quantile of 0.975.
pub const Z95: f64 = 1.959_963_984_540_054;

/// A paired 2x2 table: how many pairs had each combination of outcomes (`first`, `second`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Paired {
    /// Both true.
    pub both: u64,
    /// First true, second false (discordant).
    pub first_only: u64,
    /// First false, second true (discordant).
    pub second_only: u64,
    /// Both false.
    pub neither: u64,
}

impl Paired {
    /// Counts pairs of outcomes.
    pub fn from_pairs(pairs: impl IntoIterator<Item = (bool, bool)>) -> Self {
        let mut t = Self::default();
        for (a, b) in pairs {
            match (a, b) {
                (true, true) => t.both += 1,
                (true, false) => t.first_only += 1,
                (false, true) => t.second_only += 1,
                (false, false) => t.neither += 1,
            }
        }
        t
    }

    pub fn n(&self) -> u64 {
        self.both + self.first_only + self.second_only + self.neither
    }

    /// The share of pairs whose first outcome is true (`None` without pairs).
    pub fn first_rate(&self) -> Option<f64> {
        (self.n() > 0).then(|| (self.both + self.first_only) as f64 / self.n() as f64)
    }

    /// The share of pairs whose second outcome is true.
    pub fn second_rate(&self) -> Option<f64> {
        (self.n() > 0).then(|| (self.both + self.second_only) as f64 / self.n() as f64)
    }

    /// First rate minus second rate.
    pub fn difference(&self) -> Option<f64> {
        (self.n() > 0).then(|| (self.first_only as f64 - self.second_only as f64) / self.n() as f64)
    }

    /// The exact conditional McNemar test of "both rates are equal", two-sided.
    pub fn mcnemar_exact(&self) -> f64 {
        mcnemar_exact(self.first_only, self.second_only)
    }

    /// The mid-P McNemar test, two-sided.
    pub fn mcnemar_mid_p(&self) -> f64 {
        mcnemar_mid_p(self.first_only, self.second_only)
    }

    /// Newcombe's hybrid score interval (method 10) for [`Paired::difference`] at normal
    /// quantile `z` (e.g. [`Z95`]); `None` without pairs.
    pub fn newcombe_interval(&self, z: f64) -> Option<(f64, f64)> {
        let n = self.n();
        if n == 0 {
            return None;
        }
        let (a, b, c, d) = (
            self.both as f64,
            self.first_only as f64,
            self.second_only as f64,
            self.neither as f64,
        );
        let nf = n as f64;
        let (p1, p2) = ((a + b) / nf, (a + c) / nf);
        let (l1, u1) = wilson(self.both + self.first_only, n, z)?;
        let (l2, u2) = wilson(self.both + self.second_only, n, z)?;
        // The correlation of the margins, zero where a margin is empty, with Newcombe's
        // continuity adjustment of the cross-product difference.
        let margins = (a + b) * (c + d) * (a + c) * (b + d);
        let phi = if margins > 0.0 {
            let cross = a * d - b * c;
            let adjusted = if cross > nf / 2.0 {
                cross - nf / 2.0
            } else if cross < 0.0 {
                cross
            } else {
                0.0
            };
            adjusted / margins.sqrt()
        } else {
            0.0
        };
        let diff = p1 - p2;
        let lower = diff
            - ((p1 - l1).powi(2) - 2.0 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2).powi(2))
                .max(0.0)
                .sqrt();
        let upper = diff
            + ((p2 - l2).powi(2) - 2.0 * phi * (p2 - l2) * (u1 - p1) + (u1 - p1).powi(2))
                .max(0.0)
                .sqrt();
        Some((lower.max(-1.0), upper.min(1.0)))
    }
}

impl std::ops::AddAssign for Paired {
    /// Pools two tables of disjoint pairs.
    fn add_assign(&mut self, o: Paired) {
        self.both += o.both;
        self.first_only += o.first_only;
        self.second_only += o.second_only;
        self.neither += o.neither;
    }
}

/// Wilson score interval of `k` successes in `n` at normal quantile `z`; `None` for `n = 0`.
pub fn wilson(k: u64, n: u64, z: f64) -> Option<(f64, f64)> {
    if n == 0 {
        return None;
    }
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let z2 = z * z;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denom;
    Some(((centre - half).max(0.0), (centre + half).min(1.0)))
}

/// `P(X <= k)` and `P(X = k)` for `X ~ Binomial(n, 1/2)`, summed in log space so that large
/// `n` neither overflows nor underflows before the sum.
fn half_binomial_tail(k: u64, n: u64) -> (f64, f64) {
    let k = k.min(n);
    let mut log_pmf = n as f64 * 0.5f64.ln();
    let mut logs = Vec::with_capacity(k as usize + 1);
    logs.push(log_pmf);
    for i in 1..=k {
        log_pmf += ((n - i + 1) as f64).ln() - (i as f64).ln();
        logs.push(log_pmf);
    }
    let max = logs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let tail = max.exp() * logs.iter().map(|l| (l - max).exp()).sum::<f64>();
    (tail.min(1.0), log_pmf.exp())
}

/// The exact conditional McNemar test from the discordant counts `b` and `c`: twice the
/// binomial(b + c, 1/2) probability of a count at most min(b, c), at most 1.
pub fn mcnemar_exact(b: u64, c: u64) -> f64 {
    if b + c == 0 {
        return 1.0;
    }
    let (tail, _) = half_binomial_tail(b.min(c), b + c);
    (2.0 * tail).min(1.0)
}

/// The mid-P McNemar test: the exact test with half the probability of the observed count.
pub fn mcnemar_mid_p(b: u64, c: u64) -> f64 {
    if b + c == 0 {
        return 1.0;
    }
    let (tail, at) = half_binomial_tail(b.min(c), b + c);
    (2.0 * (tail - 0.5 * at)).min(1.0)
}

/// Mean and sample standard deviation (n - 1 in the denominator; 0 for one value); `None`
/// for no values.
pub fn mean_std(values: &[f64]) -> Option<(f64, f64)> {
    if values.is_empty() {
        return None;
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    if values.len() == 1 {
        return Some((mean, 0.0));
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    Some((mean, var.sqrt()))
}

/// Fractional ranks, 1-based: tied values share the mean of the ranks they span.
fn mean_ranks(values: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    let mut ranks = vec![0.0; values.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && values[order[j + 1]] == values[order[i]] {
            j += 1;
        }
        let r = (i + j) as f64 / 2.0 + 1.0;
        for &k in &order[i..=j] {
            ranks[k] = r;
        }
        i = j + 1;
    }
    ranks
}

/// Spearman's rho of paired samples: Pearson's correlation of their fractional ranks (the
/// definition that stays right with ties). `None` when the lengths differ, there are fewer
/// than two pairs, a value is not finite, or either sample is constant.
pub fn spearman(x: &[f64], y: &[f64]) -> Option<f64> {
    if x.len() != y.len() || x.len() < 2 || x.iter().chain(y).any(|v| !v.is_finite()) {
        return None;
    }
    let (rx, ry) = (mean_ranks(x), mean_ranks(y));
    let m = (x.len() as f64 + 1.0) / 2.0;
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in rx.iter().zip(&ry) {
        sxy += (a - m) * (b - m);
        sxx += (a - m) * (a - m);
        syy += (b - m) * (b - m);
    }
    (sxx > 0.0 && syy > 0.0).then(|| sxy / (sxx * syy).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Cavo et al. (2012), in Fagerland, Lydersen and Laake (2017), chapter 8: complete response
    /// before (rows) and after (columns) consolidation therapy.
    const CAVO: Paired = Paired {
        both: 59,
        first_only: 6,
        second_only: 16,
        neither: 80,
    };

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn mcnemar_matches_the_published_example() {
        // The book: exact conditional P = 0.052479, mid-P = 0.034690.
        assert!(
            close(CAVO.mcnemar_exact(), 0.052479, 5e-7),
            "{}",
            CAVO.mcnemar_exact()
        );
        assert!(
            close(CAVO.mcnemar_mid_p(), 0.034690, 5e-7),
            "{}",
            CAVO.mcnemar_mid_p()
        );
        // By hand: 2 * (1 + 13 + 78 + 286) / 2^13 for b = 10, c = 3.
        assert!(close(mcnemar_exact(10, 3), 2.0 * 378.0 / 8192.0, 1e-15));
        // Symmetric in b and c; no evidence at all gives 1.
        assert_eq!(mcnemar_exact(3, 10), mcnemar_exact(10, 3));
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        assert_eq!(mcnemar_exact(7, 7), 1.0);
        // 20 discordant pairs all one way: 2 / 2^20.
        assert!(close(mcnemar_exact(20, 0), 2.0 / 1_048_576.0, 1e-18));
    }

    #[test]
    fn large_tables_stay_finite_and_monotone() {
        // 2 * P(X <= 400) for X ~ Bin(1000, 1/2): about 2.7e-10 (normal tail at z = 6.3).
        let p = mcnemar_exact(400, 600);
        assert!(p > 1e-11 && p < 1e-9, "{p}");
        assert!(mcnemar_exact(450, 550) > p);
        assert!(mcnemar_exact(50_000, 50_000) == 1.0);
    }

    #[test]
    fn newcombe_interval_matches_the_published_example() {
        // The book: estimate -0.0621, 95% CI -0.1186 to -0.0046.
        let d = CAVO.difference().unwrap();
        let (lo, hi) = CAVO.newcombe_interval(Z95).unwrap();
        assert!(close(d, -0.0621, 5e-5), "{d}");
        assert!(close(lo, -0.1186, 5e-5), "{lo}");
        assert!(close(hi, -0.0046, 5e-5), "{hi}");
    }

    #[test]
    fn newcombe_interval_is_sane_at_the_edges() {
        assert_eq!(Paired::default().newcombe_interval(Z95), None);
        // Identical outcomes: the difference is 0 and the interval holds it.
        let same = Paired {
            both: 30,
            neither: 20,
            ..Paired::default()
        };
        let (lo, hi) = same.newcombe_interval(Z95).unwrap();
        assert!(lo < 0.0 && hi > 0.0 && lo >= -1.0 && hi <= 1.0, "{lo} {hi}");
        // Every pair discordant one way: the difference is 1 and the interval stays in range.
        let all = Paired {
            first_only: 10,
            ..Paired::default()
        };
        let (lo, hi) = all.newcombe_interval(Z95).unwrap();
        assert!(lo > 0.5 && hi <= 1.0, "{lo} {hi}");
        // Swapping the two conditions mirrors the interval.
        let swapped = Paired {
            first_only: CAVO.second_only,
            second_only: CAVO.first_only,
            ..CAVO
        };
        let (a, b) = CAVO.newcombe_interval(Z95).unwrap();
        let (c, d) = swapped.newcombe_interval(Z95).unwrap();
        assert!(close(a, -d, 1e-12) && close(b, -c, 1e-12));
    }

    #[test]
    fn wilson_matches_the_published_example() {
        // Ligarden et al. (2010) in the same book, chapter 2: 13 of 16, Wilson score CI
        // 0.5699 to 0.9341.
        let (lo, hi) = wilson(13, 16, Z95).unwrap();
        assert!(
            close(lo, 0.5699, 5e-5) && close(hi, 0.9341, 5e-5),
            "{lo} {hi}"
        );
        assert_eq!(wilson(0, 0, Z95), None);
    }

    #[test]
    fn pairs_are_counted_and_seeds_aggregated() {
        let t = Paired::from_pairs([(true, true), (true, false), (false, true), (false, false)]);
        assert_eq!(
            t,
            Paired {
                both: 1,
                first_only: 1,
                second_only: 1,
                neither: 1
            }
        );
        assert_eq!(t.difference(), Some(0.0));
        assert_eq!(mean_std(&[]), None);
        assert_eq!(mean_std(&[0.5]), Some((0.5, 0.0)));
        let (m, s) = mean_std(&[0.2, 0.4, 0.9]).unwrap();
        assert!(close(m, 0.5, 1e-12));
        // sqrt(((0.3)^2 + (0.1)^2 + (0.4)^2) / 2) = sqrt(0.13)
        assert!(close(s, 0.13f64.sqrt(), 1e-12), "{s}");
    }

    #[test]
    fn spearman_matches_the_worked_example_and_handles_ties() {
        // The worked example of Wikipedia's "Spearman's rank correlation coefficient": IQ
        // against hours of TV a week for ten people, rho = -29/165 (no ties).
        let iq = [106., 86., 100., 101., 99., 103., 97., 113., 112., 110.];
        let tv = [7., 0., 27., 50., 28., 29., 20., 12., 6., 17.];
        let rho = spearman(&iq, &tv).unwrap();
        assert!(close(rho, -29.0 / 165.0, 1e-12), "{rho}");
        assert_eq!(spearman(&tv, &iq), Some(rho));
        // Ties share their mean rank: ranks (1, 2.5, 2.5, 4) against (1, 2, 3, 4), whose
        // Pearson correlation is 4.5 / sqrt(4.5 x 5) = 3 / sqrt(10).
        let rho = spearman(&[1., 2., 2., 3.], &[10., 20., 30., 40.]).unwrap();
        assert!(close(rho, 3.0 / 10f64.sqrt(), 1e-12), "{rho}");
        // Ranks only: any increasing map gives 1, a decreasing one -1.
        let x = [0.3, -2.0, 5.0, 1.0, 4.0];
        let up: Vec<f64> = x.iter().map(|v: &f64| v.exp()).collect();
        let down: Vec<f64> = x.iter().map(|v| -v * v * v).collect();
        assert!(close(spearman(&x, &up).unwrap(), 1.0, 1e-12));
        assert!(close(spearman(&x, &down).unwrap(), -1.0, 1e-12));
        // Undefined: a constant sample, one pair, unequal lengths, a NaN.
        assert_eq!(spearman(&[1., 1., 1.], &[1., 2., 3.]), None);
        assert_eq!(spearman(&[1.], &[2.]), None);
        assert_eq!(spearman(&[1., 2.], &[1., 2., 3.]), None);
        assert_eq!(spearman(&[1., f64::NAN], &[1., 2.]), None);
    }
}
