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
    /// A thread the library started (a pipeline-compile worker, a camera decoder, the next frame's
    /// loader) panicked. Its panic is caught at the join and reported here instead of unwinding
    /// into the caller or aborting the process; it is a bug in ssr-gpu or in a driver.
    #[error(
        "internal error: the {what} thread panicked: {message}. This is a bug; please report it with this message"
    )]
    WorkerPanic { what: String, message: String },
    /// The run was asked to stop (SIGINT / Ctrl-C, or [`crate::io::scene_run::StopFlag`]): the
    /// frames before the message are complete on disk, nothing partial was written.
    #[error("interrupted: {0}")]
    Interrupted(String),
}

impl Error {
    /// The [`Error::WorkerPanic`] of a thread named `what` whose join returned `payload`.
    pub fn worker_panic(what: impl Into<String>, payload: Box<dyn std::any::Any + Send>) -> Self {
        let message = match payload.downcast::<String>() {
            Ok(s) => *s,
            Err(p) => {
                p.downcast_ref::<&str>().map_or_else(|| "(a panic without a message)".to_string(), |s| s.to_string())
            }
        };
        Error::WorkerPanic { what: what.into(), message }
    }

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
            Error::WorkerPanic { what, message } => Error::WorkerPanic { what: c(what), message },
            Error::Interrupted(m) => Error::Interrupted(c(m)),
            // Weights errors carry their own path and key; they never come from a frame.
            e @ Error::Weights(_) => e,
        }
    }
}

/// Join every handle of a thread scope (so the scope never re-raises a panic) and return the first
/// panic's payload, if any, for [`Error::worker_panic`].
pub(crate) fn join_all<'s, T>(
    handles: impl IntoIterator<Item = std::thread::ScopedJoinHandle<'s, T>>,
) -> Option<Box<dyn std::any::Any + Send>> {
    let mut first = None;
    for h in handles {
        if let Err(p) = h.join() {
            first.get_or_insert(p);
        }
    }
    first
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worker_panic_keeps_the_message_of_either_payload_type() {
        let e = Error::worker_panic("camera", Box::new("boom"));
        assert!(matches!(&e, Error::WorkerPanic { what, message } if what == "camera" && message == "boom"), "{e:?}");
        let e = Error::worker_panic("loader", Box::new(format!("index {}", 3)));
        assert!(e.to_string().contains("the loader thread panicked: index 3"), "{e}");
        let e = Error::worker_panic("x", Box::new(7u8));
        assert!(e.to_string().contains("without a message"), "{e}");
    }
}

/// Fault injection for the tests (tests/worker_panic.rs): arm a panic that the next thread of one
/// kind the library starts raises as its first action, to check that the panic comes back as
/// [`Error::WorkerPanic`]. Each arming fires once. Not part of the API.
#[doc(hidden)]
pub mod fault {
    use std::sync::atomic::{AtomicU32, Ordering};

    /// The library's worker threads.
    #[derive(Clone, Copy, Debug, PartialEq, Eq)]
    pub enum Worker {
        /// `KernelRegistry::precompile`'s pipeline-compile threads.
        PipelineCompile = 1,
        /// `io::preprocess::load_frame_on`'s camera threads (not the calling thread's share).
        Camera = 2,
        /// `io::scene_run::run_scene`'s thread that loads the next frame.
        FrameLoader = 4,
    }

    static ARMED: AtomicU32 = AtomicU32::new(0);

    /// The next `worker` thread panics.
    pub fn arm(worker: Worker) {
        ARMED.fetch_or(worker as u32, Ordering::SeqCst);
    }

    /// Called first thing by each worker thread: panics if armed for its kind (and disarms).
    pub fn hit(worker: Worker) {
        let bit = worker as u32;
        if ARMED.load(Ordering::Relaxed) & bit != 0 && ARMED.fetch_and(!bit, Ordering::SeqCst) & bit != 0 {
            panic!("injected fault: {worker:?} worker panics");
        }
    }
}
