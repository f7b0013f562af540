//! Camera image decoding, as the original reads its images.
//!
//! The original loads every camera image with `mmcv.imread(path, 'unchanged')`, i.e.
//! `cv2.imread(path, cv2.IMREAD_UNCHANGED)`, and OpenCV decodes JPEGs with libjpeg-turbo. So do we:
//! JPEGs go through libjpeg-turbo itself (the `turbojpeg` crate, its bundled libjpeg-turbo 3.1 built
//! from source and linked statically) with the settings OpenCV uses — the library defaults: ISLOW
//! integer IDCT, fancy (triangle) chroma upsampling, libjpeg-turbo's own YCbCr → RGB — and no EXIF
//! rotation (`IMREAD_UNCHANGED` ignores it). The pixels are then bit-identical to `cv2.imread`'s
//! (`tests/jpeg_decode.rs` checks that against a fixture made by OpenCV itself). A pure-Rust decoder
//! rounds its IDCT and upsampling differently, which moved the model input by ~1e-2 relative.
//!
//! * Grey JPEGs become three equal channels (libjpeg-turbo's grey → RGB, what OpenCV's colour
//!   read gives; the original's `'unchanged'` read would give one channel, which its pipeline
//!   cannot stack with the other cameras).
//! * CMYK / YCCK (Adobe) JPEGs are refused: they need a colour-management decision the original
//!   never made (nuScenes has none).
//! * A JPEG with corrupt data (a libjpeg-turbo warning, e.g. a truncated file) is refused, where
//!   OpenCV would fill the missing part with grey and the plan would be computed on it.
//! * PNGs are decoded by the `image` crate (lossless: every decoder gives the same pixels); grey
//!   and alpha are converted to RGB, 16-bit is reduced to 8-bit.

use std::path::Path;

use image::RgbImage;
use turbojpeg::{Colorspace, Decompressor, Image, PixelFormat};

use crate::error::{Error, Result};

/// Largest image accepted, in pixels (8192 × 8192). nuScenes' cameras have 1.44 M; the limit
/// keeps a hostile header from asking for gigabytes before a single byte is decoded.
pub const MAX_PIXELS: usize = 8192 * 8192;

/// Progressive JPEGs re-decode the whole image per scan; real files have ~10 scans. A file with
/// thousands is a denial-of-service pattern, not a photo.
const MAX_PROGRESSIVE_SCANS: u32 = 500;

/// What kind of file the bytes are, by their signature (not the file name).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageKind {
    Jpeg,
    Png,
}

pub fn sniff(bytes: &[u8]) -> Option<ImageKind> {
    if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some(ImageKind::Jpeg)
    } else if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        Some(ImageKind::Png)
    } else {
        None
    }
}

/// Decode a JPEG or PNG file to 8-bit RGB. Errors name the file and say what to do.
pub fn decode_image(path: &Path) -> Result<RgbImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(format!("reading image {}", path.display()), e))?;
    decode_image_bytes(&bytes).map_err(|e| Error::InvalidInput(format!("image {}: {e}", path.display())))
}

/// [`decode_image`] on bytes in memory; the error message does not name a file.
pub fn decode_image_bytes(bytes: &[u8]) -> std::result::Result<RgbImage, String> {
    match sniff(bytes) {
        Some(ImageKind::Jpeg) => decode_jpeg(bytes),
        Some(ImageKind::Png) => decode_png(bytes),
        None => Err(format!(
            "not a JPEG or PNG file (first bytes {:02x?}); camera images must be JPEG or PNG",
            &bytes[..bytes.len().min(8)]
        )),
    }
}

/// libjpeg-turbo decode, `cv2.imread` settings, RGB order (the model's channel order; OpenCV's
/// BGR holds the same values in the other order).
pub fn decode_jpeg(bytes: &[u8]) -> std::result::Result<RgbImage, String> {
    let fail = |e: turbojpeg::Error| format!("libjpeg-turbo cannot decode this JPEG: {e}");
    let mut d = Decompressor::new().map_err(fail)?;
    let header = d.read_header(bytes).map_err(fail)?;
    match header.colorspace {
        Colorspace::YCbCr | Colorspace::RGB | Colorspace::Gray => {}
        Colorspace::CMYK | Colorspace::YCCK => {
            return Err(format!(
                "{:?} (Adobe) JPEG: four-channel JPEGs are not supported; convert the image to an RGB \
                 JPEG or a PNG",
                header.colorspace
            ))
        }
    }
    let (w, h) = (header.width, header.height);
    if w == 0 || h == 0 || w.saturating_mul(h) > MAX_PIXELS {
        return Err(format!("JPEG is {w}×{h} pixels; at most {MAX_PIXELS} pixels are accepted"));
    }
    d.set_scan_limit(MAX_PROGRESSIVE_SCANS).map_err(fail)?;
    let mut pixels = vec![0u8; w * h * 3];
    let out = Image { pixels: pixels.as_mut_slice(), width: w, pitch: w * 3, height: h, format: PixelFormat::RGB };
    // Warnings (corrupt or truncated data) are errors too: libjpeg-turbo reports them as a failed
    // decode, and a half-grey picture must not silently become a plan.
    d.decompress(bytes, out).map_err(|e| format!("{} (the file is corrupt or truncated?)", fail(e)))?;
    RgbImage::from_raw(w as u32, h as u32, pixels).ok_or_else(|| "JPEG size overflow".to_string())
}

fn decode_png(bytes: &[u8]) -> std::result::Result<RgbImage, String> {
    let reader = image::ImageReader::with_format(std::io::Cursor::new(bytes), image::ImageFormat::Png);
    let (w, h) = reader.into_dimensions().map_err(|e| format!("cannot decode PNG: {e}"))?;
    if w == 0 || h == 0 || (w as usize).saturating_mul(h as usize) > MAX_PIXELS {
        return Err(format!("PNG is {w}×{h} pixels; at most {MAX_PIXELS} pixels are accepted"));
    }
    let reader = image::ImageReader::with_format(std::io::Cursor::new(bytes), image::ImageFormat::Png);
    let img = reader.decode().map_err(|e| format!("cannot decode PNG: {e}"))?;
    Ok(img.to_rgb8())
}
