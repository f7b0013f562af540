//! Replays saved fuzz inputs through the fuzz harness (`fuzz/src/harness.rs`, the same code the
//! `cargo fuzz` targets run): every crash the fuzzer found (`tests/fuzz_cases/<target>/`) and the
//! seed corpus (`fuzz/seeds/<target>/`). Each input must come back as `Ok` or a typed error with a
//! message — a panic fails the test and names the file. No GPU needed.
//!
//! The seed corpus is generated from real files by [`seed_files`] (the demo scene, small weights
//! and frame bundles written with the library's writers); `fuzz_seeds_are_current` fails when the
//! committed seeds differ from what the generator writes. Regenerate with
//! `SSR_FUZZ_WRITE_SEEDS=1 cargo test --test fuzz_regressions fuzz_seeds_are_current`.

#[path = "../fuzz/src/harness.rs"]
#[allow(dead_code)]
mod harness;

use std::collections::{BTreeMap, HashMap};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

use serde_json::{json, Value};
use ssr_gpu::engine::{Frame, IMG_SHAPE};
use ssr_gpu::io::frame_bundle::write_frame_bundle;
use ssr_gpu::model::keys::{model_keys, KeyGroup};
use ssr_gpu::synthetic::uniform;
use ssr_gpu::weights::{encode_bf16, encode_f16, encode_f32, encode_i64, write_safetensors, Dtype};

const TARGETS: [&str; 3] = ["weights", "frame_bundle", "scene_json"];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn harness_for(target: &str) -> fn(&[u8]) -> Vec<harness::Step> {
    match target {
        "weights" => harness::weights,
        "frame_bundle" => harness::frame_bundle,
        "scene_json" => harness::scene_json,
        other => panic!("no fuzz target {other}"),
    }
}

/// The files of `dir` (sorted), or none if it does not exist.
fn files_in(dir: &Path) -> Vec<PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut v: Vec<PathBuf> = rd.map(|e| e.expect("dir entry").path()).filter(|p| p.is_file()).collect();
    v.sort();
    v
}

/// Run one input through its target; `Err` describes a panic or an error without a message.
fn replay(target: &str, file: &Path) -> Result<Vec<harness::Step>, String> {
    let data = std::fs::read(file).map_err(|e| format!("{}: cannot read: {e}", file.display()))?;
    let run = harness_for(target);
    let steps = catch_unwind(AssertUnwindSafe(|| run(&data))).map_err(|p| {
        let msg = p
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default();
        format!("{}: panicked: {msg}", file.display())
    })?;
    if let Some(Err(_)) = steps.iter().find(|s| matches!(s, Err(m) if m.trim().is_empty())) {
        return Err(format!("{}: an error with an empty message", file.display()));
    }
    // The first step reads the input itself: its error must say which input.
    let label = match target {
        "weights" => harness::WEIGHTS_LABEL,
        "frame_bundle" => harness::FRAME_BUNDLE_LABEL,
        _ => harness::SCENE_LABEL,
    };
    if let Some(Err(m)) = steps.first() {
        if !m.contains(label) {
            return Err(format!("{}: the error does not name the input ({label}): {m}", file.display()));
        }
    }
    Ok(steps)
}

/// The first error message of a replay (the one a user would see).
fn first_error(steps: &[harness::Step]) -> Option<&str> {
    steps.iter().find_map(|s| s.as_ref().err().map(String::as_str))
}

/// Every saved input of every target: no panic, every error has a message.
#[test]
fn saved_fuzz_inputs_return_ok_or_typed_errors() {
    let mut failures = Vec::new();
    let mut counts = BTreeMap::new();
    for target in TARGETS {
        let mut files = files_in(&root().join("tests/fuzz_cases").join(target));
        files.extend(files_in(&root().join("fuzz/seeds").join(target)));
        counts.insert(target, files.len());
        for f in files {
            if let Err(e) = replay(target, &f) {
                failures.push(e);
            }
        }
    }
    eprintln!("replayed inputs per target: {counts:?}");
    for target in TARGETS {
        assert!(counts[target] > 0, "no saved inputs for fuzz target {target}");
    }
    assert!(failures.is_empty(), "{} input(s) failed:\n{}", failures.len(), failures.join("\n"));
}

/// Crash inputs whose error is pinned: (target, file, a piece of the expected first error).
const PINNED: &[(&str, &str, &str)] = &[
    // Eight U8 tensors of 2^61 − 1 bytes each: their offsets add up to 2^64 − 8, and the size the
    // truncation message quoted (8 + header + data) overflowed u64 (a panic in debug builds).
    ("weights", "review_data_len_overflow.safetensors", "expected 18446744073709552462)"),
    // Finite calibration near 1e308: lidar2img overflowed to inf/NaN and was returned as Ok.
    ("scene_json", "review_huge_calibration.json", "camera CAM_FRONT: lidar2img (image scale 0.4 × 0.4) is not finite"),
    // Hand-made inputs for checks the fuzzer did not reach in its run.
    (
        "scene_json",
        "review_singular_rotation.json",
        "camera CAM_BACK: field 'sensor2lidar_rotation': matrix is singular",
    ),
    ("scene_json", "review_zero_focal_length.json", "camera CAM_FRONT: field 'intrinsic': focal length is zero"),
    ("scene_json", "review_fractional_timestamp.json", "1.5 is not an integer number of microseconds"),
];

#[test]
fn fixed_crashes_give_the_expected_errors() {
    for &(target, file, expected) in PINNED {
        let path = root().join("tests/fuzz_cases").join(target).join(file);
        let steps = replay(target, &path).unwrap_or_else(|e| panic!("{e}"));
        let err = first_error(&steps).unwrap_or_else(|| panic!("{}: expected an error, got Ok", path.display()));
        assert!(err.contains(expected), "{}: expected an error containing {expected:?}, got: {err}", path.display());
    }
}

/// The seeds get the fuzzer past the first checks: each one reaches the step it was made for.
#[test]
fn seeds_reach_the_deep_checks() {
    let seed = |target: &str, name: &str| {
        let path = root().join("fuzz/seeds").join(target).join(name);
        replay(target, &path).unwrap_or_else(|e| panic!("{e}"))
    };
    // Steps: full table without / with the predictor, small table without / with, container only.
    let w = seed("weights", "real_keys.safetensors");
    assert!(w[0].as_ref().is_err_and(|e| e.contains("required key(s) missing")), "{:?}", w[0]);
    assert_eq!(w[2..], [Ok(()), Ok(()), Ok(())], "complete for the small table");
    let w = seed("weights", "problems.safetensors");
    let e = w[0].as_ref().expect_err("problems");
    for piece in
        ["non-finite value (NaN) at flat index 1", "non-finite value (-inf)", "shape mismatch", "has dtype I64"]
    {
        assert!(e.contains(piece), "missing {piece:?} in: {e}");
    }
    assert_eq!(w[4], Ok(()), "the container itself is valid");

    let f = seed("frame_bundle", "no_img_f64.safetensors");
    assert!(f[0].as_ref().is_err_and(|e| e.contains("tensor 'img' is missing")), "{f:?}");
    let f = seed("frame_bundle", "small_img_f32.safetensors");
    assert!(f[0].as_ref().is_err_and(|e| e.contains("tensor 'img' is F32 [1, 3, 4, 5]")), "{f:?}");
    let f = seed("frame_bundle", "written_header_only.safetensors");
    assert!(f[0].as_ref().is_err_and(|e| e.contains("truncated")), "{f:?}");

    let s = seed("scene_json", "demo_scene.json");
    assert_eq!(s.len(), 2 * (1 + 3 * 6 * 4), "both parses, 3 frames × 6 cameras × 4 lidar2img");
    assert!(s.iter().all(Result::is_ok), "{s:?}");
    let s = seed("scene_json", "non_finite_tokens.json");
    assert!(s[0].as_ref().is_err_and(|e| e.contains("non-finite value NaN")), "{s:?}");
    let s = seed("scene_json", "no_cameras_gt.json");
    assert!(s[0].as_ref().is_err_and(|e| e.contains("field 'can_bus': missing")), "{s:?}");
    assert_eq!(s[1], Ok(()), "accepted without cameras");
}

// ---------------------------------------------------------------------------------------------
// Seed corpus
// ---------------------------------------------------------------------------------------------

/// Bytes of a safetensors file written by the library's writer.
fn safetensors_bytes(tensors: &[(&str, &[usize], Dtype, &[u8])], metadata: Option<HashMap<String, String>>) -> Vec<u8> {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("seed.safetensors");
    write_safetensors(&path, tensors, metadata).expect("write seed");
    std::fs::read(&path).expect("read seed")
}

/// Deterministic values in [-1, 1) for the tensor `name`.
fn values(name: &str, n: usize) -> Vec<f32> {
    let base = ssr_gpu::synthetic::key_base(7, name);
    (0..n as u64).map(|i| (uniform(base, i) * 2.0 - 1.0) as f32).collect()
}

/// Owned tensors for [`safetensors_bytes`].
struct Tensors(Vec<(String, Vec<usize>, Dtype, Vec<u8>)>);

impl Tensors {
    fn push(&mut self, name: &str, shape: &[usize], dtype: Dtype, bytes: Vec<u8>) {
        self.0.push((name.to_string(), shape.to_vec(), dtype, bytes));
    }
    fn bytes(&self, metadata: Option<HashMap<String, String>>) -> Vec<u8> {
        let views: Vec<(&str, &[usize], Dtype, &[u8])> =
            self.0.iter().map(|(n, s, d, b)| (n.as_str(), s.as_slice(), *d, b.as_slice())).collect();
        safetensors_bytes(&views, metadata)
    }
}

fn weights_seeds() -> Vec<(String, Vec<u8>)> {
    let keys = model_keys();
    let small = |group: KeyGroup, n: usize| {
        let mut ks: Vec<_> =
            keys.iter().filter(|k| k.group == group && k.shape.iter().product::<usize>() <= 512).collect();
        ks.sort_by_key(|k| (k.shape.iter().product::<usize>(), k.name.clone()));
        ks.into_iter().take(n).cloned().collect::<Vec<_>>()
    };
    let mut seeds = Vec::new();

    // The keys of the harness's small table with their exact shapes, in each accepted dtype: a
    // complete file for that table.
    let mut t = Tensors(Vec::new());
    for (i, k) in harness::small_key_table().iter().enumerate() {
        let v = values(&k.name, k.shape.iter().product());
        let (dtype, bytes) = match (k.group, i % 3) {
            (KeyGroup::NumBatchesTracked, _) => (Dtype::I64, encode_i64(&[1234])),
            (_, 0) => (Dtype::F32, encode_f32(&v)),
            (_, 1) => (Dtype::F16, encode_f16(&v)),
            _ => (Dtype::BF16, encode_bf16(&v)),
        };
        t.push(&k.name, &k.shape, dtype, bytes);
    }
    seeds.push(("real_keys.safetensors".to_string(), t.bytes(None)));

    // Content problems: non-finite values, a wrong shape, a wrong dtype, an unknown key, metadata.
    let bias = small(KeyGroup::Encoder, 3);
    let mut t = Tensors(Vec::new());
    let mut v = values(&bias[0].name, bias[0].shape.iter().product());
    v[1] = f32::NAN;
    t.push(&bias[0].name, &bias[0].shape, Dtype::F32, encode_f32(&v));
    let mut v = values(&bias[1].name, bias[1].shape.iter().product());
    v[0] = f32::NEG_INFINITY;
    t.push(&bias[1].name, &bias[1].shape, Dtype::F16, encode_f16(&v));
    let n: usize = bias[2].shape.iter().product();
    t.push(&bias[2].name, &[n + 1], Dtype::F32, encode_f32(&values("x", n + 1)));
    let head = small(KeyGroup::Head, 1);
    let n: usize = head[0].shape.iter().product();
    t.push(&head[0].name, &head[0].shape, Dtype::I64, encode_i64(&vec![3; n]));
    t.push("module.not_a_key", &[2, 3], Dtype::U8, vec![1, 2, 3, 4, 5, 6]);
    t.push("empty", &[0, 4], Dtype::F32, Vec::new());
    let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
    seeds.push(("problems.safetensors".to_string(), t.bytes(Some(meta))));

    // The smallest container: one scalar.
    let mut t = Tensors(Vec::new());
    t.push("a", &[], Dtype::F32, encode_f32(&[1.5]));
    seeds.push(("scalar.safetensors".to_string(), t.bytes(None)));
    seeds
}

fn frame_bundle_seeds() -> Vec<(String, Vec<u8>)> {
    let l2i: Vec<f64> = (0..96).map(|i| if i % 5 == 0 { 400.0 } else { (i as f64 - 48.0) * 0.25 }).collect();
    let can_bus: Vec<f64> = (0..18).map(|i| i as f64 * 0.5 - 3.0).collect();
    let f64_bytes = |v: &[f64]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    let f32_of = |v: &[f64]| -> Vec<f32> { v.iter().map(|&x| x as f32).collect() };
    let mut seeds = Vec::new();

    // Everything but the image (a full one is 17.7 MB), F64 calibration, scene token.
    let mut t = Tensors(Vec::new());
    t.push("lidar2img", &[6, 4, 4], Dtype::F64, f64_bytes(&l2i));
    t.push("can_bus", &[18], Dtype::F64, f64_bytes(&can_bus));
    t.push("command", &[3], Dtype::F32, encode_f32(&[0.0, 0.0, 1.0]));
    let meta = HashMap::from([("scene_token".to_string(), "scene-a".to_string())]);
    seeds.push(("no_img_f64.safetensors".to_string(), t.bytes(Some(meta))));

    // F32 calibration, a small image of the wrong shape, an extra tensor (ignored).
    let mut t = Tensors(Vec::new());
    t.push("img", &[1, 3, 4, 5], Dtype::F32, encode_f32(&values("img", 60)));
    t.push("lidar2img", &[6, 4, 4], Dtype::F32, encode_f32(&f32_of(&l2i)));
    t.push("can_bus", &[18], Dtype::F32, encode_f32(&f32_of(&can_bus)));
    t.push("command", &[3], Dtype::F32, encode_f32(&[1.0, 0.0, 0.0]));
    t.push("extra", &[2], Dtype::F16, encode_f16(&[1.0, 2.0]));
    seeds.push(("small_img_f32.safetensors".to_string(), t.bytes(None)));

    // Wrong dtypes and shapes.
    let mut t = Tensors(Vec::new());
    t.push("lidar2img", &[6, 16], Dtype::F64, f64_bytes(&l2i));
    t.push("can_bus", &[18], Dtype::F16, encode_f16(&f32_of(&can_bus)));
    t.push("command", &[3], Dtype::F64, f64_bytes(&[0.0, 1.0, 0.0]));
    seeds.push(("wrong_types.safetensors".to_string(), t.bytes(None)));
    seeds
}

/// A frame bundle written by `write_frame_bundle` is 17.7 MB: too big to commit or fuzz. Its
/// header is the realistic part, so the seed is the header with the image's data cut to nothing
/// (the loader then reports truncation; the fuzzer mutates the header from there).
fn frame_bundle_header_seed() -> (String, Vec<u8>) {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("frame.safetensors");
    let n: usize = IMG_SHAPE.iter().product();
    let frame = Frame {
        img: vec![0.25; n],
        lidar2img: [[1.0; 16]; 6],
        can_bus: [0.5; 18],
        command: [0.0, 1.0, 0.0],
        scene_token: Some("scene-b".into()),
    };
    write_frame_bundle(&path, &frame).expect("write frame bundle");
    let bytes = std::fs::read(&path).expect("read frame bundle");
    let header_len = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    ("written_header_only.safetensors".to_string(), bytes[..8 + header_len].to_vec())
}

fn scene_json_seeds() -> Vec<(String, Vec<u8>)> {
    let demo = std::fs::read_to_string(root().join("assets/demo_scene/scene.json")).expect("demo scene.json");
    let full: Value = serde_json::from_str(&demo).expect("demo scene parses");
    let first = full["frames"][0].clone();
    let mut seeds = vec![("demo_scene.json".to_string(), demo.into_bytes())];

    let one = json!({ "version": 1, "frames": [first.clone()] });
    seeds.push(("one_frame.json".to_string(), serde_json::to_vec_pretty(&one).expect("json")));

    // Python's json.dump writes bare NaN / Infinity; the parser reports them by field.
    let text = serde_json::to_string(&one).expect("json");
    let nan = text.replacen("0.21", "NaN", 1).replacen("633.2", "-Infinity", 1);
    seeds.push(("non_finite_tokens.json".to_string(), nan.into_bytes()));

    // The shape `eval --predictions` accepts: no cameras, no can_bus, with ground truth.
    let mut bare = first;
    let o = bare.as_object_mut().expect("frame object");
    o.remove("cameras");
    o.remove("can_bus");
    o.insert("gt".into(), json!({ "ego_fut_trajs": [[0.0, 1.0]], "agents": [] }));
    let bare = json!({ "version": 1, "frames": [bare] });
    seeds.push(("no_cameras_gt.json".to_string(), serde_json::to_vec(&bare).expect("json")));
    seeds
}

/// Every generated file: (directory under `fuzz/`, file name, bytes).
fn generated_files() -> Vec<(String, String, Vec<u8>)> {
    let mut all = Vec::new();
    let mut add = |dir: &str, files: Vec<(String, Vec<u8>)>| {
        all.extend(files.into_iter().map(|(n, b)| (dir.to_string(), n, b)));
    };
    add("seeds/weights", weights_seeds());
    let mut fb = frame_bundle_seeds();
    fb.push(frame_bundle_header_seed());
    add("seeds/frame_bundle", fb);
    add("seeds/scene_json", scene_json_seeds());
    add("dicts", dictionaries().into_iter().map(|(n, b)| (n.to_string(), b)).collect());
    all
}

/// libFuzzer dictionaries (`-dict=`): the words of each format, so mutations can splice in a real
/// key name or field instead of having to guess it byte by byte.
fn dictionaries() -> Vec<(&'static str, Vec<u8>)> {
    let quote = |words: Vec<String>| -> Vec<u8> {
        words
            .iter()
            .map(|w| format!("\"{}\"\n", w.replace('\\', "\\\\").replace('"', "\\\"")))
            .collect::<String>()
            .into_bytes()
    };
    let container: Vec<String> =
        ["__metadata__", "dtype", "shape", "data_offsets", "F64", "F32", "F16", "BF16", "I64", "U8", "BOOL"]
            .map(String::from)
            .to_vec();
    let mut weights = container.clone();
    weights.extend(model_keys().into_iter().map(|k| k.name));
    let mut bundle = container;
    bundle.extend(["img", "lidar2img", "can_bus", "command", "scene_token"].map(String::from));
    let mut scene: Vec<String> = [
        "version",
        "frames",
        "token",
        "scene_token",
        "timestamp_us",
        "command",
        "straight",
        "left",
        "right",
        "can_bus",
        "cameras",
        "name",
        "image",
        "intrinsic",
        "sensor2lidar_rotation",
        "sensor2lidar_translation",
        "gt",
        "NaN",
        "Infinity",
        "-Infinity",
        "1e308",
        "-0.0",
        "null",
    ]
    .map(String::from)
    .to_vec();
    scene.extend(ssr_gpu::io::scene::CAMERA_NAMES.map(String::from));
    vec![("weights.dict", quote(weights)), ("frame_bundle.dict", quote(bundle)), ("scene_json.dict", quote(scene))]
}

#[test]
fn fuzz_seeds_are_current() {
    let files = generated_files();
    let write = std::env::var_os("SSR_FUZZ_WRITE_SEEDS").is_some();
    let mut dirs: Vec<&str> = files.iter().map(|(d, _, _)| d.as_str()).collect();
    dirs.dedup();
    let mut stale = Vec::new();
    for sub in dirs {
        let dir = root().join("fuzz").join(sub);
        let want: BTreeMap<&str, &[u8]> =
            files.iter().filter(|(d, _, _)| d == sub).map(|(_, n, b)| (n.as_str(), b.as_slice())).collect();
        if write {
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(&dir).expect("create seed dir");
            for (n, b) in &want {
                std::fs::write(dir.join(n), b).expect("write seed");
            }
        }
        let have: BTreeMap<String, Vec<u8>> = files_in(&dir)
            .into_iter()
            .map(|p| (p.file_name().expect("name").to_string_lossy().into_owned(), std::fs::read(&p).expect("read")))
            .collect();
        for (n, b) in &want {
            if have.get(*n).map(Vec::as_slice) != Some(*b) {
                stale.push(format!("{sub}/{n} differs or is missing"));
            }
        }
        for n in have.keys() {
            if !want.contains_key(n.as_str()) {
                stale.push(format!("{sub}/{n} is not produced by the generator"));
            }
        }
    }
    let total: usize = files.iter().map(|(_, _, b)| b.len()).sum();
    eprintln!("{} generated files, {total} bytes", files.len());
    assert!(
        stale.is_empty(),
        "fuzz/seeds or fuzz/dicts is stale ({}); regenerate with SSR_FUZZ_WRITE_SEEDS=1 cargo test --test \
         fuzz_regressions fuzz_seeds_are_current",
        stale.join("; ")
    );
}
