//! Terminal progress bars (indicatif) for the library's progress reports.

use anytop::progress::{Progress, Reporter, Task};
use std::sync::Arc;

struct Bars;

struct Bar(indicatif::ProgressBar);

impl Reporter for Bars {
    fn begin(&self, what: &str, total: u64) -> Box<dyn Task> {
        let template = match what {
            "train" => "train [{bar:30}] {pos}/{len} {msg} eta {eta}",
            "sample" => "sample [{bar:30}] {pos}/{len} steps {elapsed} eta {eta}",
            "windows" => "windows [{bar:30}] {pos}/{len} {elapsed} eta {eta}",
            "preprocess" => "{spinner} preprocess [{bar:30}] {pos}/{len} files {elapsed}",
            _ => "{prefix} [{bar:30}] {pos}/{len} {elapsed} eta {eta}",
        };
        let bar = indicatif::ProgressBar::new(total);
        if let Ok(style) = indicatif::ProgressStyle::with_template(template) {
            bar.set_style(style.progress_chars("=> "));
        }
        bar.set_prefix(what.to_string());
        Box::new(Bar(bar))
    }
}

impl Task for Bar {
    fn set_position(&self, pos: u64) {
        self.0.set_position(pos);
    }
    fn inc(&self, n: u64) {
        self.0.inc(n);
    }
    fn set_message(&self, msg: String) {
        self.0.set_message(msg);
    }
    fn finish(&self) {
        self.0.finish_and_clear();
    }
}

/// Bars on the terminal, or nothing with `--quiet`.
pub fn progress(quiet: bool) -> Progress {
    if quiet {
        Progress::none()
    } else {
        Progress::to(Arc::new(Bars))
    }
}
