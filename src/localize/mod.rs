//! Place recognition as a service: an index of an environment's descriptors under one
//! checkpoint ([`index`]), and queries against it from scan files or bags ([`query`]).

pub mod index;
pub mod query;

pub use index::{BuildOptions, PlaceIndex};
pub use query::{scan_files, Localized, Localizer};
