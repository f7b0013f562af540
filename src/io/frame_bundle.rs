//! Frame bundles (io.md §2) and output bundles (io.md §3), both safetensors.
//!
//! A frame bundle holds `img` F32 [6, 3, 384, 640], `lidar2img` F32 or F64 [6, 4, 4], `can_bus`
//! F32 or F64 [18] (absolute) and `command` F32 [3], with the optional metadata `scene_token`;
//! other tensors are ignored. An output bundle is written to a temporary name and renamed into
//! place, so a reader never sees half a file.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::engine::{Frame, Outputs, IMG_SHAPE};
use crate::error::{Error, Result};
use crate::weights::{encode_f32, write_safetensors, Dtype, WeightView, Weights};

fn bad(path: &Path, msg: String) -> Error {
    Error::InvalidInput(format!("frame bundle {}: {msg}", path.display()))
}

/// A container error of a bundle: the loader's message, with bundle advice instead of weights advice.
fn bad_container(path: &Path, e: crate::weights::WeightsError) -> Error {
    bad(path, format!("{}; re-export the bundle (format: io.md §2)", e.container_message()))
}

fn floats(path: &Path, v: &WeightView<'_>, shape: &[usize], allow_f64: bool) -> Result<Vec<f64>> {
    if v.shape != shape {
        return Err(bad(path, format!("tensor '{}' has shape {:?}, expected {shape:?}", v.name, v.shape)));
    }
    match v.dtype {
        Dtype::F32 => Ok(v.data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f64).collect()),
        Dtype::F64 if allow_f64 => Ok(v
            .data
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect()),
        d => Err(bad(
            path,
            format!("tensor '{}' has dtype {d}, expected F32{}", v.name, if allow_f64 { " or F64" } else { "" }),
        )),
    }
}

/// Read one frame bundle: shapes and dtypes, then the checks of [`crate::engine::validate`]
/// (finite values, a one-hot command); every error names the file.
pub fn read_frame_bundle(path: &Path) -> Result<Frame> {
    let w = Weights::open_unchecked(path).map_err(|e| bad_container(path, e))?;
    frame_from_bundle(path, &w)
}

/// [`read_frame_bundle`] on the bytes of a bundle already in memory; `label` names it in errors.
pub fn parse_frame_bundle(label: &Path, bytes: Vec<u8>) -> Result<Frame> {
    let w = Weights::from_bytes_unchecked(label, bytes).map_err(|e| bad_container(label, e))?;
    frame_from_bundle(label, &w)
}

fn frame_from_bundle(path: &Path, w: &Weights) -> Result<Frame> {
    let get = |name: &str| w.get(name).map_err(|_| bad(path, format!("tensor '{name}' is missing")));
    // The small tensors first: a damaged bundle is reported without touching the 17.7 MB image.
    let l2i = floats(path, &get("lidar2img")?, &[6, 4, 4], true)?;
    let cb = floats(path, &get("can_bus")?, &[18], true)?;
    let cmd = floats(path, &get("command")?, &[3], false)?;
    let img_v = get("img")?;
    if img_v.shape != IMG_SHAPE || img_v.dtype != Dtype::F32 {
        return Err(bad(
            path,
            format!("tensor 'img' is {} {:?}, expected F32 {IMG_SHAPE:?}", img_v.dtype, img_v.shape),
        ));
    }
    let img = img_v.to_f32().into_owned();
    let mut lidar2img = [[0f64; 16]; 6];
    for (c, m) in lidar2img.iter_mut().enumerate() {
        m.copy_from_slice(&l2i[c * 16..(c + 1) * 16]);
    }
    let mut can_bus = [0f64; 18];
    can_bus.copy_from_slice(&cb);
    let command = [cmd[0] as f32, cmd[1] as f32, cmd[2] as f32];
    let scene_token = w.metadata().get("scene_token").cloned();
    let frame = Frame { img, lidar2img, can_bus, command, scene_token };
    // The same checks as Session::run, here so that the error names the file.
    match crate::engine::validate(&frame) {
        Ok(_) => Ok(frame),
        Err(Error::InvalidInput(m)) => Err(bad(path, m)),
        Err(e) => Err(e),
    }
}

/// Write a frame bundle (F64 lidar2img and can_bus), e.g. for tests and tools.
pub fn write_frame_bundle(path: &Path, frame: &Frame) -> Result<()> {
    let l2i: Vec<u8> = frame.lidar2img.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    let cb: Vec<u8> = frame.can_bus.iter().flat_map(|v| v.to_le_bytes()).collect();
    let img = encode_f32(&frame.img);
    let cmd = encode_f32(&frame.command);
    let tensors: Vec<(&str, &[usize], Dtype, &[u8])> = vec![
        ("img", &IMG_SHAPE[..], Dtype::F32, &img),
        ("lidar2img", &[6, 4, 4], Dtype::F64, &l2i),
        ("can_bus", &[18], Dtype::F64, &cb),
        ("command", &[3], Dtype::F32, &cmd),
    ];
    let meta = frame.scene_token.as_ref().map(|t| HashMap::from([("scene_token".to_string(), t.clone())]));
    write_safetensors(path, &tensors, meta)?;
    Ok(())
}

/// `DIR/<input stem>.out.safetensors` (io.md §5).
pub fn output_path(out_dir: &Path, input: &Path) -> PathBuf {
    let stem = input.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "frame".into());
    out_dir.join(format!("{stem}.out.safetensors"))
}

/// Write the output bundle of io.md §3 (plus requested dumps under their names).
pub fn write_output_bundle(path: &Path, out: &Outputs) -> Result<()> {
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = vec![
        ("trajectory".into(), vec![6, 2], encode_f32(&out.trajectory)),
        ("trajectories".into(), vec![3, 6, 2], encode_f32(&out.trajectories)),
        ("bev".into(), vec![10_000, 256], encode_f32(&out.bev)),
        ("scene_tokens".into(), vec![16, 256], encode_f32(&out.scene_tokens)),
        ("token_attention".into(), vec![16, 10_000], encode_f32(&out.token_attention)),
    ];
    if let Some(f) = &out.future_bev {
        owned.push(("future_bev".into(), vec![10_000, 256], encode_f32(f)));
    }
    let mut names: Vec<&String> = out.dumps.keys().collect();
    names.sort();
    for n in names {
        if owned.iter().any(|(o, _, _)| o == n) {
            continue;
        }
        let (shape, v) = &out.dumps[n];
        owned.push((n.clone(), shape.clone(), encode_f32(v)));
    }
    for (n, s, b) in &owned {
        if s.iter().product::<usize>() * 4 != b.len() {
            return Err(Error::Graph(format!("output '{n}': {} bytes for shape {s:?}", b.len())));
        }
    }
    let tensors: Vec<(&str, &[usize], Dtype, &[u8])> =
        owned.iter().map(|(n, s, b)| (n.as_str(), s.as_slice(), Dtype::F32, b.as_slice())).collect();
    write_safetensors(path, &tensors, None)?;
    Ok(())
}
