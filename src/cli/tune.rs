//! `ssr-gpu tune`: the tile autotuner's table, cached for `--autotune cached`.

use std::path::PathBuf;

use clap::Args;

use ssr_gpu::device::GpuContext;
use ssr_gpu::engine::Autotune;
use ssr_gpu::kernels::registry::{default_cache_dir, KernelRegistry};
use ssr_gpu::kernels::tuning::{load_or_tune, TuneOptions};

use super::DeviceArgs;

/// Time the candidate kernel tiles of each shape class on this adapter, print each one's
/// GFLOP/s and the winner, and cache the table for `--autotune cached` (unless --no-cache).
#[derive(Args)]
pub struct TuneArgs {
    /// Also write the measurements as JSON to this file.
    #[arg(long)]
    json: Option<PathBuf>,
}

pub fn run(dev: &DeviceArgs, a: TuneArgs) -> anyhow::Result<()> {
    let ctx = GpuContext::new(&dev.options()?)?;
    eprintln!("tuning on {}", ctx.describe());
    let dir = if dev.no_cache { None } else { default_cache_dir() };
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
    if let Some(path) = a.json {
        super::write_json(&path, &report)?;
    }
    Ok(())
}
