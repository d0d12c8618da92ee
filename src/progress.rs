//! Progress and interruption of long work (training steps, denoising steps, sampled windows, preprocessed
//! files). The library reports through a [`Progress`] handle and draws nothing itself; the binary hands in a
//! [`Reporter`] that draws terminal bars. A [`StopFlag`] is how the caller asks long work to stop early (the
//! binary sets it from its Ctrl-C handler); the default handle reports nowhere and the default flag is never set.

use std::fmt;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// The counter of one running task.
pub trait Task: Send + Sync {
    fn set_position(&self, pos: u64);
    fn inc(&self, n: u64);
    /// A short status shown beside the counter (e.g. the smoothed loss).
    fn set_message(&self, msg: String);
    /// The task is done (a drawn bar is cleared).
    fn finish(&self);
}

/// Where tasks report: [`Reporter::begin`] starts one named task of `total` units.
pub trait Reporter: Send + Sync {
    /// `what` names the task and its unit, e.g. `"train"` (steps), `"sample"` (denoising steps),
    /// `"windows"`, `"preprocess"` (files).
    fn begin(&self, what: &str, total: u64) -> Box<dyn Task>;
}

/// A handle to a [`Reporter`], or to none (the default).
#[derive(Clone, Default)]
pub struct Progress(Option<Arc<dyn Reporter>>);

impl Progress {
    /// Report nowhere.
    pub fn none() -> Progress {
        Progress(None)
    }
    pub fn to(reporter: Arc<dyn Reporter>) -> Progress {
        Progress(Some(reporter))
    }
    pub fn is_reported(&self) -> bool {
        self.0.is_some()
    }
    /// Start a task; without a reporter a task that does nothing.
    pub fn begin(&self, what: &str, total: u64) -> Box<dyn Task> {
        match &self.0 {
            Some(r) => r.begin(what, total),
            None => Box::new(Silent),
        }
    }
}

impl fmt::Debug for Progress {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(if self.0.is_some() { "Progress(reported)" } else { "Progress(none)" })
    }
}

struct Silent;

impl Task for Silent {
    fn set_position(&self, _: u64) {}
    fn inc(&self, _: u64) {}
    fn set_message(&self, _: String) {}
    fn finish(&self) {}
}

/// A request to stop, shared between the caller (who sets it) and the work (which polls it).
#[derive(Clone, Debug, Default)]
pub struct StopFlag(Arc<AtomicBool>);

impl StopFlag {
    pub fn new() -> StopFlag {
        StopFlag::default()
    }
    /// Ask the work to stop at its next safe point (training saves a checkpoint first).
    pub fn request(&self) {
        self.0.store(true, Ordering::SeqCst);
    }
    pub fn is_requested(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    #[derive(Default)]
    struct Log(Mutex<Vec<String>>);
    struct LogTask(Arc<Log>);
    impl Task for LogTask {
        fn set_position(&self, pos: u64) {
            self.0 .0.lock().unwrap().push(format!("pos {pos}"));
        }
        fn inc(&self, n: u64) {
            self.0 .0.lock().unwrap().push(format!("inc {n}"));
        }
        fn set_message(&self, msg: String) {
            self.0 .0.lock().unwrap().push(msg);
        }
        fn finish(&self) {
            self.0 .0.lock().unwrap().push("done".into());
        }
    }
    struct LogReporter(Arc<Log>);
    impl Reporter for LogReporter {
        fn begin(&self, what: &str, total: u64) -> Box<dyn Task> {
            self.0 .0.lock().unwrap().push(format!("{what} {total}"));
            Box::new(LogTask(self.0.clone()))
        }
    }

    #[test]
    fn tasks_reach_the_reporter_and_none_is_silent() {
        let log = Arc::new(Log::default());
        let p = Progress::to(Arc::new(LogReporter(log.clone())));
        assert!(p.is_reported() && !Progress::none().is_reported());
        let t = p.begin("sample", 3);
        t.inc(1);
        t.set_position(3);
        t.finish();
        Progress::none().begin("sample", 3).inc(1);
        assert_eq!(*log.0.lock().unwrap(), vec!["sample 3", "inc 1", "pos 3", "done"]);
        let s = StopFlag::new();
        let s2 = s.clone();
        assert!(!s.is_requested());
        s2.request();
        assert!(s.is_requested());
    }
}
