//! ccl: continual contrastive learning for LiDAR place recognition.
//!
//! The crate is organised as the pipeline it implements: [`sim`] writes a synthetic
//! multi-domain benchmark in the real datasets' formats, [`data`] loads any benchmark in those
//! formats into training tuples and evaluation sets, and [`eval`] scores global descriptors
//! with the paper's recall protocols and continual-learning metrics; [`ros`] turns ROS 2
//! recordings into environments.

pub mod allocator;
pub mod backend;
pub mod bench;
pub mod cli;
pub mod data;
pub mod deploy;
pub mod error;
pub mod eval;
pub mod experiment;
pub mod fsutil;
pub mod inspect;
pub mod learn;
pub mod localize;
pub mod model;
pub mod ops;
pub mod plot;
pub mod profile;
pub mod rng;
pub mod ros;
pub mod sim;
pub mod stats;

pub use error::{Error, Result};
