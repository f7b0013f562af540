//! File formats of io.md: frame bundles in, output bundles out.

pub mod frame_bundle;
pub mod preprocess;
pub mod scene;
pub mod scene_run;
