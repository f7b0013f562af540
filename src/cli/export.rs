//! `ssr-gpu export`: a scene directory to frame bundles (`ssr_gpu::io::export`); needs no GPU.

use std::path::PathBuf;

use clap::Args;

use ssr_gpu::io::{export::export_scene, scene::Scene};

/// Turn a scene directory into frame bundles (io.md §2): per frame OUT/<index>_<token>.safetensors
/// with exactly what the model is fed (decoded, pre-processed images, lidar2img for the resized
/// image, absolute can_bus, command, scene_token), so that `infer --tensors OUT/*.safetensors`
/// gives what `infer --scene DIR` gives, bit for bit. Needs no GPU.
#[derive(Args)]
pub struct ExportArgs {
    #[arg(long)]
    scene: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// No progress lines (the JSON lines are still printed).
    #[arg(long)]
    quiet: bool,
}

pub fn run(a: ExportArgs) -> anyhow::Result<()> {
    let scene = Scene::load(&a.scene)?;
    let n = scene.frames.len();
    let reports = export_scene(&scene, &a.out, |r| {
        println!("{}", r.to_json());
        if let Some(w) = &r.warning {
            eprintln!("warning: {w}");
        }
        if !a.quiet {
            eprintln!("frame {}/{n} {}: {:.0} ms", r.index + 1, r.token, r.load_ms + r.write_ms);
        }
    })?;
    if !a.quiet {
        eprintln!("{} frame bundles -> {}", reports.len(), a.out.display());
    }
    Ok(())
}
