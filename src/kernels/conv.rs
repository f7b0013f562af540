//! What both convolution algorithms share: the feature map in the graph, the conv's geometry and
//! epilogue ([`Conv2dOptions`]) and the choice of algorithm ([`ConvAlgo`], [`WinogradTile`]).
//! [`crate::kernels::conv2d`] (the implicit GEMM, which hands Winograd convs on) and
//! [`crate::kernels::winograd`] both import this module and neither imports the other's types,
//! so they form no circle (`kernels::import_tests`).

use crate::error::{Error, Result};
use crate::graph::TensorId;
use crate::kernels::matmul::Activation;
use crate::kernels::tiles::Tiles;
use crate::kernels::Graph;
use crate::tensor::DType;

/// Memory layout of a feature map.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// `[N, H, W, C]`, held in the graph as a 2-D tensor `[N·H·W, C]`.
    Nhwc,
    /// `[N, C, H, W]`, held in the graph with that 4-D shape.
    Nchw,
}

/// A feature map in the graph: tensor plus its logical dimensions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FeatureMap {
    pub id: TensorId,
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub layout: Layout,
}

impl FeatureMap {
    /// The graph shape of a map of these dimensions and layout.
    pub fn graph_shape(layout: Layout, n: usize, h: usize, w: usize, c: usize) -> Vec<usize> {
        match layout {
            Layout::Nhwc => vec![n * h * w, c],
            Layout::Nchw => vec![n, c, h, w],
        }
    }

    /// Wrap an existing tensor, checking that its shape matches.
    pub fn wrap(g: &Graph, id: TensorId, layout: Layout, n: usize, h: usize, w: usize, c: usize) -> Result<Self> {
        let want = Self::graph_shape(layout, n, h, w, c);
        if g.shape(id) != want.as_slice() {
            return Err(Error::Graph(format!(
                "feature map '{}': shape {:?}, expected {want:?} for {layout:?} n={n} h={h} w={w} c={c}",
                g.name(id),
                g.shape(id)
            )));
        }
        Ok(Self { id, n, h, w, c, layout })
    }

    /// A NCHW tensor `[N, C, H, W]` of the graph as a feature map.
    pub fn from_nchw(g: &Graph, id: TensorId) -> Result<Self> {
        let s = g.shape(id).to_vec();
        if s.len() != 4 {
            return Err(Error::Graph(format!("'{}': expected an NCHW tensor [N, C, H, W], got {s:?}", g.name(id))));
        }
        Self::wrap(g, id, Layout::Nchw, s[0], s[2], s[3], s[1])
    }

    /// That the graph tensor has this map's shape; the error names the op `label`.
    pub fn check_shape(&self, g: &Graph, label: &str) -> Result<()> {
        if g.shape(self.id) != Self::graph_shape(self.layout, self.n, self.h, self.w, self.c).as_slice() {
            return Err(Error::Graph(format!("{label}: input shape {:?} does not match {self:?}", g.shape(self.id))));
        }
        Ok(())
    }

    pub fn numel(&self) -> usize {
        self.n * self.h * self.w * self.c
    }
}

/// Output size of a convolution / pooling window: ⌊(in + 2p − k)/s⌋ + 1 (bev-encoder.md §2).
pub fn out_size(input: usize, k: usize, stride: usize, pad: usize) -> Result<usize> {
    if stride == 0 || input + 2 * pad < k {
        return Err(Error::Graph(format!("window {k} stride {stride} pad {pad} does not fit input size {input}")));
    }
    Ok((input + 2 * pad - k) / stride + 1)
}

/// Index of element (n, y, x, c) of a map in `layout`.
#[inline]
pub fn map_index(layout: Layout, (h, w, c): (usize, usize, usize), n: usize, y: usize, x: usize, ch: usize) -> usize {
    match layout {
        Layout::Nhwc => ((n * h + y) * w + x) * c + ch,
        Layout::Nchw => ((n * c + ch) * h + y) * w + x,
    }
}

/// Geometry and epilogue of one convolution.
#[derive(Clone, Copy, Debug)]
pub struct Conv2dOptions {
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
    pub act: Activation,
    /// Layout of the output (and of the residual).
    pub output: Layout,
    /// Override the graph's tile table (defaults: [`crate::kernels::tiles::TileTable::defaults`]).
    pub tiles: Option<Tiles>,
    /// Most K summed by one dispatch (default [`MAX_K_PER_DISPATCH`]); a longer K is split.
    pub max_k_per_dispatch: usize,
    /// Element type of the output (input, weight and residual types come from their tensors).
    pub out_dtype: DType,
    /// Run this 3×3 stride-1 conv by Winograd with this tile ([`crate::kernels::winograd`]); the
    /// weight is then the transformed `[α², C_out, C_in]`. None: implicit GEMM.
    pub winograd: Option<WinogradTile>,
}

impl Conv2dOptions {
    /// A k×k convolution, NHWC output, no activation.
    pub fn square(k: usize, stride: usize, pad: usize) -> Self {
        Self {
            kh: k,
            kw: k,
            stride,
            pad,
            act: Activation::None,
            output: Layout::Nhwc,
            tiles: None,
            max_k_per_dispatch: MAX_K_PER_DISPATCH,
            out_dtype: DType::F32,
            winograd: None,
        }
    }

    pub fn out_dtype(mut self, dtype: DType) -> Self {
        self.out_dtype = dtype;
        self
    }

    pub fn act(mut self, act: Activation) -> Self {
        self.act = act;
        self
    }

    pub fn output(mut self, layout: Layout) -> Self {
        self.output = layout;
        self
    }

    pub fn tiles(mut self, tiles: Tiles) -> Self {
        self.tiles = Some(tiles);
        self
    }

    pub fn winograd(mut self, tile: Option<WinogradTile>) -> Self {
        self.winograd = tile;
        self
    }
}

/// Longest K one dispatch sums. On lavapipe (Mesa 22.3, LLVM 15) the 16x16-per-invocation
/// kernel stops storing after the first output row of each invocation once a dispatch runs more
/// than ~450 K steps (K ≳ 3600: seen at K = 4032..4608, fine at K ≤ 3456; the 4x4 tiles are not
/// affected); ResNet's layer4 3×3 conv has K = 4608. Longer K is therefore split into chunks of at
/// most this length that chain through the residual input: chunk i adds chunk i−1's partial sum,
/// only the last adds the bias and applies the activation. Costs one extra M×N write + read.
pub const MAX_K_PER_DISPATCH: usize = 2304;

/// Output tile size of a Winograd F(m×m, 3×3) convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum WinogradTile {
    /// F(2×2, 3×3): 4×4 input tiles, 16 GEMMs, 2.25× fewer multiplications.
    F2,
    /// F(4×4, 3×3): 6×6 input tiles, 36 GEMMs, 4× fewer multiplications.
    F4,
}

impl WinogradTile {
    /// Output tile side m.
    pub fn m(self) -> usize {
        match self {
            WinogradTile::F2 => 2,
            WinogradTile::F4 => 4,
        }
    }

    /// Input tile side α = m + 2.
    pub fn alpha(self) -> usize {
        self.m() + 2
    }

    /// Transformed positions per tile (α²): the GEMM batch.
    pub fn positions(self) -> usize {
        self.alpha() * self.alpha()
    }

    pub fn name(self) -> &'static str {
        match self {
            WinogradTile::F2 => "F(2x2,3x3)",
            WinogradTile::F4 => "F(4x4,3x3)",
        }
    }
}

/// How the engine runs its 3×3 stride-1 convolutions (`--conv-algo`, `EngineOptions::conv_algo`).
/// Every other conv (stride 2, 1×1, the stem's 7×7) is an implicit GEMM whatever the choice.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum ConvAlgo {
    /// The measured default per layer ([`ConvAlgo::winograd_tile`]).
    #[default]
    Auto,
    /// Implicit GEMM everywhere (the pre-Winograd engine).
    ImplicitGemm,
    /// Winograd with this tile wherever it applies.
    Winograd(WinogradTile),
}

impl ConvAlgo {
    /// The Winograd tile a conv runs with under this choice, None for the implicit GEMM. Winograd
    /// applies to 3×3 stride-1 convs whose C_in and C_out are multiples of 4 (vec4 transforms).
    /// `Auto` is what measured fastest on lavapipe at the model's shapes (docs/perf.md): F(4×4)
    /// for every such conv. GPUs get the same choice (not measured on one).
    pub fn winograd_tile(self, k: usize, stride: usize, cin: usize, cout: usize) -> Option<WinogradTile> {
        if k != 3 || stride != 1 || cin % 4 != 0 || cout % 4 != 0 {
            return None;
        }
        match self {
            ConvAlgo::Auto => Some(WinogradTile::F4),
            ConvAlgo::ImplicitGemm => None,
            ConvAlgo::Winograd(t) => Some(t),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ConvAlgo::Auto => "auto",
            ConvAlgo::ImplicitGemm => "implicit-gemm",
            ConvAlgo::Winograd(WinogradTile::F2) => "winograd-f2",
            ConvAlgo::Winograd(WinogradTile::F4) => "winograd-f4",
        }
    }
}

impl std::fmt::Display for ConvAlgo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for ConvAlgo {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(ConvAlgo::Auto),
            "implicit-gemm" | "gemm" => Ok(ConvAlgo::ImplicitGemm),
            "winograd" | "winograd-f4" => Ok(ConvAlgo::Winograd(WinogradTile::F4)),
            "winograd-f2" => Ok(ConvAlgo::Winograd(WinogradTile::F2)),
            _ => Err(format!(
                "unknown conv algorithm '{s}' (auto, implicit-gemm, winograd-f2, winograd-f4; winograd = winograd-f4)"
            )),
        }
    }
}
