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
//! Operations that multiply matrices also count their work ([`product`]): the multiply-adds
//! of each product from its actual shapes and kernel maps, so that every row can say how fast
//! it computes against the machine's matmul rate. The forward counts itself on every backend;
//! the backward is counted where ccl's fused flex operations run it.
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
static TOTALS: Mutex<Totals> = Mutex::new(Totals {
    entries: Vec::new(),
    products: Vec::new(),
});

thread_local! {
    /// The phase this thread is timing, if any, and the timed operation it is inside, if any
    /// (nested ones are not counted again).
    static CURRENT: Cell<(Option<&'static str>, Option<&'static str>)> =
        const { Cell::new((None, None)) };
}

/// One (phase, operation or `None` for the phase itself): calls, seconds, multiply-adds.
struct Entry {
    phase: &'static str,
    operation: Option<&'static str>,
    calls: usize,
    seconds: f64,
    macs: u64,
}

#[derive(Default)]
struct Totals {
    /// In first-seen order.
    entries: Vec<Entry>,
    /// Every product counted, in call order.
    products: Vec<Product>,
}

impl Totals {
    fn entry(&mut self, phase: &'static str, operation: Option<&'static str>) -> &mut Entry {
        let found = self
            .entries
            .iter()
            .position(|e| e.phase == phase && e.operation == operation);
        let at = found.unwrap_or_else(|| {
            self.entries.push(Entry {
                phase,
                operation,
                calls: 0,
                seconds: 0.0,
                macs: 0,
            });
            self.entries.len() - 1
        });
        &mut self.entries[at]
    }

    fn add(&mut self, phase: &'static str, operation: Option<&'static str>, seconds: f64) {
        let entry = self.entry(phase, operation);
        entry.calls += 1;
        entry.seconds += seconds;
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
    CURRENT.set((Some(name), None));
    let start = Instant::now();
    let out = f();
    let seconds = start.elapsed().as_secs_f64();
    CURRENT.set((None, None));
    totals().add(name, None, seconds);
    out
}

/// Runs `f` as operation `name` of this thread's current phase (outside a phase it is not
/// counted).
pub fn operation<R>(name: &'static str, f: impl FnOnce() -> R) -> R {
    if !ON.load(Ordering::Relaxed) {
        return f();
    }
    let (Some(phase), None) = CURRENT.get() else {
        return f();
    };
    CURRENT.set((Some(phase), Some(name)));
    let start = Instant::now();
    let out = f();
    let seconds = start.elapsed().as_secs_f64();
    CURRENT.set((Some(phase), None));
    totals().add(phase, Some(name), seconds);
    out
}

/// One matrix product an operation ran: [rows, inner] · [inner, columns], `rows` being the
/// pairs of a sparse convolution's kernel map or the rows of a dense one.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Product {
    pub phase: String,
    pub operation: String,
    pub rows: usize,
    pub inner: usize,
    pub columns: usize,
}

impl Product {
    pub fn macs(&self) -> u64 {
        (self.rows * self.inner * self.columns) as u64
    }
}

/// Counts a product of [rows, inner] · [inner, columns] as work of the timed operation this
/// thread is inside (the outermost one: its time is the row's). Outside an operation, or with
/// the timers off, it is not counted.
pub fn product(rows: usize, inner: usize, columns: usize) {
    if !ON.load(Ordering::Relaxed) {
        return;
    }
    let (Some(phase), Some(operation)) = CURRENT.get() else {
        return;
    };
    let product = Product {
        phase: phase.to_string(),
        operation: operation.to_string(),
        rows,
        inner,
        columns,
    };
    let mut totals = totals();
    totals.entry(phase, Some(operation)).macs += product.macs();
    totals.products.push(product);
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
    /// Multiply-adds counted ([`product`]); a phase's own row sums its operations'.
    pub macs: u64,
}

/// What the timers measured since they were turned on: each phase's total, then its
/// operations, slowest first, then the rest of the phase as "other"; and every product
/// counted, in call order.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Profile {
    pub rows: Vec<Row>,
    #[serde(skip)]
    pub products: Vec<Product>,
}

/// The totals so far, the timers emptied.
pub fn take() -> Profile {
    let Totals { entries, products } = std::mem::take(&mut *totals());
    let mut rows = vec![];
    for phase in entries.iter().filter(|e| e.operation.is_none()) {
        let mut operations: Vec<_> = entries
            .iter()
            .filter(|e| e.phase == phase.phase && e.operation.is_some())
            .collect();
        operations.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
        let row = |e: &Entry| Row {
            phase: e.phase.to_string(),
            operation: e.operation.map(str::to_string),
            calls: e.calls,
            seconds: e.seconds,
            macs: e.macs,
        };
        rows.push(Row {
            macs: operations.iter().map(|e| e.macs).sum(),
            ..row(phase)
        });
        let mut rest = phase.seconds;
        for e in operations {
            rest -= e.seconds;
            rows.push(row(e));
        }
        rows.push(Row {
            phase: phase.phase.to_string(),
            operation: Some("other".to_string()),
            calls: 0,
            seconds: rest.max(0.0),
            macs: 0,
        });
    }
    Profile { rows, products }
}

impl Profile {
    /// Each phase's row.
    fn phases(&self) -> impl Iterator<Item = &Row> {
        self.rows.iter().filter(|r| r.operation.is_none())
    }

    /// Times phase `phase` was entered: one per batch.
    fn batches(&self, phase: &str) -> usize {
        self.phases()
            .find(|r| r.phase == phase)
            .map_or(1, |r| r.calls.max(1))
    }

    /// The table, in ms per batch (each phase is entered once per batch) and as a share of
    /// its group: inference rows of inference, the others of the training step; and, where
    /// work was counted, the rate of each row in GFLOP/s (two per multiply-add) and as a
    /// share of `matmul_gflops`, the machine's matmul rate.
    pub fn table(&self, matmul_gflops: f64) -> String {
        let group_total = |inference: bool| -> f64 {
            self.phases()
                .filter(|r| (r.phase == INFERENCE) == inference)
                .map(|r| r.seconds / self.batches(&r.phase) as f64)
                .sum()
        };
        let (inference, training) = (group_total(true), group_total(false));
        let mut out = format!(
            "{:<56} {:>8} {:>12} {:>8} {:>10} {:>8}\n",
            "phase / operation", "calls", "ms / batch", "share", "GFLOP/s", "matmul"
        );
        for r in &self.rows {
            let batches = self.batches(&r.phase) as f64;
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
            let rate = match gflops(r) {
                Some(rate) => format!(
                    "{rate:>10.1} {:>7.0}%",
                    100.0 * rate / matmul_gflops.max(f64::MIN_POSITIVE)
                ),
                None => String::new(),
            };
            out += &format!("{label:<56} {calls:>8} {ms:>12.1} {share:>7.1}% {rate}\n");
        }
        out
    }

    /// The operations that counted work, those furthest below the machine's matmul rate
    /// first: where the time goes per unit of work.
    pub fn ranking(&self, matmul_gflops: f64) -> String {
        let mut counted: Vec<(&Row, f64)> = self
            .rows
            .iter()
            .filter(|r| r.operation.is_some())
            .filter_map(|r| gflops(r).map(|rate| (r, rate)))
            .collect();
        counted.sort_by(|a, b| a.1.total_cmp(&b.1));
        let mut out = format!(
            "{:<60} {:>12} {:>10} {:>8}\n",
            "operation (phase), slowest per unit of work first", "ms / GFLOP", "GFLOP/s", "matmul"
        );
        for (r, rate) in counted {
            let name = format!("{} ({})", r.operation.as_deref().unwrap_or(""), r.phase);
            out += &format!(
                "{name:<60} {:>12.1} {rate:>10.1} {:>7.0}%\n",
                1000.0 / rate,
                100.0 * rate / matmul_gflops.max(f64::MIN_POSITIVE)
            );
        }
        out
    }

    /// Multiply-adds and seconds per batch of phase `phase`, if it ran.
    pub fn phase_work(&self, phase: &str) -> Option<(f64, f64)> {
        let row = self.phases().find(|r| r.phase == phase)?;
        let batches = self.batches(phase) as f64;
        Some((row.macs as f64 / batches, row.seconds / batches))
    }

    /// The products one batch of phase `phase` ran, in call order (those of its first batch).
    pub fn first_batch_products(&self, phase: &str) -> Vec<Product> {
        let all: Vec<&Product> = self.products.iter().filter(|p| p.phase == phase).collect();
        let per_batch = all.len() / self.batches(phase);
        all.into_iter().take(per_batch).cloned().collect()
    }
}

/// A row's rate in GFLOP/s, two floating-point operations per multiply-add, if it counted work.
fn gflops(row: &Row) -> Option<f64> {
    (row.macs > 0 && row.seconds > 0.0).then(|| 2.0 * row.macs as f64 / row.seconds / 1e9)
}

/// The phase name of an inference pass.
pub const INFERENCE: &str = "inference";

/// The phase names of a training step, in order: forward pass and loss, backward pass,
/// optimiser step.
pub const TRAINING: [&str; 3] = ["forward + loss", "backward", "optimiser step"];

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
                    product(2, 3, 4);
                    operation("nested", || {
                        wait(5);
                        product(1, 1, 1);
                    });
                });
                operation("norm", || wait(5));
                phase("inner phase", || wait(10));
            });
        }
        operation("outside a phase", || {
            wait(1);
            product(5, 5, 5);
        });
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
        // A nested operation's work is the outer one's, and outside a phase none is counted.
        assert_eq!((conv.macs, norm.macs, whole.macs), (2 * 25, 0, 2 * 25));
        let products = profile.first_batch_products("test forward");
        assert_eq!(
            products.iter().map(Product::macs).collect::<Vec<_>>(),
            [24, 1]
        );
        assert!(products.iter().all(|p| p.operation == "conv"));
        assert!(
            conv.seconds >= 0.050,
            "{conv:?}: the nested 5 ms belong to it"
        );
        assert!(norm.seconds >= 0.010, "{norm:?}");
        assert!(other.seconds >= 0.020, "{other:?}: the inner phase's time");
        let sum = conv.seconds + norm.seconds + other.seconds;
        assert!((sum - whole.seconds).abs() < 1e-9);
        let table = profile.table(100.0);
        assert!(
            table.contains("forward") && table.contains("  conv"),
            "{table}"
        );
        assert!(take().rows.is_empty(), "take empties the timers");
    }
}
