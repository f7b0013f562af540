//! Matrix multiply / linear layer with fused bias, activation and residual (`shaders/matmul.wgsl`).

use crate::device::AdapterClass;
use crate::error::{Error, Result};
use crate::graph::{params, Access, Binding, Dispatch, TensorId};
use crate::kernels::registry::{Define, KernelKey};
use crate::kernels::tiles::uniform_rows;
use crate::kernels::Graph;
use crate::tensor::DType;

/// `struct Params` of shaders/matmul.wgsl.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    stride_a: u32,
    stride_b: u32,
    stride_c: u32,
    /// [`EpilogueSwitches`].
    epilogue: u32,
    _pad: u32,
}

/// The epilogue of a register-tiled dispatch (matmul, conv2d): its `Params.epilogue` bits (the
/// EPI_* constants of shaders/block_bias.wgsl: bias, a ReLU, the residual, the residual joining
/// before the activation) and the variant's `ACT`. Uniform switches rather than variant
/// constants, so that one pipeline per tile shape serves all of them: each variant of the big CPU
/// tiles is seconds of LLVM JIT on a cold lavapipe (docs/perf.md, sessions 11 and 18).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct EpilogueSwitches {
    pub bits: u32,
    /// `ACT`: identity for a ReLU, which a bit applies.
    pub act: u32,
}

impl EpilogueSwitches {
    pub fn new(act: Activation, bias: bool, residual: bool, residual_before_act: bool) -> Self {
        const EPI_RELU: u32 = 1;
        const EPI_RESIDUAL_BEFORE_ACT: u32 = 2;
        const EPI_BIAS: u32 = 4;
        const EPI_RESIDUAL: u32 = 8;
        let relu = act == Activation::Relu;
        let bits = if relu { EPI_RELU } else { 0 }
            | if residual && residual_before_act { EPI_RESIDUAL_BEFORE_ACT } else { 0 }
            | if bias { EPI_BIAS } else { 0 }
            | if residual { EPI_RESIDUAL } else { 0 };
        Self { bits, act: if relu { Activation::None.code() } else { act.code() } }
    }

    /// The variant constant `ACT`.
    pub fn define(self) -> Define {
        Define::U32("ACT", self.act)
    }
}

/// The residual part of a register-tiled variant (matmul, conv2d): its `HAS_RESIDUAL` (the
/// variant has the code to read a residual) and `R_T`, for a dispatch with a residual of element
/// type `residual` (or none) writing `out`. On CPU adapters every variant has the code, behind the
/// `EPI_RESIDUAL` switch, so that a tile shape used with and without a residual is one pipeline
/// (each 32×32 one is seconds of lavapipe JIT; its stores are a row loop there, where the switch
/// is one branch per column quad: [`stores_in_row_loop`]). Without a residual, `R_T` is then the
/// output's type (a residual has its type), so the f16 engine's variants merge too. Elsewhere a
/// variant has the residual code only when it reads one.
pub(crate) fn residual_variant(class: AdapterClass, residual: Option<DType>, out: DType) -> (bool, DType) {
    match class {
        AdapterClass::Cpu => (true, residual.unwrap_or(out)),
        AdapterClass::Gpu => (residual.is_some(), residual.unwrap_or(DType::F32)),
    }
}

pub use crate::kernels::activation::{erf, Activation};

/// Layout of the B operand.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BLayout {
    /// B is [K, N].
    KN,
    /// B is [N, K] (`nn.Linear` weight as stored: y = x·Wᵀ).
    NK,
}

pub use crate::kernels::tiles::Tiles;

impl Tiles {
    /// The header constants BM, BN, BK, TM, TN of a kernel variant using these tiles.
    pub fn defines(&self) -> Vec<Define> {
        vec![
            Define::U32("BM", self.bm),
            Define::U32("BN", self.bn),
            Define::U32("BK", self.bk),
            Define::U32("TM", self.tm),
            Define::U32("TN", self.tn),
        ]
    }

    pub(crate) fn validate(&self) -> Result<()> {
        let threads = self.threads();
        let ok = self.bm % self.tm == 0
            && self.tm % 4 == 0
            && self.bm % 4 == 0
            && self.bn % self.tn == 0
            && self.tn % 4 == 0
            && (self.bm * self.bk) % threads == 0
            && (self.bn * self.bk) % threads == 0
            && (self.bn * self.bk) % 4 == 0;
        if ok {
            Ok(())
        } else {
            Err(Error::Graph(format!("invalid matmul tiles {self:?}")))
        }
    }
}

/// Options of one matmul.
#[derive(Clone, Copy, Debug)]
pub struct MatmulOptions {
    pub b_layout: BLayout,
    pub act: Activation,
    /// Override the graph's tile table (benchmarks, tests, the tuner).
    pub tiles: Option<Tiles>,
    /// Element type of C (default f32).
    pub out_dtype: DType,
}

impl Default for MatmulOptions {
    fn default() -> Self {
        Self { b_layout: BLayout::NK, act: Activation::None, tiles: None, out_dtype: DType::F32 }
    }
}

fn dims(g: &Graph, a: TensorId, b: TensorId, layout: BLayout) -> Result<(usize, usize, usize, usize, bool)> {
    let sa = g.shape(a).to_vec();
    let sb = g.shape(b).to_vec();
    let bad = || Error::Graph(format!("matmul: incompatible shapes A {sa:?}, B {sb:?} ({layout:?})"));
    let (batch, m, k) = match sa.len() {
        2 => (1, sa[0], sa[1]),
        3 => (sa[0], sa[1], sa[2]),
        _ => return Err(bad()),
    };
    let (bb, kb, n) = match (sb.len(), layout) {
        (2, BLayout::KN) => (1, sb[0], sb[1]),
        (2, BLayout::NK) => (1, sb[1], sb[0]),
        (3, BLayout::KN) => (sb[0], sb[1], sb[2]),
        (3, BLayout::NK) => (sb[0], sb[2], sb[1]),
        _ => return Err(bad()),
    };
    if kb != k || (bb != 1 && bb != batch) {
        return Err(bad());
    }
    Ok((batch, m, n, k, bb > 1))
}

/// C = act(A·op(B) + bias) + residual. A is [M, K] or [batch, M, K]; B per `b_layout`, optionally
/// batched; bias [N]; residual has C's shape. Returns C ([M, N] or [batch, M, N]) of element type
/// `opts.out_dtype`. A, B and the residual may each be f32 or f16 (their tensors say which); the
/// bias is f32 and the sums are f32.
pub fn matmul(
    g: &mut Graph,
    label: &str,
    a: TensorId,
    b: TensorId,
    bias: Option<TensorId>,
    residual: Option<TensorId>,
    opts: MatmulOptions,
) -> Result<TensorId> {
    let (batch, m, n, k, b_batched) = dims(g, a, b, opts.b_layout)?;
    let out_shape: Vec<usize> = if g.shape(a).len() == 3 { vec![batch, m, n] } else { vec![m, n] };
    if let Some(r) = residual {
        if g.shape(r) != out_shape.as_slice() {
            return Err(Error::Graph(format!("{label}: residual shape {:?}, expected {out_shape:?}", g.shape(r))));
        }
    }
    let c = g.tensor(label, &out_shape, opts.out_dtype);
    matmul_into(g, label, a, b, bias, residual, c, opts, (batch, m, n, k, b_batched), Epilogue::ResidualAfterAct)?;
    Ok(c)
}

/// `y = act(x·Wᵀ + bias)` for x of shape [..., K] and W [N, K] (`nn.Linear`); y is [..., N].
pub fn linear(
    g: &mut Graph,
    label: &str,
    x: TensorId,
    w: TensorId,
    bias: Option<TensorId>,
    act: Activation,
) -> Result<TensorId> {
    linear_residual(g, label, x, w, bias, None, act)
}

/// `y = act(x·Wᵀ + bias) + residual`.
pub fn linear_residual(
    g: &mut Graph,
    label: &str,
    x: TensorId,
    w: TensorId,
    bias: Option<TensorId>,
    residual: Option<TensorId>,
    act: Activation,
) -> Result<TensorId> {
    let xs = g.shape(x).to_vec();
    let ws = g.shape(w).to_vec();
    if xs.is_empty() || ws.len() != 2 || ws[1] != *xs.last().unwrap() {
        return Err(Error::Graph(format!("{label}: linear of x {xs:?} with weight {ws:?}")));
    }
    let k = ws[1];
    let n = ws[0];
    let m: usize = xs[..xs.len() - 1].iter().product();
    let mut out_shape = xs.clone();
    *out_shape.last_mut().unwrap() = n;
    if let Some(r) = residual {
        if g.shape(r) != out_shape.as_slice() {
            return Err(Error::Graph(format!("{label}: residual shape {:?}, expected {out_shape:?}", g.shape(r))));
        }
    }
    let y = g.tensor(label, &out_shape, DType::F32);
    let opts = MatmulOptions { b_layout: BLayout::NK, act, ..Default::default() };
    matmul_into(g, label, x, w, bias, residual, y, opts, (1, m, n, k, false), Epilogue::ResidualAfterAct)?;
    Ok(y)
}

/// Where the residual joins in the epilogue.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Epilogue {
    /// `act(acc + bias) + residual` (the matmul / linear semantics).
    ResidualAfterAct,
    /// `act(acc + bias + residual)` (the convolution semantics: ResNet's ReLU after the shortcut).
    ResidualBeforeAct,
}

/// A 1×1 stride-1 convolution of an NHWC map `a` `[M, C_in]` with weight `w` `[C_out, C_in]`
/// into `c` `[M, C_out]` as a GEMM with the conv epilogue `act(a·wᵀ + bias + residual)`
/// ([`crate::kernels::conv2d::conv2d`] routes such convs here: no im2col address arithmetic).
#[allow(clippy::too_many_arguments)]
pub(crate) fn conv1x1_into(
    g: &mut Graph,
    label: &str,
    a: TensorId,
    w: TensorId,
    bias: Option<TensorId>,
    residual: Option<TensorId>,
    c: TensorId,
    act: Activation,
    tiles: Tiles,
) -> Result<()> {
    let (m, k, n) = (g.shape(a)[0], g.shape(a)[1], g.shape(w)[0]);
    let opts = MatmulOptions { b_layout: BLayout::NK, act, tiles: Some(tiles), ..Default::default() };
    matmul_into(g, label, a, w, bias, residual, c, opts, (1, m, n, k, false), Epilogue::ResidualBeforeAct)
}

#[allow(clippy::too_many_arguments)]
fn matmul_into(
    g: &mut Graph,
    label: &str,
    a: TensorId,
    b: TensorId,
    bias: Option<TensorId>,
    residual: Option<TensorId>,
    c: TensorId,
    opts: MatmulOptions,
    dims: (usize, usize, usize, usize, bool),
    epilogue: Epilogue,
) -> Result<()> {
    // On CPU adapters a GELU GEMM is the plain GEMM and a GELU pass over its f32 output: GELU as
    // the constant ACT made a register-tiled variant of its own (seconds of lavapipe JIT at a
    // cold start, for the token learner's fc1), and GELU as an epilogue switch put its code into every
    // variant's stores, which cost more JIT than it saved (docs/perf.md, session 19). The pass
    // applies the same function to the same f32 values, so the result is bit-identical.
    if opts.act == Activation::Gelu
        && g.target().class == AdapterClass::Cpu
        && residual.is_none()
        && g.dtype(c) == DType::F32
    {
        let shape = g.shape(c).to_vec();
        let pre = g.tensor(&format!("{label} (before GELU)"), &shape, DType::F32);
        let plain = MatmulOptions { act: Activation::None, ..opts };
        matmul_into(g, label, a, b, bias, None, pre, plain, dims, epilogue)?;
        return crate::kernels::elementwise::unary_into(g, &format!("{label} (GELU)"), pre, Activation::Gelu, 1.0, c);
    }
    let (batch, m, n, k, b_batched) = dims;
    if let Some(bias) = bias {
        if g.shape(bias) != [n] || g.dtype(bias) != DType::F32 {
            let (shape, dtype) = (g.shape(bias), g.dtype(bias));
            return Err(Error::Graph(format!("{label}: bias shape {shape:?} ({dtype:?}), expected [{n}] f32")));
        }
    }
    let tiles = opts
        .tiles
        .or_else(|| crate::kernels::tiles::small_m_tiles(g.target().class, m))
        .unwrap_or_else(|| g.target().tiles.matmul(n, k));
    let vec4_io = !crate::kernels::tiles::scalar_io(g.target().class, &tiles);
    tiles.validate()?;
    let switches =
        EpilogueSwitches::new(opts.act, bias.is_some(), residual.is_some(), epilogue == Epilogue::ResidualBeforeAct);
    let (residual_code, residual_dtype) = residual_variant(g.target().class, residual.map(|r| g.dtype(r)), g.dtype(c));
    let mut defines = tiles.defines();
    // vec4 tile loads along k: K % 4 == 0 keeps every quad (and every batch base) 4-aligned, and
    // the quads of a tile must share out evenly among the invocations.
    let vec4_a = vec4_io && k.is_multiple_of(4) && quad_loads_fit(&tiles, tiles.bm);
    let vec4_b = vec4_a && opts.b_layout == BLayout::NK && quad_loads_fit(&tiles, tiles.bn);
    defines.extend([
        Define::Bool("VEC4_A", vec4_a),
        Define::Bool("VEC4_B", vec4_b),
        Define::Bool("B_TRANSPOSED", opts.b_layout == BLayout::NK),
        Define::Bool("HAS_RESIDUAL", residual_code),
        Define::Bool("VEC4_OUT", vec4_io && n % 4 == 0),
        Define::Type("A_T", g.dtype(a)),
        Define::Type("B_T", g.dtype(b)),
        Define::Type("R_T", residual_dtype),
        Define::Type("C_T", g.dtype(c)),
    ]);
    defines.push(switches.define());
    let key = KernelKey::new("matmul", "main", defines);
    let (decl, step, store) = register_tile_code(
        &tiles,
        uniform_rows(g.target().cpu_subgroup_size, &tiles),
        "c_base, ",
        stores_in_row_loop(g.target().class, residual_code),
    );
    let loads = tile_load_calls(&tiles, tiles.bm, vec4_a, "load_a_elem", "row0, k0, a_base")
        + &tile_load_calls(&tiles, tiles.bn, vec4_b, "load_b_elem", "col0, k0, b_base");
    let key = key
        .with_generated("acc_decl", decl)
        .with_generated("tile_loads", loads)
        .with_generated("acc_step", step)
        .with_generated("acc_store", store);

    let params = params(&MatmulParams {
        m: m as u32,
        n: n as u32,
        k: k as u32,
        stride_a: (m * k) as u32,
        stride_b: if b_batched { n * k } else { 0 } as u32,
        stride_c: (m * n) as u32,
        epilogue: switches.bits,
        _pad: 0,
    });
    let ph = g.placeholder();
    let bindings = vec![
        Binding { slot: 1, tensor: a, access: Access::Read },
        Binding { slot: 2, tensor: b, access: Access::Read },
        Binding { slot: 3, tensor: bias.unwrap_or(ph), access: Access::Read },
        Binding { slot: 4, tensor: residual.unwrap_or(ph), access: Access::Read },
        Binding { slot: 5, tensor: c, access: Access::Write },
    ];
    let workgroups = [(n as u32).div_ceil(tiles.bn), (m as u32).div_ceil(tiles.bm), batch as u32];
    let flops = 2 * (batch * m * n * k) as u64;
    let size = |t: TensorId| g.dtype(t).size();
    let b_copies = if b_batched { batch } else { 1 };
    let bytes = (batch * (m * k * size(a) + m * n * size(c)) + b_copies * n * k * size(b)) as u64;
    g.dispatch(label, Dispatch { key, params, bindings, workgroups, flops, bytes })
}

/// Straight-line code for a TM x TN register block held in named vec4 accumulators
/// (`acc_<i>_<j>` covers row i, columns 4j..4j+3): declarations (with [`tile_bases_code`]), the
/// FMA block of one whole K step (all BK values of k), and the stores `store4(<store_args>r, col,
/// acc, bias)` (the matmul passes its batch base first, the conv nothing). Shared with the
/// convolution kernel, which uses the same register tile and workgroup-memory layout.
///
/// With `row_loop` ([`stores_in_row_loop`]) the stores run in a loop over the block's rows, one
/// row of TN / 4 `store4` per iteration, from per-column-quad arrays `col_<j>[i]`; otherwise they
/// are TM · TN / 4 straight-line calls. The same values reach the same `store4`, so results are
/// bit-identical either way.
pub fn register_tile_code(t: &Tiles, uniform_rows: bool, store_args: &str, row_loop: bool) -> (String, String, String) {
    use std::fmt::Write as _;
    let (mut decl, mut store) = (tile_bases_code(t, uniform_rows), bias_loads_code(t));
    for i in 0..t.tm {
        for j in 0..t.tn / 4 {
            let _ = writeln!(decl, "    var acc_{i}_{j} = vec4<f32>(0.0);");
            if !row_loop {
                let _ = writeln!(store, "    store4({store_args}r0 + {i}u, c0 + {}u, acc_{i}_{j}, bias_{j});", 4 * j);
            }
        }
    }
    if row_loop {
        for j in 0..t.tn / 4 {
            let column: Vec<String> = (0..t.tm).map(|i| format!("acc_{i}_{j}")).collect();
            let _ = writeln!(store, "    var col_{j} = array<vec4<f32>, {}>({});", t.tm, column.join(", "));
        }
        // A run-time trip count (the rows left in M), so that the shader compiler keeps the loop
        // instead of unrolling it back into straight-line stores.
        let _ = writeln!(store, "    let rows = select(0u, min({}u, p.m - r0), r0 < p.m);", t.tm);
        let _ = writeln!(store, "    for (var i = 0u; i < rows; i++) {{");
        for j in 0..t.tn / 4 {
            let _ = writeln!(store, "        store4({store_args}r0 + i, c0 + {}u, col_{j}[i], bias_{j});", 4 * j);
        }
        let _ = writeln!(store, "    }}");
    }
    (decl, k_step_code(t), store)
}

/// Whether a register-tiled kernel stores its block in a loop over rows
/// ([`register_tile_code`]): on CPU adapters, for the variants with the residual code (there:
/// all, [`residual_variant`]). lavapipe turns every buffer access with per-lane addresses into a
/// loop over the SIMD lanes, and LLVM's time for a 32×32 block grows with those loops while its
/// accumulators are live: the residual's loads double the straight-line store phase, which then
/// costs more to JIT than the FMA block. In a loop the stores and loads are emitted once per column
/// quad (docs/perf.md, session 13). Without residual code the loop gains nothing (its per-column
/// arrays cost as much to compile as the stores they replace), and on GPUs a dynamically indexed
/// array would live in slow local memory. The loop adds at most TM iterations to lavapipe's loop
/// limiter (65 535 in all per invocation).
pub fn stores_in_row_loop(class: AdapterClass, has_residual_code: bool) -> bool {
    class == AdapterClass::Cpu && has_residual_code
}

/// The loads of one K step into a tile of `extent` rows (BM for A, BN for B) as straight-line calls
/// `call(tid + l·THREADS, args)`, one per element this invocation loads: no loop, because lavapipe
/// ends a shader invocation's loops after 65 535 iterations in all (see `shaders/matmul.wgsl`).
/// Shared with the convolution kernel's weight-tile loads.
/// With `quads`, each call loads a quad of 4 consecutive k ([`quad_loads_fit`]), so a quarter as
/// many calls.
pub fn tile_load_calls(t: &Tiles, extent: u32, quads: bool, call: &str, args: &str) -> String {
    let threads = t.threads();
    let per = extent * t.bk / if quads { 4 } else { 1 } / threads;
    (0..per).map(|l| format!("        {call}(tid + {}u, {args});\n", l * threads)).collect()
}

/// Whether the tile of `extent` rows (BM for A, BN for B) can be loaded by quads of k (the
/// kernels' VEC4_A / VEC4_B): BK a multiple of 4 and the quads shared out evenly among the
/// invocations. The caller checks that the operand's k run is whole quads (K % 4 == 0).
pub fn quad_loads_fit(t: &Tiles, extent: u32) -> bool {
    t.bk.is_multiple_of(4) && (extent * t.bk / 4).is_multiple_of(t.threads())
}

/// `bias_<j>`: the bias of the block's columns 4j..4j+3, loaded once for all TM rows.
fn bias_loads_code(t: &Tiles) -> String {
    (0..t.tn / 4).map(|j| format!("    let bias_{j} = bias4(c0 + {}u);\n", 4 * j)).collect()
}

/// `a_r` / `b_r`: the invocation's first vec4 of an `a_tile` / `b_tile` row. With `uniform_rows`
/// (see [`crate::kernels::tiles::uniform_rows`]: a row of the workgroup is exactly one subgroup) `a_r`
/// is taken through `subgroupBroadcastFirst`, which tells the compiler it is the same for every
/// lane: lavapipe then reads each A value once for all 8 lanes of its SIMD vector (a scalar load and
/// a broadcast) instead of one lane at a time (docs/perf.md).
fn tile_bases_code(t: &Tiles, uniform_rows: bool) -> String {
    let a_r = format!("lid.y * {}u", t.tm / 4);
    let a_r = if uniform_rows { format!("subgroupBroadcastFirst({a_r})") } else { a_r };
    format!("    let a_r = {a_r};\n    let b_r = lid.x * {}u;\n", t.tn / 4)
}

/// The FMA block of one K step over the BK k values of the tiles in workgroup memory
/// (`a_tile[k][m / 4]`, `b_tile[k][n / 4]`; `a_r` / `b_r` are the invocation's first vec4 of a
/// row). The k loop is unrolled and each accumulator takes its BK products as one nested `fma`
/// chain, in k order (the same operations, in the same order, as a loop of `acc = fma(a, b, acc)`,
/// so results are unchanged): lavapipe keeps loop-carried variables in memory and blends every
/// write with the execution mask, so one write per accumulator per K step instead of BK writes
/// removes most of the inner loop's loads, blends and stores (docs/perf.md).
fn k_step_code(t: &Tiles) -> String {
    use std::fmt::Write as _;
    const LANE: [&str; 4] = ["x", "y", "z", "w"];
    let (tm4, tn4) = (t.tm / 4, t.tn / 4);
    let mut step = String::new();
    for kk in 0..t.bk {
        for j in 0..tn4 {
            let _ = writeln!(step, "        let b_{j}_{kk} = b_tile[b_r + {}u];", kk * t.bn / 4 + j);
        }
        for q in 0..tm4 {
            let _ = writeln!(step, "        let a4_{q}_{kk} = a_tile[a_r + {}u];", kk * t.bm / 4 + q);
        }
    }
    for i in 0..t.tm {
        let (q, lane) = (i / 4, LANE[(i % 4) as usize]);
        for j in 0..tn4 {
            let mut e = format!("acc_{i}_{j}");
            for kk in 0..t.bk {
                e = format!("fma(vec4<f32>(a4_{q}_{kk}.{lane}), b_{j}_{kk}, {e})");
            }
            let _ = writeln!(step, "        acc_{i}_{j} = {e};");
        }
    }
    step
}

/// CPU reference: the same function in f64 accumulation. `a` is [batch, m, k], `b` per layout
/// (batched if its length is batch·n·k, else shared).
#[allow(clippy::too_many_arguments)]
pub fn matmul_reference(
    a: &[f32],
    b: &[f32],
    bias: Option<&[f32]>,
    residual: Option<&[f32]>,
    batch: usize,
    m: usize,
    n: usize,
    k: usize,
    layout: BLayout,
    act: Activation,
) -> Vec<f32> {
    let b_batched = b.len() == batch * n * k && batch > 1;
    let mut c = vec![0f32; batch * m * n];
    for z in 0..batch {
        let bb = if b_batched { &b[z * n * k..(z + 1) * n * k] } else { b };
        for i in 0..m {
            for j in 0..n {
                let mut s = 0f64;
                for l in 0..k {
                    let bv = match layout {
                        BLayout::KN => bb[l * n + j],
                        BLayout::NK => bb[j * k + l],
                    };
                    s += a[z * m * k + i * k + l] as f64 * bv as f64;
                }
                if let Some(bias) = bias {
                    s += bias[j] as f64;
                }
                let mut v = act.apply(s);
                if let Some(r) = residual {
                    v += r[z * m * n + i * n + j] as f64;
                }
                c[z * m * n + i * n + j] = v as f32;
            }
        }
    }
    c
}
