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
    Io {
        context: String,
        #[source]
        source: std::io::Error,
    },
}

impl Error {
    pub fn io(context: impl Into<String>, source: std::io::Error) -> Self {
        Error::Io { context: context.into(), source }
    }

    /// The same error (same variant, so callers can still match on it) with `context` — e.g.
    /// which frame of a scene — in front of its message.
    pub fn context(self, context: impl std::fmt::Display) -> Self {
        let c = |m: String| format!("{context}: {m}");
        match self {
            Error::NoAdapter(m) => Error::NoAdapter(c(m)),
            Error::AdapterLimit { adapter, details } => Error::AdapterLimit { adapter, details: c(details) },
            Error::MissingFeature(m) => Error::MissingFeature(c(m)),
            Error::Device(m) => Error::Device(c(m)),
            Error::DeviceLost(m) => Error::DeviceLost(c(m)),
            Error::OutOfMemory(m) => Error::OutOfMemory(c(m)),
            Error::Shader { kernel, message } => Error::Shader { kernel, message: c(message) },
            Error::Graph(m) => Error::Graph(c(m)),
            Error::InvalidArgument(m) => Error::InvalidArgument(c(m)),
            Error::InvalidInput(m) => Error::InvalidInput(c(m)),
            Error::NonFiniteOutput(m) => Error::NonFiniteOutput(c(m)),
            Error::Io { context: inner, source } => Error::Io { context: c(inner), source },
            // Weights errors carry their own path and key; they never come from a frame.
            e @ Error::Weights(_) => e,
        }
    }
}
