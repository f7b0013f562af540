//! `ssr-gpu eval`: open-loop planning metrics of given plans, or of the model's plans.

use std::path::{Path, PathBuf};

use clap::Args;

use ssr_gpu::eval::{self, Predictions};
use ssr_gpu::io::scene_run::{predict_scenes, stop_on_sigint, RunOptions};

use super::{DeviceArgs, ModelOptions, PrecisionArg};

/// Open-loop planning metrics (L2, collision rate; ssr-head.md §6): score given plans with
/// --predictions, or run the model with --weights first.
#[derive(Args)]
pub struct EvalArgs {
    /// Run the model on the scenes' cameras first, then score its plans.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Plans to score: {"predictions": {"<token>": [[x, y] x 6]}} (e.g. OUT/predictions.json
    /// of `infer --scene`).
    #[arg(long)]
    predictions: Option<PathBuf>,
    /// Scene directory (or its scene.json) whose frames carry `gt`; repeatable.
    #[arg(long, num_args = 1..)]
    scene: Vec<PathBuf>,
    /// Write the metrics as JSON.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write an L2-vs-horizon plot.
    #[arg(long)]
    png: Option<PathBuf>,
    /// Write labelled charts into this directory (created if missing): metrics.png (L2 at 1/2/3 s
    /// and the collision rate, both protocols, as bar charts) and per scene
    /// l2_per_frame_<k>_<scene>.png (the L2 of every frame).
    #[arg(long)]
    charts: Option<PathBuf>,
    /// With --weights: numeric precision of the model run.
    #[command(flatten)]
    precision: PrecisionArg,
    /// With --weights: write each scene's per-frame outputs (as `infer --scene`) to
    /// DIR/<index>_<scene directory name>/, so that --resume can continue a stopped evaluation.
    #[arg(long, requires = "weights")]
    frames_out: Option<PathBuf>,
    /// With --weights and --frames-out: keep the frames already written there and verified, compute
    /// the rest (give the scenes in the same order as the first run).
    #[arg(long, requires = "frames_out")]
    resume: bool,
}

/// Score plans against the scenes' ground truth (ssr-head.md §6, io.md §5).
pub fn run(dev: &DeviceArgs, a: EvalArgs) -> anyhow::Result<()> {
    let report = match (&a.weights, &a.predictions) {
        (Some(w), None) => {
            let run = RunOptions { resume: a.resume, stop: Some(stop_on_sigint()?), ..Default::default() };
            let preds = predict(dev, w, &a.scene, a.frames_out.as_deref(), a.precision, &run)?;
            eval::evaluate_predictions(&preds, &a.scene)?
        }
        (None, Some(p)) => eval::evaluate_files(p, &a.scene)?,
        (Some(_), Some(_)) => anyhow::bail!(
            "give either --weights (run the model on the scenes, then score) or --predictions (score given plans), not both"
        ),
        (None, None) => anyhow::bail!(
            "eval needs --predictions PRED.json (score given plans) or --weights W.safetensors (run the model first)"
        ),
    };
    eval::write_outputs(&report, a.out.as_deref(), a.png.as_deref())?;
    let charts = match &a.charts {
        Some(dir) => ssr_gpu::viz::write_eval_charts(&report, dir)?,
        None => Vec::new(),
    };
    print!("{}", eval::render_table(&report));
    for p in a.out.iter().chain(a.png.iter()).chain(charts.iter()) {
        println!("wrote {}", p.display());
    }
    Ok(())
}

/// `eval --weights`: one engine, a fresh session per scene directory (temporal state never crosses
/// scene files), the selected plan of every frame (`ssr_gpu::io::scene_run::predict_scenes`).
fn predict(
    dev: &DeviceArgs,
    weights: &Path,
    scenes: &[PathBuf],
    frames_out: Option<&Path>,
    p: PrecisionArg,
    run: &RunOptions,
) -> anyhow::Result<Predictions> {
    let model = ModelOptions { precision: p.precision, ..Default::default() };
    let engine = dev.start_engine(weights, model, true)?;
    let mut preds = predict_scenes(&engine, scenes, frames_out, run, |dir, r| {
        let end = &r.trajectory[10..12];
        let how = if r.resumed { ", kept from an earlier run" } else { "" };
        eprintln!(
            "{} frame {} {}: plan end ({:.2}, {:.2}) m{how}",
            dir.display(),
            r.index + 1,
            r.token,
            end[0],
            end[1]
        );
    })?;
    preds.path = weights.to_path_buf();
    Ok(preds)
}
