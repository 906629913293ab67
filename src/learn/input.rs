//! Training batches: each cloud subsampled to the backbone's point count and augmented, on a
//! background thread that prepares the next batches while the model trains.

use super::augment::{augment_cloud, BatchTransform};
use crate::data::preprocess::Cloud;
use crate::model::input::subsample;
use crate::rng::stream;
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

/// A training batch ready for the network: scan indices and their prepared clouds.
pub struct PreparedBatch {
    pub indices: Vec<usize>,
    pub clouds: Vec<Cloud>,
}

/// Prepares `batches` on a background thread (two ahead), each seeded by `(seed, batch index)`.
pub fn prepare_in_background(
    clouds: Arc<Vec<Cloud>>,
    batches: Vec<Vec<usize>>,
    points: usize,
    augment: bool,
    seed: u64,
) -> Receiver<PreparedBatch> {
    let (tx, rx) = sync_channel(2);
    std::thread::spawn(move || {
        for (b, indices) in batches.into_iter().enumerate() {
            let mut rng = stream(seed, &[b as u64]);
            let transform = BatchTransform::sample(&mut rng);
            let prepared = indices
                .iter()
                .map(|&i| {
                    let mut c = subsample(&clouds[i], points, &mut rng);
                    if augment {
                        augment_cloud(&mut c, &mut rng);
                        for p in c.iter_mut() {
                            *p = transform.apply(*p);
                        }
                    }
                    c
                })
                .collect();
            if tx
                .send(PreparedBatch {
                    indices,
                    clouds: prepared,
                })
                .is_err()
            {
                return; // the trainer stopped early
            }
        }
    });
    rx
}
