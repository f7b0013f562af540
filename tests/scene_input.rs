//! Scene directories (io.md §4), image pre-processing (bev-encoder.md §1.1), lidar2img
//! (bev-encoder.md §1.2) and the PNG pictures. CPU only.

use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use serde_json::{json, Value};
use ssr_gpu::io::preprocess::{self, ChannelOrder, CAMERA_LEN, OUT_H, OUT_W, PAD_H};
use ssr_gpu::io::scene::{self, Command, Mat4, Scene, CAMERA_NAMES};
use ssr_gpu::viz;

/// Small deterministic generator (xorshift64*).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn byte(&mut self) -> u8 {
        (self.next() >> 56) as u8
    }
}

fn random_pixels(w: usize, h: usize, seed: u64) -> Vec<u8> {
    let mut r = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    (0..w * h * 3).map(|_| r.byte()).collect()
}

/// Independent f64 reference of bev-encoder.md §1.1 steps 3–7 for one camera (RGB input):
/// per output pixel, 4 taps of the normalised source, OpenCV's half-pixel rule with border
/// clamping. The one f32 step kept is OpenCV's cast of the source position to float
/// (`fx = (float)((x + 0.5)·scale − 0.5)`): for non-integer ratios it moves the sample by up to
/// ~3e-5 px, which on random images is visible above 1e-5.
fn reference_preprocess(px: &[u8], w: usize, h: usize) -> Vec<f64> {
    let mean = [123.675f32 as f64, 116.28f32 as f64, 103.53f32 as f64];
    let std = [58.395f32 as f64, 57.12f32 as f64, 57.375f32 as f64];
    let norm = |x: usize, y: usize, c: usize| (px[(y * w + x) * 3 + c] as f64 - mean[c]) / std[c];
    let tap = |o: usize, src: usize, dst: usize| -> (usize, usize, f64) {
        let scale = src as f64 / dst as f64;
        let f = ((o as f64 + 0.5) * scale - 0.5) as f32 as f64;
        let (mut i, mut t) = (f.floor(), f - f.floor());
        if i < 0.0 {
            i = 0.0;
            t = 0.0;
        }
        if i >= (src - 1) as f64 {
            i = (src - 1) as f64;
            t = 0.0;
        }
        let i = i as usize;
        (i, (i + 1).min(src - 1), t)
    };
    let mut out = vec![0f64; CAMERA_LEN];
    for y in 0..OUT_H {
        let (y0, y1, fy) = tap(y, h, OUT_H);
        for x in 0..OUT_W {
            let (x0, x1, fx) = tap(x, w, OUT_W);
            for c in 0..3 {
                let top = (1.0 - fx) * norm(x0, y0, c) + fx * norm(x1, y0, c);
                let bot = (1.0 - fx) * norm(x0, y1, c) + fx * norm(x1, y1, c);
                out[(c * PAD_H + y) * OUT_W + x] = (1.0 - fy) * top + fy * bot;
            }
        }
    }
    out
}

/// max |a − b|; infinite when any value is not finite (a plain `f64::max` fold would drop NaN).
fn max_abs_diff(a: &[f32], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| if x.is_finite() && y.is_finite() { (*x as f64 - y).abs() } else { f64::INFINITY })
        .fold(0.0, f64::max)
}

#[test]
fn preprocess_matches_f64_reference_at_several_sizes() {
    // 1600×900 (nuScenes, factor 0.4), a non-integer downscale, and an upscale that needs the
    // border clamp on both axes.
    for (k, &(w, h)) in [(1600usize, 900usize), (1001, 577), (320, 200)].iter().enumerate() {
        let px = random_pixels(w, h, 11 + k as u64);
        let got = preprocess::preprocess_pixels(&px, w, h, ChannelOrder::Rgb).unwrap();
        assert_eq!(got.len(), 3 * 384 * 640);
        let want = reference_preprocess(&px, w, h);
        let d = max_abs_diff(&got, &want);
        assert!(d <= 1e-5, "{w}x{h}: max |cpu − f64 reference| = {d:e}");
        // the pad rows are exactly zero
        for c in 0..3 {
            assert!(got[(c * PAD_H + OUT_H) * OUT_W..(c + 1) * PAD_H * OUT_W].iter().all(|&v| v == 0.0));
        }
    }
}

#[test]
fn bgr_input_is_swapped_to_rgb() {
    let (w, h) = (64, 36);
    let rgb = random_pixels(w, h, 5);
    let bgr: Vec<u8> = rgb.chunks(3).flat_map(|p| [p[2], p[1], p[0]]).collect();
    let a = preprocess::preprocess_pixels(&rgb, w, h, ChannelOrder::Rgb).unwrap();
    let b = preprocess::preprocess_pixels(&bgr, w, h, ChannelOrder::Bgr).unwrap();
    assert_eq!(a, b);
    // channel 0 is R: a uniform red image gives (255 − 123.675) / 58.395 in channel 0
    let red: Vec<u8> = (0..w * h).flat_map(|_| [255u8, 0, 0]).collect();
    let r = preprocess::preprocess_pixels(&red, w, h, ChannelOrder::Rgb).unwrap();
    let want = ((255.0 - 123.675f32 as f64) / 58.395f32 as f64) as f32;
    assert!((r[0] - want).abs() < 1e-6, "{} vs {want}", r[0]);
    assert!((r[PAD_H * OUT_W] - ((0.0 - 116.28f32 as f64) / 57.12f32 as f64) as f32).abs() < 1e-6);
}

#[test]
fn exact_factor_taps_follow_the_spec() {
    // bev-encoder.md §1.1 step 5: sx = 2.5x + 0.75, fx = 0.75 (even x) / 0.25 (odd x)
    let t = preprocess::linear_taps(1600, 640);
    assert_eq!((t[0].i0, t[0].w1), (0, 0.75));
    assert_eq!((t[1].i0, t[1].w1), (3, 0.25));
    assert_eq!((t[639].i0, t[639].i1, t[639].w1), (1598, 1599, 0.25));
    let t = preprocess::linear_taps(900, 360);
    assert_eq!((t[359].i0, t[359].w1), (898, 0.25));
    // upscale border: first output reads pixel 0 only, last reads the last pixel only
    let t = preprocess::linear_taps(320, 640);
    assert_eq!((t[0].i0, t[0].w0, t[0].w1), (0, 1.0, 0.0));
    assert_eq!((t[639].i0, t[639].i1, t[639].w1), (319, 319, 0.0));
}

// ---------------------------------------------------------------------------------------------
// lidar2img

fn hand_camera() -> scene::Camera {
    scene::Camera {
        name: "CAM_FRONT".into(),
        image: PathBuf::from("x.png"),
        intrinsic: [[1000.0, 0.0, 800.0], [0.0, 1000.0, 450.0], [0.0, 0.0, 1.0]],
        // camera x → lidar x, camera y (down) → lidar −z, camera z (optical axis) → lidar y
        sensor2lidar_rotation: [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]],
        sensor2lidar_translation: [0.0, 1.0, -0.5],
    }
}

fn assert_mat_close(a: &Mat4, b: &Mat4, tol: f64, what: &str) {
    for i in 0..4 {
        for j in 0..4 {
            assert!(
                (a[i][j] - b[i][j]).abs() <= tol * (1.0 + b[i][j].abs()),
                "{what}: [{i}][{j}] {} vs {}\n{a:?}\n{b:?}",
                a[i][j],
                b[i][j]
            );
        }
    }
}

#[test]
fn lidar2img_equals_hand_computation() {
    // R = R_clᵀ = [[1,0,0],[0,0,−1],[0,1,0]], −R·t = (0, −0.5, −1);
    // K4·lidar2cam rows: [1000, 800, 0, −800], [0, 450, −1000, −950], [0, 1, 0, −1]; S = 0.4.
    let want: Mat4 =
        [[400.0, 320.0, 0.0, -320.0], [0.0, 180.0, -400.0, -380.0], [0.0, 1.0, 0.0, -1.0], [0.0, 0.0, 0.0, 1.0]];
    let cam = hand_camera();
    let got = cam.lidar2img(1600, 900).unwrap();
    assert_mat_close(&got, &want, 1e-12, "1600x900");
    // a point 10 m ahead of the camera at its height lands on the principal point (320, 180)
    let (u, v, d) = scene::project(&got, [0.0, 11.0, -0.5]).unwrap();
    assert!((u - 320.0).abs() < 1e-9 && (v - 180.0).abs() < 1e-9 && (d - 10.0).abs() < 1e-12);
    // another size: S = diag(640/800, 360/450)
    let got = cam.lidar2img(800, 450).unwrap();
    let mut w2 = want;
    for j in 0..4 {
        w2[0][j] *= 2.0;
        w2[1][j] *= 2.0;
    }
    assert_mat_close(&got, &w2, 1e-12, "800x450");
    // original pixels: S = identity
    let got = cam.lidar2img_original().unwrap();
    let (u, v, _) = scene::project(&got, [0.0, 11.0, -0.5]).unwrap();
    assert!((u - 800.0).abs() < 1e-9 && (v - 450.0).abs() < 1e-9);
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The bundled demo scene uses the rig of tools/reference/generator.py at 800×450 (intrinsics
/// halved); its model lidar2img must equal the golden recipe's (built by the Python reference at
/// 1600×900 with S = 0.4).
#[test]
fn demo_scene_lidar2img_matches_the_reference_rig() {
    // Both are committed: a missing one is a failure, not a skip.
    let dir = repo().join("assets/demo_scene");
    let recipe = repo().join("tests/golden/seed7/recipe.json");
    let s = Scene::load(&dir).unwrap_or_else(|e| panic!("the bundled demo scene: {e}"));
    assert_eq!(s.frames.len(), 3);
    let text = std::fs::read_to_string(&recipe).unwrap_or_else(|e| panic!("{}: {e}", recipe.display()));
    let r: Value = serde_json::from_str(&text).unwrap();
    let want = &r["frames"][0]["lidar2img"];
    for f in &s.frames {
        for (c, cam) in f.cameras.iter().enumerate() {
            let img = preprocess::decode_image(&s.image_path(cam)).unwrap();
            let got = cam.lidar2img(img.width(), img.height()).unwrap();
            let mut w = [[0f64; 4]; 4];
            for i in 0..4 {
                for j in 0..4 {
                    w[i][j] = want[c][i][j].as_f64().unwrap();
                }
            }
            assert_mat_close(&got, &w, 1e-9, &format!("frame {} camera {}", f.token, cam.name));
        }
    }
}

// ---------------------------------------------------------------------------------------------
// scene directories

fn rig_camera_json(c: usize, image: &str) -> Value {
    // a simple yawed rig (az = c·60°) at 1600×900 intrinsics
    let az = (c as f64) * std::f64::consts::PI / 3.0;
    let (ca, sa) = (az.cos(), az.sin());
    // R_cl = Rz(az) · base, base = [[1,0,0],[0,0,1],[0,−1,0]]
    let rot = [[ca, 0.0, -sa], [sa, 0.0, ca], [0.0, -1.0, 0.0]];
    json!({
        "name": CAMERA_NAMES[c], "image": image,
        "intrinsic": [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]],
        "sensor2lidar_rotation": rot, "sensor2lidar_translation": [0.01 * c as f64, 0.7, -0.3],
    })
}

fn frame_json(token: &str, imgs: &[String]) -> Value {
    let can_bus: Vec<f64> = (0..18).map(|i| 0.5 * i as f64).collect();
    let (trajs, masks) = (vec![[0.0, 1.0]; 6], vec![1.0; 6]);
    json!({
        "token": token, "scene_token": "scene-x", "timestamp_us": 1533151603547590i64,
        "command": "left", "can_bus": can_bus,
        "cameras": (0..6).map(|c| rig_camera_json(c, &imgs[c])).collect::<Vec<_>>(),
        "gt": {"ego_fut_trajs": trajs, "ego_fut_masks": masks},
    })
}

/// Write a scene directory with 2 frames of 6 small PNGs (sizes differ per camera) and return it.
fn synthetic_scene(root: &Path) -> Value {
    std::fs::create_dir_all(root.join("img")).unwrap();
    let mut frames = Vec::new();
    for f in 0..2 {
        let mut imgs = Vec::new();
        for c in 0..6 {
            let (w, h) = (160 + 32 * c as u32, 90 + 18 * c as u32);
            let img = RgbImage::from_fn(w, h, |x, y| {
                Rgb([(x * 255 / w) as u8, (y * 255 / h) as u8, (40 * c + 10 * f) as u8])
            });
            let name = format!("img/f{f}_c{c}.png");
            img.save(root.join(&name)).unwrap();
            imgs.push(name);
        }
        frames.push(frame_json(&format!("tok-{f}"), &imgs));
    }
    let v = json!({"version": 1, "frames": frames});
    std::fs::write(root.join("scene.json"), serde_json::to_string_pretty(&v).unwrap()).unwrap();
    v
}

#[test]
fn synthetic_scene_parses_and_preprocesses() {
    let tmp = tempfile::tempdir().unwrap();
    synthetic_scene(tmp.path());
    let s = Scene::load(tmp.path()).unwrap();
    assert_eq!(s.frames.len(), 2);
    let f = &s.frames[1];
    assert_eq!(f.token, "tok-1");
    assert_eq!(f.scene_token.as_deref(), Some("scene-x"));
    assert_eq!(f.timestamp_us, 1533151603547590);
    assert_eq!(f.command, Command::Left);
    assert_eq!(f.command.one_hot(), [0.0, 1.0, 0.0]);
    assert_eq!(f.can_bus[17], 8.5);
    assert!(f.gt.as_ref().unwrap().get("ego_fut_masks").is_some());
    let names: Vec<&str> = f.cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, CAMERA_NAMES);

    let lf = preprocess::load_frame(&s, 1, true).unwrap();
    assert_eq!(lf.frame.img.len(), 6 * CAMERA_LEN);
    assert_eq!(lf.frame.command, [0.0, 1.0, 0.0]);
    assert_eq!(lf.frame.scene_token.as_deref(), Some("scene-x"));
    assert_eq!(lf.image_sizes[3], (256, 144));
    assert!(lf.frame.img.iter().all(|v| v.is_finite()));
    for c in 0..6 {
        // each camera's slice equals its own pre-processing; lidar2img uses its own size
        let img = preprocess::decode_image(&s.image_path(&f.cameras[c])).unwrap();
        let want = preprocess::preprocess_rgb(&img).unwrap();
        assert_eq!(&lf.frame.img[c * CAMERA_LEN..(c + 1) * CAMERA_LEN], &want[..]);
        let l2i = scene::flatten4(&f.cameras[c].lidar2img(img.width(), img.height()).unwrap());
        assert_eq!(lf.frame.lidar2img[c], l2i);
    }
    assert_eq!(lf.front_image.as_ref().unwrap().dimensions(), (160, 90));
    ssr_gpu::engine::validate(&lf.frame).unwrap();
}

#[test]
fn cameras_are_reordered_by_name() {
    let tmp = tempfile::tempdir().unwrap();
    let mut v = synthetic_scene(tmp.path());
    v["frames"][0]["cameras"].as_array_mut().unwrap().reverse();
    let s = Scene::parse_str(&v.to_string(), tmp.path(), "scene.json", Default::default()).unwrap();
    let names: Vec<&str> = s.frames[0].cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, CAMERA_NAMES);
}

fn load_err(dir: &Path) -> String {
    match Scene::load(dir) {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

fn assert_contains(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "error message lacks '{p}': {msg}");
    }
}

#[test]
fn bad_scenes_give_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let v = synthetic_scene(tmp.path());
    let write = |v: &Value| std::fs::write(tmp.path().join("scene.json"), v.to_string()).unwrap();

    // missing image
    std::fs::remove_file(tmp.path().join("img/f1_c4.png")).unwrap();
    let e = load_err(tmp.path());
    assert_contains(&e, &["frame 1", "tok-1", "CAM_BACK_LEFT", "image", "f1_c4.png", "not found"]);

    // 5 cameras
    let mut v5 = v.clone();
    v5["frames"][0]["cameras"].as_array_mut().unwrap().remove(5);
    write(&v5);
    let e = load_err(tmp.path());
    assert_contains(&e, &["tok-0", "cameras", "5 cameras", "missing: CAM_BACK_RIGHT"]);

    // non-finite calibration value, as Python's json.dump writes it
    let text = v.to_string().replacen("1266.4", "NaN", 3); // frame 0: camera 0 fx, fy; camera 1 fx
    std::fs::write(tmp.path().join("scene.json"), text).unwrap();
    let e = load_err(tmp.path());
    assert_contains(&e, &["tok-0", "CAM_FRONT", "intrinsic[0][0]", "non-finite", "NaN"]);
    let text = v.to_string().replacen("-0.3]", "-Infinity]", 1);
    std::fs::write(tmp.path().join("scene.json"), text).unwrap();
    let e = load_err(tmp.path());
    assert_contains(&e, &["CAM_FRONT", "sensor2lidar_translation[2]", "-Infinity"]);

    // malformed JSON: line and column
    let mut text = serde_json::to_string_pretty(&v).unwrap();
    let pos = text.find("\"command\"").unwrap();
    text.insert(pos, ',');
    std::fs::write(tmp.path().join("scene.json"), &text).unwrap();
    let line = text[..pos].matches('\n').count() + 1;
    let e = load_err(tmp.path());
    assert_contains(&e, &["malformed JSON", &format!("line {line} column")]);

    // wrong length, unknown command, unknown camera, wrong version
    let mut w = v.clone();
    w["frames"][1]["can_bus"].as_array_mut().unwrap().pop();
    write(&w);
    assert_contains(&load_err(tmp.path()), &["frame 1", "tok-1", "can_bus", "expected 18 numbers, got 17"]);
    let mut w = v.clone();
    w["frames"][0]["cameras"][2]["sensor2lidar_rotation"][1] = json!([0.0, 1.0]);
    write(&w);
    assert_contains(
        &load_err(tmp.path()),
        &["CAM_FRONT_LEFT", "sensor2lidar_rotation[1]", "expected 3 numbers, got 2"],
    );
    let mut w = v.clone();
    w["frames"][0]["command"] = json!("uturn");
    write(&w);
    assert_contains(&load_err(tmp.path()), &["tok-0", "command", "unknown command 'uturn'"]);
    let mut w = v.clone();
    w["frames"][0]["cameras"][1]["name"] = json!("CAM_SIDE");
    write(&w);
    assert_contains(&load_err(tmp.path()), &["tok-0", "unknown camera 'CAM_SIDE'"]);
    let mut w = v.clone();
    w["version"] = json!(2);
    write(&w);
    assert_contains(&load_err(tmp.path()), &["version"]);
    let mut w = v.clone();
    w["frames"][0]["cameras"][0]["sensor2lidar_rotation"] = json!([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]);
    write(&w);
    assert_contains(&load_err(tmp.path()), &["CAM_FRONT", "singular"]);

    // an undecodable image: the error names the frame, camera and file
    write(&v);
    std::fs::write(tmp.path().join("img/f1_c4.png"), b"not a png").unwrap();
    let s = Scene::load(tmp.path()).unwrap();
    let e = preprocess::load_frame(&s, 1, false).unwrap_err().to_string();
    assert_contains(&e, &["tok-1", "CAM_BACK_LEFT", "f1_c4.png"]);
}

/// The cameras are loaded on several threads (`load_frame`): any thread count gives the same
/// frame bit for bit, and with two broken cameras the error is the first one's in camera order,
/// whichever thread fails first.
#[test]
fn load_frame_is_the_same_on_any_thread_count_and_reports_the_first_broken_camera() {
    let tmp = tempfile::tempdir().unwrap();
    synthetic_scene(tmp.path());
    let s = Scene::load(tmp.path()).unwrap();
    let one = preprocess::load_frame_on(&s, 1, true, 1).unwrap();
    for workers in [2, 3, 4, 6, 9] {
        let lf = preprocess::load_frame_on(&s, 1, true, workers).unwrap();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert!(bits(&lf.frame.img) == bits(&one.frame.img), "{workers} threads: img differs");
        assert_eq!(lf.frame.lidar2img, one.frame.lidar2img, "{workers} threads");
        assert_eq!(lf.image_sizes, one.image_sizes, "{workers} threads");
        assert_eq!(lf.front_image, one.front_image, "{workers} threads");
        assert_eq!(lf.front_lidar2img_original, one.front_lidar2img_original, "{workers} threads");
    }
    let default = preprocess::load_frame(&s, 1, false).unwrap();
    assert!(default.frame.img == one.frame.img && default.front_image.is_none());

    // camera 1 undecodable, camera 4 missing: camera 1 is named (a missing file fails faster)
    std::fs::write(tmp.path().join("img/f1_c1.png"), b"not a png").unwrap();
    std::fs::remove_file(tmp.path().join("img/f1_c4.png")).unwrap();
    let s = Scene::parse_str(
        &std::fs::read_to_string(tmp.path().join("scene.json")).unwrap(),
        tmp.path(),
        "scene.json",
        scene::SceneOptions { check_images: false, ..Default::default() },
    )
    .unwrap();
    for workers in [1, 2, 5, 6] {
        let e = preprocess::load_frame_on(&s, 1, false, workers).unwrap_err().to_string();
        assert_contains(&e, &["frame 1", "tok-1", "CAM_FRONT_RIGHT", "f1_c1.png"]);
        assert!(!e.contains("CAM_BACK_LEFT"), "{workers} threads: {e}");
    }
    // the other way round: camera 1 missing, camera 4 undecodable
    std::fs::remove_file(tmp.path().join("img/f1_c1.png")).unwrap();
    std::fs::write(tmp.path().join("img/f1_c4.png"), b"not a png").unwrap();
    for workers in [1, 2, 6] {
        let e = preprocess::load_frame_on(&s, 1, false, workers).unwrap_err();
        assert!(
            matches!(e, ssr_gpu::error::Error::Io { .. }),
            "{workers} threads: a missing file stays an I/O error: {e:?}"
        );
        assert_contains(&e.to_string(), &["tok-1", "CAM_FRONT_RIGHT", "f1_c1.png"]);
    }
}

#[test]
fn metadata_only_scene_for_eval() {
    let text = r#"{"version": 1, "frames": [{"token": "a", "command": "right", "gt": {"x": 1}}]}"#;
    let opts = scene::SceneOptions { require_cameras: false, check_images: false };
    let s = Scene::parse_str(text, Path::new("."), "pred", opts).unwrap();
    assert_eq!(s.frames[0].command.index(), 0);
    assert!(s.frames[0].cameras.is_empty());
    assert!(Scene::parse_str(text, Path::new("."), "pred", Default::default()).is_err());
}

// ---------------------------------------------------------------------------------------------
// pictures: tests/viz.rs (synthetic inputs, no engine)

// ---------------------------------------------------------------------------------------------
// end to end (needs the whole model: ~1 min per frame on lavapipe, so ignored by default):
// cargo test --test scene_input -- --ignored cli_infer_scene

#[test]
#[ignore]
fn cli_infer_scene_writes_json_lines_bundles_and_pngs() {
    let recipe = ssr_gpu::synthetic::Recipe::load(repo().join("tests/golden/seed7/recipe.json")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let wp = tmp.path().join("weights.safetensors");
    ssr_gpu::synthetic::write_weights_safetensors(&recipe, &wp).unwrap();
    // the first frame of the demo scene, image paths made absolute
    let src = repo().join("assets/demo_scene");
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(src.join("scene.json")).unwrap()).unwrap();
    v["frames"].as_array_mut().unwrap().truncate(1);
    for cam in v["frames"][0]["cameras"].as_array_mut().unwrap() {
        let p = src.join(cam["image"].as_str().unwrap());
        cam["image"] = json!(p.to_str().unwrap());
    }
    let sd = tmp.path().join("scene");
    std::fs::create_dir_all(&sd).unwrap();
    std::fs::write(sd.join("scene.json"), v.to_string()).unwrap();
    let out = tmp.path().join("out");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_ssr-gpu"))
        .args(["infer", "--weights"])
        .arg(&wp)
        .arg("--scene")
        .arg(&sd)
        .arg("--out")
        .arg(&out)
        .args(["--png", "--quiet"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8(o.stdout).unwrap();
    let line: Value = serde_json::from_str(stdout.lines().next().unwrap()).unwrap();
    assert_eq!(line["token"], "demo-sample-0001");
    assert_eq!(line["command"], "straight");
    assert_eq!(line["trajectory"].as_array().unwrap().len(), 6);
    assert_eq!(line["trajectories"].as_array().unwrap().len(), 3);
    assert!(line["timing_ms"]["run"].as_f64().unwrap() > 0.0);
    assert!(out.join("demo-sample-0001.out.safetensors").is_file());
    let pred: Value = serde_json::from_str(&std::fs::read_to_string(out.join("predictions.json")).unwrap()).unwrap();
    assert_eq!(pred["predictions"]["demo-sample-0001"].as_array().unwrap().len(), 6);
    let dims = |n: &str| image::open(out.join(n)).unwrap().to_rgb8().dimensions();
    assert_eq!(dims("demo-sample-0001.attention.png"), (viz::ATT_W, viz::ATT_H));
    assert_eq!(dims("demo-sample-0001.bev.png"), (viz::PLOT_W, viz::PLOT_H));
    assert_eq!(dims("demo-sample-0001.front.png"), (800, 450));
    assert_eq!(dims("demo-sample-0001.frame.png"), (viz::FRAME_W, viz::FRAME_H));
}
