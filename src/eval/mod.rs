//! Scoring descriptors: exact retrieval, the recall protocols, continual-learning metrics and
//! the non-learned Scan Context baseline.

pub mod benchmark;
pub mod export;
pub mod knn;
pub mod learned;
pub mod matrix_file;
pub mod metrics;
pub mod near_far;
pub mod recall;
pub mod scancontext;
