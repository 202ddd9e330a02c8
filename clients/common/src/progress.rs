//! Progress of long loops (training, collection, evaluation): an indicatif bar when stderr is a
//! terminal, plain log lines (no carriage returns) at most every few seconds when it is not.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use std::time::{Duration, Instant};

/// How often a plain progress line is written when stderr is not a terminal.
const PLAIN_INTERVAL: Duration = Duration::from_secs(5);

/// Where progress goes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Display {
    /// A bar on a terminal, plain lines otherwise.
    Auto,
    /// Plain lines through `tracing`, whatever stderr is.
    Lines,
    /// Nothing.
    Hidden,
}

/// Progress of one phase: `done` of `total` units (updates, steps, episodes).
pub struct Progress {
    phase: String,
    unit: &'static str,
    total: u64,
    done: u64,
    message: String,
    started: Instant,
    view: View,
}

enum View {
    Bar(ProgressBar),
    Lines { last: Option<Instant> },
    Hidden,
}

impl Progress {
    /// Starts a phase named `phase` counting `total` `unit`s.
    pub fn new(display: Display, phase: &str, total: u64, unit: &'static str) -> Self {
        let view = match display {
            Display::Auto if std::io::stderr().is_terminal() => View::Bar(bar(phase, total, unit)),
            Display::Auto | Display::Lines => View::Lines { last: None },
            Display::Hidden => View::Hidden,
        };
        let phase = phase.to_owned();
        Self { phase, unit, total, done: 0, message: String::new(), started: Instant::now(), view }
    }

    /// Sets how many units are done.
    pub fn set(&mut self, done: u64) {
        self.done = done;
        match &mut self.view {
            View::Bar(bar) => bar.set_position(done),
            View::Lines { last } => {
                let due = last.is_none_or(|at| at.elapsed() >= PLAIN_INTERVAL);
                if due && done < self.total {
                    *last = Some(Instant::now());
                    self.line();
                }
            }
            View::Hidden => {}
        }
    }

    /// A note shown after the counts (e.g. the latest evaluation's success rate).
    pub fn note(&mut self, message: impl Into<String>) {
        self.message = message.into();
        if let View::Bar(bar) = &self.view {
            bar.set_message(self.message.clone());
        }
    }

    /// Ends the phase: the bar stays on screen, or a last plain line is written.
    pub fn finish(self) {
        match &self.view {
            View::Bar(bar) => bar.finish(),
            View::Lines { .. } => self.line(),
            View::Hidden => {}
        }
    }

    fn line(&self) {
        let seconds = self.started.elapsed().as_secs_f64();
        let rate = self.done as f64 / seconds.max(1e-9);
        let percent = 100.0 * self.done as f64 / self.total.max(1) as f64;
        let eta = self.total.saturating_sub(self.done) as f64 / rate.max(1e-9);
        tracing::info!(
            "{} {}/{} {} ({percent:.0} %), {}, {seconds:.0} s elapsed, ETA {eta:.0} s{}",
            self.phase,
            self.done,
            self.total,
            self.unit,
            rate_text(rate, self.unit),
            if self.message.is_empty() { String::new() } else { format!(", {}", self.message) }
        );
    }
}

/// A rate in words, rounded as people read it: `1.7 updates/s`, `312 steps/s`.
pub fn rate_text(per_second: f64, unit: &str) -> String {
    let digits = if per_second.abs() >= 100.0 { 0 } else { 1 };
    format!("{per_second:.digits$} {unit}/s")
}

fn bar(phase: &str, total: u64, unit: &'static str) -> ProgressBar {
    let template =
        format!("{{prefix:8}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{rate}} ETA {{eta}} {{msg}}");
    // indicatif's own {per_sec} prints four decimals (1.7234/s).
    let rate = move |state: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
        let _ = w.write_str(&rate_text(state.per_sec(), unit));
    };
    let style = ProgressStyle::with_template(&template)
        .expect("the progress template is valid")
        .with_key("rate", rate)
        .progress_chars("=> ");
    let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
    bar.set_style(style);
    bar.set_prefix(phase.to_owned());
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_are_rounded_as_people_read_them() {
        assert_eq!(rate_text(1.723_456, "updates"), "1.7 updates/s");
        assert_eq!(rate_text(312.49, "steps"), "312 steps/s");
        assert_eq!(rate_text(0.0, "episodes"), "0.0 episodes/s");
    }
}
