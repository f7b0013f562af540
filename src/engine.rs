//! The public library API: an [`Engine`] owns the device, the pipelines and every weight (uploaded
//! once); each [`Session`] owns one temporal state (its own `prev_bev` buffer, scene bookkeeping
//! and intermediates) and runs frames through the whole model — backbone + FPN, BEV encoder,
//! planning head and, when enabled, the Future Feature Predictor — in **one** queue submit per
//! frame.
//!
//! ```no_run
//! use ssr_gpu::engine::{Engine, EngineOptions, Frame};
//! # fn main() -> ssr_gpu::Result<()> {
//! let engine = Engine::new("weights.safetensors".as_ref(), EngineOptions::default())?;
//! let mut session = engine.session()?;
//! # let frame: Frame = unimplemented!();
//! let out = session.run(&frame)?;
//! println!("plan: {:?}", out.trajectory);
//! # Ok(()) }
//! ```

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::device::{DeviceOptions, GpuContext};
use crate::error::{Error, Result};
use crate::graph::{Plan, TensorId};
use crate::kernels::non_finite::count_non_finite;
use crate::kernels::registry::{default_cache_dir, KernelKey, KernelRegistry};
use crate::kernels::tuning::{candidate_variants, load_or_tune, TileTable, TuneOptions, TuneReport};
pub use crate::kernels::tuning::{Autotune, TileSource, AUTOTUNE_ENV};
pub use crate::kernels::winograd::{ConvAlgo, WinogradTile};
use crate::kernels::Graph;
use crate::model::backbone::{BackboneOutputs, BackboneWeights};
use crate::model::bev_encoder::{EncoderFrameInputs, EncoderOutputs, EncoderWeights};
use crate::model::future_predictor::{command_onehot, FfpOutputs, FfpWeights, COMMAND_ONEHOT_INPUT};
use crate::model::keys::model_keys;
use crate::model::planning_head::{
    self as head, command_index, cumulative_trajectories, HeadOutputs, HeadWeights, NAVI_GATE_INPUT,
};
use crate::model::scene_state::SceneState;
pub use crate::model::{Precision, StageOptions};
use crate::tensor::{DType, GpuTensor};
use crate::weights::{LoadOptions, Weights};

/// Cameras, channels, padded height and width of `Frame::img`.
pub const IMG_SHAPE: [usize; 4] = [6, 3, 384, 640];
/// Name of the image graph input.
pub const IMG_INPUT: &str = "img";

/// Every stage's outputs in one frame graph (what [`OutputSpec::tensor`] picks from).
#[derive(Clone, Debug)]
pub struct StageOutputs {
    pub backbone: BackboneOutputs,
    pub encoder: EncoderOutputs,
    pub head: HeadOutputs,
    /// None when the engine was built without `future_bev`.
    pub ffp: Option<FfpOutputs>,
}

/// One named output of a frame: what [`Outputs`] returns, what an output bundle holds (io.md
/// §3.1) and what `--dump` may add (io.md §3.2). [`OUTPUTS`] is the one list of them.
#[derive(Clone, Copy, Debug)]
pub struct OutputSpec {
    /// The name in bundles, `--dump`, [`Outputs::dumps`] and the Python module.
    pub name: &'static str,
    /// Shape in bundles and dumps (row-major f32).
    pub shape: &'static [usize],
    /// The frame graph's tensor (None: computed on the host, or its stage is not built).
    pub tensor: fn(&StageOutputs) -> Option<TensorId>,
    /// The [`Outputs`] field that returns it every frame (None: only as a dump), read and
    /// written by these two.
    pub field: Option<(fn(&Outputs) -> Option<&[f32]>, fn(&mut Outputs, Vec<f32>))>,
    /// Written in every output bundle whose engine has it (io.md §3.1).
    pub bundle: bool,
    /// Only an engine built with `future_bev` has it.
    pub needs_future_bev: bool,
    /// A `--dump` name ([`DUMP_NAMES`], io.md §3.2).
    pub dump: bool,
}

impl OutputSpec {
    /// Number of values.
    pub const fn len(&self) -> usize {
        let mut n = 1;
        let mut i = 0;
        while i < self.shape.len() {
            n *= self.shape[i];
            i += 1;
        }
        n
    }

    /// Whether the spec has no values (never, for an entry of [`OUTPUTS`]).
    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// `--dump`-only intermediate `name` of `shape`, taken from the stage outputs by `tensor`.
const fn dump(
    name: &'static str,
    shape: &'static [usize],
    tensor: fn(&StageOutputs) -> Option<TensorId>,
) -> OutputSpec {
    OutputSpec { name, shape, tensor, field: None, bundle: false, needs_future_bev: false, dump: true }
}

/// `trajectory`: the selected plan, cumulative positions of `trajectories[k_cmd]` (host).
pub const TRAJECTORY: OutputSpec = OutputSpec {
    name: "trajectory",
    shape: &[head::FUT_TS, 2],
    tensor: |_| None,
    field: Some((|o| Some(&o.trajectory), |o, v| o.trajectory = v)),
    bundle: true,
    needs_future_bev: false,
    dump: false,
};

/// `trajectories`: cumulative positions of all modes (host).
pub const TRAJECTORIES: OutputSpec = OutputSpec {
    name: "trajectories",
    shape: &[head::MODES, head::FUT_TS, 2],
    tensor: |_| None,
    field: Some((|o| Some(&o.trajectories), |o, v| o.trajectories = v)),
    bundle: true,
    needs_future_bev: false,
    dump: false,
};

/// `bev`: the encoder's B_t, also the next frame's previous BEV.
pub const BEV: OutputSpec = OutputSpec {
    name: "bev",
    shape: &[head::N_BEV, head::C],
    tensor: |t| Some(t.encoder.bev),
    field: Some((|o| Some(&o.bev), |o, v| o.bev = v)),
    bundle: true,
    needs_future_bev: false,
    dump: false,
};

/// Every named output of a frame, in bundle order: the io.md §3.1 tensors, then the `--dump`
/// intermediates of io.md §3.2. The engine, the output bundle writer and reader, `--dump`, the C
/// ABI and the Python module all take names and shapes from here.
pub const OUTPUTS: &[OutputSpec] = &[
    TRAJECTORY,
    TRAJECTORIES,
    BEV,
    OutputSpec {
        name: "scene_tokens",
        shape: &[head::N_TOKENS, head::C],
        tensor: |t| Some(t.head.scene_tokens),
        field: Some((|o| Some(&o.scene_tokens), |o, v| o.scene_tokens = v)),
        bundle: true,
        needs_future_bev: false,
        dump: false,
    },
    OutputSpec {
        name: "token_attention",
        shape: &[head::N_TOKENS, head::N_BEV],
        tensor: |t| Some(t.head.token_attention),
        field: Some((|o| Some(&o.token_attention), |o, v| o.token_attention = v)),
        bundle: true,
        needs_future_bev: false,
        dump: false,
    },
    // The Future Feature Predictor's B̂: in the bundle with `future_bev`, and a dump name of its own.
    OutputSpec {
        name: "future_bev",
        shape: &[head::N_BEV, head::C],
        tensor: |t| t.ffp.map(|f| f.future_bev),
        field: Some((|o| o.future_bev.as_deref(), |o, v| o.future_bev = Some(v))),
        bundle: true,
        needs_future_bev: true,
        dump: true,
    },
    // Returned every frame (trajectories come from it) but in a bundle only on --dump.
    OutputSpec {
        name: "ego_fut_preds",
        shape: &[head::MODES, head::FUT_TS, 2],
        tensor: |t| Some(t.head.ego_fut_preds),
        field: Some((|o| Some(&o.ego_fut_preds), |o, v| o.ego_fut_preds = v)),
        bundle: false,
        needs_future_bev: false,
        dump: true,
    },
    dump("img_feats", &[6, 256, 12, 20], |t| Some(t.backbone.img_feats)),
    dump("bev_layer0", &[head::N_BEV, head::C], |t| Some(t.encoder.bev_layer0)),
    dump("bev_layer1", &[head::N_BEV, head::C], |t| Some(t.encoder.bev_layer1)),
    dump("scene_tokens_decoded", &[head::N_TOKENS, head::C], |t| Some(t.head.scene_tokens_decoded)),
    dump("scene_pos", &[head::N_TOKENS, head::C], |t| Some(t.head.scene_pos)),
    dump("can_bus_mlp", &[1, head::C], |t| Some(t.encoder.can_bus_mlp)),
    dump("q0", &[head::N_BEV, head::C], |t| Some(t.encoder.q0)),
    dump("layer0_tsa_out", &[head::N_BEV, head::C], |t| Some(t.encoder.layer0_tsa_out)),
    dump("layer0_sca_out", &[head::N_BEV, head::C], |t| Some(t.encoder.layer0_sca_out)),
];

/// The entry of [`OUTPUTS`] named `name`.
pub fn output_spec(name: &str) -> Option<&'static OutputSpec> {
    OUTPUTS.iter().find(|s| s.name == name)
}

/// The tensors `EngineOptions::dumps` may name (io.md §3.2 `--dump`), in [`OUTPUTS`] order.
pub static DUMP_NAMES: std::sync::LazyLock<Vec<&'static str>> =
    std::sync::LazyLock::new(|| OUTPUTS.iter().filter(|s| s.dump).map(|s| s.name).collect());

/// How to build an [`Engine`].
#[derive(Clone, Debug, Default)]
pub struct EngineOptions {
    pub device: DeviceOptions,
    /// Also compute the Future Feature Predictor's `future_bev` (needs its 42 weight keys).
    pub future_bev: bool,
    /// Intermediate tensors to return in [`Outputs::dumps`] (names from [`DUMP_NAMES`]).
    pub dumps: Vec<String>,
    /// f32 (default) or f16 weights and backbone activations ([`Precision`]); f16 needs an
    /// adapter with SHADER_F16 (else [`Error::MissingFeature`] at build).
    pub precision: Precision,
    /// Where the driver pipeline cache and the tile tuning result are kept between runs.
    pub cache: CacheDir,
    /// Tile table: hand-picked defaults (default), cached tuning result, or a fresh tune.
    pub autotune: Autotune,
    /// Algorithm of the backbone's 3×3 stride-1 convs: the measured default per layer (auto),
    /// implicit GEMM, or Winograd F(2×2,3×3) / F(4×4,3×3) ([`ConvAlgo`]).
    pub conv_algo: ConvAlgo,
}

/// Location of the engine's on-disk caches.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub enum CacheDir {
    /// [`default_cache_dir`]: `$SSR_GPU_CACHE_DIR`, else `$XDG_CACHE_HOME/ssr-gpu`, else
    /// `~/.cache/ssr-gpu` (none of them set: no disk cache).
    #[default]
    Default,
    Dir(PathBuf),
    /// Nothing read or written: every start compiles cold (and a tune is not kept).
    Off,
}

impl CacheDir {
    pub fn resolve(&self) -> Option<PathBuf> {
        match self {
            CacheDir::Default => default_cache_dir(),
            CacheDir::Dir(d) => Some(d.clone()),
            CacheDir::Off => None,
        }
    }
}

/// One frame of model input (io.md §2).
#[derive(Clone, Debug)]
pub struct Frame {
    /// [6, 3, 384, 640] normalised, resized, padded images.
    pub img: Vec<f32>,
    /// Per camera, row-major 4×4, for the resized image.
    pub lidar2img: [[f64; 16]; 6],
    /// Absolute can_bus (layout after `get_data_info`); deltas are computed by the session.
    pub can_bus: [f64; 18],
    /// One-hot command: 0 = turn right, 1 = turn left, 2 = go straight.
    pub command: [f32; 3],
    /// Scene token; `None` means "same scene as the previous frame of this session".
    pub scene_token: Option<String>,
}

/// What one frame produces (io.md §3). All tensors are flat row-major f32.
#[derive(Clone, Debug, Default)]
pub struct Outputs {
    /// [6, 2] cumulative positions of the selected mode (`trajectories[k_cmd]`), metres.
    pub trajectory: Vec<f32>,
    /// [3, 6, 2] cumulative positions of all modes.
    pub trajectories: Vec<f32>,
    /// [3, 6, 2] per-step deltas as the head outputs them.
    pub ego_fut_preds: Vec<f32>,
    /// [10000, 256] encoder output B_t.
    pub bev: Vec<f32>,
    /// [16, 256] TokenLearner content tokens Q0 (before the latent decoder).
    pub scene_tokens: Vec<f32>,
    /// [16, 10000] TokenLearner attention maps.
    pub token_attention: Vec<f32>,
    /// [10000, 256] predicted future BEV, when the engine was built with `future_bev`.
    pub future_bev: Option<Vec<f32>>,
    /// Requested intermediates: name → (shape, values).
    pub dumps: HashMap<String, (Vec<usize>, Vec<f32>)>,
    /// The command index used.
    pub k_cmd: usize,
    /// Whether this frame used the previous frame's BEV.
    pub history: bool,
    /// GPU time per stage in ns (only with [`Session::set_profiling`] and timestamp support).
    pub stage_ns: Vec<(String, u64)>,
}

struct Inner {
    ctx: GpuContext,
    registry: KernelRegistry,
    backbone: BackboneWeights,
    encoder: EncoderWeights,
    head: HeadWeights,
    ffp: Option<FfpWeights>,
    dumps: Vec<String>,
    precision: Precision,
    conv_algo: ConvAlgo,
    tiles: Arc<TileTable>,
    tile_source: TileSource,
    tune_report: Option<TuneReport>,
}

/// Device, pipelines and weights, shared by all sessions.
#[derive(Clone)]
pub struct Engine {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("adapter", &self.inner.ctx.describe())
            .field("future_bev", &self.inner.ffp.is_some())
            .field("precision", &self.inner.precision)
            .finish()
    }
}

impl Engine {
    /// Open `weights_path` strictly (io.md §1) and build the engine.
    pub fn new(weights_path: &Path, opts: EngineOptions) -> Result<Engine> {
        let w = Weights::open(weights_path, &model_keys(), &LoadOptions { future_predictor: opts.future_bev })?;
        Self::from_weights(&w, opts)
    }

    /// Build from already opened weights (validated by the caller).
    pub fn from_weights(w: &Weights, opts: EngineOptions) -> Result<Engine> {
        for d in &opts.dumps {
            if !DUMP_NAMES.contains(&d.as_str()) {
                return Err(Error::InvalidArgument(format!(
                    "unknown dump '{d}'; available: {}",
                    DUMP_NAMES.join(", ")
                )));
            }
            if output_spec(d).is_some_and(|s| s.needs_future_bev) && !opts.future_bev {
                return Err(Error::InvalidArgument(format!(
                    "dump '{d}' is the Future Feature Predictor's output: it needs future_bev (--future-bev)"
                )));
            }
        }
        let ctx = GpuContext::new(&opts.device)?;
        opts.precision.check_supported(&ctx.caps, &ctx.adapter_info.name)?;
        let cache_dir = opts.cache.resolve();
        let registry = match &cache_dir {
            Some(d) => KernelRegistry::with_disk_cache(&ctx, d),
            None => KernelRegistry::new(&ctx),
        };
        let (tiles, tile_source, tune_report) =
            load_or_tune(&ctx, &registry, opts.autotune, cache_dir.as_deref(), &TuneOptions::for_class(ctx.class))?;
        let so = StageOptions { precision: opts.precision, conv_algo: opts.conv_algo };
        let backbone = BackboneWeights::load(&ctx, w, &so)?;
        let encoder = EncoderWeights::load(&ctx, w, &so)?;
        let head = HeadWeights::load(&ctx, w, &so)?;
        let ffp = if opts.future_bev { Some(FfpWeights::load(&ctx, w, &so)?) } else { None };
        ctx.check_errors()?;
        let mut dumps = opts.dumps.clone();
        dumps.dedup();
        let precision = opts.precision;
        let inner = Inner {
            ctx,
            registry,
            backbone,
            encoder,
            head,
            ffp,
            dumps,
            precision,
            conv_algo: opts.conv_algo,
            tiles: Arc::new(tiles),
            tile_source,
            tune_report,
        };
        Ok(Engine { inner: Arc::new(inner) })
    }

    /// Bytes of driver pipeline cache loaded from disk at start (0: a cold start).
    pub fn pipeline_cache_loaded_bytes(&self) -> usize {
        self.inner.registry.loaded_cache_bytes()
    }

    /// The pipeline cache file (None when the disk cache is off or the backend has none).
    pub fn pipeline_cache_file(&self) -> Option<&Path> {
        self.inner.registry.cache_file()
    }

    /// Persist the driver pipeline cache now (sessions do this after compiling a plan). Returns
    /// the bytes written (0: nothing to persist).
    pub fn save_pipeline_cache(&self) -> std::io::Result<usize> {
        self.inner.registry.save_cache()
    }

    /// The tiles per shape class this engine's graphs use.
    pub fn tile_table(&self) -> &TileTable {
        &self.inner.tiles
    }

    /// Where the tile table came from.
    pub fn tile_source(&self) -> &TileSource {
        &self.inner.tile_source
    }

    /// The tuning measurements behind the table (None with defaults).
    pub fn tune_report(&self) -> Option<&TuneReport> {
        self.inner.tune_report.as_ref()
    }

    pub fn context(&self) -> &GpuContext {
        &self.inner.ctx
    }

    /// Label and seconds of every pipeline this engine has compiled so far (sessions compile their
    /// graphs on their first frame of each history mode).
    pub fn pipeline_compiles(&self) -> Vec<(String, f64)> {
        self.inner.registry.compile_times()
    }

    /// [`pipeline_compiles`](Self::pipeline_compiles) with each pipeline's WGSL size in bytes.
    pub fn pipeline_compile_records(&self) -> Vec<(String, f64, usize)> {
        self.inner.registry.compile_records()
    }

    pub fn precision(&self) -> Precision {
        self.inner.precision
    }

    /// The 3×3 stride-1 conv algorithm this engine was built with.
    pub fn conv_algo(&self) -> ConvAlgo {
        self.inner.conv_algo
    }

    pub fn future_bev(&self) -> bool {
        self.inner.ffp.is_some()
    }

    /// The intermediate tensors each frame's [`Outputs::dumps`] holds ([`EngineOptions::dumps`]).
    pub fn dumps(&self) -> &[String] {
        &self.inner.dumps
    }

    /// The frame graphs [`Engine::kernel_variants`] walks, uncompiled: both history modes under the
    /// engine's tile table and, with `tuner`, under every table the autotuner could pick.
    /// tests/portability.rs checks every dispatch's params and bindings against its WGSL.
    pub fn frame_graphs(&self, tuner: bool) -> Result<Vec<Graph>> {
        let e = &*self.inner;
        let session = self.session()?;
        let mut tables = vec![e.tiles.clone()];
        if tuner {
            let opts = TuneOptions::for_class(e.ctx.class);
            tables.extend(opts.candidates.tables(&TileTable::defaults(e.ctx.class)).into_iter().map(Arc::new));
        }
        let mut graphs = Vec::new();
        for table in tables {
            for history in [false, true] {
                graphs.push(session.frame_graph(history, table.clone())?.graph);
            }
        }
        Ok(graphs)
    }

    /// Every kernel variant this engine can compile, with nothing compiled or run: the frame
    /// graphs of both history modes under the engine's tile table and, with `tuner`, also under
    /// every table the autotuner could pick
    /// ([`Candidates::tables`](crate::kernels::tuning::Candidates::tables)) plus the tuner's own timing
    /// problems ([`candidate_variants`]). Distinct keys, sorted by label; [`KernelKey::source`]
    /// gives each one's final WGSL. tests/portability.rs puts every one through naga's validator
    /// and its Metal, HLSL and SPIR-V back ends, on simulated adapters
    /// ([`crate::device::SimulatedAdapter`]) of each class.
    pub fn kernel_variants(&self, tuner: bool) -> Result<Vec<KernelKey>> {
        let mut keys = std::collections::HashSet::new();
        for graph in self.frame_graphs(tuner)? {
            keys.extend(graph.kernel_keys().cloned());
        }
        if tuner {
            keys.extend(candidate_variants(&self.inner.ctx, &TuneOptions::for_class(self.inner.ctx.class)));
        }
        let mut keys: Vec<KernelKey> = keys.into_iter().collect();
        keys.sort_by_cached_key(|k| k.label());
        Ok(keys)
    }

    /// A new session with its own temporal state (starts without history).
    pub fn session(&self) -> Result<Session> {
        let prev_bev = GpuTensor::empty(&self.inner.ctx, "session prev_bev", &[head::N_BEV, head::C], DType::F32)?;
        Ok(Session {
            engine: self.inner.clone(),
            prev_bev,
            state: SceneState::new(),
            plans: [None, None],
            profiling: false,
            per_dispatch: false,
        })
    }
}

/// A frame graph before compiling, and where its outputs are.
struct FrameGraph {
    graph: Graph,
    names: OutputNames,
}

/// A compiled frame graph (one per history mode) and where its outputs are.
struct FramePlan {
    plan: Plan,
    names: OutputNames,
}

/// Where a frame graph's outputs are: (entry of [`OUTPUTS`], graph output name).
struct OutputNames {
    /// The entries with an [`Outputs`] field that this engine computes on the GPU.
    returned: Vec<(&'static OutputSpec, String)>,
    /// The requested dumps.
    dumps: Vec<(&'static OutputSpec, String)>,
    /// U32 [checked.len()]: NaN/±Inf count of each returned output (kernels::non_finite).
    non_finite: String,
    /// (name, element count) of the tensors the non-finite check covers, in its order.
    checked: Vec<(String, usize)>,
}

/// One temporal stream of frames (one scene after another).
pub struct Session {
    engine: Arc<Inner>,
    prev_bev: GpuTensor,
    state: SceneState,
    /// [no history, history], compiled on first use.
    plans: [Option<FramePlan>; 2],
    profiling: bool,
    /// Time every dispatch on its own (see [`Session::set_profile_dispatches`]).
    per_dispatch: bool,
}

impl Session {
    /// Record per-stage GPU timestamps (reported in [`Outputs::stage_ns`]).
    pub fn set_profiling(&mut self, on: bool) {
        self.profiling = on;
        if on {
            for p in self.plans.iter_mut().flatten() {
                p.plan.enable_profiling(&self.engine.ctx);
            }
        }
    }

    /// Time every dispatch in its own pass: [`Outputs::stage_ns`] then has one row per dispatch,
    /// named "stage · op label" (a profiling aid: on a GPU the extra passes cost time of their
    /// own). Needs [`Session::set_profiling`] on; the frame plans are rebuilt on the next frame.
    pub fn set_profile_dispatches(&mut self, on: bool) {
        if on != self.per_dispatch {
            self.per_dispatch = on;
            self.plans = [None, None];
        }
    }

    /// Forget the temporal state (the next frame starts without history).
    pub fn reset(&mut self) {
        self.state.reset();
    }

    /// Continue a scene from a frame computed earlier, e.g. by a run that was stopped
    /// ([`crate::io::scene_run`]'s resume): the session's temporal state becomes exactly what it was
    /// right after that frame, with `bev` (the frame's [`Outputs::bev`], B_t) as the previous BEV,
    /// `scene_token` as the current scene and the frame's absolute `can_bus` as the reference pose.
    /// The next frame's outputs are then bit-identical to those of a session that ran the frame.
    pub fn restore(&mut self, scene_token: &str, can_bus: &[f64; 18], bev: &[f32]) -> Result<()> {
        let want = head::N_BEV * head::C;
        if bev.len() != want {
            return Err(Error::InvalidInput(format!("restored BEV has {} values, expected {want}", bev.len())));
        }
        if let Some(i) = bev.iter().position(|v| !v.is_finite()) {
            return Err(Error::InvalidInput(format!("restored BEV value {i} is {} (must be finite)", bev[i])));
        }
        if let Some(i) = can_bus.iter().position(|v| !v.is_finite()) {
            return Err(Error::InvalidInput(format!("restored can_bus[{i}] is {} (must be finite)", can_bus[i])));
        }
        self.state.reset();
        self.prev_bev.write_f32(&self.engine.ctx, bev)?;
        self.state = SceneState::after_frame(scene_token, can_bus);
        Ok(())
    }

    /// The engine this session runs on.
    pub fn engine(&self) -> Engine {
        Engine { inner: self.engine.clone() }
    }

    /// Whether a stored BEV is valid, i.e. the next frame of the same scene would use history.
    /// False at the start, after [`Session::reset`] and after any failed frame.
    pub fn has_history(&self) -> bool {
        self.state.has_prev_bev
    }

    /// The scene token of the last frame: `Some("")` after a frame without one, None at the start
    /// and whenever the history was dropped ([`Session::reset`], a frame that failed on the device).
    pub fn scene_token(&self) -> Option<&str> {
        self.state.scene_token.as_deref()
    }

    /// Number of queue submits made by this session's plans (one per frame).
    pub fn submits(&self) -> u64 {
        self.plans.iter().flatten().map(|p| p.plan.submits()).sum()
    }

    /// Dispatches of the compiled graphs ([no history, history]; 0 where not compiled yet).
    pub fn dispatches(&self) -> [usize; 2] {
        [0, 1].map(|i| self.plans[i].as_ref().map_or(0, |p| p.plan.stats().dispatches))
    }

    /// Per-stage dispatches, FLOPs and bytes of the compiled graph of one history mode (None until
    /// that mode has run once).
    pub fn stage_work(&self, history: bool) -> Option<&[crate::graph::StageWork]> {
        self.plans[history as usize].as_ref().map(|p| p.plan.stats().stages.as_slice())
    }

    fn build(&self, history: bool) -> Result<FramePlan> {
        let e = &*self.engine;
        let FrameGraph { mut graph, names } = self.frame_graph(history, e.tiles.clone())?;
        if self.per_dispatch {
            graph.stage_per_op();
        }
        let mut plan = graph.compile(&e.ctx, &e.registry)?;
        // The next start can skip these compiles; a cache that cannot be written costs only that.
        if let Err(err) = e.registry.save_cache() {
            let file = e.registry.cache_file().map_or_else(String::new, |f| format!(" to {}", f.display()));
            eprintln!("warning: could not save the pipeline cache{file}: {err}");
        }
        if self.profiling {
            plan.enable_profiling(&e.ctx);
        }
        Ok(FramePlan { plan, names })
    }

    /// The whole frame graph of one history mode, with `tiles` for its matmuls and convs.
    fn frame_graph(&self, history: bool, tiles: Arc<TileTable>) -> Result<FrameGraph> {
        let e = &*self.engine;
        let mut g = Graph::new(&e.ctx);
        g.target_mut().tiles = tiles;
        g.set_stage("backbone");
        let img = g.input(IMG_INPUT, &IMG_SHAPE, DType::F32);
        let backbone = e.backbone.build(&mut g, img)?;
        let prev = g.external("session prev_bev", &self.prev_bev);
        let encoder = e.encoder.build(&mut g, backbone.img_feats, prev, history)?;
        let head = e.head.build(&mut g, encoder.bev)?;
        let ffp = match &e.ffp {
            Some(fw) => Some(fw.build(&mut g, encoder.bev, head.scene_tokens_decoded, head.ego_fut_preds)?),
            None => None,
        };
        g.set_stage("state");
        g.copy("state.prev_bev <- bev", encoder.bev, prev)?;
        let st = StageOutputs { backbone, encoder, head, ffp };
        let tensor = |g: &Graph, spec: &OutputSpec| -> Result<Option<TensorId>> {
            let Some(t) = (spec.tensor)(&st) else { return Ok(None) };
            let n: usize = g.shape(t).iter().product();
            if n != spec.len() {
                return Err(Error::Graph(format!(
                    "output '{}' is {:?} in the graph, {:?} in OUTPUTS",
                    spec.name,
                    g.shape(t),
                    spec.shape
                )));
            }
            Ok(Some(t))
        };
        let mut returned = Vec::new();
        for spec in OUTPUTS.iter().filter(|s| s.field.is_some()) {
            if let Some(t) = tensor(&g, spec)? {
                returned.push((spec, t));
            }
        }
        let mut dumps = Vec::new();
        for d in &e.dumps {
            let unknown = || Error::InvalidArgument(format!("unknown dump '{d}'"));
            let spec = output_spec(d).filter(|s| s.dump).ok_or_else(unknown)?;
            dumps.push((spec, tensor(&g, spec)?.ok_or_else(unknown)?));
        }
        let mut marked: Vec<TensorId> = Vec::new();
        let mut mark =
            |g: &mut Graph, (spec, t): (&'static OutputSpec, TensorId)| -> Result<(&'static OutputSpec, String)> {
                if !marked.contains(&t) {
                    g.mark_output(t)?;
                    marked.push(t);
                }
                Ok((spec, g.name(t).to_string()))
            };
        // Every returned output is checked on the GPU; the host reads a few counts, not the tensors.
        let checked_ids: Vec<TensorId> = returned.iter().map(|&(_, t)| t).collect();
        g.set_stage("output_check");
        let non_finite = count_non_finite(&mut g, "output_check.non_finite", &checked_ids)?;
        let checked = checked_ids.iter().map(|&t| (g.name(t).to_string(), g.shape(t).iter().product())).collect();
        let returned = returned.into_iter().map(|r| mark(&mut g, r)).collect::<Result<Vec<_>>>()?;
        g.mark_output(non_finite)?;
        let non_finite = g.name(non_finite).to_string();
        let dumps = dumps.into_iter().map(|d| mark(&mut g, d)).collect::<Result<Vec<_>>>()?;
        Ok(FrameGraph { graph: g, names: OutputNames { returned, dumps, non_finite, checked } })
    }

    /// Run one frame: validate, update the temporal state, run the whole model in one submit.
    pub fn run(&mut self, frame: &Frame) -> Result<Outputs> {
        let k_cmd = validate(frame)?;
        // No token: the frame continues whatever scene the session is in (io.md §2).
        let token = match &frame.scene_token {
            Some(t) => t.clone(),
            None => self.state.scene_token.clone().unwrap_or_default(),
        };
        let saved = self.state.clone();
        let step = self.state.begin_frame(&token, &frame.can_bus);
        let result = self.run_step(frame, k_cmd, step.history, &step.can_bus);
        match result {
            Ok(out) => {
                self.state.commit_frame();
                Ok(out)
            }
            Err(e) => {
                // The failed submit may already have overwritten prev_bev (with NaN, or partly),
                // so this session's next frame must not use it: drop the history.
                self.state = saved;
                self.state.reset();
                Err(e)
            }
        }
    }

    fn run_step(&mut self, frame: &Frame, k_cmd: usize, history: bool, can_bus: &[f64; 18]) -> Result<Outputs> {
        let slot = history as usize;
        if self.plans[slot].is_none() {
            self.plans[slot] = Some(self.build(history)?);
        }
        let e = &*self.engine;
        let fp = self.plans[slot].as_ref().expect("compiled above");
        let enc_in = EncoderFrameInputs::new(&frame.lidar2img, can_bus);
        let gate = e.head.navi_gate(k_cmd)?;
        let onehot = command_onehot(k_cmd);
        let mut inputs: Vec<(&str, &[f32])> = vec![(IMG_INPUT, &frame.img), (NAVI_GATE_INPUT, gate)];
        inputs.extend(enc_in.as_inputs());
        if e.ffp.is_some() {
            inputs.push((COMMAND_ONEHOT_INPUT, &onehot));
        }
        let mut run = fp.plan.run(&e.ctx, &inputs)?;
        let n = &fp.names;
        let mut dumps = HashMap::new();
        for (spec, out_name) in &n.dumps {
            let v = run.tensors.get(out_name).cloned().unwrap_or_default();
            dumps.insert(spec.name.to_string(), (spec.shape.to_vec(), v));
        }
        let t = &mut run.tensors;
        let counts = take(t, &n.non_finite)?;
        let bad: Vec<String> = n
            .checked
            .iter()
            .zip(&counts)
            .filter(|(_, &c)| c != 0.0)
            .map(|((name, len), c)| format!("{c} of {len} values of '{name}' are NaN or infinite"))
            .collect();
        if !bad.is_empty() {
            return Err(Error::NonFiniteOutput(bad.join("; ")));
        }
        let mut out =
            Outputs { dumps, k_cmd, history, stage_ns: std::mem::take(&mut run.stage_ns), ..Default::default() };
        for (spec, out_name) in &n.returned {
            let (_, set) = spec.field.expect("returned outputs have a field");
            set(&mut out, take(t, out_name)?);
        }
        out.trajectories = cumulative_trajectories(&out.ego_fut_preds);
        out.trajectory = out.trajectories[k_cmd * head::FUT_TS * 2..(k_cmd + 1) * head::FUT_TS * 2].to_vec();
        Ok(out)
    }
}

fn take(t: &mut HashMap<String, Vec<f32>>, name: &str) -> Result<Vec<f32>> {
    t.remove(name).ok_or_else(|| Error::Graph(format!("output '{name}' missing from the run")))
}

/// Check a frame (io.md §2): lengths, finiteness, a one-hot command. Returns k_cmd.
pub fn validate(frame: &Frame) -> Result<usize> {
    let n: usize = IMG_SHAPE.iter().product();
    if frame.img.len() != n {
        return Err(Error::InvalidInput(format!(
            "img has {} values, expected {n} for shape {IMG_SHAPE:?}",
            frame.img.len()
        )));
    }
    if let Some(i) = frame.img.iter().position(|v| !v.is_finite()) {
        return Err(Error::InvalidInput(format!("img[{i}] is {} (must be finite)", frame.img[i])));
    }
    for (c, m) in frame.lidar2img.iter().enumerate() {
        if let Some(i) = m.iter().position(|v| !v.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "lidar2img of camera {c}, element {i} is {} (must be finite)",
                m[i]
            )));
        }
    }
    if let Some(i) = frame.can_bus.iter().position(|v| !v.is_finite()) {
        return Err(Error::InvalidInput(format!("can_bus[{i}] is {} (must be finite)", frame.can_bus[i])));
    }
    let k = command_index(&frame.command)?;
    // Stricter than the model's "first nonzero entry" (ssr-head.md §2.3): anything but exactly one
    // 1 and two 0s is a caller bug, and guessing a command for it could plan the wrong manoeuvre.
    let ones = frame.command.iter().filter(|&&v| v == 1.0).count();
    let zeros = frame.command.iter().filter(|&&v| v == 0.0).count();
    if ones != 1 || zeros != 2 {
        return Err(Error::InvalidInput(format!(
            "command {:?} is not one-hot: expected exactly one 1 and two 0s in [right, left, straight]",
            frame.command
        )));
    }
    Ok(k)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// (names, shape) of each row of the io.md table that starts at `heading`, the shape from
    /// column `shape_col`.
    fn spec_rows(heading: &str, shape_col: usize) -> Vec<(String, String)> {
        let io = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/spec/io.md")).unwrap();
        let at = io.find(heading).unwrap_or_else(|| panic!("io.md has no '{heading}'"));
        let mut rows = Vec::new();
        for line in io[at..].lines().skip(1).skip_while(|l| !l.starts_with('|')) {
            if !line.starts_with('|') {
                break;
            }
            let cells: Vec<&str> = line.split('|').map(str::trim).collect();
            for name in cells[1].split(',').filter_map(|n| n.trim().strip_prefix('`')?.strip_suffix('`')) {
                rows.push((name.to_string(), cells[shape_col + 1].to_string()));
            }
        }
        rows
    }

    /// OUTPUTS is what io.md §3.1 and §3.2 list, name for name and shape for shape, and its names
    /// are distinct.
    #[test]
    fn output_table_is_the_spec() {
        let mut names: Vec<&str> = OUTPUTS.iter().map(|s| s.name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), OUTPUTS.len(), "a name twice in OUTPUTS");
        let shape = |s: &OutputSpec| format!("{:?}", s.shape);
        let bundle: Vec<(String, String)> =
            OUTPUTS.iter().filter(|s| s.bundle).map(|s| (s.name.to_string(), shape(s))).collect();
        assert_eq!(spec_rows("### 3.1 Tensors", 2), bundle);
        let mut dumps: Vec<(String, String)> =
            OUTPUTS.iter().filter(|s| s.dump).map(|s| (s.name.to_string(), shape(s))).collect();
        let mut spec = spec_rows("### 3.2 Intermediate tensors", 1);
        dumps.sort();
        spec.sort();
        assert_eq!(spec, dumps);
        assert_eq!(DUMP_NAMES.len(), dumps.len());
        assert!(OUTPUTS.iter().filter(|s| s.needs_future_bev).all(|s| s.name == "future_bev"));
    }
}
