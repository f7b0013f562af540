//! What a run that fails part-way leaves behind (docs/reliability.md §1, "No partial output
//! files"): writes that fail like on a full disk, and a scene whose second frame fails. After
//! each, the output directory is listed and must hold exactly what it held before plus the files
//! of the frames that completed, whole; never a temporary or half a file.
//!
//! The write failures are real ones: the process runs under a file-size limit (`ulimit -f`,
//! RLIMIT_FSIZE, with SIGXFSZ ignored), so the kernel accepts the first part of a file and then
//! fails the write with EFBIG, as a full disk fails it with ENOSPC. (A read-only directory would
//! not do: these tests may run as root, which writes anyway.) `write_atomic` and `AtomicFile` fail
//! in the middle of the file; the safetensors bundles fail where safetensors pre-sizes its own
//! temporary file to the bundle's length.
//!
//! * the library writers (`write_atomic`, `AtomicFile`, output and frame bundles): this test binary
//!   re-runs one of its own tests under the limit;
//! * `ssr-gpu export` under the limit: the staged bundles are removed, `--out` is as before;
//! * `ssr-gpu infer --scene --png` under the limit: the frame runs, writing its output bundle
//!   fails, `--out` stays empty (the pipeline cache, saved under the same limit, leaves no
//!   temporary either);
//! * `ssr-gpu infer --scene --png` on a scene whose frame 2 has a truncated JPEG: frame 1's bundle
//!   and pictures, whole, and nothing else (no `results.jsonl`, no `predictions.json`).
//!
//! Cost: 2 full frames (one per `infer` run) and 2 engine builds, in subprocesses.
#![cfg(unix)]

mod common;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use serde_json::json;
use ssr_gpu::engine::{Frame, Outputs, IMG_SHAPE};
use ssr_gpu::io::atomic::{write_atomic, AtomicFile};
use ssr_gpu::io::frame_bundle::{write_frame_bundle, write_output_bundle};

use common::listing;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `program args…` under a file-size limit of `kib` KiB, SIGXFSZ ignored (so that the write past
/// the limit fails with EFBIG instead of killing the process).
fn limited(kib: u64, program: &Path) -> Command {
    let mut c = Command::new("bash");
    c.arg("-c").arg(format!("ulimit -f {kib} && trap '' XFSZ && exec \"$0\" \"$@\"")).arg(program);
    c
}

#[track_caller]
fn stderr_of(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Set in the re-run of [`library_writes_past_a_size_limit_leave_no_partial_files`] under the
/// limit: the directory to write into.
const CHILD_DIR_ENV: &str = "SSR_GPU_TEST_FSIZE_CHILD_DIR";
/// The limit of that re-run (KiB); each failing write below is 1 MiB or more.
const CHILD_LIMIT_KIB: u64 = 256;

/// Every library writer, each failing under the limit, leaves neither a temporary nor a partial
/// target, and an existing target keeps its old content; a small file still gets written.
#[test]
fn library_writes_past_a_size_limit_leave_no_partial_files() {
    if let Ok(dir) = std::env::var(CHILD_DIR_ENV) {
        return write_past_the_limit(Path::new(&dir));
    }
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("keep.json"), b"old").unwrap();
    let name = "library_writes_past_a_size_limit_leave_no_partial_files";
    let o = limited(CHILD_LIMIT_KIB, &std::env::current_exe().unwrap())
        .args(["--exact", name, "--nocapture", "--test-threads", "1"])
        .env(CHILD_DIR_ENV, dir.path())
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    let err = stderr_of(&o);
    eprintln!("{err}");
    assert!(o.status.success(), "the re-run under the limit failed:\n{out}\n{err}");
    // The re-run really ran the writes (not zero tests, not the parent branch).
    assert!(out.contains("1 passed") && err.contains("7 writes failed past the limit"), "{out}\n{err}");
    assert_eq!(listing(dir.path()), ["keep.json", "small.bin"]);
    assert_eq!(std::fs::read(dir.path().join("keep.json")).unwrap(), b"old");
}

/// The re-run's body: each write of 1 MiB or more must fail with EFBIG and leave `dir` as it was.
fn write_past_the_limit(dir: &Path) {
    let before = listing(dir);
    let mib = vec![7u8; 1 << 20];
    let mut failed = 0;
    let mut check = |what: &str, e: &dyn std::fmt::Display, too_large: bool| {
        assert!(too_large, "{what}: not the file-size failure but: {e}");
        assert_eq!(listing(dir), before, "{what} left files behind ({e})");
        failed += 1;
        eprintln!("{what}: {e}");
    };
    let efbig = |e: &std::io::Error| e.kind() == std::io::ErrorKind::FileTooLarge;

    let e = write_atomic(&dir.join("new.bin"), &mib).unwrap_err();
    check("write_atomic, new file", &e, efbig(&e));
    let e = write_atomic(&dir.join("keep.json"), &mib).unwrap_err();
    check("write_atomic over an existing file", &e, efbig(&e));
    assert_eq!(std::fs::read(dir.join("keep.json")).unwrap(), b"old");

    // JSON lines through AtomicFile, as `infer --scene` writes results.jsonl.
    let mut f = AtomicFile::create(&dir.join("results.jsonl")).unwrap();
    let line = format!("{}\n", "x".repeat(1023));
    let e = (0..1024).find_map(|_| f.write_all(line.as_bytes()).err()).expect("1 MiB of lines written");
    drop(f);
    check("AtomicFile, dropped after the failed write", &e, efbig(&e));
    // A write error the caller ignores: commit refuses the file.
    let mut f = AtomicFile::create(&dir.join("results.jsonl")).unwrap();
    let ignored = f.write_all(&mib).unwrap_err();
    let e = f.commit().unwrap_err();
    check("AtomicFile::commit after an ignored failed write", &e, efbig(&ignored));
    // Up to just under the limit (written through, past the buffer), then a small write that stays
    // in the buffer: the flush in commit is what fails.
    let mut f = AtomicFile::create(&dir.join("results.jsonl")).unwrap();
    f.write_all(&mib[..CHILD_LIMIT_KIB as usize * 1024 - 100]).unwrap();
    f.write_all(&mib[..1000]).unwrap();
    let e = f.commit().unwrap_err();
    check("AtomicFile::commit, the flush failing", &e, efbig(&e));

    // An output bundle (bev alone is 10 MB) and a frame bundle (17.7 MB), as the main job writes:
    // safetensors pre-sizes its temporary to the bundle's length, which is where they fail.
    let outputs = Outputs {
        trajectory: vec![0.5; 12],
        trajectories: vec![0.5; 36],
        bev: vec![0.25; 10_000 * 256],
        scene_tokens: vec![0.0; 16 * 256],
        token_attention: vec![1e-4; 16 * 10_000],
        ..Default::default()
    };
    let e = write_output_bundle(&dir.join("f.out.safetensors"), &outputs).unwrap_err();
    let msg = e.to_string();
    check("write_output_bundle", &msg, msg.contains("f.out.safetensors") && msg.contains("too large"));
    let frame = Frame {
        img: vec![0.5; IMG_SHAPE.iter().product()],
        lidar2img: [[1.0; 16]; 6],
        can_bus: [0.0; 18],
        command: [0.0, 0.0, 1.0],
        scene_token: Some("s".into()),
    };
    let e = write_frame_bundle(&dir.join("f.safetensors"), &frame).unwrap_err();
    let msg = e.to_string();
    check("write_frame_bundle", &msg, msg.contains("f.safetensors") && msg.contains("too large"));

    // Under the limit the same helper writes the file.
    write_atomic(&dir.join("small.bin"), &mib[..10 << 10]).unwrap();
    eprintln!("{failed} writes failed past the limit, each leaving nothing behind");
}

/// `c` (the CLI, plain or under a limit) with `infer --quiet --png` of `scene` into `out`.
fn infer_scene_png<'a>(c: &'a mut Command, scene: &Path, out: &Path) -> &'a mut Command {
    c.args(["infer", "--quiet", "--png", "--weights"]).arg(weights()).arg("--scene").arg(scene).arg("--out").arg(out)
}

/// The demo scene's first `n` frames in a new scene directory (image paths made absolute), with
/// the JPEG of `broken` = (frame, camera) replaced by its first half.
fn demo_scene(dir: &Path, n: usize, broken: Option<(usize, usize)>) -> PathBuf {
    common::demo_scene_copy(dir, |v, sd| {
        v["frames"].as_array_mut().unwrap().truncate(n);
        if let Some((fi, ci)) = broken {
            let cam = &mut v["frames"][fi]["cameras"][ci];
            let bytes = std::fs::read(cam["image"].as_str().unwrap()).unwrap();
            std::fs::write(sd.join("truncated.jpg"), &bytes[..bytes.len() / 2]).unwrap();
            cam["image"] = json!("truncated.jpg");
        }
    })
}

/// The synthetic seed-7 weights, written once per test binary.
fn weights() -> &'static Path {
    static W: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &W.get_or_init(|| {
        let recipe = ssr_gpu::synthetic::Recipe::load(repo().join("tests/golden/seed7/recipe.json")).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("weights.safetensors");
        ssr_gpu::synthetic::write_weights_safetensors(&recipe, &p).unwrap();
        (dir, p)
    })
    .1
}

fn cli() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_ssr-gpu"))
}

#[test]
fn export_whose_bundle_write_fails_leaves_out_as_it_was() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("keep.txt"), b"mine").unwrap();
    let o = limited(1024, &cli())
        .args(["export", "--quiet", "--scene"])
        .arg(repo().join("assets/demo_scene"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = stderr_of(&o);
    eprintln!("{err}");
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.starts_with("error: ") && err.contains("too large") && !err.contains("panicked"), "{err}");
    assert_eq!(listing(&out), ["keep.txt"], "{err}");
}

/// The main job under the limit: frame 1 runs, writing its output bundle (> 10 MB) fails.
#[test]
fn infer_scene_whose_output_write_fails_leaves_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = demo_scene(tmp.path(), 1, None);
    let out = tmp.path().join("out");
    // A pipeline cache of its own (a copy of the warm one, if any) to list afterwards: it is saved
    // under the same limit.
    let cache = tmp.path().join("cache");
    std::fs::create_dir(&cache).unwrap();
    if let Some(warm) = std::env::var_os("SSR_GPU_CACHE_DIR") {
        for e in std::fs::read_dir(&warm).into_iter().flatten().flatten() {
            if e.path().is_file() {
                std::fs::copy(e.path(), cache.join(e.file_name())).unwrap();
            }
        }
    }
    let cache_before = listing(&cache);
    let o =
        infer_scene_png(&mut limited(1024, &cli()), &scene, &out).env("SSR_GPU_CACHE_DIR", &cache).output().unwrap();
    let err = stderr_of(&o);
    eprintln!("{err}");
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("demo-sample-0001.out.safetensors") && err.contains("too large"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(listing(&out), Vec::<String>::new(), "{err}");
    // Saved whole, or (bigger than the limit) not at all: the cache directory holds no temporary.
    let after = listing(&cache);
    assert!(after.iter().all(|n| !n.ends_with(".tmp")), "cache directory: {after:?}");
    assert!(cache_before.iter().all(|n| after.contains(n)), "{cache_before:?} -> {after:?}");
}

/// A scene whose frame 2 fails (a truncated JPEG): frame 1's outputs, whole, and nothing else.
#[test]
fn infer_scene_with_a_broken_frame_2_keeps_only_frame_1() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = demo_scene(tmp.path(), 2, Some((1, 4)));
    let out = tmp.path().join("out");
    let o = infer_scene_png(&mut Command::new(cli()), &scene, &out).output().unwrap();
    let err = stderr_of(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    for part in ["frame 1", "demo-sample-0002", "CAM_BACK_LEFT", "truncated.jpg"] {
        assert!(err.contains(part), "stderr lacks '{part}': {err}");
    }
    assert!(!err.contains("panicked"), "{err}");
    let stem = "demo-sample-0001";
    let want: Vec<String> = ["attention.png", "bev.png", "frame.png", "front.png", "out.safetensors"]
        .iter()
        .map(|s| format!("{stem}.{s}"))
        .collect();
    assert_eq!(listing(&out), want, "{err}");
    // Whole files: the bundle parses with finite outputs, the pictures decode at their sizes.
    let w = ssr_gpu::weights::Weights::open_unchecked(&out.join(format!("{stem}.out.safetensors"))).unwrap();
    for (t, n) in [("trajectory", 12), ("trajectories", 36), ("bev", 10_000 * 256), ("token_attention", 160_000)] {
        let v = w.get_f32(t).unwrap();
        assert!(v.len() == n && v.iter().all(|x| x.is_finite()), "{t}");
    }
    let dims = |n: &str| image::open(out.join(format!("{stem}.{n}"))).unwrap().to_rgb8().dimensions();
    assert_eq!(dims("attention.png"), (ssr_gpu::viz::ATT_W, ssr_gpu::viz::ATT_H));
    assert_eq!(dims("bev.png"), (ssr_gpu::viz::PLOT_W, ssr_gpu::viz::PLOT_H));
    assert_eq!(dims("front.png"), (800, 450));
    assert_eq!(dims("frame.png"), (ssr_gpu::viz::FRAME_W, ssr_gpu::viz::FRAME_H));
}
