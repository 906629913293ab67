//! Weights across the PyTorch divide, through burn-store: a backbone's parameters written as
//! safetensors under the names and layouts PyTorch gives the same layers (a Linear's weight
//! [out, in], BatchNorm's `weight` and `bias`), and a safetensors file or a PyTorch state
//! dict (`torch.save`) read back into a registered backbone, every tensor checked.
//!
//! Names are the module paths of ccl's networks (`blocks.0.conv1.weight`); a sparse
//! convolution's weight is written in MinkowskiEngine's layout, [k³, C_in, C_out] with the
//! offsets x fastest and [C_in, C_out] for a 1×1×1 kernel ([`super::kernel_order`]). A
//! published release that names its tensors otherwise has a [`Release`]: its keys renamed and
//! its engine's kernel layout converted on import.

use super::kernel_order::{Direction, Engine, KernelOrder};
use super::{backbone, Backbone};
use crate::error::{Error, Result};
use crate::fsutil::write_atomic;
use burn::module::Module;
use burn::store::burn_pack::Tensor as PackTensor;
use burn::store::pytorch_reader::PytorchReader;
use burn::store::{
    bridge, ApplyResult, BurnToPyTorchAdapter, ChainAdapter, KeyRemapper, ModuleSnapshot,
    ModuleStore, PyTorchToBurnAdapter, SafetensorsStore,
};
use burn::tensor::Device;
use std::collections::HashMap;
use std::path::Path;

/// The safetensors metadata key that names the backbone a file's weights belong to.
pub const BACKBONE_KEY: &str = "ccl_backbone";

/// Tensors PyTorch keeps that ccl's networks have no counterpart for and need not: BatchNorm's
/// count of batches seen (ccl's BatchNorm uses a fixed momentum, as PyTorch does by default).
fn ignorable(key: &str) -> bool {
    key.ends_with("num_batches_tracked")
}

/// A published release's names for a backbone's tensors: regular expressions over the file's
/// keys and their replacements, ccl's module paths.
pub struct Release {
    pub name: &'static str,
    pub description: &'static str,
    /// The registered backbones whose architecture the release's network has.
    pub backbones: &'static [&'static str],
    /// The sparse engine it was trained with, whose kernel layout its file has.
    pub engine: Engine,
    pub keys: &'static [(&'static str, &'static str)],
}

/// The releases `ccl import --release` knows.
pub const RELEASES: &[Release] = &[Release {
    name: "minkloc3d",
    description:
        "MinkLoc3D (jac99/MinkLoc3D): MinkowskiEngine layers, `torch.save(model.state_dict())`",
    backbones: &["minkloc3d", "minkloc3d-small"],
    engine: Engine::Minkowski,
    keys: &[
        (r"^backbone\.conv0\.kernel$", "conv0.weight"),
        (r"^backbone\.bn0\.bn\.(.+)$", "bn0.$1"),
        (r"^backbone\.convs\.(\d+)\.kernel$", "down.$1.weight"),
        (r"^backbone\.bn\.(\d+)\.bn\.(.+)$", "down_bn.$1.$2"),
        (
            r"^backbone\.blocks\.(\d+)\.0\.conv(\d)\.kernel$",
            "blocks.$1.conv$2.weight",
        ),
        (
            r"^backbone\.blocks\.(\d+)\.0\.norm(\d)\.bn\.(.+)$",
            "blocks.$1.bn$2.$3",
        ),
        (
            r"^backbone\.blocks\.(\d+)\.0\.downsample\.0\.kernel$",
            "blocks.$1.shortcut.0.weight",
        ),
        (
            r"^backbone\.blocks\.(\d+)\.0\.downsample\.1\.bn\.(.+)$",
            "blocks.$1.shortcut.1.$2",
        ),
        // The lateral 1×1 of the coarsest level, then the one of the level above it.
        (r"^backbone\.conv1x1\.0\.kernel$", "top.weight"),
        (r"^backbone\.conv1x1\.1\.kernel$", "lateral.weight"),
        (r"^backbone\.tconvs\.0\.kernel$", "up.weight"),
        (r"^pooling\.p$", "pool.p"),
    ],
}, Release {
    name: "logg3d",
    description: "LoGG3D-Net's SPVCNN as CCL (cloudcjf/CCL) builds it: torchsparse layers under `spvcnn.`, the sparse U-Net and its per-point classifier; SPVCNN's point branches (`point_transforms`) have no place in ccl's network and are refused",
    backbones: &["logg3d", "logg3d-small"],
    engine: Engine::Torchsparse,
    // Applied in turn, each to the name the one before left.
    keys: &[
        (r"^spvcnn\.", ""),
        (r"^stem\.0\.kernel$", "stem.0.conv.weight"),
        (r"^stem\.1\.", "stem.0.bn."),
        (r"^stem\.3\.kernel$", "stem.1.conv.weight"),
        (r"^stem\.4\.", "stem.1.bn."),
        (r"^stage1\.", "down.0."),
        (r"^stage2\.", "down.1."),
        (r"^stage3\.", "down.2."),
        (r"^stage4\.", "down.3."),
        (r"^up1\.", "up.0."),
        (r"^up2\.", "up.1."),
        (r"^up3\.", "up.2."),
        (r"^up4\.", "up.3."),
        // Each stage's first block: a (transposed) convolution, BatchNorm, ReLU.
        (r"^down\.(\d)\.0\.net\.0\.kernel$", "down.$1.entry.conv.weight"),
        (r"^up\.(\d)\.0\.net\.0\.kernel$", "up.$1.entry.deconv.weight"),
        (r"^(down|up)\.(\d)\.0\.net\.1\.", "$1.$2.entry.bn."),
        // Then two residual blocks: down stages hold them beside the entry, up stages in a
        // Sequential of their own.
        (r"^down\.(\d)\.([12])\.", "down.$1.residual$2."),
        (r"^down\.(\d)\.residual1\.", "down.$1.blocks.0."),
        (r"^down\.(\d)\.residual2\.", "down.$1.blocks.1."),
        (r"^up\.(\d)\.1\.([01])\.", "up.$1.blocks.$2."),
        (r"\.blocks\.(\d)\.net\.0\.kernel$", ".blocks.$1.conv1.weight"),
        (r"\.blocks\.(\d)\.net\.1\.", ".blocks.$1.bn1."),
        (r"\.blocks\.(\d)\.net\.3\.kernel$", ".blocks.$1.conv2.weight"),
        (r"\.blocks\.(\d)\.net\.4\.", ".blocks.$1.bn2."),
        (r"\.blocks\.(\d)\.downsample\.0\.kernel$", ".blocks.$1.shortcut.0.weight"),
        (r"\.blocks\.(\d)\.downsample\.1\.", ".blocks.$1.shortcut.1."),
        (r"^classifier\.0\.", "head."),
    ],
}];

/// The release named `name`, for backbone `backbone`.
pub fn release(name: &str, backbone: &str) -> Result<&'static Release> {
    let r = RELEASES.iter().find(|r| r.name == name).ok_or_else(|| {
        let known: Vec<_> = RELEASES.iter().map(|r| r.name).collect();
        Error::Invalid(format!("no release `{name}` (known: {})", known.join(", ")))
    })?;
    if !r.backbones.contains(&backbone) {
        return Err(Error::Invalid(format!(
            "release `{name}` is a {} network, not `{backbone}`",
            r.backbones.join(" or ")
        )));
    }
    Ok(r)
}

/// Writes `model`'s evaluation-mode parameters to `path` as safetensors with PyTorch's names and
/// layouts, the backbone's name in the metadata; atomically.
pub fn export_safetensors(model: &Backbone, name: &str, path: &Path) -> Result<()> {
    let cannot =
        |e: &dyn std::fmt::Display| Error::format(path, format!("cannot write safetensors: {e}"));
    let kernels = KernelOrder {
        engine: Engine::Minkowski,
        direction: Direction::Export,
    };
    let mut store = SafetensorsStore::from_bytes(None)
        .with_to_adapter(ChainAdapter::new(BurnToPyTorchAdapter, kernels))
        .skip_enum_variants(true)
        .metadata(BACKBONE_KEY, name);
    model
        .valid()
        .save_into(&mut store)
        .map_err(|e| cannot(&e))?;
    write_atomic(path, &store.get_bytes().map_err(|e| cannot(&e))?)
}

/// The two files `import` reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// A PyTorch file written by `torch.save` (a state dict, or a dict holding one under
    /// `state_dict`).
    Pytorch,
    Safetensors,
}

/// Backbone `name` on `device` with the weights of `path`, every parameter and BatchNorm
/// statistic of the network found there with its shape. The first tensor the network lacks,
/// the first one of the file it has no place for, or the first shape that differs is the error.
pub fn import(
    path: &Path,
    format: Format,
    name: &str,
    release: Option<&Release>,
    device: &Device,
) -> Result<Backbone> {
    let entry = backbone(name)?;
    let keys = release.map_or(&[][..], |r| r.keys);
    let kernels = KernelOrder {
        engine: release.map_or(Engine::Minkowski, |r| r.engine),
        direction: Direction::Import,
    };
    let adapter = ChainAdapter::new(PyTorchToBurnAdapter, kernels);
    if !path.is_file() {
        return Err(Error::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        ));
    }
    let mut tensors: Vec<PackTensor> = match format {
        Format::Safetensors => {
            // Read once: for the metadata's backbone here, and by the store below.
            let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
            if let Some(found) = safetensors_backbone(path, &bytes)? {
                if found != name {
                    return Err(Error::format(
                        path,
                        format!("holds backbone `{found}`'s weights, not `{name}`'s"),
                    ));
                }
            }
            let mut store = SafetensorsStore::from_bytes(Some(bytes));
            let tensors = store.get_all_tensors().map_err(|e| unreadable(path, e))?;
            tensors.values().cloned().collect()
        }
        Format::Pytorch => {
            let mut reader = PytorchReader::new(path).map_err(|e| unreadable(path, e))?;
            if reader.keys().iter().all(|k| !k.contains('.')) {
                // A checkpoint dict holding the state dict under `state_dict`, as training
                // scripts often save it.
                if let Ok(nested) = PytorchReader::with_top_level_key(path, "state_dict") {
                    reader = nested;
                }
            }
            reader
                .into_tensors()
                .into_values()
                .map(bridge::from_pytorch)
                .collect()
        }
    };
    tensors.sort_by(|a, b| a.name.cmp(&b.name));
    let remapper = KeyRemapper::from_patterns(keys.to_vec())
        .map_err(|e| Error::Invalid(format!("a release key pattern: {e}")))?;
    let (tensors, renamed) = remapper.remap(tensors);
    // The file's own name of each tensor, by the name the release's map gives it.
    let originals: HashMap<String, String> = renamed.into_iter().collect();
    let mut model = (entry.build)(device);
    let result = model.apply(tensors, None, Some(Box::new(adapter)), true);
    check(path, name, &result, &originals)?;
    Ok(model)
}

fn unreadable(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::format(path, format!("not a readable weights file: {e}"))
}

/// The backbone named in the metadata of `bytes`, the safetensors file `path`, if any.
fn safetensors_backbone(path: &Path, bytes: &[u8]) -> Result<Option<String>> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| Error::format(path, format!("not a safetensors file: {e}")))?;
    Ok(meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(BACKBONE_KEY).cloned()))
}

/// One line for the first problem of a load: a shape that differs, a tensor the network lacks,
/// one the file has no place for.
fn check(
    path: &Path,
    name: &str,
    result: &ApplyResult,
    originals: &HashMap<String, String>,
) -> Result<()> {
    if let Some(e) = result.errors.first() {
        return Err(Error::format(path, format!("backbone `{name}`: {e}")));
    }
    if let Some((key, _)) = result.missing.first() {
        // Named as the file would name it: BatchNorm's `gamma` and `beta` are PyTorch's
        // `weight` and `bias`.
        let key = key
            .strip_suffix(".gamma")
            .map(|k| format!("{k}.weight"))
            .or_else(|| key.strip_suffix(".beta").map(|k| format!("{k}.bias")))
            .unwrap_or_else(|| key.clone());
        return Err(Error::format(
            path,
            format!(
                "backbone `{name}` needs `{key}`, which the file lacks ({} of {} missing)",
                result.missing.len(),
                result.missing.len() + result.applied.len()
            ),
        ));
    }
    let unexpected: Vec<&String> = result.unused.iter().filter(|k| !ignorable(k)).collect();
    if let Some(key) = unexpected.first() {
        let key = originals.get(*key).unwrap_or(key);
        return Err(Error::format(
            path,
            format!(
                "`{key}` has no place in backbone `{name}` ({} such tensors)",
                unexpected.len()
            ),
        ));
    }
    Ok(())
}
