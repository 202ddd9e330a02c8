//! Statistics over seeds for `fowm-agent report`: the mean, the interquartile mean (IQM, as
//! rliable computes it), percentile-bootstrap confidence intervals of either, and the alignment of
//! several runs' curves at the x values they share.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

/// Bootstrap resamples of every confidence interval in a report.
pub const RESAMPLES: usize = 10_000;
/// The RNG seed of every bootstrap, so a report is the same each time it is made.
pub const BOOTSTRAP_SEED: u64 = 0;
/// The fewest seeds the IQM is reported for (with fewer, the middle half is one or two values).
pub const IQM_MIN_SEEDS: usize = 4;

/// The arithmetic mean (NaN for no values).
pub fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

/// The interquartile mean: the mean of the values left after cutting ⌊n/4⌋ of the lowest and
/// ⌊n/4⌋ of the highest (`scipy.stats.trim_mean(x, 0.25)`, rliable's IQM). NaN for no values.
pub fn iqm(values: &[f64]) -> f64 {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let cut = sorted.len() / 4;
    mean(&sorted[cut..sorted.len() - cut])
}

/// The `q`-quantile (0 ≤ q ≤ 1) of ascending `sorted` values, interpolating linearly between the
/// two nearest ranks (numpy's default). NaN for no values.
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    match sorted.len() {
        0 => f64::NAN,
        n => {
            let rank = q.clamp(0.0, 1.0) * (n - 1) as f64;
            let (lo, hi) = (rank.floor() as usize, rank.ceil() as usize);
            sorted[lo] + (rank - lo as f64) * (sorted[hi] - sorted[lo])
        }
    }
}

/// A statistic with its confidence interval.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    pub value: f64,
    pub lo: f64,
    pub hi: f64,
}

/// `statistic` of `values` with its 95 % percentile-bootstrap interval: the 2.5 and 97.5 %
/// quantiles of the statistic over `resamples` resamples (n of the n values, with replacement),
/// drawn from an RNG seeded with `seed`.
pub fn bootstrap(
    values: &[f64],
    statistic: fn(&[f64]) -> f64,
    resamples: usize,
    seed: u64,
) -> Estimate {
    let value = statistic(values);
    if values.is_empty() {
        return Estimate { value, lo: f64::NAN, hi: f64::NAN };
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut sample = vec![0.0; values.len()];
    let mut stats: Vec<f64> = (0..resamples.max(1))
        .map(|_| {
            for slot in sample.iter_mut() {
                *slot = values[rng.random_range(0..values.len())];
            }
            statistic(&sample)
        })
        .collect();
    stats.sort_by(f64::total_cmp);
    Estimate { value, lo: quantile(&stats, 0.025), hi: quantile(&stats, 0.975) }
}

/// The report's estimate of `statistic` ([`RESAMPLES`] resamples, [`BOOTSTRAP_SEED`]).
pub fn estimate(values: &[f64], statistic: fn(&[f64]) -> f64) -> Estimate {
    bootstrap(values, statistic, RESAMPLES, BOOTSTRAP_SEED)
}

/// Several runs' curves (x, y) aligned at the x values every run has, ascending: each x with the
/// runs' values in the runs' order. A run with the same x twice counts its last value.
pub fn align(runs: &[Vec<(i64, f64)>]) -> Vec<(i64, Vec<f64>)> {
    let maps: Vec<BTreeMap<i64, f64>> =
        runs.iter().map(|points| points.iter().copied().collect()).collect();
    let Some((first, rest)) = maps.split_first() else { return Vec::new() };
    first
        .keys()
        .filter(|x| rest.iter().all(|m| m.contains_key(x)))
        .map(|&x| (x, maps.iter().map(|m| m[&x]).collect()))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iqm_cuts_a_quarter_on_each_side() {
        // n = 4: cut 1 each side, mean of 2 and 3.
        assert_eq!(iqm(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        // n = 5: ⌊5/4⌋ = 1 each side, mean of 2, 3, 10.
        assert_eq!(iqm(&[100.0, 2.0, 3.0, 10.0, 0.0]), 5.0);
        // n = 8: cut 2 each side, mean of 3, 4, 5, 6.
        assert_eq!(iqm(&[8.0, 7.0, 6.0, 5.0, 4.0, 3.0, 2.0, 1.0]), 4.5);
        // Fewer than 4: nothing cut.
        assert_eq!(iqm(&[1.0, 2.0, 6.0]), 3.0);
        assert!(iqm(&[]).is_nan());
    }

    #[test]
    fn quantiles_interpolate_between_ranks() {
        let sorted = [0.0, 10.0, 20.0, 30.0, 40.0];
        assert_eq!(quantile(&sorted, 0.0), 0.0);
        assert_eq!(quantile(&sorted, 0.5), 20.0);
        assert_eq!(quantile(&sorted, 1.0), 40.0);
        // rank 0.025 · 4 = 0.1: a tenth of the way from 0 to 10.
        assert!((quantile(&sorted, 0.025) - 1.0).abs() < 1e-12);
        assert!((quantile(&sorted, 0.975) - 39.0).abs() < 1e-12);
        assert!(quantile(&[], 0.5).is_nan());
    }

    #[test]
    fn bootstrap_intervals_match_hand_computed_ones() {
        // One value, or equal values: every resample's mean is that value.
        assert_eq!(estimate(&[7.0], mean), Estimate { value: 7.0, lo: 7.0, hi: 7.0 });
        assert_eq!(estimate(&[3.0; 5], mean), Estimate { value: 3.0, lo: 3.0, hi: 3.0 });
        // {0, 1}: resample means 0, ½, 1 with probabilities ¼, ½, ¼; the 2.5 % and 97.5 %
        // quantiles of 10 000 of them are 0 and 1.
        assert_eq!(estimate(&[0.0, 1.0], mean), Estimate { value: 0.5, lo: 0.0, hi: 1.0 });
        // The interval holds the mean and lies within the values' range; the same seed gives
        // the same interval.
        let values = [10.0, 20.0, 30.0, 40.0, 50.0];
        let e = estimate(&values, mean);
        assert!(e.lo < 30.0 && 30.0 < e.hi && e.lo >= 10.0 && e.hi <= 50.0, "{e:?}");
        assert_eq!(e, estimate(&values, mean));
        // The mean of 5 values from {10, …, 50} with replacement: its standard error is
        // √(200/5) ≈ 6.3, so the interval is about 30 ± 12.4 (within a resampling error).
        assert!((e.lo - 17.6).abs() < 1.5 && (e.hi - 42.4).abs() < 1.5, "{e:?}");
        let i = estimate(&values, iqm);
        assert_eq!(i.value, 30.0);
        assert!(i.lo <= 30.0 && 30.0 <= i.hi, "{i:?}");
        assert!(estimate(&[], mean).lo.is_nan());
    }

    #[test]
    fn curves_align_at_shared_steps() {
        let a = vec![(-100, 1.0), (0, 2.0), (50, 3.0), (100, 4.0)];
        let b = vec![(0, 20.0), (-100, 10.0), (100, 40.0), (100, 41.0)];
        assert_eq!(
            align(&[a.clone(), b]),
            vec![(-100, vec![1.0, 10.0]), (0, vec![2.0, 20.0]), (100, vec![4.0, 41.0])]
        );
        assert_eq!(align(std::slice::from_ref(&a)).len(), 4);
        assert_eq!(align(&[a, vec![]]), vec![]);
        assert_eq!(align(&[]), vec![]);
    }
}
