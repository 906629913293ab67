//! Writes a PointNetVLAD-layout run's split as the published benchmark lays it out: a `.bin`
//! per submap and the split's location CSV.

use crate::data::pnv::{self, PnvLayout, Split};
use crate::data::preprocess::Cloud;
use crate::error::Result;
use rayon::prelude::*;
use std::path::Path;

/// A submap or scan of a PointNetVLAD-layout run: timestamp (µs), cloud, true position.
pub type Submap = (i64, Cloud, [f32; 3]);

/// Writes one split of a PNV run: every submap as `<timestamp>.bin` and the location CSV
/// (sensor position in the world → northing = y, easting = x, offset by `origin`). Returns
/// the (northing, easting) of the submaps in order.
pub fn write_pnv_split(
    run_dir: &Path,
    layout: PnvLayout,
    split: Split,
    submaps: Vec<Submap>,
    origin: [f64; 2],
) -> Result<Vec<[f64; 2]>> {
    let folder = run_dir.join(layout.folder(split));
    let rows: Vec<(i64, f64, f64)> = submaps
        .par_iter()
        .map(|(ts, cloud, p)| -> Result<(i64, f64, f64)> {
            pnv::write_submap(&folder.join(format!("{ts}.bin")), cloud)?;
            Ok((*ts, p[1] as f64 + origin[0], p[0] as f64 + origin[1]))
        })
        .collect::<Result<_>>()?;
    pnv::write_locations(&run_dir.join(layout.csv(split)), &rows)?;
    Ok(rows.iter().map(|r| [r.1, r.2]).collect())
}
