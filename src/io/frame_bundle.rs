//! Frame bundles (io.md §2) and output bundles (io.md §3), both safetensors.
//!
//! A frame bundle holds `img` F32 [6, 3, 384, 640], `lidar2img` F32 or F64 [6, 4, 4], `can_bus`
//! F32 or F64 [18] (absolute) and `command` F32 [3], with the optional metadata `scene_token`;
//! other tensors are ignored. An output bundle is written to a temporary name and renamed into
//! place, so a reader never sees half a file. Its metadata key [`OUTPUT_META_KEY`] holds a CRC-32
//! of its tensors and the frame's `history` and `k_cmd`, so that a resumed run
//! ([`crate::io::scene_run::RunOptions::resume`]) can tell a complete bundle from a damaged one
//! and continue the scene from its `bev`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::engine::{Frame, OutputSpec, Outputs, BEV, IMG_SHAPE, OUTPUTS, TRAJECTORIES, TRAJECTORY};
use crate::error::{Error, Result};
use crate::weights::{encode_f32, write_safetensors, Dtype, WeightView, Weights};

fn bad(path: &Path, msg: String) -> Error {
    Error::InvalidInput(format!("frame bundle {}: {msg}", path.display()))
}

/// A container error of a bundle: the loader's message, with bundle advice instead of weights advice.
fn bad_container(path: &Path, e: crate::weights::WeightsError) -> Error {
    let advice = match e {
        crate::weights::WeightsError::Io { .. } => "check the path",
        _ => "re-export the bundle (format: io.md §2)",
    };
    bad(path, format!("{}; {advice}", e.container_message()))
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

/// The `scene_token` metadata of a frame bundle, without reading its tensors.
pub fn frame_bundle_scene_token(path: &Path) -> Result<Option<String>> {
    let w = Weights::open_unchecked(path).map_err(|e| bad_container(path, e))?;
    Ok(w.metadata().get("scene_token").cloned())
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

/// The metadata key of an output bundle: a JSON object `{"crc32": "<8 hex digits>", "history":
/// bool, "k_cmd": n}` (one key, so the header's bytes do not depend on a hash map's order).
pub const OUTPUT_META_KEY: &str = "ssr_gpu";

/// CRC-32 over (name, little-endian bytes) of each tensor, in name order.
fn tensors_crc<'a>(mut tensors: Vec<(&'a str, &'a [u8])>) -> String {
    tensors.sort_by_key(|(n, _)| *n);
    let mut h = crc32fast::Hasher::new();
    for (n, b) in tensors {
        h.update(&(n.len() as u64).to_le_bytes());
        h.update(n.as_bytes());
        h.update(&(b.len() as u64).to_le_bytes());
        h.update(b);
    }
    format!("{:08x}", h.finalize())
}

/// An output bundle read back and verified ([`read_output_bundle`]).
#[derive(Clone, Debug)]
pub struct SavedOutputs {
    /// [6, 2] selected plan.
    pub trajectory: Vec<f32>,
    /// [3, 6, 2] all modes.
    pub trajectories: Vec<f32>,
    /// [10000, 256] the frame's B_t, what the next frame of the scene uses as its previous BEV.
    pub bev: Vec<f32>,
    pub history: bool,
    pub k_cmd: usize,
    /// The names of every tensor in the bundle, sorted.
    pub tensors: Vec<String>,
}

/// Read an output bundle in full and check it: the container, the CRC-32 of every tensor against
/// the one written with it, and the shapes of the io.md §3 tensors. An error says what is wrong
/// (missing, damaged, written without a checksum); the file is then to be computed again.
pub fn read_output_bundle(path: &Path) -> Result<SavedOutputs> {
    let bad = |m: String| Error::InvalidInput(format!("output bundle {}: {m}", path.display()));
    let w = Weights::open_unchecked(path).map_err(|e| bad(e.container_message()))?;
    let meta = w
        .metadata()
        .get(OUTPUT_META_KEY)
        .ok_or_else(|| bad(format!("no '{OUTPUT_META_KEY}' metadata (written by an older ssr-gpu?)")))?;
    let meta: serde_json::Value =
        serde_json::from_str(meta).map_err(|e| bad(format!("metadata '{OUTPUT_META_KEY}' is not JSON: {e}")))?;
    let (Some(crc), Some(history), Some(k_cmd)) =
        (meta["crc32"].as_str(), meta["history"].as_bool(), meta["k_cmd"].as_u64())
    else {
        return Err(bad(format!("metadata '{OUTPUT_META_KEY}' lacks crc32, history or k_cmd: {meta}")));
    };
    let mut tensors: Vec<String> = w.names().map(str::to_string).collect();
    tensors.sort();
    let mut views = Vec::with_capacity(tensors.len());
    for n in &tensors {
        views.push(w.get(n).map_err(|e| bad(e.to_string()))?);
    }
    let have = tensors_crc(views.iter().map(|v| (v.name, v.data)).collect());
    if have != crc {
        return Err(bad(format!("checksum mismatch (CRC-32 {have}, written {crc}): the file is damaged")));
    }
    let get = |spec: OutputSpec| -> Result<Vec<f32>> {
        let (name, shape) = (spec.name, spec.shape);
        let v = views.iter().find(|v| v.name == name).ok_or_else(|| bad(format!("tensor '{name}' is missing")))?;
        if v.shape != shape || v.dtype != Dtype::F32 {
            return Err(bad(format!("tensor '{name}' is {} {:?}, expected F32 {shape:?}", v.dtype, v.shape)));
        }
        Ok(v.to_f32().into_owned())
    };
    Ok(SavedOutputs {
        trajectory: get(TRAJECTORY)?,
        trajectories: get(TRAJECTORIES)?,
        bev: get(BEV)?,
        history,
        k_cmd: k_cmd as usize,
        tensors,
    })
}

/// The tensor names [`write_output_bundle`] writes for an engine with `future_bev` and `dumps`,
/// sorted (what a resumed run expects of a bundle it keeps).
pub fn output_tensor_names(future_bev: bool, dumps: &[String]) -> Vec<String> {
    let mut n: Vec<String> = OUTPUTS
        .iter()
        .filter(|s| s.bundle && (future_bev || !s.needs_future_bev))
        .map(|s| s.name.to_string())
        .collect();
    n.extend(dumps.iter().cloned());
    n.sort();
    n.dedup();
    n
}

/// Write the output bundle of io.md §3 (plus requested dumps under their names).
pub fn write_output_bundle(path: &Path, out: &Outputs) -> Result<()> {
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for spec in OUTPUTS.iter().filter(|s| s.bundle) {
        if let Some(v) = spec.field.and_then(|(get, _)| get(out)) {
            owned.push((spec.name.to_string(), spec.shape.to_vec(), encode_f32(v)));
        }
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
    let crc = tensors_crc(owned.iter().map(|(n, _, b)| (n.as_str(), b.as_slice())).collect());
    let meta = serde_json::json!({ "crc32": crc, "history": out.history, "k_cmd": out.k_cmd });
    write_safetensors(path, &tensors, Some(HashMap::from([(OUTPUT_META_KEY.to_string(), meta.to_string())])))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outputs() -> Outputs {
        let v = |n: usize, k: f32| (0..n).map(|i| (i as f32 * k).sin()).collect::<Vec<f32>>();
        Outputs {
            trajectory: v(12, 0.1),
            trajectories: v(36, 0.2),
            bev: v(10_000 * 256, 0.3),
            scene_tokens: v(16 * 256, 0.4),
            token_attention: v(16 * 10_000, 0.5),
            k_cmd: 1,
            history: true,
            ..Default::default()
        }
    }

    /// A bundle reads back as written; one flipped bit, a cut-off end or a bundle without the
    /// checksum (an older writer) is an error that says which.
    #[test]
    fn output_bundle_verifies_and_damage_is_detected() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.out.safetensors");
        let o = outputs();
        write_output_bundle(&p, &o).unwrap();
        let s = read_output_bundle(&p).unwrap();
        assert_eq!((s.trajectory, s.trajectories, s.history, s.k_cmd), (o.trajectory, o.trajectories, true, 1));
        assert!(s.bev == o.bev);
        assert_eq!(s.tensors, output_tensor_names(false, &[]));
        // Written twice: the same bytes (the header has no map-order dependence).
        let bytes = std::fs::read(&p).unwrap();
        write_output_bundle(&p, &outputs()).unwrap();
        assert!(std::fs::read(&p).unwrap() == bytes);

        let mut flipped = bytes.clone();
        let at = flipped.len() - 1000;
        flipped[at] ^= 1;
        std::fs::write(&p, &flipped).unwrap();
        let e = read_output_bundle(&p).unwrap_err().to_string();
        assert!(e.contains("checksum mismatch") && e.contains("a.out.safetensors"), "{e}");

        std::fs::write(&p, &bytes[..bytes.len() - 4]).unwrap();
        assert!(read_output_bundle(&p).is_err());

        let plain: Vec<(&str, &[usize], Dtype, &[u8])> = vec![("trajectory", &[6, 2], Dtype::F32, &bytes[8..56])];
        write_safetensors(&p, &plain, None).unwrap();
        let e = read_output_bundle(&p).unwrap_err().to_string();
        assert!(e.contains("older ssr-gpu"), "{e}");
    }
}
