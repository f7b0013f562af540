//! The inputs of the metric: the `gt` object of a `scene.json` frame (io.md §4) and `PRED.json`
//! (io.md §5), read strictly. Every error names the file, the frame token (or the prediction
//! token) and the field, e.g. `scene.json: frame "f3" (index 2): gt.gt_attr_labels[4]: expected
//! 34 numbers, got 33`.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_json::{Map, Value};

use super::EvalError;

/// Future steps of every trajectory (6 × 0.5 s).
pub const STEPS: usize = 6;
/// Length of one `gt_attr_labels` row.
pub const ATTR_LEN: usize = 34;
/// Length of one `gt_bboxes_3d` row.
pub const BOX_LEN: usize = 9;

/// The navigation command, as the scene parser defines it (one type for the whole crate).
pub use crate::io::scene::Command;

/// A 0/1 flag as exporters write it: a number (0, 1, 0.0, 1.0) or a JSON bool.
#[derive(Clone, Copy, Debug, Deserialize)]
#[serde(untagged)]
pub enum Flag {
    Bool(bool),
    Num(f64),
}

impl Flag {
    fn to_bool(self) -> Option<bool> {
        match self {
            Flag::Bool(b) => Some(b),
            Flag::Num(v) if v == 1.0 => Some(true),
            Flag::Num(v) if v == 0.0 => Some(false),
            Flag::Num(_) => None,
        }
    }
}

/// The `gt` object as it appears in the JSON (io.md §4), before the shape checks.
#[derive(Clone, Debug, Deserialize)]
pub struct GtJson {
    /// [6][2] per-step offsets of the ego (not positions), current LiDAR frame.
    pub ego_fut_trajs: Vec<Vec<f64>>,
    /// [6] 1 where the step is real.
    pub ego_fut_masks: Vec<Flag>,
    /// Whether the sample counts; absent: all six masks are 1.
    #[serde(default)]
    pub fut_valid_flag: Option<Flag>,
    /// [N][9]: x, y, z, w, l, h, yaw (box convention), vx, vy.
    pub gt_bboxes_3d: Vec<Vec<f64>>,
    /// [N][34]: [0:12] future offsets, [12:18] future masks, [27] category, [28:34] yaw deltas.
    pub gt_attr_labels: Vec<Vec<f64>>,
}

/// One GT agent, with only what the metric reads (box columns 0, 1, 3, 4, 6; attribute slots
/// 0–17, 27, 28–33).
#[derive(Clone, Debug, PartialEq)]
pub struct Agent {
    pub x: f64,
    pub y: f64,
    /// Box width, `gt_bboxes_3d[:, 3]`.
    pub w: f64,
    /// Box length, `gt_bboxes_3d[:, 4]`.
    pub l: f64,
    /// Box yaw in the box convention (`gt_bboxes_3d[:, 6]`).
    pub yaw: f64,
    pub fut_offsets: [[f64; 2]; STEPS],
    pub fut_masks: [bool; STEPS],
    /// nuScenes category index (`gt_attr_labels[:, 27]`).
    pub category: i64,
    pub fut_yaw_deltas: [f64; STEPS],
}

/// The checked ground truth of one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameGt {
    pub ego_fut_trajs: [[f64; 2]; STEPS],
    pub ego_fut_masks: [bool; STEPS],
    /// Resolved `fut_valid_flag` (default: all masks 1).
    pub fut_valid: bool,
    pub agents: Vec<Agent>,
}

impl FrameGt {
    /// GT positions: the cumulative sum of the per-step offsets.
    pub fn ego_positions(&self) -> [[f64; 2]; STEPS] {
        let mut out = [[0.0; 2]; STEPS];
        let (mut x, mut y) = (0.0f64, 0.0f64);
        for t in 0..STEPS {
            x += self.ego_fut_trajs[t][0];
            y += self.ego_fut_trajs[t][1];
            out[t] = [x, y];
        }
        out
    }
}

/// One frame of a scene as the metric needs it.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalFrame {
    pub token: String,
    pub command: Command,
    pub gt: FrameGt,
}

/// A loaded scene file.
#[derive(Clone, Debug)]
pub struct Scene {
    pub path: PathBuf,
    pub frames: Vec<EvalFrame>,
}

/// Predictions, in file order, with a token index.
#[derive(Clone, Debug, Default)]
pub struct Predictions {
    pub path: PathBuf,
    pub order: Vec<String>,
    pub by_token: HashMap<String, [[f64; 2]; STEPS]>,
}

fn err(file: &Path, msg: impl Into<String>) -> EvalError {
    EvalError::Input { file: file.to_path_buf(), msg: msg.into() }
}

/// The path (`a.b[3][1]`) and token of the first non-finite marker in `v`.
fn find_nonfinite(v: &Value, path: &str) -> Option<(String, String)> {
    match v {
        Value::String(s) => crate::io::json_non_finite::marked(s).map(|t| (path.to_string(), t.to_string())),
        Value::Array(a) => a.iter().enumerate().find_map(|(i, x)| find_nonfinite(x, &format!("{path}[{i}]"))),
        Value::Object(o) => o.iter().find_map(|(k, x)| {
            let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
            find_nonfinite(x, &p)
        }),
        _ => None,
    }
}

/// Reads a JSON file. A bare NaN/Infinity is reported with the path of the field holding it,
/// which `describe` turns into a message (it knows how to name frames).
fn read_json_with(file: &Path, describe: &dyn Fn(&Value, &str, &str) -> String) -> Result<Value, EvalError> {
    let text = std::fs::read_to_string(file).map_err(|e| EvalError::Io { file: file.to_path_buf(), source: e })?;
    match serde_json::from_str(&text) {
        Ok(v) => Ok(v),
        Err(e) => {
            if let Some(fixed) = crate::io::json_non_finite::mark_tokens(&text) {
                if let Ok(v) = serde_json::from_str::<Value>(&fixed) {
                    if let Some((path, tok)) = find_nonfinite(&v, "") {
                        return Err(err(file, describe(&v, &path, &tok)));
                    }
                }
            }
            Err(err(file, format!("malformed JSON at line {} column {}: {e}", e.line(), e.column())))
        }
    }
}

fn finite(v: f64, what: &dyn Fn() -> String) -> Result<f64, String> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{}: non-finite number {v}", what()))
    }
}

fn field<T: serde::de::DeserializeOwned>(obj: &Map<String, Value>, name: &str, ctx: &str) -> Result<T, String> {
    let v = obj.get(name).ok_or_else(|| format!("{ctx}.{name}: missing"))?;
    serde_json::from_value(v.clone()).map_err(|e| format!("{ctx}.{name}: {e}"))
}

fn traj6(rows: &[Vec<f64>], name: &str) -> Result<[[f64; 2]; STEPS], String> {
    if rows.len() != STEPS {
        return Err(format!("{name}: expected {STEPS} steps, got {}", rows.len()));
    }
    let mut out = [[0.0; 2]; STEPS];
    for (t, r) in rows.iter().enumerate() {
        if r.len() != 2 {
            return Err(format!("{name}[{t}]: expected 2 numbers [x, y], got {}", r.len()));
        }
        for k in 0..2 {
            out[t][k] = finite(r[k], &|| format!("{name}[{t}][{k}]"))?;
        }
    }
    Ok(out)
}

impl GtJson {
    /// Parses the `gt` object field by field, so that a type error names the field.
    pub fn from_value(v: &Value) -> Result<GtJson, String> {
        let obj = v.as_object().ok_or_else(|| "gt: expected an object".to_string())?;
        Ok(GtJson {
            ego_fut_trajs: field(obj, "ego_fut_trajs", "gt")?,
            ego_fut_masks: field(obj, "ego_fut_masks", "gt")?,
            fut_valid_flag: match obj.get("fut_valid_flag") {
                None | Some(Value::Null) => None,
                Some(_) => Some(field(obj, "fut_valid_flag", "gt")?),
            },
            gt_bboxes_3d: field(obj, "gt_bboxes_3d", "gt")?,
            gt_attr_labels: field(obj, "gt_attr_labels", "gt")?,
        })
    }

    /// Shape and value checks; returns the typed ground truth.
    pub fn check(&self) -> Result<FrameGt, String> {
        let ego_fut_trajs = traj6(&self.ego_fut_trajs, "gt.ego_fut_trajs")?;
        if self.ego_fut_masks.len() != STEPS {
            return Err(format!("gt.ego_fut_masks: expected {STEPS} values, got {}", self.ego_fut_masks.len()));
        }
        let mut ego_fut_masks = [false; STEPS];
        for (t, m) in self.ego_fut_masks.iter().enumerate() {
            ego_fut_masks[t] =
                m.to_bool().ok_or_else(|| format!("gt.ego_fut_masks[{t}]: expected 0 or 1, got {m:?}"))?;
        }
        let fut_valid = match self.fut_valid_flag {
            None => ego_fut_masks.iter().all(|&m| m),
            Some(f) => f.to_bool().ok_or_else(|| format!("gt.fut_valid_flag: expected a bool (or 0/1), got {f:?}"))?,
        };
        if self.gt_bboxes_3d.len() != self.gt_attr_labels.len() {
            return Err(format!(
                "gt.gt_bboxes_3d has {} agents but gt.gt_attr_labels has {}",
                self.gt_bboxes_3d.len(),
                self.gt_attr_labels.len()
            ));
        }
        let mut agents = Vec::with_capacity(self.gt_bboxes_3d.len());
        for (i, (b, a)) in self.gt_bboxes_3d.iter().zip(&self.gt_attr_labels).enumerate() {
            if b.len() != BOX_LEN {
                return Err(format!("gt.gt_bboxes_3d[{i}]: expected {BOX_LEN} numbers, got {}", b.len()));
            }
            if a.len() != ATTR_LEN {
                return Err(format!("gt.gt_attr_labels[{i}]: expected {ATTR_LEN} numbers, got {}", a.len()));
            }
            for (k, &v) in b.iter().enumerate() {
                finite(v, &|| format!("gt.gt_bboxes_3d[{i}][{k}]"))?;
            }
            for (k, &v) in a.iter().enumerate() {
                finite(v, &|| format!("gt.gt_attr_labels[{i}][{k}]"))?;
            }
            let mut fut_offsets = [[0.0; 2]; STEPS];
            let mut fut_masks = [false; STEPS];
            let mut fut_yaw_deltas = [0.0; STEPS];
            for t in 0..STEPS {
                fut_offsets[t] = [a[2 * t], a[2 * t + 1]];
                let m = a[12 + t];
                fut_masks[t] = if m == 1.0 {
                    true
                } else if m == 0.0 {
                    false
                } else {
                    return Err(format!(
                        "gt.gt_attr_labels[{i}][{}] (future mask, step {t}): expected 0 or 1, got {m}",
                        12 + t
                    ));
                };
                fut_yaw_deltas[t] = a[28 + t];
            }
            let c = a[27];
            if c.fract() != 0.0 || c.abs() > 1e9 {
                return Err(format!("gt.gt_attr_labels[{i}][27] (category index): expected an integer, got {c}"));
            }
            if b[3] < 0.0 || b[4] < 0.0 {
                return Err(format!("gt.gt_bboxes_3d[{i}]: negative box size (w = {}, l = {})", b[3], b[4]));
            }
            agents.push(Agent {
                x: b[0],
                y: b[1],
                w: b[3],
                l: b[4],
                yaw: b[6],
                fut_offsets,
                fut_masks,
                category: c as i64,
                fut_yaw_deltas,
            });
        }
        Ok(FrameGt { ego_fut_trajs, ego_fut_masks, fut_valid, agents })
    }
}

/// `DIR` → `DIR/scene.json`; a path to a file is taken as is.
pub fn scene_file(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join("scene.json")
    } else {
        path.to_path_buf()
    }
}

/// Reads the frames of a scene for the metric: `token`, `command` and `gt` of every frame (other
/// fields are not read). Every frame must carry a `gt`.
pub fn load_scene(path: &Path) -> Result<Scene, EvalError> {
    let file = scene_file(path);
    let describe = |v: &Value, path: &str, tok: &str| -> String {
        // path = "frames[i].gt.…": name the frame by its token
        if let Some(rest) = path.strip_prefix("frames[") {
            if let Some((idx, field)) = rest.split_once(']') {
                if let Ok(i) = idx.parse::<usize>() {
                    let token = v["frames"][i]["token"].as_str().unwrap_or("?");
                    return format!(
                        "frame {token:?} (index {i}): {}: non-finite number {tok}",
                        field.trim_start_matches('.')
                    );
                }
            }
        }
        format!("{path}: non-finite number {tok}")
    };
    let doc = read_json_with(&file, &describe)?;
    let obj = doc.as_object().ok_or_else(|| err(&file, "expected a JSON object with `frames`"))?;
    if let Some(v) = obj.get("version") {
        if v.as_u64() != Some(1) {
            return Err(err(&file, format!("version: expected 1, got {v}")));
        }
    }
    let frames = obj
        .get("frames")
        .ok_or_else(|| err(&file, "frames: missing"))?
        .as_array()
        .ok_or_else(|| err(&file, "frames: expected an array"))?;
    let mut out = Vec::with_capacity(frames.len());
    for (i, fr) in frames.iter().enumerate() {
        let fo = fr.as_object().ok_or_else(|| err(&file, format!("frames[{i}]: expected an object")))?;
        let token = match fo.get("token") {
            Some(Value::String(s)) => s.clone(),
            Some(v) => return Err(err(&file, format!("frames[{i}].token: expected a string, got {v}"))),
            None => return Err(err(&file, format!("frames[{i}].token: missing"))),
        };
        let at = |msg: String| err(&file, format!("frame {token:?} (index {i}): {msg}"));
        let command = match fo.get("command") {
            Some(Value::String(s)) => Command::parse(s)
                .ok_or_else(|| at(format!("command: expected \"straight\", \"left\" or \"right\", got {s:?}")))?,
            Some(v) => return Err(at(format!("command: expected a string, got {v}"))),
            None => return Err(at("command: missing".into())),
        };
        let gt = match fo.get("gt") {
            Some(Value::Null) | None => {
                return Err(at("gt: missing (the metric needs the ground truth of every frame)".into()))
            }
            Some(v) => GtJson::from_value(v).and_then(|g| g.check()).map_err(at)?,
        };
        out.push(EvalFrame { token, command, gt });
    }
    Ok(Scene { path: file, frames: out })
}

/// Reads `PRED.json`: `{ "predictions": { "<token>": [[x, y] × 6], … } }` (positions, metres).
pub fn load_predictions(path: &Path) -> Result<Predictions, EvalError> {
    let describe = |_: &Value, path: &str, tok: &str| -> String {
        match path.strip_prefix("predictions.") {
            Some(rest) => {
                let (t, idx) = rest.split_once('[').map(|(a, b)| (a, format!("[{b}"))).unwrap_or((rest, String::new()));
                format!("predictions[{t:?}]{idx}: non-finite number {tok}")
            }
            None => format!("{path}: non-finite number {tok}"),
        }
    };
    let doc = read_json_with(path, &describe)?;
    let preds = doc
        .as_object()
        .and_then(|o| o.get("predictions"))
        .ok_or_else(|| err(path, "predictions: missing (expected {\"predictions\": {\"<token>\": [[x, y] x 6]}})"))?
        .as_object()
        .ok_or_else(|| err(path, "predictions: expected an object mapping frame tokens to trajectories"))?;
    let mut out = Predictions { path: path.to_path_buf(), ..Default::default() };
    for (tok, v) in preds {
        let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone())
            .map_err(|e| err(path, format!("predictions[{tok:?}]: expected [[x, y] x 6]: {e}")))?;
        let traj = traj6(&rows, &format!("predictions[{tok:?}]")).map_err(|m| err(path, m))?;
        out.order.push(tok.clone());
        out.by_token.insert(tok.clone(), traj);
    }
    Ok(out)
}

/// Frames of all scenes in order; a token that appears twice is an error.
pub fn collect_frames(scenes: &[Scene]) -> Result<Vec<(&Scene, &EvalFrame)>, EvalError> {
    let mut seen: BTreeMap<&str, &Path> = BTreeMap::new();
    let mut out = Vec::new();
    for s in scenes {
        for f in &s.frames {
            if let Some(prev) = seen.insert(&f.token, &s.path) {
                return Err(err(
                    &s.path,
                    format!("frame {:?}: token appears twice (also in {})", f.token, prev.display()),
                ));
            }
            out.push((s, f));
        }
    }
    Ok(out)
}
