//! Protocol files: which environments a continual run visits, in which order, where their
//! data lives and how each is scored.
//!
//! Every command that reads data takes a `protocol.toml`. The synthetic benchmark writes one; a
//! user points one at real downloads by naming a format and a root per environment.

use super::pnv::{PnvLayout, TestRegion};
use super::preprocess::ScanPreprocessing;
use crate::error::{Error, IoContext, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Storage format of an environment.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// PointNetVLAD benchmark layout (Oxford, in-house): normalised submaps + location CSVs.
    Pnv,
    /// Raw MulRan layout (DCC, Riverside): Ouster scans + `global_pose.csv`.
    Mulran,
}

/// A whole protocol file.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Protocol {
    pub name: String,
    /// Points per cloud after preprocessing.
    #[serde(default = "default_points")]
    pub points: usize,
    /// What generated this benchmark (the synthetic generator writes it; absent for real data).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub benchmark: Option<BenchmarkId>,
    #[serde(rename = "environment")]
    pub environments: Vec<EnvironmentSpec>,
    /// Folder of the protocol file; relative roots are resolved against it.
    #[serde(skip)]
    pub base_dir: PathBuf,
    #[serde(skip)]
    pub path: PathBuf,
}

fn default_points() -> usize {
    4096
}

/// The identity of a generated benchmark: results made on different identities never mix.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BenchmarkId {
    pub generator: String,
    /// The generator's version: any change to what it writes bumps it.
    pub version: u32,
    pub preset: String,
    pub seed: u64,
    pub points: usize,
    /// The generator's realism mechanisms that were switched off, by name.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub without: Vec<String>,
}

impl std::fmt::Display for BenchmarkId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} v{} {} seed {} ({} points",
            self.generator, self.version, self.preset, self.seed, self.points
        )?;
        if !self.without.is_empty() {
            write!(f, ", without {}", self.without.join(", "))?;
        }
        write!(f, ")")
    }
}

fn default_positive() -> f64 {
    10.0
}

/// One environment of a protocol.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvironmentSpec {
    pub name: String,
    pub format: Format,
    pub root: PathBuf,
    /// Distance within which a retrieved place counts as correct at evaluation.
    pub threshold_m: f64,
    /// Training positives lie within this distance.
    #[serde(default = "default_positive")]
    pub positive_m: f64,
    /// Training non-negatives lie within this distance (default 50 m PNV, 20 m MulRan).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub non_negative_m: Option<f64>,

    // --- PointNetVLAD layout ---
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layout: Option<PnvLayout>,
    /// Runs used for training (default: every run not in a test-only group).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training_runs: Option<Vec<String>>,
    /// Runs used for testing (default: every run).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test_runs: Option<Vec<String>>,
    /// Test regions (default: the published ones of the layout).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test_regions: Option<Vec<TestRegion>>,
    /// Groups (run-name prefixes) entirely used for testing (default: in-house `business`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test_only_groups: Option<Vec<String>>,
    /// Runs held out for choosing hyper-parameters: neither trained on nor tested.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation_runs: Option<Vec<String>>,
    /// Validation queries lie in these regions, which training excludes like test regions
    /// (default: every submap of a validation run is a query).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation_regions: Option<Vec<TestRegion>>,

    // --- MulRan layout ---
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training_sequences: Option<Vec<String>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test_sequences: Option<Vec<String>>,
    /// Sequences held out for choosing hyper-parameters (scored single-session).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation_sequences: Option<Vec<String>>,
    /// Single-session protocol: candidates must be at least this much older than the query.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exclude_recent_s: Option<f64>,
    /// Keep a raw scan only once the vehicle moved this far since the last kept one (0: all).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scan_spacing_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preprocessing: Option<ScanPreprocessing>,
    /// Where preprocessed scans are cached (default: `<root>/.ccl-cache`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cache_dir: Option<PathBuf>,
}

const PNV_KEYS: [&str; 7] = [
    "layout",
    "training_runs",
    "test_runs",
    "test_regions",
    "test_only_groups",
    "validation_runs",
    "validation_regions",
];
const MULRAN_KEYS: [&str; 7] = [
    "training_sequences",
    "test_sequences",
    "validation_sequences",
    "exclude_recent_s",
    "scan_spacing_m",
    "preprocessing",
    "cache_dir",
];

impl EnvironmentSpec {
    /// An environment with its format's published thresholds: PointNetVLAD layouts 25 m
    /// correct, 10 m positive, 50 m non-negative; MulRan 10 / 10 / 20 m and single-session
    /// evaluation excluding the last 90 s. Every other key at its default.
    pub fn new(name: &str, format: Format, root: impl Into<PathBuf>) -> EnvironmentSpec {
        let mulran = format == Format::Mulran;
        EnvironmentSpec {
            name: name.to_string(),
            format,
            root: root.into(),
            threshold_m: if mulran { 10.0 } else { 25.0 },
            positive_m: 10.0,
            non_negative_m: Some(if mulran { 20.0 } else { 50.0 }),
            layout: None,
            training_runs: None,
            test_runs: None,
            test_regions: None,
            test_only_groups: None,
            validation_runs: None,
            validation_regions: None,
            training_sequences: None,
            test_sequences: None,
            validation_sequences: None,
            exclude_recent_s: mulran.then_some(90.0),
            scan_spacing_m: None,
            preprocessing: None,
            cache_dir: None,
        }
    }

    pub fn non_negative_m(&self) -> f64 {
        self.non_negative_m.unwrap_or(match self.format {
            Format::Pnv => 50.0,
            Format::Mulran => 20.0,
        })
    }

    pub fn exclude_recent_s(&self) -> f64 {
        self.exclude_recent_s.unwrap_or(90.0)
    }

    pub fn preprocessing(&self) -> ScanPreprocessing {
        self.preprocessing.unwrap_or_default()
    }

    fn present_keys(&self) -> Vec<&'static str> {
        let flags = [
            self.layout.is_some(),
            self.training_runs.is_some(),
            self.test_runs.is_some(),
            self.test_regions.is_some(),
            self.test_only_groups.is_some(),
            self.validation_runs.is_some(),
            self.validation_regions.is_some(),
            self.training_sequences.is_some(),
            self.test_sequences.is_some(),
            self.validation_sequences.is_some(),
            self.exclude_recent_s.is_some(),
            self.scan_spacing_m.is_some(),
            self.preprocessing.is_some(),
            self.cache_dir.is_some(),
        ];
        PNV_KEYS
            .iter()
            .chain(MULRAN_KEYS.iter())
            .zip(flags)
            .filter(|(_, f)| *f)
            .map(|(k, _)| *k)
            .collect()
    }

    fn validate(&self) -> std::result::Result<(), String> {
        let foreign: &[&str] = match self.format {
            Format::Pnv => &MULRAN_KEYS,
            Format::Mulran => &PNV_KEYS,
        };
        if let Some(k) = self
            .present_keys()
            .into_iter()
            .find(|k| foreign.contains(k))
        {
            return Err(format!(
                "environment `{}`: key `{k}` does not apply to format `{}`",
                self.name,
                match self.format {
                    Format::Pnv => "pnv",
                    Format::Mulran => "mulran",
                }
            ));
        }
        if self.format == Format::Pnv && self.layout.is_none() {
            return Err(format!(
                "environment `{}`: format `pnv` needs `layout = \"oxford\"` or `\"inhouse\"`",
                self.name
            ));
        }
        if self.format == Format::Mulran {
            for (key, v) in [
                ("training_sequences", &self.training_sequences),
                ("test_sequences", &self.test_sequences),
            ] {
                if v.as_ref().is_none_or(|s| s.is_empty()) {
                    return Err(format!(
                        "environment `{}`: `{key}` must list at least one sequence",
                        self.name
                    ));
                }
            }
        }
        self.check_validation_overlap()?;
        for (key, v) in [
            ("threshold_m", self.threshold_m),
            ("positive_m", self.positive_m),
            ("non_negative_m", self.non_negative_m()),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!(
                    "environment `{}`: `{key}` must be a positive number",
                    self.name
                ));
            }
        }
        if self.non_negative_m() < self.positive_m {
            return Err(format!(
                "environment `{}`: `non_negative_m` ({}) is smaller than `positive_m` ({})",
                self.name,
                self.non_negative_m(),
                self.positive_m
            ));
        }
        Ok(())
    }
}

impl EnvironmentSpec {
    /// Whether the environment holds out a validation split.
    pub fn has_validation(&self) -> bool {
        self.validation_runs.as_ref().is_some_and(|v| !v.is_empty())
            || self
                .validation_sequences
                .as_ref()
                .is_some_and(|v| !v.is_empty())
    }

    /// Validation data must be neither training nor test data.
    fn check_validation_overlap(&self) -> std::result::Result<(), String> {
        let lists = [
            (
                "validation_runs",
                &self.validation_runs,
                [
                    ("training_runs", &self.training_runs),
                    ("test_runs", &self.test_runs),
                ],
            ),
            (
                "validation_sequences",
                &self.validation_sequences,
                [
                    ("training_sequences", &self.training_sequences),
                    ("test_sequences", &self.test_sequences),
                ],
            ),
        ];
        for (key, validation, others) in lists {
            let Some(validation) = validation else {
                continue;
            };
            for (other_key, other) in others {
                if let Some(shared) = other.iter().flatten().find(|r| validation.contains(r)) {
                    return Err(format!(
                        "environment `{}`: `{key}` and `{other_key}` both list `{shared}`; validation data must be neither training nor test data",
                        self.name
                    ));
                }
            }
        }
        Ok(())
    }
}

impl Protocol {
    /// Reads and validates a protocol file.
    pub fn load(path: &Path) -> Result<Protocol> {
        let text = std::fs::read_to_string(path).at(path)?;
        Self::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Protocol> {
        let mut p: Protocol = toml::from_str(text).map_err(|e| {
            Error::config(path, e.message().to_string() + &span_line(text, e.span()))
        })?;
        p.base_dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        p.path = path.to_path_buf();
        if p.environments.is_empty() {
            return Err(Error::config(path, "no [[environment]] entries"));
        }
        if p.points == 0 {
            return Err(Error::config(path, "`points` must be positive"));
        }
        let mut names = std::collections::HashSet::new();
        for e in &p.environments {
            e.validate().map_err(|m| Error::config(path, m))?;
            if !names.insert(e.name.clone()) {
                return Err(Error::config(
                    path,
                    format!("environment `{}` appears twice", e.name),
                ));
            }
        }
        Ok(p)
    }

    /// The root folder of an environment, resolved against the protocol's folder.
    pub fn root(&self, env: &EnvironmentSpec) -> PathBuf {
        if env.root.is_absolute() {
            env.root.clone()
        } else {
            self.base_dir.join(&env.root)
        }
    }

    pub fn environment(&self, name: &str) -> Result<&EnvironmentSpec> {
        self.environments
            .iter()
            .find(|e| e.name == name)
            .ok_or_else(|| {
                Error::config(
                    &self.path,
                    format!(
                        "no environment `{name}` (have: {})",
                        self.environments
                            .iter()
                            .map(|e| e.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                )
            })
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("protocol serialises")
    }
}

fn span_line(text: &str, span: Option<std::ops::Range<usize>>) -> String {
    match span {
        Some(s) => format!(
            " (line {})",
            text[..s.start.min(text.len())].lines().count().max(1)
        ),
        None => String::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const OK: &str = r#"
name = "t"
points = 1024
[[environment]]
name = "oxford"
format = "pnv"
layout = "oxford"
root = "oxford"
threshold_m = 25.0
[[environment]]
name = "dcc"
format = "mulran"
root = "dcc"
threshold_m = 10.0
training_sequences = ["DCC01"]
test_sequences = ["DCC02"]
"#;

    #[test]
    fn parses_and_applies_defaults() {
        let p = Protocol::parse(OK, Path::new("/x/protocol.toml")).unwrap();
        assert_eq!(p.points, 1024);
        assert_eq!(p.environments[0].non_negative_m(), 50.0);
        assert_eq!(p.environments[1].non_negative_m(), 20.0);
        assert_eq!(p.root(&p.environments[1]), Path::new("/x/dcc"));
        let again = Protocol::parse(&p.to_toml(), Path::new("/x/protocol.toml")).unwrap();
        assert_eq!(again.environments.len(), 2);
    }

    #[test]
    fn validation_data_may_not_be_training_or_test_data() {
        let ok = OK.replace(
            "test_sequences = [\"DCC02\"]",
            "test_sequences = [\"DCC02\"]\nvalidation_sequences = [\"DCC04\"]",
        );
        assert!(Protocol::parse(&ok, Path::new("p.toml"))
            .unwrap()
            .environments[1]
            .has_validation());
        for (from, to, key) in [
            (
                "test_sequences = [\"DCC02\"]",
                "test_sequences = [\"DCC02\"]\nvalidation_sequences = [\"DCC02\"]",
                "`validation_sequences` and `test_sequences` both list `DCC02`",
            ),
            (
                "layout = \"oxford\"",
                "layout = \"oxford\"\ntraining_runs = [\"r1\"]\nvalidation_runs = [\"r2\", \"r1\"]",
                "`validation_runs` and `training_runs` both list `r1`",
            ),
        ] {
            let e = Protocol::parse(&OK.replace(from, to), Path::new("p.toml"))
                .unwrap_err()
                .to_string();
            assert!(e.starts_with("p.toml: ") && e.contains(key), "{e}");
        }
    }

    #[test]
    fn unknown_and_foreign_keys_are_named() {
        let bad = OK.replace("threshold_m = 25.0", "threshold_m = 25.0\nthreshhold = 3");
        let e = Protocol::parse(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("p.toml") && e.contains("threshhold"), "{e}");
        let bad = OK.replace(
            "layout = \"oxford\"",
            "layout = \"oxford\"\nscan_spacing_m = 2.0",
        );
        let e = Protocol::parse(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("scan_spacing_m") && e.contains("pnv"), "{e}");
    }
}
