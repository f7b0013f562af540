//! Deterministic synthetic weights and frames: the Rust twin of `tools/reference/generator.py`.
//!
//! The contract (RNG, recipe format, weight and image formulas, checksums) is written down in
//! `tests/README.md`, section "Generator contract". A recipe (`tests/golden/<case>/recipe.json`,
//! a few hundred kB) fully determines the full-size weights (583 keys, ~127 MB as f32) and the
//! frame bundles, so tests can regenerate them without PyTorch and without committing them.
//!
//! Public API:
//! * [`Recipe`] (`Recipe::load`, `Recipe::from_json_str`) — deserialised `recipe.json`.
//! * [`generate_weight`] / [`generate_weights`] — values of one key / all keys, as `f32`.
//!   `I64` entries (`num_batches_tracked`) are returned as their constant converted to `f32`,
//!   with [`WeightDType::I64`] in the [`GeneratedTensor`] so that a writer can restore the dtype.
//! * [`generate_frame_image`] / [`generate_frame`] — the `[6, 3, 384, 640]` image (row-major)
//!   and the frame metadata ([`FrameData`]).
//! * [`checksum`] / [`Check::verify`] — the cheap per-tensor checksums stored in the recipe.
//! * [`write_weights_safetensors`] / [`write_frame_safetensors`] — write the same files as
//!   `tools/make_case.py` (io.md §1, §2).
//!
//! Only `std`, `serde`, `serde_json` and `safetensors` are used. Parse recipes with serde_json's
//! `float_roundtrip` feature, otherwise a literal may come out one ulp off.

use serde::Deserialize;
use std::collections::HashMap;
use std::path::Path;

/// Golden-ratio increment of splitmix64.
pub const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;
const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;
/// Padded model input size (bev-encoder.md §1.1).
pub const IMG_H: usize = 384;
pub const IMG_W: usize = 640;
/// Rows `>= CONTENT_H` are the zero padding.
pub const CONTENT_H: usize = 360;

/// splitmix64 finaliser (wrapping u64 arithmetic).
pub fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// FNV-1a 64 of the UTF-8 bytes of `name`.
pub fn fnv1a64(name: &str) -> u64 {
    let mut h = FNV_OFFSET;
    for b in name.as_bytes() {
        h ^= *b as u64;
        h = h.wrapping_mul(FNV_PRIME);
    }
    h
}

/// Per-key stream base: `mix((seed * GOLDEN) ^ fnv1a64(key))`.
pub fn key_base(seed: u64, key: &str) -> u64 {
    mix(seed.wrapping_mul(GOLDEN) ^ fnv1a64(key))
}

/// Raw 64-bit draw for flat element index `i`: `mix(base + (i + 1) * GOLDEN)`.
#[inline]
pub fn bits(base: u64, i: u64) -> u64 {
    mix(base.wrapping_add(i.wrapping_add(1).wrapping_mul(GOLDEN)))
}

/// `u_i = (x_i >> 40) * 2^-24`, exact, in [0, 1).
#[inline]
pub fn uniform(base: u64, i: u64) -> f64 {
    (bits(base, i) >> 40) as f64 * (1.0 / 16_777_216.0)
}

/// Checksum stored in the recipe for each generated tensor.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Check {
    /// Sum of the f32 values (as f64), correctly rounded on the Python side.
    pub sum: f64,
    /// Sum of |values|.
    pub abs_sum: f64,
    /// The first (up to) 4 values, exact.
    pub first: Vec<f64>,
}

impl Check {
    /// Sum within `1e-9 * max(|sum|, abs_sum)` (summation order is free), first values exact.
    pub fn verify(&self, values: &[f32]) -> Result<(), String> {
        let got = checksum(values);
        let tol = 1e-9 * self.sum.abs().max(self.abs_sum).max(f64::MIN_POSITIVE);
        // `!(d <= tol)`, not `d > tol`: a NaN value makes the sums NaN, which must fail.
        if !((got.sum - self.sum).abs() <= tol) {
            return Err(format!("sum {} != expected {} (tol {tol:e})", got.sum, self.sum));
        }
        if !((got.abs_sum - self.abs_sum).abs() <= tol) {
            return Err(format!("abs_sum {} != expected {}", got.abs_sum, self.abs_sum));
        }
        if got.first.len() != self.first.len() || got.first.iter().zip(&self.first).any(|(a, b)| a != b) {
            return Err(format!("first values {:?} != expected {:?}", got.first, self.first));
        }
        Ok(())
    }
}

/// Neumaier-compensated sums of the values and of their magnitudes, plus the first 4 values.
pub fn checksum(values: &[f32]) -> Check {
    fn nsum(it: impl Iterator<Item = f64>) -> f64 {
        let (mut s, mut c) = (0.0f64, 0.0f64);
        for x in it {
            let t = s + x;
            if s.abs() >= x.abs() {
                c += (s - t) + x;
            } else {
                c += (x - t) + s;
            }
            s = t;
        }
        s + c
    }
    Check {
        sum: nsum(values.iter().map(|&v| v as f64)),
        abs_sum: nsum(values.iter().map(|&v| (v as f64).abs())),
        first: values.iter().take(4).map(|&v| v as f64).collect(),
    }
}

/// One weight recipe entry.
#[derive(Debug, Clone, Deserialize)]
pub struct WeightEntry {
    pub name: String,
    pub shape: Vec<usize>,
    /// "F32" or "I64".
    pub dtype: String,
    pub lo: f64,
    pub hi: f64,
    /// Optional per-element offsets (length = numel), e.g. the grid init of sampling offsets.
    #[serde(default)]
    pub base: Option<Vec<f64>>,
    #[serde(default)]
    pub check: Option<Check>,
}

impl WeightEntry {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Image generator parameters of one frame.
#[derive(Debug, Clone, Deserialize)]
pub struct ImageRecipe {
    /// RNG key, e.g. "frame1.img".
    pub key: String,
    /// [cameras, channels, GH, GW] of the coarse grid.
    pub grid: [usize; 4],
    pub lo: f64,
    pub hi: f64,
    #[serde(default)]
    pub check: Option<Check>,
}

/// One frame of the recipe.
#[derive(Debug, Clone, Deserialize)]
pub struct FrameRecipe {
    pub name: String,
    pub token: String,
    pub scene_token: String,
    /// 6 x 4 x 4, row-major per camera.
    pub lidar2img: Vec<Vec<Vec<f64>>>,
    /// Absolute can_bus (18).
    pub can_bus: Vec<f64>,
    /// One-hot command (3).
    pub command: Vec<f32>,
    pub img: ImageRecipe,
}

/// `recipe.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct Recipe {
    pub version: u32,
    #[serde(default)]
    pub generator: String,
    pub seed: u64,
    pub weights: Vec<WeightEntry>,
    pub frames: Vec<FrameRecipe>,
}

impl Recipe {
    pub fn from_json_str(s: &str) -> Result<Self, String> {
        check_float_roundtrip()?;
        let r: Recipe = serde_json::from_str(s).map_err(|e| format!("recipe: {e}"))?;
        if r.version != 1 {
            return Err(format!("recipe: unsupported version {}", r.version));
        }
        for w in &r.weights {
            if w.dtype != "F32" && w.dtype != "I64" {
                return Err(format!("recipe: {}: unknown dtype {}", w.name, w.dtype));
            }
            if let Some(b) = &w.base {
                if b.len() != w.numel() {
                    return Err(format!("recipe: {}: base has {} values, numel {}", w.name, b.len(), w.numel()));
                }
            }
        }
        Ok(r)
    }

    pub fn load(path: impl AsRef<Path>) -> Result<Self, String> {
        let p = path.as_ref();
        let s = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
        Self::from_json_str(&s)
    }

    pub fn frame(&self, name: &str) -> Option<&FrameRecipe> {
        self.frames.iter().find(|f| f.name == name)
    }
}

/// Errors unless serde_json parses float literals exactly (its `float_roundtrip` feature).
/// The literal below is one of the recipe's values (an xavier bound) that the default parser
/// gets one ulp wrong.
pub fn check_float_roundtrip() -> Result<(), String> {
    let v: f64 = serde_json::from_str("0.20203050891044214").map_err(|e| e.to_string())?;
    if v.to_bits() != 0.20203050891044214f64.to_bits() {
        return Err("recipe: serde_json parses floats inexactly; enable its `float_roundtrip` feature \
                    (Cargo.toml: serde_json = { version = \"1\", features = [\"float_roundtrip\"] })"
            .to_string());
    }
    Ok(())
}

/// Values of one key: `f32(base_i + (lo + (hi - lo) * u_i))`, computed in f64 in that order.
/// `I64` entries are constants (`lo`), returned converted to f32.
pub fn generate_weight(entry: &WeightEntry, seed: u64) -> Vec<f32> {
    let n = entry.numel();
    if entry.dtype == "I64" {
        return vec![entry.lo as f32; n];
    }
    let base = key_base(seed, &entry.name);
    let (lo, span) = (entry.lo, entry.hi - entry.lo);
    (0..n)
        .map(|i| {
            let r = lo + span * uniform(base, i as u64);
            let b = entry.base.as_ref().map_or(0.0, |b| b[i]);
            (b + r) as f32
        })
        .collect()
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightDType {
    F32,
    I64,
}

/// One generated tensor. For `I64` the values are the integer constant as f32.
#[derive(Debug, Clone)]
pub struct GeneratedTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: WeightDType,
    pub data: Vec<f32>,
}

/// All keys of the recipe, in recipe (state_dict) order, `I64` entries included.
pub fn generate_weights(recipe: &Recipe) -> Vec<GeneratedTensor> {
    recipe
        .weights
        .iter()
        .map(|e| GeneratedTensor {
            name: e.name.clone(),
            shape: e.shape.clone(),
            dtype: if e.dtype == "I64" { WeightDType::I64 } else { WeightDType::F32 },
            data: generate_weight(e, recipe.seed),
        })
        .collect()
}

/// The frame image, [cams, 3, 384, 640] row-major f32: bilinear upsampling of a coarse uniform
/// grid to the 640 x 360 content, rows 360..384 zero (see the contract for the exact formula).
pub fn generate_frame_image(frame: &FrameRecipe, seed: u64) -> Vec<f32> {
    let [nc, nch, gh, gw] = frame.img.grid;
    assert!(gh >= 2 && gw >= 2, "image grid must be at least 2 x 2");
    let base = key_base(seed, &frame.img.key);
    let (lo, hi) = (frame.img.lo, frame.img.hi);
    let g: Vec<f64> = (0..nc * nch * gh * gw).map(|k| lo + (hi - lo) * uniform(base, k as u64)).collect();
    let ys: Vec<(usize, f64)> = (0..CONTENT_H)
        .map(|y| {
            let sy = (y * (gh - 1)) as f64 / 359.0;
            let y0 = (sy.floor() as usize).min(gh - 2);
            (y0, sy - y0 as f64)
        })
        .collect();
    let xs: Vec<(usize, f64)> = (0..IMG_W)
        .map(|x| {
            let sx = (x * (gw - 1)) as f64 / 639.0;
            let x0 = (sx.floor() as usize).min(gw - 2);
            (x0, sx - x0 as f64)
        })
        .collect();
    let mut out = vec![0.0f32; nc * nch * IMG_H * IMG_W];
    for plane in 0..nc * nch {
        let gp = &g[plane * gh * gw..(plane + 1) * gh * gw];
        let op = &mut out[plane * IMG_H * IMG_W..(plane + 1) * IMG_H * IMG_W];
        for (y, &(y0, fy)) in ys.iter().enumerate() {
            for (x, &(x0, fx)) in xs.iter().enumerate() {
                let g00 = gp[y0 * gw + x0];
                let g01 = gp[y0 * gw + x0 + 1];
                let g10 = gp[(y0 + 1) * gw + x0];
                let g11 = gp[(y0 + 1) * gw + x0 + 1];
                let v = (1.0 - fy) * ((1.0 - fx) * g00 + fx * g01) + fy * ((1.0 - fx) * g10 + fx * g11);
                op[y * IMG_W + x] = v as f32;
            }
        }
    }
    out
}

/// A frame bundle's content (io.md §2).
#[derive(Debug, Clone)]
pub struct FrameData {
    pub token: String,
    pub scene_token: String,
    /// Per camera, row-major 4 x 4.
    pub lidar2img: [[f64; 16]; 6],
    /// Absolute can_bus.
    pub can_bus: [f64; 18],
    pub command: [f32; 3],
    /// [6, 3, 384, 640] row-major.
    pub img: Vec<f32>,
}

/// A generated frame as model input, in its own scene (its `scene_token`).
impl From<FrameData> for crate::engine::Frame {
    fn from(d: FrameData) -> Self {
        crate::engine::Frame {
            img: d.img,
            lidar2img: d.lidar2img,
            can_bus: d.can_bus,
            command: d.command,
            scene_token: Some(d.scene_token),
        }
    }
}

pub fn generate_frame(frame: &FrameRecipe, seed: u64) -> Result<FrameData, String> {
    let err = |m: &str| format!("frame {}: {m}", frame.name);
    if frame.lidar2img.len() != 6 {
        return Err(err("lidar2img must have 6 cameras"));
    }
    let mut l2i = [[0.0f64; 16]; 6];
    for (c, m) in frame.lidar2img.iter().enumerate() {
        if m.len() != 4 || m.iter().any(|r| r.len() != 4) {
            return Err(err("lidar2img must be 6 x 4 x 4"));
        }
        for r in 0..4 {
            for k in 0..4 {
                l2i[c][r * 4 + k] = m[r][k];
            }
        }
    }
    let can_bus: [f64; 18] = frame.can_bus.as_slice().try_into().map_err(|_| err("can_bus must have 18 values"))?;
    let command: [f32; 3] = frame.command.as_slice().try_into().map_err(|_| err("command must have 3 values"))?;
    if frame.img.grid[0] != 6 || frame.img.grid[1] != 3 {
        return Err(err("image grid must be [6, 3, GH, GW]"));
    }
    Ok(FrameData {
        token: frame.token.clone(),
        scene_token: frame.scene_token.clone(),
        lidar2img: l2i,
        can_bus,
        command,
        img: generate_frame_image(frame, seed),
    })
}

fn le_bytes_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn le_bytes_f64(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Write `weights.safetensors` as `tools/make_case.py` does (F32, I64 for num_batches_tracked).
pub fn write_weights_safetensors(recipe: &Recipe, path: &Path) -> Result<(), String> {
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let tensors = generate_weights(recipe);
    let bytes: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = tensors
        .into_iter()
        .map(|t| match t.dtype {
            WeightDType::F32 => (t.name, Dtype::F32, t.shape, le_bytes_f32(&t.data)),
            WeightDType::I64 => {
                let b = t.data.iter().flat_map(|&x| (x as i64).to_le_bytes()).collect();
                (t.name, Dtype::I64, t.shape, b)
            }
        })
        .collect();
    let mut views = Vec::with_capacity(bytes.len());
    for (name, dt, shape, b) in &bytes {
        views.push((name.clone(), TensorView::new(*dt, shape.clone(), b).map_err(|e| format!("{name}: {e}"))?));
    }
    // One metadata key only (safetensors keeps metadata in a hash map: several keys would make
    // the byte layout vary); same value as tools/make_case.py writes.
    let mut meta = HashMap::new();
    meta.insert("synthetic".to_string(), format!("{}; seed {}", recipe.generator, recipe.seed));
    crate::io::atomic::write_atomic_with(
        path,
        |tmp| {
            safetensors::tensor::serialize_to_file(views, Some(meta), tmp)
                .map_err(|e| format!("{}: {e}", path.display()))
        },
        |e| format!("{}: {e}", path.display()),
    )
}

/// Write a frame bundle (io.md §2): img F32, lidar2img F64, can_bus F64, command F32,
/// metadata `scene_token` (the only metadata key, as in tools/make_case.py).
pub fn write_frame_safetensors(frame: &FrameData, path: &Path) -> Result<(), String> {
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let img = le_bytes_f32(&frame.img);
    let l2i: Vec<f64> = frame.lidar2img.iter().flatten().copied().collect();
    let l2i = le_bytes_f64(&l2i);
    let cb = le_bytes_f64(&frame.can_bus);
    let cmd = le_bytes_f32(&frame.command);
    let e = |x: safetensors::SafeTensorError| x.to_string();
    let views = vec![
        ("img".to_string(), TensorView::new(Dtype::F32, vec![6, 3, IMG_H, IMG_W], &img).map_err(e)?),
        ("lidar2img".to_string(), TensorView::new(Dtype::F64, vec![6, 4, 4], &l2i).map_err(e)?),
        ("can_bus".to_string(), TensorView::new(Dtype::F64, vec![18], &cb).map_err(e)?),
        ("command".to_string(), TensorView::new(Dtype::F32, vec![3], &cmd).map_err(e)?),
    ];
    let mut meta = HashMap::new();
    meta.insert("scene_token".to_string(), frame.scene_token.clone());
    crate::io::atomic::write_atomic_with(
        path,
        |tmp| {
            safetensors::tensor::serialize_to_file(views, Some(meta), tmp)
                .map_err(|e| format!("{}: {e}", path.display()))
        },
        |e| format!("{}: {e}", path.display()),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    // Reference numbers printed by tools/reference/generator.py (see tests/README.md).
    #[test]
    fn mix_matches_python() {
        assert_eq!(mix(0), 0);
        assert_eq!(mix(1), 0x5692161d100b05e5);
        assert_eq!(mix(GOLDEN), MIX_GOLDEN);
    }

    const MIX_GOLDEN: u64 = 0xe220a8397b1dcdaf;

    #[test]
    fn fnv_matches_python() {
        assert_eq!(fnv1a64(""), 0xcbf29ce484222325);
        assert_eq!(fnv1a64("a"), 0xaf63dc4c8601ec8c);
        assert_eq!(fnv1a64("img_backbone.conv1.weight"), FNV_CONV1);
    }

    const FNV_CONV1: u64 = 0x6c47ed100674100b;

    #[test]
    fn stream_matches_python() {
        let b = key_base(7, "img_backbone.conv1.weight");
        assert_eq!(b, 0x4db868c17a04fb48);
        assert_eq!(bits(b, 0), 7082521380471133783);
        assert_eq!(bits(b, 1), 9798912900973944299);
        assert_eq!(bits(b, 2), 5701865768674415990);
        assert_eq!(uniform(b, 0), (7082521380471133783u64 >> 40) as f64 / 16_777_216.0);
    }

    #[test]
    fn weight_formula() {
        let e = WeightEntry {
            name: "k".into(),
            shape: vec![3],
            dtype: "F32".into(),
            lo: -1.0,
            hi: 1.0,
            base: Some(vec![10.0, 20.0, 30.0]),
            check: None,
        };
        let v = generate_weight(&e, 3);
        let b = key_base(3, "k");
        for i in 0..3 {
            let want = ([10.0, 20.0, 30.0][i] + (-1.0 + 2.0 * uniform(b, i as u64))) as f32;
            assert_eq!(v[i], want);
        }
        let c = WeightEntry { lo: 0.25, hi: 0.25, base: None, ..e.clone() };
        assert!(generate_weight(&c, 3).iter().all(|&x| x == 0.25));
        let i = WeightEntry { dtype: "I64".into(), lo: 5.0, hi: 5.0, base: None, shape: vec![], ..e };
        assert_eq!(generate_weight(&i, 3), vec![5.0]);
    }

    #[test]
    fn checksum_detects_change() {
        let v = vec![1.0f32, -2.0, 3.5, 0.25, 8.0];
        let c = checksum(&v);
        assert_eq!(c.sum, 10.75);
        assert_eq!(c.abs_sum, 14.75);
        assert!(c.verify(&v).is_ok());
        let mut w = v.clone();
        w[4] = 8.5;
        assert!(c.verify(&w).is_err());
        let mut w = v.clone();
        w[0] = 1.5;
        w[4] = 7.5;
        assert!(c.verify(&w).is_err(), "first values must be exact even when the sum matches");
        // A NaN or infinity past the first values makes the sums non-finite: never a match.
        for bad in [f32::NAN, f32::INFINITY] {
            let mut w = v.clone();
            w[4] = bad;
            assert!(c.verify(&w).is_err(), "{bad} passed the checksum");
        }
    }
}
