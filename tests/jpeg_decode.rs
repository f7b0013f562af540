//! JPEG decoding bit-identical to `cv2.imread`, checked against a fixture made by OpenCV itself
//! (`tools/make_jpeg_fixture.py`; versions in `tests/fixtures/jpeg/expected.json`'s `meta`).
//! No GPU needed.

use std::path::{Path, PathBuf};

use base64::Engine as _;
use serde_json::Value;
use ssr_gpu::io::image_decode::{decode_image, decode_image_bytes};

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/jpeg")
}

fn expected() -> Value {
    let p = fixture_dir().join("expected.json");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

/// FNV-1a 64, as the fixture script computes it.
fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for &b in bytes {
        h = (h ^ b as u64).wrapping_mul(0x100000001b3);
    }
    h
}

/// Compare decoded HWC bytes against one fixture record (shape, checksum, exact rows). Returns a
/// description of the first difference.
fn check(record: &Value, bytes: &[u8], shape: &[usize]) -> Result<(), String> {
    let want_shape: Vec<usize> =
        record["shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
    if want_shape != shape {
        return Err(format!("shape {shape:?}, OpenCV gives {want_shape:?}"));
    }
    let row_len = bytes.len() / shape[0];
    for (r, b64) in record["rows"].as_object().unwrap() {
        let r: usize = r.parse().unwrap();
        let want = base64::engine::general_purpose::STANDARD.decode(b64.as_str().unwrap()).unwrap();
        let got = &bytes[r * row_len..(r + 1) * row_len];
        if let Some(i) = (0..row_len).find(|&i| got[i] != want[i]) {
            let ch = shape.get(2).copied().unwrap_or(1);
            return Err(format!(
                "row {r}, column {}, channel {}: {} here, {} from OpenCV",
                i / ch,
                i % ch,
                got[i],
                want[i]
            ));
        }
    }
    let want = u64::from_str_radix(record["fnv1a64"].as_str().unwrap(), 16).unwrap();
    let got = fnv1a64(bytes);
    if got != want {
        return Err(format!("checksum {got:016x}, OpenCV's pixels give {want:016x} (the checked rows agree)"));
    }
    Ok(())
}

fn rgb_to_bgr(rgb: &[u8]) -> Vec<u8> {
    rgb.chunks_exact(3).flat_map(|p| [p[2], p[1], p[0]]).collect()
}

#[test]
fn every_fixture_jpeg_decodes_bit_identical_to_cv2_imread() {
    let exp = expected();
    let meta = &exp["meta"];
    eprintln!("fixture from OpenCV {} (JPEG: {}), numpy {}", meta["opencv"], meta["opencv_jpeg"], meta["numpy"]);
    let images = exp["images"].as_array().unwrap();
    assert!(images.len() >= 16, "fixture has only {} images", images.len());
    let mut failures = vec![];
    for e in images {
        let file = e["file"].as_str().unwrap();
        let img = match decode_image(&fixture_dir().join(file)) {
            Ok(i) => i,
            Err(err) => {
                failures.push(format!("{file}: {err}"));
                continue;
            }
        };
        let (w, h) = (img.width() as usize, img.height() as usize);
        let bgr = rgb_to_bgr(img.as_raw());
        let grey = e.get("color").is_some();
        // Colour files: IMREAD_UNCHANGED is 3-channel BGR. Grey files: we give three equal
        // channels, which is IMREAD_COLOR's result, and each channel is IMREAD_UNCHANGED's.
        let colour_record = if grey { &e["color"] } else { &e["unchanged"] };
        let mut result = check(colour_record, &bgr, &[h, w, 3]);
        if grey && result.is_ok() {
            let plane: Vec<u8> = img.as_raw().chunks_exact(3).map(|p| p[0]).collect();
            let equal = img.as_raw().chunks_exact(3).all(|p| p[0] == p[1] && p[1] == p[2]);
            result = if equal { check(&e["unchanged"], &plane, &[h, w]) } else { Err("channels differ".into()) };
        }
        match result {
            Ok(()) => eprintln!("  {file}: {w}×{h} identical"),
            Err(m) => failures.push(format!("{file}: {m}")),
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} fixture images differ from cv2.imread:\n{}",
        failures.len(),
        images.len(),
        failures.join("\n")
    );
}

#[test]
fn refused_jpegs_give_an_error_naming_the_file() {
    let exp = expected();
    let refused = exp["refused"].as_array().unwrap();
    assert_eq!(refused.len(), 2);
    for r in refused {
        let file = r["file"].as_str().unwrap();
        let path = fixture_dir().join(file);
        let msg = match decode_image(&path) {
            Ok(i) => panic!("{file} decoded ({}×{}) but must be refused", i.width(), i.height()),
            Err(e) => e.to_string(),
        };
        assert!(msg.contains(file), "error does not name the file: {msg}");
        assert!(msg.contains(r["error"].as_str().unwrap()), "error does not say why ({}): {msg}", r["error"]);
        eprintln!("{file}: {msg}");
    }
}

#[test]
fn non_images_and_hostile_headers_are_errors_not_panics() {
    // not an image at all
    let e = decode_image_bytes(b"hello world, not a picture").unwrap_err();
    assert!(e.contains("not a JPEG or PNG"), "{e}");
    // empty, and a bare SOI marker
    assert!(decode_image_bytes(&[]).is_err());
    assert!(decode_image_bytes(&[0xFF, 0xD8, 0xFF]).is_err());
    // a JPEG whose SOF claims 65535×65535 pixels: refused before any allocation of that size
    let good = std::fs::read(fixture_dir().join("tiny_2x2_q90_420.jpg")).unwrap();
    let sof = good.windows(2).position(|w| w == [0xFF, 0xC0]).expect("baseline SOF0 marker");
    let mut huge = good.clone();
    huge[sof + 5..sof + 9].copy_from_slice(&[0xFF, 0xFF, 0xFF, 0xFF]);
    let e = decode_image_bytes(&huge).unwrap_err();
    assert!(e.contains("pixels"), "{e}");
    // every truncation of a small JPEG: an error or an image, never a panic
    for n in 0..good.len() {
        let _ = decode_image_bytes(&good[..n]);
    }
    // missing file: an I/O error naming it
    let missing = fixture_dir().join("no_such_file.jpg");
    let e = decode_image(&missing).unwrap_err().to_string();
    assert!(e.contains("no_such_file.jpg"), "{e}");
}
