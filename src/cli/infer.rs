//! `ssr-gpu infer`: the model on frame bundles (`--tensors`) or on a scene directory (`--scene`).

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use clap::Args;

use ssr_gpu::io::route::read_route;
use ssr_gpu::io::scene::Scene;
use ssr_gpu::io::scene_run::{run_bundles, run_scene_with, stop_on_sigint, RunOptions};

use super::{DeviceArgs, ModelOptions, PrecisionArg};

/// Run the model on frame bundles or a scene directory.
#[derive(Args)]
pub struct InferArgs {
    /// The weights (safetensors converted from the original checkpoint, io.md §1).
    #[arg(long)]
    weights: PathBuf,
    /// Frame bundles (io.md §2), run through one session in the given order.
    #[arg(long, num_args = 1.., conflicts_with = "scene")]
    tensors: Vec<PathBuf>,
    /// A scene directory (io.md §4), run through one session in its frame order.
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Output directory (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Also write the Future Feature Predictor's `future_bev` (needs its weights).
    #[arg(long)]
    future_bev: bool,
    /// Add intermediate tensors to each output bundle (comma-separated, e.g.
    /// img_feats,bev_layer0,bev_layer1,scene_tokens_decoded).
    #[arg(long, value_delimiter = ',')]
    dump: Vec<String>,
    /// With --scene: also write per frame the attention grid, BEV plot, front-camera and frame
    /// figure PNGs (<token>.{attention,bev,front,frame}.png).
    #[arg(long)]
    png: bool,
    /// With --scene: also write the scene's frame figures as one animated GIF, OUT/scene.gif
    /// (implies --png).
    #[arg(long)]
    gif: bool,
    /// With --scene: no progress bar or progress lines (the JSON lines are still printed).
    #[arg(long)]
    quiet: bool,
    #[command(flatten)]
    precision: PrecisionArg,
    /// Keep the frames whose output files in --out exist and verify (checksum, full read) and
    /// compute the rest; each scene continues from its last kept frame's saved BEV, so the outputs
    /// are those of an uninterrupted run, bit for bit.
    #[arg(long)]
    resume: bool,
    /// Derive every frame's navigation command from this route and the frame's can_bus instead of
    /// the frame's own: JSON {"route_xy": [[x, y], ...]}, metres in the global frame (io.md §6).
    #[arg(long)]
    route: Option<PathBuf>,
}

pub fn run(dev: &DeviceArgs, a: InferArgs) -> anyhow::Result<()> {
    let model =
        ModelOptions { precision: a.precision.precision, future_bev: a.future_bev, dumps: super::clean_dumps(a.dump) };
    let route = a.route.as_deref().map(read_route).transpose()?;
    let run = RunOptions { png: a.png || a.gif, resume: a.resume, stop: Some(stop_on_sigint()?), route };
    match &a.scene {
        Some(dir) => {
            let opts = SceneOptions { run, quiet: a.quiet, gif: a.gif };
            run_scene_dir(dev, &a.weights, dir, &a.out, model, &opts)
        }
        None if a.png || a.gif => {
            anyhow::bail!("--png and --gif draw the frames of a scene: they need --scene DIR, not --tensors")
        }
        None if a.tensors.is_empty() => {
            anyhow::bail!("`infer` needs --tensors F1.safetensors [F2 …] or --scene DIR")
        }
        None => infer_bundles(dev, &a.weights, &a.tensors, &a.out, model, &run),
    }
}

/// `infer --tensors F1 F2 … --out DIR`: one session over the frames in the given order, one
/// `DIR/<stem>.out.safetensors` per frame (io.md §3, §5; `ssr_gpu::io::scene_run::run_bundles`).
fn infer_bundles(
    dev: &DeviceArgs,
    weights: &Path,
    tensors: &[PathBuf],
    out: &Path,
    model: ModelOptions,
    run: &RunOptions,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(out)
        .map_err(|e| anyhow::anyhow!("cannot create output directory {}: {e}", out.display()))?;
    let engine = dev.start_engine(weights, model, false)?;
    let mut session = engine.session()?;
    run_bundles(&mut session, tensors, out, run, |r| {
        if let Some(w) = &r.warning {
            eprintln!("warning: {w}");
        }
        let end = &r.trajectory[10..12];
        let how = if r.resumed { "kept from an earlier run".to_string() } else { format!("{:.1} s", r.run_ms / 1e3) };
        println!(
            "{} -> {} ({how}, command {}, history {}, plan end ({:.2}, {:.2}) m)",
            r.input.display(),
            r.output.display(),
            r.k_cmd,
            r.history,
            end[0],
            end[1]
        );
    })?;
    Ok(())
}

/// The animated GIF of a scene run with `--gif`, in its output directory.
pub const GIF_NAME: &str = "scene.gif";

/// How a scene run reports and what it writes beside the bundles.
pub struct SceneOptions {
    /// PNGs, resume, stop request, route.
    pub run: RunOptions,
    /// No progress bar or progress lines (the JSON lines are still printed).
    pub quiet: bool,
    /// Also write OUT/scene.gif from the frame figures (needs `run.png`).
    pub gif: bool,
}

/// `infer --scene DIR --out OUT [--png] [--quiet]`: scene directory (io.md §4) → one session
/// over its frames; a JSON line per frame on stdout, outputs as `ssr_gpu::io::scene_run` lists.
pub fn run_scene_dir(
    dev: &DeviceArgs,
    weights: &Path,
    dir: &Path,
    out: &Path,
    model: ModelOptions,
    opts: &SceneOptions,
) -> anyhow::Result<()> {
    let quiet = opts.quiet;
    let scene = Scene::load(dir)?;
    let engine = dev.start_engine(weights, model, quiet)?;
    let mut session = engine.session()?;
    let n = scene.frames.len();
    let bar = (!quiet && std::io::stderr().is_terminal()).then(|| {
        let b = indicatif::ProgressBar::new(n as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} frames  {elapsed_precise}  {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        b
    });
    let reports = run_scene_with(&mut session, &scene, out, &opts.run, |r| {
        let line = r.to_json().to_string();
        if let Some(w) = &r.warning {
            match &bar {
                Some(b) => b.suspend(|| eprintln!("warning: {w}")),
                None => eprintln!("warning: {w}"),
            }
        }
        match &bar {
            Some(b) => {
                b.suspend(|| println!("{line}"));
                b.set_message(format!("{} {:.0} ms", r.token, r.run_ms));
                b.inc(1);
            }
            None => {
                println!("{line}");
                if !quiet {
                    eprintln!(
                        "frame {}/{n} {} ({}): {:.0} ms",
                        r.index + 1,
                        r.token,
                        r.command,
                        r.load_ms + r.run_ms + r.write_ms
                    );
                }
            }
        }
    })?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    if opts.gif {
        let figures: Vec<PathBuf> = reports.iter().filter_map(|r| r.pngs.as_ref().map(|p| p.frame.clone())).collect();
        ssr_gpu::viz::write_gif(&figures, &out.join(GIF_NAME))?;
    }
    if !quiet {
        eprintln!(
            "{} frames -> {} (results.jsonl, predictions.json{}{})",
            reports.len(),
            out.display(),
            if opts.run.png { ", PNGs" } else { "" },
            if opts.gif { ", scene.gif" } else { "" }
        );
    }
    Ok(())
}
