//! `ssr-gpu demo`: the main job on the bundled default input.

use std::path::PathBuf;

use clap::Args;

use ssr_gpu::io::scene_run::{stop_on_sigint, RunOptions};

use super::{infer, DeviceArgs, ModelOptions, PrecisionArg};

/// The main job on the bundled default input: `infer --scene assets/demo_scene --png --gif`.
#[derive(Args)]
pub struct DemoArgs {
    /// Weights; default: $SSR_GPU_WEIGHTS, else the synthetic seed-7 weights generated from
    /// tests/golden/seed7/recipe.json (the plans are then meaningless, the pipeline is real).
    #[arg(long, env = "SSR_GPU_WEIGHTS")]
    weights: Option<PathBuf>,
    /// Scene directory (default: the bundled assets/demo_scene).
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Output directory.
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    precision: PrecisionArg,
}

/// The bundled scene (found next to the sources or the working directory) through
/// `infer --scene … --png --gif`, with synthetic weights when none are given.
pub fn run(dev: &DeviceArgs, a: DemoArgs) -> anyhow::Result<()> {
    let scene = match a.scene {
        Some(s) => s,
        None => super::find_repo_file("assets/demo_scene")
            .ok_or_else(|| anyhow::anyhow!("bundled scene assets/demo_scene not found; pass --scene DIR"))?,
    };
    let weights = super::weights_or_synthetic(a.weights, a.quiet)?;
    let model = ModelOptions { precision: a.precision.precision, ..Default::default() };
    let run = RunOptions { png: true, stop: Some(stop_on_sigint()?), ..Default::default() };
    let scene_opts = infer::SceneOptions { run, quiet: a.quiet, gif: true };
    infer::run_scene_dir(dev, &weights.path, &scene, &a.out, model, &scene_opts)
}
