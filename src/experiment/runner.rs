//! `ccl run`: every (variant, backbone, seed) cell through the continual protocol, step by
//! step, with a checkpoint and a recall row after each step, resumable from the last finished
//! step of every cell.

use super::calibration;
use super::cell::{cell_name, CellResult, UNTRAINED};
use super::config::{Experiment, Variant};
use super::report::write_reports;
use super::shard::Shard;
use crate::backend::BackendKind;
use crate::data::environment::{load_all, Environment, HeldOut, LoadParts};
use crate::data::protocol::Protocol;
use crate::error::{Error, IoContext, Result};
use crate::eval::learned::evaluate_held_out;
use crate::eval::metrics::JOINT;
use crate::fsutil::{write_atomic, FolderLock};
use crate::learn::learner::{init_backbone, ContinualLearner, TrainLog};
use crate::learn::memory::MemoryBank;
use crate::learn::strategy::Memory;
use crate::learn::stream::Stream;
use crate::model::encoder::Encoder;
use crate::model::{backbone, checkpoint, weights};
use crate::sim::{generate, GenerateOptions, Preset};
use burn::module::Module;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// How to run an experiment file.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Use this synthetic preset instead of the experiment's benchmark …
    pub preset: Option<Preset>,
    /// … or this protocol file.
    pub protocol: Option<PathBuf>,
    pub backend: BackendKind,
    /// Output folder (default [`default_out`]).
    pub out: Option<PathBuf>,
    /// Where presets are generated (default `data`).
    pub data_root: PathBuf,
    pub progress: bool,
    /// Run only these of the experiment's backbones (all when empty).
    pub backbones: Vec<String>,
    /// Run only these of the experiment's seeds (all when empty).
    pub seeds: Vec<u64>,
    /// Run only these of the experiment's variants, by their names in the file (all when
    /// empty; a sweep's variant at every grid point).
    pub variants: Vec<String>,
    /// Train only this part of the selected cells; the others are left to other processes.
    pub shard: Option<Shard>,
    /// Also write each trained step's backbone as safetensors beside its checkpoint
    /// (`stepK.safetensors`, PyTorch's names and layouts).
    pub safetensors: bool,
}

/// Where user runs go unless told otherwise: `runs/`, never over the committed references.
pub const RUNS: &str = "runs";

/// The committed reference results.
pub const RESULTS: &str = "results";

/// An experiment's place below `runs/` and `results/`: its file's path below `experiments/`
/// without the extension (`experiments/sweeps/minkloc3d-small.toml` → `sweeps/minkloc3d-small`),
/// or its name for a file elsewhere.
pub fn experiment_place(experiment: &Path, exp: &Experiment) -> PathBuf {
    cwd_relative(experiment)
        .strip_prefix("experiments")
        .ok()
        .map(|p| p.with_extension(""))
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or_else(|| PathBuf::from(&exp.name))
}

/// The folder `ccl run` writes without `--out`: `runs/<place>`.
pub fn default_out(experiment: &Path, exp: &Experiment) -> PathBuf {
    Path::new(RUNS).join(experiment_place(experiment, exp))
}

/// The committed reference results of an experiment: `results/<place>`.
pub fn reference_folder(experiment: &Path, exp: &Experiment) -> PathBuf {
    Path::new(RESULTS).join(experiment_place(experiment, exp))
}

/// The recall row written after each finished step of a cell.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StepRecord {
    pub step: usize,
    pub environment: String,
    pub recall_at_1: Vec<f64>,
    pub recall_at_1_percent: Vec<Option<f64>>,
    pub train_seconds: f64,
    pub clouds_per_second: f64,
    pub final_loss: f64,
    /// Pairs the memory bank holds per environment after this step (empty without memory).
    #[serde(default)]
    pub memory: Vec<usize>,
    /// Seconds the memory policy took after training (the greedy ones describe clouds).
    #[serde(default, skip_serializing_if = "is_instant")]
    pub memory_seconds: f64,
}

/// Memory refreshes that describe nothing take well under a millisecond; not worth a field.
fn is_instant(s: &f64) -> bool {
    *s < 1e-3
}

/// Resolves the protocol an experiment runs on, generating a preset's benchmark when missing.
pub fn resolve_protocol(exp: &Experiment, opts: &RunOptions) -> Result<PathBuf> {
    if let Some(p) = &opts.protocol {
        return Ok(p.clone());
    }
    if let Some(preset) = opts.preset.or(if exp.protocol.is_none() {
        exp.preset
    } else {
        None
    }) {
        let name = preset.name();
        let dir = opts.data_root.join(name);
        let path = dir.join("protocol.toml");
        let options = GenerateOptions {
            preset,
            out: dir.clone(),
            seed: 1,
            points: 4096,
            progress: opts.progress,
            realism: crate::sim::Realism::full(),
        };
        // A preset's folder is a cache: made when missing, remade when an older generator made
        // it, by one process at a time (shards starting together wait for the first).
        let _turn = FolderLock::acquire(&opts.data_root)?;
        let current = Protocol::load(&path)
            .ok()
            .is_some_and(|p| p.benchmark.as_ref() == Some(&options.identity()));
        if !current {
            if path.is_file() {
                eprintln!(
                    "{} was made by another generator version; regenerating it",
                    dir.display()
                );
            }
            eprintln!("generating the {name} benchmark under {}", dir.display());
            generate(&options)?;
        }
        return Ok(path);
    }
    Ok(exp.protocol.clone().expect("validated: protocol or preset"))
}

struct Log(PathBuf);

impl Log {
    fn line(&self, text: &str) {
        println!("{text}");
        if let Ok(mut f) = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.0)
        {
            let _ = writeln!(f, "{text}");
        }
    }
}

/// Refuses the first value of `--<flag>` that is not one of the experiment's (`listed` is how
/// the error names the experiment's values).
fn only_known<T: PartialEq + std::fmt::Display>(
    experiment: &Path,
    flag: &str,
    asked: &[T],
    known: &[T],
    listed: String,
) -> Result<()> {
    match asked.iter().find(|a| !known.contains(a)) {
        Some(a) => Err(Error::config(
            experiment,
            format!("--{flag} {a}: not one of the experiment's {flag}s ({listed})"),
        )),
        None => Ok(()),
    }
}

/// Runs (or resumes) an experiment; returns its output folder and cells.
pub fn run(experiment: &Path, opts: &RunOptions) -> Result<(PathBuf, Vec<CellResult>)> {
    let exp = Experiment::load(experiment)?;
    let all_backbones = exp.all_backbones();
    let variant_names: Vec<String> = exp.variants.iter().map(|v| v.name.clone()).collect();
    only_known(
        experiment,
        "backbone",
        &opts.backbones,
        &all_backbones,
        all_backbones.join(", "),
    )?;
    only_known(
        experiment,
        "seed",
        &opts.seeds,
        &exp.seeds,
        format!("{:?}", exp.seeds),
    )?;
    only_known(
        experiment,
        "variant",
        &opts.variants,
        &variant_names,
        variant_names.join(", "),
    )?;
    // Cells left out by --backbone / --seed / --variant are not trained; their finished cells
    // still count. Without --backbone, the optional (slow) backbones are not trained either.
    let selected = |variant: &Variant, b: &str, seed: u64| {
        let named = if opts.backbones.is_empty() {
            exp.backbones.iter().any(|s| s == b)
        } else {
            opts.backbones.iter().any(|s| s == b)
        };
        named
            && (opts.seeds.is_empty() || opts.seeds.contains(&seed))
            && (opts.variants.is_empty() || opts.variants.iter().any(|v| v == variant.file_name()))
    };
    let protocol_path = resolve_protocol(&exp, opts)?;
    let protocol = Protocol::load(&protocol_path)?;
    let out = opts
        .out
        .clone()
        .unwrap_or_else(|| default_out(experiment, &exp));
    std::fs::create_dir_all(&out).at(&out)?;
    let benchmark = benchmark_label(&protocol);
    check_benchmark(&out, &benchmark)?;
    let resolved = resolved_config(&exp, &protocol_path, opts.backend);
    let config_path = out.join("config.toml");
    if config_path.is_file() {
        let previous = std::fs::read_to_string(&config_path).at(&config_path)?;
        if !same_settings(&previous, &resolved) {
            return Err(Error::config(
                &config_path,
                "the experiment, its benchmark or the backend changed since these results were made; \
                 use another --out or remove the folder to start over",
            ));
        }
    }
    write_atomic(&config_path, resolved.as_bytes())?;
    let log = Log(out.join("log.txt"));
    let device = opts.backend.device()?;
    let train_device = device.clone().autodiff();
    let start = Instant::now();
    // A sweep never loads the test sets: its cells are scored on the validation split.
    let split = if exp.scores_validation() {
        HeldOut::Validation
    } else {
        HeldOut::Test
    };
    let parts = match split {
        HeldOut::Validation => LoadParts::VALIDATION,
        HeldOut::Test => LoadParts::ALL,
    };
    let envs = load_all(&protocol, parts)?;
    for e in &envs {
        for w in e.warnings.lines(&e.spec.name) {
            log.line(&w);
        }
    }
    let stream = Stream::new(&envs);
    log.line(&format!(
        "experiment {} on {} ({} environments), backend {}",
        exp.name,
        protocol_path.display(),
        envs.len(),
        opts.backend.name()
    ));
    let fingerprint_protocol = cwd_relative(&protocol_path);
    // A transfer matrix trains each cell on one environment alone, and has an untrained row.
    let trained_on: Vec<Option<String>> = if exp.transfer {
        std::iter::once(UNTRAINED.to_string())
            .chain(envs.iter().map(|e| e.spec.name.clone()))
            .map(Some)
            .collect()
    } else {
        vec![None]
    };
    let variants = exp.cell_variants();
    let mut grid = vec![];
    for variant in &variants {
        for name in &all_backbones {
            let training = exp.training_for(variant, name);
            for &seed in &exp.seeds {
                for on in &trained_on {
                    let input = FingerprintInput {
                        exp: &exp,
                        variant,
                        training: &training,
                        backbone: name,
                        seed,
                        trained_on: on.as_deref(),
                        protocol: &fingerprint_protocol,
                        benchmark: &benchmark,
                        split,
                        backend: opts.backend,
                    };
                    let cell = cell_name(&variant.name, name, seed, on.as_deref());
                    let in_shard = opts.shard.is_none_or(|s| s.holds(&cell));
                    let ctx = CellContext {
                        exp: &exp,
                        variant,
                        backbone: name,
                        seed,
                        trained_on: on.clone(),
                        envs: &envs,
                        split,
                        stream: &stream,
                        device: &device,
                        train_device: &train_device,
                        dir: out.join("cells").join(&cell),
                        log: &log,
                        progress: opts.progress,
                        safetensors: opts.safetensors,
                        training: training.clone(),
                        fingerprint: cell_fingerprint(&input),
                        first_step: first_step_fingerprint(&input, &envs[0].spec.name),
                    };
                    grid.push((selected(variant, name, seed) && in_shard, ctx));
                }
            }
        }
    }
    if let Some(shard) = opts.shard {
        let mine = grid.iter().filter(|(selected, _)| *selected).count();
        log.line(&format!("shard {shard}: {mine} of the selected cells"));
    }
    // The reports hold every finished cell in the folder, rescanned after each cell: a run
    // stopped part-way leaves a table of everything finished, and of shards training into one
    // folder, whichever finishes last writes the whole table.
    for (selected, ctx) in &grid {
        if *selected {
            run_cell(ctx)?;
            if exp.calibration {
                calibrate_cell(ctx)?;
            }
            write_folder_reports(&out, &exp, &benchmark, &grid)?;
        }
    }
    let cells = write_folder_reports(&out, &exp, &benchmark, &grid)?;
    log.line(&format!(
        "finished in {:.1} s; results in {}",
        start.elapsed().as_secs_f64(),
        out.display()
    ));
    Ok((out, cells))
}

/// Writes the reports of every finished cell of the grid, under the folder's lock so that
/// processes sharing the folder take turns; the cells written.
fn write_folder_reports(
    out: &Path,
    exp: &Experiment,
    benchmark: &str,
    grid: &[(bool, CellContext)],
) -> Result<Vec<CellResult>> {
    let _turn = FolderLock::acquire(out)?;
    let cells: Vec<CellResult> = grid.iter().filter_map(|(_, c)| finished_cell(c)).collect();
    write_reports(out, exp, benchmark, &cells)?;
    Ok(cells)
}

/// A calibration cell's rows, computed from its checkpoints once it has finished and kept in
/// the cell folder (committed results carry the rows, not the checkpoints).
fn calibrate_cell(c: &CellContext) -> Result<()> {
    if calibration::load(&c.dir)?.is_some() {
        return Ok(());
    }
    let steps = cell_steps(c).len();
    if let Some(k) = (0..steps).find(|&k| !step_files(&c.dir, k).checkpoint.is_file()) {
        return Err(Error::config(
            c.dir.join("cell.toml"),
            format!(
                "no checkpoint of step {} to calibrate (copied without its checkpoints?); remove the cell folder to train it again",
                k + 1
            ),
        ));
    }
    let label = format!("{} / {} / seed {}", c.variant.name, c.backbone, c.seed);
    let start = Instant::now();
    let rows = calibration::Calibrate {
        envs: c.envs,
        entry: backbone(c.backbone)?,
        seed: c.seed,
        batch: 2 * c.training.pairs_per_batch,
        eval_batch: c.exp.eval_batch,
        device: c.device,
        train_device: c.train_device,
    }
    .rows(steps, &|k| load_encoder(c, k))?;
    calibration::save(&c.dir, &rows)?;
    c.log.line(&format!(
        "{label}: calibrated in {:.1} s",
        start.elapsed().as_secs_f64()
    ));
    Ok(())
}

/// Whether two resolved configurations agree on everything but their backbones and seeds:
/// adding a backbone or a seed extends a results folder (every cell checks its own settings).
fn same_settings(previous: &str, resolved: &str) -> bool {
    let settings = |text: &str| {
        let mut table: toml::Table = toml::from_str(text).ok()?;
        table.remove("backbones");
        table.remove("seeds");
        super::config::migrate_variant_overrides(&mut table);
        Some(table)
    };
    settings(previous).is_some_and(|p| Some(p) == settings(resolved))
}

fn resolved_config(exp: &Experiment, protocol: &Path, backend: BackendKind) -> String {
    let mut e = exp.clone();
    e.preset = None;
    e.protocol = Some(protocol.to_path_buf());
    format!(
        "# Resolved configuration of this results folder; a rerun must match it to resume.\nbackend = \"{}\"\n\n{}",
        backend.name(),
        toml::to_string_pretty(&e).expect("experiment serialises")
    )
}

/// The benchmark a protocol names: the generator's identity, or for data of one's own the
/// protocol's name.
pub fn benchmark_label(protocol: &Protocol) -> String {
    match &protocol.benchmark {
        Some(id) => id.to_string(),
        None => format!("protocol `{}`", protocol.name),
    }
}

/// Refuses to add cells made on `benchmark` to a results folder made on another.
fn check_benchmark(out: &Path, benchmark: &str) -> Result<()> {
    let path = out.join("results.json");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(());
    };
    let json: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| Error::format(&path, e.to_string()))?;
    let previous = json.get("benchmark").and_then(|b| b.as_str());
    match previous {
        Some(b) if b == benchmark => Ok(()),
        _ => Err(Error::config(
            &path,
            format!(
                "these results were made on benchmark {}, the experiment now runs on {benchmark}; \
                 results of different benchmarks never share a folder: use another --out, or move this one away",
                previous.map_or("(unrecorded, an older version)".to_string(), |b| b.to_string())
            ),
        )),
    }
}

struct CellContext<'a> {
    exp: &'a Experiment,
    variant: &'a Variant,
    backbone: &'a str,
    seed: u64,
    /// In a transfer matrix: the one environment this cell trains on, or `UNTRAINED`.
    trained_on: Option<String>,
    envs: &'a [Environment],
    /// What the cell is scored on: the test sets, or (a sweep) the validation split.
    split: HeldOut,
    /// The environments in order, with their training tuples.
    stream: &'a Stream<'a>,
    device: &'a Device,
    train_device: &'a Device,
    dir: PathBuf,
    log: &'a Log,
    progress: bool,
    safetensors: bool,
    /// The experiment's training settings with the variant's overrides.
    training: crate::learn::config::TrainingConfig,
    /// Everything that determines the cell's numbers (not its name), as `cell.toml`.
    fingerprint: String,
    /// Everything that determines its first step, as `first-step.toml` (none for a cell whose
    /// first step trains nothing or everything at once).
    first_step: Option<String>,
}

/// Everything a cell's numbers depend on.
#[derive(Clone, Copy)]
struct FingerprintInput<'a> {
    exp: &'a Experiment,
    variant: &'a Variant,
    training: &'a crate::learn::config::TrainingConfig,
    backbone: &'a str,
    seed: u64,
    trained_on: Option<&'a str>,
    protocol: &'a Path,
    benchmark: &'a str,
    split: HeldOut,
    backend: BackendKind,
}

/// The settings a cell's results depend on, as TOML: two cells with the same fingerprint
/// compute the same numbers, whatever their variant is called.
fn cell_fingerprint(f: &FingerprintInput) -> String {
    #[derive(Serialize)]
    struct Fingerprint<'a> {
        protocol: &'a Path,
        benchmark: &'a str,
        backend: &'a str,
        backbone: &'a str,
        seed: u64,
        eval_batch: usize,
        #[serde(skip_serializing_if = "Option::is_none")]
        trained_on: Option<&'a str>,
        #[serde(skip_serializing_if = "Option::is_none")]
        scored_on: Option<&'a str>,
        #[serde(skip_serializing_if = "Option::is_none")]
        variant: Option<&'a Variant>,
        #[serde(skip_serializing_if = "Option::is_none")]
        training: Option<&'a crate::learn::config::TrainingConfig>,
    }
    // `steps` is not part of it: the first k steps of a cell do not depend on how many follow,
    // so a shorter run reuses a longer one's rows. An untrained network depends on nothing but
    // its backbone and seed.
    let mut anonymous = f.variant.without_overrides();
    anonymous.name = String::new();
    anonymous.description = String::new();
    let trains = f.trained_on != Some(UNTRAINED);
    toml::to_string_pretty(&Fingerprint {
        protocol: f.protocol,
        benchmark: f.benchmark,
        backend: f.backend.name(),
        backbone: f.backbone,
        seed: f.seed,
        eval_batch: f.exp.eval_batch,
        trained_on: f.trained_on,
        scored_on: (f.split == HeldOut::Validation).then_some("validation"),
        variant: trains.then_some(&anonymous),
        training: trains.then_some(f.training),
    })
    .expect("fingerprint serialises")
}

/// The settings a cell's first step depends on, as TOML: its fingerprint with the variant
/// and training settings as a first step reads them ([`Variant::first_step`],
/// [`TrainingConfig::first_step`]) and the environment it trains on. Cells that differ only
/// in what acts from the second step on (memory, distillation, prompt, continual rates)
/// share it. `None` for an untrained row and for joint training.
///
/// [`TrainingConfig::first_step`]: crate::learn::config::TrainingConfig::first_step
fn first_step_fingerprint(f: &FingerprintInput, first_environment: &str) -> Option<String> {
    if f.trained_on == Some(UNTRAINED) || f.variant.joint {
        return None;
    }
    let variant = f.variant.first_step();
    let training = f.training.first_step(f.variant.objective);
    Some(cell_fingerprint(&FingerprintInput {
        variant: &variant,
        training: &training,
        trained_on: Some(f.trained_on.unwrap_or(first_environment)),
        ..*f
    }))
}

/// A protocol path relative to the working directory where it lies below it, so that a clone
/// elsewhere recognises the committed cells' fingerprints.
fn cwd_relative(protocol: &Path) -> PathBuf {
    let protocol = std::fs::canonicalize(protocol).unwrap_or_else(|_| protocol.to_path_buf());
    std::env::current_dir()
        .and_then(std::fs::canonicalize)
        .ok()
        .and_then(|cwd| protocol.strip_prefix(cwd).ok().map(Path::to_path_buf))
        .unwrap_or(protocol)
}

/// Finished steps in a cell folder of `total` steps: all of them when every row exists
/// (a finished cell needs no checkpoints), otherwise those with both row and checkpoint.
fn finished_steps(dir: &Path, total: usize) -> usize {
    if (0..total).all(|k| step_files(dir, k).row.is_file()) {
        return total;
    }
    (0..total)
        .take_while(|&k| {
            let f = step_files(dir, k);
            f.checkpoint.is_file() && f.row.is_file()
        })
        .count()
}

/// The other cell folders of every results folder beside `c`'s (same parent), its own included.
fn other_cells(c: &CellContext) -> Vec<PathBuf> {
    let Some(results_root) = c.dir.parent().and_then(Path::parent).and_then(Path::parent) else {
        return vec![];
    };
    let Ok(experiments) = std::fs::read_dir(results_root) else {
        return vec![];
    };
    experiments
        .flatten()
        .filter_map(|e| std::fs::read_dir(e.path().join("cells")).ok())
        .flat_map(|cells| cells.flatten().map(|cell| cell.path()))
        .filter(|dir| *dir != c.dir)
        .collect()
}

/// A cell of a sibling results folder (same parent) with the same fingerprint and more
/// finished steps than `c`'s, if any.
fn reusable_cell(c: &CellContext, total: usize) -> Option<PathBuf> {
    let own = finished_steps(&c.dir, total);
    // A calibration needs the checkpoints of every step, or rows already computed from them.
    let calibrates = |dir: &Path| {
        calibration::load(dir).ok().flatten().is_some()
            || (0..total).all(|k| step_files(dir, k).checkpoint.is_file())
    };
    other_cells(c)
        .into_iter()
        .filter(|dir| has_fingerprint(dir, &c.fingerprint))
        .filter(|dir| !c.exp.calibration || calibrates(dir))
        .map(|dir| (finished_steps(&dir, total), dir))
        .filter(|(steps, _)| *steps > own)
        .max_by_key(|(steps, _)| *steps)
        .map(|(_, dir)| dir)
}

/// A cell whose first step has `c`'s settings and is finished, checkpoint included.
fn first_step_source(c: &CellContext) -> Option<PathBuf> {
    let first_step = c.first_step.as_ref()?;
    other_cells(c).into_iter().find(|dir| {
        let files = step_files(dir, 0);
        std::fs::read_to_string(dir.join(FIRST_STEP)).is_ok_and(|f| f == *first_step)
            && files.checkpoint.is_file()
            && files.row.is_file()
    })
}

/// Where a cell folder keeps its first step's fingerprint.
const FIRST_STEP: &str = "first-step.toml";

/// Takes step 0 from `from`, whose first step has `c`'s settings: its checkpoint, head and
/// recall row. The memory it leaves behind is `c`'s own policy's, filled from that checkpoint
/// as if `c` had trained it.
fn share_first_step(c: &CellContext, from: &Path) -> Result<()> {
    let (source, own) = (step_files(from, 0), step_files(&c.dir, 0));
    for (a, b) in [
        (&source.checkpoint, &own.checkpoint),
        (&source.meta, &own.meta),
        (&source.head, &own.head),
    ] {
        if a.is_file() {
            std::fs::copy(a, b).at(b)?;
        }
    }
    let mut record = read_record(&source.row)?;
    let mut memory = MemoryBank::new(c.training.memory.pairs);
    let model = load_encoder(c, 0)?.valid();
    record.memory_seconds = refresh_memory(c, 0, &model, &mut memory)?;
    record.memory = memory.composition();
    // The row last: until it exists, step 0 counts as unfinished.
    write_record(&own.row, &record)
}

/// Copies the step files of `from` into `to`.
fn copy_cell(from: &Path, to: &Path) -> Result<()> {
    for entry in std::fs::read_dir(from).at(from)?.flatten() {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.starts_with("step") || name.starts_with("row") || name == calibration::FILE {
            let target = to.join(entry.file_name());
            std::fs::copy(entry.path(), &target).at(&target)?;
        }
    }
    Ok(())
}

/// The files of a cell's step `k`: checkpoint and its sidecar, projection head, prompt, memory
/// bank, recall row.
pub struct StepFiles {
    pub checkpoint: PathBuf,
    /// The checkpoint's sidecar.
    pub meta: PathBuf,
    pub head: PathBuf,
    pub prompt: PathBuf,
    pub memory: PathBuf,
    pub row: PathBuf,
}

pub fn step_files(dir: &Path, k: usize) -> StepFiles {
    let checkpoint = dir.join(format!("step{k}.bpk"));
    StepFiles {
        prompt: checkpoint::prompt_path(&checkpoint),
        meta: checkpoint::meta_path(&checkpoint),
        checkpoint,
        head: dir.join(format!("step{k}.head.bpk")),
        memory: dir.join(format!("step{k}.memory.json")),
        row: dir.join(format!("row{k}.json")),
    }
}

/// A step's recall row, as written after the step.
pub fn read_record(path: &Path) -> Result<StepRecord> {
    let text = std::fs::read_to_string(path).at(path)?;
    serde_json::from_str(&text).map_err(|e| Error::format(path, e.to_string()))
}

fn write_record(path: &Path, record: &StepRecord) -> Result<()> {
    write_atomic(
        path,
        serde_json::to_string_pretty(record).unwrap().as_bytes(),
    )
}

/// Refreshes `memory` with environment `k` by the cell's policy (nothing without a memory)
/// and saves it with step `k`'s files; the seconds it took. `memory` is then what a resumed
/// run reads back, to the last bit of the greedy scores.
fn refresh_memory(
    c: &CellContext,
    k: usize,
    model: &Encoder,
    memory: &mut MemoryBank,
) -> Result<f64> {
    if c.variant.strategy().memory == Memory::None {
        return Ok(0.0);
    }
    let seconds = c.stream.refresh_memory(
        k,
        model,
        backbone(c.backbone)?.points,
        c.exp.eval_batch,
        c.device,
        &c.training.memory,
        c.seed,
        memory,
    );
    let path = step_files(&c.dir, k).memory;
    memory.save(&path)?;
    *memory = MemoryBank::load(&path)?;
    Ok(seconds)
}

/// The encoder as saved after step `k` (backbone, and head and prompt when it has them).
fn load_encoder(c: &CellContext, k: usize) -> Result<Encoder> {
    let files = step_files(&c.dir, k);
    let mut encoder =
        checkpoint::load_encoder(&files.checkpoint, &files.head, c.backbone, c.train_device)?;
    encoder.prompt = encoder
        .prompt
        .map(|p| p.with_dropout(c.training.prompt.dropout()));
    Ok(encoder)
}

/// The steps of a cell: the protocol's environments, one joint step, or in a transfer matrix
/// the one environment it trains on (no training at all for the untrained row).
fn cell_steps(c: &CellContext) -> Vec<String> {
    if let Some(on) = &c.trained_on {
        vec![on.clone()]
    } else if c.variant.strategy().joint {
        vec![JOINT.into()]
    } else {
        let n = c.exp.steps.unwrap_or(c.envs.len());
        c.envs.iter().take(n).map(|e| e.spec.name.clone()).collect()
    }
}

/// A cell's result if it is finished with the current settings, without training.
fn finished_cell(c: &CellContext) -> Option<CellResult> {
    let steps = cell_steps(c);
    if !has_fingerprint(&c.dir, &c.fingerprint) {
        return None;
    }
    let records = finished_records(&c.dir, steps.len()).ok()?;
    (records.len() == steps.len()).then(|| cell_result(c, steps, &records))
}

/// Whether the cell folder `dir` was computed with the settings `fingerprint`.
fn has_fingerprint(dir: &Path, fingerprint: &str) -> bool {
    std::fs::read_to_string(dir.join("cell.toml")).is_ok_and(|f| f == fingerprint)
}

/// The recall rows of the finished steps of a cell folder of `total` steps.
fn finished_records(dir: &Path, total: usize) -> Result<Vec<StepRecord>> {
    (0..finished_steps(dir, total))
        .map(|k| read_record(&step_files(dir, k).row))
        .collect()
}

fn run_cell(c: &CellContext) -> Result<CellResult> {
    let entry = backbone(c.backbone)?;
    let strategy = c.variant.strategy();
    std::fs::create_dir_all(&c.dir).at(&c.dir)?;
    let fingerprint_path = c.dir.join("cell.toml");
    match std::fs::read_to_string(&fingerprint_path) {
        Ok(f) if f != c.fingerprint => {
            return Err(Error::config(
                &fingerprint_path,
                "this cell was computed with other settings; remove the folder to start it over",
            ))
        }
        Ok(_) => {}
        Err(_) => write_atomic(&fingerprint_path, c.fingerprint.as_bytes())?,
    }
    if let Some(first_step) = &c.first_step {
        write_atomic(&c.dir.join(FIRST_STEP), first_step.as_bytes())?;
    }
    let steps = cell_steps(c);
    let label = format!("{} / {} / seed {}", c.variant.name, c.backbone, c.seed);
    if let Some(from) = reusable_cell(c, steps.len()) {
        c.log.line(&format!(
            "{label}: same settings as {}; copying its finished steps",
            from.display()
        ));
        copy_cell(&from, &c.dir)?;
    } else if finished_steps(&c.dir, steps.len()) == 0 {
        if let Some(from) = first_step_source(c) {
            c.log.line(&format!(
                "{label}: step 1 ({}) has the settings of {}'s first step; copying its checkpoint and recall row",
                steps[0],
                from.display()
            ));
            share_first_step(c, &from)?;
        }
    }
    let mut records = finished_records(&c.dir, steps.len())?;
    if records.len() == steps.len() {
        return Ok(cell_result(c, steps, &records));
    }
    let (student, mut memory) = match records.len() {
        0 => {
            let backbone = init_backbone(entry, c.train_device, c.seed);
            (
                Encoder::new(backbone, c.variant.projector, c.train_device),
                MemoryBank::new(c.training.memory.pairs),
            )
        }
        k => {
            c.log.line(&format!("{label}: resuming after step {k}"));
            let memory = match strategy.memory {
                Memory::None => MemoryBank::new(c.training.memory.pairs),
                _ => MemoryBank::load(&step_files(&c.dir, k - 1).memory)?,
            };
            (load_encoder(c, k - 1)?, memory)
        }
    };
    let mut learner = ContinualLearner::new(
        student,
        strategy,
        c.training.clone(),
        entry.points,
        c.train_device,
    );
    for (k, step_name) in steps.iter().enumerate().skip(records.len()) {
        let set = if strategy.joint {
            c.stream.joint()
        } else if let Some(on) = &c.trained_on {
            // One environment alone, as if it came first.
            let e = c.envs.iter().position(|e| &e.spec.name == on);
            c.stream.training_set(e.unwrap_or(0), &memory)
        } else {
            c.stream.training_set(k, &memory)
        };
        let train_log = if c.trained_on.as_deref() == Some(UNTRAINED) {
            TrainLog::default()
        } else {
            learner.train_step(&set, k, c.seed, c.progress)?
        };
        let files = step_files(&c.dir, k);
        if let Some(head) = &learner.student.head {
            checkpoint::save_module(head, &files.head)?;
        }
        if let Some(prompt) = &learner.student.prompt {
            checkpoint::save_module(prompt, &files.prompt)?;
        }
        checkpoint::save(&learner.student.backbone, c.backbone, &files.checkpoint)?;
        if c.safetensors {
            let file = files.checkpoint.with_extension("safetensors");
            weights::export_safetensors(&learner.student.backbone, c.backbone, &file)?;
        }
        // Continue from the saved checkpoint, so an interrupted and resumed run is identical.
        learner.student = load_encoder(c, k)?;
        let model = learner.student.valid();
        let memory_seconds = refresh_memory(c, k, &model, &mut memory)?;
        let recalls = evaluate_held_out(
            &model,
            entry.points,
            c.envs,
            c.split,
            c.exp.eval_batch,
            c.device,
        )
        .recalls;
        let record = StepRecord {
            step: k,
            environment: step_name.clone(),
            recall_at_1: recalls.iter().map(|r| r.recall_at_1).collect(),
            recall_at_1_percent: recalls.iter().map(|r| r.recall_at_1_percent).collect(),
            train_seconds: train_log.seconds,
            clouds_per_second: train_log.clouds_per_second(),
            final_loss: train_log.losses.last().copied().unwrap_or(0.0),
            memory: memory.composition(),
            memory_seconds,
        };
        write_record(&files.row, &record)?;
        // What a resumed run will read back, to the last bit.
        let record = read_record(&files.row)?;
        let trained = if train_log.losses.is_empty() {
            "untrained".to_string()
        } else {
            format!(
                "trained in {:.1} s at {:.1} clouds/s, final loss {:.4}",
                record.train_seconds, record.clouds_per_second, record.final_loss
            )
        };
        let recalls: Vec<String> = record
            .recall_at_1
            .iter()
            .map(|v| format!("{v:.1}"))
            .collect();
        c.log.line(&format!(
            "{label}: step {} ({step_name}) {trained}; R@1 {}",
            k + 1,
            recalls.join(" ")
        ));
        records.push(record);
    }
    Ok(cell_result(c, steps, &records))
}

fn cell_result(c: &CellContext, steps: Vec<String>, records: &[StepRecord]) -> CellResult {
    let matrix: Vec<Vec<f64>> = records.iter().map(|r| r.recall_at_1.clone()).collect();
    let mut cell = CellResult {
        variant: c.variant.name.clone(),
        backbone: c.backbone.to_string(),
        seed: c.seed,
        trained_on: c.trained_on.clone(),
        environments: c.envs.iter().map(|e| e.spec.name.clone()).collect(),
        steps,
        mean_recall_at_1: 0.0,
        mir_at_1: 0.0,
        forgetting: 0.0,
        forgetting_tracker: 0.0,
        recall_at_1_percent: records
            .iter()
            .map(|r| r.recall_at_1_percent.clone())
            .collect(),
        recall_matrix: matrix,
        memory: records.iter().map(|r| r.memory.clone()).collect(),
        train_seconds: records.iter().map(|r| r.train_seconds).sum(),
        calibration: calibration::load(&c.dir).ok().flatten().unwrap_or_default(),
    };
    cell.rescore();
    cell
}
