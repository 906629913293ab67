//! The synthetic multi-domain benchmark: procedural towns, simulated LiDARs, drives, and the
//! writers that put each environment on disk in its real dataset's format.

pub mod generate;
pub mod preset;
pub mod rng;
pub mod roads;
pub mod sensor;
pub mod town;
pub mod world;

pub use generate::{generate, GenerateOptions, GenerateReport};
pub use preset::Preset;
