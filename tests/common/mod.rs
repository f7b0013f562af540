//! Shared helpers of the integration tests: two GPU contexts per test binary, seeded random data,
//! and the error measures every comparison uses (NaN never passes).
#![allow(dead_code)]

pub mod shared_run;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ssr_gpu::graph::{Plan, RunOutputs};
use ssr_gpu::kernels::registry::KernelRegistry;
use ssr_gpu::kernels::Graph;
use ssr_gpu::{DeviceOptions, GpuContext};

pub struct Gpu {
    pub ctx: GpuContext,
    pub registry: KernelRegistry,
}

/// Two contexts per test binary, created at first use and shared: each test thread takes the one
/// fewer running tests use and keeps it for all its calls (a graph, its plan and its buffers must
/// share a device). lavapipe JIT-compiles a pipeline at its first dispatch on its device's single
/// queue thread, so with one shared device a test waited while another one's variants compiled
/// and a core sat idle (tests/README.md, session 19).
pub fn gpu() -> &'static Gpu {
    use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
    static GPUS: [OnceLock<Gpu>; 2] = [const { OnceLock::new() }; 2];
    static USERS: [AtomicUsize; 2] = [const { AtomicUsize::new(0) }; 2];
    /// This thread's context; its test's thread ends with the test, and the count with it.
    struct Slot(usize);
    impl Drop for Slot {
        fn drop(&mut self) {
            USERS[self.0].fetch_sub(1, Relaxed);
        }
    }
    thread_local! {
        static SLOT: Slot = {
            let i = usize::from(USERS[1].load(Relaxed) < USERS[0].load(Relaxed));
            USERS[i].fetch_add(1, Relaxed);
            Slot(i)
        };
    }
    let slot = SLOT.with(|s| s.0);
    GPUS[slot].get_or_init(|| {
        // GpuContext::new refuses an adapter on another backend than SSR_GPU_REQUIRE_BACKEND (set
        // by scripts/test.sh), here as in every engine and CLI run of the tests.
        let ctx =
            GpuContext::new(&DeviceOptions::default()).unwrap_or_else(|e| panic!("no GPU adapter for the tests: {e}"));
        eprintln!("[ssr-gpu tests] adapter: {} (context {slot})", ctx.describe());
        let registry = KernelRegistry::new(&ctx);
        Gpu { ctx, registry }
    })
}

/// Compile `g`, poison outputs and intermediates with NaN, run with `inputs`.
pub fn run(g: Graph, inputs: &[(&str, &[f32])]) -> (Plan, RunOutputs) {
    let gpu = gpu();
    let plan = g.compile(&gpu.ctx, &gpu.registry).expect("compile");
    plan.poison(&gpu.ctx, f32::NAN);
    let out = plan.run(&gpu.ctx, inputs).expect("run");
    (plan, out)
}

/// Deterministic pseudo-random numbers (SplitMix64), fresh per seed.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed ^ 0x5EED_5EED_1234_5678)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        let u = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        lo + (hi - lo) * u
    }
    pub fn vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.uniform(lo, hi)).collect()
    }
}

/// ‖a − b‖ / ‖b‖ in f64; infinite if any value is non-finite or the lengths differ.
pub fn rel_error(a: &[f32], b: &[f32]) -> f64 {
    errors(a, b).l2
}

/// How far `got` is from `want`, in f64. Every field is infinite when the lengths differ or any
/// value of either is non-finite, so that NaN can never pass a bound (a `max` fold would drop it).
#[derive(Clone, Copy, Debug)]
pub struct Errors {
    /// ‖got − want‖₂ / ‖want‖₂ over the whole tensor.
    pub l2: f64,
    /// max|got − want| / max|want|: one bad region cannot hide in a big norm.
    pub max: f64,
    /// max|got − want| (in the tensor's own unit, e.g. metres for trajectories).
    pub max_abs: f64,
}

impl Errors {
    /// Whether both relative measures are below `bound` (false for NaN, as for every comparison).
    pub fn within(&self, bound: f64) -> bool {
        self.l2 < bound && self.max < bound
    }
}

impl std::fmt::Display for Errors {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "rel L2 {:.3e}, max|err|/max|ref| {:.3e}, max|err| {:.3e}", self.l2, self.max, self.max_abs)
    }
}

pub fn errors(got: &[f32], want: &[f32]) -> Errors {
    const BAD: Errors = Errors { l2: f64::INFINITY, max: f64::INFINITY, max_abs: f64::INFINITY };
    if got.len() != want.len() {
        return BAD;
    }
    let (mut num, mut den, mut max_err, mut max_ref) = (0f64, 0f64, 0f64, 0f64);
    for (&x, &y) in got.iter().zip(want) {
        if !x.is_finite() || !y.is_finite() {
            return BAD;
        }
        let d = (x as f64 - y as f64).abs();
        num += d * d;
        den += (y as f64).powi(2);
        max_err = max_err.max(d);
        max_ref = max_ref.max((y as f64).abs());
    }
    // 0/0 (both all zeros) is exact; anything else over a zero reference is infinitely wrong.
    let ratio = |n: f64, d: f64| {
        if d > 0.0 {
            n / d
        } else if n == 0.0 {
            0.0
        } else {
            f64::INFINITY
        }
    };
    Errors { l2: ratio(num, den).sqrt(), max: ratio(max_err, max_ref), max_abs: max_err }
}

/// Assert that every element is finite and that both relative measures of [`Errors`] are below
/// `bound`. Returns the measures (for printing a worst case).
#[track_caller]
pub fn assert_close(what: &str, got: &[f32], want: &[f32], bound: f64) -> Errors {
    let bad = got.iter().position(|v| !v.is_finite());
    assert!(bad.is_none(), "{what}: element {} is {} (unwritten or overflow)", bad.unwrap(), got[bad.unwrap()]);
    assert_eq!(got.len(), want.len(), "{what}: length");
    let e = errors(got, want);
    assert!(e.within(bound), "{what}: {e} (bound {bound:e} on both relative measures)");
    e
}

/// `v` as a tensor of `dtype` holds it: rounded to f16 (round to nearest even) for F16, as is for
/// F32, truncated to an integer for U32. CPU references of f16 kernels take their inputs through this.
pub fn as_stored(v: &[f32], dtype: ssr_gpu::tensor::DType) -> Vec<f32> {
    match dtype {
        ssr_gpu::tensor::DType::F32 => v.to_vec(),
        ssr_gpu::tensor::DType::F16 => v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect(),
        ssr_gpu::tensor::DType::U32 => v.iter().map(|&x| x as u32 as f32).collect(),
    }
}

/// Every name in `dir`, hidden ones included, sorted (empty when `dir` does not exist): what the
/// "no partial files" checks compare.
pub fn listing(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = match std::fs::read_dir(dir) {
        Ok(rd) => rd.map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect(),
        Err(_) => Vec::new(),
    };
    v.sort();
    v
}

/// A copy of the bundled demo scene's `scene.json` in `dir/scene`, its image paths made absolute
/// (the JPEGs stay where they are), after `edit(scene_json, scene_dir)`; returns the scene directory.
pub fn demo_scene_copy(dir: &Path, edit: impl FnOnce(&mut serde_json::Value, &Path)) -> PathBuf {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo_scene");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("scene.json")).unwrap()).unwrap();
    for f in v["frames"].as_array_mut().unwrap() {
        for cam in f["cameras"].as_array_mut().unwrap() {
            cam["image"] = serde_json::Value::from(src.join(cam["image"].as_str().unwrap()).to_str().unwrap());
        }
    }
    let sd = dir.join("scene");
    std::fs::create_dir_all(&sd).unwrap();
    edit(&mut v, &sd);
    std::fs::write(sd.join("scene.json"), v.to_string()).unwrap();
    sd
}
