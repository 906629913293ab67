//! `ccl bundle export`: a finished step of a results cell as a bundle. The cell's `cell.toml`
//! holds everything its numbers depend on (protocol, backbone, seed, method, training); the
//! step's checkpoint, head, prompt and memory bank are beside it; the memory's clouds are read
//! from the protocol's training data once, here, so the bundle no longer needs it.

use super::bundle::{self, Evidence, HistoryRow, Manifest, SiteRecall};
use super::remembered::{Remembered, Site};
use crate::data::environment::{Environment, LoadParts, ScanSet};
use crate::data::protocol::Protocol;
use crate::error::{Error, IoContext, Result};
use crate::experiment::config::Variant;
use crate::experiment::runner::{read_record, step_files};
use crate::learn::config::TrainingConfig;
use crate::learn::memory::MemoryBank;
use crate::model::checkpoint;
use burn::tensor::Device;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// The part of a cell's `cell.toml` a bundle needs.
#[derive(Deserialize)]
struct CellSettings {
    protocol: PathBuf,
    benchmark: String,
    backbone: String,
    seed: u64,
    eval_batch: usize,
    trained_on: Option<String>,
    scored_on: Option<String>,
    variant: Option<Variant>,
    training: Option<TrainingConfig>,
}

/// Writes step `step` (from 1) of the results cell `cell` as the bundle `out`; its manifest
/// and the pairs its memory holds.
pub fn export_cell(cell: &Path, step: usize, out: &Path) -> Result<(Manifest, usize)> {
    let settings_path = cell.join("cell.toml");
    let text = std::fs::read_to_string(&settings_path).at(&settings_path)?;
    let s: CellSettings = toml::from_str(&text)
        .map_err(|e| Error::format(&settings_path, format!("not a cell's settings: {e}")))?;
    let refuse = |why: &str| Err(Error::format(&settings_path, why.to_string()));
    if s.trained_on.is_some() {
        return refuse("a transfer-matrix cell trains one environment alone; export a cell of the continual protocol");
    }
    let (Some(mut variant), Some(training)) = (s.variant, s.training) else {
        return refuse("the cell trains nothing");
    };
    if variant.joint {
        return refuse("a joint-training cell is the upper bound, not a step to continue from");
    }
    variant.name = cell
        .file_name()
        .and_then(|n| n.to_str())
        .and_then(|n| n.split("__").next())
        .unwrap_or("method")
        .to_string();
    let k = step.checked_sub(1).ok_or_else(|| {
        Error::Invalid("--step counts from 1 (the first environment's step)".into())
    })?;
    let files = step_files(cell, k);
    if !files.row.is_file() {
        return Err(Error::format(
            cell,
            format!("step {step} has not finished (no {})", files.row.display()),
        ));
    }
    let protocol = Protocol::load(&s.protocol)?;
    let specs = &protocol.environments[..(k + 1).min(protocol.environments.len())];
    let sites: Vec<Site> = specs.iter().map(Site::of).collect();
    let evidence = match s.scored_on.as_deref() {
        Some("validation") => Evidence::Validation,
        _ => Evidence::Test,
    };
    let history = (0..=k)
        .map(|j| {
            let row = read_record(&step_files(cell, j).row)?;
            let recalls = sites[..=j]
                .iter()
                .zip(&row.recall_at_1)
                .map(|(site, &r)| SiteRecall {
                    site: site.name.clone(),
                    recall_at_1: r,
                    evidence,
                })
                .collect();
            Ok(HistoryRow {
                learnt: row.environment,
                recalls,
                before: vec![],
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let bank = match files.memory.is_file() {
        true => MemoryBank::load(&files.memory)?,
        false => MemoryBank::new(training.memory.pairs),
    };
    let envs = specs
        .iter()
        .map(|spec| Environment::load(&protocol, spec, LoadParts::TRAINING))
        .collect::<Result<Vec<_>>>()?;
    let sets: Vec<&ScanSet> = envs.iter().map(|e| &e.training).collect();
    let remembered = Remembered::gather(&bank, &sets);
    let model =
        checkpoint::load_encoder(&files.checkpoint, &files.head, &s.backbone, &Device::flex())?;
    let manifest = Manifest {
        format: bundle::FORMAT,
        backbone: s.backbone,
        method: variant.name.clone(),
        variant,
        training,
        seed: s.seed,
        benchmark: s.benchmark,
        // Absolute, so that `ccl adapt` finds the old sites' test data from anywhere.
        protocol: Some(std::path::absolute(&s.protocol).unwrap_or(s.protocol)),
        points: protocol.points,
        eval_batch: s.eval_batch,
        sites,
        history,
        files: Default::default(),
    };
    bundle::write_into(out, |dir| {
        bundle::write(dir, manifest.clone(), &model, &remembered, |_| Ok(vec![]))
    })?;
    Ok((manifest, remembered.bank.pairs.len()))
}
