//! `ccl localize`: each query scan's nearest places in an index.

use super::BackendArg;
use crate::localize::{scan_files, Localized, Localizer};
use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    /// An index written by `ccl index build`
    #[arg(long)]
    index: PathBuf,
    /// The checkpoint the index was built with
    #[arg(long)]
    checkpoint: PathBuf,
    /// A scan file in the environment's layout, or a folder of them (repeatable)
    #[arg(long = "scan", required_unless_present = "mcap")]
    scans: Vec<PathBuf>,
    /// A ROS 2 bag whose PointCloud2 scans are the queries
    #[arg(long, conflicts_with = "scans")]
    mcap: Option<PathBuf>,
    /// The bag's PointCloud2 topic (needed when it has several)
    #[arg(long)]
    cloud_topic: Option<String>,
    /// Places returned per query
    #[arg(long, default_value_t = 5)]
    top: usize,
    /// Write one JSON object per query to this file (`-`: standard output) instead of the
    /// table
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    #[command(flatten)]
    backend: BackendArg,
}

/// Where each answer goes: the table on stdout, or JSON lines.
enum Answers {
    Table,
    Json(Box<dyn Write>),
}

impl Answers {
    fn open(json: Option<&Path>) -> crate::Result<Answers> {
        use crate::error::IoContext;
        Ok(match json {
            None => Answers::Table,
            Some(p) if p == Path::new("-") => Answers::Json(Box::new(std::io::stdout())),
            Some(p) => Answers::Json(Box::new(std::io::BufWriter::new(
                std::fs::File::create(p).at(p)?,
            ))),
        })
    }

    fn show(&mut self, r: &Localized) -> std::io::Result<()> {
        match self {
            Answers::Json(w) => writeln!(w, "{}", serde_json::to_string(r)?),
            Answers::Table => {
                println!("{}", r.query);
                for m in &r.matches {
                    println!(
                        "  {:>2}. distance {:.4}  {} {}  at ({:.1}, {:.1})",
                        m.rank,
                        m.distance,
                        m.place.run,
                        m.place.timestamp,
                        m.place.position[0],
                        m.place.position[1]
                    );
                }
                Ok(())
            }
        }
    }
}

impl Args {
    pub fn run(self) -> anyhow::Result<()> {
        let localizer = Localizer::new(&self.index, &self.checkpoint, &self.backend.device()?)?;
        let mut answers = Answers::open(self.json.as_deref())?;
        let (mut n, mut prepare_ms, mut descriptor_ms, mut search_ms) = (0usize, 0.0, 0.0, 0.0);
        let json_path = self.json.clone().unwrap_or_default();
        let mut show = |r: Localized| -> crate::Result<()> {
            n += 1;
            prepare_ms += r.prepare_ms;
            descriptor_ms += r.descriptor_ms;
            search_ms += r.search_ms;
            use crate::error::IoContext;
            answers.show(&r).at(&json_path)
        };
        match &self.mcap {
            Some(bag) => {
                localizer.localize_bag(bag, self.cloud_topic.as_deref(), self.top, &mut show)?;
            }
            None => {
                for file in scan_files(&self.scans)? {
                    let q = localizer.query_file(&file)?;
                    show(localizer.localize(&q, self.top))?;
                }
            }
        }
        if let Answers::Json(w) = &mut answers {
            w.flush()?;
        }
        if n > 0 {
            eprintln!(
                "{n} queries against {} places: reading and preprocessing {:.1} ms, descriptor {:.1} ms, search {:.2} ms per scan",
                localizer.index.header.places.len(),
                prepare_ms / n as f64,
                descriptor_ms / n as f64,
                search_ms / n as f64
            );
        }
        Ok(())
    }
}
