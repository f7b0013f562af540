//! The kernel registry: WGSL sources from `shaders/`, specialised by compile-time constants
//! injected as a small header, compiled once into pipelines cached by kernel + variant.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::sync::{Arc, Mutex};

use crate::device::GpuContext;
use crate::error::{Error, Result};

/// The shader files, one concern each. Adding a kernel family means adding its file here.
fn shader_source(name: &str) -> Option<&'static str> {
    Some(match name {
        "activation" => include_str!("../../shaders/activation.wgsl"),
        "block_bias" => include_str!("../../shaders/block_bias.wgsl"),
        "tile_quads" => include_str!("../../shaders/tile_quads.wgsl"),
        "grid_index" => include_str!("../../shaders/grid_index.wgsl"),
        "winograd_tile" => include_str!("../../shaders/winograd_tile.wgsl"),
        "matmul" => include_str!("../../shaders/matmul.wgsl"),
        "elementwise" => include_str!("../../shaders/elementwise.wgsl"),
        "layer_norm" => include_str!("../../shaders/layer_norm.wgsl"),
        "group_norm" => include_str!("../../shaders/group_norm.wgsl"),
        "softmax" => include_str!("../../shaders/softmax.wgsl"),
        "permute" => include_str!("../../shaders/permute.wgsl"),
        "conv2d" => include_str!("../../shaders/conv2d.wgsl"),
        "max_pool" => include_str!("../../shaders/max_pool.wgsl"),
        "im2col" => include_str!("../../shaders/im2col.wgsl"),
        "deformable_sampling" => include_str!("../../shaders/deformable_sampling.wgsl"),
        "attention" => include_str!("../../shaders/attention.wgsl"),
        "non_finite" => include_str!("../../shaders/non_finite.wgsl"),
        "winograd_input" => include_str!("../../shaders/winograd_input.wgsl"),
        "winograd_output" => include_str!("../../shaders/winograd_output.wgsl"),
        _ => return None,
    })
}

pub use crate::graph::kernel::{Define, KernelKey};

/// How a [`Define`] reads in the WGSL header of its variant.
fn define_wgsl(d: &Define) -> String {
    match d {
        Define::U32(n, v) => format!("const {n}: u32 = {v}u;"),
        Define::I32(n, v) => format!("const {n}: i32 = {v}i;"),
        Define::Bool(n, v) => format!("const {n}: bool = {v};"),
        Define::F32(n, bits) => {
            let v = f32::from_bits(*bits);
            format!("const {n}: f32 = bitcast<f32>({bits}u); // {v:e}")
        }
        Define::Type(n, t) => format!("alias {n} = {};", t.wgsl()),
    }
}

/// Rendering a variant into WGSL: the registry's side of a [`KernelKey`].
impl KernelKey {
    /// The value of Bool define `name` (what `//!if name` tests).
    fn bool_define(&self, name: &str) -> Result<bool> {
        self.defines
            .iter()
            .find_map(|d| match d {
                Define::Bool(n, v) if *n == name => Some(*v),
                _ => None,
            })
            .ok_or_else(|| Error::Graph(format!("{}: '//!if {name}' needs a Bool define {name}", self.label())))
    }

    /// The full WGSL text of this variant: header then the file.
    pub fn source(&self) -> Result<String> {
        let body =
            shader_source(self.shader).ok_or_else(|| Error::Graph(format!("unknown shader '{}'", self.shader)))?;
        let mut s = String::new();
        if self.f16 {
            s.push_str("enable f16;\n");
        }
        let mut seen = std::collections::HashSet::new();
        for d in &self.defines {
            if !seen.insert(d.name()) {
                return Err(Error::Graph(format!("{}: constant {} defined twice", self.label(), d.name())));
            }
            let _ = writeln!(s, "{}", define_wgsl(d));
        }
        // `//!include NAME` pulls in a shared snippet (e.g. the activation functions);
        // `//!if FLAG` / `//!else` / `//!endif` keep or drop lines by a Bool define of the variant
        // (for what a const cannot choose: a binding's element type, say vec4 or scalar).
        let mut active: Vec<bool> = Vec::new();
        let on = |active: &[bool]| active.last().copied().unwrap_or(true);
        for line in body.lines() {
            let t = line.trim();
            if let Some(flag) = t.strip_prefix("//!if ") {
                let v = self.bool_define(flag.trim())?;
                active.push(on(&active) && v);
                continue;
            }
            if t == "//!else" || t == "//!endif" {
                let top =
                    active.pop().ok_or_else(|| Error::Graph(format!("{}: '{t}' without '//!if'", self.label())))?;
                if t == "//!else" {
                    active.push(on(&active) && !top);
                }
                continue;
            }
            if !on(&active) {
                continue;
            }
            if let Some(name) = t.strip_prefix("//!gen ") {
                let name = name.trim();
                let code =
                    self.generated.iter().find(|(n, _)| *n == name).ok_or_else(|| {
                        Error::Graph(format!("{}: no generated code for '//!gen {name}'", self.label()))
                    })?;
                s.push_str(&code.1);
                s.push('\n');
                continue;
            }
            match t.strip_prefix("//!include ") {
                Some(inc) => {
                    let inc = inc.trim();
                    let src = shader_source(inc)
                        .ok_or_else(|| Error::Graph(format!("{}: unknown include '{inc}'", self.label())))?;
                    s.push_str(src);
                }
                None => s.push_str(line),
            }
            s.push('\n');
        }
        if !active.is_empty() {
            return Err(Error::Graph(format!("{}: '//!if' without '//!endif'", self.label())));
        }
        Ok(s)
    }
}

/// Compiled pipelines, created on first use and shared by every graph of the engine.
pub struct KernelRegistry {
    pipelines: Mutex<HashMap<KernelKey, Arc<wgpu::ComputePipeline>>>,
    cache: Option<wgpu::PipelineCache>,
    /// Where the pipeline cache is persisted, if anywhere.
    cache_file: Option<std::path::PathBuf>,
    /// Bytes of cache data read from `cache_file` at start (0: cold start).
    loaded_bytes: usize,
    /// Label and seconds of every pipeline compiled so far, in order (what start-up time goes to).
    /// (label, compile seconds, WGSL bytes) per compiled pipeline, in compile order.
    compile_log: Mutex<Vec<(String, f64, usize)>>,
}

/// Default directory of the on-disk pipeline cache: `$SSR_GPU_CACHE_DIR`, else
/// `$XDG_CACHE_HOME/ssr-gpu`, else `~/.cache/ssr-gpu`.
pub fn default_cache_dir() -> Option<std::path::PathBuf> {
    let env = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty()).map(std::path::PathBuf::from);
    env("SSR_GPU_CACHE_DIR")
        .or_else(|| env("XDG_CACHE_HOME").map(|d| d.join("ssr-gpu")))
        .or_else(|| env("HOME").map(|h| h.join(".cache").join("ssr-gpu")))
}

impl crate::graph::kernel::Pipelines for KernelRegistry {
    fn precompile(&self, ctx: &GpuContext, keys: &[&KernelKey]) -> Result<()> {
        KernelRegistry::precompile(self, ctx, keys.iter().copied())
    }

    fn pipeline(&self, ctx: &GpuContext, key: &KernelKey) -> Result<Arc<wgpu::ComputePipeline>> {
        self.get(ctx, key)
    }
}

impl KernelRegistry {
    pub fn new(ctx: &GpuContext) -> Self {
        Self::with_cache_data(ctx, None)
    }

    /// Use wgpu's pipeline cache (where the backend has one) seeded with `data` from an earlier
    /// [`KernelRegistry::cache_data`], so a second engine start skips the driver compile.
    pub fn with_cache_data(ctx: &GpuContext, data: Option<&[u8]>) -> Self {
        let cache = if ctx.caps.pipeline_cache {
            // SAFETY: `data` is only ever bytes that `cache_data` returned for an adapter with the
            // same pipeline_cache_key (the caller stores them under that key); wgpu validates the
            // header and falls back to an empty cache otherwise.
            Some(unsafe {
                ctx.device.create_pipeline_cache(&wgpu::PipelineCacheDescriptor {
                    label: Some("ssr-gpu pipelines"),
                    data,
                    fallback: true,
                })
            })
        } else {
            None
        };
        Self {
            pipelines: Mutex::new(HashMap::new()),
            cache,
            cache_file: None,
            loaded_bytes: 0,
            compile_log: Mutex::new(Vec::new()),
        }
    }

    /// A registry whose driver pipeline cache is loaded from, and saved to, a file in `dir` keyed
    /// by the adapter (wgpu's `pipeline_cache_key`). Backends without a pipeline cache (all but
    /// Vulkan today) get a plain registry. A missing, stale or corrupt file only means a cold start:
    /// wgpu validates the data and falls back to an empty cache.
    pub fn with_disk_cache(ctx: &GpuContext, dir: &std::path::Path) -> Self {
        let key = if ctx.caps.pipeline_cache { wgpu::util::pipeline_cache_key(&ctx.adapter_info) } else { None };
        let Some(key) = key else {
            return Self::new(ctx);
        };
        let file = dir.join(format!("{key}.bin"));
        let data = std::fs::read(&file).ok();
        let mut r = Self::with_cache_data(ctx, data.as_deref());
        r.cache_file = Some(file);
        r.loaded_bytes = data.map_or(0, |d| d.len());
        r
    }

    /// The file the pipeline cache is loaded from and saved to (None: not persisted).
    pub fn cache_file(&self) -> Option<&std::path::Path> {
        self.cache_file.as_deref()
    }

    /// Bytes of pipeline-cache data read from disk when the registry was made (0: cold start, or
    /// no disk cache). The driver may still reject them as stale; it then starts empty.
    pub fn loaded_cache_bytes(&self) -> usize {
        self.loaded_bytes
    }

    /// Write the pipeline cache to its file (write to a temporary name, then rename). Returns the
    /// bytes written, or 0 when there is nothing to persist.
    pub fn save_cache(&self) -> std::io::Result<usize> {
        let (Some(file), Some(data)) = (&self.cache_file, self.cache_data()) else {
            return Ok(0);
        };
        if let Some(dir) = file.parent() {
            std::fs::create_dir_all(dir)?;
        }
        crate::io::atomic::write_atomic(file, &data)?;
        Ok(data.len())
    }

    /// Bytes to persist for the next start (None if the backend has no pipeline cache).
    pub fn cache_data(&self) -> Option<Vec<u8>> {
        self.cache.as_ref().and_then(|c| c.get_data())
    }

    /// Label and compile seconds (shader module + pipeline creation) of each pipeline compiled so
    /// far, in compile order.
    pub fn compile_times(&self) -> Vec<(String, f64)> {
        self.compile_records().into_iter().map(|(l, t, _)| (l, t)).collect()
    }

    /// Label, compile seconds and WGSL size in bytes (header, includes and generated code
    /// included) of each pipeline compiled so far, in compile order: what a cold first frame is
    /// made of (`ssr-gpu bench --json`'s `compiles`).
    pub fn compile_records(&self) -> Vec<(String, f64, usize)> {
        self.compile_log.lock().map(|l| l.clone()).unwrap_or_default()
    }

    /// Number of distinct pipelines compiled so far.
    pub fn len(&self) -> usize {
        self.pipelines.lock().map(|p| p.len()).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// How many threads [`precompile`](Self::precompile) uses for `n` pipelines on `ctx`: up to
    /// `available_parallelism` (at most 8), and 1 on GL. wgpu-hal's GLES backend funnels every call
    /// into its one GL context through a lock that panics after a 6 s wait ("Could not lock adapter
    /// context", CONTEXT_LOCK_TIMEOUT_SECS in wgpu-hal 30's gles/egl.rs), and one shader compile on
    /// a busy machine with a cold Mesa cache can hold it longer. wgpu 30 reports no capability
    /// that says whether pipeline creation may run in parallel (neither a Feature nor a
    /// DownlevelFlag), so the backend decides; GL gains nothing from threads anyway, since that lock
    /// serialises the compiles.
    pub fn compile_threads(ctx: &GpuContext, n: usize) -> usize {
        if ctx.adapter_info.backend == wgpu::Backend::Gl {
            return 1.min(n);
        }
        std::thread::available_parallelism().map_or(1, |p| p.get()).min(n).min(8)
    }

    /// Compile every pipeline of `keys` that is not compiled yet, on
    /// [`compile_threads`](Self::compile_threads) threads. Pipeline creation is CPU work in the
    /// driver (lavapipe JIT-compiles each one with LLVM; times in docs/perf.md, session 7), so a
    /// plan's first compile scales with the cores. An error is the one [`get`](Self::get) gives for the first failing
    /// key in `keys`' order, so a failure reads the same as when the keys are compiled one by one;
    /// a worker that panics (a driver bug) is an [`Error::WorkerPanic`].
    pub fn precompile<'k>(&self, ctx: &GpuContext, keys: impl IntoIterator<Item = &'k KernelKey>) -> Result<()> {
        let mut todo: Vec<&KernelKey> = Vec::new();
        {
            let have = self.pipelines.lock().map_err(|_| poisoned())?;
            for k in keys {
                if !have.contains_key(k) && !todo.contains(&k) {
                    todo.push(k);
                }
            }
        }
        let threads = Self::compile_threads(ctx, todo.len());
        if threads <= 1 {
            return todo.into_iter().try_for_each(|k| self.get(ctx, k).map(|_| ()));
        }
        let next = std::sync::atomic::AtomicUsize::new(0);
        let failures: Mutex<Vec<(usize, Error)>> = Mutex::new(Vec::new());
        let panicked = std::thread::scope(|s| {
            let workers: Vec<_> = (0..threads)
                .map(|_| {
                    s.spawn(|| {
                        crate::error::fault::hit(crate::error::fault::Worker::PipelineCompile);
                        loop {
                            let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                            let Some(k) = todo.get(i) else { break };
                            if let Err(e) = self.get(ctx, k) {
                                if let Ok(mut f) = failures.lock() {
                                    f.push((i, e));
                                }
                            }
                        }
                    })
                })
                .collect();
            // Every worker is joined here (a panicked one too), so the scope itself never panics.
            crate::error::join_all(workers)
        });
        if let Some(payload) = panicked {
            return Err(Error::worker_panic("pipeline compile", payload));
        }
        let mut failures = failures.into_inner().map_err(|_| poisoned())?;
        failures.sort_by_key(|(i, _)| *i);
        failures.into_iter().next().map_or(Ok(()), |(_, e)| Err(e))
    }

    /// The pipeline of `key`, compiling it on first use.
    pub fn get(&self, ctx: &GpuContext, key: &KernelKey) -> Result<Arc<wgpu::ComputePipeline>> {
        if let Some(p) = self.pipelines.lock().map_err(|_| poisoned())?.get(key) {
            return Ok(p.clone());
        }
        if key.f16 && !ctx.caps.shader_f16 {
            return Err(Error::MissingFeature(format!(
                "kernel {} needs SHADER_F16, which adapter '{}' does not offer; use --precision f32",
                key.label(),
                ctx.adapter_info.name
            )));
        }
        let src = key.source()?;
        let wgsl_bytes = src.len();
        let label = key.label();
        let t0 = std::time::Instant::now();
        let pipeline = ctx
            .scoped(&label, || {
                let module = ctx.device.create_shader_module(wgpu::ShaderModuleDescriptor {
                    label: Some(&label),
                    source: wgpu::ShaderSource::Wgsl(src.into()),
                });
                ctx.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(&label),
                    layout: None,
                    module: &module,
                    entry_point: Some(key.entry),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants: &[],
                        zero_initialize_workgroup_memory: false,
                    },
                    cache: self.cache.as_ref(),
                })
            })
            .map_err(|e| match e {
                Error::Device(m) => Error::Shader { kernel: label.clone(), message: m },
                other => other,
            })?;
        let p = Arc::new(pipeline);
        self.compile_log.lock().map_err(|_| poisoned())?.push((label, t0.elapsed().as_secs_f64(), wgsl_bytes));
        self.pipelines.lock().map_err(|_| poisoned())?.insert(key.clone(), p.clone());
        Ok(p)
    }
}

fn poisoned() -> Error {
    Error::Graph("kernel registry lock poisoned".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matmul_key(vec4: Option<bool>) -> KernelKey {
        // The tile-load flags are set; VEC4_OUT is the one under test.
        let mut d = vec![Define::U32("BM", 64), Define::Bool("VEC4_A", false), Define::Bool("VEC4_B", false)];
        d.extend(vec4.map(|v| Define::Bool("VEC4_OUT", v)));
        ["acc_decl", "tile_loads", "acc_step", "acc_store"]
            .into_iter()
            .fold(KernelKey::new("matmul", "main", d), |k, g| k.with_generated(g, String::new()))
    }

    /// `//!if` keeps the branch its Bool define selects (and only that one); a missing define is an
    /// error naming it.
    #[test]
    fn conditional_blocks_follow_their_define() {
        let vec4 = matmul_key(Some(true)).source().unwrap();
        assert!(vec4.contains("var<storage, read_write> c: array<vec4<C_T>>;"), "{vec4}");
        assert!(!vec4.contains("var<storage, read_write> c: array<C_T>;"));
        assert!(!vec4.lines().any(|l| l.trim_start().starts_with("//!")), "a directive line left in:\n{vec4}");
        let scalar = matmul_key(Some(false)).source().unwrap();
        assert!(scalar.contains("var<storage, read_write> c: array<C_T>;"));
        assert!(!scalar.contains("array<vec4<C_T>>"));
        assert!(scalar.contains("fn store1("));
        let e = matmul_key(None).source().unwrap_err().to_string();
        assert!(e.contains("VEC4_OUT"), "{e}");
    }
}
