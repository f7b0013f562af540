//! Pictures of a frame's outputs, drawn with plotters (text in the bundled DejaVu Sans,
//! [`font`]), kept out of the engine core; PNG and GIF I/O through `image`:
//!
//! * [`attention_grid`] (`*.attention.png`): the 16 TokenLearner maps as a 4×4 grid of BEV tiles,
//!   each labelled with its token index and peak value, one shared colour bar, the ego marked.
//! * [`bev_plot`] (`*.bev.png`): the three planned modes [3][6][2] (cumulative positions, LiDAR
//!   frame) on metre axes (x right, y forward), the ±15 m × ±30 m BEV range outlined, the ego box
//!   (4.084 m × 1.85 m at the LiDAR origin), a legend naming right / left / straight and the
//!   ground truth (`gt` of the scene, when present), the selected mode thick and named in the
//!   title with the command, and optionally the attention summed over the 16 tokens underneath
//!   with its colour bar.
//! * [`camera_overlay`] (`*.front.png`): a camera image with the selected trajectory projected
//!   through lidar2img at the ground height z = [`GROUND_Z`] of the LiDAR frame; segments are
//!   clipped at a near plane in front of the camera.
//! * [`frame_figure`] (`*.frame.png`): the paper's figure, the six cameras with the plan in each
//!   and the BEV plot beside them, with a caption (token, command, timestamp, time per stage).
//! * [`write_gif`]: a scene's frame figures as one animated GIF; [`write_eval_charts`]: the
//!   open-loop metrics as bar charts and per-scene L2 curves.

pub mod attention;
pub mod bev;
pub mod camera;
pub mod charts;
pub mod font;
pub mod frame;
pub mod gif;

use std::path::{Path, PathBuf};

use image::RgbImage;
use plotters::prelude::*;

use crate::error::{Error, Result};
use crate::io::scene::{Command, Mat4, Scene};

pub use attention::{attention_grid, tile_origin, ATT_GAP, ATT_H, ATT_TILE_H, ATT_TILE_W, ATT_W};
pub use bev::{summed_attention, BevLayout, BEV_LAYOUT, EGO_LENGTH, EGO_WIDTH, PLOT_H, PLOT_W};
pub use camera::{camera_overlay, projected_plan};
pub use charts::write_eval_charts;
pub use font::font;
pub use frame::{frame_figure, CameraView, Caption, FRAME_H, FRAME_W};
pub use gif::{encode_gif, write_gif};

/// BEV grid (bev-encoder.md §10): 100 × 100 cells over x ∈ ±15 m (columns), y ∈ ±30 m (rows).
pub const BEV_H: usize = 100;
pub const BEV_W: usize = 100;
pub const NUM_TOKENS: usize = 16;
/// Ground height in the LIDAR_TOP frame used to lift the trajectory into 3-D (m).
pub const GROUND_Z: f64 = -1.8;

/// Mode names and colours, in command order: right, left, straight.
pub const MODE_NAMES: [&str; 3] = ["right", "left", "straight"];
pub const MODE_COLORS: [RGBColor; 3] = [RGBColor(255, 140, 0), RGBColor(40, 120, 230), RGBColor(40, 170, 70)];
/// The selected mode, in the BEV plot and in the cameras.
pub const SELECTED: RGBColor = RGBColor(230, 30, 190);
/// The ground-truth future.
pub const GT_COLOR: RGBColor = RGBColor(150, 0, 0);

/// The ground-truth ego future for a plot: cumulative positions (m, LiDAR frame) and validity.
#[derive(Clone, Debug, PartialEq)]
pub struct GtPlan {
    pub positions: [[f64; 2]; 6],
    pub masks: [bool; 6],
}

impl GtPlan {
    /// From a scene frame's `gt` object (io.md §4.4); `None` if absent or not readable (the
    /// plot then has no ground truth; `eval` reports what is wrong with it).
    pub fn from_scene_gt(gt: Option<&serde_json::Value>) -> Option<GtPlan> {
        let g = crate::eval::scene_gt::GtJson::from_value(gt?).ok()?.check().ok()?;
        Some(GtPlan { positions: g.ego_positions(), masks: g.ego_fut_masks })
    }
}

/// What the plots show of one frame's plan.
#[derive(Clone, Debug)]
pub struct PlanView<'a> {
    /// [3][6][2] cumulative positions (m), modes right, left, straight.
    pub trajectories: &'a [f32],
    pub selected: usize,
    /// The navigation command's name.
    pub command: &'a str,
    pub gt: Option<GtPlan>,
}

/// A drawing error as ours (it means a bug in the layout, not bad input).
fn plot_err<E: std::fmt::Display>(what: &'static str) -> impl Fn(E) -> Error {
    move |e| Error::InvalidInput(format!("drawing the {what}: {e}"))
}

fn check_modes(trajectories: &[f32], selected: usize) -> Result<()> {
    if trajectories.len() != 36 {
        return Err(Error::InvalidInput(format!(
            "trajectories has {} values, expected 36 ([3, 6, 2])",
            trajectories.len()
        )));
    }
    if selected >= 3 {
        return Err(Error::InvalidInput(format!("selected mode {selected} out of range 0..3")));
    }
    Ok(())
}

/// The BEV plot ([`PLOT_W`] × [`PLOT_H`]; plot area 384 × 768 px, 12 px per metre), with the
/// summed attention `underlay` ([10000]) when given.
pub fn bev_plot(plan: &PlanView, underlay: Option<&[f32]>) -> Result<RgbImage> {
    check_modes(plan.trajectories, plan.selected)?;
    font::ensure()?;
    let mut img = RgbImage::from_pixel(PLOT_W, PLOT_H, image::Rgb([255, 255, 255]));
    {
        let root = BitMapBackend::with_buffer(img.as_mut(), (PLOT_W, PLOT_H)).into_drawing_area();
        bev::draw_bev(&root, &BEV_LAYOUT, plan, underlay)?;
        root.present().map_err(plot_err("BEV plot"))?;
    }
    Ok(img)
}

/// Paths of the pictures of one frame.
#[derive(Clone, Debug)]
pub struct FramePngs {
    pub attention: PathBuf,
    pub bev: PathBuf,
    pub front: Option<PathBuf>,
    pub frame: PathBuf,
}

impl FramePngs {
    /// The paths `<stem>.{attention,bev,front,frame}.png` in `dir`.
    pub fn in_dir(dir: &Path, stem: &str) -> FramePngs {
        let p = |k: &str| dir.join(format!("{stem}.{k}.png"));
        FramePngs { attention: p("attention"), bev: p("bev"), front: Some(p("front")), frame: p("frame") }
    }

    pub fn all(&self) -> Vec<PathBuf> {
        let mut v = vec![self.attention.clone(), self.bev.clone()];
        v.extend(self.front.clone());
        v.push(self.frame.clone());
        v
    }
}

/// Encode `img` as PNG and write it atomically.
pub fn save(img: &RgbImage, path: &Path) -> Result<()> {
    let mut png = std::io::Cursor::new(Vec::new());
    img.write_to(&mut png, image::ImageFormat::Png)
        .map_err(|e| Error::InvalidInput(format!("encoding {}: {e}", path.display())))?;
    crate::io::atomic::write_atomic(path, png.get_ref())
        .map_err(|e| Error::io(format!("writing {}", path.display()), e))
}

/// One computed frame of a scene, as [`write_frame_pngs`] draws it.
pub struct FrameOutputs<'a> {
    pub token_attention: &'a [f32],
    pub trajectories: &'a [f32],
    pub selected: usize,
    /// GPU time per stage (ns), when profiled.
    pub stage_ns: &'a [(String, u64)],
    /// Wall times (ms) of loading the frame and running the model.
    pub load_ms: f64,
    pub run_ms: f64,
}

/// The six cameras of `scene.frames[index]`, decoded, with lidar2img in their own pixels.
pub fn scene_cameras(scene: &Scene, index: usize) -> Result<Vec<CameraView>> {
    let f = &scene.frames[index];
    f.cameras
        .iter()
        .map(|c| {
            let what = |e: Error| e.context(format!("frame {index} (token '{}'), camera {}", f.token, c.name));
            let image = crate::io::image_decode::decode_image(&scene.image_path(c)).map_err(what)?;
            let lidar2img: Mat4 = c.lidar2img_original().map_err(what)?;
            Ok(CameraView { name: c.name.clone(), image, lidar2img })
        })
        .collect()
}

/// Write the pictures of `scene.frames[index]` into `dir` as `<stem>.attention.png`,
/// `.bev.png` (with the attention underlay and the frame's `gt`), `.front.png` (CAM_FRONT at
/// its own size) and `.frame.png` (the frame figure).
pub fn write_frame_pngs(dir: &Path, stem: &str, scene: &Scene, index: usize, o: &FrameOutputs) -> Result<FramePngs> {
    check_modes(o.trajectories, o.selected)?;
    let sf = &scene.frames[index];
    let paths = FramePngs::in_dir(dir, stem);
    let command = Command::from_index(o.selected).unwrap_or(sf.command);
    let plan = PlanView {
        trajectories: o.trajectories,
        selected: o.selected,
        command: command.name(),
        gt: GtPlan::from_scene_gt(sf.gt.as_ref()),
    };
    save(&attention_grid(o.token_attention)?, &paths.attention)?;
    save(&bev_plot(&plan, Some(&summed_attention(o.token_attention)?))?, &paths.bev)?;
    let cameras = scene_cameras(scene, index)?;
    let traj = &o.trajectories[o.selected * 12..o.selected * 12 + 12];
    let front = match cameras.iter().find(|c| c.name == "CAM_FRONT") {
        Some(c) => {
            save(&camera_overlay(&c.image, &c.lidar2img, traj, GROUND_Z)?, paths.front.as_ref().expect("in_dir"))?;
            paths.front.clone()
        }
        None => None,
    };
    let mut timings = vec![("load".to_string(), o.load_ms), ("model".to_string(), o.run_ms)];
    timings.extend(o.stage_ns.iter().map(|(k, ns)| (format!("GPU {k}"), *ns as f64 / 1e6)));
    let t0 = scene.frames.first().map(|f| f.timestamp_us);
    let caption = Caption {
        token: sf.token.clone(),
        scene_token: sf.scene_token.clone(),
        index,
        count: scene.frames.len(),
        timestamp_us: (sf.timestamp_us != 0).then_some(sf.timestamp_us),
        since_start_s: t0.filter(|&t| t != 0).map(|t| (sf.timestamp_us - t) as f64 / 1e6),
        timings,
    };
    save(&frame_figure(&cameras, &plan, &caption)?, &paths.frame)?;
    Ok(FramePngs { front, ..paths })
}
