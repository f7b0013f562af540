//! Kernel families. Each module owns one shader file's dispatches: the function that adds the op
//! to a [`crate::graph::Graph`] and, beside it, the plain CPU reference the tests compare against.

pub mod registry;
pub mod matmul;
pub mod elementwise;
pub mod norm;
pub mod softmax;
pub mod permute;
pub mod conv2d;
pub mod pool;
pub mod deformable;
pub mod attention;
pub mod non_finite;

pub use matmul::Activation;
