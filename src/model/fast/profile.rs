//! Optional wall-clock accounting of the fast path's stages (off unless enabled; used by `bench model`).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

/// The stages timed.
pub const STAGES: [&str; 17] = [
    "inputs",
    "skeletal q/k/v + topology coef",
    "skeletal attention core",
    "skeletal out + norm1 + temporal q/k/v",
    "temporal attention core",
    "temporal out + norm2 + FFN + norm3",
    "output heads",
    "bwd: output heads",
    "bwd: norm3 + FFN + norm2 + temporal out",
    "bwd: temporal attention core",
    "bwd: temporal q/k/v + norm1 + skeletal out",
    "bwd: skeletal attention core",
    "bwd: topology coef + skeletal q/k/v",
    "bwd: inputs + reduction",
    "train: noising + ragged batch",
    "train: loss and its gradient",
    "train: optimizer",
];

static ON: AtomicBool = AtomicBool::new(false);
static NS: [AtomicU64; 17] = [const { AtomicU64::new(0) }; 17];

/// Start (or stop) accounting and reset the counters.
pub fn enable(on: bool) {
    ON.store(on, Ordering::SeqCst);
    for n in &NS {
        n.store(0, Ordering::SeqCst);
    }
}

/// Seconds spent per stage since [`enable`].
pub fn report() -> Vec<(&'static str, f64)> {
    STAGES.iter().zip(&NS).map(|(s, n)| (*s, n.load(Ordering::SeqCst) as f64 * 1e-9)).collect()
}

#[inline]
pub fn timed<R>(stage: usize, f: impl FnOnce() -> R) -> R {
    if !ON.load(Ordering::Relaxed) {
        return f();
    }
    let t = Instant::now();
    let r = f();
    NS[stage].fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
    r
}
