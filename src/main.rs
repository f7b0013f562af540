//! The `ssr-gpu` command line: parse, call the library, print. Errors are printed with their
//! cause chain and the process exits non-zero; nothing here panics on bad input.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};

use ssr_gpu::device::{self, AdapterClass, BackendChoice, DeviceOptions, GpuContext};
use ssr_gpu::engine::{Autotune, CacheDir, ConvAlgo, EngineOptions, Precision};
use ssr_gpu::model::keys::model_keys;
use ssr_gpu::weights::{LoadOptions, Weights};

#[derive(Parser)]
#[command(name = "ssr-gpu", version, about = "SSR end-to-end driving model on the GPU (wgpu/WGSL)")]
struct Cli {
    #[command(flatten)]
    device: DeviceArgs,
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Clone)]
struct DeviceArgs {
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
    /// reuse the cached result; ~15-20 s on lavapipe the first time) or force (tune again).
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
}

#[derive(Subcommand)]
enum Command {
    /// Adapters, the chosen adapter's features and limits; with --weights, a summary of the file.
    Info {
        /// A weights file to check strictly and summarise.
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Run the model on frame bundles or a scene directory.
    Infer {
        #[arg(long)]
        weights: PathBuf,
        #[arg(long, num_args = 1..)]
        tensors: Vec<PathBuf>,
        #[arg(long)]
        scene: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// Also write the Future Feature Predictor's `future_bev` (needs its weights).
        #[arg(long)]
        future_bev: bool,
        /// Add intermediate tensors to each output bundle (comma-separated, e.g.
        /// img_feats,bev_layer0,bev_layer1,scene_tokens_decoded).
        #[arg(long, value_delimiter = ',')]
        dump: Vec<String>,
        /// With --scene: also write per frame the attention grid, BEV plot and front-camera PNGs.
        #[arg(long)]
        png: bool,
        /// With --scene: no progress bar or progress lines (the JSON lines are still printed).
        #[arg(long)]
        quiet: bool,
        /// Numeric precision: f32, or f16 (f16 weights and backbone activations, f32 sums; needs
        /// SHADER_F16).
        #[arg(long, default_value = "f32")]
        precision: Precision,
    },
    /// Turn a scene directory into frame bundles (io.md §2): per frame OUT/<index>_<token>.safetensors
    /// with exactly what the model is fed (decoded, pre-processed images, lidar2img for the resized
    /// image, absolute can_bus, command, scene_token), so that `infer --tensors OUT/*.safetensors`
    /// gives what `infer --scene DIR` gives, bit for bit. Needs no GPU.
    Export {
        #[arg(long)]
        scene: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// No progress lines (the JSON lines are still printed).
        #[arg(long)]
        quiet: bool,
    },
    /// The main job on the bundled default input: `infer --scene assets/demo_scene --png`.
    Demo {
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
        /// Numeric precision: f32, or f16 (f16 weights and backbone activations, f32 sums; needs
        /// SHADER_F16).
        #[arg(long, default_value = "f32")]
        precision: Precision,
    },
    /// Latency benchmark of the whole frame and per stage.
    /// Whole-frame latency (median, p90, FPS) and a per-stage GPU-time table with GFLOP/s and GB/s.
    /// Without --weights it uses the synthetic seed-7 weights and frames (tests/golden/seed7).
    Bench {
        #[arg(long, env = "SSR_GPU_WEIGHTS")]
        weights: Option<PathBuf>,
        /// Frame bundles to cycle through (default: the synthetic seed-7 frames 1 and 2).
        #[arg(long, num_args = 1..)]
        tensors: Vec<PathBuf>,
        /// Timed frames.
        #[arg(long, default_value_t = 10)]
        frames: usize,
        /// Untimed frames after the first (graph compile) frame.
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        /// Also run the Future Feature Predictor.
        #[arg(long)]
        future_bev: bool,
        /// Write the report as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Numeric precision: f32, or f16 (f16 weights and backbone activations, f32 sums; needs
        /// SHADER_F16).
        #[arg(long, default_value = "f32")]
        precision: Precision,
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
    },
    /// Time the candidate kernel tiles of each shape class on this adapter, print each one's
    /// GFLOP/s and the winner, and cache the table for `--autotune cached` (unless --no-cache).
    Tune {
        /// Also write the measurements as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Long run that must stay flat: N frames over S scenes through one session, host and GPU
    /// memory sampled, scene-start frames checked bit for bit against the first; exits non-zero on
    /// growth beyond the tolerances or on any mismatch. Without --weights: synthetic seed-7 weights
    /// and frames (tests/golden/seed7).
    Soak {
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
    },
    /// Open-loop planning metrics (L2, collision rate; ssr-head.md §6): score given plans with
    /// --predictions, or run the model with --weights first.
    Eval {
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
        /// With --weights: numeric precision of the model run (f32 or f16).
        #[arg(long, default_value = "f32")]
        precision: Precision,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Info { weights, json } => info(&cli.device, weights, json),
        Command::Infer { weights, tensors, scene, out, future_bev, dump, png, quiet, precision } => {
            match scene.as_deref() {
                Some(dir) if tensors.is_empty() => {
                    infer_scene(&cli.device, &weights, dir, &out, future_bev, dump, png, quiet, precision)
                }
                Some(_) => anyhow::bail!("give either --tensors or --scene, not both"),
                None => infer(&cli.device, &weights, &tensors, None, &out, future_bev, dump, precision),
            }
        }
        Command::Export { scene, out, quiet } => export(&scene, &out, quiet),
        Command::Demo { weights, scene, out, quiet, precision } => {
            demo(&cli.device, weights, scene, &out, quiet, precision)
        }
        Command::Bench {
            weights,
            tensors,
            frames,
            warmup,
            future_bev,
            json,
            precision,
            peak_gflops,
            peak_gbs,
            per_dispatch,
        } => {
            let peaks = peak_gflops.map(|gflops| ssr_gpu::bench::Peaks {
                gflops,
                gbytes_per_s: peak_gbs.unwrap_or(0.0),
                source: "--peak-gflops/--peak-gbs".into(),
            });
            bench(&cli.device, weights, &tensors, frames, warmup, future_bev, json, precision, peaks, per_dispatch)
        }
        Command::Eval { weights, predictions, scene, out, png, precision } => {
            eval(&cli.device, weights, predictions, &scene, out, png, precision)
        }
        Command::Tune { json } => tune(&cli.device, json),
        Command::Soak { weights, frames, scenes, every, host_tolerance_mib, gpu_tolerance_mib, json } => {
            let opts = ssr_gpu::soak::SoakOptions {
                frames,
                scenes,
                every,
                host_tolerance: host_tolerance_mib << 20,
                gpu_tolerance: gpu_tolerance_mib << 20,
            };
            soak(&cli.device, weights, &opts, json)
        }
    }
}

/// `infer --tensors F1 F2 … --out DIR`: one session over the frames in the given order, one
/// `DIR/<stem>.out.safetensors` per frame (io.md §3, §5).
#[allow(clippy::too_many_arguments)]
fn infer(
    dev: &DeviceArgs,
    weights: &std::path::Path,
    tensors: &[PathBuf],
    scene: Option<&std::path::Path>,
    out: &std::path::Path,
    future_bev: bool,
    dump: Vec<String>,
    precision: Precision,
) -> anyhow::Result<()> {
    use ssr_gpu::engine::Engine;
    use ssr_gpu::io::frame_bundle::{output_path, read_frame_bundle, write_output_bundle};
    if scene.is_some() {
        anyhow::bail!("`infer --scene` is not implemented yet; convert the scene to frame bundles and use --tensors");
    }
    if tensors.is_empty() {
        anyhow::bail!("`infer` needs --tensors F1.safetensors [F2 …] (or --scene DIR)");
    }
    std::fs::create_dir_all(out)
        .map_err(|e| anyhow::anyhow!("cannot create output directory {}: {e}", out.display()))?;
    let dump: Vec<String> = dump.into_iter().map(|d| d.trim().to_string()).filter(|d| !d.is_empty()).collect();
    let opts = EngineOptions { future_bev, dumps: dump, precision, ..dev.engine_options()? };
    let t0 = std::time::Instant::now();
    let engine = Engine::new(weights, opts)?;
    let ready = t0.elapsed().as_secs_f64();
    eprintln!("engine ({precision}) ready on {} in {ready:.1} s", engine.context().describe());
    let mut session = engine.session()?;
    for f in tensors {
        let frame = read_frame_bundle(f)?;
        if let Some(w) = ssr_gpu::io::scene::can_bus_rotation_warning(&f.display().to_string(), &frame.can_bus) {
            eprintln!("warning: {w}");
        }
        let t = std::time::Instant::now();
        let o = session.run(&frame).map_err(|e| anyhow::anyhow!("{}: {e}", f.display()))?;
        let path = output_path(out, f);
        write_output_bundle(&path, &o)?;
        let end = &o.trajectory[10..12];
        println!(
            "{} -> {} ({:.1} s, command {}, history {}, plan end ({:.2}, {:.2}) m)",
            f.display(),
            path.display(),
            t.elapsed().as_secs_f64(),
            o.k_cmd,
            o.history,
            end[0],
            end[1]
        );
    }
    Ok(())
}

/// `demo`: the bundled scene (found next to the sources or the working directory) through
/// `infer --scene … --png`, with synthetic weights when none are given.
fn demo(
    dev: &DeviceArgs,
    weights: Option<PathBuf>,
    scene: Option<PathBuf>,
    out: &std::path::Path,
    quiet: bool,
    precision: Precision,
) -> anyhow::Result<()> {
    let scene = match scene {
        Some(s) => s,
        None => find_repo_file("assets/demo_scene")
            .ok_or_else(|| anyhow::anyhow!("bundled scene assets/demo_scene not found; pass --scene DIR"))?,
    };
    let (weights, _tmp) = weights_or_synthetic(weights, quiet)?;
    infer_scene(dev, &weights, &scene, out, false, Vec::new(), true, quiet, precision)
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

/// The given weights file, or the synthetic seed-7 weights written to a temporary directory that
/// lives as long as the returned guard.
fn weights_or_synthetic(weights: Option<PathBuf>, quiet: bool) -> anyhow::Result<(PathBuf, Option<TempDirGuard>)> {
    if let Some(w) = weights {
        return Ok((w, None));
    }
    let recipe = synthetic_recipe()?;
    let dir = std::env::temp_dir().join(format!("ssr-gpu-synthetic-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let guard = TempDirGuard(dir.clone());
    let w = dir.join("weights.safetensors");
    if !quiet {
        eprintln!(
            "no --weights: using SYNTHETIC weights (seed 7, generated in-process), so the plans are meaningless.\n\
             For real plans convert the released checkpoint once:\n\
             \x20 .venv/bin/python tools/convert_checkpoint.py ssr.pth weights/ssr.safetensors\n\
             and pass --weights weights/ssr.safetensors (or set SSR_GPU_WEIGHTS)."
        );
    }
    ssr_gpu::synthetic::write_weights_safetensors(&recipe, &w)
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", w.display()))?;
    Ok((w, Some(guard)))
}

/// `bench`: one engine, one session, frames cycled; prints the latency and per-stage table.
#[allow(clippy::too_many_arguments)]
fn bench(
    dev: &DeviceArgs,
    weights: Option<PathBuf>,
    tensors: &[PathBuf],
    frames: usize,
    warmup: usize,
    future_bev: bool,
    json: Option<PathBuf>,
    precision: Precision,
    peaks: Option<ssr_gpu::bench::Peaks>,
    per_dispatch: bool,
) -> anyhow::Result<()> {
    use ssr_gpu::engine::{Engine, Frame};
    let (weights, _tmp) = weights_or_synthetic(weights, false)?;
    let inputs: Vec<Frame> = if tensors.is_empty() {
        synthetic_frames(&["frame1", "frame2"])?
    } else {
        tensors.iter().map(|p| Ok(ssr_gpu::io::frame_bundle::read_frame_bundle(p)?)).collect::<anyhow::Result<_>>()?
    };
    let t = std::time::Instant::now();
    let opts = EngineOptions { future_bev, precision, ..dev.engine_options()? };
    let engine = Engine::new(&weights, opts)?;
    let build_ms = t.elapsed().as_secs_f64() * 1e3;
    let report = ssr_gpu::bench::run(
        &engine,
        &inputs,
        &ssr_gpu::bench::BenchOptions { warmup, frames, peaks, per_dispatch },
        build_ms,
    )?;
    print!("{}", report.table());
    if let Some(path) = json {
        ssr_gpu::io::atomic::write_atomic(&path, serde_json::to_string_pretty(&report)?.as_bytes())
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    }
    Ok(())
}

/// `tune`: run the tile autotuner, print its table, cache the result (and the pipelines).
fn tune(dev: &DeviceArgs, json: Option<PathBuf>) -> anyhow::Result<()> {
    use ssr_gpu::kernels::registry::KernelRegistry;
    use ssr_gpu::kernels::tuning::{load_or_tune, TuneOptions};
    let ctx = GpuContext::new(&dev.options()?)?;
    eprintln!("tuning on {}", ctx.describe());
    let dir = if dev.no_cache { None } else { ssr_gpu::kernels::registry::default_cache_dir() };
    let registry = match &dir {
        Some(d) => KernelRegistry::with_disk_cache(&ctx, d),
        None => KernelRegistry::new(&ctx),
    };
    let (_, _, report) =
        load_or_tune(&ctx, &registry, Autotune::Force, dir.as_deref(), &TuneOptions::for_class(ctx.class))?;
    let report = report.ok_or_else(|| anyhow::anyhow!("the tuner returned no measurements"))?;
    print!("{}", report.table_text());
    match &dir {
        Some(d) => println!("cached in {} (used by --autotune cached)", d.display()),
        None => println!("not cached (--no-cache)"),
    }
    if let Err(e) = registry.save_cache() {
        eprintln!("warning: could not save the pipeline cache: {e}");
    }
    if let Some(path) = json {
        ssr_gpu::io::atomic::write_atomic(&path, serde_json::to_string_pretty(&report)?.as_bytes())
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    }
    Ok(())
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

/// `soak`: one engine, one session, synthetic frames 1-3 cycled within each scene.
fn soak(
    dev: &DeviceArgs,
    weights: Option<PathBuf>,
    opts: &ssr_gpu::soak::SoakOptions,
    json: Option<PathBuf>,
) -> anyhow::Result<()> {
    use ssr_gpu::engine::Engine;
    let (weights, _tmp) = weights_or_synthetic(weights, false)?;
    let base = synthetic_frames(&["frame1", "frame2", "frame3"])?;
    let engine = Engine::new(&weights, dev.engine_options()?)?;
    eprintln!("soak: {} frames, {} scenes on {}", opts.frames, opts.scenes, engine.context().describe());
    let report = ssr_gpu::soak::run(&engine, &base, opts, |s| eprintln!("{}", s.line()), |_, _| {})?;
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
    if let Some(path) = json {
        ssr_gpu::io::atomic::write_atomic(&path, serde_json::to_string_pretty(&report)?.as_bytes())
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    }
    Ok(())
}

struct TempDirGuard(PathBuf);
impl Drop for TempDirGuard {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// `infer --scene DIR --out OUT [--png] [--quiet]`: scene directory (io.md §4) → one session
/// over its frames; a JSON line per frame on stdout, outputs as `ssr_gpu::io::scene_run` lists.
#[allow(clippy::too_many_arguments)]
fn infer_scene(
    dev: &DeviceArgs,
    weights: &std::path::Path,
    dir: &std::path::Path,
    out: &std::path::Path,
    future_bev: bool,
    dump: Vec<String>,
    png: bool,
    quiet: bool,
    precision: Precision,
) -> anyhow::Result<()> {
    use ssr_gpu::engine::Engine;
    use ssr_gpu::io::{scene::Scene, scene_run::run_scene};
    use std::io::IsTerminal;
    let scene = Scene::load(dir)?;
    let dump: Vec<String> = dump.into_iter().map(|d| d.trim().to_string()).filter(|d| !d.is_empty()).collect();
    let opts = EngineOptions { future_bev, dumps: dump, precision, ..dev.engine_options()? };
    let t0 = std::time::Instant::now();
    let engine = Engine::new(weights, opts)?;
    if !quiet {
        let ready = t0.elapsed().as_secs_f64();
        eprintln!("engine ({precision}) ready on {} in {ready:.1} s", engine.context().describe());
    }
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
    let reports = run_scene(&mut session, &scene, out, png, |r| {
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
    if !quiet {
        eprintln!(
            "{} frames -> {} (results.jsonl, predictions.json{})",
            reports.len(),
            out.display(),
            if png { ", PNGs" } else { "" }
        );
    }
    Ok(())
}

/// `export --scene DIR --out OUT`: scene directory → frame bundles (`ssr_gpu::io::export`).
fn export(dir: &std::path::Path, out: &std::path::Path, quiet: bool) -> anyhow::Result<()> {
    use ssr_gpu::io::{export::export_scene, scene::Scene};
    let scene = Scene::load(dir)?;
    let n = scene.frames.len();
    let reports = export_scene(&scene, out, |r| {
        println!("{}", r.to_json());
        if let Some(w) = &r.warning {
            eprintln!("warning: {w}");
        }
        if !quiet {
            eprintln!("frame {}/{n} {}: {:.0} ms", r.index + 1, r.token, r.load_ms + r.write_ms);
        }
    })?;
    if !quiet {
        eprintln!("{} frame bundles -> {}", reports.len(), out.display());
    }
    Ok(())
}

fn info(dev: &DeviceArgs, weights: Option<PathBuf>, json: bool) -> anyhow::Result<()> {
    let opts = dev.options()?;
    let adapters = device::enumerate_adapters(opts.backend);
    let ctx = GpuContext::new(&opts)?;
    let c = &ctx.caps;
    let summary = match &weights {
        Some(p) => Some(Weights::open(p, &model_keys(), &LoadOptions::default())?.summary()),
        None => None,
    };
    if json {
        let v = serde_json::json!({
            "adapters": adapters,
            "chosen": device::AdapterSummary::from(&ctx.adapter_info),
            "class": ctx.class.name(),
            "class_forced": ctx.class_forced(),
            "features": {
                "shader_f16": c.shader_f16, "subgroups": c.subgroups, "timestamps": c.timestamps,
                "timestamps_inside_passes": c.timestamps_inside_passes, "pipeline_cache": c.pipeline_cache,
            },
            "limits": {
                "max_storage_buffer_binding_size": c.max_storage_buffer_binding_size,
                "max_buffer_size": c.max_buffer_size,
                "max_storage_buffers_per_shader_stage": c.max_storage_buffers_per_shader_stage,
                "max_compute_workgroup_storage_size": c.max_compute_workgroup_storage_size,
                "max_compute_invocations_per_workgroup": c.max_compute_invocations_per_workgroup,
                "max_compute_workgroups_per_dimension": c.max_compute_workgroups_per_dimension,
            },
            "weights": summary.as_ref().map(|s| serde_json::json!({
                "path": s.path, "tensors": s.tensors, "data_bytes": s.data_bytes,
                "per_dtype": s.per_dtype, "future_predictor": s.future_predictor,
            })),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("adapters:");
    for a in &adapters {
        println!("  {} ({}, {}, driver {} {})", a.name, a.backend, a.device_type, a.driver, a.driver_info);
    }
    println!("chosen: {}", ctx.describe());
    let why =
        if ctx.class_forced() { "forced by --adapter-class / SSR_GPU_ADAPTER_CLASS" } else { "from the device type" };
    println!("class: {} ({why}): decides the kernel tiles and code paths", ctx.class.name());
    println!(
        "features: shader_f16={} subgroups={} timestamps={} timestamps_inside_passes={} pipeline_cache={}",
        c.shader_f16, c.subgroups, c.timestamps, c.timestamps_inside_passes, c.pipeline_cache
    );
    println!("limits (as requested by the engine):");
    println!("  max_storage_buffer_binding_size {}", c.max_storage_buffer_binding_size);
    println!("  max_buffer_size {}", c.max_buffer_size);
    println!("  max_storage_buffers_per_shader_stage {}", c.max_storage_buffers_per_shader_stage);
    println!("  max_compute_workgroup_storage_size {}", c.max_compute_workgroup_storage_size);
    println!("  max_compute_invocations_per_workgroup {}", c.max_compute_invocations_per_workgroup);
    println!("  max_compute_workgroups_per_dimension {}", c.max_compute_workgroups_per_dimension);
    if let Some(s) = summary {
        print!("{s}");
    }
    Ok(())
}

/// `eval`: score plans against the scenes' ground truth (ssr-head.md §6, io.md §5).
fn eval(
    dev: &DeviceArgs,
    weights: Option<PathBuf>,
    predictions: Option<PathBuf>,
    scenes: &[PathBuf],
    out: Option<PathBuf>,
    png: Option<PathBuf>,
    precision: Precision,
) -> anyhow::Result<()> {
    use ssr_gpu::eval;
    let report = match (weights, predictions) {
        (Some(_), Some(_)) => anyhow::bail!(
            "give either --weights (run the model on the scenes, then score) or --predictions (score given plans), not both"
        ),
        (None, None) => anyhow::bail!("eval needs --predictions PRED.json (score given plans) or --weights W.safetensors (run the model first)"),
        (None, Some(p)) => eval::evaluate_files(&p, scenes)?,
        (Some(w), None) => {
            let preds = predict_scenes(dev, &w, scenes, precision)?;
            eval::evaluate_predictions(&preds, scenes)?
        }
    };
    eval::write_outputs(&report, out.as_deref(), png.as_deref())?;
    print!("{}", eval::render_table(&report));
    for p in out.iter().chain(png.iter()) {
        println!("wrote {}", p.display());
    }
    Ok(())
}

/// `eval --weights`: one engine, a fresh session per scene directory (temporal state never crosses
/// scene files), the selected plan of every frame.
fn predict_scenes(
    dev: &DeviceArgs,
    weights: &std::path::Path,
    scenes: &[PathBuf],
    precision: Precision,
) -> anyhow::Result<ssr_gpu::eval::Predictions> {
    use ssr_gpu::engine::Engine;
    use ssr_gpu::io::{preprocess::load_frame, scene::Scene};
    let engine = Engine::new(weights, EngineOptions { precision, ..dev.engine_options()? })?;
    let mut preds = ssr_gpu::eval::Predictions { path: weights.to_path_buf(), ..Default::default() };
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
