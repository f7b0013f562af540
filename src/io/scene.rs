//! Scene directories (io.md §4): `scene.json` plus the camera images it names.
//!
//! ```json
//! { "version": 1,
//!   "frames": [ { "token": "…", "scene_token": "…", "timestamp_us": 1533151603547590,
//!                 "command": "straight",            // "left", "right"
//!                 "can_bus": [18 numbers],           // absolute (after get_data_info)
//!                 "cameras": [ { "name": "CAM_FRONT", "image": "samples/CAM_FRONT/x.jpg",
//!                                "intrinsic": [[fx,0,cx],[0,fy,cy],[0,0,1]],
//!                                "sensor2lidar_rotation": [[…],[…],[…]],
//!                                "sensor2lidar_translation": [x,y,z] }, … 6 ],
//!                 "gt": { … } } ] }                  // optional, kept as JSON for eval
//! ```
//!
//! Parsing is done on a [`serde_json::Value`] walked by hand so that every error names the frame
//! (index and token), the camera and the field. Cameras may be listed in any order; they are put
//! into the model's order [`CAMERA_NAMES`] (bev-encoder.md §1.1) by name, and a missing, unknown
//! or repeated name is an error. Bare `NaN` / `Infinity` tokens (which Python's `json.dump`
//! writes) are recognised and reported as non-finite values of the field they sit in.
//!
//! `lidar2img` (bev-encoder.md §1.2, ssr-head.md §5.3), in f64: R = inverse(sensor2lidar_rotation),
//! lidar2cam = [[R, −R·t], [0 0 0 1]], K4 = identity with K top-left, and
//! lidar2img = S·K4·lidar2cam with S = diag(640/W, 360/H, 1, 1) for a W×H image (0.4 for 1600×900).

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};
use serde_json::Value;

use crate::error::{Error, Result};

/// Model camera order (bev-encoder.md §1.1): index c of the image stack, lidar2img and cams_embeds.
pub const CAMERA_NAMES: [&str; 6] =
    ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"];
/// The only `version` understood.
pub const SCENE_VERSION: u64 = 1;
/// Width and height of the resized image content the model sees (before padding to 640×384).
pub const MODEL_IMAGE_W: f64 = 640.0;
pub const MODEL_IMAGE_H: f64 = 360.0;

/// Row-major 4×4 matrix.
pub type Mat4 = [[f64; 4]; 4];
/// Row-major 3×3 matrix.
pub type Mat3 = [[f64; 3]; 3];

/// Navigation command (ssr-head.md §2.3). One-hot index: right 0, left 1, straight 2.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Command {
    Right,
    Left,
    Straight,
}

impl Command {
    pub const ALL: [Command; 3] = [Command::Right, Command::Left, Command::Straight];

    pub fn parse(s: &str) -> Option<Command> {
        match s {
            "right" => Some(Command::Right),
            "left" => Some(Command::Left),
            "straight" => Some(Command::Straight),
            _ => None,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Command::Right => "right",
            Command::Left => "left",
            Command::Straight => "straight",
        }
    }
    /// Index of the one-hot entry (and of the selected mode): 0 right, 1 left, 2 straight.
    pub fn index(self) -> usize {
        match self {
            Command::Right => 0,
            Command::Left => 1,
            Command::Straight => 2,
        }
    }
    pub fn from_index(i: usize) -> Option<Command> {
        Command::ALL.get(i).copied()
    }
    pub fn one_hot(self) -> [f32; 3] {
        let mut v = [0f32; 3];
        v[self.index()] = 1.0;
        v
    }
}

impl std::fmt::Display for Command {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A warning when `can_bus[3..7]` is not four equal values. The original's dataset code writes the
/// rotation quaternion there with `can_bus[3:7] = Quaternion(...)`, which numpy fills with
/// `float(q)` = w in all four slots, so the trained model has only ever seen `[w, w, w, w]`
/// (io.md §2, ssr-head.md §5.4). A (w, x, y, z) vector, as some exporters write, is an input the
/// model never saw; the plan is still computed, but the user should know. `what` names the frame.
pub fn can_bus_rotation_warning(what: &str, can_bus: &[f64; 18]) -> Option<String> {
    let r = &can_bus[3..7];
    if r.iter().all(|&v| v == r[0]) {
        return None;
    }
    Some(format!(
        "{what}: can_bus[3..7] = {r:?} is not [w, w, w, w]; the original model only ever saw the \
         rotation's w in all four slots (io.md §2, ssr-head.md §5.4), so this plan is computed on an \
         input it was never trained on. Re-export the scene with tools/export_nuscenes.py, which \
         writes [w, w, w, w]"
    ))
}

/// One camera of a frame: image path (as written, relative to the scene directory unless absolute)
/// and calibration (`p_lidar = R·p_cam + t`).
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    pub name: String,
    pub image: PathBuf,
    pub intrinsic: Mat3,
    pub sensor2lidar_rotation: Mat3,
    pub sensor2lidar_translation: [f64; 3],
}

impl Camera {
    /// lidar2cam = [[R⁻¹, −R⁻¹·t], [0 0 0 1]].
    pub fn lidar2cam(&self) -> Result<Mat4> {
        lidar2cam(&self.sensor2lidar_rotation, &self.sensor2lidar_translation)
            .ok_or_else(|| Error::InvalidInput(format!("camera {}: sensor2lidar_rotation is singular", self.name)))
    }

    /// S·K4·lidar2cam with S = diag(sx, sy, 1, 1).
    pub fn lidar2img_scaled(&self, sx: f64, sy: f64) -> Result<Mat4> {
        let l2c = self.lidar2cam()?;
        let m = compose_lidar2img(&self.intrinsic, &l2c, sx, sy);
        // Finite calibration can still overflow (values near 1e308): say so here, where the camera
        // is known, instead of handing out inf/NaN.
        if m.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "camera {}: lidar2img (image scale {sx} × {sy}) is not finite: the intrinsic or sensor2lidar values are too large",
                self.name
            )));
        }
        Ok(m)
    }

    /// lidar2img for the model input, for an original image of `width × height` pixels:
    /// S = diag(640/W, 360/H, 1, 1) (0.4 for nuScenes' 1600×900).
    pub fn lidar2img(&self, width: u32, height: u32) -> Result<Mat4> {
        self.lidar2img_scaled(MODEL_IMAGE_W / width as f64, MODEL_IMAGE_H / height as f64)
    }

    /// lidar2img in the pixels of the original image (S = identity), e.g. for drawing.
    pub fn lidar2img_original(&self) -> Result<Mat4> {
        self.lidar2img_scaled(1.0, 1.0)
    }
}

/// One frame of a scene.
#[derive(Clone, Debug)]
pub struct SceneFrame {
    pub token: String,
    /// `None` when absent: the frame continues the previous frame's scene (io.md §2).
    pub scene_token: Option<String>,
    pub timestamp_us: i64,
    pub command: Command,
    /// Absolute can_bus, layout after `get_data_info` (bev-encoder.md §1.2).
    pub can_bus: [f64; 18],
    /// In [`CAMERA_NAMES`] order; empty only for scenes loaded with
    /// [`SceneOptions::require_cameras`] = false when the frame has none.
    pub cameras: Vec<Camera>,
    /// The optional ground truth, unparsed (io.md §4; read by the evaluator).
    pub gt: Option<Value>,
}

/// How strictly to load a scene.
#[derive(Clone, Copy, Debug)]
pub struct SceneOptions {
    /// Every frame must have its 6 cameras (off for `eval --predictions`, io.md §5).
    pub require_cameras: bool,
    /// Check that every image file exists.
    pub check_images: bool,
}

impl Default for SceneOptions {
    fn default() -> Self {
        SceneOptions { require_cameras: true, check_images: true }
    }
}

/// A parsed, validated scene directory.
#[derive(Clone, Debug)]
pub struct Scene {
    /// The directory image paths are relative to.
    pub dir: PathBuf,
    pub frames: Vec<SceneFrame>,
}

impl Scene {
    /// Load `DIR/scene.json` (or a path to the JSON file itself) strictly.
    pub fn load(path: &Path) -> Result<Scene> {
        Scene::load_with(path, SceneOptions::default())
    }

    pub fn load_with(path: &Path, opts: SceneOptions) -> Result<Scene> {
        if !path.exists() {
            return Err(Error::InvalidInput(format!("scene directory {} does not exist", path.display())));
        }
        let (dir, file) = if path.is_dir() {
            (path.to_path_buf(), path.join("scene.json"))
        } else {
            (path.parent().map(Path::to_path_buf).unwrap_or_default(), path.to_path_buf())
        };
        let text = std::fs::read_to_string(&file).map_err(|e| Error::io(format!("reading {}", file.display()), e))?;
        let label = file.display().to_string();
        let scene = Scene::parse_str(&text, &dir, &label, opts)?;
        if opts.check_images {
            for (fi, f) in scene.frames.iter().enumerate() {
                for c in &f.cameras {
                    let p = scene.image_path(c);
                    if !p.is_file() {
                        return Err(Error::InvalidInput(format!(
                            "{label}: frame {fi} (token '{}'), camera {}: field 'image': file '{}' not found (resolved to {})",
                            f.token,
                            c.name,
                            c.image.display(),
                            p.display()
                        )));
                    }
                }
            }
        }
        Ok(scene)
    }

    /// Parse the text of a scene.json; `dir` is where relative image paths point, `label` names
    /// the file in error messages.
    pub fn parse_str(text: &str, dir: &Path, label: &str, opts: SceneOptions) -> Result<Scene> {
        let root: Value = match serde_json::from_str(text) {
            Ok(v) => v,
            Err(e) => {
                // Python's json.dump writes bare NaN/Infinity; accept them only to report them well.
                let fixed = super::json_non_finite::mark_tokens(text);
                match fixed.as_deref().map(serde_json::from_str::<Value>) {
                    Some(Ok(v)) => v,
                    _ => {
                        return Err(Error::InvalidInput(format!(
                            "{label}: malformed JSON at line {} column {}: {e}",
                            e.line(),
                            e.column()
                        )))
                    }
                }
            }
        };
        let bad = |msg: String| Error::InvalidInput(format!("{label}: {msg}"));
        let obj = root.as_object().ok_or_else(|| bad("the top level must be a JSON object".into()))?;
        match obj.get("version") {
            Some(Value::Number(n)) if n.as_u64() == Some(SCENE_VERSION) => {}
            Some(v) => return Err(bad(format!("field 'version' is {v}, only version {SCENE_VERSION} is supported"))),
            None => return Err(bad("field 'version' is missing (expected 1)".into())),
        }
        let frames_v = match obj.get("frames") {
            Some(Value::Array(a)) => a,
            Some(_) => return Err(bad("field 'frames' must be an array".into())),
            None => return Err(bad("field 'frames' is missing".into())),
        };
        if frames_v.is_empty() {
            return Err(bad("field 'frames' is empty".into()));
        }
        let mut frames = Vec::with_capacity(frames_v.len());
        for (fi, fv) in frames_v.iter().enumerate() {
            frames.push(parse_frame(fi, fv, label, opts)?);
        }
        Ok(Scene { dir: dir.to_path_buf(), frames })
    }

    /// Where a camera's image lives.
    pub fn image_path(&self, cam: &Camera) -> PathBuf {
        if cam.image.is_absolute() {
            cam.image.clone()
        } else {
            self.dir.join(&cam.image)
        }
    }
}

struct Ctx<'a> {
    label: &'a str,
    frame: usize,
    token: Option<&'a str>,
    camera: Option<String>,
}

impl Ctx<'_> {
    fn err(&self, field: &str, msg: impl std::fmt::Display) -> Error {
        let mut s = format!("{}: frame {}", self.label, self.frame);
        if let Some(t) = self.token {
            s.push_str(&format!(" (token '{t}')"));
        }
        if let Some(c) = &self.camera {
            s.push_str(&format!(", camera {c}"));
        }
        Error::InvalidInput(format!("{s}: field '{field}': {msg}"))
    }

    fn num(&self, field: &str, v: &Value) -> Result<f64> {
        match v {
            Value::Number(n) => match n.as_f64() {
                Some(x) if x.is_finite() => Ok(x),
                _ => Err(self.err(field, format!("{n} is not a finite number"))),
            },
            Value::String(s) if super::json_non_finite::marked(s).is_some() => Err(self.err(
                field,
                format!("non-finite value {} (must be finite)", super::json_non_finite::marked(s).unwrap_or_default()),
            )),
            other => Err(self.err(field, format!("expected a number, got {}", kind(other)))),
        }
    }

    fn vec(&self, field: &str, v: Option<&Value>, n: usize) -> Result<Vec<f64>> {
        let v = v.ok_or_else(|| self.err(field, "missing"))?;
        let a = v
            .as_array()
            .ok_or_else(|| self.err(field, format!("expected an array of {n} numbers, got {}", kind(v))))?;
        if a.len() != n {
            return Err(self.err(field, format!("expected {n} numbers, got {}", a.len())));
        }
        a.iter().enumerate().map(|(i, x)| self.num(&format!("{field}[{i}]"), x)).collect()
    }

    fn mat3(&self, field: &str, v: Option<&Value>) -> Result<Mat3> {
        let v = v.ok_or_else(|| self.err(field, "missing"))?;
        let rows = v.as_array().ok_or_else(|| self.err(field, format!("expected a 3×3 array, got {}", kind(v))))?;
        if rows.len() != 3 {
            return Err(self.err(field, format!("expected 3 rows, got {}", rows.len())));
        }
        let mut m = [[0f64; 3]; 3];
        for (r, row) in rows.iter().enumerate() {
            let vals = self.vec(&format!("{field}[{r}]"), Some(row), 3)?;
            m[r].copy_from_slice(&vals);
        }
        Ok(m)
    }

    fn string(&self, field: &str, v: Option<&Value>) -> Result<String> {
        match v {
            Some(Value::String(s)) if !s.is_empty() => Ok(s.clone()),
            Some(Value::String(_)) => Err(self.err(field, "empty string")),
            Some(other) => Err(self.err(field, format!("expected a string, got {}", kind(other)))),
            None => Err(self.err(field, "missing")),
        }
    }
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

fn parse_frame(fi: usize, fv: &Value, label: &str, opts: SceneOptions) -> Result<SceneFrame> {
    let mut ctx = Ctx { label, frame: fi, token: None, camera: None };
    let o = fv.as_object().ok_or_else(|| ctx.err("frames", format!("expected an object, got {}", kind(fv))))?;
    let token = ctx.string("token", o.get("token"))?;
    ctx.token = Some(o["token"].as_str().unwrap_or_default());
    let scene_token = match o.get("scene_token") {
        None | Some(Value::Null) => None,
        Some(v) => Some(ctx.string("scene_token", Some(v))?),
    };
    let timestamp_us = match o.get("timestamp_us") {
        Some(Value::Number(n)) => match (n.as_i64(), n.as_f64()) {
            (Some(t), _) => t,
            (None, Some(x)) if x.is_finite() && x.fract() == 0.0 && x.abs() < 9.0e18 => x as i64,
            _ => return Err(ctx.err("timestamp_us", format!("{n} is not an integer number of microseconds"))),
        },
        Some(v) => return Err(ctx.err("timestamp_us", format!("expected an integer, got {}", kind(v)))),
        None if !opts.require_cameras => 0,
        None => return Err(ctx.err("timestamp_us", "missing")),
    };
    let command = match o.get("command") {
        Some(Value::String(s)) => Command::parse(s).ok_or_else(|| {
            ctx.err("command", format!("unknown command '{s}' (expected \"straight\", \"left\" or \"right\")"))
        })?,
        Some(v) => return Err(ctx.err("command", format!("expected a string, got {}", kind(v)))),
        None => return Err(ctx.err("command", "missing")),
    };
    let can_bus = match o.get("can_bus") {
        None if !opts.require_cameras => [0f64; 18],
        v => {
            let v = ctx.vec("can_bus", v, 18)?;
            let mut a = [0f64; 18];
            a.copy_from_slice(&v);
            a
        }
    };
    let cameras = match o.get("cameras") {
        None | Some(Value::Null) if !opts.require_cameras => Vec::new(),
        v => parse_cameras(&mut ctx, v)?,
    };
    let gt = match o.get("gt") {
        None | Some(Value::Null) => None,
        Some(v @ Value::Object(_)) => Some(v.clone()),
        Some(v) => return Err(ctx.err("gt", format!("expected an object, got {}", kind(v)))),
    };
    Ok(SceneFrame { token, scene_token, timestamp_us, command, can_bus, cameras, gt })
}

fn parse_cameras(ctx: &mut Ctx<'_>, v: Option<&Value>) -> Result<Vec<Camera>> {
    let v = v.ok_or_else(|| ctx.err("cameras", "missing (6 cameras expected)"))?;
    let arr =
        v.as_array().ok_or_else(|| ctx.err("cameras", format!("expected an array of 6 cameras, got {}", kind(v))))?;
    let mut slots: [Option<Camera>; 6] = Default::default();
    for (ci, cv) in arr.iter().enumerate() {
        ctx.camera = Some(format!("#{ci}"));
        let co = cv.as_object().ok_or_else(|| ctx.err("cameras", format!("expected an object, got {}", kind(cv))))?;
        let name = ctx.string("name", co.get("name"))?;
        let slot = CAMERA_NAMES.iter().position(|n| *n == name).ok_or_else(|| {
            ctx.err("name", format!("unknown camera '{name}' (expected one of {})", CAMERA_NAMES.join(", ")))
        })?;
        ctx.camera = Some(name.clone());
        if slots[slot].is_some() {
            return Err(ctx.err("name", "camera listed twice"));
        }
        let image = PathBuf::from(ctx.string("image", co.get("image"))?);
        let intrinsic = ctx.mat3("intrinsic", co.get("intrinsic"))?;
        let rot = ctx.mat3("sensor2lidar_rotation", co.get("sensor2lidar_rotation"))?;
        let t = ctx.vec("sensor2lidar_translation", co.get("sensor2lidar_translation"), 3)?;
        if inverse3(&rot).is_none() {
            return Err(ctx.err("sensor2lidar_rotation", "matrix is singular"));
        }
        if intrinsic[0][0] == 0.0 || intrinsic[1][1] == 0.0 {
            return Err(ctx.err("intrinsic", "focal length is zero"));
        }
        slots[slot] = Some(Camera {
            name,
            image,
            intrinsic,
            sensor2lidar_rotation: rot,
            sensor2lidar_translation: [t[0], t[1], t[2]],
        });
    }
    ctx.camera = None;
    let missing: Vec<&str> = CAMERA_NAMES.iter().zip(&slots).filter(|(_, s)| s.is_none()).map(|(n, _)| *n).collect();
    if !missing.is_empty() {
        return Err(ctx.err(
            "cameras",
            format!(
                "{} cameras given, 6 required ({}); missing: {}",
                arr.len(),
                CAMERA_NAMES.join(", "),
                missing.join(", ")
            ),
        ));
    }
    Ok(slots.into_iter().map(|s| s.expect("checked above")).collect())
}

fn na3(m: &Mat3) -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| m[i][j])
}

fn na4(m: &Mat4) -> Matrix4<f64> {
    Matrix4::from_fn(|i, j| m[i][j])
}

fn rows4(m: &Matrix4<f64>) -> Mat4 {
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

/// Inverse of a 3×3 matrix; `None` if it is singular relative to its scale
/// (|det| ≤ 1e-12·max|m|³), so that a degenerate calibration is an error, not a huge inverse.
pub fn inverse3(m: &Mat3) -> Option<Mat3> {
    let a = na3(m);
    let scale = a.amax();
    let det = a.determinant();
    if !det.is_finite() || scale == 0.0 || det.abs() <= 1e-12 * scale * scale * scale {
        return None;
    }
    let inv = a.try_inverse()?;
    Some(std::array::from_fn(|i| std::array::from_fn(|j| inv[(i, j)])))
}

/// lidar2cam = [[R⁻¹, −R⁻¹·t], [0 0 0 1]] from sensor2lidar (R, t); `None` if R is singular.
pub fn lidar2cam(rot: &Mat3, t: &[f64; 3]) -> Option<Mat4> {
    let r = na3(&inverse3(rot)?);
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&-(r * Vector3::from(*t)));
    Some(rows4(&m))
}

/// 4×4 matrix product a·b.
pub fn matmul4(a: &Mat4, b: &Mat4) -> Mat4 {
    rows4(&(na4(a) * na4(b)))
}

/// S·K4·lidar2cam with K4 = identity with `k` in the top-left and S = diag(sx, sy, 1, 1).
pub fn compose_lidar2img(k: &Mat3, lidar2cam: &Mat4, sx: f64, sy: f64) -> Mat4 {
    let mut k4 = Matrix4::identity();
    k4.fixed_view_mut::<3, 3>(0, 0).copy_from(&na3(k));
    let s = Matrix4::from_diagonal(&Vector4::new(sx, sy, 1.0, 1.0));
    rows4(&(s * k4 * na4(lidar2cam)))
}

/// Flatten row-major (the layout of `engine::Frame::lidar2img`).
pub fn flatten4(m: &Mat4) -> [f64; 16] {
    let mut f = [0f64; 16];
    for i in 0..4 {
        f[i * 4..i * 4 + 4].copy_from_slice(&m[i]);
    }
    f
}

/// Project a LiDAR-frame point: `Some((u, v, depth))` if the depth is positive.
pub fn project(l2i: &Mat4, p: [f64; 3]) -> Option<(f64, f64, f64)> {
    let h = na4(l2i) * Vector4::new(p[0], p[1], p[2], 1.0);
    let d = h[2];
    if !(d > 1e-6) {
        return None;
    }
    Some((h[0] / d, h[1] / d, d))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The warning is one sentence with single spaces (its source string spans lines).
    #[test]
    fn can_bus_warning_reads_as_one_sentence() {
        let mut cb = [0f64; 18];
        cb[3..7].copy_from_slice(&[0.9, 0.1, 0.2, 0.3]);
        let w = can_bus_rotation_warning("frame 2", &cb).unwrap();
        assert!(!w.contains("  ") && !w.contains('\n'), "{w:?}");
        assert!(w.starts_with("frame 2: can_bus[3..7] = [0.9, 0.1, 0.2, 0.3] is not [w, w, w, w]"), "{w}");
        cb[3..7].copy_from_slice(&[0.5; 4]);
        assert_eq!(can_bus_rotation_warning("frame 2", &cb), None);
    }
}
