//! `ccl adapt`: a robot's recording of a new site becomes one more continual step of a
//! deployed model. The bag goes through the same ingest as `ccl ingest mcap` (streamed to disk,
//! so memory holds the step's training set and no more of the bag); the bundle's memory stands
//! in for the old sites' data; the step trains with the bundle's method, refreshes the memory
//! and writes a new bundle with the new site's place index. The recall of every site before and
//! after the step is the evidence that the old places were kept.

use super::bundle::{self, Bundle, Evidence, HistoryRow, Manifest, SiteRecall};
use super::remembered::{site_environment, Remembered, Site};
use crate::data::environment::{Environment, HeldOut, LoadParts, ScanSet};
use crate::data::protocol::Protocol;
use crate::error::{Error, IoContext, Result};
use crate::eval::learned::evaluate_held_out;
use crate::experiment::config::Variant;
use crate::fsutil::{hidden_sibling, RemovedOnDrop};
use crate::learn::learner::ContinualLearner;
use crate::learn::strategy::{Memory, METHODS};
use crate::learn::stream::Stream;
use crate::localize::{BuildOptions, PlaceIndex};
use crate::model::backbone;
use crate::model::encoder::Encoder;
use crate::ros::{ingest, IngestOptions, Streams};
use burn::module::Module;
use burn::tensor::Device;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What to adapt, with what, and where to.
#[derive(Clone, Debug, Default)]
pub struct AdaptOptions {
    pub bundle: PathBuf,
    /// The new site's training drive.
    pub bag: PathBuf,
    /// Other drives of the new site, its test set, scored before and after the step.
    pub test_bags: Vec<PathBuf>,
    /// The new site's name (default: the bag's file stem).
    pub site: Option<String>,
    /// Train with this method of `ccl bench --method` instead of the bundle's.
    pub method: Option<String>,
    /// Refuse a bundle of another backbone.
    pub backbone: Option<String>,
    /// The old sites' protocol, for their test splits (default: the one the manifest names).
    pub protocol: Option<PathBuf>,
    pub out: PathBuf,
    /// The streams of every drive.
    pub streams: Streams,
    pub progress: bool,
}

/// What an adapt step did.
#[derive(Clone, Debug)]
pub struct AdaptReport {
    pub site: String,
    pub method: String,
    /// Each site's recall with the deployed model, and with the adapted one.
    pub before: Vec<SiteRecall>,
    pub after: Vec<SiteRecall>,
    /// Sites with neither test data nor remembered pairs to score.
    pub unscored: Vec<String>,
    pub training_scans: usize,
    pub train_seconds: f64,
    pub clouds_per_second: f64,
    /// Pairs the memory holds per site afterwards, and its capacity.
    pub memory: Vec<usize>,
    pub capacity: usize,
    pub index: PathBuf,
    pub places: usize,
    pub seconds: f64,
}

impl AdaptReport {
    /// Each site's R@1 before and after the step, and the change, as a Markdown table.
    pub fn table(&self) -> String {
        let mut t = String::from(
            "| site | evidence | R@1 before | R@1 after | change |\n|---|---|---|---|---|\n",
        );
        for a in &self.after {
            let b = self.before.iter().find(|b| b.site == a.site);
            let (before, change) = match b {
                Some(b) => (
                    format!("{:.1}", b.recall_at_1),
                    format!("{:+.1}", a.recall_at_1 - b.recall_at_1),
                ),
                None => ("".into(), "".into()),
            };
            t += &format!(
                "| {} | {} | {before} | {:.1} | {change} |\n",
                a.site,
                a.evidence.label(),
                a.recall_at_1
            );
        }
        t
    }
}

/// The place index of the new site in the new bundle.
pub fn index_file(site: &str) -> String {
    format!("{site}.index")
}

/// The method to train with: `name` of [`METHODS`], or the bundle's own.
fn method(name: Option<&str>, manifest: &Manifest) -> Result<Variant> {
    let Some(name) = name else {
        return Ok(manifest.variant.clone());
    };
    let (_, s) = METHODS.iter().find(|(n, _)| *n == name).ok_or_else(|| {
        let known: Vec<&str> = METHODS.iter().map(|(n, _)| *n).collect();
        Error::Invalid(format!(
            "--method `{name}` is not a method ({})",
            known.join(", ")
        ))
    })?;
    if s.joint {
        return Err(Error::Invalid(
            "--method joint trains every site at once; a deployed model has only its memory of the old ones".into(),
        ));
    }
    Ok(Variant {
        name: name.to_string(),
        description: String::new(),
        objective: s.objective,
        projector: s.projector,
        memory: s.memory,
        distillation: s.distillation,
        joint: false,
        prompt: s.prompt,
        training: None,
        recipe: Default::default(),
    })
}

fn absolute(path: &Path) -> PathBuf {
    std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf())
}

/// Refuses what cannot be adapted before anything is read or written.
fn check_paths(opts: &AdaptOptions) -> Result<()> {
    let (bundle, out) = (absolute(&opts.bundle), absolute(&opts.out));
    if out.starts_with(&bundle) || bundle.starts_with(&out) {
        return Err(Error::Invalid(format!(
            "--out {} would overwrite the bundle {}: a bundle is never modified; pick another folder",
            opts.out.display(),
            opts.bundle.display()
        )));
    }
    if out.file_name().is_none() {
        return Err(Error::Invalid(format!(
            "--out {} names no folder",
            opts.out.display()
        )));
    }
    Ok(())
}

/// Ingests the drives into `dir`, the new site's environment folder, at the bundle's points
/// per cloud; the environment loaded (its training set, and its test set with test drives).
fn ingest_site(opts: &AdaptOptions, dir: &Path, points: usize) -> Result<Environment> {
    let drive = |bag: &Path, test: bool| IngestOptions {
        bag: bag.to_path_buf(),
        out: dir.to_path_buf(),
        sequence: None,
        streams: opts.streams.clone(),
        test,
        after: None,
        progress: opts.progress,
    };
    std::fs::create_dir_all(dir).at(dir)?;
    ingest(&drive(&opts.bag, false))?;
    for test in &opts.test_bags {
        if test.file_stem() == opts.bag.file_stem() {
            return Err(Error::Invalid(format!(
                "--test-mcap {} has the training bag's name; its drive would replace the training drive",
                test.display()
            )));
        }
        ingest(&drive(test, true))?;
    }
    let path = dir.join("protocol.toml");
    let mut protocol = Protocol::load(&path)?;
    protocol.points = points;
    crate::fsutil::write_atomic(&path, protocol.to_toml().as_bytes())?;
    let protocol = Protocol::load(&path)?;
    let parts = LoadParts {
        training: true,
        test: !opts.test_bags.is_empty(),
        validation: false,
    };
    Environment::load(&protocol, &protocol.environments[0], parts)
}

/// The old sites' test data, where `protocol` (if readable) has an environment of that name.
fn held_out(protocol: Option<&Path>, sites: &[Site]) -> Result<Vec<Option<Environment>>> {
    let Some(protocol) = protocol.filter(|p| p.is_file()) else {
        return Ok(vec![None; sites.len()]);
    };
    let protocol = Protocol::load(protocol)?;
    sites
        .iter()
        .map(|site| match protocol.environment(&site.name) {
            Ok(spec) => Environment::load(&protocol, spec, LoadParts::TEST).map(Some),
            Err(_) => Ok(None),
        })
        .collect()
}

/// How each site is scored: its test data, else its remembered pairs.
struct Scoring<'a> {
    sites: &'a [Site],
    held_out: &'a [Option<Environment>],
    remembered: &'a Remembered,
    points: usize,
    batch: usize,
    device: &'a Device,
}

impl Scoring<'_> {
    /// Each site's recall under `model`, and the sites nothing scores.
    fn recalls(&self, model: &Encoder) -> (Vec<SiteRecall>, Vec<String>) {
        let mut recalls = vec![];
        let mut unscored = vec![];
        for (e, site) in self.sites.iter().enumerate() {
            let proxy;
            let (env, evidence) = match self.held_out.get(e).and_then(Option::as_ref) {
                Some(env) => (env, Evidence::Test),
                None if e < self.remembered.scans.len() => {
                    proxy = self.remembered.proxy_test(e, site);
                    (&proxy, Evidence::MemoryProxy)
                }
                None => {
                    unscored.push(site.name.clone());
                    continue;
                }
            };
            if env.test.is_empty() {
                unscored.push(site.name.clone());
                continue;
            }
            let r = evaluate_held_out(
                model,
                self.points,
                std::slice::from_ref(env),
                HeldOut::Test,
                self.batch,
                self.device,
            );
            recalls.push(SiteRecall {
                site: site.name.clone(),
                recall_at_1: r.recalls[0].recall_at_1,
                evidence,
            });
        }
        (recalls, unscored)
    }
}

/// Trains the step and writes the new bundle; on a `device` without autodiff (it adds it).
pub fn adapt(opts: &AdaptOptions, device: &Device) -> Result<AdaptReport> {
    let start = Instant::now();
    check_paths(opts)?;
    let deployed = Bundle::open(&opts.bundle)?;
    let m = &deployed.manifest;
    if let Some(b) = opts.backbone.as_ref().filter(|b| **b != m.backbone) {
        return Err(Error::format(
            deployed.dir.join(bundle::MANIFEST),
            format!("holds a `{}` model, not `{b}`", m.backbone),
        ));
    }
    let variant = method(opts.method.as_deref(), m)?;
    let strategy = variant.strategy();
    let site = match &opts.site {
        Some(s) => s.clone(),
        None => opts
            .bag
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .ok_or_else(|| Error::Invalid(format!("{}: no file name", opts.bag.display())))?,
    };
    if m.sites.iter().any(|s| s.name == site) {
        return Err(Error::Invalid(format!(
            "the bundle already knows a site `{site}`; name the new one with --site"
        )));
    }
    let entry = backbone(&m.backbone)?;
    let remembered = deployed.remembered()?;

    // The folder the bag is ingested into while `out` is made, beside it.
    let scratch = RemovedOnDrop(hidden_sibling(&opts.out, "site"));
    if scratch.0.exists() {
        // An interrupted adapt's ingest: started over.
        std::fs::remove_dir_all(&scratch.0).at(&scratch.0)?;
    }
    let site_dir = scratch.0.join(&site);
    let mut new_env = ingest_site(opts, &site_dir, m.points)?;
    let k = m.sites.len();
    let mut sites = m.sites.clone();
    sites.push(Site::of(&new_env.spec));
    // The new site's test drives are scored only: moved out of what the step trains on.
    let new_test = (!opts.test_bags.is_empty()).then(|| {
        let test = std::mem::take(&mut new_env.test);
        site_environment(&sites[k], ScanSet::default(), test, new_env.eval.clone())
    });
    let mut envs: Vec<Environment> = m
        .sites
        .iter()
        .enumerate()
        .map(|(e, s)| remembered.environment(e, s))
        .collect();
    envs.push(new_env);
    let stream = Stream::new(&envs);
    if stream.tuples[k].positives.iter().all(Vec::is_empty) {
        return Err(Error::format(
            &opts.bag,
            format!(
                "no scan of the drive has another within {} m: shorter than one training pair",
                sites[k].positive_m
            ),
        ));
    }

    let protocol = opts.protocol.clone().or_else(|| m.protocol.clone());
    let mut held = held_out(protocol.as_deref(), &m.sites)?;
    held.push(new_test);
    let scoring = Scoring {
        sites: &sites,
        held_out: &held,
        remembered: &remembered,
        points: entry.points,
        batch: m.eval_batch,
        device,
    };
    let train_device = device.clone().autodiff();
    let mut student = deployed.encoder(variant.projector, &train_device)?;
    student.prompt = student
        .prompt
        .map(|p| p.with_dropout(m.training.prompt.dropout()));
    let (before, _) = scoring.recalls(&student.valid());

    let mut learner = ContinualLearner::new(
        student,
        strategy,
        m.training.clone(),
        entry.points,
        &train_device,
    );
    let mut memory = remembered.bank.clone();
    let log = learner.train_step(&stream.training_set(k, &memory), k, m.seed, opts.progress)?;
    let model = learner.student.valid();
    if strategy.memory != Memory::None {
        stream.refresh_memory(
            k,
            &model,
            entry.points,
            m.eval_batch,
            device,
            &m.training.memory,
            m.seed,
            &mut memory,
        );
    }
    let training: Vec<&ScanSet> = envs.iter().map(|e| &e.training).collect();
    let kept = Remembered::gather(&memory, &training);
    // The old sites are scored after the step on the pairs they were scored on before; the
    // new site, without a test drive, on the pairs it left in the memory.
    let mut proxies = remembered.clone();
    proxies.scans.push(kept.scans[k].clone());
    proxies
        .bank
        .pairs
        .extend(kept.bank.pairs.iter().filter(|p| p.environment == k));
    let (after, unscored) = Scoring {
        remembered: &proxies,
        ..scoring
    }
    .recalls(&model);

    let mut history = m.history.clone();
    history.push(HistoryRow {
        learnt: site.clone(),
        recalls: after.clone(),
        before: before.clone(),
    });
    let manifest = Manifest {
        method: variant.name.clone(),
        variant: variant.clone(),
        sites,
        history,
        files: Default::default(),
        ..m.clone()
    };
    let index_name = index_file(&site);
    let site_protocol = site_dir.join("protocol.toml");
    let mut places = 0;
    bundle::write_into(&opts.out, |dir| {
        bundle::write(dir, manifest, &learner.student, &kept, |dir| {
            let mut index = PlaceIndex::build(
                &BuildOptions {
                    checkpoint: &dir.join(bundle::MODEL),
                    protocol: &site_protocol,
                    environment: &site,
                    runs: &[],
                },
                device,
            )?;
            index.header.checkpoint = opts.out.join(bundle::MODEL);
            places = index.header.places.len();
            index.save(&dir.join(&index_name))?;
            Ok(vec![index_name.clone()])
        })
    })?;
    Ok(AdaptReport {
        site,
        method: variant.name,
        before,
        after,
        unscored,
        training_scans: envs[k].training.len(),
        train_seconds: log.seconds,
        clouds_per_second: log.clouds_per_second(),
        memory: memory.composition(),
        capacity: memory.capacity,
        index: opts.out.join(&index_name),
        places,
        seconds: start.elapsed().as_secs_f64(),
    })
}
