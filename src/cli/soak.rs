//! `ssr-gpu soak`: a long run through one session that must stay flat and bit-identical.

use std::path::PathBuf;

use clap::Args;

use ssr_gpu::io::scene_run::stop_on_sigint;
use ssr_gpu::soak::SoakOptions;

use super::{DeviceArgs, ModelOptions};

/// Long run that must stay flat: N frames over S scenes through one session, host and GPU
/// memory sampled, scene-start frames checked bit for bit against the first; exits non-zero on
/// growth beyond the tolerances or on any mismatch. Without --weights: synthetic seed-7 weights
/// and frames (tests/golden/seed7).
#[derive(Args)]
pub struct SoakArgs {
    #[arg(long, env = "SSR_GPU_WEIGHTS")]
    weights: Option<PathBuf>,
    #[arg(long, default_value_t = 1000)]
    frames: usize,
    /// Scenes: a new scene token (and no history) every frames/scenes frames, so scenes − 1
    /// scene changes (plus a reset at the end).
    #[arg(long, default_value_t = 11)]
    scenes: usize,
    /// Memory sample every this many frames.
    #[arg(long, default_value_t = 50)]
    every: usize,
    /// Allowed host RSS growth after warm-up, MiB.
    #[arg(long, default_value_t = 64)]
    host_tolerance_mib: u64,
    /// Allowed growth of the GPU allocations after warm-up, MiB.
    #[arg(long, default_value_t = 1)]
    gpu_tolerance_mib: u64,
    /// Write the report as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// One engine, one session, synthetic frames 1-3 cycled within each scene.
pub fn run(dev: &DeviceArgs, a: SoakArgs) -> anyhow::Result<()> {
    let opts = SoakOptions {
        frames: a.frames,
        scenes: a.scenes,
        every: a.every,
        host_tolerance: a.host_tolerance_mib << 20,
        gpu_tolerance: a.gpu_tolerance_mib << 20,
        // Ctrl-C ends the soak after the frame in flight, with what it saw so far (a second one at once).
        stop: Some(stop_on_sigint()?),
    };
    let weights = super::weights_or_synthetic(a.weights, false)?;
    let base = super::synthetic_frames(&["frame1", "frame2", "frame3"])?;
    let engine = dev.start_engine(&weights.path, ModelOptions::default(), true)?;
    eprintln!("soak: {} frames, {} scenes on {}", opts.frames, opts.scenes, engine.context().describe());
    let report = ssr_gpu::soak::run(&engine, &base, &opts, |s| eprintln!("{}", s.line()), |_, _| {})?;
    println!(
        "soak passed: {} frames ({} scene changes) in {:.0} s, median {:.0} ms/frame; {} bit-identity checks; \
         host RSS growth after warm-up {:+.1} MiB, GPU allocation growth {}",
        report.frames,
        report.scene_changes,
        report.wall_s,
        report.median_frame_ms,
        report.identical_checks,
        report.host_growth_bytes as f64 / (1 << 20) as f64,
        report.gpu_growth_bytes.map_or("n/a (no allocator report on this backend)".into(), |g| format!(
            "{:+.1} MiB",
            g as f64 / (1 << 20) as f64
        )),
    );
    if let Some(path) = a.json {
        super::write_json(&path, &report)?;
    }
    Ok(())
}
