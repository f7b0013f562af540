//! Tile shapes of the register-tiled kernels (matmul, conv2d, the Winograd GEMM), their shape
//! classes, and every default tile in one table ([`TileTable::defaults`]). A leaf module: it
//! imports nothing of the crate but the device (`kernels::import_tests` checks that), so the
//! graph, the kernels and the tuner can all depend on it without a circle. [`Target`] bundles
//! what the kernels need to know of the device they build for; a graph carries one without
//! looking inside.

use serde::{Deserialize, Serialize};

use std::sync::Arc;

use crate::device::{AdapterClass, GpuContext};

/// Tile configuration: workgroup tile BM x BN, K step BK, per-invocation block TM x TN.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Tiles {
    pub bm: u32,
    pub bn: u32,
    pub bk: u32,
    pub tm: u32,
    pub tn: u32,
}

/// `BMxBN/TMxTN`, with `kBK` when BK is not 8: e.g. `128x128/16x16`.
impl std::fmt::Display for Tiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}/{}x{}", self.bm, self.bn, self.tm, self.tn)?;
        if self.bk != 8 {
            write!(f, " k{}", self.bk)?;
        }
        Ok(())
    }
}

const fn t(bm: u32, bn: u32, tm: u32, tn: u32) -> Tiles {
    Tiles { bm, bn, bk: 8, tm, tn }
}

impl Tiles {
    /// The general tiles for an adapter class (the matmul classes whose N the tile's columns
    /// divide). On a CPU rasteriser (lavapipe) each invocation is one SIMD lane, so big blocks
    /// amortise the barriers: [`CPU_WIDE_TILES`]. GPUs get 8x8 blocks in 16x16 workgroups (a
    /// 128x128 tile, 64 accumulators per thread).
    pub fn for_class(class: AdapterClass) -> Self {
        match class {
            AdapterClass::Cpu => CPU_WIDE_TILES,
            AdapterClass::Gpu => GPU_TILES,
        }
    }

    /// Invocations per workgroup: (BM / TM) · (BN / TN).
    pub fn threads(&self) -> u32 {
        (self.bm / self.tm) * (self.bn / self.tn)
    }
}

/// The CPU adapters' general tile ([`Tiles::for_class`]; also the 1×1 convs with C_out > 64):
/// 32×32 blocks, 1024 accumulators per invocation (measurements in docs/perf.md). Each such
/// pipeline takes long to JIT-compile, paid once per process;
/// [`KernelRegistry::precompile`](crate::kernels::registry::KernelRegistry::precompile) spreads
/// the compiles over the cores. K steps of 4, not 8: the unrolled FMA block of a K step is half as
/// long, which shortens lavapipe's JIT of this variant and so a cold first frame, with the steady
/// frame unchanged (docs/perf.md, session 19).
pub const CPU_WIDE_TILES: Tiles = Tiles { bk: 4, ..t(256, 256, 32, 32) };

/// The CPU tile of the k×k convs with C_out > 64 (the stride-2 3×3 convs and the Winograd
/// GEMMs): 32×16 blocks, the tuner's winner there (docs/perf.md).
pub const CPU_WIDE_KXK_TILES: Tiles = t(256, 128, 32, 16);

/// The GPU class's general tile.
const GPU_TILES: Tiles = t(128, 128, 8, 8);

/// A tile whose 64 columns match the narrow layers (N or C_out ≤ 64), so that no half of every
/// tile is spent on columns past N. On the CPU it keeps 8 invocations across (32×8 blocks):
/// lavapipe packs 8 consecutive invocations of a row into one SIMD batch, so they share their
/// A-tile reads (broadcast loads), where 16×16 blocks (4 across) would straddle two rows and
/// turn every A read into a gather (docs/perf.md).
const CPU_NARROW_TILES: Tiles = t(256, 64, 32, 8);
const GPU_NARROW_TILES: Tiles = t(128, 64, 8, 8);

/// Every default tile: per adapter class, one row per shape class ([`MatmulClass::ALL`],
/// [`ConvClass::ALL`]). The general tile, except where its columns would sit idle (a tile whose
/// width divides the class's N instead: 192 columns for the offsets + logits GEMMs on the CPU)
/// and the CPU's wider k×k conv tile.
const DEFAULTS: [(AdapterClass, TileTable); 2] = [
    (
        AdapterClass::Cpu,
        TileTable {
            matmul: [CPU_NARROW_TILES, CPU_WIDE_TILES, t(128, 192, 16, 12), CPU_WIDE_TILES, CPU_WIDE_TILES],
            conv: [CPU_NARROW_TILES, CPU_NARROW_TILES, CPU_WIDE_TILES, CPU_WIDE_KXK_TILES],
        },
    ),
    (
        AdapterClass::Gpu,
        TileTable {
            matmul: [GPU_NARROW_TILES, GPU_TILES, GPU_NARROW_TILES, GPU_TILES, GPU_TILES],
            conv: [GPU_NARROW_TILES, GPU_NARROW_TILES, GPU_TILES, GPU_TILES],
        },
    ),
];

/// Shape classes of the matmul family (`C[M, N] = A[M, K]·B`). The model's GEMMs: N = 192/256
/// with K = 256 (TSA/SCA offsets+logits, value and output projections), N = 256 with K = 512 (FFN
/// down), N = 512 with K = 256 (FFN up), and the planning head's narrow ones (N ≤ 64).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum MatmulClass {
    /// N ≤ 64.
    NarrowN,
    /// 64 < N ≤ 256, K ≤ 256, N a multiple of 128.
    MidNShortK,
    /// 64 < N ≤ 256, N not a multiple of 128 (the 192-column offsets + logits GEMMs, which a
    /// 128-column tile covers with a quarter of its columns idle).
    MidNOdd,
    /// 64 < N ≤ 256, K > 256, N a multiple of 128.
    MidNLongK,
    /// N > 256.
    WideN,
}

impl MatmulClass {
    pub const ALL: [MatmulClass; 5] = [
        MatmulClass::NarrowN,
        MatmulClass::MidNShortK,
        MatmulClass::MidNOdd,
        MatmulClass::MidNLongK,
        MatmulClass::WideN,
    ];

    pub fn of(n: usize, k: usize) -> Self {
        match (n, k) {
            (n, _) if n <= 64 => MatmulClass::NarrowN,
            (n, _) if n <= 256 && !n.is_multiple_of(128) => MatmulClass::MidNOdd,
            (n, k) if n <= 256 && k <= 256 => MatmulClass::MidNShortK,
            (n, _) if n <= 256 => MatmulClass::MidNLongK,
            _ => MatmulClass::WideN,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            MatmulClass::NarrowN => "matmul N<=64",
            MatmulClass::MidNShortK => "matmul N<=256 K<=256",
            MatmulClass::MidNOdd => "matmul N<=256 N%128!=0",
            MatmulClass::MidNLongK => "matmul N<=256 K>256",
            MatmulClass::WideN => "matmul N>256",
        }
    }

    /// The hand-picked tiles of this class on an adapter class (from [`TileTable::defaults`]).
    pub fn default_tiles(self, class: AdapterClass) -> Tiles {
        TileTable::defaults(class).matmul[self.index()]
    }

    pub(crate) fn index(self) -> usize {
        Self::ALL.iter().position(|&c| c == self).expect("listed in ALL")
    }
}

/// Shape classes of the conv family. The model's convs: C_out = 64 (stem 7×7, layer1's 1×1 and
/// 3×3) and C_out ≥ 128 (layers 2–4, FPN), each as 1×1 and k×k.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ConvClass {
    Narrow1x1,
    NarrowKxK,
    Wide1x1,
    WideKxK,
}

impl ConvClass {
    pub const ALL: [ConvClass; 4] =
        [ConvClass::Narrow1x1, ConvClass::NarrowKxK, ConvClass::Wide1x1, ConvClass::WideKxK];

    pub fn of(cout: usize, kh: usize, kw: usize) -> Self {
        match (cout <= 64, kh * kw == 1) {
            (true, true) => ConvClass::Narrow1x1,
            (true, false) => ConvClass::NarrowKxK,
            (false, true) => ConvClass::Wide1x1,
            (false, false) => ConvClass::WideKxK,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ConvClass::Narrow1x1 => "conv Cout<=64 1x1",
            ConvClass::NarrowKxK => "conv Cout<=64 kxk",
            ConvClass::Wide1x1 => "conv Cout>64 1x1",
            ConvClass::WideKxK => "conv Cout>64 kxk",
        }
    }

    /// The hand-picked tiles of this class on an adapter class (from [`TileTable::defaults`]).
    pub fn default_tiles(self, class: AdapterClass) -> Tiles {
        TileTable::defaults(class).conv[self.index()]
    }

    pub(crate) fn index(self) -> usize {
        Self::ALL.iter().position(|&c| c == self).expect("listed in ALL")
    }
}

/// Most rows of a GEMM that [`small_m_tiles`] covers.
pub const SMALL_M: usize = 32;

/// Tiles for a GEMM of at most [`SMALL_M`] rows on a CPU adapter, ahead of the class table: the
/// planning head's token matmuls (M = 16 scene tokens: T = A·X with K = 10 000, the decoders'
/// projections), its way-point output (M = 18, N = 2) and the CAN-bus MLP (M = 1). One row of 8
/// invocations covers 16 rows, so little of the tile idles and the A-row reads are uniform
/// (docs/perf.md). Blocks of 16×4: these GEMMs are milliseconds of a frame, and a 16×16 block took
/// lavapipe seconds of JIT per variant at a cold start (docs/perf.md, session 18), and so did the
/// way-point output's own 32×8 variant (session 19). Not tuned (the class table is keyed by N and
/// K); None elsewhere.
pub fn small_m_tiles(class: AdapterClass, m: usize) -> Option<Tiles> {
    (class == AdapterClass::Cpu && m <= SMALL_M).then_some(CPU_SMALL_M_TILES)
}

/// [`small_m_tiles`]' tiles.
pub const CPU_SMALL_M_TILES: Tiles = t(16, 32, 16, 4);

/// Whether a matmul with these tiles loads and stores scalars whatever K and N (no VEC4_A,
/// VEC4_B, VEC4_OUT): the small-M tiles on CPU adapters, so that the small-M GEMMs of one B layout
/// are one pipeline. They are a small part of a frame, and each variant was lavapipe JIT at a cold
/// start (docs/perf.md, session 19).
pub fn scalar_io(class: AdapterClass, tiles: &Tiles) -> bool {
    class == AdapterClass::Cpu && *tiles == CPU_SMALL_M_TILES
}

/// Whether a register-tiled kernel (matmul, conv2d) with these tiles may treat its A-tile row
/// offset as uniform per subgroup: true where each row of the workgroup (BN / TN invocations) is
/// a whole number of subgroups. Only CPU adapters qualify (`cpu_subgroup_size` is
/// [`Target::cpu_subgroup_size`]): there a subgroup is a SIMD vector of consecutive
/// invocations (lavapipe: 8), which Vulkan does not promise in general.
pub fn uniform_rows(cpu_subgroup_size: Option<u32>, t: &Tiles) -> bool {
    cpu_subgroup_size.is_some_and(|s| (t.bn / t.tn) % s == 0)
}

/// Tiles per shape class; graphs look their kernels' tiles up here.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TileTable {
    /// Indexed like [`MatmulClass::ALL`].
    pub matmul: [Tiles; 5],
    /// Indexed like [`ConvClass::ALL`].
    pub conv: [Tiles; 4],
}

impl TileTable {
    /// The hand-picked tiles of an adapter class (what the engine used before tuning existed).
    pub fn defaults(class: AdapterClass) -> Self {
        DEFAULTS.iter().find(|(c, _)| *c == class).map(|(_, t)| t.clone()).expect("every class has defaults")
    }

    pub fn matmul(&self, n: usize, k: usize) -> Tiles {
        self.matmul[MatmulClass::of(n, k).index()]
    }

    pub fn conv(&self, cout: usize, kh: usize, kw: usize) -> Tiles {
        self.conv[ConvClass::of(cout, kh, kw).index()]
    }

    /// (class name, tiles) rows for reports.
    pub fn rows(&self) -> Vec<(String, String)> {
        let m = MatmulClass::ALL.iter().map(|c| (c.name().to_string(), self.matmul[c.index()].to_string()));
        let c = ConvClass::ALL.iter().map(|c| (c.name().to_string(), self.conv[c.index()].to_string()));
        m.chain(c).collect()
    }
}

/// What the kernels build for: the adapter class (workgroup shapes), the tiles per shape class,
/// f16 support and the CPU subgroup size. Every [`crate::kernels::Graph`] carries one, which the
/// graph itself never reads (its only device fact, the dispatch limit, it takes from the device).
#[derive(Clone, Debug, PartialEq)]
pub struct Target {
    /// Adapter class, so that kernels pick the tile shapes of the hardware they will run on.
    pub class: AdapterClass,
    /// Tiles per shape class of the matmul and conv kernels (the class defaults unless the engine
    /// sets a tuned table).
    pub tiles: Arc<TileTable>,
    /// Whether f16 kernels may be used.
    pub shader_f16: bool,
    /// [`crate::device::Capabilities::fixed_subgroup_size`], on CPU adapters only (see
    /// [`uniform_rows`]).
    pub cpu_subgroup_size: Option<u32>,
}

impl Target {
    /// The device's target with the class's default tiles.
    pub fn for_device(ctx: &GpuContext) -> Self {
        Self {
            class: ctx.class,
            tiles: Arc::new(TileTable::defaults(ctx.class)),
            shader_f16: ctx.caps.shader_f16,
            // The CPU class on a CPU device only: forcing the class on a GPU does not make its
            // subgroups SIMD vectors of consecutive invocations.
            cpu_subgroup_size: ctx
                .caps
                .fixed_subgroup_size
                .filter(|_| ctx.class == AdapterClass::Cpu && ctx.is_software()),
        }
    }
}
