//! Experiments: files that declare variants × backbones × seeds over a protocol, the runner
//! that executes them resumably, and the reports they write.

pub mod calibration;
pub mod cell;
pub mod config;
pub mod figures;
pub mod reference;
pub mod report;
pub mod runner;
pub mod shard;
pub mod transfer;
pub mod transfer_ablation;
