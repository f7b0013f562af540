//! `ssr-gpu eval`: open-loop planning metrics of given plans, or of the model's plans.

use std::path::{Path, PathBuf};

use clap::Args;

use ssr_gpu::eval::{self, Predictions};
use ssr_gpu::io::{preprocess::load_frame, scene::Scene};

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
    /// With --weights: numeric precision of the model run.
    #[command(flatten)]
    precision: PrecisionArg,
}

/// Score plans against the scenes' ground truth (ssr-head.md §6, io.md §5).
pub fn run(dev: &DeviceArgs, a: EvalArgs) -> anyhow::Result<()> {
    let report = match (&a.weights, &a.predictions) {
        (Some(w), None) => {
            let preds = predict_scenes(dev, w, &a.scene, a.precision)?;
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
    print!("{}", eval::render_table(&report));
    for p in a.out.iter().chain(a.png.iter()) {
        println!("wrote {}", p.display());
    }
    Ok(())
}

/// `eval --weights`: one engine, a fresh session per scene directory (temporal state never crosses
/// scene files), the selected plan of every frame.
fn predict_scenes(
    dev: &DeviceArgs,
    weights: &Path,
    scenes: &[PathBuf],
    p: PrecisionArg,
) -> anyhow::Result<Predictions> {
    let model = ModelOptions { precision: p.precision, ..Default::default() };
    let engine = dev.start_engine(weights, model, true)?;
    let mut preds = Predictions { path: weights.to_path_buf(), ..Default::default() };
    for dir in scenes {
        let scene = Scene::load(dir)?;
        let mut session = engine.session()?;
        for i in 0..scene.frames.len() {
            let token = scene.frames[i].token.clone();
            let lf = load_frame(&scene, i, false)?;
            let o = session.run(&lf.frame).map_err(|e| anyhow::anyhow!("{}: frame {token:?}: {e}", dir.display()))?;
            anyhow::ensure!(
                o.trajectory.len() == 12,
                "frame {token:?}: the engine returned {} trajectory values, expected 12",
                o.trajectory.len()
            );
            let traj: [[f64; 2]; 6] =
                std::array::from_fn(|t| [o.trajectory[2 * t] as f64, o.trajectory[2 * t + 1] as f64]);
            eprintln!(
                "{} frame {}/{} {token}: plan end ({:.2}, {:.2}) m",
                dir.display(),
                i + 1,
                scene.frames.len(),
                traj[5][0],
                traj[5][1]
            );
            preds.order.push(token.clone());
            preds.by_token.insert(token, traj);
        }
    }
    Ok(preds)
}
