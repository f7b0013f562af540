//! The `ssr-gpu` command line: parse, call the library, print. Errors are printed with their
//! cause chain and the process exits non-zero; nothing here panics on bad input.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};

use ssr_gpu::device::{self, BackendChoice, DeviceOptions, GpuContext};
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
}

impl DeviceArgs {
    fn options(&self) -> anyhow::Result<DeviceOptions> {
        Ok(DeviceOptions {
            adapter: self.adapter.clone(),
            backend: self.backend.as_deref().map(BackendChoice::parse).transpose()?,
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
    },
    /// The main job on the bundled default input.
    Demo,
    /// Latency benchmark of the whole frame and per stage.
    Bench {
        #[arg(long)]
        weights: Option<PathBuf>,
        #[arg(long, default_value_t = 10)]
        frames: usize,
    },
    /// Open-loop planning metrics (L2, collision rate).
    Eval {
        #[arg(long)]
        weights: Option<PathBuf>,
        #[arg(long)]
        scene: Vec<PathBuf>,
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
        Command::Infer { .. } => anyhow::bail!("`infer` is not implemented yet (the model graph lands with issues 4-6)"),
        Command::Demo => anyhow::bail!("`demo` is not implemented yet (it lands with the end-to-end model, issue 7)"),
        Command::Bench { .. } => anyhow::bail!("`bench` is not implemented yet (issue 8); `cargo bench` measures kernels"),
        Command::Eval { .. } => anyhow::bail!("`eval` is not implemented yet (issue 10)"),
    }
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
