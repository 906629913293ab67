//! Choosing where tensors live.
//!
//! Model code never names a backend: Burn 0.22 keeps the backend inside the `Device`. This
//! module turns `--backend` (or `BURN_DEVICE`) into a device, and turns "not built" or "no
//! adapter" into one clear error instead of a panic deep inside a kernel.

use crate::error::{Error, Result};
use burn::tensor::{Device, Tensor};

/// A compute backend ccl can run on.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    /// Burn's pure-Rust CPU backend.
    Flex,
    /// The ndarray CPU backend.
    Ndarray,
    /// wgpu (Vulkan, Metal, DX12; Mesa's lavapipe on machines without a GPU).
    Wgpu,
    /// CUDA (build with `--features cuda`).
    Cuda,
}

impl BackendKind {
    /// The CPU backend used when none is named: the one ccl's fused operations run on.
    pub const DEFAULT: BackendKind = BackendKind::Flex;

    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Flex => "flex",
            BackendKind::Ndarray => "ndarray",
            BackendKind::Wgpu => "wgpu",
            BackendKind::Cuda => "cuda",
        }
    }

    /// `--backend` if given, else `BURN_DEVICE`, else [`BackendKind::DEFAULT`].
    pub fn resolve(cli: Option<BackendKind>) -> Result<BackendKind> {
        if let Some(b) = cli {
            return Ok(b);
        }
        match std::env::var("BURN_DEVICE") {
            Ok(v) => match v.to_lowercase().as_str() {
                "flex" => Ok(BackendKind::Flex),
                "ndarray" => Ok(BackendKind::Ndarray),
                "wgpu" | "vulkan" => Ok(BackendKind::Wgpu),
                "cuda" => Ok(BackendKind::Cuda),
                other => Err(Error::Invalid(format!(
                    "BURN_DEVICE={other} is not a backend ccl runs on (flex, ndarray, wgpu, cuda)"
                ))),
            },
            Err(_) => Ok(BackendKind::DEFAULT),
        }
    }

    /// A device of this backend, checked to work.
    pub fn device(self) -> Result<Device> {
        let device = self.unchecked_device()?;
        probe(&device).map_err(|cause| {
            Error::Invalid(format!(
                "backend {} is not usable here: {cause}{}",
                self.name(),
                match self {
                    BackendKind::Wgpu => " (no GPU adapter: install a Vulkan driver, e.g. `apt-get install mesa-vulkan-drivers`, or use --backend flex)",
                    BackendKind::Cuda => " (no CUDA device or driver: use --backend flex or wgpu)",
                    _ => "",
                }
            ))
        })?;
        Ok(device)
    }

    fn unchecked_device(self) -> Result<Device> {
        let not_built = |feature: &str| {
            Err(Error::Invalid(format!(
                "backend {} is not built into this binary: rebuild with `--features {feature}`",
                self.name()
            )))
        };
        match self {
            #[cfg(feature = "flex")]
            BackendKind::Flex => Ok(Device::flex()),
            #[cfg(feature = "ndarray")]
            #[allow(deprecated)]
            BackendKind::Ndarray => Ok(Device::ndarray()),
            #[cfg(feature = "wgpu")]
            BackendKind::Wgpu => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
            #[cfg(feature = "cuda")]
            BackendKind::Cuda => Ok(Device::cuda(0)),
            #[allow(unreachable_patterns)]
            other => not_built(other.name()),
        }
    }
}

thread_local! {
    /// Set while this thread probes a backend: its panic is reported as an error instead.
    static SILENT: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Installs, once, a panic hook that stays quiet for a probing thread and passes every other
/// panic to the hook that was there before (so tests beside a probe keep their messages).
fn quiet_while_probing() {
    static INSTALLED: std::sync::Once = std::sync::Once::new();
    INSTALLED.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !SILENT.with(|s| s.get()) {
                previous(info)
            }
        }));
    });
}

/// Runs one tiny computation, turning a backend panic (no adapter, no driver) into an error.
fn probe(device: &Device) -> std::result::Result<(), String> {
    quiet_while_probing();
    let device = device.clone();
    SILENT.with(|s| s.set(true));
    let result = std::panic::catch_unwind(move || {
        let t = Tensor::<1>::from_floats([1.0, 2.0], &device);
        t.sum().into_scalar::<f32>()
    });
    SILENT.with(|s| s.set(false));
    match result {
        Ok(v) if (v - 3.0).abs() < 1e-6 => Ok(()),
        Ok(v) => Err(format!("probe computed {v} instead of 3")),
        Err(p) => Err(p
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "the backend failed to start".into())
            .lines()
            .next()
            .unwrap_or_default()
            .to_string()),
    }
}

/// Keeps `matrixmultiply`, the GEMM of ccl's own flex operations on CPUs without AVX-512 (and
/// of the ndarray backend),
/// on the calling thread. ccl calls it from rayon tasks that already occupy every core; its
/// own thread pool on top of them would oversubscribe the cores. A `MATMUL_NUM_THREADS` the
/// user sets is kept. Call it first thing in `main`, before any
/// thread starts: `matrixmultiply` reads the variable once, at its first product.
pub fn gemm_on_calling_threads() {
    if std::env::var_os("MATMUL_NUM_THREADS").is_none() {
        std::env::set_var("MATMUL_NUM_THREADS", "1");
    }
}

/// The stack of rayon's threads once [`run_on_pool`] runs a whole command on one of them: the
/// main thread's usual 8 MiB, not the 2 MiB of a spawned thread.
const POOL_STACK: usize = 8 << 20;

/// Runs `command` on a thread of rayon's global pool, the pool over which flex and ccl's own
/// flex operations split their work. Called from any other thread, every parallel operation
/// is a hand-off: the caller queues it, sleeps until the pool has finished it and is woken,
/// and between two operations the pool's threads, finding no work, fall asleep too and must
/// be woken for the next one, and a training step is thousands of such operations. On a pool
/// thread the command takes part in each operation's work itself. Call it from `main`, before
/// anything has used the pool.
pub fn run_on_pool<R: Send>(command: impl FnOnce() -> R + Send) -> R {
    // An error means the pool was already built (not from `main`); it is used as it is.
    let _ = rayon::ThreadPoolBuilder::new()
        .stack_size(POOL_STACK)
        .build_global();
    rayon::scope(|_| command())
}
