//! Dataset statistics: counts, success rate, and the distribution of episode returns.

use crate::reader::Dataset;
use std::fmt::Write;

/// Summary figures of a dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct Stats {
    pub episodes: usize,
    pub steps: usize,
    /// Successful episodes, when the dataset records success.
    pub successes: Option<usize>,
    /// Episode returns in dataset order.
    pub returns: Vec<f64>,
}

/// Quantiles, mean and spread of a set of values.
#[derive(Clone, Debug, PartialEq)]
pub struct Distribution {
    pub min: f64,
    pub p25: f64,
    pub median: f64,
    pub p75: f64,
    pub max: f64,
    pub mean: f64,
    pub std: f64,
}

impl Distribution {
    /// `None` for no values.
    pub fn of(values: &[f64]) -> Option<Self> {
        if values.is_empty() {
            return None;
        }
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let quantile = |q: f64| {
            let position = q * (sorted.len() - 1) as f64;
            let (low, high) = (position.floor() as usize, position.ceil() as usize);
            sorted[low] + (sorted[high] - sorted[low]) * (position - low as f64)
        };
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        let std =
            (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / values.len() as f64).sqrt();
        Some(Self {
            min: sorted[0],
            p25: quantile(0.25),
            median: quantile(0.5),
            p75: quantile(0.75),
            max: *sorted.last().unwrap(),
            mean,
            std,
        })
    }
}

/// A histogram of `values` in `bins` equal-width bins over [min, max]: (the bins' `bins + 1`
/// edges, counts).
pub fn histogram(values: &[f64], bins: usize) -> (Vec<f64>, Vec<usize>) {
    let Some(d) = Distribution::of(values) else { return (Vec::new(), Vec::new()) };
    let width = if d.max > d.min { (d.max - d.min) / bins as f64 } else { 1.0 };
    let mut counts = vec![0usize; bins];
    for v in values {
        counts[(((v - d.min) / width) as usize).min(bins - 1)] += 1;
    }
    ((0..=bins).map(|i| d.min + i as f64 * width).collect(), counts)
}

impl Stats {
    pub fn of(dataset: &Dataset) -> Self {
        let mut successes = dataset.manifest.has_success.then_some(0);
        let mut returns = Vec::with_capacity(dataset.len());
        let mut steps = 0;
        for episode in dataset.episodes() {
            steps += episode.len();
            returns.push(episode.episode_return());
            if let (Some(count), Some(true)) = (successes.as_mut(), episode.succeeded()) {
                *count += 1;
            }
        }
        Self { episodes: returns.len(), steps, successes, returns }
    }

    pub fn success_rate(&self) -> Option<f64> {
        self.successes.filter(|_| self.episodes > 0).map(|s| s as f64 / self.episodes as f64)
    }

    /// The report `fowm-agent dataset stats` prints, with a text histogram of `bins` bins.
    pub fn report(&self, bins: usize) -> String {
        let mut out = String::new();
        let _ = writeln!(out, "episodes: {}", self.episodes);
        let _ = writeln!(out, "steps: {}", self.steps);
        match (self.successes, self.success_rate()) {
            (Some(s), Some(rate)) => drop(writeln!(
                out,
                "success rate: {:.1} % ({s} of {})",
                100.0 * rate,
                self.episodes
            )),
            _ => drop(writeln!(out, "success rate: unknown (the dataset does not record success)")),
        }
        if let Some(d) = Distribution::of(&self.returns) {
            let _ = writeln!(
                out,
                "episode return: mean {:.2}, std {:.2}, min {:.2}, p25 {:.2}, median {:.2}, p75 {:.2}, max {:.2}",
                d.mean, d.std, d.min, d.p25, d.median, d.p75, d.max
            );
            let (edges, counts) = histogram(&self.returns, bins);
            let most = counts.iter().copied().max().unwrap_or(1).max(1);
            let _ = writeln!(out, "return histogram:");
            for (bin, count) in edges.windows(2).zip(&counts) {
                let bar = "#".repeat((40 * count).div_ceil(most));
                let _ = writeln!(out, "  [{:8.2}, {:8.2})  {count:6}  {bar}", bin[0], bin[1]);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_and_histogram() {
        let d = Distribution::of(&[4.0, 1.0, 3.0, 2.0, 5.0]).unwrap();
        assert_eq!((d.min, d.p25, d.median, d.p75, d.max, d.mean), (1.0, 2.0, 3.0, 4.0, 5.0, 3.0));
        assert!((d.std - 2f64.sqrt()).abs() < 1e-12);
        let (edges, counts) = histogram(&[0.0, 0.5, 1.0, 9.9, 10.0], 5);
        assert_eq!(edges, vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        assert_eq!(counts, vec![3, 0, 0, 0, 2]);
        assert_eq!(histogram(&[2.0, 2.0], 3).1, vec![2, 0, 0]);
        assert!(Distribution::of(&[]).is_none());
    }
}
