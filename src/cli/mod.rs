//! The `ssr-gpu` command line: one clap `Args` struct and one `run` per command, in its own file.
//! `main.rs` only parses and dispatches. Everything here calls the library and prints; nothing
//! panics on bad input (errors carry their cause chain to `main`).

use std::path::{Path, PathBuf};

use clap::{Args, Parser, Subcommand};

use ssr_gpu::device::{AdapterClass, BackendChoice, DeviceOptions};
use ssr_gpu::engine::{Autotune, CacheDir, ConvAlgo, Engine, EngineOptions, Precision};

mod bench;
mod demo;
mod eval;
mod export;
mod infer;
mod info;
mod soak;
mod tune;

#[derive(Parser)]
#[command(name = "ssr-gpu", version, about = "SSR end-to-end driving model on the GPU (wgpu/WGSL)")]
pub struct Cli {
    #[command(flatten)]
    device: DeviceArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    Info(info::InfoArgs),
    Infer(infer::InferArgs),
    Export(export::ExportArgs),
    Demo(demo::DemoArgs),
    Bench(bench::BenchArgs),
    Tune(tune::TuneArgs),
    Soak(soak::SoakArgs),
    Eval(eval::EvalArgs),
}

impl Cli {
    pub fn run(self) -> anyhow::Result<()> {
        let dev = &self.device;
        match self.command {
            Command::Info(a) => info::run(dev, a),
            Command::Infer(a) => infer::run(dev, a),
            Command::Export(a) => export::run(a),
            Command::Demo(a) => demo::run(dev, a),
            Command::Bench(a) => bench::run(dev, a),
            Command::Tune(a) => tune::run(dev, a),
            Command::Soak(a) => soak::run(dev, a),
            Command::Eval(a) => eval::run(dev, a),
        }
    }
}

/// The device, cache and kernel choices every command shares (global flags).
#[derive(Args, Clone)]
pub struct DeviceArgs {
    /// Adapter to use: case-insensitive substring of its name (see `ssr-gpu info`).
    #[arg(long, global = true, env = "SSR_GPU_ADAPTER")]
    adapter: Option<String>,
    /// Force a backend: vulkan, metal, dx12 or gl.
    #[arg(long, global = true, env = "SSR_GPU_BACKEND")]
    backend: Option<String>,
    /// Use the tiles and code paths of this adapter class, gpu or cpu, whatever the device is
    /// (default: cpu on a CPU rasteriser such as lavapipe, gpu on everything else). `gpu` on
    /// lavapipe runs the configuration a real GPU runs.
    #[arg(long, global = true, env = "SSR_GPU_ADAPTER_CLASS")]
    adapter_class: Option<String>,
    /// Neither read nor write the on-disk caches (driver pipeline cache, tile tuning result).
    /// They live in $SSR_GPU_CACHE_DIR, else $XDG_CACHE_HOME/ssr-gpu, else ~/.cache/ssr-gpu.
    #[arg(long, global = true)]
    no_cache: bool,
    /// Kernel tiles: off (hand-picked defaults), cached (tune once per adapter and driver, then
    /// reuse the cached result) or force (tune again).
    #[arg(long, global = true, env = ssr_gpu::engine::AUTOTUNE_ENV, default_value = "off")]
    autotune: Autotune,
    /// Algorithm of the backbone's 3x3 stride-1 convs: auto (the measured default), implicit-gemm,
    /// winograd-f2 (F(2x2,3x3)) or winograd-f4 (F(4x4,3x3); `winograd` is the same). The other
    /// convs are implicit GEMMs whatever the choice.
    #[arg(long, global = true, env = "SSR_GPU_CONV_ALGO", default_value = "auto")]
    conv_algo: ConvAlgo,
}

impl DeviceArgs {
    fn options(&self) -> anyhow::Result<DeviceOptions> {
        Ok(DeviceOptions {
            adapter: self.adapter.clone(),
            backend: self.backend.as_deref().map(BackendChoice::parse).transpose()?,
            class: self.adapter_class.as_deref().map(AdapterClass::parse).transpose()?,
            ..Default::default()
        })
    }

    /// Engine options with this device, cache, autotune and conv algorithm choice (the rest
    /// default).
    fn engine_options(&self) -> anyhow::Result<EngineOptions> {
        let cache = if self.no_cache { CacheDir::Off } else { CacheDir::Default };
        Ok(EngineOptions {
            device: self.options()?,
            cache,
            autotune: self.autotune,
            conv_algo: self.conv_algo,
            ..Default::default()
        })
    }

    /// The engine for `weights` with these device choices and `opts`' model choices; says on
    /// stderr where it runs and how long start-up took, unless `quiet`.
    fn start_engine(&self, weights: &Path, opts: ModelOptions, quiet: bool) -> anyhow::Result<Engine> {
        let ModelOptions { precision, future_bev, dumps } = opts;
        let eopts = EngineOptions { precision, future_bev, dumps, ..self.engine_options()? };
        let t0 = std::time::Instant::now();
        let engine = Engine::new(weights, eopts)?;
        if !quiet {
            let ready = t0.elapsed().as_secs_f64();
            eprintln!("engine ({precision}) ready on {} in {ready:.1} s", engine.context().describe());
        }
        Ok(engine)
    }
}

/// What a command asks of the model, beside the device: precision, the optional Future Feature
/// Predictor, the intermediate tensors to dump.
#[derive(Default)]
struct ModelOptions {
    precision: Precision,
    future_bev: bool,
    dumps: Vec<String>,
}

/// `--precision`, shared by every command that runs the model.
#[derive(Args, Clone, Copy)]
struct PrecisionArg {
    /// Numeric precision: f32, or f16 (f16 weights and backbone activations, f32 sums; needs
    /// SHADER_F16).
    #[arg(long, default_value = "f32")]
    precision: Precision,
}

/// Find a file shipped in the repository, from the working directory or the build's source tree.
fn find_repo_file(rel: &str) -> Option<PathBuf> {
    [PathBuf::from(rel), PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)].into_iter().find(|p| p.exists())
}

fn synthetic_recipe() -> anyhow::Result<ssr_gpu::synthetic::Recipe> {
    let path = find_repo_file("tests/golden/seed7/recipe.json")
        .ok_or_else(|| anyhow::anyhow!("no --weights given and tests/golden/seed7/recipe.json not found"))?;
    ssr_gpu::synthetic::Recipe::load(&path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// Weights given on the command line, or the synthetic seed-7 weights written to a temporary
/// directory that is removed when this is dropped.
struct WeightsFile {
    path: PathBuf,
    _tmp: Option<tempfile::TempDir>,
}

/// The given weights file, or the synthetic seed-7 weights generated in-process (with a notice on
/// stderr unless `quiet`: the plans are then meaningless).
fn weights_or_synthetic(weights: Option<PathBuf>, quiet: bool) -> anyhow::Result<WeightsFile> {
    if let Some(path) = weights {
        return Ok(WeightsFile { path, _tmp: None });
    }
    let recipe = synthetic_recipe()?;
    let tmp = tempfile::Builder::new()
        .prefix("ssr-gpu-synthetic-")
        .tempdir()
        .map_err(|e| anyhow::anyhow!("cannot create a temporary directory for the synthetic weights: {e}"))?;
    let path = tmp.path().join("weights.safetensors");
    if !quiet {
        eprintln!(
            "no --weights: using SYNTHETIC weights (seed 7, generated in-process), so the plans are meaningless.\n\
             For real plans convert the released checkpoint once:\n\
             \x20 .venv/bin/python tools/convert_checkpoint.py ssr.pth weights/ssr.safetensors\n\
             and pass --weights weights/ssr.safetensors (or set SSR_GPU_WEIGHTS)."
        );
    }
    ssr_gpu::synthetic::write_weights_safetensors(&recipe, &path)
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    Ok(WeightsFile { path, _tmp: Some(tmp) })
}

/// The synthetic seed-7 frames of these names (tests/golden/seed7/recipe.json), in recipe order.
fn synthetic_frames(names: &[&str]) -> anyhow::Result<Vec<ssr_gpu::engine::Frame>> {
    let recipe = synthetic_recipe()?;
    recipe
        .frames
        .iter()
        .filter(|f| names.contains(&f.name.as_str()))
        .map(|f| {
            let d = ssr_gpu::synthetic::generate_frame(f, recipe.seed).map_err(|e| anyhow::anyhow!(e))?;
            Ok(ssr_gpu::engine::Frame::from(d))
        })
        .collect()
}

/// A report as pretty JSON, written atomically.
fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> anyhow::Result<()> {
    ssr_gpu::io::atomic::write_atomic(path, serde_json::to_string_pretty(value)?.as_bytes())
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))
}

/// `--dump a,b, c` as given, without blanks.
fn clean_dumps(dump: Vec<String>) -> Vec<String> {
    dump.into_iter().map(|d| d.trim().to_string()).filter(|d| !d.is_empty()).collect()
}
