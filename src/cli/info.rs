//! `ssr-gpu info`: the adapters, the chosen one's class, features and limits; with --weights, a
//! strict check and summary of the file.

use std::path::PathBuf;

use clap::Args;

use ssr_gpu::device::{self, GpuContext};
use ssr_gpu::model::keys::model_keys;
use ssr_gpu::weights::{LoadOptions, Weights};

use super::DeviceArgs;

/// Adapters, the chosen adapter's features and limits; with --weights, a summary of the file.
#[derive(Args)]
pub struct InfoArgs {
    /// A weights file to check strictly and summarise.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Print JSON instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(dev: &DeviceArgs, a: InfoArgs) -> anyhow::Result<()> {
    let opts = dev.options()?;
    let adapters = device::enumerate_adapters(opts.backend);
    let ctx = GpuContext::new(&opts)?;
    let c = &ctx.caps;
    let summary = match &a.weights {
        Some(p) => Some(Weights::open(p, &model_keys(), &LoadOptions::default())?.summary()),
        None => None,
    };
    if a.json {
        let mut v = ctx.summary_json();
        v["adapters"] = serde_json::json!(adapters);
        v["weights"] = serde_json::json!(summary.as_ref().map(|s| serde_json::json!({
            "path": s.path, "tensors": s.tensors, "data_bytes": s.data_bytes,
            "per_dtype": s.per_dtype, "future_predictor": s.future_predictor,
        })));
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
