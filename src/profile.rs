//! Where a step's time goes, operation by operation.
//!
//! `ccl bench --profile` switches these timers on. The learner marks the phases of a
//! training step (forward and loss, backward, optimiser step), the bench marks inference, and
//! ccl's own operations mark themselves: the fused BatchNorm, the 1×1 and sparse
//! convolutions, NetVLAD's softmax and weighted sums, the kernel maps and the per-cloud
//! pooling. Each operation's time is summed under the phase it ran in; what a phase spends
//! outside them is Burn's own operations and autodiff's bookkeeping. An operation called
//! inside another counts as part of the outer one.
//!
//! Times are wall-clock on the calling thread. flex and ndarray compute as each operation is
//! called, so the table means what it says there; wgpu and CUDA queue work and return, and
//! their rows time the queueing. Off (the default), a timer costs one atomic load.

use serde::Serialize;
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Instant;

static ON: AtomicBool = AtomicBool::new(false);
static TOTALS: Mutex<Totals> = Mutex::new(Totals(Vec::new()));

thread_local! {
    /// The phase this thread is timing, if any, and whether it is inside a timed operation
    /// (nested ones are not counted again).
    static CURRENT: Cell<(Option<&'static str>, bool)> = const { Cell::new((None, false)) };
}

/// (phase, operation or `None` for the phase itself) → calls, seconds, in first-seen order.
struct Totals(Vec<(&'static str, Option<&'static str>, usize, f64)>);

impl Totals {
    fn add(&mut self, phase: &'static str, operation: Option<&'static str>, seconds: f64) {
        match self
            .0
            .iter_mut()
            .find(|(p, o, _, _)| *p == phase && *o == operation)
        {
            Some((_, _, calls, total)) => {
                *calls += 1;
                *total += seconds;
            }
            None => self.0.push((phase, operation, 1, seconds)),
        }
    }
}

fn totals() -> std::sync::MutexGuard<'static, Totals> {
    TOTALS
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Turns the timers on or off for the whole process (off keeps what they measured until
/// [`take`]).
pub fn enable(on: bool) {
    ON.store(on, Ordering::Relaxed);
}

/// Runs `f` as phase `name` (a phase inside another counts as part of the outer one).
pub fn phase<R>(name: &'static str, f: impl FnOnce() -> R) -> R {
    if !ON.load(Ordering::Relaxed) || CURRENT.get().0.is_some() {
        return f();
    }
    CURRENT.set((Some(name), false));
    let start = Instant::now();
    let out = f();
    let seconds = start.elapsed().as_secs_f64();
    CURRENT.set((None, false));
    totals().add(name, None, seconds);
    out
}

/// Runs `f` as operation `name` of this thread's current phase (outside a phase it is not
/// counted).
pub fn operation<R>(name: &'static str, f: impl FnOnce() -> R) -> R {
    if !ON.load(Ordering::Relaxed) {
        return f();
    }
    let (Some(phase), false) = CURRENT.get() else {
        return f();
    };
    CURRENT.set((Some(phase), true));
    let start = Instant::now();
    let out = f();
    let seconds = start.elapsed().as_secs_f64();
    CURRENT.set((Some(phase), false));
    totals().add(phase, Some(name), seconds);
    out
}

/// One row of a [`Profile`].
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub phase: String,
    /// The operation, or `None` for the phase's own total and `Some("other")` for the part
    /// of it no operation accounts for.
    pub operation: Option<String>,
    pub calls: usize,
    pub seconds: f64,
}

/// What the timers measured since they were turned on: each phase's total, then its
/// operations, slowest first, then the rest of the phase as "other".
#[derive(Clone, Debug, Default, Serialize)]
pub struct Profile {
    pub rows: Vec<Row>,
}

/// The totals so far, the timers emptied.
pub fn take() -> Profile {
    let totals = std::mem::take(&mut totals().0);
    let mut rows = vec![];
    for &(phase, _, calls, seconds) in totals.iter().filter(|t| t.1.is_none()) {
        rows.push(Row {
            phase: phase.to_string(),
            operation: None,
            calls,
            seconds,
        });
        let mut operations: Vec<_> = totals
            .iter()
            .filter(|t| t.0 == phase && t.1.is_some())
            .collect();
        operations.sort_by(|a, b| b.3.total_cmp(&a.3));
        let mut rest = seconds;
        for &&(_, operation, calls, seconds) in &operations {
            rest -= seconds;
            rows.push(Row {
                phase: phase.to_string(),
                operation: operation.map(str::to_string),
                calls,
                seconds,
            });
        }
        rows.push(Row {
            phase: phase.to_string(),
            operation: Some("other".to_string()),
            calls: 0,
            seconds: rest.max(0.0),
        });
    }
    Profile { rows }
}

impl Profile {
    /// The table, in ms per batch (each phase is entered once per batch) and as a share of
    /// its group: inference rows of inference, the others of the training step.
    pub fn table(&self) -> String {
        let per_batch = |phase: &str| {
            self.rows
                .iter()
                .find(|r| r.phase == phase && r.operation.is_none())
                .map_or(1, |r| r.calls.max(1))
        };
        let group_total = |inference: bool| -> f64 {
            self.rows
                .iter()
                .filter(|r| r.operation.is_none() && (r.phase == INFERENCE) == inference)
                .map(|r| r.seconds / per_batch(&r.phase) as f64)
                .sum()
        };
        let (inference, training) = (group_total(true), group_total(false));
        let mut out = format!(
            "{:<44} {:>8} {:>12} {:>8}\n",
            "phase / operation", "calls", "ms / batch", "share"
        );
        for r in &self.rows {
            let batches = per_batch(&r.phase) as f64;
            let ms = 1000.0 * r.seconds / batches;
            let whole = if r.phase == INFERENCE {
                inference
            } else {
                training
            };
            let share = 100.0 * r.seconds / batches / whole.max(f64::MIN_POSITIVE);
            let (label, calls) = match &r.operation {
                None => (r.phase.clone(), format!("{}", r.calls)),
                Some(o) if r.calls == 0 => (format!("  {o}"), String::new()),
                Some(o) => (format!("  {o}"), format!("{:.0}", r.calls as f64 / batches)),
            };
            out += &format!("{label:<44} {calls:>8} {ms:>12.1} {share:>7.1}%\n");
        }
        out
    }
}

/// The phase name of an inference pass.
pub const INFERENCE: &str = "inference";

#[cfg(test)]
mod tests {
    use super::*;

    /// One test drives the process-wide switch, so nothing else here may turn it on; other
    /// tests' threads may add their own phases meanwhile, so only this test's are read.
    #[test]
    fn operations_are_summed_under_their_phase_and_the_rest_is_other() {
        let wait = |ms| std::thread::sleep(std::time::Duration::from_millis(ms));
        operation("outside", || wait(1)); // off: not counted
        enable(true);
        for _ in 0..2 {
            phase("test forward", || {
                operation("conv", || {
                    wait(20);
                    operation("nested", || wait(5));
                });
                operation("norm", || wait(5));
                phase("inner phase", || wait(10));
            });
        }
        operation("outside a phase", || wait(1));
        let profile = take();
        enable(false);
        let row = |op: Option<&str>| {
            profile
                .rows
                .iter()
                .find(|r| r.phase == "test forward" && r.operation.as_deref() == op)
                .unwrap_or_else(|| panic!("no row {op:?} in {profile:?}"))
                .clone()
        };
        let names: Vec<_> = profile
            .rows
            .iter()
            .filter(|r| r.phase == "test forward")
            .map(|r| r.operation.clone())
            .collect();
        assert_eq!(
            names,
            [None, Some("conv"), Some("norm"), Some("other")].map(|o| o.map(String::from))
        );
        let (whole, conv, norm, other) = (
            row(None),
            row(Some("conv")),
            row(Some("norm")),
            row(Some("other")),
        );
        assert_eq!((whole.calls, conv.calls, norm.calls), (2, 2, 2));
        assert!(
            conv.seconds >= 0.050,
            "{conv:?}: the nested 5 ms belong to it"
        );
        assert!(norm.seconds >= 0.010, "{norm:?}");
        assert!(other.seconds >= 0.020, "{other:?}: the inner phase's time");
        let sum = conv.seconds + norm.seconds + other.seconds;
        assert!((sum - whole.seconds).abs() < 1e-9);
        let table = profile.table();
        assert!(
            table.contains("forward") && table.contains("  conv"),
            "{table}"
        );
        assert!(take().rows.is_empty(), "take empties the timers");
    }
}
