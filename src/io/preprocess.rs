//! Camera image pre-processing (bev-encoder.md §1.1 steps 3–7), the CPU reference, for any input
//! size, and the assembly of a model [`Frame`] from a scene directory frame.
//!
//! Per camera, for a decoded 8-bit image of W×H pixels:
//!
//! 1. **Channels.** The original reads BGR (OpenCV) and converts to RGB before normalising, so the
//!    model's channel 0 is R. [`decode_image`] decodes to RGB, which is already that order; a BGR
//!    buffer can be passed with [`ChannelOrder::Bgr`].
//! 2. **Normalise before resizing**, per channel, in RGB order:
//!    `out = (in − mean_c) · (1 / std_c)` with mean = (123.675, 116.28, 103.53) and std =
//!    (58.395, 57.12, 57.375) taken as **float32** constants (as the transform stores them), the
//!    arithmetic done in f64 (`imnormalize` promotes to float64) and rounded once to f32.
//! 3. **Resize to 640×360** with OpenCV `INTER_LINEAR` (half-pixel centres, 2 taps, no
//!    antialiasing), separable: a horizontal pass into f32 row buffers, then a vertical pass, both
//!    in f32 like OpenCV's `HResizeLinear` / `VResizeLinear` for float images. For output column x:
//!    `scale = W / 640` (f64, computed as OpenCV does: `1 / (640 / W)`),
//!    `f = (float)((x + 0.5)·scale − 0.5)`, `x0 = floor(f)`, `fx = f − x0` (f32). Border rule
//!    (OpenCV `resize`, INTER_LINEAR): if `x0 < 0` then `x0 = 0, fx = 0`; if `x0 ≥ W − 1` then
//!    `x0 = W − 1, fx = 0`; the taps are `x0` and `min(x0 + 1, W − 1)` with weights `1 − fx` and
//!    `fx`. Rows work the same way with `H / 360`. For 1600×900 (scale 2.5) every tap is inside
//!    the image and the rule never triggers; it matters when upscaling (W < 640 or H < 360) and
//!    at the last column/row for some ratios.
//! 4. **Pad** the bottom with zeros (in normalised units) to 640×384.
//! 5. **HWC → CHW**: the result per camera is f32 [3, 384, 640]; a frame stacks the 6 cameras in
//!    [`CAMERA_NAMES`](super::scene::CAMERA_NAMES) order into [6, 3, 384, 640].

use image::RgbImage;

use super::scene::{flatten4, Camera, Mat4, Scene, SceneFrame, CAMERA_NAMES};
use crate::engine::Frame;
use crate::error::{Error, Result};

/// Resized content size and padded size of the model input.
pub const OUT_W: usize = 640;
pub const OUT_H: usize = 360;
pub const PAD_H: usize = 384;
/// Values of one camera in the model input: 3 × 384 × 640.
pub const CAMERA_LEN: usize = 3 * PAD_H * OUT_W;

/// Normalisation constants in RGB order, as float32 (bev-encoder.md §1.1 step 3).
pub const MEAN_RGB: [f32; 3] = [123.675, 116.28, 103.53];
pub const STD_RGB: [f32; 3] = [58.395, 57.12, 57.375];

/// Channel order of an interleaved 8-bit buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ChannelOrder {
    Rgb,
    Bgr,
}

/// One output coordinate of a linear resize: taps `i0`, `i1` with weights `w0`, `w1`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tap {
    pub i0: usize,
    pub i1: usize,
    pub w0: f32,
    pub w1: f32,
}

/// OpenCV INTER_LINEAR taps for resizing `src` samples to `dst` (rule in the module docs).
pub fn linear_taps(src: usize, dst: usize) -> Vec<Tap> {
    let inv_scale = dst as f64 / src as f64;
    let scale = 1.0 / inv_scale;
    (0..dst)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let mut s = f.floor();
            let mut fx = f - s;
            if s < 0.0 {
                s = 0.0;
                fx = 0.0;
            }
            if s >= (src - 1) as f32 {
                s = (src - 1) as f32;
                fx = 0.0;
            }
            let i0 = s as usize;
            Tap { i0, i1: (i0 + 1).min(src - 1), w0: 1.0 - fx, w1: fx }
        })
        .collect()
}

/// Step 2: normalised planar RGB f32 [3][h][w] from an interleaved 8-bit image.
pub fn normalize(pixels: &[u8], width: usize, height: usize, order: ChannelOrder) -> Vec<f32> {
    let n = width * height;
    let mut out = vec![0f32; 3 * n];
    let mean: [f64; 3] = MEAN_RGB.map(|m| m as f64);
    let inv_std: [f64; 3] = STD_RGB.map(|s| 1.0 / s as f64);
    // output channel c (R, G, B) reads input channel src_ch[c]
    let src_ch = match order {
        ChannelOrder::Rgb => [0usize, 1, 2],
        ChannelOrder::Bgr => [2usize, 1, 0],
    };
    for c in 0..3 {
        let plane = &mut out[c * n..(c + 1) * n];
        let sc = src_ch[c];
        for (p, o) in plane.iter_mut().enumerate() {
            *o = ((pixels[p * 3 + sc] as f64 - mean[c]) * inv_std[c]) as f32;
        }
    }
    out
}

/// Step 3 on one plane: INTER_LINEAR resize of `src` [h][w] to [dh][dw] (horizontal pass, then
/// vertical, in f32).
pub fn resize_plane(src: &[f32], w: usize, h: usize, dw: usize, dh: usize) -> Vec<f32> {
    let xt = linear_taps(w, dw);
    let yt = linear_taps(h, dh);
    // horizontal pass over the rows that the vertical pass needs
    let mut needed = vec![false; h];
    for t in &yt {
        needed[t.i0] = true;
        needed[t.i1] = true;
    }
    let mut rows: Vec<Option<Vec<f32>>> = vec![None; h];
    for (y, need) in needed.iter().enumerate() {
        if !*need {
            continue;
        }
        let s = &src[y * w..(y + 1) * w];
        rows[y] = Some(xt.iter().map(|t| s[t.i0] * t.w0 + s[t.i1] * t.w1).collect());
    }
    let mut out = vec![0f32; dw * dh];
    for (y, t) in yt.iter().enumerate() {
        let r0 = rows[t.i0].as_ref().expect("row computed");
        let r1 = rows[t.i1].as_ref().expect("row computed");
        for (x, o) in out[y * dw..(y + 1) * dw].iter_mut().enumerate() {
            *o = r0[x] * t.w0 + r1[x] * t.w1;
        }
    }
    out
}

/// Steps 2–5 for one camera: interleaved 8-bit W×H → f32 [3, 384, 640].
pub fn preprocess_pixels(pixels: &[u8], width: usize, height: usize, order: ChannelOrder) -> Result<Vec<f32>> {
    if width == 0 || height == 0 {
        return Err(Error::InvalidInput(format!("image is {width}×{height} pixels (must be non-empty)")));
    }
    if pixels.len() != width * height * 3 {
        return Err(Error::InvalidInput(format!(
            "image buffer has {} bytes, expected {width}×{height}×3 = {}",
            pixels.len(),
            width * height * 3
        )));
    }
    let norm = normalize(pixels, width, height, order);
    let n = width * height;
    let mut out = vec![0f32; CAMERA_LEN];
    for c in 0..3 {
        let r = resize_plane(&norm[c * n..(c + 1) * n], width, height, OUT_W, OUT_H);
        out[c * PAD_H * OUT_W..c * PAD_H * OUT_W + OUT_H * OUT_W].copy_from_slice(&r);
        // rows 360..384 stay 0 (the pad, in normalised units)
    }
    Ok(out)
}

/// Steps 2–5 for a decoded RGB image.
pub fn preprocess_rgb(img: &RgbImage) -> Result<Vec<f32>> {
    preprocess_pixels(img.as_raw(), img.width() as usize, img.height() as usize, ChannelOrder::Rgb)
}

pub use super::image_decode::decode_image;

/// A scene frame turned into model input, plus what the pictures need.
#[derive(Clone, Debug)]
pub struct LoadedFrame {
    pub frame: Frame,
    /// Original (W, H) of each camera image.
    pub image_sizes: [(u32, u32); 6],
    /// The decoded CAM_FRONT image and its lidar2img in original pixels (for `--png`).
    pub front_image: Option<RgbImage>,
    pub front_lidar2img_original: Mat4,
}

/// Decode and pre-process the 6 images of `scene.frames[index]`, build lidar2img for each image's
/// own size, and return the model [`Frame`]. Errors name the frame, the camera and the file.
///
/// The cameras are decoded and pre-processed on up to 6 threads (`available_parallelism`): six
/// decodes and pre-processings one after another would dominate a GPU frame (the times are in
/// docs/perf.md, "JPEG decoding"). The result does not depend on
/// the thread count (each camera writes its own slice; the same arithmetic), and an error is the
/// one of the first failing camera in camera order, as in a sequential loop.
pub fn load_frame(scene: &Scene, index: usize, keep_front: bool) -> Result<LoadedFrame> {
    let workers = std::thread::available_parallelism().map_or(1, |n| n.get()).min(6);
    load_frame_on(scene, index, keep_front, workers)
}

/// [`load_frame`] on `workers` threads (1: all on the calling thread).
pub fn load_frame_on(scene: &Scene, index: usize, keep_front: bool, workers: usize) -> Result<LoadedFrame> {
    let f: &SceneFrame = scene.frames.get(index).ok_or_else(|| {
        Error::InvalidArgument(format!("frame index {index} out of range ({} frames)", scene.frames.len()))
    })?;
    if f.cameras.len() != 6 {
        return Err(Error::InvalidInput(format!(
            "frame {index} (token '{}'): {} cameras, 6 required",
            f.token,
            f.cameras.len()
        )));
    }
    let mut img = vec![0f32; 6 * CAMERA_LEN];
    let mut results: Vec<Option<Result<CameraInput>>> = (0..6).map(|_| None).collect();
    {
        // Camera c goes to worker c % workers; worker 0 is the calling thread.
        let workers = workers.clamp(1, 6);
        let mut jobs: Vec<Vec<(usize, &mut [f32], &mut Option<Result<CameraInput>>)>> =
            (0..workers).map(|_| Vec::new()).collect();
        for (c, (out, slot)) in img.chunks_mut(CAMERA_LEN).zip(results.iter_mut()).enumerate() {
            jobs[c % workers].push((c, out, slot));
        }
        let run = |list: Vec<(usize, &mut [f32], &mut Option<Result<CameraInput>>)>| {
            for (c, out, slot) in list {
                *slot = Some(load_camera(scene, &f.cameras[c], c == 0, c == 0 && keep_front, out));
            }
        };
        let mut jobs = jobs.into_iter();
        let own = jobs.next().unwrap_or_default();
        let panicked = std::thread::scope(|s| {
            let handles: Vec<_> = jobs
                .map(|list| {
                    s.spawn(move || {
                        crate::error::fault::hit(crate::error::fault::Worker::Camera);
                        run(list)
                    })
                })
                .collect();
            run(own);
            // Every worker is joined (so the scope does not re-raise); a panic in a decoder is a bug,
            // reported as a typed error rather than unwinding into the caller.
            crate::error::join_all(handles)
        });
        if let Some(p) = panicked {
            return Err(Error::worker_panic(format!("frame {index} (token '{}') camera loader", f.token), p));
        }
    }
    // Same variant (a missing image stays an I/O error), with frame, token and camera in front.
    let ctx = |cam: &str, e: Error| e.context(format!("frame {index} (token '{}'), camera {cam}", f.token));
    let mut lidar2img = [[0f64; 16]; 6];
    let mut image_sizes = [(0u32, 0u32); 6];
    let mut front_image = None;
    let mut front_l2i = [[0f64; 4]; 4];
    for (c, (cam, r)) in f.cameras.iter().zip(results).enumerate() {
        debug_assert_eq!(cam.name, CAMERA_NAMES[c]);
        let ci = r.expect("every camera was loaded").map_err(|e| ctx(&cam.name, e))?;
        image_sizes[c] = ci.size;
        lidar2img[c] = ci.lidar2img;
        if c == 0 {
            front_l2i = ci.lidar2img_original.expect("built for CAM_FRONT");
            front_image = ci.image;
        }
    }
    let frame =
        Frame { img, lidar2img, can_bus: f.can_bus, command: f.command.one_hot(), scene_token: f.scene_token.clone() };
    Ok(LoadedFrame { frame, image_sizes, front_image, front_lidar2img_original: front_l2i })
}

/// What one camera contributes to a [`LoadedFrame`] besides its pixels.
struct CameraInput {
    size: (u32, u32),
    lidar2img: [f64; 16],
    /// lidar2img in the original image's pixels: CAM_FRONT only (for `--png`).
    lidar2img_original: Option<Mat4>,
    /// The decoded image, kept only where asked (CAM_FRONT for `--png`).
    image: Option<RgbImage>,
}

/// Decode, pre-process into `out` (one camera's [`CAMERA_LEN`] values) and build lidar2img for one
/// camera (`front`: also in original pixels). The error is the bare one: the caller adds frame and
/// camera.
fn load_camera(scene: &Scene, cam: &Camera, front: bool, keep_image: bool, out: &mut [f32]) -> Result<CameraInput> {
    let decoded = decode_image(&scene.image_path(cam))?;
    let (w, h) = decoded.dimensions();
    let pre = preprocess_rgb(&decoded)?;
    out.copy_from_slice(&pre);
    Ok(CameraInput {
        size: (w, h),
        lidar2img: flatten4(&cam.lidar2img(w, h)?),
        lidar2img_original: if front { Some(cam.lidar2img_original()?) } else { None },
        image: keep_image.then_some(decoded),
    })
}
