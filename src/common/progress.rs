//! Episode progress on stderr: a live bar (done / total, rate, ETA) on a terminal, and plain
//! periodic lines in a CI log, where a redrawn bar would be either invisible or thousands of
//! carriage returns.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

/// How often a plain line is printed when stderr is not a terminal.
pub const PLAIN_EVERY: Duration = Duration::from_secs(30);

pub struct Progress {
    what: &'static str,
    total: u64,
    done: u64,
    start: Instant,
    last_line: Instant,
    bar: Option<indicatif::ProgressBar>,
}

impl Progress {
    /// Progress over `total` items (`what`: their plural name, "episodes").
    pub fn new(total: u64, what: &'static str) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = indicatif::ProgressBar::new(total);
            bar.set_style(
                indicatif::ProgressStyle::with_template(&format!(
                    "{{bar:40}} {{pos}}/{{len}} {what} {{per_sec}} {{elapsed}} eta {{eta}} {{msg}}"
                ))
                .expect("valid template"),
            );
            bar
        });
        let now = Instant::now();
        Self {
            what,
            total,
            done: 0,
            start: now,
            last_line: now,
            bar,
        }
    }

    /// One more item done; `msg` is shown beside the bar (terminal only).
    pub fn inc(&mut self, msg: Option<String>) {
        self.done += 1;
        match &self.bar {
            Some(bar) => {
                if let Some(m) = msg {
                    bar.set_message(m);
                }
                bar.inc(1);
            }
            None => {
                let now = Instant::now();
                if now.duration_since(self.last_line) >= PLAIN_EVERY || self.done == self.total {
                    self.last_line = now;
                    eprintln!(
                        "{}",
                        plain_line(self.what, self.done, self.total, now - self.start)
                    );
                }
            }
        }
    }

    pub fn finish(self) {
        if let Some(bar) = self.bar {
            bar.finish_and_clear();
        }
    }
}

/// "progress: 120/1950 episodes (6.2%), 8.00/s, elapsed 15s, eta 3m 49s"
pub fn plain_line(what: &str, done: u64, total: u64, elapsed: Duration) -> String {
    let share = if total > 0 {
        100.0 * done as f64 / total as f64
    } else {
        100.0
    };
    let secs = elapsed.as_secs_f64();
    let rate = if secs > 0.0 { done as f64 / secs } else { 0.0 };
    let eta = if rate > 0.0 {
        duration(total.saturating_sub(done) as f64 / rate)
    } else {
        "?".into()
    };
    format!(
        "progress: {done}/{total} {what} ({share:.1}%), {rate:.2}/s, elapsed {}, eta {eta}",
        duration(secs)
    )
}

/// Whole seconds as "45s", "3m 49s", "2h 05m".
fn duration(secs: f64) -> String {
    let s = secs.round() as u64;
    match s {
        0..=59 => format!("{s}s"),
        60..=3599 => format!("{}m {:02}s", s / 60, s % 60),
        _ => format!("{}h {:02}m", s / 3600, (s % 3600) / 60),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_lines_give_share_rate_and_eta() {
        assert_eq!(
            plain_line("episodes", 120, 1950, Duration::from_secs(15)),
            "progress: 120/1950 episodes (6.2%), 8.00/s, elapsed 15s, eta 3m 49s"
        );
        assert_eq!(
            plain_line("episodes", 0, 10, Duration::ZERO),
            "progress: 0/10 episodes (0.0%), 0.00/s, elapsed 0s, eta ?"
        );
        assert_eq!(
            plain_line("episodes", 10, 10, Duration::from_secs(7300)),
            "progress: 10/10 episodes (100.0%), 0.00/s, elapsed 2h 01m, eta 0s"
        );
    }
}
