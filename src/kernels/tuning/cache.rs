//! The tuner's JSON cache: one file per adapter, keyed by adapter, driver, crate version and a
//! hash of the candidate lists and problems ([`TuneKey`]); a key that does not match is re-tuned,
//! never an error.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{tune, Autotune, Candidates, TileSource, TileTable, TuneOptions, TuneReport};
use crate::device::GpuContext;
use crate::error::Result;
use crate::kernels::registry::KernelRegistry;

/// What a cached result is valid for.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TuneKey {
    pub adapter: String,
    pub backend: String,
    pub driver: String,
    pub driver_info: String,
    pub crate_version: String,
    pub candidates: String,
}

impl TuneKey {
    pub fn new(ctx: &GpuContext, candidates: &Candidates) -> Self {
        let i = &ctx.adapter_info;
        Self {
            adapter: i.name.clone(),
            backend: format!("{:?}", i.backend),
            driver: i.driver.clone(),
            driver_info: i.driver_info.clone(),
            crate_version: env!("CARGO_PKG_VERSION").to_string(),
            candidates: candidates.hash(),
        }
    }
}

#[derive(Serialize, Deserialize)]
struct CacheFile {
    key: TuneKey,
    report: TuneReport,
}

/// The cache file of an adapter in `dir` (one per adapter name, so two GPUs don't evict each other).
pub fn cache_path(dir: &Path, ctx: &GpuContext) -> PathBuf {
    let name: String =
        ctx.adapter_info.name.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '_' }).take(64).collect();
    dir.join(format!("tiles-{name}.json"))
}

/// The cached report in `file` if it exists, parses and was made for `key`; None otherwise.
pub fn load_cached(file: &Path, key: &TuneKey) -> Option<TuneReport> {
    let text = std::fs::read_to_string(file).ok()?;
    let c: CacheFile = serde_json::from_str(&text).ok()?;
    (c.key == *key).then_some(c.report)
}

/// Write `report` for `key` to `file` (atomically).
pub fn save_cached(file: &Path, key: &TuneKey, report: &TuneReport) -> std::io::Result<()> {
    if let Some(dir) = file.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let c = CacheFile { key: key.clone(), report: report.clone() };
    let text = serde_json::to_string_pretty(&c).map_err(std::io::Error::other)?;
    crate::io::atomic::write_atomic(file, text.as_bytes())
}

/// The tile table for `mode`: defaults (Off), the cached result in `dir` when it matches this
/// adapter (Cached), or a fresh tune saved to `dir`. Without a `dir` nothing is cached. A cache
/// that cannot be written is a warning on stderr.
pub fn load_or_tune(
    ctx: &GpuContext,
    registry: &KernelRegistry,
    mode: Autotune,
    dir: Option<&Path>,
    opts: &TuneOptions,
) -> Result<(TileTable, TileSource, Option<TuneReport>)> {
    if mode == Autotune::Off {
        return Ok((TileTable::defaults(ctx.class), TileSource::Defaults, None));
    }
    let key = TuneKey::new(ctx, &opts.candidates);
    let file = dir.map(|d| cache_path(d, ctx));
    if mode == Autotune::Cached {
        if let Some(r) = file.as_deref().and_then(|f| load_cached(f, &key)) {
            return Ok((r.table.clone(), TileSource::Cache(file.expect("loaded from it")), Some(r)));
        }
    }
    let report = tune(ctx, registry, opts)?;
    if let Some(f) = &file {
        if let Err(e) = save_cached(f, &key, &report) {
            eprintln!("warning: could not save the tile tuning result to {}: {e}", f.display());
        }
    }
    Ok((report.table.clone(), TileSource::Tuned { seconds: report.seconds }, Some(report)))
}
