//! A scene as one animated GIF: its frame figures, downscaled, one palette per frame (the
//! `image` crate's GIF encoder quantises each frame on its own), looping.

use std::path::{Path, PathBuf};

use image::codecs::gif::{GifEncoder, Repeat};
use image::imageops::FilterType;
use image::{Delay, Frame, RgbImage};

use crate::error::{Error, Result};

/// Width of the GIF's frames (the figures are scaled to it, aspect kept).
pub const GIF_WIDTH: u32 = 910;
/// Time each frame is shown: the keyframes are 0.5 s apart.
pub const GIF_DELAY_MS: u32 = 500;

/// Encode `frames` (all the same size) as a looping GIF of width `width`.
pub fn encode_gif(frames: &[RgbImage], width: u32, delay_ms: u32) -> Result<Vec<u8>> {
    let Some(first) = frames.first() else {
        return Err(Error::InvalidInput("a GIF needs at least one frame".into()));
    };
    let (w0, h0) = first.dimensions();
    let width = width.clamp(1, w0);
    let height = ((h0 as f64 * width as f64 / w0 as f64).round() as u32).max(1);
    let mut bytes = Vec::new();
    {
        // speed 10: NeuQuant's default sampling, a good palette at a tenth of the slowest's cost
        let mut enc = GifEncoder::new_with_speed(&mut bytes, 10);
        enc.set_repeat(Repeat::Infinite).map_err(|e| Error::InvalidInput(format!("GIF encoder: {e}")))?;
        for (i, f) in frames.iter().enumerate() {
            if f.dimensions() != (w0, h0) {
                return Err(Error::InvalidInput(format!(
                    "GIF frame {i} is {:?}, the first is {:?}: all frames must have one size",
                    f.dimensions(),
                    (w0, h0)
                )));
            }
            let small = image::DynamicImage::ImageRgb8(image::imageops::resize(f, width, height, FilterType::Triangle));
            let frame = Frame::from_parts(small.to_rgba8(), 0, 0, Delay::from_numer_denom_ms(delay_ms, 1));
            enc.encode_frame(frame).map_err(|e| Error::InvalidInput(format!("GIF frame {i}: {e}")))?;
        }
    }
    Ok(bytes)
}

/// Read the frame figures `pngs` and write them to `path` as one GIF ([`GIF_WIDTH`] wide).
pub fn write_gif(pngs: &[PathBuf], path: &Path) -> Result<()> {
    let frames = pngs
        .iter()
        .map(|p| {
            image::open(p)
                .map(|i| i.to_rgb8())
                .map_err(|e| Error::InvalidInput(format!("reading the frame figure {}: {e}", p.display())))
        })
        .collect::<Result<Vec<_>>>()?;
    let bytes = encode_gif(&frames, GIF_WIDTH, GIF_DELAY_MS).map_err(|e| e.context(path.display()))?;
    crate::io::atomic::write_atomic(path, &bytes).map_err(|e| Error::io(format!("writing {}", path.display()), e))
}
