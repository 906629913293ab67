//! What every environment's generator shares: the seed, the points per cloud, the realism
//! switches, a progress bar per environment, and a count of the rays cast.

use super::realism::Realism;
use super::sensor::{Lidar, SensorPose};
use super::world::{Object, World};
use indicatif::{ProgressBar, ProgressStyle};
use rand::Rng;
use std::sync::atomic::{AtomicU64, Ordering};

/// What every environment's generator shares: the seed, the sizes, the switches, a ray count.
pub struct Context {
    pub seed: u64,
    pub points: usize,
    pub progress: bool,
    pub realism: Realism,
    rays: AtomicU64,
}

impl Context {
    pub fn bar(&self, name: &str, len: usize) -> ProgressBar {
        if !self.progress {
            return ProgressBar::hidden();
        }
        let bar = ProgressBar::new(len as u64);
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix:>10} [{bar:30}] {pos}/{len} sweeps {per_sec} ETA {eta}",
            )
            .unwrap()
            .progress_chars("=> "),
        );
        bar.set_prefix(name.to_string());
        bar
    }

    /// One sweep of `lidar` while it moves from `start` to `end`, among `extra` objects.
    pub fn sweep(
        &self,
        lidar: &Lidar,
        world: &World,
        extra: &[Object],
        start: &SensorPose,
        end: &SensorPose,
        rng: &mut impl Rng,
    ) -> Vec<[f32; 4]> {
        self.rays
            .fetch_add(lidar.rays_per_sweep() as u64, Ordering::Relaxed);
        lidar.sweep_moving(world, extra, start, end, rng)
    }
}

impl Context {
    pub fn new(seed: u64, points: usize, progress: bool, realism: Realism) -> Context {
        Context {
            seed,
            points,
            progress,
            realism,
            rays: AtomicU64::new(0),
        }
    }

    /// Rays cast so far by every sweep.
    pub fn rays(&self) -> u64 {
        self.rays.load(Ordering::Relaxed)
    }
}
