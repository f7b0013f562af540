//! `ssr_gpu._native`: the engine from Python (PyO3, abi3). The package `ssr_gpu` (python/ssr_gpu)
//! re-exports everything here and defines the exception classes; python/ssr_gpu/__init__.pyi has
//! the types. Every check is the library's own (engine::validate, the frame-bundle and scene
//! readers, io::route), so Python raises the messages the command line prints.

use std::collections::HashMap;
use std::ffi::CString;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::{Mutex, TryLockError};

use numpy::{PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::PyUserWarning;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyType};

use ssr_gpu::device::{AdapterClass, BackendChoice, DeviceOptions};
use ssr_gpu::engine::{
    Autotune, CacheDir, ConvAlgo, Engine as CoreEngine, EngineOptions, Frame, Outputs as CoreOutputs, Precision,
    Session as CoreSession, AUTOTUNE_ENV, DUMP_NAMES, IMG_SHAPE,
};
use ssr_gpu::io::scene::{can_bus_rotation_warning, Command, Scene};

// ---------------------------------------------------------------------------------------------
// errors

/// An exception of ssr_gpu._errors (the classes are Python, so that InputError can also be a
/// ValueError).
fn exc(py: Python<'_>, class: &str, msg: String) -> PyErr {
    let ty = py
        .import("ssr_gpu._errors")
        .and_then(|m| m.getattr(class))
        .and_then(|t| t.cast_into::<PyType>().map_err(PyErr::from));
    match ty {
        Ok(t) => PyErr::from_type(t, msg),
        Err(e) => e,
    }
}

/// The exception class of a library error; the message is the error's Display, as the CLI prints
/// it after "error: ".
fn to_py(py: Python<'_>, e: ssr_gpu::Error) -> PyErr {
    use ssr_gpu::Error as E;
    let class = match &e {
        E::InvalidInput(_) | E::InvalidArgument(_) => "InputError",
        E::Weights(_) => "WeightsError",
        E::NoAdapter(_)
        | E::AdapterLimit { .. }
        | E::MissingFeature(_)
        | E::Device(_)
        | E::DeviceLost(_)
        | E::OutOfMemory(_)
        | E::Shader { .. } => "DeviceError",
        E::NonFiniteOutput(_) => "NonFiniteOutputError",
        E::Io { .. } => "FileError",
        E::Graph(_) | E::WorkerPanic { .. } | E::Interrupted(_) => "Error",
    };
    exc(py, class, e.to_string())
}

fn input_err(py: Python<'_>, msg: String) -> PyErr {
    to_py(py, ssr_gpu::Error::InvalidInput(msg))
}

/// Run `f` without the GIL; a panic inside becomes ssr_gpu.Error instead of unwinding into Python.
fn detach_catch<T: Send>(py: Python<'_>, what: &str, f: impl FnOnce() -> ssr_gpu::Result<T> + Send) -> PyResult<T> {
    match py.detach(|| catch_unwind(AssertUnwindSafe(f))) {
        Ok(r) => r.map_err(|e| to_py(py, e)),
        Err(p) => Err(panic_err(py, what, p)),
    }
}

fn panic_err(py: Python<'_>, what: &str, p: Box<dyn std::any::Any + Send>) -> PyErr {
    let m = p
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".into());
    exc(py, "Error", format!("internal error in {what} (a bug in ssr-gpu; please report it): panic: {m}"))
}

fn warn(py: Python<'_>, msg: &str) -> PyResult<()> {
    let c = CString::new(msg.replace('\0', " ")).unwrap_or_default();
    PyErr::warn(py, py.get_type::<PyUserWarning>().as_any(), &c, 2)
}

// ---------------------------------------------------------------------------------------------
// arrays

/// `obj` as a C-contiguous array of T: a C-contiguous array of T itself (no conversion), else
/// `numpy.ascontiguousarray(obj, dtype)` (any array-like: other dtypes are cast, strided arrays
/// copied).
fn contiguous<'py, T: numpy::Element>(
    obj: &Bound<'py, PyAny>,
    dtype: &str,
    name: &str,
) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    let py = obj.py();
    if let Ok(a) = obj.cast::<PyArrayDyn<T>>() {
        if a.is_c_contiguous() {
            return Ok(a.clone());
        }
    }
    let kw = PyDict::new(py);
    kw.set_item("dtype", dtype)?;
    let conv = py
        .import("numpy")?
        .call_method("ascontiguousarray", (obj,), Some(&kw))
        .map_err(|e| input_err(py, format!("{name} cannot be read as a {dtype} array: {e}")))?;
    conv.cast_into::<PyArrayDyn<T>>().map_err(|e| input_err(py, format!("{name}: {e}")))
}

/// The values of `obj` as T, row-major, after checking its shape against `shape`.
fn values<T: numpy::Element + Copy>(
    obj: &Bound<'_, PyAny>,
    dtype: &str,
    name: &str,
    shape: &[usize],
) -> PyResult<Vec<T>> {
    let py = obj.py();
    let a = contiguous::<T>(obj, dtype, name)?;
    if a.shape() != shape {
        return Err(input_err(py, format!("{name} has shape {:?}, expected {shape:?}", a.shape())));
    }
    let r = a.readonly();
    let s = r.as_slice().map_err(|e| input_err(py, format!("{name}: {e}")))?;
    Ok(s.to_vec())
}

fn array<'py, T: numpy::Element>(py: Python<'py>, v: Vec<T>, shape: &[usize]) -> PyResult<Py<PyAny>> {
    Ok(numpy::PyArray1::from_vec(py, v).reshape(shape.to_vec())?.into_any().unbind())
}

/// The command argument: "right" | "left" | "straight", an index 0-2 (right, left, straight), or
/// a one-hot [right, left, straight] (checked by engine::validate).
fn command_arg(obj: &Bound<'_, PyAny>) -> PyResult<[f32; 3]> {
    let py = obj.py();
    if let Ok(s) = obj.extract::<String>() {
        return Command::parse(&s)
            .map(Command::one_hot)
            .ok_or_else(|| input_err(py, format!("command '{s}' is not one of \"right\", \"left\", \"straight\"")));
    }
    if obj.cast::<pyo3::types::PyInt>().is_ok() {
        let i: i64 = obj.extract()?;
        return usize::try_from(i).ok().and_then(Command::from_index).map(Command::one_hot).ok_or_else(|| {
            input_err(py, format!("command index {i} is out of range: 0 = right, 1 = left, 2 = straight"))
        });
    }
    let v = values::<f32>(obj, "float32", "command", &[3])?;
    Ok([v[0], v[1], v[2]])
}

fn can_bus_arg(obj: &Bound<'_, PyAny>) -> PyResult<[f64; 18]> {
    let v = values::<f64>(obj, "float64", "can_bus", &[18])?;
    let mut c = [0.0; 18];
    c.copy_from_slice(&v);
    Ok(c)
}

fn frame_dict<'py>(py: Python<'py>, f: Frame, token: Option<&str>) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("img", array(py, f.img, &IMG_SHAPE)?)?;
    d.set_item("lidar2img", array(py, f.lidar2img.iter().flatten().copied().collect::<Vec<f64>>(), &[6, 4, 4])?)?;
    d.set_item("can_bus", array(py, f.can_bus.to_vec(), &[18])?)?;
    d.set_item("command", array(py, f.command.to_vec(), &[3])?)?;
    d.set_item("scene_token", f.scene_token)?;
    if let Some(t) = token {
        d.set_item("token", t)?;
    }
    Ok(d)
}

// ---------------------------------------------------------------------------------------------
// Engine

fn parse_opt<T>(
    py: Python<'_>,
    v: Option<&str>,
    env: &str,
    default: &str,
    parse: impl Fn(&str) -> Result<T, String>,
) -> PyResult<T> {
    let s = match v {
        Some(s) => s.to_string(),
        None => std::env::var(env).unwrap_or_else(|_| default.to_string()),
    };
    parse(&s).map_err(|e| input_err(py, e))
}

#[allow(clippy::too_many_arguments)]
/// The keyword options of `Engine(...)` and `Engine.synthetic(...)`, as the CLI's flags.
const ENGINE_OPTIONS: [&str; 9] =
    ["precision", "adapter", "backend", "adapter_class", "conv_algo", "autotune", "cache", "future_bev", "dumps"];

/// [`EngineOptions`] from the constructors' keyword options ([`ENGINE_OPTIONS`]; a name not among
/// them is an InputError, a value of the wrong type a TypeError).
fn engine_options(py: Python<'_>, kw: Option<&Bound<'_, PyDict>>) -> PyResult<EngineOptions> {
    let mut precision = "f32".to_string();
    let (mut adapter, mut backend, mut adapter_class) = (None::<String>, None::<String>, None::<String>);
    let (mut conv_algo, mut autotune) = (None::<String>, None::<String>);
    let mut cache: Option<Bound<'_, PyAny>> = None;
    let (mut future_bev, mut dumps) = (false, Vec::<String>::new());
    for (k, v) in kw.into_iter().flat_map(|d| d.iter()) {
        let k: String = k.extract()?;
        let opt = |v: &Bound<'_, PyAny>| -> PyResult<Option<String>> { v.extract() };
        match k.as_str() {
            "precision" => precision = v.extract()?,
            "adapter" => adapter = opt(&v)?,
            "backend" => backend = opt(&v)?,
            "adapter_class" => adapter_class = opt(&v)?,
            "conv_algo" => conv_algo = opt(&v)?,
            "autotune" => autotune = opt(&v)?,
            "cache" => cache = Some(v),
            "future_bev" => future_bev = v.extract()?,
            "dumps" => dumps = v.extract()?,
            _ => {
                return Err(input_err(
                    py,
                    format!("unknown engine option '{k}'; the options are {}", ENGINE_OPTIONS.join(", ")),
                ))
            }
        }
    }
    let (backend, adapter_class) = (backend.as_deref(), adapter_class.as_deref());
    let (conv_algo, autotune, cache) = (conv_algo.as_deref(), autotune.as_deref(), cache.as_ref());
    let precision = precision.as_str();
    let r = |e: ssr_gpu::Error| to_py(py, e);
    let device = DeviceOptions {
        adapter,
        backend: backend.map(BackendChoice::parse).transpose().map_err(r)?,
        class: adapter_class.map(AdapterClass::parse).transpose().map_err(r)?,
        ..Default::default()
    };
    let cache = match cache {
        None => CacheDir::Default,
        Some(c) if c.is_none() => CacheDir::Default,
        Some(c) => match c.extract::<bool>() {
            Ok(true) => CacheDir::Default,
            Ok(false) => CacheDir::Off,
            Err(_) => CacheDir::Dir(
                c.extract::<PathBuf>()
                    .map_err(|_| input_err(py, "cache must be True, False, None or a directory path".into()))?,
            ),
        },
    };
    Ok(EngineOptions {
        device,
        future_bev,
        dumps,
        precision: precision.parse::<Precision>().map_err(r)?,
        cache,
        autotune: parse_opt(py, autotune, AUTOTUNE_ENV, "off", |s| s.parse::<Autotune>().map_err(|e| e.to_string()))?,
        conv_algo: parse_opt(py, conv_algo, "SSR_GPU_CONV_ALGO", "auto", |s| {
            s.parse::<ConvAlgo>().map_err(|e| e.to_string())
        })?,
    })
}

/// The model on one GPU adapter: device, compiled kernels and every weight, uploaded once.
/// Build it once and make sessions from it; it can be shared between threads.
///
/// Engine(weights, *, precision="f32", adapter=None, backend=None, adapter_class=None,
///        conv_algo=None, autotune=None, cache=None, future_bev=False, dumps=())
///
/// weights: path of a safetensors file (tools/convert_checkpoint.py), checked strictly.
/// precision: "f32" or "f16" (needs SHADER_F16).
/// adapter, backend, adapter_class, conv_algo, autotune: as the CLI's --adapter, --backend,
///   --adapter-class, --conv-algo, --autotune; None reads the same environment variables as the
///   CLI (SSR_GPU_ADAPTER, SSR_GPU_BACKEND, SSR_GPU_ADAPTER_CLASS, SSR_GPU_CONV_ALGO,
///   SSR_GPU_AUTOTUNE), else the CLI's defaults.
/// cache: None or True: the default cache directory ($SSR_GPU_CACHE_DIR, ...); False: no disk
///   cache (--no-cache); a path: that directory.
/// future_bev: also run the Future Feature Predictor (needs its weights).
/// dumps: intermediate tensors a session may return (names in ssr_gpu.DUMP_NAMES, as --dump).
///
/// Raises WeightsError (missing, corrupt or incomplete weights), DeviceError (no usable
/// adapter, missing feature), InputError (a bad option).
#[pyclass(frozen, module = "ssr_gpu", name = "Engine")]
struct PyEngine {
    engine: CoreEngine,
    dumps: Vec<String>,
}

impl PyEngine {
    fn build(py: Python<'_>, weights: PathBuf, opts: EngineOptions) -> PyResult<Self> {
        let dumps = opts.dumps.clone();
        let engine = detach_catch(py, "Engine()", move || CoreEngine::new(&weights, opts))?;
        Ok(PyEngine { engine, dumps })
    }
}

#[pymethods]
impl PyEngine {
    #[new]
    #[pyo3(signature = (weights, **options))]
    fn new(py: Python<'_>, weights: PathBuf, options: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        Self::build(py, weights, engine_options(py, options)?)
    }

    /// Engine.synthetic(seed=7, **options) -> Engine
    ///
    /// An engine on the synthetic weights `ssr-gpu demo` uses without --weights (generated from
    /// tests/golden/seed7/recipe.json with this seed; seed 7 gives the demo's and the goldens'
    /// weights). The plans are meaningless; the pipeline is the real one. Options as Engine().
    #[staticmethod]
    #[pyo3(signature = (seed=7, **options))]
    fn synthetic(py: Python<'_>, seed: u64, options: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        let opts = engine_options(py, options)?;
        let dir =
            tempfile::tempdir().map_err(|e| to_py(py, ssr_gpu::Error::io("creating a temporary directory", e)))?;
        let path = dir.path().join("weights.safetensors");
        write_synthetic(py, &path, seed)?;
        // The weights are on the device once the engine is built; the file can go.
        Self::build(py, path, opts)
    }

    /// info() -> dict
    ///
    /// The adapter and what the engine was built with, as `ssr-gpu info --json` reports them:
    /// adapter (name, backend, device_type, driver, driver_info), backend, class ("gpu" or
    /// "cpu"), class_forced, features (shader_f16, subgroups, timestamps, ...), limits, and
    /// precision, conv_algo, future_bev, dumps.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let mut v = self.engine.context().summary_json();
        // "adapter" is the name this module has documented for the chosen adapter.
        if let Some(o) = v.as_object_mut() {
            if let Some(chosen) = o.remove("chosen") {
                o.insert("adapter".into(), chosen);
            }
        }
        v["precision"] = self.engine.precision().to_string().into();
        v["conv_algo"] = self.engine.conv_algo().to_string().into();
        v["future_bev"] = self.engine.future_bev().into();
        v["dumps"] = serde_json::json!(self.dumps);
        json_to_py(py, &v)
    }

    /// memory() -> dict
    ///
    /// This process's host memory and the engine's GPU allocations, as `ssr-gpu soak` samples
    /// them: host_rss_bytes, host_hwm_bytes (VmRSS, VmHWM), gpu_allocated_bytes,
    /// gpu_reserved_bytes (the wgpu allocator's report; None where the backend has none).
    fn memory<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let (rss, hwm) = ssr_gpu::soak::host_memory();
        let report = self.engine.context().device.generate_allocator_report();
        let d = PyDict::new(py);
        d.set_item("host_rss_bytes", rss)?;
        d.set_item("host_hwm_bytes", hwm)?;
        d.set_item("gpu_allocated_bytes", report.as_ref().map(|r| r.total_allocated_bytes))?;
        d.set_item("gpu_reserved_bytes", report.as_ref().map(|r| r.total_reserved_bytes))?;
        Ok(d)
    }

    /// session(outputs=(), profile=True) -> Session
    ///
    /// A new session: one temporal stream of frames (its own previous-BEV state), starting
    /// without history. Sessions of one engine may run on different threads at the same time.
    ///
    /// outputs: tensors to return besides the trajectories: "bev" [10000, 256],
    ///   "scene_tokens" [16, 256], "token_attention" [16, 10000], "ego_fut_preds" [3, 6, 2],
    ///   "future_bev" [10000, 256] (engine built with future_bev=True), and any of the engine's
    ///   dumps= (ssr_gpu.DUMP_NAMES, returned in Outputs.dumps, as --dump writes them).
    /// profile: per-stage GPU timestamps in Outputs.timing (when the adapter has timestamps).
    #[pyo3(signature = (outputs=Vec::new(), profile=true))]
    fn session(&self, py: Python<'_>, outputs: Vec<String>, profile: bool) -> PyResult<PySession> {
        for o in &outputs {
            let known = standard_outputs().contains(&o.as_str()) || self.dumps.contains(o);
            if !known {
                let hint = if DUMP_NAMES.contains(&o.as_str()) {
                    format!("'{o}' is an intermediate: build the engine with dumps=[\"{o}\", ...] to return it")
                } else {
                    format!(
                        "available: {} and the engine's dumps ({}; names from ssr_gpu.DUMP_NAMES)",
                        standard_outputs().join(", "),
                        if self.dumps.is_empty() { "none".to_string() } else { self.dumps.join(", ") }
                    )
                };
                return Err(to_py(py, ssr_gpu::Error::InvalidArgument(format!("unknown output '{o}'; {hint}"))));
            }
            if o == "future_bev" && !self.engine.future_bev() {
                return Err(to_py(
                    py,
                    ssr_gpu::Error::InvalidArgument(
                        "output 'future_bev' needs an engine built with future_bev=True".into(),
                    ),
                ));
            }
        }
        let mut s = self.engine.session().map_err(|e| to_py(py, e))?;
        s.set_profiling(profile);
        Ok(PySession { inner: Mutex::new(s), outputs })
    }

    fn __repr__(&self) -> String {
        format!(
            "ssr_gpu.Engine({}, precision={}, conv_algo={})",
            self.engine.context().describe(),
            self.engine.precision(),
            self.engine.conv_algo()
        )
    }
}

/// The outputs a session may return besides the trajectories (always returned): every entry of
/// the engine's output table with an `Outputs` field, in table order.
fn standard_outputs() -> Vec<&'static str> {
    ssr_gpu::engine::OUTPUTS
        .iter()
        .filter(|s| s.field.is_some() && !matches!(s.name, "trajectory" | "trajectories"))
        .map(|s| s.name)
        .collect()
}

/// The shape of output `name` in the engine's output table.
fn output_shape(name: &str) -> PyResult<&'static [usize]> {
    ssr_gpu::engine::output_spec(name)
        .map(|s| s.shape)
        .ok_or_else(|| pyo3::exceptions::PyRuntimeError::new_err(format!("no output '{name}' in the engine's table")))
}

fn json_to_py<'py>(py: Python<'py>, v: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (v.to_string(),))
}

fn write_synthetic(py: Python<'_>, path: &Path, seed: u64) -> PyResult<()> {
    let mut recipe = synthetic_recipe(py)?;
    recipe.seed = seed;
    let path = path.to_path_buf();
    detach_catch(py, "write_synthetic_weights", move || {
        ssr_gpu::synthetic::write_weights_safetensors(&recipe, &path).map_err(ssr_gpu::Error::InvalidArgument)
    })
}

/// The recipe of the synthetic case (tests/golden/seed7/recipe.json, built into the module).
fn synthetic_recipe(py: Python<'_>) -> PyResult<ssr_gpu::synthetic::Recipe> {
    ssr_gpu::synthetic::Recipe::from_json_str(include_str!("../../tests/golden/seed7/recipe.json"))
        .map_err(|e| exc(py, "Error", e))
}

/// Frame `name` of the synthetic recipe, or an InputError naming the frames there are.
fn synthetic_recipe_frame(py: Python<'_>, name: &str) -> PyResult<ssr_gpu::synthetic::FrameRecipe> {
    let recipe = synthetic_recipe(py)?;
    let fr = recipe.frame(name).ok_or_else(|| {
        let names: Vec<&str> = recipe.frames.iter().map(|f| f.name.as_str()).collect();
        input_err(py, format!("no synthetic frame '{name}'; available: {}", names.join(", ")))
    })?;
    Ok(fr.clone())
}

// ---------------------------------------------------------------------------------------------
// Session

/// One temporal stream of frames (made by Engine.session()). Frames of one scene run in order;
/// a new scene_token starts without history. A session runs one frame at a time: calling run
/// from a second thread while a frame is running raises SessionBusyError (use one session per
/// thread).
#[pyclass(frozen, module = "ssr_gpu", name = "Session")]
struct PySession {
    inner: Mutex<CoreSession>,
    outputs: Vec<String>,
}

impl PySession {
    fn lock(&self) -> Result<std::sync::MutexGuard<'_, CoreSession>, String> {
        match self.inner.try_lock() {
            Ok(g) => Ok(g),
            Err(TryLockError::WouldBlock) => Err("SessionBusyError".into()),
            Err(TryLockError::Poisoned(_)) => Err("poisoned".into()),
        }
    }

    fn lock_err(py: Python<'_>, kind: &str) -> PyErr {
        if kind == "SessionBusyError" {
            exc(
                py,
                "SessionBusyError",
                "this session is running a frame on another thread; a session runs one frame at a time \
                 (use one session per thread: Engine.session())"
                    .into(),
            )
        } else {
            exc(py, "Error", "this session failed with an internal error and cannot be used; make a new one".into())
        }
    }
}

#[pymethods]
impl PySession {
    /// run(img, lidar2img, can_bus, command, scene_token=None, token=None) -> Outputs
    ///
    /// Run one frame (io.md §2) through the whole model; the GIL is released while it computes.
    ///
    /// img: float32 [6, 3, 384, 640], the six cameras normalised, resized and padded (as
    ///   read_scene gives them). A C-contiguous float32 array is read in place (no conversion);
    ///   anything else (another dtype, a strided view, a nested list) is converted with
    ///   numpy.ascontiguousarray(img, dtype=float32) first.
    /// lidar2img: float64 [6, 4, 4], per camera, for the resized image (converted likewise).
    /// can_bus: float64 [18], absolute (the session computes the deltas).
    /// command: "right" | "left" | "straight", an index 0-2 (0 right, 1 left, 2 straight), or a
    ///   one-hot array [right, left, straight].
    /// scene_token: the frame's scene; a token other than the previous frame's starts without
    ///   history. None continues the session's current scene.
    /// token: the sample token, only passed through to Outputs.token (read_scene gives it).
    ///
    /// Returns Outputs. Raises InputError (a wrong shape, a NaN or infinite value, a command that
    /// is not one of the above: the messages of `ssr-gpu infer`), SessionBusyError (the session
    /// is running a frame on another thread), NonFiniteOutputError (the model produced NaN/Inf;
    /// the history is dropped), DeviceError.
    #[pyo3(signature = (img, lidar2img, can_bus, command, scene_token=None, token=None))]
    fn run(
        &self,
        py: Python<'_>,
        img: &Bound<'_, PyAny>,
        lidar2img: &Bound<'_, PyAny>,
        can_bus: &Bound<'_, PyAny>,
        command: &Bound<'_, PyAny>,
        scene_token: Option<String>,
        token: Option<String>,
    ) -> PyResult<PyOutputs> {
        let t0 = std::time::Instant::now();
        let l2i = values::<f64>(lidar2img, "float64", "lidar2img", &[6, 4, 4])?;
        let can_bus = can_bus_arg(can_bus)?;
        let command = command_arg(command)?;
        let img = values::<f32>(img, "float32", "img", &IMG_SHAPE)?;
        let mut lidar2img = [[0.0; 16]; 6];
        for (c, m) in lidar2img.iter_mut().enumerate() {
            m.copy_from_slice(&l2i[c * 16..(c + 1) * 16]);
        }
        if let Some(w) = can_bus_rotation_warning(token.as_deref().unwrap_or("frame"), &can_bus) {
            warn(py, &w)?;
        }
        let frame = Frame { img, lidar2img, can_bus, command, scene_token: scene_token.clone() };
        let inner = &self.inner;
        let res = py.detach(|| {
            let mut guard = match inner.try_lock() {
                Ok(g) => g,
                Err(TryLockError::WouldBlock) => return Err(Err("SessionBusyError".to_string())),
                Err(TryLockError::Poisoned(_)) => return Err(Err("poisoned".to_string())),
            };
            let session: &mut CoreSession = &mut guard;
            let t = std::time::Instant::now();
            let r = match catch_unwind(AssertUnwindSafe(|| session.run(&frame))) {
                Ok(r) => r,
                Err(p) => {
                    // Whatever the frame left half-done, the next one starts without history.
                    session.reset();
                    return Err(Ok(p));
                }
            };
            Ok((r, t.elapsed().as_secs_f64() * 1e3))
        });
        let (out, engine_ms) = match res {
            Ok((r, ms)) => (r.map_err(|e| to_py(py, e))?, ms),
            Err(Ok(p)) => return Err(panic_err(py, "Session.run", p)),
            Err(Err(kind)) => return Err(Self::lock_err(py, &kind)),
        };
        let mut o = PyOutputs::new(py, out, &self.outputs, token, scene_token)?;
        o.engine_ms = engine_ms;
        o.wall_ms = t0.elapsed().as_secs_f64() * 1e3;
        Ok(o)
    }

    /// reset() -> None: forget the temporal state (the next frame starts without history).
    fn reset(&self, py: Python<'_>) -> PyResult<()> {
        let mut g = self.lock().map_err(|k| Self::lock_err(py, &k))?;
        g.reset();
        Ok(())
    }

    /// Whether the next frame of the same scene would use the previous frame's BEV.
    #[getter]
    fn has_history(&self, py: Python<'_>) -> PyResult<bool> {
        Ok(self.lock().map_err(|k| Self::lock_err(py, &k))?.has_history())
    }

    /// The scene token of the last frame (None at the start and after a reset or a failed frame).
    #[getter]
    fn scene_token(&self, py: Python<'_>) -> PyResult<Option<String>> {
        Ok(self.lock().map_err(|k| Self::lock_err(py, &k))?.scene_token().map(str::to_string))
    }

    /// The outputs this session returns besides the trajectories (Engine.session(outputs=)).
    #[getter]
    fn outputs(&self) -> Vec<String> {
        self.outputs.clone()
    }
}

// ---------------------------------------------------------------------------------------------
// Outputs

/// What one frame produced (io.md §3). Arrays are float32 numpy arrays owned by this object.
///
/// trajectory: [6, 2] the selected command's plan, cumulative positions (m, ego frame: x right,
///   y forward), 0.5 s apart.
/// trajectories: [3, 6, 2] the plans of all three commands (right, left, straight).
/// command, command_index: the command used ("right", 0 / "left", 1 / "straight", 2).
/// history: whether the frame used the previous frame's BEV.
/// timing: {stage: GPU ms}, passes of one stage summed (as `ssr-gpu bench` reports them);
///   empty when profiling is off or the adapter has no timestamps.
/// wall_ms: host wall-clock time of the whole run() call (input conversion, the engine, the
///   output arrays); engine_ms: the part inside the engine (what `ssr-gpu infer` times).
/// bev, scene_tokens, token_attention, ego_fut_preds, future_bev: when named in
///   Engine.session(outputs=...), else None.
/// dumps: {name: array} of the requested intermediates (as --dump writes them).
/// token, scene_token: as passed to run().
#[pyclass(frozen, get_all, module = "ssr_gpu", name = "Outputs")]
struct PyOutputs {
    trajectory: Py<PyAny>,
    trajectories: Py<PyAny>,
    command: String,
    command_index: usize,
    history: bool,
    timing: Py<PyDict>,
    wall_ms: f64,
    engine_ms: f64,
    bev: Option<Py<PyAny>>,
    scene_tokens: Option<Py<PyAny>>,
    token_attention: Option<Py<PyAny>>,
    ego_fut_preds: Option<Py<PyAny>>,
    future_bev: Option<Py<PyAny>>,
    dumps: Py<PyDict>,
    token: Option<String>,
    scene_token: Option<String>,
}

impl PyOutputs {
    fn new(
        py: Python<'_>,
        mut o: CoreOutputs,
        wanted: &[String],
        token: Option<String>,
        scene_token: Option<String>,
    ) -> PyResult<Self> {
        let want = |n: &str| wanted.iter().any(|w| w == n);
        let timing = PyDict::new(py);
        let mut stages: Vec<(String, f64)> = Vec::new();
        for (name, ns) in &o.stage_ns {
            match stages.iter_mut().find(|(n, _)| n == name) {
                Some(e) => e.1 += *ns as f64 * 1e-6,
                None => stages.push((name.clone(), *ns as f64 * 1e-6)),
            }
        }
        for (n, ms) in stages {
            timing.set_item(n, ms)?;
        }
        let opt = |n: &str, v: &mut Vec<f32>| -> PyResult<Option<Py<PyAny>>> {
            if want(n) {
                Ok(Some(array(py, std::mem::take(v), output_shape(n)?)?))
            } else {
                Ok(None)
            }
        };
        let bev = opt("bev", &mut o.bev)?;
        let scene_tokens = opt("scene_tokens", &mut o.scene_tokens)?;
        let token_attention = opt("token_attention", &mut o.token_attention)?;
        let ego_fut_preds = opt("ego_fut_preds", &mut o.ego_fut_preds)?;
        let future_bev = match o.future_bev.take() {
            Some(mut f) => opt("future_bev", &mut f)?,
            None => None,
        };
        let dumps = PyDict::new(py);
        let mut taken: HashMap<String, (Vec<usize>, Vec<f32>)> = std::mem::take(&mut o.dumps);
        for w in wanted {
            if let Some((shape, v)) = taken.remove(w) {
                dumps.set_item(w, array(py, v, &shape)?)?;
            }
        }
        let command = Command::from_index(o.k_cmd).map_or("?", Command::name).to_string();
        Ok(PyOutputs {
            trajectory: array(py, o.trajectory, output_shape("trajectory")?)?,
            trajectories: array(py, o.trajectories, output_shape("trajectories")?)?,
            command,
            command_index: o.k_cmd,
            history: o.history,
            timing: timing.unbind(),
            wall_ms: 0.0,
            engine_ms: 0.0,
            bev,
            scene_tokens,
            token_attention,
            ego_fut_preds,
            future_bev,
            dumps: dumps.unbind(),
            token,
            scene_token,
        })
    }
}

#[pymethods]
impl PyOutputs {
    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let end = self.trajectory.bind(py).call_method1("__getitem__", (5,))?.call_method0("tolist")?;
        Ok(format!(
            "ssr_gpu.Outputs(command={:?}, history={}, plan end {}, {:.0} ms)",
            self.command, self.history, end, self.wall_ms
        ))
    }
}

// ---------------------------------------------------------------------------------------------
// scenes, bundles, eval, route

/// The frames of a scene directory (io.md §4), decoded and pre-processed exactly as
/// `ssr-gpu export` / `infer --scene` do (libjpeg-turbo, bit for bit). Iterate it: each item is
/// a dict with img, lidar2img, can_bus, command (one-hot float32), scene_token and token, so
/// that `session.run(**frame)` runs it. len() is the frame count.
#[pyclass(module = "ssr_gpu", name = "SceneReader")]
struct PySceneReader {
    scene: Scene,
    next: usize,
}

#[pymethods]
impl PySceneReader {
    fn __iter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    fn __next__<'py>(&mut self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let i = self.next;
        if i >= self.scene.frames.len() {
            return Ok(None);
        }
        self.next += 1;
        let scene = &self.scene;
        let lf = detach_catch(py, "read_scene", || ssr_gpu::io::preprocess::load_frame(scene, i, false))?;
        let token = scene.frames[i].token.clone();
        if let Some(w) = can_bus_rotation_warning(&format!("frame {i} ({token})"), &lf.frame.can_bus) {
            warn(py, &w)?;
        }
        Ok(Some(frame_dict(py, lf.frame, Some(&token))?))
    }

    fn __len__(&self) -> usize {
        self.scene.frames.len()
    }

    /// The sample tokens of the scene's frames, in order.
    #[getter]
    fn tokens(&self) -> Vec<String> {
        self.scene.frames.iter().map(|f| f.token.clone()).collect()
    }
}

/// read_scene(scene_dir) -> SceneReader
///
/// A scene directory (or its scene.json), read lazily: iterate it for one dict per frame
/// (img, lidar2img, can_bus, command, scene_token, token), decoded as `ssr-gpu export`
/// decodes them, usable as `session.run(**frame)`. Raises InputError / FileError on a bad scene.
#[pyfunction]
fn read_scene(py: Python<'_>, scene_dir: PathBuf) -> PyResult<PySceneReader> {
    let scene = detach_catch(py, "read_scene", move || Scene::load(&scene_dir))?;
    Ok(PySceneReader { scene, next: 0 })
}

/// read_frame_bundle(path) -> dict
///
/// A frame bundle (io.md §2, what `ssr-gpu export` writes and `infer --tensors` reads), checked
/// as the CLI checks it, as a dict usable as `session.run(**frame)`.
#[pyfunction]
fn read_frame_bundle<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let f = detach_catch(py, "read_frame_bundle", move || ssr_gpu::io::frame_bundle::read_frame_bundle(&path))?;
    frame_dict(py, f, None)
}

/// synthetic_frame(name="frame1", seed=7) -> dict
///
/// A synthetic input frame of tests/golden/seed7/recipe.json ("frame1", "frame2", "frame3"), the
/// frames `ssr-gpu bench` runs without --tensors, as a dict usable as `session.run(**frame)`.
#[pyfunction]
#[pyo3(signature = (name="frame1", seed=7))]
fn synthetic_frame<'py>(py: Python<'py>, name: &str, seed: u64) -> PyResult<Bound<'py, PyDict>> {
    let fr = synthetic_recipe_frame(py, name)?;
    let d = detach_catch(py, "synthetic_frame", move || {
        ssr_gpu::synthetic::generate_frame(&fr, seed).map_err(ssr_gpu::Error::InvalidArgument)
    })?;
    let token = d.token.clone();
    frame_dict(py, Frame::from(d), Some(&token))
}

/// write_synthetic_frame(path, name="frame1", seed=7) -> None
///
/// Write synthetic frame `name` as a frame bundle (io.md §2) to `path`, byte for byte as the Rust
/// tests and tools/make_case.py write it; `ssr-gpu infer --tensors` reads it.
#[pyfunction]
#[pyo3(signature = (path, name="frame1", seed=7))]
fn write_synthetic_frame(py: Python<'_>, path: PathBuf, name: &str, seed: u64) -> PyResult<()> {
    let fr = synthetic_recipe_frame(py, name)?;
    detach_catch(py, "write_synthetic_frame", move || {
        let f = ssr_gpu::synthetic::generate_frame(&fr, seed).map_err(ssr_gpu::Error::InvalidArgument)?;
        ssr_gpu::synthetic::write_frame_safetensors(&f, &path).map_err(ssr_gpu::Error::InvalidArgument)
    })
}

/// write_synthetic_weights(path, seed=7) -> None
///
/// Write the synthetic weights file (all keys, full size; what `ssr-gpu demo` generates without
/// --weights and tools/make_case.py writes) to `path`.
#[pyfunction]
#[pyo3(name = "write_synthetic_weights", signature = (path, seed=7))]
fn write_synthetic_weights(py: Python<'_>, path: PathBuf, seed: u64) -> PyResult<()> {
    write_synthetic(py, &path, seed)
}

/// evaluate(predictions, scene_dirs) -> dict
///
/// The open-loop metrics of `ssr-gpu eval --predictions` (L2 and collision rates per horizon,
/// overall and per command; ssr-head.md §6), as the JSON `eval --out` writes, as a dict.
///
/// predictions: {sample token: plan}, a plan being a [6, 2] array-like (cumulative positions,
///   e.g. Outputs.trajectory) or an Outputs.
/// scene_dirs: a scene directory (or its scene.json) whose frames carry `gt`, or a list of them.
#[pyfunction]
fn evaluate<'py>(
    py: Python<'py>,
    predictions: &Bound<'py, PyDict>,
    scene_dirs: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let scenes: Vec<PathBuf> = match scene_dirs.extract::<PathBuf>() {
        Ok(p) => vec![p],
        Err(_) => scene_dirs
            .extract::<Vec<PathBuf>>()
            .map_err(|_| input_err(py, "scene_dirs must be a path or a list of paths".into()))?,
    };
    let mut preds = ssr_gpu::eval::Predictions { path: PathBuf::from("<python predictions>"), ..Default::default() };
    for (k, v) in predictions.iter() {
        let token: String = k.extract().map_err(|_| input_err(py, format!("prediction key {k} is not a str token")))?;
        let plan = match v.getattr("trajectory") {
            Ok(t) if !v.is_instance_of::<PyDict>() => t,
            _ => v,
        };
        let xy = values::<f64>(&plan, "float64", &format!("prediction '{token}'"), &[6, 2])?;
        if let Some(i) = xy.iter().position(|x| !x.is_finite()) {
            return Err(input_err(py, format!("prediction '{token}': value {i} is {} (must be finite)", xy[i])));
        }
        let traj: [[f64; 2]; 6] = std::array::from_fn(|t| [xy[2 * t], xy[2 * t + 1]]);
        preds.order.push(token.clone());
        preds.by_token.insert(token, traj);
    }
    let report =
        match py.detach(|| catch_unwind(AssertUnwindSafe(|| ssr_gpu::eval::evaluate_predictions(&preds, &scenes)))) {
            Ok(r) => r.map_err(|e| match e {
                ssr_gpu::eval::EvalError::Io { .. } => exc(py, "FileError", e.to_string()),
                _ => exc(py, "InputError", e.to_string()),
            })?,
            Err(p) => return Err(panic_err(py, "evaluate", p)),
        };
    json_to_py(py, &ssr_gpu::eval::to_json(&report))
}

/// command_from_route(route_xy, can_bus) -> str
///
/// The navigation command ("right", "left" or "straight") for an ego following a route, by the
/// rule the nuScenes converter applies to the ground-truth future (tools/export_nuscenes.py
/// command_from_future, VAD's): the route point at an arc length of speed × 3 s beyond the ego's
/// projection onto the route, in the ego frame; ≥ 2 m to the right → "right", ≥ 2 m to the left
/// → "left", else "straight". route_xy: [N, 2] polyline in the global frame (m), N ≥ 2; can_bus:
/// the frame's absolute [18] can_bus (position in slots 0-1, velocity 13-14, yaw 16 in rad).
/// Raises InputError on a route that is too short, has fewer than 2 points or non-finite values.
/// route_lookahead() gives the numbers behind the answer.
#[pyfunction]
fn command_from_route(py: Python<'_>, route_xy: &Bound<'_, PyAny>, can_bus: &Bound<'_, PyAny>) -> PyResult<String> {
    Ok(route(py, route_xy, can_bus)?.command.name().to_string())
}

/// route_lookahead(route_xy, can_bus) -> dict
///
/// command_from_route's answer with its numbers: command, lateral_m (to the right),
/// forward_m, lookahead_m (speed × 3 s) and target_xy (the global look-ahead point).
#[pyfunction]
fn route_lookahead<'py>(
    py: Python<'py>,
    route_xy: &Bound<'py, PyAny>,
    can_bus: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyDict>> {
    let r = route(py, route_xy, can_bus)?;
    let d = PyDict::new(py);
    d.set_item("command", r.command.name())?;
    d.set_item("lateral_m", r.lateral_m)?;
    d.set_item("forward_m", r.forward_m)?;
    d.set_item("lookahead_m", r.lookahead_m)?;
    d.set_item("target_xy", (r.target_xy[0], r.target_xy[1]))?;
    Ok(d)
}

fn route(
    py: Python<'_>,
    route_xy: &Bound<'_, PyAny>,
    can_bus: &Bound<'_, PyAny>,
) -> PyResult<ssr_gpu::io::route::RouteCommand> {
    let a = contiguous::<f64>(route_xy, "float64", "route_xy")?;
    let shape = a.shape().to_vec();
    if shape.len() != 2 || shape[1] != 2 {
        return Err(input_err(py, format!("route_xy has shape {shape:?}, expected [N, 2]")));
    }
    let v = a.readonly().as_slice().map_err(|e| input_err(py, format!("route_xy: {e}")))?.to_vec();
    let pts: Vec<[f64; 2]> = v.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
    let cb = can_bus_arg(can_bus)?;
    ssr_gpu::io::route::command_from_route(&pts, &cb).map_err(|e| to_py(py, e))
}

/// read_route(path) -> numpy.ndarray
///
/// A route file, JSON {"route_xy": [[x, y], ...]} (global frame, m, at least 2 points), as a
/// float64 [N, 2] array; the format `ssr-gpu infer --route` reads.
#[pyfunction]
fn read_route(py: Python<'_>, path: PathBuf) -> PyResult<Py<PyAny>> {
    let pts = ssr_gpu::io::route::read_route(&path).map_err(|e| to_py(py, e))?;
    let n = pts.len();
    array(py, pts.into_iter().flatten().collect::<Vec<f64>>(), &[n, 2])
}

#[pymodule]
#[pyo3(name = "_native")]
fn native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyEngine>()?;
    m.add_class::<PySession>()?;
    m.add_class::<PyOutputs>()?;
    m.add_class::<PySceneReader>()?;
    m.add_function(wrap_pyfunction!(read_scene, m)?)?;
    m.add_function(wrap_pyfunction!(read_frame_bundle, m)?)?;
    m.add_function(wrap_pyfunction!(synthetic_frame, m)?)?;
    m.add_function(wrap_pyfunction!(write_synthetic_weights, m)?)?;
    m.add_function(wrap_pyfunction!(write_synthetic_frame, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add_function(wrap_pyfunction!(command_from_route, m)?)?;
    m.add_function(wrap_pyfunction!(route_lookahead, m)?)?;
    m.add_function(wrap_pyfunction!(read_route, m)?)?;
    m.add("IMG_SHAPE", IMG_SHAPE.to_vec())?;
    m.add("DUMP_NAMES", DUMP_NAMES.to_vec())?;
    m.add("OUTPUT_NAMES", standard_outputs())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
