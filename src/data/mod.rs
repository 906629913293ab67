//! Loading benchmarks: formats, preprocessing, protocol files, training tuples and evaluation
//! sets. Real downloads and the synthetic benchmark go through the same code.

pub mod environment;
pub mod matches;
pub mod mulran;
pub mod pnv;
pub mod preprocess;
pub mod protocol;
pub mod spatial;
pub mod tuples;
