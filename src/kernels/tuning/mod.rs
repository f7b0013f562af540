//! Tile choice per shape class, and the per-adapter autotuner that fills it.
//!
//! A [`TileTable`] maps a few **shape classes** of the matmul and conv families to [`Tiles`]. The
//! default table is exactly the hand-picked choice ([`TileTable::defaults`], in
//! [`crate::kernels::tiles`] with the classes), so an untuned engine is unchanged. [`tune`] times a fixed candidate list per class on a reduced
//! problem of that class, checks every candidate's output against the CPU reference (a candidate
//! that is wrong, fails validation or fails to compile is never chosen), and keeps the fastest.
//! [`load_or_tune`] caches the result as JSON, keyed by adapter, driver, crate version and a hash
//! of the candidate lists and problems: anything that does not match is re-tuned, never an error.

use std::time::Instant;

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::device::{AdapterClass, GpuContext};
use crate::error::Result;
use crate::kernels::conv2d::{self, Conv2dOptions, FeatureMap, Layout, RefConv};
use crate::kernels::matmul::{self, Activation, BLayout, MatmulOptions};
use crate::kernels::registry::KernelRegistry;
pub use crate::kernels::tiles::{
    small_m_tiles, ConvClass, MatmulClass, TileTable, Tiles, CPU_WIDE_KXK_TILES, CPU_WIDE_TILES, SMALL_M,
};
use crate::kernels::Graph;
use crate::tensor::DType;

mod cache;
pub use cache::{cache_path, load_cached, load_or_tune, save_cached, TuneKey};

impl MatmulClass {
    /// The reduced problem (M, N, K) the tuner times: M is kept moderate so a run is ~0.13 GFLOP.
    fn problem(self) -> (usize, usize, usize) {
        match self {
            MatmulClass::NarrowN => (4096, 64, 256),
            MatmulClass::MidNShortK => (1024, 256, 256),
            MatmulClass::MidNOdd => (1024, 192, 256),
            MatmulClass::MidNLongK => (512, 256, 512),
            MatmulClass::WideN => (512, 512, 256),
        }
    }
}

/// Geometry of a tuning conv: (h, w, c_in, c_out, k), batch 1, stride 1, "same" padding.
type ConvProblem = (usize, usize, usize, usize, usize);

impl ConvClass {
    /// The reduced problem the tuner times.
    fn problem(self) -> ConvProblem {
        match self {
            ConvClass::Narrow1x1 => (48, 64, 256, 64, 1),
            ConvClass::NarrowKxK => (32, 48, 64, 64, 3),
            ConvClass::Wide1x1 => (32, 32, 256, 256, 1),
            ConvClass::WideKxK => (16, 32, 128, 128, 3),
        }
    }
}

/// The fixed candidate lists the tuner times (the class's default is always tried as well).
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Candidates {
    pub matmul: Vec<Tiles>,
    pub conv: Vec<Tiles>,
}

impl Candidates {
    pub fn for_class(class: AdapterClass) -> Self {
        let t = |bm, bn, tm, tn| Tiles { bm, bn, bk: 8, tm, tn };
        let list = match class {
            // One SIMD lane per invocation: big per-invocation blocks (docs/perf.md). The 16x32,
            // 32x16 and 32x32 blocks win on the big GEMMs but compile in 1.1-1.4 s each; 32x32
            // (in K steps of 4) and 32x16 are the wide classes' defaults (CPU_WIDE_TILES,
            // CPU_WIDE_KXK_TILES).
            AdapterClass::Cpu => vec![
                t(128, 128, 16, 16),
                t(256, 128, 16, 16),
                t(128, 256, 16, 16),
                t(256, 256, 16, 16),
                t(256, 64, 32, 8),
                t(128, 64, 16, 8),
                t(128, 256, 16, 32),
                t(256, 128, 32, 16),
                CPU_WIDE_TILES,
            ],
            AdapterClass::Gpu => {
                vec![t(128, 128, 8, 8), t(64, 64, 4, 4), t(128, 64, 8, 8), t(64, 128, 8, 8), t(32, 64, 4, 4)]
            }
        };
        let mut matmul = list.clone();
        // The 192-column class's CPU default; the tables of `tables()` then hold it for every class.
        if class == AdapterClass::Cpu {
            matmul.push(t(128, 192, 16, 12));
        }
        Self { matmul, conv: list }
    }

    /// One tile table per candidate, with every shape class set to it: between them these hold
    /// every (shape class, candidate) pair a tuning can pick, and each kernel's variant depends only
    /// on its own class's tiles, so the model built under each of them uses every variant a tuned
    /// engine can compile ([`crate::engine::Engine::kernel_variants`]). A family without
    /// candidates keeps `defaults` (the tuner tries only the default then). Whatever else the
    /// tuner comes to choose must be added here.
    pub fn tables(&self, defaults: &TileTable) -> Vec<TileTable> {
        fn pick<const N: usize>(list: &[Tiles], i: usize, default: [Tiles; N]) -> [Tiles; N] {
            list.get(i % list.len().max(1)).map_or(default, |&t| [t; N])
        }
        (0..self.matmul.len().max(self.conv.len()))
            .map(|i| TileTable {
                matmul: pick(&self.matmul, i, defaults.matmul),
                conv: pick(&self.conv, i, defaults.conv),
            })
            .collect()
    }

    /// Stable hash (FNV-1a) of the lists and the tuning problems: a change to either invalidates
    /// cached results.
    pub fn hash(&self) -> String {
        let problems: Vec<String> = MatmulClass::ALL
            .iter()
            .map(|c| format!("{:?}", c.problem()))
            .chain(ConvClass::ALL.iter().map(|c| format!("{:?}", c.problem())))
            .collect();
        let text = format!("{self:?}{problems:?}");
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in text.bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
        format!("{h:016x}")
    }
}

/// Environment variable the command line and the C ABI read the [`Autotune`] mode from.
pub const AUTOTUNE_ENV: &str = "SSR_GPU_AUTOTUNE";

/// How the engine gets its tile table.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Autotune {
    /// The hand-picked defaults (no tuning cost; the library's and the tests' default).
    #[default]
    Off,
    /// A cached tuning result for this adapter if there is one, else tune now and cache it.
    Cached,
    /// Tune now (and cache), ignoring any cached result.
    Force,
}

impl std::str::FromStr for Autotune {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "off" => Ok(Autotune::Off),
            "cached" => Ok(Autotune::Cached),
            "force" => Ok(Autotune::Force),
            _ => Err(format!("unknown autotune mode '{s}' (off, cached or force)")),
        }
    }
}

/// Where an engine's tile table came from.
#[derive(Clone, Debug, PartialEq)]
pub enum TileSource {
    Defaults,
    /// Loaded from this cache file.
    Cache(PathBuf),
    /// Tuned in this process, taking this many seconds.
    Tuned {
        seconds: f64,
    },
}

impl std::fmt::Display for TileSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TileSource::Defaults => write!(f, "defaults"),
            TileSource::Cache(p) => write!(f, "cache ({})", p.display()),
            TileSource::Tuned { seconds } => write!(f, "fresh tune ({seconds:.1} s)"),
        }
    }
}

/// One timed (or rejected) candidate.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CandidateResult {
    pub tiles: Tiles,
    /// Best of the timed runs, GFLOP/s (None when rejected).
    pub gflops: Option<f64>,
    /// Max |error| / max |reference| of the candidate's output.
    pub rel_error: Option<f64>,
    /// Why the candidate was not eligible (invalid tiles, compile failure, wrong output).
    pub rejected: Option<String>,
}

/// The outcome for one shape class.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ClassResult {
    pub class: String,
    /// The problem timed, e.g. "M=1024 N=256 K=256".
    pub problem: String,
    pub default: Tiles,
    pub winner: Tiles,
    pub candidates: Vec<CandidateResult>,
}

/// What [`tune`] measured.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TuneReport {
    pub table: TileTable,
    pub classes: Vec<ClassResult>,
    pub seconds: f64,
    /// Of `seconds`, the pipeline compiles of the candidates.
    pub compile_seconds: f64,
}

impl TuneReport {
    /// Per class, each candidate's GFLOP/s (or why it was rejected) and the winner.
    pub fn table_text(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        for c in &self.classes {
            let _ = writeln!(s, "{} ({}): winner {}, default {}", c.class, c.problem, c.winner, c.default);
            for r in &c.candidates {
                let what = match (&r.rejected, r.gflops) {
                    (Some(why), _) => format!("rejected: {why}"),
                    (None, Some(g)) => format!("{g:8.2} GFLOP/s"),
                    (None, None) => "not timed".to_string(),
                };
                let mark = if r.tiles == c.winner { " *" } else { "" };
                let _ = writeln!(s, "  {:<18} {what}{mark}", r.tiles.to_string());
            }
        }
        let _ = writeln!(s, "tuned in {:.1} s ({:.1} s of it pipeline compiles)", self.seconds, self.compile_seconds);
        s
    }
}

/// Options of [`tune`].
#[derive(Clone, Debug)]
pub struct TuneOptions {
    pub candidates: Candidates,
    /// Timed runs per candidate after one warm-up; the best counts.
    pub runs: usize,
    /// Fault injection for tests: this candidate's output is perturbed before the correctness
    /// check, standing in for a driver that miscompiles it. It must then never win.
    pub corrupt: Option<Tiles>,
    /// A candidate replaces the class default only if it is at least this much faster (1.05: 5 %),
    /// so run-to-run noise on a shared machine does not flip tiles for nothing.
    pub min_gain: f64,
}

impl TuneOptions {
    pub fn for_class(class: AdapterClass) -> Self {
        Self { candidates: Candidates::for_class(class), runs: 3, corrupt: None, min_gain: 1.05 }
    }
}

/// Largest relative error (max |got − want| / max |want|) a candidate may have.
pub const MAX_REL_ERROR: f64 = 1e-4;

fn rel_error(got: &[f32], want: &[f32]) -> f64 {
    if got.len() != want.len() {
        return f64::INFINITY;
    }
    let scale = want.iter().fold(0f64, |m, &v| m.max((v as f64).abs())).max(f64::MIN_POSITIVE);
    let mut worst = 0f64;
    for (&g, &w) in got.iter().zip(want) {
        let d = (g as f64 - w as f64).abs();
        // NaN compares false: count it as infinitely wrong.
        if d.is_nan() {
            return f64::INFINITY;
        }
        worst = worst.max(d);
    }
    worst / scale
}

/// Deterministic inputs in [-1, 1) (SplitMix64).
fn data(seed: u64, n: usize) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^= z >> 31;
            (z >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

/// Adds a problem's op with the given tiles to a graph.
type BuildFn = dyn Fn(&mut Graph, Tiles) -> Result<()>;
/// Computes a problem's reference output from its inputs.
type ReferenceFn = dyn Fn(&[(&'static str, Vec<f32>)]) -> Vec<f32>;

/// One class's problem: builds the graph for some tiles, and knows its inputs, reference, FLOPs.
struct Problem {
    describe: String,
    inputs: Vec<(&'static str, Vec<f32>)>,
    /// The CPU reference of the output, computed only when candidates are timed.
    reference: Box<ReferenceFn>,
    flops: f64,
    build: Box<BuildFn>,
}

fn matmul_problem(c: MatmulClass) -> Problem {
    let (m, n, k) = c.problem();
    let (a, b, bias) = (data(1, m * k), data(2, n * k), data(3, n));
    Problem {
        describe: format!("M={m} N={n} K={k}"),
        inputs: vec![("a", a), ("b", b), ("bias", bias)],
        reference: Box::new(move |i| {
            matmul::matmul_reference(&i[0].1, &i[1].1, Some(&i[2].1), None, 1, m, n, k, BLayout::NK, Activation::Relu)
        }),
        flops: 2.0 * (m * n * k) as f64,
        // The canonical epilogue (bias + ReLU, NK weight), so each candidate compiles once.
        build: Box::new(move |g, tiles| {
            let a = g.input("a", &[m, k], DType::F32);
            let b = g.input("b", &[n, k], DType::F32);
            let bias = g.input("bias", &[n], DType::F32);
            let opts = MatmulOptions {
                b_layout: BLayout::NK,
                act: Activation::Relu,
                tiles: Some(tiles),
                ..Default::default()
            };
            let c = matmul::matmul(g, "tune.matmul", a, b, Some(bias), None, opts)?;
            g.mark_output(c)
        }),
    }
}

fn conv_problem(c: ConvClass) -> Problem {
    let (h, w, cin, cout, kk) = c.problem();
    let pad = kk / 2;
    let kdim = kk * kk * cin;
    let (x, wt, bias) = (data(4, h * w * cin), data(5, cout * kdim), data(6, cout));
    let geo = RefConv::nhwc(h, w, cin, cout, kk, pad, Activation::Relu);
    Problem {
        describe: format!("{kk}x{kk} {cin}->{cout} at {h}x{w} (M={} K={kdim})", h * w),
        inputs: vec![("x", x), ("w", wt), ("bias", bias)],
        reference: Box::new(move |i| conv2d::conv2d_reference(&i[0].1, &i[1].1, Some(&i[2].1), None, geo)),
        flops: conv2d::conv_flops(h * w, cout, kdim) as f64,
        build: Box::new(move |g, tiles| {
            let xid = g.input("x", &[h * w, cin], DType::F32);
            let wid = g.input("w", &[cout, kdim], DType::F32);
            let bias = g.input("bias", &[cout], DType::F32);
            let x = FeatureMap::wrap(g, xid, Layout::Nhwc, 1, h, w, cin)?;
            let opts = Conv2dOptions::square(kk, 1, pad).act(Activation::Relu).tiles(tiles);
            let y = conv2d::conv2d(g, "tune.conv", x, wid, Some(bias), None, opts)?;
            g.mark_output(y.id)
        }),
    }
}

/// Time one candidate: compile, warm-up run (checked against the reference), best of `runs`.
fn time_candidate(
    ctx: &GpuContext,
    registry: &KernelRegistry,
    p: &Problem,
    reference: &[f32],
    tiles: Tiles,
    opts: &TuneOptions,
) -> CandidateResult {
    let rejected = |why: String| CandidateResult { tiles, gflops: None, rel_error: None, rejected: Some(why) };
    let mut g = Graph::new(ctx);
    if let Err(e) = (p.build)(&mut g, tiles) {
        return rejected(e.to_string());
    }
    let plan = match g.compile(ctx, registry) {
        Ok(plan) => plan,
        Err(e) => return rejected(format!("does not compile: {e}")),
    };
    // NaN in the output buffer first, so a tile that skips elements cannot pass.
    plan.poison(ctx, f32::NAN);
    let inputs: Vec<(&str, &[f32])> = p.inputs.iter().map(|(n, v)| (*n, v.as_slice())).collect();
    let mut out = match plan.run(ctx, &inputs) {
        Ok(o) => o.tensors.into_values().next().unwrap_or_default(),
        Err(e) => return rejected(format!("run failed: {e}")),
    };
    if opts.corrupt == Some(tiles) {
        if let Some(v) = out.first_mut() {
            *v += 1.0;
        }
    }
    let err = rel_error(&out, reference);
    // rel_error is never NaN (NaN elements make it infinite), so this also rejects those.
    if err >= MAX_REL_ERROR {
        return CandidateResult {
            tiles,
            gflops: None,
            rel_error: Some(err),
            rejected: Some(format!("wrong output (relative error {err:.2e})")),
        };
    }
    let mut best = f64::INFINITY;
    for _ in 0..opts.runs.max(1) {
        let t = Instant::now();
        if let Err(e) = plan.run(ctx, &inputs) {
            return rejected(format!("run failed: {e}"));
        }
        best = best.min(t.elapsed().as_secs_f64());
    }
    CandidateResult { tiles, gflops: Some(p.flops / best * 1e-9), rel_error: Some(err), rejected: None }
}

/// A shape class of either family.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ShapeClass {
    Matmul(MatmulClass),
    Conv(ConvClass),
}

/// Time the candidates of one class (its default first) and pick the fastest correct one.
pub fn tune_class(ctx: &GpuContext, registry: &KernelRegistry, class: ShapeClass, opts: &TuneOptions) -> ClassResult {
    let (name, p, tiles_list) = class_candidates(ctx.class, class, opts);
    let default = tiles_list[0];
    let reference = (p.reference)(&p.inputs);
    let candidates: Vec<CandidateResult> =
        tiles_list.iter().map(|&t| time_candidate(ctx, registry, &p, &reference, t, opts)).collect();
    // If even the default is rejected the default still runs (the untuned behaviour) and the
    // report says why.
    let speed = |c: &CandidateResult| if c.rejected.is_none() { c.gflops.unwrap_or(0.0) } else { 0.0 };
    let default_speed = candidates.first().map_or(0.0, speed);
    let winner = candidates
        .iter()
        .filter(|c| c.rejected.is_none())
        .max_by(|a, b| speed(a).total_cmp(&speed(b)))
        .filter(|c| default_speed == 0.0 || speed(c) >= default_speed * opts.min_gain)
        .map_or(default, |c| c.tiles);
    ClassResult { class: name.to_string(), problem: p.describe.clone(), default, winner, candidates }
}

/// A class's name, problem and the tiles its tuning tries: the class default first, then the
/// other candidates.
fn class_candidates(
    adapter: AdapterClass,
    class: ShapeClass,
    opts: &TuneOptions,
) -> (&'static str, Problem, Vec<Tiles>) {
    let defaults = TileTable::defaults(adapter);
    let (name, p, default, list) = match class {
        ShapeClass::Matmul(c) => (c.name(), matmul_problem(c), defaults.matmul[c.index()], &opts.candidates.matmul),
        ShapeClass::Conv(c) => (c.name(), conv_problem(c), defaults.conv[c.index()], &opts.candidates.conv),
    };
    let mut tiles = vec![default];
    tiles.extend(list.iter().copied().filter(|t| *t != default));
    (name, p, tiles)
}

/// The kernel variants a [`tune`] with `opts` compiles on this adapter (its timing problems, every
/// candidate of every class), with nothing compiled, run or timed. Candidates whose graph cannot
/// be built are left out: the tuner rejects those before compiling anything.
pub fn candidate_variants(ctx: &GpuContext, opts: &TuneOptions) -> Vec<crate::kernels::registry::KernelKey> {
    let classes = MatmulClass::ALL.map(ShapeClass::Matmul).into_iter().chain(ConvClass::ALL.map(ShapeClass::Conv));
    let mut keys = Vec::new();
    for class in classes {
        let (_, p, tiles) = class_candidates(ctx.class, class, opts);
        for t in tiles {
            let mut g = Graph::new(ctx);
            if (p.build)(&mut g, t).is_ok() {
                keys.extend(g.kernel_keys().cloned());
            }
        }
    }
    keys
}

/// Tune every class on this adapter. Pipelines go through `registry` (and so into its cache).
/// Driver errors while compiling or running a candidate reject that candidate; only a device that
/// is lost afterwards is an error.
pub fn tune(ctx: &GpuContext, registry: &KernelRegistry, opts: &TuneOptions) -> Result<TuneReport> {
    let t0 = Instant::now();
    let compiled_before = registry.compile_times().len();
    let mut table = TileTable::defaults(ctx.class);
    let mut classes = Vec::new();
    for c in MatmulClass::ALL {
        let r = tune_class(ctx, registry, ShapeClass::Matmul(c), opts);
        table.matmul[c.index()] = r.winner;
        classes.push(r);
    }
    for c in ConvClass::ALL {
        let r = tune_class(ctx, registry, ShapeClass::Conv(c), opts);
        table.conv[c.index()] = r.winner;
        classes.push(r);
    }
    ctx.check_errors()?;
    let compile_seconds = registry.compile_times().iter().skip(compiled_before).map(|c| c.1).sum();
    Ok(TuneReport { table, classes, seconds: t0.elapsed().as_secs_f64(), compile_seconds })
}
