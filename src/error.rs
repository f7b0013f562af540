//! The engine's error type. Every failure a user can cause or meet (bad weights, bad input, an
//! adapter that is too small, a lost device) is one of these variants, with a message that says
//! what is wrong and what to do; nothing in the library panics on bad input.

use thiserror::Error;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, Error)]
pub enum Error {
    #[error("no usable GPU adapter: {0}")]
    NoAdapter(String),
    #[error("adapter '{adapter}' is too small for ssr-gpu: {details}")]
    AdapterLimit { adapter: String, details: String },
    #[error("adapter lacks a required feature: {0}")]
    MissingFeature(String),
    #[error("GPU device error: {0}")]
    Device(String),
    #[error("GPU device lost: {0}. Drop the engine and create a new one.")]
    DeviceLost(String),
    #[error("GPU out of memory: {0}")]
    OutOfMemory(String),
    #[error("shader '{kernel}' failed to compile: {message}")]
    Shader { kernel: String, message: String },
    #[error("graph error: {0}")]
    Graph(String),
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// The GPU produced NaN or infinite values in an output (the frame is rejected, never returned).
    #[error("non-finite model output: {0}; the frame was rejected and the session's history dropped")]
    NonFiniteOutput(String),
    #[error(transparent)]
    Weights(#[from] crate::weights::WeightsError),
    #[error("{context}: {source}")]
    Io { context: String, #[source] source: std::io::Error },
    #[error("not implemented yet: {0}")]
    NotImplemented(String),
}

impl Error {
    pub fn io(context: impl Into<String>, source: std::io::Error) -> Self {
        Error::Io { context: context.into(), source }
    }
}
