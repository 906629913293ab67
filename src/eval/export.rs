//! Files that let any result be re-scored outside ccl: `descriptors.npy` (float32 [N, D]) and
//! `index.csv` (`row,environment,run,timestamp,northing,easting,query`), plus the recall JSON.

use super::knn::Descriptors;
use super::recall::EnvironmentRecall;
use crate::data::environment::Environment;
use crate::error::Result;
use crate::fsutil::write_atomic_with;
use std::io::Write;
use std::path::Path;

/// Writes a float32 C-order `.npy` (format version 1.0).
pub fn write_npy(path: &Path, d: &Descriptors) -> Result<()> {
    let mut header = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {}), }}",
        d.len(),
        d.dim
    );
    // Magic (6) + version (2) + length (2) + header + '\n', padded to a multiple of 64.
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    write_atomic_with(path, |w| {
        w.write_all(b"\x93NUMPY\x01\x00")?;
        w.write_all(&(header.len() as u16).to_le_bytes())?;
        w.write_all(header.as_bytes())?;
        for v in &d.data {
            w.write_all(&v.to_le_bytes())?;
        }
        Ok(())
    })
}

/// Writes the descriptors of every environment's test set and their index.
pub fn write_export(dir: &Path, envs: &[Environment], descriptors: &[Descriptors]) -> Result<()> {
    let dim = descriptors.first().map_or(1, |d| d.dim);
    let all = Descriptors::new(
        dim,
        descriptors
            .iter()
            .flat_map(|d| d.data.iter().copied())
            .collect(),
    );
    write_npy(&dir.join("descriptors.npy"), &all)?;
    write_atomic_with(&dir.join("index.csv"), |w| {
        writeln!(w, "row,environment,run,timestamp,northing,easting,query")?;
        let mut row = 0;
        for env in envs {
            let mask = env.eval.query_mask(env.test.len());
            for (i, s) in env.test.scans.iter().enumerate() {
                writeln!(
                    w,
                    "{row},{},{},{},{:.6},{:.6},{}",
                    env.spec.name,
                    env.test.runs[s.run],
                    s.timestamp,
                    s.position[0],
                    s.position[1],
                    mask[i] as u8
                )?;
                row += 1;
            }
        }
        Ok(())
    })
}

/// `{"environments": [...]}`, as `ccl eval --json` writes it.
pub fn recall_json(recalls: &[EnvironmentRecall]) -> String {
    let json = serde_json::json!({ "environments": recalls });
    serde_json::to_string_pretty(&json).expect("recalls serialise") + "\n"
}
