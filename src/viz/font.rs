//! The one font of every picture: DejaVu Sans, bundled in assets/fonts/ (licence beside it) and
//! compiled into the binary, registered with plotters' ab_glyph renderer under [`FAMILY`], so
//! text needs no fontconfig and renders the same pixels on every machine.

use std::sync::OnceLock;

use plotters::style::{FontDesc, FontFamily, FontStyle, IntoFont};

use crate::error::{Error, Result};

/// The family name the pictures ask plotters for.
pub const FAMILY: &str = "sans-serif";

static DEJAVU_SANS: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Register the bundled font (once per process); every picture calls this before drawing text.
pub fn ensure() -> Result<()> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| plotters::style::register_font(FAMILY, FontStyle::Normal, DEJAVU_SANS).is_ok());
    if ok {
        Ok(())
    } else {
        Err(Error::InvalidInput("the bundled font assets/fonts/DejaVuSans.ttf does not parse".into()))
    }
}

/// The bundled font at `size` pixels.
pub fn font(size: f64) -> FontDesc<'static> {
    (FontFamily::Name(FAMILY), size).into_font()
}
