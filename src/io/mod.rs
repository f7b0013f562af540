//! File formats of io.md: frame bundles, output bundles, scene directories, image pre-processing.

pub mod atomic;
pub mod export;
pub mod frame_bundle;
pub mod image_decode;
pub mod json_non_finite;
pub mod preprocess;
pub mod route;
pub mod scene;
pub mod scene_run;
