//! The summary statistics every report of LK-MRL uses (the trainer's
//! experiments and training curves, `lkmrl-bag eval`), with one convention:
//!
//! - **Mean**: the arithmetic mean `Σx / n` (summed in the given order).
//! - **Standard deviation**: the *sample* standard deviation, with Bessel's
//!   `n − 1`: `s = √(Σ(x − x̄)² / (n − 1))`. Undefined (NaN) for fewer than
//!   two values.
//! - **95 % interval of a mean**: `x̄ ± z·s/√n` with the normal quantile
//!   `z =` [`Z95`] `= 1.959964` (not Student's t): every mean reported is
//!   over at least hundreds of values (episodes, steps), where t and z
//!   differ by less than 0.3 % (t₀.₉₇₅ with 1000 degrees of freedom is
//!   1.962). Undefined (NaN) for fewer than two values.
//! - **Paired differences**: the mean of `a_i − b_i` with the interval
//!   above, for two samples of the same length (the same episodes played by
//!   two cars); samples of different lengths are an error, not truncated.
//! - **Proportions**: `k / n` with the 95 % Wilson score interval (same
//!   `z`), which stays inside [0, 1] and is informative at `k = 0` (the
//!   collision counts of a shielded car).
//!
//! An undefined figure is NaN rather than 0 so that it prints as `NaN` and
//! every comparison with it is false (a verdict on it reads "not
//! significant").

/// The 0.975 quantile of the standard normal distribution: 95 % two-sided.
pub const Z95: f64 = 1.959_963_984_540_054;

/// What can be wrong with the input of a statistic.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StatsError {
    /// A paired statistic over samples of different lengths.
    #[error("paired samples of different lengths: {a} and {b} values")]
    LengthMismatch { a: usize, b: usize },
}

/// Mean, sample standard deviation and the 95 % interval of the mean of a
/// sample (the crate docs' convention).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    /// Number of values.
    pub n: usize,
    /// Arithmetic mean (NaN for no values).
    pub mean: f64,
    /// Sample standard deviation, `n − 1` (NaN for fewer than two values).
    pub std: f64,
    /// Half-width of the 95 % interval of the mean, `Z95 · std / √n`.
    pub half_width: f64,
}

impl Summary {
    /// The summary of `values` (iterated twice: once for the mean, once for
    /// the squared deviations, so nothing is allocated).
    pub fn of<I>(values: I) -> Self
    where
        I: IntoIterator<Item = f64>,
        I::IntoIter: Clone,
    {
        let values = values.into_iter();
        let (n, sum) = values
            .clone()
            .fold((0usize, 0.0f64), |(n, s), x| (n + 1, s + x));
        let mean = sum / n as f64;
        let std = if n < 2 {
            f64::NAN
        } else {
            (values.map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        };
        Self {
            n,
            mean,
            std,
            half_width: Z95 * std / (n as f64).sqrt(),
        }
    }

    /// The 95 % interval of the mean, `[mean − half, mean + half]`.
    pub fn interval(&self) -> (f64, f64) {
        (self.mean - self.half_width, self.mean + self.half_width)
    }

    /// The 95 % interval lies wholly above 0 (false when undefined).
    pub fn above_zero(&self) -> bool {
        self.mean - self.half_width > 0.0
    }

    /// The 95 % interval lies wholly below 0 (false when undefined).
    pub fn below_zero(&self) -> bool {
        self.mean + self.half_width < 0.0
    }
}

/// Arithmetic mean of `values` (NaN for none).
pub fn mean<I>(values: I) -> f64
where
    I: IntoIterator<Item = f64>,
    I::IntoIter: Clone,
{
    Summary::of(values).mean
}

/// Sample standard deviation (`n − 1`) of `values` (NaN for fewer than two).
pub fn sample_std<I>(values: I) -> f64
where
    I: IntoIterator<Item = f64>,
    I::IntoIter: Clone,
{
    Summary::of(values).std
}

/// The summary of the paired differences `a_i − b_i`.
pub fn paired_difference(a: &[f64], b: &[f64]) -> Result<Summary, StatsError> {
    if a.len() != b.len() {
        return Err(StatsError::LengthMismatch {
            a: a.len(),
            b: b.len(),
        });
    }
    Ok(Summary::of(a.iter().zip(b).map(|(x, y)| x - y)))
}

/// `k` successes in `n` trials.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Proportion {
    pub k: u64,
    pub n: u64,
}

impl Proportion {
    pub fn new(k: u64, n: u64) -> Self {
        Self { k, n }
    }

    /// `k / n` (NaN for no trials).
    pub fn rate(&self) -> f64 {
        self.k as f64 / self.n as f64
    }

    /// The 95 % Wilson score interval ([`wilson95`]).
    pub fn wilson95(&self) -> (f64, f64) {
        wilson95(self.k, self.n)
    }

    /// Two counts pooled (e.g. the steps of several episodes).
    pub fn pooled(self, other: Proportion) -> Proportion {
        Proportion::new(self.k + other.k, self.n + other.n)
    }
}

/// The 95 % Wilson score interval of `k` successes in `n` trials
/// (`[0, 1]` for no trials: nothing is known).
pub fn wilson95(k: u64, n: u64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = Z95;
    let n = n as f64;
    let p = k as f64 / n;
    let d = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / d;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / d;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    /// Against figures computed by hand (and with R's `sd`, which uses
    /// n − 1): 2, 4, 4, 4, 5, 5, 7, 9 has mean 5, Σ(x − x̄)² = 32, so
    /// s = √(32/7) = 2.13809 (the population σ would be 2).
    #[test]
    fn summary_uses_n_minus_1_and_the_normal_quantile() {
        let x = [2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0];
        let s = Summary::of(x.iter().copied());
        assert_eq!(s.n, 8);
        assert_eq!(s.mean, 5.0);
        assert!(close(s.std, (32.0f64 / 7.0).sqrt(), 1e-15), "{}", s.std);
        assert!(close(s.half_width, Z95 * s.std / 8f64.sqrt(), 1e-15));
        assert!(close(s.half_width, 1.481_594, 1e-6), "{}", s.half_width);
        let (lo, hi) = s.interval();
        assert!(close(lo, 5.0 - 1.481_594, 1e-6) && close(hi, 5.0 + 1.481_594, 1e-6));
        assert!(s.above_zero() && !s.below_zero());
        assert_eq!(mean(x.iter().copied()), 5.0);
        assert_eq!(sample_std(x.iter().copied()), s.std);
    }

    /// Φ(Z95) − Φ(0) = 0.475: the normal density integrated by Simpson's
    /// rule (error far below the tolerance at 10 000 intervals).
    #[test]
    fn z95_is_the_975_normal_quantile() {
        let pdf = |x: f64| (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
        let m = 10_000;
        let h = Z95 / m as f64;
        let inner: f64 = (1..m)
            .map(|i| if i % 2 == 1 { 4.0 } else { 2.0 } * pdf(i as f64 * h))
            .sum();
        let area = h / 3.0 * (pdf(0.0) + inner + pdf(Z95));
        assert!(close(area, 0.475, 1e-12), "{area}");
    }

    #[test]
    fn too_few_values_are_undefined_not_zero() {
        let none = Summary::of(std::iter::empty::<f64>());
        assert_eq!(none.n, 0);
        assert!(none.mean.is_nan() && none.std.is_nan() && none.half_width.is_nan());
        let one = Summary::of([3.5]);
        assert_eq!(one.mean, 3.5);
        assert!(one.std.is_nan() && one.half_width.is_nan());
        assert!(!one.above_zero() && !one.below_zero());
        let two = Summary::of([1.0, 3.0]);
        assert!(close(two.std, 2f64.sqrt(), 1e-15));
    }

    #[test]
    fn paired_difference_is_the_summary_of_the_differences() {
        let a = [3.0, 5.0, 4.0, 8.0];
        let b = [1.0, 4.0, 4.0, 5.0];
        let d = paired_difference(&a, &b).unwrap();
        assert_eq!(d, Summary::of([2.0, 1.0, 0.0, 3.0]));
        assert_eq!(d.mean, 1.5);
        // Not the difference of two unpaired means' intervals.
        let unpaired = Summary::of(a).half_width + Summary::of(b).half_width;
        assert!(d.half_width < unpaired);
        assert_eq!(
            paired_difference(&a, &b[..3]),
            Err(StatsError::LengthMismatch { a: 4, b: 3 })
        );
        assert_eq!(
            paired_difference(&a, &b[..3]).unwrap_err().to_string(),
            "paired samples of different lengths: 4 and 3 values"
        );
    }

    /// Against published figures: Wilson (1927) / Newcombe (1998), table I:
    /// 81 of 263 → [0.2553, 0.3662]; 0 of 10 → [0, 0.2775]; 10 of 10 →
    /// [0.7225, 1].
    #[test]
    fn wilson_interval_matches_published_values() {
        let (lo, hi) = wilson95(81, 263);
        assert!(
            close(lo, 0.2553, 5e-5) && close(hi, 0.3662, 5e-5),
            "{lo} {hi}"
        );
        let (lo, hi) = wilson95(0, 10);
        assert_eq!(lo, 0.0);
        assert!(close(hi, 0.2775, 5e-5), "{hi}");
        let (lo, hi) = wilson95(10, 10);
        assert!(close(lo, 0.7225, 5e-5), "{lo}");
        assert!(close(hi, 1.0, 1e-12), "{hi}");
        assert_eq!(wilson95(0, 0), (0.0, 1.0));
        let p = Proportion::new(81, 263);
        assert_eq!(p.wilson95(), wilson95(81, 263));
        assert!(close(p.rate(), 81.0 / 263.0, 0.0));
        assert_eq!(p.pooled(Proportion::new(1, 2)), Proportion::new(82, 265));
        assert!(Proportion::default().rate().is_nan());
    }
}
