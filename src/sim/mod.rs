//! The synthetic multi-domain benchmark: procedural towns, simulated LiDARs, drives, and the
//! writers that put each environment on disk in its real dataset's format.

pub mod building;
pub mod context;
pub mod date;
pub mod drive;
pub mod furniture;
pub mod generate;
pub mod held_out;
pub mod inhouse;
pub mod mulran;
pub mod oxford;
pub mod pnv_writer;
pub mod preset;
pub mod realism;
pub mod roads;
pub mod sensor;
pub mod style;
pub mod town;
pub mod vegetation;
pub mod world;

pub use generate::{generate, GenerateOptions, GenerateReport};
pub use preset::Preset;
pub use realism::{Mechanism, Realism};
