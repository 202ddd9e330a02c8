//! Statistics over seeds for `fowm-agent report`, as rliable (Agarwal et al., NeurIPS 2021)
//! computes them: the mean, the interquartile mean (IQM), percentile and stratified bootstrap
//! intervals, the probability of improvement and score distributions; paired differences of runs
//! that share seeds with their sign-flip permutation p; and the alignment of several runs' curves
//! at the x values they share.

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
/// drawn from an RNG seeded with `seed`. One task of [`stratified_bootstrap`].
pub fn bootstrap(
    values: &[f64],
    statistic: fn(&[f64]) -> f64,
    resamples: usize,
    seed: u64,
) -> Estimate {
    stratified_bootstrap(&[values], |tasks| statistic(&tasks[0]), resamples, seed)
}

/// `statistic` of several tasks' scores (a slice of runs per task) with its 95 % percentile
/// interval from a stratified bootstrap, as rliable's `get_interval_estimates`: each resample
/// draws, within every task on its own, as many of its runs as it has, with replacement.
pub fn stratified_bootstrap(
    tasks: &[&[f64]],
    statistic: impl Fn(&[Vec<f64>]) -> f64,
    resamples: usize,
    seed: u64,
) -> Estimate {
    let owned: Vec<Vec<f64>> = tasks.iter().map(|t| t.to_vec()).collect();
    let value = statistic(&owned);
    if tasks.iter().all(|t| t.is_empty()) {
        return Estimate { value, lo: f64::NAN, hi: f64::NAN };
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut sample = owned;
    let stats = (0..resamples.max(1)).map(|_| {
        resample(tasks, &mut sample, &mut rng);
        statistic(&sample)
    });
    percentile_interval(value, stats.collect())
}

/// `value` with the 2.5 and 97.5 % quantiles of its bootstrap replicates `stats`.
fn percentile_interval(value: f64, mut stats: Vec<f64>) -> Estimate {
    stats.sort_by(f64::total_cmp);
    Estimate { value, lo: quantile(&stats, 0.025), hi: quantile(&stats, 0.975) }
}

/// Fills `sample` (shaped as `tasks`) with runs drawn with replacement within each task.
fn resample(tasks: &[&[f64]], sample: &mut [Vec<f64>], rng: &mut impl Rng) {
    for (task, drawn) in tasks.iter().zip(sample.iter_mut()) {
        for slot in drawn.iter_mut() {
            *slot = task[rng.random_range(0..task.len())];
        }
    }
}

/// Every task's runs in one list (rliable's aggregates over a runs × tasks matrix).
pub fn pooled(tasks: &[Vec<f64>]) -> Vec<f64> {
    tasks.concat()
}

/// The probability that a run of X scores above a run of Y (ties count half), averaged over
/// tasks: rliable's `probability_of_improvement`, the Mann–Whitney U of each task over nx · ny.
pub fn probability_of_improvement(x: &[Vec<f64>], y: &[Vec<f64>]) -> f64 {
    let per_task = x.iter().zip(y).map(|(x, y)| {
        let wins: f64 = x
            .iter()
            .flat_map(|a| y.iter().map(move |b| (a > b) as u8 as f64 + 0.5 * (a == b) as u8 as f64))
            .sum();
        wins / (x.len() * y.len()) as f64
    });
    per_task.sum::<f64>() / x.len() as f64
}

/// [`probability_of_improvement`] with its 95 % percentile interval, X and Y each resampled
/// within every task on their own (rliable's `StratifiedIndependentBootstrap`).
pub fn probability_of_improvement_estimate(
    x: &[&[f64]],
    y: &[&[f64]],
    resamples: usize,
    seed: u64,
) -> Estimate {
    let owned = |tasks: &[&[f64]]| -> Vec<Vec<f64>> { tasks.iter().map(|t| t.to_vec()).collect() };
    let (mut xs, mut ys) = (owned(x), owned(y));
    let value = probability_of_improvement(&xs, &ys);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let stats = (0..resamples.max(1)).map(|_| {
        resample(x, &mut xs, &mut rng);
        resample(y, &mut ys, &mut rng);
        probability_of_improvement(&xs, &ys)
    });
    percentile_interval(value, stats.collect())
}

/// The share of runs (over every task) scoring above `tau`: a point of the score distribution,
/// rliable's performance profile.
pub fn share_above(tasks: &[Vec<f64>], tau: f64) -> f64 {
    let scores = pooled(tasks);
    scores.iter().filter(|&&s| s > tau).count() as f64 / scores.len() as f64
}

/// Paired differences x_i − y_i of runs that share seed i.
#[derive(Clone, Debug, PartialEq)]
pub struct Paired {
    /// x_i − y_i, seed by seed (their mean and interval: [`estimate`] of them).
    pub differences: Vec<f64>,
    /// The two-sided sign-flip permutation p: the share of sign assignments to the differences
    /// whose mean is at least as far from 0 as the observed one.
    pub p: f64,
}

/// The most seeds whose 2^n sign flips [`paired_difference`] enumerates; beyond, it draws
/// [`RESAMPLES`] of them at random.
pub const EXACT_PERMUTATION_SEEDS: usize = 16;

/// The paired comparison of `x` and `y` (same length, entry i of each from seed i).
pub fn paired_difference(x: &[f64], y: &[f64]) -> Paired {
    assert_eq!(x.len(), y.len(), "paired runs: one of each per seed");
    let d: Vec<f64> = x.iter().zip(y).map(|(a, b)| a - b).collect();
    let observed = mean(&d).abs() - 1e-12;
    let n = d.len();
    let flipped_mean = |flip: &dyn Fn(usize) -> bool| -> f64 {
        let sum: f64 = d.iter().enumerate().map(|(i, v)| if flip(i) { -v } else { *v }).sum();
        sum / n as f64
    };
    let p = if n == 0 {
        f64::NAN
    } else if n <= EXACT_PERMUTATION_SEEDS {
        let all = 1u64 << n;
        let extreme = (0..all).filter(|&s| flipped_mean(&|i| s >> i & 1 == 1).abs() >= observed);
        extreme.count() as f64 / all as f64
    } else {
        let mut rng = ChaCha8Rng::seed_from_u64(BOOTSTRAP_SEED);
        let extreme = (0..RESAMPLES)
            .filter(|_| {
                let flips: Vec<bool> = (0..n).map(|_| rng.random()).collect();
                flipped_mean(&|i| flips[i]).abs() >= observed
            })
            .count();
        // The observed assignment counts too, so p is never 0.
        (1 + extreme) as f64 / (1 + RESAMPLES) as f64
    };
    Paired { differences: d, p }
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

    /// tests/fixtures/rliable.json (scripts/stats/rliable_fixture.py): rliable 1.2.0 on fixed
    /// success rates, 50 000 resamples each.
    fn rliable_fixture() -> serde_json::Value {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/rliable.json");
        let text = std::fs::read_to_string(path).expect("tests/fixtures/rliable.json");
        serde_json::from_str(&text).expect("rliable.json parses")
    }

    /// A runs × tasks matrix of the fixture as one list of runs per task.
    fn by_task(matrix: &serde_json::Value) -> Vec<Vec<f64>> {
        let rows: Vec<Vec<f64>> = serde_json::from_value(matrix.clone()).unwrap();
        (0..rows[0].len()).map(|t| rows.iter().map(|r| r[t]).collect()).collect()
    }

    /// Point estimates equal rliable's; interval bounds agree within the resampling error of
    /// two independent 50 000-resample bootstraps (different generators): 0.0125, just over the
    /// 1/90 between neighbouring values of a bootstrapped P(X > Y) of 5 against 9 runs.
    fn assert_matches(what: &str, ours: Estimate, theirs: &serde_json::Value) {
        let get = |k: &str| theirs[k].as_f64().unwrap();
        assert!((ours.value - get("value")).abs() < 1e-12, "{what}: {ours:?} vs {theirs}");
        for (bound, value) in [("lo", ours.lo), ("hi", ours.hi)] {
            let error = (value - get(bound)).abs();
            assert!(error <= 0.0125, "{what} {bound}: {ours:?} vs rliable's {theirs}");
        }
    }

    #[test]
    fn intervals_and_probabilities_match_rliable() {
        let fixture = rliable_fixture();
        let reps = fixture["reps"].as_u64().unwrap() as usize;
        for (name, case) in fixture["cases"].as_object().unwrap() {
            let (x, y) = (by_task(&case["x"]), by_task(&case["y"]));
            let xs: Vec<&[f64]> = x.iter().map(Vec::as_slice).collect();
            let ys: Vec<&[f64]> = y.iter().map(Vec::as_slice).collect();
            for (stat, f) in [("iqm", iqm as fn(&[f64]) -> f64), ("mean", mean)] {
                let ours = stratified_bootstrap(&xs, |t| f(&pooled(t)), reps, 1);
                assert_matches(&format!("{name} {stat}"), ours, &case[stat]);
            }
            let ours = probability_of_improvement_estimate(&xs, &ys, reps, 1);
            assert_matches(&format!("{name} P(X > Y)"), ours, &case["probability_of_improvement"]);
            for point in case["profile"].as_array().unwrap() {
                let tau = point["tau"].as_f64().unwrap();
                let ours = stratified_bootstrap(&xs, |t| share_above(t, tau), reps, 1);
                assert_matches(&format!("{name} profile at {tau}"), ours, point);
            }
        }
    }

    #[test]
    fn paired_differences_have_exact_sign_flip_p_values() {
        // Differences 1, 2, 3: of the 8 sign assignments only +++ and −−− reach |mean| 2.
        let p = paired_difference(&[1.0, 2.0, 3.0], &[0.0; 3]);
        assert_eq!(p.differences, [1.0, 2.0, 3.0]);
        assert_eq!(p.p, 0.25);
        // No difference at all: every assignment is as extreme.
        assert_eq!(paired_difference(&[0.5; 4], &[0.5; 4]).p, 1.0);
        // 8 seeds, all better by 0.1: p = 2 / 256.
        assert!((paired_difference(&[0.6; 8], &[0.5; 8]).p - 2.0 / 256.0).abs() < 1e-12);
        // Beyond 16 seeds, random flips: 20 equal differences give p ≈ 2 · 2^−20 (1 / 10 001).
        let p = paired_difference(&[1.0; 20], &[0.0; 20]).p;
        assert!(p < 1e-3, "{p}");
    }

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
