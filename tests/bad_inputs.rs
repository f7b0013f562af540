//! Bad input on the paths issue 9 lists that the other test files do not already cover (weights:
//! tests/weights_loading.rs; scene directories: tests/scene_input.rs), and what a failing run
//! leaves behind:
//! * frame bundles: each tensor missing, each with a wrong shape or dtype, non-finite values in
//!   img / lidar2img / can_bus / command, commands that are not one-hot, a damaged file — each an
//!   `Error::InvalidInput` whose message names the file and the tensor or element;
//! * atomic output files: a writer that fails or is dropped leaves neither the target nor its
//!   temporary; a replaced file is whole;
//! * the command line (subprocesses): bad weights, a bad bundle, a bad scene directory and bad
//!   predictions exit non-zero with a clear message on stderr, no panic, no files in --out.
//!
//! No GPU work except where a subprocess opens a device.

mod common;

use std::io::Write;
use std::path::{Path, PathBuf};

use ssr_gpu::engine::{Frame, IMG_SHAPE};
use ssr_gpu::io::atomic::{write_atomic, AtomicFile};
use ssr_gpu::io::frame_bundle::{read_frame_bundle, write_frame_bundle};
use ssr_gpu::weights::{encode_f32, write_safetensors, Dtype};
use ssr_gpu::Error;

use common::listing;

fn good_frame() -> Frame {
    let n: usize = IMG_SHAPE.iter().product();
    let mut l2i = [[0f64; 16]; 6];
    for (c, m) in l2i.iter_mut().enumerate() {
        for (i, v) in m.iter_mut().enumerate() {
            *v = (c * 16 + i) as f64 * 0.25 - 3.0;
        }
    }
    Frame {
        img: (0..n).map(|i| (i % 97) as f32 * 0.01 - 0.4).collect(),
        lidar2img: l2i,
        can_bus: std::array::from_fn(|i| i as f64 * 0.5),
        command: [0.0, 0.0, 1.0],
        scene_token: Some("scene-x".into()),
    }
}

struct Tensor {
    name: &'static str,
    shape: Vec<usize>,
    dtype: Dtype,
    data: Vec<u8>,
}

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn tensors_of(f: &Frame) -> Vec<Tensor> {
    let l2i: Vec<f64> = f.lidar2img.iter().flatten().copied().collect();
    vec![
        Tensor { name: "img", shape: IMG_SHAPE.to_vec(), dtype: Dtype::F32, data: encode_f32(&f.img) },
        Tensor { name: "lidar2img", shape: vec![6, 4, 4], dtype: Dtype::F64, data: f64_bytes(&l2i) },
        Tensor { name: "can_bus", shape: vec![18], dtype: Dtype::F64, data: f64_bytes(&f.can_bus) },
        Tensor { name: "command", shape: vec![3], dtype: Dtype::F32, data: encode_f32(&f.command) },
    ]
}

fn write(path: &Path, ts: &[Tensor]) {
    let views: Vec<(&str, &[usize], Dtype, &[u8])> =
        ts.iter().map(|t| (t.name, t.shape.as_slice(), t.dtype, t.data.as_slice())).collect();
    write_safetensors(path, &views, None).unwrap();
}

/// Read `path`, expecting an InvalidInput that names the file and every part of `parts`.
#[track_caller]
fn expect_bad(path: &Path, parts: &[&str]) -> String {
    let msg = match read_frame_bundle(path) {
        Err(Error::InvalidInput(m)) => m,
        Err(other) => panic!("expected InvalidInput, got {other:?}"),
        Ok(_) => panic!("the bad bundle {} was accepted (expected {parts:?})", path.display()),
    };
    assert!(msg.contains(&path.display().to_string()), "message does not name the file: {msg}");
    for p in parts {
        assert!(msg.contains(p), "message lacks '{p}': {msg}");
    }
    msg
}

#[test]
fn frame_bundle_errors_name_the_file_and_the_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("frame.safetensors");
    let good = good_frame();
    write_frame_bundle(&p, &good).unwrap();
    let back = read_frame_bundle(&p).unwrap();
    assert_eq!(back.img, good.img);
    assert_eq!(back.command, good.command);
    let mut tried = 0;

    // Each tensor missing.
    for name in ["img", "lidar2img", "can_bus", "command"] {
        let ts: Vec<Tensor> = tensors_of(&good).into_iter().filter(|t| t.name != name).collect();
        write(&p, &ts);
        expect_bad(&p, &[&format!("'{name}'"), "missing"]);
        tried += 1;
    }
    // Wrong shapes (same byte count where possible, so only the shape is wrong).
    let shapes: [(&str, Vec<usize>); 4] =
        [("img", vec![6, 3, 640, 384]), ("lidar2img", vec![6, 16]), ("can_bus", vec![2, 9]), ("command", vec![3, 1])];
    for (name, shape) in shapes {
        let mut ts = tensors_of(&good);
        ts.iter_mut().find(|t| t.name == name).unwrap().shape = shape;
        write(&p, &ts);
        expect_bad(&p, &[&format!("'{name}'"), "expected"]);
        tried += 1;
    }
    // Wrong dtypes: F64 image, F64 command, I64 can_bus, F16 lidar2img.
    let dtypes: [(&str, Dtype, usize); 4] =
        [("img", Dtype::F64, 8), ("command", Dtype::F64, 8), ("can_bus", Dtype::I64, 8), ("lidar2img", Dtype::F16, 2)];
    for (name, dtype, size) in dtypes {
        let mut ts = tensors_of(&good);
        let t = ts.iter_mut().find(|t| t.name == name).unwrap();
        t.dtype = dtype;
        t.data = vec![0u8; t.shape.iter().product::<usize>() * size];
        write(&p, &ts);
        expect_bad(&p, &[&format!("'{name}'"), &format!("{dtype}"), "expected"]);
        tried += 1;
    }
    // Non-finite values, named by element.
    let cases: Vec<(Frame, Vec<&str>)> = {
        let mut v = Vec::new();
        let mut f = good.clone();
        f.img[1_234_567] = f32::NAN;
        v.push((f, vec!["img[1234567]", "NaN", "finite"]));
        let mut f = good.clone();
        f.img[0] = f32::NEG_INFINITY;
        v.push((f, vec!["img[0]", "-inf"]));
        let mut f = good.clone();
        f.lidar2img[3][7] = f64::INFINITY;
        v.push((f, vec!["lidar2img", "camera 3", "element 7", "inf"]));
        let mut f = good.clone();
        f.can_bus[17] = f64::NAN;
        v.push((f, vec!["can_bus[17]", "NaN"]));
        let mut f = good.clone();
        f.command = [0.0, f32::NAN, 1.0];
        v.push((f, vec!["command[1]", "NaN"]));
        // Commands that are not one-hot.
        for (cmd, part) in [
            ([0.0, 0.0, 0.0], "all zeros"),
            ([1.0, 1.0, 0.0], "not one-hot"),
            ([0.0, 0.5, 0.0], "not one-hot"),
            ([0.0, -1.0, 0.0], "not one-hot"),
            ([0.2, 0.3, 0.5], "not one-hot"),
        ] {
            let mut f = good.clone();
            f.command = cmd;
            v.push((f, vec![part, "command"]));
        }
        v
    };
    for (f, parts) in &cases {
        write_frame_bundle(&p, f).unwrap();
        expect_bad(&p, parts);
        tried += 1;
    }
    // A damaged file: cut in the middle of the image data, and not a safetensors file at all.
    write_frame_bundle(&p, &good).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    // Container errors give bundle advice and words, not the weights loader's: no checkpoint
    // advice, no "weights file", no list of the dtypes weights may have. A dtype that safetensors
    // does not define (the header is otherwise valid) is named as such.
    let header = r#"{"command":{"dtype":"Q4_K","shape":[3],"data_offsets":[0,12]}}"#;
    let mut unknown_dtype = (header.len() as u64).to_le_bytes().to_vec();
    unknown_dtype.extend_from_slice(header.as_bytes());
    unknown_dtype.extend_from_slice(&[0u8; 12]);
    for msg in [
        expect_bad(&p, &["the file is truncated", "re-export the bundle"]),
        {
            std::fs::write(&p, b"{\"img\": 1}").unwrap();
            expect_bad(&p, &["re-export the bundle"])
        },
        {
            std::fs::write(&p, &unknown_dtype).unwrap();
            expect_bad(
                &p,
                &["tensor `command` has dtype Q4_K, which is not a safetensors dtype", "re-export the bundle"],
            )
        },
        {
            // A path that does not exist: the file is named, the advice is the path's.
            std::fs::remove_file(&p).unwrap();
            expect_bad(&p, &["cannot read the file:", "; check the path"])
        },
    ] {
        assert!(!msg.contains("convert_checkpoint"), "weights advice in a bundle error: {msg}");
        assert!(
            !msg.contains("weights file") && !msg.contains("accepted are"),
            "weights words in a bundle error: {msg}"
        );
    }
    tried += 4;
    eprintln!("{tried} bad frame bundles rejected");
}

#[test]
fn atomic_files_are_whole_or_absent() {
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("out.json");
    write_atomic(&target, b"first").unwrap();
    write_atomic(&target, b"second, longer").unwrap();
    assert_eq!(std::fs::read(&target).unwrap(), b"second, longer");
    // A writer dropped part-way (the run failed) leaves the old file and no temporary.
    {
        let mut f = AtomicFile::create(&target).unwrap();
        f.write_all(b"half of a new").unwrap();
        assert_eq!(listing(dir.path()).len(), 2, "the temporary sits beside the target while writing");
    }
    assert_eq!(std::fs::read(&target).unwrap(), b"second, longer");
    assert_eq!(listing(dir.path()), vec!["out.json"]);
    // A new file that is never committed does not appear at all.
    let other = dir.path().join("results.jsonl");
    drop(AtomicFile::create(&other).unwrap());
    assert_eq!(listing(dir.path()), vec!["out.json"]);
    // Writing into a missing directory is an error and creates nothing.
    assert!(write_atomic(&dir.path().join("no/such/dir/x.png"), b"x").is_err());
    // The rename fails when the target is a directory: the temporary is removed.
    std::fs::create_dir(dir.path().join("taken")).unwrap();
    std::fs::write(dir.path().join("taken/keep"), b"k").unwrap();
    assert!(write_atomic(&dir.path().join("taken"), b"x").is_err());
    assert_eq!(listing(dir.path()), vec!["out.json", "taken"]);
    // Output bundles go through the same helper: a failed write leaves nothing.
    let views: Vec<(&str, &[usize], Dtype, &[u8])> = vec![("a", &[2], Dtype::F32, &[0u8; 4])];
    assert!(write_safetensors(&dir.path().join("bad.safetensors"), &views, None).is_err());
    assert_eq!(listing(dir.path()), vec!["out.json", "taken"]);
    // ...and one whose file was written whole but cannot be renamed into place (the target is a
    // directory): its temporary is removed.
    let views: Vec<(&str, &[usize], Dtype, &[u8])> = vec![("a", &[2], Dtype::F32, &[0u8; 8])];
    assert!(write_safetensors(&dir.path().join("taken"), &views, None).is_err());
    assert_eq!(listing(dir.path()), vec!["out.json", "taken"]);
    assert_eq!(listing(&dir.path().join("taken")), vec!["keep"]);
}

// ------------------------------------------------------------------------------------------------
// The command line
// ------------------------------------------------------------------------------------------------

fn cli() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_ssr-gpu"))
}

/// Run the CLI; it must fail with all of `parts` on stderr and without a panic.
#[track_caller]
fn expect_cli_failure(cmd: &mut std::process::Command, parts: &[&str]) -> String {
    let out = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "exit status {:?}, stderr: {err}", out.status);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.starts_with("error: "), "{err}");
    for p in parts {
        assert!(err.contains(p), "stderr lacks '{p}': {err}");
    }
    err
}

/// A small (wrong) weights file: valid safetensors, not the model.
fn small_weights(dir: &Path) -> PathBuf {
    let p = dir.join("small.safetensors");
    let views: Vec<(&str, &[usize], Dtype, &[u8])> = vec![("a", &[2], Dtype::F32, &[0u8; 8])];
    write_safetensors(&p, &views, None).unwrap();
    p
}

#[test]
fn cli_bad_weights_exit_non_zero_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let frame = dir.path().join("f.safetensors");
    write_frame_bundle(&frame, &good_frame()).unwrap();
    let out = dir.path().join("out");
    // Truncated weights file.
    let w = small_weights(dir.path());
    let bytes = std::fs::read(&w).unwrap();
    let cut = dir.path().join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() - 3]).unwrap();
    expect_cli_failure(
        cli().arg("infer").arg("--weights").arg(&cut).arg("--tensors").arg(&frame).arg("--out").arg(&out),
        &["cut.safetensors", "truncated"],
    );
    assert!(listing(&out).is_empty(), "files left in --out: {:?}", listing(&out));
    // A valid file that is not the model: the missing keys are named.
    expect_cli_failure(
        cli().arg("infer").arg("--weights").arg(&w).arg("--tensors").arg(&frame).arg("--out").arg(&out),
        &["small.safetensors", "missing", "img_backbone.conv1.weight"],
    );
    assert!(listing(&out).is_empty(), "files left in --out: {:?}", listing(&out));
    // bench with bad weights and a JSON report: no report file.
    let report = dir.path().join("bench.json");
    expect_cli_failure(
        cli().arg("bench").arg("--weights").arg(&cut).arg("--tensors").arg(&frame).arg("--json").arg(&report),
        &["truncated"],
    );
    assert!(!report.exists());
    // Missing weights file.
    expect_cli_failure(
        cli().arg("info").arg("--weights").arg(dir.path().join("nope.safetensors")),
        &["nope.safetensors", "cannot read"],
    );
    assert_eq!(listing(dir.path()), vec!["cut.safetensors", "f.safetensors", "out", "small.safetensors"]);
}

#[test]
fn cli_bad_scene_and_predictions_exit_non_zero_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let w = small_weights(dir.path());
    let out = dir.path().join("out");
    // A scene directory without scene.json.
    let scene = dir.path().join("scene");
    std::fs::create_dir(&scene).unwrap();
    expect_cli_failure(
        cli().arg("infer").arg("--weights").arg(&w).arg("--scene").arg(&scene).arg("--out").arg(&out),
        &["scene.json"],
    );
    assert!(listing(&out).is_empty(), "files left in --out: {:?}", listing(&out));
    // scene.json with a NaN calibration value (as Python's json.dump writes it).
    std::fs::write(scene.join("scene.json"), r#"{"version": 1, "frames": [{"token": "t0", "can_bus": [NaN]}]}"#)
        .unwrap();
    expect_cli_failure(
        cli().arg("infer").arg("--weights").arg(&w).arg("--scene").arg(&scene).arg("--out").arg(&out),
        &["scene.json"],
    );
    assert!(listing(&out).is_empty(), "files left in --out: {:?}", listing(&out));
    // eval with unreadable predictions: no metrics file, no plot.
    let preds = dir.path().join("predictions.json");
    std::fs::write(&preds, r#"{"predictions": {"t0": [[0, 1], [2]]}}"#).unwrap();
    let metrics = dir.path().join("metrics.json");
    let png = dir.path().join("l2.png");
    expect_cli_failure(
        cli()
            .arg("eval")
            .arg("--predictions")
            .arg(&preds)
            .arg("--scene")
            .arg(&scene)
            .arg("--out")
            .arg(&metrics)
            .arg("--png")
            .arg(&png),
        &[],
    );
    assert!(!metrics.exists() && !png.exists());
    // A bad bundle given to infer: the bundle is named (the run stops at the weights here, so use
    // `bench`, which reads its bundles before building the engine).
    let bad = dir.path().join("bad.safetensors");
    let mut f = good_frame();
    f.command = [1.0, 0.0, 1.0];
    write_frame_bundle(&bad, &f).unwrap();
    expect_cli_failure(
        cli().arg("bench").arg("--weights").arg(&w).arg("--tensors").arg(&bad),
        &["bad.safetensors", "not one-hot"],
    );
    // `bench --frames 0` (the first frame alone) with warm-up frames it would never report.
    expect_cli_failure(
        cli().args(["bench", "--frames", "0", "--warmup", "3", "--weights"]).arg(&w),
        &["--frames 0", "--warmup 3", "leave --warmup out"],
    );
}

// ------------------------------------------------------------------------------------------------
// Weights: every error names the file (and the tensor where there is one)
// ------------------------------------------------------------------------------------------------

/// One table of every weights problem of issue 9 on a two-key file; tests/weights_loading.rs has
/// the details of each (offsets, capping, dtypes), this checks the "what and where" of the message.
#[test]
fn weights_errors_name_the_file_and_the_tensor() {
    use ssr_gpu::model::keys::{KeyGroup, KeySpec};
    use ssr_gpu::weights::{encode_f16, LoadOptions, Weights, WeightsError};
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("w.safetensors");
    let table = vec![KeySpec::new("enc.w", &[2, 3], KeyGroup::Encoder), KeySpec::new("head.b", &[4], KeyGroup::Head)];
    let w: Vec<f32> = (0..6).map(|i| i as f32 * 0.5).collect();
    let b = [0.25f32, -1.0, 2.0, 3.5];
    let file = |w_dtype: Dtype, w_shape: &[usize], w_bytes: &[u8], b_vals: &[f32]| {
        let bb = encode_f32(b_vals);
        let views: Vec<(&str, &[usize], Dtype, &[u8])> =
            vec![("enc.w", w_shape, w_dtype, w_bytes), ("head.b", &[4], Dtype::F32, &bb)];
        write_safetensors(&p, &views, None).unwrap();
    };
    let open = || Weights::open(&p, &table, &LoadOptions::default());
    file(Dtype::F32, &[2, 3], &encode_f32(&w), &b);
    open().expect("the good file loads");
    let good = std::fs::read(&p).unwrap();

    // (what, how to damage the file, what the message must contain)
    type Corruption = (&'static str, Box<dyn Fn()>, Vec<&'static str>);
    let mut cases: Vec<Corruption> = Vec::new();
    let g = good.clone();
    let q = p.clone();
    cases.push(("truncated", Box::new(move || std::fs::write(&q, &g[..g.len() - 3]).unwrap()), vec!["truncated"]));
    let (g, q) = (good.clone(), p.clone());
    cases.push((
        "header length > file",
        Box::new(move || {
            let mut v = g.clone();
            v[..8].copy_from_slice(&(g.len() as u64 * 4).to_le_bytes());
            std::fs::write(&q, v).unwrap()
        }),
        vec!["header-length field"],
    ));
    let (g, q) = (good.clone(), p.clone());
    cases.push((
        "corrupt header",
        Box::new(move || {
            let mut v = g.clone();
            v[8] = b'#';
            std::fs::write(&q, v).unwrap()
        }),
        vec!["corrupt safetensors header"],
    ));
    let q = p.clone();
    cases.push((
        "duplicate key",
        Box::new(move || {
            let h = r#"{"enc.w":{"dtype":"F32","shape":[2,3],"data_offsets":[0,24]},"enc.w":{"dtype":"F32","shape":[4],"data_offsets":[24,40]}}"#;
            let mut v = (h.len() as u64).to_le_bytes().to_vec();
            v.extend_from_slice(h.as_bytes());
            v.extend_from_slice(&[0u8; 40]);
            std::fs::write(&q, v).unwrap()
        }),
        vec!["enc.w", "more than once"],
    ));
    for (what, make, parts) in &cases {
        make();
        let msg = match open() {
            Err(e) => e.to_string(),
            Ok(_) => panic!("{what}: loaded"),
        };
        assert!(msg.contains(&p.display().to_string()), "{what}: no file in: {msg}");
        for part in parts {
            assert!(msg.contains(part), "{what}: lacks '{part}': {msg}");
        }
    }
    // Content problems: the variant, the file and the tensor.
    let check = |what: &str, ok: fn(&WeightsError) -> bool, parts: &[&str]| {
        let e = open().err().unwrap_or_else(|| panic!("{what}: loaded"));
        assert!(ok(&e), "{what}: {e:?}");
        let msg = e.to_string();
        assert!(msg.contains(&p.display().to_string()), "{what}: no file in: {msg}");
        for part in parts {
            assert!(msg.contains(part), "{what}: lacks '{part}': {msg}");
        }
    };
    file(Dtype::I32, &[2, 3], &[0u8; 24], &b);
    check("wrong dtype", |e| matches!(e, WeightsError::BadDtype { .. }), &["enc.w", "I32"]);
    file(Dtype::F32, &[3, 2], &encode_f32(&w), &b);
    check("wrong shape", |e| matches!(e, WeightsError::ShapeMismatch { .. }), &["enc.w", "[3, 2]", "[2, 3]"]);
    file(Dtype::F32, &[2, 3], &encode_f32(&w), &[0.0, 1.0, f32::NAN, 2.0]);
    check("NaN", |e| matches!(e, WeightsError::NonFinite { .. }), &["head.b", "NaN"]);
    let mut wi = w.clone();
    wi[4] = f32::INFINITY;
    file(Dtype::F16, &[2, 3], &encode_f16(&wi), &b);
    check("Inf in F16", |e| matches!(e, WeightsError::NonFinite { .. }), &["enc.w", "inf"]);
}
