//! The `ccl` command line. Each subcommand is a thin shell around the library.

use anyhow::Context;
use ccl::data::environment::{load_all, LoadParts};
use ccl::data::protocol::Protocol;
use ccl::eval::benchmark::{evaluate_environments, recall_table, DescriptorKind};
use ccl::eval::export::{write_export, write_recall_json};
use ccl::inspect::{birdseye::write_birdseye, summary};
use ccl::sim::{generate, GenerateOptions, Preset};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "ccl",
    version,
    about = "Continual contrastive learning for LiDAR place recognition"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate the synthetic multi-domain benchmark in the real datasets' formats.
    Generate {
        #[arg(long, value_enum, default_value = "demo")]
        preset: Preset,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Points per preprocessed cloud.
        #[arg(long, default_value_t = 4096)]
        points: usize,
    },
    /// Inspect a benchmark.
    Data {
        #[command(subcommand)]
        command: DataCommand,
    },
    /// Score a descriptor on every environment of a protocol.
    Eval {
        protocol: PathBuf,
        #[arg(long, value_enum)]
        descriptor: DescriptorKind,
        /// Write the recalls as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write descriptors.npy and index.csv to this folder.
        #[arg(long)]
        export: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum DataCommand {
    /// Scans, runs, tuples and point statistics per environment.
    Summary {
        protocol: PathBuf,
        /// Also write the summary as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Bird's-eye PNGs of a few clouds per environment.
    Show {
        protocol: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 4)]
        per_environment: usize,
    },
}

fn load(
    protocol: &std::path::Path,
    parts: LoadParts,
) -> anyhow::Result<Vec<ccl::data::environment::Environment>> {
    let p = Protocol::load(protocol)?;
    let envs = load_all(&p, parts)?;
    for e in &envs {
        for w in e.warnings.lines(&e.spec.name) {
            eprintln!("{w}");
        }
    }
    Ok(envs)
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Generate {
            preset,
            out,
            seed,
            points,
        } => {
            let report = generate(&GenerateOptions {
                preset,
                out: out.clone(),
                seed,
                points,
                progress: true,
            })?;
            for (name, n) in &report.environments {
                println!("{name:<10} {n:>6} clouds");
            }
            println!(
                "generated {} in {:.1} s: {:.1} M rays, {:.2} M rays/s",
                out.join("protocol.toml").display(),
                report.seconds,
                report.rays as f64 / 1e6,
                report.rays_per_second() / 1e6
            );
        }
        Command::Data { command } => match command {
            DataCommand::Summary { protocol, json } => {
                let envs = load(&protocol, LoadParts::ALL)?;
                let rows: Vec<_> = envs.iter().map(summary::summarise).collect();
                print!("{}", summary::table(&rows));
                if let Some(path) = json {
                    let text =
                        serde_json::to_string_pretty(&serde_json::json!({ "environments": rows }))?;
                    ccl::fsutil::write_atomic(&path, (text + "\n").as_bytes())?;
                }
            }
            DataCommand::Show {
                protocol,
                out,
                per_environment,
            } => {
                let envs = load(&protocol, LoadParts::TEST)?;
                for p in write_birdseye(&out, &envs, per_environment)? {
                    println!("wrote {}", p.display());
                }
            }
        },
        Command::Eval {
            protocol,
            descriptor,
            json,
            export,
        } => {
            let envs = load(&protocol, LoadParts::TEST)?;
            let result = evaluate_environments(&envs, descriptor);
            print!("{}", recall_table(&result.recalls));
            if let Some(path) = json {
                write_recall_json(&path, &result.recalls).context("writing --json")?;
            }
            if let Some(dir) = export {
                write_export(&dir, &envs, &result.descriptors).context("writing --export")?;
            }
        }
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            let causes: Vec<String> = e.chain().map(|c| c.to_string()).collect();
            eprintln!("error: {}", causes.join(": "));
            std::process::ExitCode::FAILURE
        }
    }
}
