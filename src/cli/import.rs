//! `ccl import`: published PyTorch weights, or safetensors, as a ccl checkpoint.

use super::backbone_names;
use crate::model::checkpoint;
use crate::model::weights::{self, Format};
use burn::module::Module;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Source {
    /// The weights file
    file: PathBuf,
    /// The registered backbone the weights are for
    #[arg(long, value_parser = backbone_names())]
    backbone: String,
    /// The checkpoint to write (`.bpk`, and its `.json` sidecar)
    #[arg(long)]
    out: PathBuf,
    /// The published release whose tensor names the file has, renamed to ccl's on the way
    /// in (`minkloc3d`: jac99/MinkLoc3D); without it, the file has ccl's names
    #[arg(long, value_parser = releases())]
    release: Option<String>,
}

fn releases() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(weights::RELEASES.iter().map(|r| r.name))
}

#[derive(clap::Subcommand)]
pub enum Command {
    /// A PyTorch file written by `torch.save`: a state dict, or a dict holding one under
    /// `state_dict`, with ccl's parameter names (`ccl model summary` lists them)
    Pytorch(Source),
    /// A safetensors file, as `ccl export safetensors` writes it
    Safetensors(Source),
}

impl Command {
    pub fn run(self) -> anyhow::Result<()> {
        let (format, s) = match self {
            Command::Pytorch(s) => (Format::Pytorch, s),
            Command::Safetensors(s) => (Format::Safetensors, s),
        };
        if s.out == s.file {
            anyhow::bail!("{}: --out would overwrite the file read", s.out.display());
        }
        let release = match &s.release {
            Some(r) => Some(weights::release(r, &s.backbone)?),
            None => None,
        };
        let device = burn::tensor::Device::flex();
        let model = weights::import(&s.file, format, &s.backbone, release, &device)?;
        checkpoint::save(&model, &s.backbone, &s.out)?;
        println!(
            "wrote {}: backbone {}, {} parameters from {}",
            s.out.display(),
            s.backbone,
            model.num_params(),
            s.file.display()
        );
        Ok(())
    }
}
