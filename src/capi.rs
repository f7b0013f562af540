//! The C ABI: an engine, sessions on it and one call per frame, for C and C++ hosts. The
//! declarations are in `include/ssr_gpu.h`, kept by hand; `tests/capi.rs` checks it against this
//! file (functions, types, return codes) and against the symbols of the built library.
//! `cargo build --release` makes `target/release/libssr_gpu.so` and `libssr_gpu.a`.
//!
//! Rules every function keeps:
//! * Nothing unwinds into the caller: each body runs under `catch_unwind`, and a panic becomes
//!   [`SSR_ERR_INTERNAL`] with a message.
//! * NULL or misaligned pointers, strings that are not UTF-8, a command outside 0..=2 and an
//!   unknown precision are [`SSR_ERR_INVALID_ARGUMENT`]; engine errors map to the codes of
//!   [`code_of`] and keep their own message.
//! * The message of the last call is kept per thread ([`ssr_last_error`]): the error's text after a
//!   failure, "" after a success.
//! * Out-parameters are written only on success (`*out` is set to NULL on failure).
//!
//! An `SsrEngine` may be used from many threads at once (it is an [`Engine`], an `Arc` inside);
//! an `SsrSession` from one thread at a time. A session keeps the engine's device and weights
//! alive, so engine and sessions may be freed in any order.

use std::cell::RefCell;
use std::ffi::{c_char, c_int, CStr, CString};
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::path::Path;

use crate::engine::{
    Autotune, Engine, EngineOptions, Frame, Precision, Session, AUTOTUNE_ENV, IMG_SHAPE, TRAJECTORIES, TRAJECTORY,
};
use crate::error::Error;
use crate::model::future_predictor::command_onehot;

/// Success.
pub const SSR_OK: c_int = 0;
/// A NULL or misaligned pointer, a string that is not UTF-8, a command outside 0..=2, an unknown
/// precision or another bad argument of the call itself.
pub const SSR_ERR_INVALID_ARGUMENT: c_int = 1;
/// The frame's data is invalid (e.g. NaN or infinite values); nothing was run.
pub const SSR_ERR_INVALID_INPUT: c_int = 2;
/// No usable GPU, a missing feature or limit, a device error, lost device or out of memory.
pub const SSR_ERR_DEVICE: c_int = 3;
/// The weights file is missing, unreadable or not the model's (or another file error).
pub const SSR_ERR_WEIGHTS_IO: c_int = 4;
/// A bug in ssr-gpu (an internal error or a caught panic).
pub const SSR_ERR_INTERNAL: c_int = 5;
/// The GPU produced NaN or infinite outputs: the frame was rejected and the session's history
/// dropped; the next frame may be run.
pub const SSR_ERR_NON_FINITE_OUTPUT: c_int = 6;

/// Values of `ssr_session_run`'s `img`: [6, 3, 384, 640] (io.md §2).
pub const IMG_LEN: usize = IMG_SHAPE[0] * IMG_SHAPE[1] * IMG_SHAPE[2] * IMG_SHAPE[3];
/// Values of `lidar2img`: 6 cameras × row-major 4×4.
pub const LIDAR2IMG_LEN: usize = 6 * 16;
/// Values of `can_bus` (absolute).
pub const CAN_BUS_LEN: usize = 18;
/// Values written to `trajectory`: 6 steps × (x, y).
pub const TRAJECTORY_LEN: usize = TRAJECTORY.len();
/// Values written to `trajectories`: 3 modes × 6 steps × (x, y).
pub const TRAJECTORIES_LEN: usize = TRAJECTORIES.len();

/// The opaque engine of the header.
pub struct SsrEngine {
    engine: Engine,
}

/// The opaque session of the header.
pub struct SsrSession {
    session: Session,
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

/// A failed call: its return code and message.
#[derive(Debug)]
struct CallError {
    code: c_int,
    message: String,
}

fn invalid_argument(message: String) -> CallError {
    CallError { code: SSR_ERR_INVALID_ARGUMENT, message: format!("invalid argument: {message}") }
}

/// The return code of an engine error.
pub fn code_of(e: &Error) -> c_int {
    match e {
        Error::InvalidArgument(_) => SSR_ERR_INVALID_ARGUMENT,
        Error::InvalidInput(_) => SSR_ERR_INVALID_INPUT,
        Error::NonFiniteOutput(_) => SSR_ERR_NON_FINITE_OUTPUT,
        Error::NoAdapter(_)
        | Error::AdapterLimit { .. }
        | Error::MissingFeature(_)
        | Error::Device(_)
        | Error::DeviceLost(_)
        | Error::OutOfMemory(_)
        | Error::Shader { .. } => SSR_ERR_DEVICE,
        Error::Weights(_) | Error::Io { .. } => SSR_ERR_WEIGHTS_IO,
        Error::Graph(_) | Error::WorkerPanic { .. } => SSR_ERR_INTERNAL,
        // Only the scene runner stops on a request; the C API runs single frames.
        Error::Interrupted(_) => SSR_ERR_INTERNAL,
    }
}

impl From<Error> for CallError {
    fn from(e: Error) -> Self {
        CallError { code: code_of(&e), message: e.to_string() }
    }
}

fn set_last_error(message: &str) {
    // A NUL inside the text would end the C string early.
    let c = CString::new(message.replace('\0', "\\0")).unwrap_or_default();
    // Fails only while the thread is being torn down; then there is no later reader either.
    let _ = LAST_ERROR.try_with(|e| *e.borrow_mut() = c);
}

fn panic_text(payload: &(dyn std::any::Any + Send)) -> &str {
    payload
        .downcast_ref::<&str>()
        .copied()
        .or_else(|| payload.downcast_ref::<String>().map(String::as_str))
        .unwrap_or("no message")
}

/// Run a function body: its error or a caught panic becomes a return code and the thread's last
/// error; success clears the last error.
fn guarded(body: impl FnOnce() -> Result<(), CallError>) -> c_int {
    match catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(())) => {
            set_last_error("");
            SSR_OK
        }
        Ok(Err(e)) => {
            set_last_error(&e.message);
            e.code
        }
        Err(payload) => {
            set_last_error(&format!(
                "internal error: ssr-gpu panicked ({}); this is a bug, please report it",
                panic_text(&*payload)
            ));
            SSR_ERR_INTERNAL
        }
    }
}

/// An error naming the parameter when `p` is NULL or misaligned. Output buffers are only checked
/// (never turned into references: they may be uninitialised memory).
fn check_ptr<T>(p: *const T, name: &str) -> Result<(), CallError> {
    if p.is_null() {
        return Err(invalid_argument(format!("`{name}` is NULL")));
    }
    if !p.is_aligned() {
        return Err(invalid_argument(format!("`{name}` {p:p} is not aligned for its type")));
    }
    Ok(())
}

/// `p` as a reference, or an error naming the parameter.
unsafe fn arg<'a, T>(p: *const T, name: &str) -> Result<&'a T, CallError> {
    check_ptr(p, name)?;
    // SAFETY: non-NULL and aligned; that it points to a live T is the caller's contract.
    Ok(unsafe { &*p })
}

unsafe fn arg_mut<'a, T>(p: *mut T, name: &str) -> Result<&'a mut T, CallError> {
    check_ptr(p, name)?;
    // SAFETY: as `arg`; exclusive access is the caller's contract (one thread per session).
    Ok(unsafe { &mut *p })
}

/// An out-parameter `T **out`, checked and set to NULL (so that it is NULL after any failure).
unsafe fn out_param<T>(out: *mut *mut T) -> Result<*mut *mut T, CallError> {
    check_ptr(out, "out")?;
    // SAFETY: non-NULL and aligned; writable storage for a pointer is the caller's contract.
    unsafe { out.write(std::ptr::null_mut()) };
    Ok(out)
}

/// `len` values at `p`, or an error naming the parameter.
unsafe fn arg_slice<'a, T>(p: *const T, len: usize, name: &str) -> Result<&'a [T], CallError> {
    unsafe { arg(p, name) }?;
    // SAFETY: non-NULL and aligned; `len` readable values are the caller's contract (header).
    Ok(unsafe { std::slice::from_raw_parts(p, len) })
}

/// A NUL-terminated UTF-8 string, None for NULL.
unsafe fn arg_str<'a>(p: *const c_char, name: &str) -> Result<Option<&'a str>, CallError> {
    if p.is_null() {
        return Ok(None);
    }
    // SAFETY: non-NULL; NUL termination is the caller's contract.
    let s = unsafe { CStr::from_ptr(p) };
    s.to_str().map(Some).map_err(|e| invalid_argument(format!("`{name}` is not valid UTF-8 ({e})")))
}

/// The CLI's defaults: f32 unless told, caches in the default directory, the tile choice of
/// `SSR_GPU_AUTOTUNE` (off when unset); the adapter follows `SSR_GPU_ADAPTER` / `SSR_GPU_BACKEND`.
fn engine_options(precision: Option<&str>) -> Result<EngineOptions, CallError> {
    let precision = match precision {
        None | Some("f32") => Precision::F32,
        Some("f16") => Precision::F16,
        Some(other) => {
            return Err(invalid_argument(format!(
                "precision \"{other}\" is not supported: use \"f32\", \"f16\" or NULL"
            )))
        }
    };
    let autotune = match std::env::var(AUTOTUNE_ENV) {
        Ok(v) if !v.trim().is_empty() => {
            v.parse::<Autotune>().map_err(|e| invalid_argument(format!("environment variable {AUTOTUNE_ENV}: {e}")))?
        }
        _ => Autotune::Off,
    };
    Ok(EngineOptions { precision, autotune, ..Default::default() })
}

/// Open `weights_path` (a safetensors file, io.md §1) and build an engine in `*out`.
///
/// # Safety
/// `weights_path` and `precision` are NULL or NUL-terminated strings; `out` is NULL or points to
/// writable storage for one pointer.
#[no_mangle]
pub unsafe extern "C" fn ssr_engine_new(
    weights_path: *const c_char,
    precision: *const c_char,
    out: *mut *mut SsrEngine,
) -> c_int {
    guarded(|| {
        let out = unsafe { out_param(out) }?;
        let path = unsafe { arg_str(weights_path, "weights_path") }?
            .ok_or_else(|| invalid_argument("`weights_path` is NULL".into()))?;
        let opts = engine_options(unsafe { arg_str(precision, "precision") }?)?;
        let engine = Engine::new(Path::new(path), opts)?;
        unsafe { out.write(Box::into_raw(Box::new(SsrEngine { engine }))) };
        Ok(())
    })
}

/// Free an engine from [`ssr_engine_new`]; NULL is a no-op. Sessions on it stay usable.
///
/// # Safety
/// `engine` is NULL or a pointer from `ssr_engine_new` not freed before.
#[no_mangle]
pub unsafe extern "C" fn ssr_engine_free(engine: *mut SsrEngine) {
    unsafe { free_boxed(engine) }
}

/// A new session (its own temporal state, starting without history) on `engine`, in `*out`.
///
/// # Safety
/// `engine` is NULL or a live engine; `out` is NULL or points to writable storage for one pointer.
#[no_mangle]
pub unsafe extern "C" fn ssr_session_new(engine: *const SsrEngine, out: *mut *mut SsrSession) -> c_int {
    guarded(|| {
        let out = unsafe { out_param(out) }?;
        let engine = unsafe { arg(engine, "engine") }?;
        let session = engine.engine.session()?;
        unsafe { out.write(Box::into_raw(Box::new(SsrSession { session }))) };
        Ok(())
    })
}

/// Free a session from [`ssr_session_new`]; NULL is a no-op.
///
/// # Safety
/// `session` is NULL or a pointer from `ssr_session_new` not freed before, not in use by another
/// thread.
#[no_mangle]
pub unsafe extern "C" fn ssr_session_free(session: *mut SsrSession) {
    unsafe { free_boxed(session) }
}

/// Drop what `Box::into_raw` made; NULL is a no-op. A failure can only be a panic while dropping,
/// reported through the last error (the free functions return nothing).
unsafe fn free_boxed<T>(p: *mut T) {
    guarded(|| {
        if !p.is_null() {
            // SAFETY: from Box::into_raw in ssr_engine_new / ssr_session_new (the caller's contract).
            drop(unsafe { Box::from_raw(p) });
        }
        Ok(())
    });
}

/// The model input of one call. `scene_token` None continues the session's current scene.
fn frame_from_c(
    img: &[f32],
    lidar2img: &[f64],
    can_bus: &[f64],
    command: c_int,
    scene_token: Option<&str>,
) -> Result<Frame, CallError> {
    let k = match usize::try_from(command) {
        Ok(k) if k <= 2 => k,
        _ => {
            return Err(invalid_argument(format!(
                "command {command} is not 0 (turn right), 1 (turn left) or 2 (go straight)"
            )))
        }
    };
    let mut l2i = [[0f64; 16]; 6];
    for (m, src) in l2i.iter_mut().zip(lidar2img.chunks_exact(16)) {
        m.copy_from_slice(src);
    }
    // None: the session continues its current scene (Session::run, io.md §2).
    let scene_token = scene_token.map(str::to_owned);
    Ok(Frame {
        img: img.to_vec(),
        lidar2img: l2i,
        can_bus: can_bus.try_into().expect("CAN_BUS_LEN values"),
        command: command_onehot(k),
        scene_token,
    })
}

/// Run one frame through `session` and write the selected plan to `trajectory` (and all three
/// modes to `trajectories` unless NULL). The inputs are only read during the call.
///
/// # Safety
/// Non-NULL pointers point to the lengths of the header (img 6*3*384*640 floats, lidar2img 6*4*4
/// doubles, can_bus 18 doubles, trajectory 12 floats, trajectories 36 floats); `scene_token` is
/// NULL or NUL-terminated; `session` is not used by another thread during the call.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn ssr_session_run(
    session: *mut SsrSession,
    img: *const f32,
    lidar2img: *const f64,
    can_bus: *const f64,
    command: c_int,
    scene_token: *const c_char,
    trajectory: *mut f32,
    trajectories: *mut f32,
) -> c_int {
    guarded(|| {
        let s = unsafe { arg_mut(session, "session") }?;
        let img = unsafe { arg_slice(img, IMG_LEN, "img") }?;
        let lidar2img = unsafe { arg_slice(lidar2img, LIDAR2IMG_LEN, "lidar2img") }?;
        let can_bus = unsafe { arg_slice(can_bus, CAN_BUS_LEN, "can_bus") }?;
        let token = unsafe { arg_str(scene_token, "scene_token") }?;
        check_ptr(trajectory, "trajectory")?;
        if !trajectories.is_null() {
            check_ptr(trajectories, "trajectories")?;
        }
        let frame = frame_from_c(img, lidar2img, can_bus, command, token)?;
        let out = match catch_unwind(AssertUnwindSafe(|| s.session.run(&frame))) {
            Ok(r) => r?,
            Err(payload) => {
                // The state may be half updated: the next frame starts afresh.
                s.session.reset();
                resume_unwind(payload)
            }
        };
        if out.trajectory.len() != TRAJECTORY_LEN || out.trajectories.len() != TRAJECTORIES_LEN {
            return Err(CallError {
                code: SSR_ERR_INTERNAL,
                message: format!(
                    "internal error: the engine returned {} trajectory and {} trajectories values, expected {TRAJECTORY_LEN} and {TRAJECTORIES_LEN}",
                    out.trajectory.len(),
                    out.trajectories.len()
                ),
            });
        }
        // SAFETY: checked non-NULL and aligned above; the lengths are the caller's contract.
        unsafe { std::ptr::copy_nonoverlapping(out.trajectory.as_ptr(), trajectory, TRAJECTORY_LEN) };
        if !trajectories.is_null() {
            unsafe { std::ptr::copy_nonoverlapping(out.trajectories.as_ptr(), trajectories, TRAJECTORIES_LEN) };
        }
        Ok(())
    })
}

/// The message of the last call on this thread: the error after a failure, "" after a success.
/// Never NULL; valid until the next call of this library on this thread.
#[no_mangle]
pub extern "C" fn ssr_last_error() -> *const c_char {
    static EMPTY: &CStr = c"";
    catch_unwind(|| LAST_ERROR.try_with(|e| e.borrow().as_ptr()).unwrap_or(EMPTY.as_ptr())).unwrap_or(EMPTY.as_ptr())
}

/// The crate version, e.g. "0.1.0" (a static string).
#[no_mangle]
pub extern "C" fn ssr_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn last_error() -> String {
        unsafe { CStr::from_ptr(ssr_last_error()) }.to_str().unwrap().to_string()
    }

    #[test]
    fn a_panic_becomes_an_internal_error_with_its_message() {
        let code = guarded(|| panic!("boom {}", 42));
        assert_eq!(code, SSR_ERR_INTERNAL);
        let e = last_error();
        assert!(e.contains("panicked") && e.contains("boom 42"), "{e}");
        assert_eq!(guarded(|| Ok(())), SSR_OK);
        assert_eq!(last_error(), "");
    }

    #[test]
    fn error_codes_and_messages() {
        let e = CallError::from(Error::InvalidInput("img[3] is NaN".into()));
        assert_eq!((e.code, e.message.as_str()), (SSR_ERR_INVALID_INPUT, "invalid input: img[3] is NaN"));
        assert_eq!(code_of(&Error::DeviceLost("x".into())), SSR_ERR_DEVICE);
        assert_eq!(code_of(&Error::NonFiniteOutput("x".into())), SSR_ERR_NON_FINITE_OUTPUT);
        assert_eq!(code_of(&Error::io("x", std::io::Error::other("y"))), SSR_ERR_WEIGHTS_IO);
        assert_eq!(code_of(&Error::Graph("x".into())), SSR_ERR_INTERNAL);
    }

    #[test]
    fn an_interior_nul_does_not_cut_the_message() {
        assert_eq!(guarded(|| Err(invalid_argument("a\0b".into()))), SSR_ERR_INVALID_ARGUMENT);
        assert_eq!(last_error(), "invalid argument: a\\0b");
    }

    #[test]
    fn precision_strings() {
        assert_eq!(engine_options(None).unwrap().precision, Precision::F32);
        assert_eq!(engine_options(Some("f32")).unwrap().precision, Precision::F32);
        assert_eq!(engine_options(Some("f16")).unwrap().precision, Precision::F16);
        for bad in ["F16", "fp16", "f64", "", " f32"] {
            let e = engine_options(Some(bad)).unwrap_err();
            assert_eq!(e.code, SSR_ERR_INVALID_ARGUMENT);
            assert!(e.message.contains(&format!("\"{bad}\"")), "{}", e.message);
        }
    }
}
