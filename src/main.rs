//! The `ccl` command line. Each subcommand is a thin shell around the library.

use anyhow::Context;
use ccl::backend::BackendKind;
use ccl::data::environment::{load_all, LoadParts};
use ccl::data::protocol::Protocol;
use ccl::eval::benchmark::{
    evaluate_checkpoint, evaluate_environments, recall_table, DescriptorKind,
};
use ccl::eval::export::{write_export, write_recall_json};
use ccl::experiment::runner::RunOptions;
use ccl::inspect::{birdseye::write_birdseye, summary};
use ccl::localize::{scan_files, BuildOptions, Localized, Localizer, PlaceIndex};
use ccl::ros::mcap::Compression;
use ccl::ros::{export_sequence, ingest, IngestOptions};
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
        /// `mcap` also writes every MulRan-layout drive as a ROS 2 bag under <out>/bags.
        #[arg(long, value_enum, default_value = "native")]
        format: GenerateFormat,
        /// Switch a realism mechanism off (repeatable), for the benchmark ablation.
        #[arg(long = "without", value_enum)]
        without: Vec<ccl::sim::Mechanism>,
    },
    /// Read a robot recording into an environment.
    Ingest {
        #[command(subcommand)]
        command: IngestCommand,
    },
    /// Build a place index of an environment for `ccl localize`.
    Index {
        #[command(subcommand)]
        command: IndexCommand,
    },
    /// Find where scans were taken: their nearest places in an index.
    Localize {
        #[arg(long)]
        index: PathBuf,
        /// The checkpoint the index was built with.
        #[arg(long)]
        checkpoint: PathBuf,
        /// A scan file in the environment's layout, or a folder of them (repeatable).
        #[arg(long = "scan", required_unless_present = "mcap")]
        scans: Vec<PathBuf>,
        /// A ROS 2 bag whose PointCloud2 scans are the queries.
        #[arg(long, conflicts_with = "scans")]
        mcap: Option<PathBuf>,
        #[arg(long)]
        cloud_topic: Option<String>,
        #[arg(long, default_value_t = 5)]
        top: usize,
        /// One JSON object per query on stdout instead of the table.
        #[arg(long)]
        json: bool,
        #[arg(long, value_enum)]
        backend: Option<BackendKind>,
    },
    /// Write a MulRan-layout sequence as a recording.
    Export {
        #[command(subcommand)]
        command: ExportCommand,
    },
    /// Run an experiment file: every variant × backbone × seed through the continual protocol.
    Run {
        experiment: PathBuf,
        /// Run on this synthetic preset instead of the experiment's benchmark.
        #[arg(long, value_enum, conflicts_with = "protocol")]
        preset: Option<Preset>,
        /// Run on this protocol file instead of the experiment's benchmark.
        #[arg(long)]
        protocol: Option<PathBuf>,
        #[arg(long, value_enum)]
        backend: Option<BackendKind>,
        /// Output folder (default results/<experiment name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Run only this backbone of the experiment (repeatable).
        #[arg(long = "backbone")]
        backbones: Vec<String>,
        /// Run only this seed of the experiment (repeatable).
        #[arg(long = "seed")]
        seeds: Vec<u64>,
        /// Run only this variant of the experiment, by its name in the file (repeatable).
        #[arg(long = "variant")]
        variants: Vec<String>,
    },
    /// Regenerate every table and figure of a results folder (no retraining).
    Report {
        results: PathBuf,
        /// Skip the t-SNE plots (they describe test clouds with the saved checkpoints).
        #[arg(long)]
        no_tsne: bool,
        #[arg(long, value_enum)]
        backend: Option<BackendKind>,
    },
    /// The benchmark ablation for a learned descriptor: a transfer matrix made on the full
    /// benchmark beside the same experiment's matrices on benchmarks generated `--without` a
    /// mechanism, and the share of the off-diagonal drop each mechanism accounts for.
    CompareTransfer {
        /// Results folder of the transfer experiment on the full benchmark.
        reference: PathBuf,
        /// Results folders of the same experiment on ablated benchmarks.
        #[arg(required = true)]
        ablated: Vec<PathBuf>,
        /// The variant to compare (needed where a folder has several).
        #[arg(long)]
        variant: Option<String>,
        /// The backbone to compare (needed where a folder has several).
        #[arg(long)]
        backbone: Option<String>,
        /// Also write the table to this Markdown file.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// mR@1, mIR@1, F and the tracker F of a recall matrix CSV (the layout of a cell's
    /// `recall_matrix.csv`: `after_step,<environment>,…`, a row per step, `-` where untested).
    Metrics {
        matrix: PathBuf,
        /// Print the four numbers as one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Inspect the registered backbones.
    Model {
        #[command(subcommand)]
        command: ModelCommand,
    },
    /// Inference and training throughput and peak memory of a backbone on a backend.
    Bench {
        #[arg(long, default_value = "pointnetvlad-small")]
        backbone: String,
        #[arg(long, value_enum)]
        backend: Option<BackendKind>,
        /// Clouds per batch (pairs × 2).
        #[arg(long, default_value_t = 32)]
        batch: usize,
        #[arg(long, default_value_t = 5)]
        iterations: usize,
        /// The method of the timed training step: fine-tuning, incloud, ccl or lifelongpr.
        #[arg(long, default_value = "fine-tuning")]
        variant: String,
        /// Time Burn's compositions instead of ccl's fused flex operations (BatchNorm + ReLU, the
        /// 1×1 and sparse convolutions, NetVLAD's softmax and weighted sums).
        #[arg(long)]
        unfused: bool,
        /// Print where the timed inference passes and training step go, by phase (forward and
        /// loss, backward, optimiser step) and by ccl's own operations within each.
        #[arg(long)]
        profile: bool,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Inspect a benchmark.
    Data {
        #[command(subcommand)]
        command: DataCommand,
    },
    /// Score a descriptor (Scan Context, or a trained checkpoint) on every environment.
    Eval {
        protocol: PathBuf,
        #[arg(
            long,
            value_enum,
            required_unless_present = "checkpoint",
            conflicts_with = "checkpoint"
        )]
        descriptor: Option<DescriptorKind>,
        /// A checkpoint written by `ccl run` (`cells/<cell>/step<k>.bpk`).
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        #[arg(long, value_enum)]
        backend: Option<BackendKind>,
        /// Write the recalls as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write descriptors.npy and index.csv to this folder.
        #[arg(long)]
        export: Option<PathBuf>,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum GenerateFormat {
    /// The real datasets' formats.
    Native,
    /// The real datasets' formats plus a ROS 2 MCAP bag per MulRan-layout drive.
    Mcap,
}

#[derive(Subcommand)]
enum IngestCommand {
    /// A ROS 2 bag (MCAP): PointCloud2 scans with Odometry, PoseStamped or TF poses become one
    /// sequence of the environment in OUT (raw MulRan layout) and its protocol.toml.
    Mcap {
        bag: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Sequence name (default: the bag's file stem).
        #[arg(long)]
        sequence: Option<String>,
        /// The PointCloud2 topic (needed when the bag has several).
        #[arg(long)]
        cloud_topic: Option<String>,
        /// The Odometry, PoseStamped or TFMessage topic (needed when the bag has several).
        #[arg(long)]
        pose_topic: Option<String>,
        /// The frame whose poses place the scans (default: the clouds' frame_id).
        #[arg(long)]
        frame: Option<String>,
        /// Add the drive as a test sequence (default: a training sequence).
        #[arg(long)]
        test: bool,
        /// A protocol whose environments come first in OUT/protocol.toml, so that a continual
        /// run visits them and then this site.
        #[arg(long)]
        after: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum IndexCommand {
    /// Describe an environment's test scans (its evaluation database) with a checkpoint.
    Build {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        protocol: PathBuf,
        #[arg(long)]
        environment: String,
        /// Index only this run or sequence (repeatable).
        #[arg(long = "run")]
        runs: Vec<String>,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_enum)]
        backend: Option<BackendKind>,
    },
}

#[derive(Subcommand)]
enum ExportCommand {
    /// A MulRan-layout sequence folder as a ROS 2 bag (PointCloud2 + Odometry).
    Mcap {
        sequence: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_enum, default_value = "zstd")]
        compression: Compression,
        /// Write the drive this many times in a row (for large test bags).
        #[arg(long, default_value_t = 1)]
        repeat: usize,
    },
}

#[derive(Subcommand)]
enum ModelCommand {
    /// The parameter table of a registered backbone and its parameter count.
    Summary { name: String },
    /// The registered backbones.
    List,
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

/// Every MulRan-layout drive of a generated benchmark as `<out>/bags/<sequence>.mcap`.
fn export_bags(out: &std::path::Path) -> anyhow::Result<Vec<PathBuf>> {
    let protocol = Protocol::load(&out.join("protocol.toml"))?;
    let mut bags = vec![];
    for env in &protocol.environments {
        let sequences = env
            .training_sequences
            .iter()
            .chain(&env.test_sequences)
            .flatten();
        for seq in sequences {
            let bag = out.join("bags").join(format!("{seq}.mcap"));
            export_sequence(&protocol.root(env).join(seq), &bag, Compression::Zstd, 1)?;
            bags.push(bag);
        }
    }
    Ok(bags)
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Generate {
            preset,
            out,
            seed,
            points,
            format,
            without,
        } => {
            let report = generate(&GenerateOptions {
                preset,
                out: out.clone(),
                seed,
                points,
                progress: true,
                realism: ccl::sim::Realism::without(&without),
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
            if let GenerateFormat::Mcap = format {
                for bag in export_bags(&out)? {
                    println!("wrote {}", bag.display());
                }
            }
        }
        Command::Ingest {
            command:
                IngestCommand::Mcap {
                    bag,
                    out,
                    sequence,
                    cloud_topic,
                    pose_topic,
                    frame,
                    test,
                    after,
                },
        } => {
            let r = ingest(&IngestOptions {
                bag,
                out,
                sequence,
                cloud_topic,
                pose_topic,
                frame,
                test,
                after,
                progress: true,
            })?;
            println!(
                "{}: {} scans ({} outside the pose stream skipped, {} non-finite points dropped) and {} poses of frame `{}` from {} and {}",
                r.sequence,
                r.scans,
                r.outside_poses,
                r.non_finite_points,
                r.poses,
                r.frame,
                r.cloud_topic,
                r.pose_topic
            );
            println!(
                "read {:.1} MB in {:.1} s: {:.1} scans/s, {:.1} MB/s; protocol {}",
                r.bytes as f64 / 1e6,
                r.seconds,
                r.scans_per_second(),
                r.megabytes_per_second(),
                r.protocol.display()
            );
        }
        Command::CompareTransfer {
            reference,
            ablated,
            variant,
            backbone,
            out,
        } => {
            let table = ccl::experiment::transfer_ablation::compare(
                &reference,
                &ablated,
                variant.as_deref(),
                backbone.as_deref(),
            )?;
            print!("{table}");
            if let Some(out) = out {
                ccl::fsutil::write_atomic(&out, table.as_bytes())?;
            }
        }
        Command::Metrics { matrix, json } => {
            let scores = ccl::eval::matrix_file::MatrixFile::read(&matrix)?.scores();
            if json {
                println!(
                    "{}",
                    serde_json::to_string(&scores).expect("scores serialise")
                );
            } else {
                println!(
                    "mR@1 {:.2}  mIR@1 {:.2}  F {:.2}  tracker F {:.2}",
                    scores.mean_recall_at_1,
                    scores.mir_at_1,
                    scores.forgetting,
                    scores.forgetting_tracker
                );
            }
        }
        Command::Report {
            results,
            no_tsne,
            backend,
        } => {
            let device = BackendKind::resolve(backend)?.device()?;
            let outcome = ccl::experiment::figures::report(&results, &device, !no_tsne)?;
            for f in &outcome.files {
                println!("wrote {}", f.display());
            }
            for m in &outcome.missing_cells {
                eprintln!("missing cell: {m}");
            }
            for m in &outcome.skipped {
                eprintln!("skipped: {m}");
            }
        }
        Command::Index {
            command:
                IndexCommand::Build {
                    checkpoint,
                    protocol,
                    environment,
                    runs,
                    out,
                    backend,
                },
        } => {
            let device = BackendKind::resolve(backend)?.device()?;
            let start = std::time::Instant::now();
            let index = PlaceIndex::build(
                &BuildOptions {
                    checkpoint: &checkpoint,
                    protocol: &protocol,
                    environment: &environment,
                    runs: &runs,
                },
                &device,
            )?;
            index.save(&out)?;
            println!(
                "indexed {} places of `{environment}` in {:.1} s: {}",
                index.header.places.len(),
                start.elapsed().as_secs_f64(),
                out.display()
            );
        }
        Command::Localize {
            index,
            checkpoint,
            scans,
            mcap,
            cloud_topic,
            top,
            json,
            backend,
        } => {
            let device = BackendKind::resolve(backend)?.device()?;
            let localizer = Localizer::new(&index, &checkpoint, &device)?;
            let (mut n, mut prepare_ms, mut descriptor_ms, mut search_ms) = (0usize, 0.0, 0.0, 0.0);
            let mut show = |r: Localized| -> ccl::Result<()> {
                n += 1;
                prepare_ms += r.prepare_ms;
                descriptor_ms += r.descriptor_ms;
                search_ms += r.search_ms;
                if json {
                    println!("{}", serde_json::to_string(&r).expect("answers serialise"));
                } else {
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
                }
                Ok(())
            };
            match mcap {
                Some(bag) => {
                    localizer.localize_bag(&bag, cloud_topic.as_deref(), top, &mut show)?;
                }
                None => {
                    for file in scan_files(&scans)? {
                        let q = localizer.query_file(&file)?;
                        show(localizer.localize(&q, top))?;
                    }
                }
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
        }
        Command::Export {
            command:
                ExportCommand::Mcap {
                    sequence,
                    out,
                    compression,
                    repeat,
                },
        } => {
            let start = std::time::Instant::now();
            let r = export_sequence(&sequence, &out, compression, repeat)?;
            println!(
                "wrote {}: {} scans, {} poses, {:.1} MB in {:.1} s",
                out.display(),
                r.scans,
                r.poses,
                r.bytes as f64 / 1e6,
                start.elapsed().as_secs_f64()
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
        Command::Run {
            experiment,
            preset,
            protocol,
            backend,
            out,
            backbones,
            seeds,
            variants,
        } => {
            let opts = RunOptions {
                backbones,
                seeds,
                variants,
                preset,
                protocol,
                backend: BackendKind::resolve(backend)?,
                out,
                data_root: PathBuf::from("data"),
                progress: true,
            };
            let (dir, _) = ccl::experiment::runner::run(&experiment, &opts)?;
            // The figures too, so a finished run leaves its whole report.
            let device = opts.backend.device()?;
            let report = ccl::experiment::figures::report(&dir, &device, true)?;
            for s in &report.skipped {
                eprintln!("note: {s}");
            }
            print!(
                "{}",
                std::fs::read_to_string(dir.join("table.md")).unwrap_or_default()
            );
            println!("report: {}", dir.join("report.md").display());
        }
        Command::Model { command } => match command {
            ModelCommand::Summary { name } => {
                let entry = ccl::model::backbone(&name)?;
                let device = BackendKind::resolve(None)?.device()?;
                let model = (entry.build)(&device);
                println!(
                    "{}: {} ({} points per cloud)",
                    entry.name, entry.description, entry.points
                );
                print!("{}", ccl::model::summary::table(&model));
            }
            ModelCommand::List => {
                let width = ccl::model::REGISTRY.iter().map(|e| e.name.len()).max();
                for e in ccl::model::REGISTRY {
                    println!("{:<w$} {}", e.name, e.description, w = width.unwrap_or(0));
                }
            }
        },
        Command::Bench {
            backbone,
            backend,
            batch,
            iterations,
            variant,
            unfused,
            profile,
            json,
        } => {
            ccl::model::flex_op::set_fused(!unfused);
            let r = ccl::bench::bench(
                &backbone,
                BackendKind::resolve(backend)?,
                batch,
                iterations,
                &variant,
                profile,
            )?;
            println!(
                "{} on {}: batch {} × {} points: inference {:.1} clouds/s; {} training {:.1} clouds/s ({:.1} of the new environment); peak RSS {:.0} MB",
                r.backbone, r.backend, r.batch, r.points, r.infer_clouds_per_s, r.variant, r.train_clouds_per_s, r.new_clouds_per_s, r.peak_rss_mb
            );
            println!(
                "median batch: inference {:.1} clouds/s, training {:.1} clouds/s (the slowest training batch took {:.2}× the median)",
                r.infer_median_clouds_per_s, r.train_median_clouds_per_s, r.train_slowest_over_median
            );
            if let Some(v) = r.voxels_per_cloud {
                println!(
                    "{v:.0} voxels per cloud: inference {:.0} voxels/s, training {:.0} voxels/s",
                    v * r.infer_clouds_per_s,
                    v * r.train_clouds_per_s
                );
            }
            if let Some(p) = &r.profile {
                print!("{}", p.table());
            }
            if let Some(path) = json {
                ccl::fsutil::write_atomic(
                    &path,
                    (serde_json::to_string_pretty(&r)? + "\n").as_bytes(),
                )?;
            }
        }
        Command::Eval {
            protocol,
            descriptor,
            checkpoint,
            backend,
            json,
            export,
        } => {
            let envs = load(&protocol, LoadParts::TEST)?;
            let result = match (descriptor, checkpoint) {
                (Some(kind), _) => evaluate_environments(&envs, kind),
                (None, Some(ckpt)) => {
                    let device = BackendKind::resolve(backend)?.device()?;
                    evaluate_checkpoint(&envs, &ckpt, &device)?
                }
                (None, None) => unreachable!("clap requires one of them"),
            };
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
    ccl::allocator::keep_freed_memory();
    ccl::backend::gemm_on_calling_threads();
    let cli = Cli::parse();
    match ccl::backend::run_on_pool(|| run(cli)) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            let causes: Vec<String> = e.chain().map(|c| c.to_string()).collect();
            eprintln!("error: {}", causes.join(": "));
            std::process::ExitCode::FAILURE
        }
    }
}

/// Tensors of hundreds of megabytes are allocated and freed at a high rate; see
/// [`ccl::allocator`].
#[global_allocator]
static ALLOCATOR: ccl::allocator::MiMalloc = ccl::allocator::MiMalloc;
