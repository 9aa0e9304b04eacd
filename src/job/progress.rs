//! Progress bars on long work: drawn only on a terminal (and never when output is piped or in
//! CI), so logs and `--json` output stay clean.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicU64, Ordering};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Where a bar draws: stderr when `enabled` and stderr is a terminal, nowhere otherwise.
pub fn draw_target(enabled: bool) -> ProgressDrawTarget {
    if enabled && std::io::stderr().is_terminal() {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    }
}

/// A bar over training steps `0..steps` labelled `label`, starting at `start` (a resumed
/// run); hidden unless `enabled` and stderr is a terminal. The caller's message goes after
/// the step count.
pub fn step_bar(label: &str, steps: u64, start: u64, enabled: bool) -> ProgressBar {
    let bar = ProgressBar::with_draw_target(Some(steps), draw_target(enabled));
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} [{bar:30}] step {pos}/{len}  {msg}  {elapsed_precise} eta {eta}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_prefix(label.to_string());
    bar.set_position(start);
    bar
}

/// Units done and rows written for one stage.
pub struct Progress {
    bar: ProgressBar,
    rows: AtomicU64,
}

impl Progress {
    /// A bar over `units` units, hidden unless `enabled` and stderr is a terminal.
    pub fn new(stage: &str, units: u64, enabled: bool) -> Self {
        let bar = ProgressBar::with_draw_target(Some(units), draw_target(enabled));
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix:>8} [{bar:30}] {pos}/{len} units  {msg}  {elapsed_precise} eta {eta}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        bar.set_prefix(stage.to_string());
        Progress {
            bar,
            rows: AtomicU64::new(0),
        }
    }

    /// Counts one finished unit.
    pub fn unit_done(&self) {
        self.bar.inc(1);
    }

    /// Counts rows written.
    pub fn add_rows(&self, rows: u64) {
        let total = self.rows.fetch_add(rows, Ordering::Relaxed) + rows;
        self.bar.set_message(format!("{total} rows"));
    }

    /// Clears the bar.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
