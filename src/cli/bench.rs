//! `ssr-gpu bench`: whole-frame latency and the per-stage GPU-time table.

use std::path::PathBuf;

use clap::Args;

use ssr_gpu::bench::{BenchOptions, Peaks};
use ssr_gpu::engine::Frame;
use ssr_gpu::io::frame_bundle::read_frame_bundle;

use super::{DeviceArgs, ModelOptions, PrecisionArg};

/// Latency benchmark of the whole frame and per stage.
/// Whole-frame latency (median, p90, FPS) and a per-stage GPU-time table with GFLOP/s and GB/s.
/// Without --weights it uses the synthetic seed-7 weights and frames (tests/golden/seed7).
#[derive(Args)]
pub struct BenchArgs {
    #[arg(long, env = "SSR_GPU_WEIGHTS")]
    weights: Option<PathBuf>,
    /// Frame bundles to cycle through (default: the synthetic seed-7 frames 1 and 2).
    #[arg(long, num_args = 1..)]
    tensors: Vec<PathBuf>,
    /// Timed frames; 0: the first frame alone (graph compile and lavapipe's JIT included) is
    /// timed and tabled, a cold start in one frame.
    #[arg(long, default_value_t = 10)]
    frames: usize,
    /// Untimed frames after the first (graph compile) frame [default: 2; 0 with --frames 0].
    #[arg(long)]
    warmup: Option<usize>,
    /// Also run the Future Feature Predictor.
    #[arg(long)]
    future_bev: bool,
    /// Write the report as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
    #[command(flatten)]
    precision: PrecisionArg,
    /// The adapter's attainable GFLOP/s for the per-stage "floor" column (default: built in for
    /// CPU adapters, none for GPUs; e.g. an H100 SXM's f32 datasheet rate is 67000).
    #[arg(long)]
    peak_gflops: Option<f64>,
    /// The adapter's memory bandwidth in GB/s for the floor (e.g. H100 SXM 3350).
    #[arg(long, requires = "peak_gflops")]
    peak_gbs: Option<f64>,
    /// Time every dispatch in its own pass and report one row per dispatch (profiling aid).
    #[arg(long)]
    per_dispatch: bool,
}

/// One engine, one session, frames cycled; prints the latency and per-stage table.
pub fn run(dev: &DeviceArgs, a: BenchArgs) -> anyhow::Result<()> {
    let peaks = a.peak_gflops.map(|gflops| Peaks {
        gflops,
        gbytes_per_s: a.peak_gbs.unwrap_or(0.0),
        source: "--peak-gflops/--peak-gbs".into(),
    });
    // The default warm-up is 2, none for the first frame alone.
    let warmup = a.warmup.unwrap_or(if a.frames == 0 { 0 } else { 2 });
    let opts = BenchOptions { warmup, frames: a.frames, peaks, per_dispatch: a.per_dispatch };
    // Before the weights and the engine: a mistake in the options costs nothing.
    opts.check()?;
    let weights = super::weights_or_synthetic(a.weights, false)?;
    let inputs: Vec<Frame> = if a.tensors.is_empty() {
        super::synthetic_frames(&["frame1", "frame2"])?
    } else {
        a.tensors.iter().map(|p| Ok(read_frame_bundle(p)?)).collect::<anyhow::Result<_>>()?
    };
    let t = std::time::Instant::now();
    let model = ModelOptions { precision: a.precision.precision, future_bev: a.future_bev, dumps: Vec::new() };
    let engine = dev.start_engine(&weights.path, model, true)?;
    let build_ms = t.elapsed().as_secs_f64() * 1e3;
    let report = ssr_gpu::bench::run(&engine, &inputs, &opts, build_ms)?;
    print!("{}", report.table());
    if let Some(path) = a.json {
        super::write_json(&path, &report)?;
    }
    Ok(())
}
