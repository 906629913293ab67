//! Checkpoints: a backbone's parameters (Burn's burnpack file, always of the evaluation-mode
//! model) and a JSON sidecar naming the registered backbone they belong to.

use super::encoder::{Encoder, PROJECTION_DIM};
use super::head::ProjectionHead;
use super::prompt::Prompt;
use super::{backbone, Backbone, DESCRIPTOR_DIM};
use crate::error::{Error, IoContext, Result};
use crate::fsutil::write_atomic;
use crate::model::Network;
use burn::module::Module;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointMeta {
    pub backbone: String,
    pub parameters: usize,
}

/// The sidecar of the checkpoint at `path`.
pub fn meta_path(path: &Path) -> PathBuf {
    path.with_extension("json")
}

/// Saves `model` (its evaluation-mode copy) to `path` (`.bpk`) and its sidecar (`.json`).
pub fn save(model: &Backbone, name: &str, path: &Path) -> Result<()> {
    let meta = CheckpointMeta {
        backbone: name.to_string(),
        parameters: model.num_params(),
    };
    save_module(model, path)?;
    write_atomic(
        &meta_path(path),
        serde_json::to_string_pretty(&meta).unwrap().as_bytes(),
    )
}

/// Saves any module's evaluation-mode copy to `path` atomically (burnpack).
pub fn save_module<M: Module>(module: &M, path: &Path) -> Result<()> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).at(parent)?;
    }
    let tmp = path.with_extension("bpk.tmp");
    module
        .valid()
        .save_file(&tmp)
        .map_err(|e| Error::format(path, format!("cannot write checkpoint: {e}")))?;
    std::fs::rename(&tmp, path).at(path)
}

/// Loads `path` into `module` (a freshly built module of the same architecture).
pub fn load_module<M: Module>(module: M, path: &Path) -> Result<M> {
    if !path.is_file() {
        return Err(Error::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such checkpoint"),
        ));
    }
    module.try_load_file(path).map_err(|e| {
        Error::format(
            path,
            format!("does not fit the model (another architecture?): {e}"),
        )
    })
}

/// Reads a checkpoint's sidecar.
pub fn meta(path: &Path) -> Result<CheckpointMeta> {
    let m = meta_path(path);
    let text = std::fs::read_to_string(&m).at(&m)?;
    serde_json::from_str(&text).map_err(|e| Error::format(&m, e.to_string()))
}

/// Loads a checkpoint into a freshly built backbone `name` on `device`.
pub fn load(path: &Path, name: &str, device: &Device) -> Result<Backbone> {
    let entry = backbone(name)?;
    load_module((entry.build)(device), path).map_err(|e| match e {
        Error::Format { path, message } => Error::Format {
            path,
            message: message.replace("the model", &format!("backbone `{name}`")),
        },
        e => e,
    })
}

/// The prompt saved beside a checkpoint (`stepK.bpk` → `stepK.prompt.bpk`).
pub fn prompt_path(checkpoint: &Path) -> PathBuf {
    checkpoint.with_extension("prompt.bpk")
}

/// The prompt saved beside `checkpoint` for `backbone`, if the cell trained one.
pub fn load_prompt(
    checkpoint: &Path,
    backbone: &Backbone,
    device: &Device,
) -> Result<Option<Prompt>> {
    let file = prompt_path(checkpoint);
    match backbone.prompt_width() {
        Some(width) if file.is_file() => Ok(Some(load_module(Prompt::new(width, device), &file)?)),
        _ => Ok(None),
    }
}

/// A trained encoder as saved: the backbone of checkpoint `path`, the prompt saved beside it
/// and the projection head of the file `head`, each where it exists.
pub fn load_encoder(path: &Path, head: &Path, name: &str, device: &Device) -> Result<Encoder> {
    let mut encoder = load_descriptor(path, name, device)?;
    if head.is_file() {
        encoder.head = Some(load_module(
            ProjectionHead::new(DESCRIPTOR_DIM, PROJECTION_DIM, device),
            head,
        )?);
    }
    Ok(encoder)
}

/// What describes clouds after a step: the backbone checkpoint, behind the prompt saved beside
/// it when the cell trained one.
pub fn load_descriptor(path: &Path, name: &str, device: &Device) -> Result<Encoder> {
    let backbone = load(path, name, device)?;
    let prompt = load_prompt(path, &backbone, device)?;
    Ok(Encoder {
        backbone,
        head: None,
        prompt,
    })
}
