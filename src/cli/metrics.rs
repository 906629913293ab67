//! `ccl metrics`: the continual-learning metrics of any recall matrix, a paper's included.

use super::write_json;
use crate::eval::matrix_file::MatrixFile;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// A recall matrix CSV in the layout of a cell's `recall_matrix.csv`
    /// (`after_step,<environment>,…`, a row per step, `-` where untested)
    matrix: PathBuf,
    /// Write the four numbers as one JSON object to this file (`-`: standard output) instead
    /// of the line
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

impl Args {
    pub fn run(self) -> anyhow::Result<()> {
        let scores = MatrixFile::read(&self.matrix)?.scores();
        match &self.json {
            Some(path) => write_json(path, &serde_json::to_string(&scores)?)?,
            None => println!(
                "mR@1 {:.2}  mIR@1 {:.2}  F {:.2}  tracker F {:.2}",
                scores.mean_recall_at_1,
                scores.mir_at_1,
                scores.forgetting,
                scores.forgetting_tracker
            ),
        }
        Ok(())
    }
}
