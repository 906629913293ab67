//! `ccl model`: the registered backbones.

use crate::backend::BackendKind;
use crate::model::{backbone, summary, REGISTRY};

#[derive(clap::Subcommand)]
pub enum Command {
    /// The parameter table of a registered backbone and its parameter count.
    Summary {
        /// A registered backbone
        #[arg(value_parser = super::backbone_names())]
        backbone: String,
    },
    /// The registered backbones.
    List,
}

impl Command {
    pub fn run(self) -> anyhow::Result<()> {
        match self {
            Command::Summary { backbone: name } => {
                let entry = backbone(&name)?;
                let model = (entry.build)(&BackendKind::resolve(None)?.device()?);
                println!(
                    "{}: {} ({} points per cloud)",
                    entry.name, entry.description, entry.points
                );
                print!("{}", summary::table(&model));
            }
            Command::List => {
                let width = REGISTRY.iter().map(|e| e.name.len()).max().unwrap_or(0);
                for e in REGISTRY.iter() {
                    println!("{:<width$} {}", e.name, e.description);
                }
            }
        }
        Ok(())
    }
}
