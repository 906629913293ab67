//! A deployable model bundle: one folder with everything a deployed model needs to learn the
//! next site as one more continual step. The checkpoint (with its projection head and prompt
//! when the method has them; the step's teacher is this model itself), the method and its
//! training settings, the replay memory as clouds and positions (the old sites' data is not
//! needed again), the recall per site after every step, and a manifest naming the benchmark
//! and protocol it came from with a SHA-256 of every file. A bundle is written once, into a
//! folder renamed into place, and never modified: [`Bundle::open`] refuses one whose files
//! do not match their checksums.

use super::remembered::{Remembered, Site};
use crate::error::{Error, IoContext, Result};
use crate::experiment::config::Variant;
use crate::fsutil::{replace_dir_atomic, write_atomic};
use crate::learn::config::TrainingConfig;
use crate::model::checkpoint;
use crate::model::encoder::{Encoder, PROJECTION_DIM};
use crate::model::head::ProjectionHead;
use crate::model::DESCRIPTOR_DIM;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const MANIFEST: &str = "manifest.json";
/// The version of the layout below; a reader refuses any other.
pub const FORMAT: u32 = 1;
/// The checkpoint (its `.json` sidecar beside it).
pub const MODEL: &str = "model.bpk";
const HEAD: &str = "head.bpk";

/// Where a site's recall was measured.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Evidence {
    /// The site's test split in its protocol.
    Test,
    /// The site's validation split (a cell of a sweep).
    Validation,
    /// The site's remembered pairs, each anchor querying the positives (no held-out data).
    MemoryProxy,
}

impl Evidence {
    pub fn label(self) -> &'static str {
        match self {
            Evidence::Test => "test",
            Evidence::Validation => "validation",
            Evidence::MemoryProxy => "memory proxy",
        }
    }
}

/// A site's R@1 (%) after a step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteRecall {
    pub site: String,
    pub recall_at_1: f64,
    pub evidence: Evidence,
}

/// The recall of every site known after a step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HistoryRow {
    /// The site the step learnt.
    pub learnt: String,
    pub recalls: Vec<SiteRecall>,
    /// For a step of `ccl adapt`: the same sites' recall with the model before the step.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub before: Vec<SiteRecall>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: u32,
    pub backbone: String,
    /// The method's name (the experiment's variant, or a name of `ccl bench --method`).
    pub method: String,
    /// Its parts.
    pub variant: Variant,
    pub training: TrainingConfig,
    pub seed: u64,
    /// The benchmark the first sites came from (its generator's identity, or a protocol name).
    pub benchmark: String,
    /// The protocol file of those sites, as the bundle's maker named it: `ccl adapt` scores
    /// them on its test split when it can read it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub protocol: Option<PathBuf>,
    /// Points per cloud after preprocessing.
    pub points: usize,
    pub eval_batch: usize,
    /// Every site learnt, in order.
    pub sites: Vec<Site>,
    /// After each step, in order.
    pub history: Vec<HistoryRow>,
    /// Every other file of the bundle and its SHA-256, hex.
    pub files: BTreeMap<String, String>,
}

/// An opened, verified bundle.
#[derive(Clone, Debug)]
pub struct Bundle {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

fn sha256(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).at(path)?;
    Ok(Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

impl Bundle {
    /// Reads the manifest of `dir` and checks every file it lists against its checksum.
    pub fn open(dir: &Path) -> Result<Bundle> {
        let path = dir.join(MANIFEST);
        if !path.is_file() {
            return Err(Error::format(
                dir,
                "not a bundle (no manifest.json; `ccl bundle export` makes one)",
            ));
        }
        let text = std::fs::read_to_string(&path).at(&path)?;
        let manifest: Manifest = serde_json::from_str(&text)
            .map_err(|e| Error::format(&path, format!("not a bundle manifest: {e}")))?;
        if manifest.format != FORMAT {
            return Err(Error::format(
                &path,
                format!(
                    "bundle format {} (this ccl reads {FORMAT})",
                    manifest.format
                ),
            ));
        }
        for file in [
            MODEL,
            super::remembered::BANK_FILE,
            super::remembered::SCANS_FILE,
        ] {
            if !manifest.files.contains_key(file) {
                return Err(Error::format(&path, format!("lists no `{file}`")));
            }
        }
        for (file, sum) in &manifest.files {
            if file.contains(['/', '\\']) || file.starts_with('.') {
                return Err(Error::format(
                    &path,
                    format!("names `{file}` outside the bundle"),
                ));
            }
            let found = sha256(&dir.join(file))?;
            if &found != sum {
                return Err(Error::format(
                    dir.join(file),
                    format!("checksum {found} is not the manifest's {sum}: the bundle was modified or damaged"),
                ));
            }
        }
        if manifest.history.len() != manifest.sites.len() || manifest.sites.is_empty() {
            return Err(Error::format(
                &path,
                "its sites and its history do not have one row per step",
            ));
        }
        Ok(Bundle {
            dir: dir.to_path_buf(),
            manifest,
        })
    }

    /// The deployed model: backbone, and the head and prompt it was saved with, for training
    /// on `device`. A method that needs a head the bundle lacks starts it fresh.
    pub fn encoder(&self, projector: bool, device: &Device) -> Result<Encoder> {
        let name = &self.manifest.backbone;
        let mut encoder =
            checkpoint::load_encoder(&self.checkpoint(), &self.dir.join(HEAD), name, device)?;
        encoder.head = match projector {
            true => encoder
                .head
                .or_else(|| Some(ProjectionHead::new(DESCRIPTOR_DIM, PROJECTION_DIM, device))),
            false => None,
        };
        Ok(encoder)
    }

    /// The checkpoint file (with its `.json` sidecar beside it), for `ccl eval` and `ccl index`.
    pub fn checkpoint(&self) -> PathBuf {
        self.dir.join(MODEL)
    }

    pub fn remembered(&self) -> Result<Remembered> {
        Remembered::load(&self.dir, self.manifest.sites.len())
    }
}

/// Writes a bundle into the empty folder `dir` (the caller renames it into place): the
/// model and the memory, the files `extra` adds beside them (it returns their names), then
/// the manifest with every checksum.
pub fn write(
    dir: &Path,
    mut manifest: Manifest,
    model: &Encoder,
    remembered: &Remembered,
    extra: impl FnOnce(&Path) -> Result<Vec<String>>,
) -> Result<()> {
    let model_path = dir.join(MODEL);
    checkpoint::save(&model.backbone, &manifest.backbone, &model_path)?;
    let mut files = vec![
        MODEL.to_string(),
        checkpoint::meta_path(Path::new(MODEL))
            .display()
            .to_string(),
        super::remembered::BANK_FILE.into(),
        super::remembered::SCANS_FILE.into(),
    ];
    if let Some(head) = &model.head {
        checkpoint::save_module(head, &dir.join(HEAD))?;
        files.push(HEAD.into());
    }
    if let Some(prompt) = &model.prompt {
        checkpoint::save_module(prompt, &checkpoint::prompt_path(&model_path))?;
        files.push(
            checkpoint::prompt_path(Path::new(MODEL))
                .display()
                .to_string(),
        );
    }
    remembered.save(dir)?;
    files.extend(extra(dir)?);
    manifest.format = FORMAT;
    manifest.files = files
        .into_iter()
        .map(|f| Ok((f.clone(), sha256(&dir.join(&f))?)))
        .collect::<Result<_>>()?;
    write_atomic(
        &dir.join(MANIFEST),
        serde_json::to_string_pretty(&manifest)
            .expect("a manifest serialises")
            .as_bytes(),
    )
}

/// Fills the folder `dir` by `fill` in its staging folder renamed into place
/// ([`replace_dir_atomic`]); a bundle already at `dir` is replaced, anything else there
/// refused. An interrupted call leaves the staging folder, which the next call removes first.
pub fn write_into(dir: &Path, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    if dir.exists() && !dir.join(MANIFEST).is_file() {
        return Err(Error::Invalid(format!(
            "{} exists and is not a bundle; pick another --out",
            dir.display()
        )));
    }
    replace_dir_atomic(dir, fill)
}
