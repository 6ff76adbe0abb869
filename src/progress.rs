//! Progress of long work (training steps, evaluation episodes, demo generation): a bar on a terminal, and
//! when stderr is not one (a log file, CI) a progress line every [`LOG_EVERY`], so a log never sits silent
//! for minutes.

use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

/// How often a progress line is written when stderr is not a terminal.
pub const LOG_EVERY: Duration = Duration::from_secs(30);

pub struct Progress {
    bar: ProgressBar,
    label: String,
    unit: &'static str,
    /// The position when this progress started (a resumed run's first step), for the rate.
    start: u64,
    started: Instant,
    /// `None` on a terminal (the bar shows it); otherwise when the last line was written.
    last_line: Option<Mutex<Instant>>,
}

impl Progress {
    /// Progress of `total` `unit`s (e.g. "steps") labelled `label`, starting at `start`.
    pub fn new(label: &str, total: u64, start: u64, unit: &'static str) -> Self {
        let bar = ProgressBar::new(total).with_position(start).with_prefix(label.to_string());
        let template = format!("{{prefix}} {{bar:30}} {{pos}}/{{len}} {unit}  {{per_sec}}  eta {{eta}}  {{msg}}");
        bar.set_style(ProgressStyle::with_template(&template).unwrap_or_else(|_| ProgressStyle::default_bar()));
        let terminal = std::io::stderr().is_terminal();
        let progress = Self {
            bar,
            label: label.to_string(),
            unit,
            start,
            started: Instant::now(),
            last_line: (!terminal).then(|| Mutex::new(Instant::now())),
        };
        if !terminal {
            eprintln!("{label}: {start}/{total} {unit}");
        }
        progress
    }

    pub fn set_message(&self, message: String) {
        self.bar.set_message(message);
    }

    pub fn set_position(&self, position: u64) {
        self.bar.set_position(position);
        self.log_line(false);
    }

    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
        self.log_line(false);
    }

    /// A line above the bar (or in the log).
    pub fn println(&self, line: impl AsRef<str>) {
        if self.last_line.is_some() {
            eprintln!("{}", line.as_ref());
        } else {
            self.bar.println(line.as_ref());
        }
    }

    pub fn finish(&self) {
        self.log_line(true);
        self.bar.finish_and_clear();
    }

    /// Writes the progress line when stderr is not a terminal and one is due (or `force`).
    fn log_line(&self, force: bool) {
        let Some(last) = &self.last_line else { return };
        let mut last = last.lock().unwrap_or_else(|e| e.into_inner());
        if !force && last.elapsed() < LOG_EVERY {
            return;
        }
        *last = Instant::now();
        let (pos, len) = (self.bar.position(), self.bar.length().unwrap_or(0));
        let done = pos.saturating_sub(self.start);
        let rate = done as f64 / self.started.elapsed().as_secs_f64().max(1e-9);
        let eta = if rate > 0.0 { format!(", eta {:.0} s", len.saturating_sub(pos) as f64 / rate) } else { String::new() };
        let percent = if len > 0 { 100.0 * pos as f64 / len as f64 } else { 100.0 };
        let message = self.bar.message();
        let message = if message.is_empty() { String::new() } else { format!(", {message}") };
        eprintln!("{}: {pos}/{len} {} ({percent:.1} %), {rate:.2} {}/s{eta}{message}", self.label, self.unit, self.unit);
    }
}
