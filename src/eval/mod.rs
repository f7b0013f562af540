//! Open-loop planning metrics (ssr-head.md §6; io.md §4 for the `gt` fields, §5 for `eval`).
//!
//! `ssr-gpu eval --predictions PRED.json --scene DIR …` scores given plans: [`scene_gt`] reads and
//! checks the inputs, [`occupancy`] builds the GT occupancy grid with an OpenCV-4.7-compatible
//! polygon fill, [`metrics`] computes L2 and the collision tests per sample and aggregates them
//! over the `fut_valid_flag` samples, and [`report`] prints the table and writes the JSON and the
//! PNG. `tools/metric_reference.py` is an independent numpy implementation of the same spec;
//! tests/eval_metrics.rs compares the two on random cases.

pub mod metrics;
pub mod occupancy;
pub mod report;
pub mod scene_gt;

use std::path::{Path, PathBuf};

pub use metrics::{aggregate, sample_metrics, SampleMetrics, Summary};
pub use occupancy::{fill_poly, occupancy, Mask, Occupancy};
pub use report::{render_png, render_table, to_json, write_atomic};
pub use scene_gt::{load_predictions, load_scene, Command, EvalFrame, FrameGt, Predictions, Scene, STEPS};

/// Errors of the metric's inputs; each names the file (and, inside it, the frame and field).
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{}: {msg}", file.display())]
    Input { file: PathBuf, msg: String },
    #[error("{}: {source}", file.display())]
    Io {
        file: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Other(String),
}

/// The scored result of one frame.
#[derive(Clone, Debug)]
pub struct ScoredSample {
    pub token: String,
    pub command: Command,
    pub valid: bool,
    /// The scene file the frame came from.
    pub scene: PathBuf,
    pub pred: [[f64; 2]; STEPS],
    pub gt: [[f64; 2]; STEPS],
    pub metrics: SampleMetrics,
    /// Occupied cells per step, and the sum of their flat indices (fingerprints for cross-checks).
    pub occupied_cells: [usize; STEPS],
    pub occupied_index_sum: [u64; STEPS],
}

/// The whole evaluation.
#[derive(Clone, Debug)]
pub struct EvalReport {
    pub predictions: Option<PathBuf>,
    pub scenes: Vec<PathBuf>,
    pub samples: Vec<ScoredSample>,
    /// Over all valid samples; `None` when there is none.
    pub overall: Option<Summary>,
    /// Per command (straight, left, right) and "turns" (left + right), valid samples only.
    pub per_command: Vec<(&'static str, Option<Summary>)>,
}

impl EvalReport {
    pub fn n_valid(&self) -> usize {
        self.samples.iter().filter(|s| s.valid).count()
    }
}

/// Scores one frame.
pub fn score_frame(frame: &EvalFrame, pred: &[[f64; 2]; STEPS], scene: &Path) -> ScoredSample {
    let occ = occupancy(&frame.gt.agents);
    let gt = frame.gt.ego_positions();
    let metrics = sample_metrics(pred, &gt, &occ);
    ScoredSample {
        token: frame.token.clone(),
        command: frame.command,
        valid: frame.gt.fut_valid,
        scene: scene.to_path_buf(),
        pred: *pred,
        gt,
        metrics,
        occupied_cells: std::array::from_fn(|t| occ.steps[t].count()),
        occupied_index_sum: std::array::from_fn(|t| occ.steps[t].index_sum()),
    }
}

/// Builds the report from scored samples (aggregation over the `fut_valid_flag` samples).
pub fn build_report(samples: Vec<ScoredSample>, predictions: Option<PathBuf>, scenes: Vec<PathBuf>) -> EvalReport {
    let valid =
        |f: &dyn Fn(&ScoredSample) -> bool| aggregate(samples.iter().filter(|s| s.valid && f(s)).map(|s| &s.metrics));
    let overall = valid(&|_| true);
    let per_command = vec![
        ("straight", valid(&|s| s.command == Command::Straight)),
        ("left", valid(&|s| s.command == Command::Left)),
        ("right", valid(&|s| s.command == Command::Right)),
        ("turns", valid(&|s| s.command != Command::Straight)),
    ];
    EvalReport { predictions, scenes, samples, overall, per_command }
}

/// `eval --predictions PRED.json --scene DIR …`: every frame of every scene must have a
/// prediction and a `gt`, and every prediction token must be a frame of one of the scenes.
pub fn evaluate_files(predictions: &Path, scenes: &[PathBuf]) -> Result<EvalReport, EvalError> {
    if scenes.is_empty() {
        return Err(EvalError::Other("eval needs at least one --scene DIR".into()));
    }
    let preds = load_predictions(predictions)?;
    evaluate_predictions(&preds, scenes)
}

/// Scores `preds` (from a file, or produced by the engine) against the scenes' `gt`.
pub fn evaluate_predictions(preds: &Predictions, scenes: &[PathBuf]) -> Result<EvalReport, EvalError> {
    if scenes.is_empty() {
        return Err(EvalError::Other("eval needs at least one --scene DIR".into()));
    }
    let loaded = scenes.iter().map(|p| load_scene(p)).collect::<Result<Vec<_>, _>>()?;
    let frames = scene_gt::collect_frames(&loaded)?;
    let known: std::collections::HashSet<&str> = frames.iter().map(|(_, f)| f.token.as_str()).collect();
    let pred_file = preds.path.clone();
    if let Some(tok) = preds.order.iter().find(|t| !known.contains(t.as_str())) {
        return Err(EvalError::Input {
            file: pred_file,
            msg: format!(
                "predictions[{tok:?}]: no frame with this token in the scene(s) {}",
                loaded.iter().map(|s| s.path.display().to_string()).collect::<Vec<_>>().join(", ")
            ),
        });
    }
    let mut samples = Vec::with_capacity(frames.len());
    for (scene, frame) in frames {
        let pred = preds.by_token.get(&frame.token).ok_or_else(|| EvalError::Input {
            file: pred_file.clone(),
            msg: format!("no prediction for frame {:?} of {}", frame.token, scene.path.display()),
        })?;
        samples.push(score_frame(frame, pred, &scene.path));
    }
    Ok(build_report(samples, Some(pred_file), loaded.iter().map(|s| s.path.clone()).collect()))
}

/// Renders the requested outputs in memory first, then writes each through a temporary file and
/// a rename: on any error no output file is created or changed.
pub fn write_outputs(report: &EvalReport, out: Option<&Path>, png: Option<&Path>) -> Result<(), EvalError> {
    let json_bytes = match out {
        Some(_) => {
            let mut b = serde_json::to_vec_pretty(&to_json(report))
                .map_err(|e| EvalError::Other(format!("JSON encoding failed: {e}")))?;
            b.push(b'\n');
            Some(b)
        }
        None => None,
    };
    let png_bytes = match png {
        Some(_) => Some(render_png(report)?),
        None => None,
    };
    if let (Some(p), Some(b)) = (out, &json_bytes) {
        write_atomic(p, b)?;
    }
    if let (Some(p), Some(b)) = (png, &png_bytes) {
        write_atomic(p, b)?;
    }
    Ok(())
}
