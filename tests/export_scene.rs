//! The main job's outputs, checked (not just its exit code), and `ssr-gpu export`:
//!
//! * `ssr-gpu demo` (= `infer --scene assets/demo_scene --png --gif`, 3 frames): the JSON lines
//!   parse and hold the plan, `results.jsonl` and `predictions.json` agree with them and with the
//!   output bundles, every PNG (frame figure included) decodes with its expected size, `scene.gif`
//!   has one frame per scene frame; `ssr-gpu eval` on the demo's predictions against the demo
//!   scene's synthetic `gt` (no model run) prints the table and writes its charts;
//! * `ssr-gpu export` of the same scene writes exactly what the model is fed (bit for bit what the
//!   library's `load_frame` builds), and the bundles read back as `infer --tensors` reads them are
//!   the frames `infer --scene` runs, bit for bit (so `infer --tensors` reproduces the demo);
//! * a scene whose frame 2 has a broken image: export fails naming frame, camera and file, and
//!   leaves `--out` as it was. A can_bus with (w, x, y, z) in slots 3–6 gets a warning.
//!
//! The first test runs 3 full frames (the demo; ~1 min on lavapipe); the others need no GPU.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use safetensors::SafeTensors;
use serde_json::Value;
use ssr_gpu::io::export::bundle_name;
use ssr_gpu::io::frame_bundle::read_frame_bundle;
use ssr_gpu::io::image_decode::decode_image;
use ssr_gpu::io::preprocess::load_frame;
use ssr_gpu::io::scene::Scene;
use ssr_gpu::viz;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_ssr-gpu"));
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        c.env("XDG_RUNTIME_DIR", std::env::temp_dir());
    }
    c
}

fn run_ok(c: &mut Command) -> (String, String) {
    let o = c.output().expect("run ssr-gpu");
    let (out, err) = (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned());
    assert!(o.status.success(), "{c:?} failed ({}):\n{err}", o.status);
    (out, err)
}

/// Tensor name → (dtype, shape, raw bytes).
fn read_bundle(
    p: &Path,
) -> (HashMap<String, (safetensors::Dtype, Vec<usize>, Vec<u8>)>, Option<HashMap<String, String>>) {
    let bytes = std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let t = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n.to_string(), (v.dtype(), v.shape().to_vec(), v.data().to_vec())))
        .collect();
    (t, meta.metadata().clone())
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
}

fn sorted_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    v.sort();
    v
}

fn names(dir: &Path) -> Vec<String> {
    sorted_files(dir).iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect()
}

fn json_traj(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .flat_map(|p| p.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32))
        .collect()
}

#[test]
fn demo_outputs_are_checked_and_exported_bundles_are_the_frames_infer_scene_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let scene_dir = repo().join("assets/demo_scene");
    let scene = Scene::load(&scene_dir).unwrap();
    let tokens: Vec<String> = scene.frames.iter().map(|f| f.token.clone()).collect();
    assert_eq!(tokens.len(), 3);

    // 1. the main job, as README's `scripts/demo.sh` runs it: no --weights (the synthetic seed-7
    // weights, generated in-process), progress on stderr. scripts/test.sh relies on this test for
    // the demo command and does not run it again.
    let demo = tmp.path().join("demo");
    let (stdout, stderr) = run_ok(bin().env_remove("SSR_GPU_WEIGHTS").arg("demo").arg("--out").arg(&demo));
    assert!(stderr.contains("using SYNTHETIC weights"), "the demo says its weights are synthetic:\n{stderr}");
    assert!(!stderr.contains("warning"), "the bundled scene must not trigger warnings:\n{stderr}");
    let lines: Vec<Value> = stdout.lines().map(|l| serde_json::from_str(l).expect("JSON line")).collect();
    assert_eq!(lines.len(), 3, "one JSON line per frame:\n{stdout}");
    let jsonl = std::fs::read_to_string(demo.join("results.jsonl")).unwrap();
    assert_eq!(jsonl.lines().collect::<Vec<_>>(), stdout.lines().collect::<Vec<_>>(), "results.jsonl = stdout");
    let pred: Value = serde_json::from_str(&std::fs::read_to_string(demo.join("predictions.json")).unwrap()).unwrap();
    assert_eq!(pred["predictions"].as_object().unwrap().len(), 3);
    for (i, (line, tok)) in lines.iter().zip(&tokens).enumerate() {
        assert_eq!(line["frame"], i);
        assert_eq!(line["token"].as_str().unwrap(), tok);
        assert_eq!(line["command"], "straight");
        assert_eq!(line["history"], i > 0, "frames 2 and 3 continue the scene");
        let traj = json_traj(&line["trajectory"]);
        assert_eq!(traj.len(), 12);
        assert!(traj.iter().all(|v| v.is_finite()));
        assert_eq!(json_traj(&pred["predictions"][tok]), traj, "{tok}: predictions.json = JSON line");
        let all: Vec<f32> = line["trajectories"].as_array().unwrap().iter().flat_map(json_traj).collect();
        assert_eq!(&all[24..36], &traj[..], "{tok}: the selected mode is 'straight' (k = 2)");
        // the output bundle holds the same plan
        let (b, _) = read_bundle(&demo.join(format!("{tok}.out.safetensors")));
        assert_eq!(f32s(&b["trajectory"].2), traj, "{tok}: bundle trajectory = JSON line");
        assert_eq!(b["bev"].1, vec![10000, 256]);
        // the pictures
        let dims = |n: &str| image::open(demo.join(format!("{tok}.{n}.png"))).unwrap().to_rgb8().dimensions();
        assert_eq!(dims("attention"), (viz::ATT_W, viz::ATT_H));
        assert_eq!(dims("bev"), (viz::PLOT_W, viz::PLOT_H));
        let (w, h) = decode_image(&scene.image_path(&scene.frames[i].cameras[0])).unwrap().dimensions();
        assert_eq!(dims("front"), (w, h), "front overlay at the camera's own size");
        assert_eq!(dims("frame"), (viz::FRAME_W, viz::FRAME_H));
    }
    {
        use image::AnimationDecoder;
        let f = std::fs::File::open(demo.join("scene.gif")).expect("the demo writes scene.gif");
        let dec = image::codecs::gif::GifDecoder::new(std::io::BufReader::new(f)).unwrap();
        assert_eq!(dec.into_frames().collect_frames().unwrap().len(), 3, "one GIF frame per scene frame");
    }
    eprintln!("demo: 3 JSON lines, predictions.json, 3 bundles, 12 PNGs and the GIF checked");

    // 1b. eval on the demo's plans against the demo scene's gt (README's command), with charts
    let charts = tmp.path().join("charts");
    let (stdout, _) = run_ok(
        bin()
            .arg("eval")
            .arg("--predictions")
            .arg(demo.join("predictions.json"))
            .arg("--scene")
            .arg(&scene_dir)
            .arg("--charts")
            .arg(&charts),
    );
    assert!(stdout.contains("L2"), "the metrics table:\n{stdout}");
    assert_eq!(names(&charts), ["l2_per_frame_1_demo_scene.png", "metrics.png"]);
    let dims = |p: &Path| image::open(p).unwrap().to_rgb8().dimensions();
    assert_eq!(dims(&charts.join("metrics.png")), (viz::charts::METRICS_W, viz::charts::METRICS_H));

    // 2. export: exactly what the model is fed
    let exported = tmp.path().join("bundles");
    let (stdout, _) = run_ok(bin().args(["export", "--quiet", "--scene"]).arg(&scene_dir).arg("--out").arg(&exported));
    assert_eq!(stdout.lines().count(), 3);
    let want_names: Vec<String> = tokens.iter().enumerate().map(|(i, t)| bundle_name(i, 3, t)).collect();
    assert_eq!(names(&exported), want_names, "exactly one bundle per frame, in scene order, nothing else");
    for (i, name) in want_names.iter().enumerate() {
        let (b, meta) = read_bundle(&exported.join(name));
        let lf = load_frame(&scene, i, false).unwrap().frame;
        assert_eq!(b["img"].0, safetensors::Dtype::F32);
        assert_eq!(b["img"].1, vec![6, 3, 384, 640]);
        let img_bits: Vec<u32> = f32s(&b["img"].2).iter().map(|v| v.to_bits()).collect();
        assert!(img_bits == lf.img.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), "{name}: img bits");
        assert_eq!((b["lidar2img"].0, b["lidar2img"].1.clone()), (safetensors::Dtype::F64, vec![6, 4, 4]));
        let l2i: Vec<u8> = lf.lidar2img.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(b["lidar2img"].2, l2i, "{name}: lidar2img bits");
        let cb: Vec<u8> = lf.can_bus.iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!((b["can_bus"].0, b["can_bus"].2.clone()), (safetensors::Dtype::F64, cb), "{name}: can_bus");
        assert_eq!(f32s(&b["command"].2), vec![0.0, 0.0, 1.0]);
        assert_eq!(meta.unwrap().get("scene_token"), lf.scene_token.as_ref(), "{name}: scene_token");
    }

    // 3. infer --tensors on the bundles (glob order = scene order) runs what the demo ran: the
    // frames `infer --tensors` reads from them (read_frame_bundle, its reader) are, field by field
    // and bit for bit, the frames `infer --scene` feeds its session (load_frame), in the same
    // order, and a session's outputs are a deterministic function of its frames (bit-identical
    // across sessions and threads: end_to_end.rs, reliability_engine.rs). Running the 3 frames
    // again would add 3 full frames of lavapipe time and no check.
    let f32_bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for (i, path) in sorted_files(&exported).iter().enumerate() {
        let read = read_frame_bundle(path).unwrap();
        let fed = load_frame(&scene, i, false).unwrap().frame;
        let what = path.display();
        assert!(f32_bits(&read.img) == f32_bits(&fed.img), "{what}: img read back differs");
        let f64_bits = |m: &[[f64; 16]; 6]| m.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(f64_bits(&read.lidar2img), f64_bits(&fed.lidar2img), "{what}: lidar2img");
        assert_eq!(read.can_bus.map(f64::to_bits), fed.can_bus.map(f64::to_bits), "{what}: can_bus");
        assert_eq!(read.command.map(f32::to_bits), fed.command.map(f32::to_bits), "{what}: command");
        assert_eq!(read.scene_token, fed.scene_token, "{what}: scene_token");
    }
    eprintln!("export: the 3 bundles read back as infer --tensors reads them = the frames infer --scene runs");
}

#[test]
fn export_with_a_broken_image_in_frame_2_fails_naming_it_and_leaves_out_as_it_was() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = common::demo_scene_copy(tmp.path(), |v, sd| {
        // frame index 1, camera CAM_BACK (index 3): a truncated JPEG
        let cam = &mut v["frames"][1]["cameras"][3];
        let good = std::fs::read(cam["image"].as_str().unwrap()).unwrap();
        let bad = sd.join("truncated.jpg");
        std::fs::write(&bad, &good[..good.len() / 3]).unwrap();
        cam["image"] = Value::from(bad.to_str().unwrap());
    });
    let out = tmp.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("keep.txt"), b"a file that was there before").unwrap();
    let o = bin().args(["export", "--quiet", "--scene"]).arg(&scene).arg("--out").arg(&out).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    for part in ["frame 1", "demo-sample-0002", "CAM_BACK", "truncated.jpg"] {
        assert!(err.contains(part), "error does not name {part}:\n{err}");
    }
    assert_eq!(names(&out), vec!["keep.txt"], "frame 0's bundle or the staging directory was left in --out");
    eprintln!("broken frame 2: {}", err.trim());
}

#[test]
fn export_warns_when_can_bus_rotation_slots_are_not_w_w_w_w() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = common::demo_scene_copy(tmp.path(), |v, _| {
        let frames = v["frames"].as_array_mut().unwrap();
        frames.truncate(2);
        // frame 1 as (w, x, y, z): what exporters that ignore the original's quirk write
        let cb = frames[1]["can_bus"].as_array_mut().unwrap();
        let w = cb[3].as_f64().unwrap();
        cb[4] = Value::from(0.0);
        cb[5] = Value::from(0.0);
        cb[6] = Value::from((1.0 - w * w).sqrt());
    });
    let out = tmp.path().join("out");
    let (_, err) = run_ok(bin().args(["export", "--quiet", "--scene"]).arg(&scene).arg("--out").arg(&out));
    let warnings: Vec<&str> = err.lines().filter(|l| l.starts_with("warning:")).collect();
    assert_eq!(warnings.len(), 1, "one warning, for frame 1 only:\n{err}");
    assert!(warnings[0].contains("frame 1") && warnings[0].contains("demo-sample-0002"), "{}", warnings[0]);
    assert!(warnings[0].contains("io.md §2"), "{}", warnings[0]);
    assert_eq!(names(&out).len(), 2, "the export itself goes ahead");
}
