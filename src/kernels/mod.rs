//! Kernel families. Each module owns one shader file's dispatches: the function that adds the op
//! to a [`crate::graph::Graph`] and, beside it, the plain CPU reference the tests compare against.

pub mod attention;
pub mod conv2d;
pub mod deformable;
pub mod elementwise;
pub mod matmul;
pub mod non_finite;
pub mod norm;
pub mod permute;
pub mod pool;
pub mod registry;
pub mod softmax;
pub mod tuning;
pub mod winograd;

pub use matmul::Activation;
