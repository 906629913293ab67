//! Scoring a whole protocol with one descriptor: every environment's test set, under its own
//! evaluation protocol.

use super::recall::{evaluate, EnvironmentRecall, Evaluation};
use super::scancontext::{ScanContextConfig, ScanContexts};
use crate::data::environment::Environment;

/// The descriptors `ccl eval` can compute without a trained model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DescriptorKind {
    /// Scan Context, 20 rings × 60 sectors, ring-key candidates re-ranked by column shift.
    Scancontext,
}

pub fn evaluate_environments(envs: &[Environment], kind: DescriptorKind) -> Evaluation {
    let mut recalls = vec![];
    let mut descriptors = vec![];
    for env in envs {
        let positions = env.test.positions();
        let seconds: Vec<f64> = env.test.scans.iter().map(|s| s.seconds).collect();
        match kind {
            DescriptorKind::Scancontext => {
                let sc = ScanContexts::new(&env.test.clouds, ScanContextConfig::default());
                recalls.push(evaluate(
                    &env.spec.name,
                    &sc,
                    &positions,
                    &seconds,
                    &env.eval,
                ));
                descriptors.push(sc.grids);
            }
        }
    }
    Evaluation {
        recalls,
        descriptors,
    }
}

/// Recall of a checkpoint written by `ccl run` (its sidecar names the backbone).
pub fn evaluate_checkpoint(
    envs: &[Environment],
    path: &std::path::Path,
    device: &burn::tensor::Device,
) -> crate::Result<Evaluation> {
    let meta = crate::model::checkpoint::meta(path)?;
    let entry = crate::model::backbone(&meta.backbone)?;
    let model = crate::model::checkpoint::load_descriptor(path, &meta.backbone, device)?;
    Ok(super::learned::evaluate_backbone(
        &model,
        entry.points,
        envs,
        64,
        device,
    ))
}

/// A plain-text table of recalls.
pub fn recall_table(recalls: &[EnvironmentRecall]) -> String {
    let mut out = format!(
        "{:<11} {:<15} {:>9} {:>7} {:>7}\n",
        "environment", "protocol", "threshold", "R@1", "R@1%"
    );
    for r in recalls {
        out += &format!(
            "{:<11} {:<15} {:>8.0}m {:>7.1} {:>7}\n",
            r.name,
            r.protocol,
            r.threshold_m,
            r.recall_at_1,
            r.recall_at_1_percent
                .map_or("-".to_string(), |v| format!("{v:.1}"))
        );
    }
    out
}
