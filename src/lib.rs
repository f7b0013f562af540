//! ssr-gpu: a GPU inference engine for SSR (Navigation-Guided Sparse Scene Representation for
//! End-to-End Autonomous Driving, ICLR 2025), written in WGSL compute shaders on wgpu.
//!
//! Data flows one way: weights + frame → device buffers → graph of kernels → outputs.
//! [`device`] picks the adapter, [`tensor`] holds GPU buffers, [`kernels`] owns the shaders and
//! their CPU references, [`graph`] plans and executes a static graph, [`weights`] loads the
//! checkpoint strictly, [`model`] describes the network. [`engine`] is the Rust API; [`capi`] is the
//! same as a C ABI (`include/ssr_gpu.h`).

pub mod bench;
pub mod capi;
pub mod device;
pub mod engine;
pub mod error;
pub mod eval;
pub mod graph;
pub mod io;
pub mod kernels;
pub mod model;
pub mod soak;
pub mod synthetic;
pub mod tensor;
pub mod viz;
pub mod weights;

pub use device::{DeviceOptions, GpuContext};
pub use error::{Error, Result};
