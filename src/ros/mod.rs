//! Robot recordings in and out: ROS 2 bags (MCAP files with CDR-encoded messages) become
//! environments in the raw MulRan layout ([`ingest`]), and any MulRan-layout drive can be
//! written as a bag ([`export`]).

pub mod cdr;
pub mod export;
pub mod ingest;
pub mod mcap;
pub mod messages;
pub mod pose;
pub mod topics;

pub use export::export_sequence;
pub use ingest::{ingest, IngestOptions, IngestReport, Streams};
