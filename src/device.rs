//! The device context: adapter choice, the capabilities the engine uses, and device errors.
//!
//! Everything that talks to wgpu about *which* GPU and *what it can do* lives here, so that the
//! rest of the engine only sees a [`GpuContext`] with a [`Capabilities`] summary.

use std::fmt;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use crate::error::{Error, Result};

/// Environment variable naming the adapter (case-insensitive substring of the adapter name).
pub const ADAPTER_ENV: &str = "SSR_GPU_ADAPTER";
/// Environment variable forcing the backend (`vulkan`, `metal`, `dx12`, `gl`); `WGPU_BACKEND` is
/// also honoured for compatibility with wgpu tooling.
pub const BACKEND_ENV: &str = "SSR_GPU_BACKEND";
/// Environment variable forcing the adapter class (`cpu` or `gpu`), see [`DeviceOptions::class`].
pub const ADAPTER_CLASS_ENV: &str = "SSR_GPU_ADAPTER_CLASS";
/// Environment variable naming the backend the picked adapter must be on (`Vulkan`, `Metal`,
/// `Dx12`, `Gl`, case-insensitive): any other is an [`Error::NoAdapter`] instead of a run on it.
/// The test suite sets it so that no test runs on a fallback backend unnoticed.
pub const REQUIRE_BACKEND_ENV: &str = "SSR_GPU_REQUIRE_BACKEND";

/// How to pick the adapter.
#[derive(Clone, Debug, Default)]
pub struct DeviceOptions {
    /// Case-insensitive substring of the adapter name; `None` reads [`ADAPTER_ENV`].
    pub adapter: Option<String>,
    /// Backend to use; `None` reads [`BACKEND_ENV`] / `WGPU_BACKEND`, else the primary backends
    /// (Vulkan, Metal, DX12) and GL only when none of those has an adapter.
    pub backend: Option<BackendChoice>,
    /// Request exactly these device limits instead of the engine's own choice (which is the
    /// engine's needs, raised where the adapter allows). Limits beyond the adapter's, or below
    /// what the engine needs, are an [`Error::AdapterLimit`]; tests use this to force faults and
    /// to stand in for a smaller adapter.
    pub limits: Option<wgpu::Limits>,
    /// Use this adapter class's tiles and code paths whatever the device type (`None` reads
    /// [`ADAPTER_CLASS_ENV`], else the class follows the device type: CPU devices are
    /// [`AdapterClass::Cpu`], everything else [`AdapterClass::Gpu`]). `Gpu` on lavapipe runs the
    /// configuration a real GPU runs, so it can be exercised (and checked against the goldens)
    /// on any machine.
    pub class: Option<AdapterClass>,
    /// Open no real adapter but wgpu's noop backend standing in for the one described (see
    /// [`SimulatedAdapter`]): for listing and checking the shaders an engine builds for hardware
    /// that is not here. The other fields except `class` and `limits`, and the environment, are
    /// ignored.
    pub simulate: Option<SimulatedAdapter>,
    /// The backend the picked adapter must be on (any other is an [`Error::NoAdapter`]); `None`
    /// reads [`REQUIRE_BACKEND_ENV`]. A test that runs on a backend of its own choosing (GL) says
    /// so here, since the suite's environment requires Vulkan of everything else.
    pub required_backend: Option<BackendChoice>,
}

/// An adapter that is not there, stood in for by wgpu's noop backend. It reports this device type,
/// these features, subgroup sizes and limits, so an engine opened on it picks exactly the adapter
/// class, tiles and shader variants it would pick on that hardware. wgpu still validates every
/// buffer, bind group and pipeline, but nothing executes: a plan refuses to run on it
/// ([`GpuContext::check_executes`]).
#[derive(Clone, Debug)]
pub struct SimulatedAdapter {
    pub device_type: wgpu::DeviceType,
    pub features: wgpu::Features,
    /// Smallest and largest subgroup size (equal: one fixed size).
    pub subgroup_sizes: (u32, u32),
    pub limits: wgpu::Limits,
}

impl SimulatedAdapter {
    /// Mesa lavapipe 22.3 on x86-64 with AVX2, as measured for this project: a CPU device with
    /// SHADER_F16 and subgroups of exactly 8 lanes (its 256-bit vectors), 32 KiB of workgroup
    /// storage and 32 storage buffers per stage.
    pub fn lavapipe() -> Self {
        Self {
            device_type: wgpu::DeviceType::Cpu,
            features: wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP | wgpu::Features::SUBGROUP_BARRIER,
            subgroup_sizes: (8, 8),
            limits: Self::engine_limits(32768, 32),
        }
    }

    /// A CPU device without subgroups (llvmpipe through GL, WARP): the CPU tiles without the
    /// subgroup broadcast. With SHADER_F16, so its f16 variants are listed too.
    pub fn cpu_without_subgroups() -> Self {
        Self { features: wgpu::Features::SHADER_F16, subgroup_sizes: (4, 128), ..Self::lavapipe() }
    }

    /// A discrete GPU with SHADER_F16 and subgroups of 32 to 64 lanes (a size that varies, as on
    /// AMD), at the WebGPU default compute limits raised to what the engine requests.
    pub fn discrete_gpu() -> Self {
        Self {
            device_type: wgpu::DeviceType::DiscreteGpu,
            features: wgpu::Features::SHADER_F16 | wgpu::Features::SUBGROUP | wgpu::Features::SUBGROUP_BARRIER,
            subgroup_sizes: (32, 64),
            limits: Self::engine_limits(32768, 16),
        }
    }

    fn engine_limits(workgroup_storage: u32, storage_buffers: u32) -> wgpu::Limits {
        wgpu::Limits {
            max_storage_buffer_binding_size: RequiredLimits::STORAGE_BINDING,
            max_buffer_size: 1 << 31,
            max_storage_buffers_per_shader_stage: storage_buffers,
            max_compute_workgroup_storage_size: workgroup_storage,
            max_compute_invocations_per_workgroup: 1024,
            max_compute_workgroup_size_x: 1024,
            max_compute_workgroup_size_y: 1024,
            max_compute_workgroup_size_z: 64,
            ..wgpu::Limits::default()
        }
    }
}

/// A backend the user can force.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendChoice {
    Vulkan,
    Metal,
    Dx12,
    Gl,
}

impl BackendChoice {
    pub fn parse(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "vulkan" | "vk" => Ok(Self::Vulkan),
            "metal" | "mtl" => Ok(Self::Metal),
            "dx12" | "d3d12" => Ok(Self::Dx12),
            "gl" | "gles" | "opengl" => Ok(Self::Gl),
            other => Err(Error::InvalidArgument(format!(
                "unknown backend '{other}': expected one of vulkan, metal, dx12, gl"
            ))),
        }
    }

    fn backends(self) -> wgpu::Backends {
        match self {
            Self::Vulkan => wgpu::Backends::VULKAN,
            Self::Metal => wgpu::Backends::METAL,
            Self::Dx12 => wgpu::Backends::DX12,
            Self::Gl => wgpu::Backends::GL,
        }
    }
}

/// The optional features the engine can use, and the limits it relies on.
#[derive(Clone, Debug)]
pub struct Capabilities {
    pub shader_f16: bool,
    pub subgroups: bool,
    /// The subgroup size where the adapter has subgroups of one fixed size (lavapipe: 8, the
    /// width of its SIMD vectors); None where it has none or where the size may vary.
    pub fixed_subgroup_size: Option<u32>,
    pub timestamps: bool,
    /// Timestamp writes between dispatches of one pass (per-op/per-stage timing).
    pub timestamps_inside_passes: bool,
    pub pipeline_cache: bool,
    pub max_storage_buffer_binding_size: u64,
    pub max_buffer_size: u64,
    pub max_storage_buffers_per_shader_stage: u32,
    pub max_compute_workgroup_storage_size: u32,
    pub max_compute_invocations_per_workgroup: u32,
    pub max_compute_workgroups_per_dimension: u32,
    pub min_uniform_buffer_offset_alignment: u32,
    pub min_storage_buffer_offset_alignment: u32,
    pub timestamp_period_ns: f32,
}

/// Adapter class, which decides kernel tile shapes (a CPU rasteriser wants big per-invocation tiles,
/// a real GPU wants many small ones).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AdapterClass {
    Gpu,
    Cpu,
}

impl AdapterClass {
    /// The class of a device type: CPU rasterisers (lavapipe, SwiftShader, WARP) are `Cpu`.
    pub fn of(device_type: wgpu::DeviceType) -> Self {
        match device_type {
            wgpu::DeviceType::Cpu => AdapterClass::Cpu,
            _ => AdapterClass::Gpu,
        }
    }

    pub fn parse(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "gpu" => Ok(Self::Gpu),
            "cpu" => Ok(Self::Cpu),
            other => Err(Error::InvalidArgument(format!("unknown adapter class '{other}': expected gpu or cpu"))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            AdapterClass::Gpu => "gpu",
            AdapterClass::Cpu => "cpu",
        }
    }
}

/// Minimum limits the engine needs; anything below is reported as [`Error::AdapterLimit`].
/// These are requested exactly (not the adapter's maxima), so that a run on a big GPU behaves like
/// a run on a small one.
pub(crate) struct RequiredLimits;

impl RequiredLimits {
    /// Largest single binding in the model: on CPU adapters layer2's first 3×3/2 patch matrix,
    /// 6 x 48 x 80 x 1152 f32 = 106.2 MB (`conv2d::conv2d` keeps the conv kernel where the patches
    /// would not fit); elsewhere the stem/layer1 activations, 6 x 256 x 96 x 160 f32 = 94.4 MB.
    /// 128 MiB is the WebGPU default and what lavapipe offers.
    pub const STORAGE_BINDING: u64 = 128 << 20;
    pub const BUFFER_SIZE: u64 = 128 << 20;
    pub const STORAGE_BUFFERS_PER_STAGE: u32 = 8;
    pub const WORKGROUP_STORAGE: u32 = 16384;
    pub const INVOCATIONS_PER_WORKGROUP: u32 = 256;
}

/// The limits in `l` below [`RequiredLimits`], one line each (`have` says whose limits they are).
fn unmet_needs(l: &wgpu::Limits, have: &str) -> Vec<String> {
    let mut missing = Vec::new();
    let mut need = |name: &str, got: u64, want: u64| {
        if got < want {
            missing.push(format!("{name}: need {want}, {have} {got}"));
        }
    };
    need("max_storage_buffer_binding_size", l.max_storage_buffer_binding_size, RequiredLimits::STORAGE_BINDING);
    need("max_buffer_size", l.max_buffer_size, RequiredLimits::BUFFER_SIZE);
    need(
        "max_storage_buffers_per_shader_stage",
        l.max_storage_buffers_per_shader_stage as u64,
        RequiredLimits::STORAGE_BUFFERS_PER_STAGE as u64,
    );
    need(
        "max_compute_workgroup_storage_size",
        l.max_compute_workgroup_storage_size as u64,
        RequiredLimits::WORKGROUP_STORAGE as u64,
    );
    need(
        "max_compute_invocations_per_workgroup",
        l.max_compute_invocations_per_workgroup as u64,
        RequiredLimits::INVOCATIONS_PER_WORKGROUP as u64,
    );
    missing
}

/// One wgpu device and queue, with what we learned about the adapter and the error sinks that turn
/// wgpu's asynchronous errors into typed [`Error`]s.
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter_info: wgpu::AdapterInfo,
    pub caps: Capabilities,
    pub class: AdapterClass,
    errors: Arc<Mutex<Vec<String>>>,
    lost: Arc<Mutex<Option<String>>>,
    lost_flag: Arc<AtomicBool>,
    /// Queue submits so far ([`GpuContext::submit`] is the only place that submits).
    submits: AtomicU64,
    // Keep the instance and adapter alive for the device's lifetime.
    _adapter: wgpu::Adapter,
    _instance: wgpu::Instance,
}

impl fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.adapter_info.name)
            .field("backend", &self.adapter_info.backend)
            .finish()
    }
}

/// A short description of one adapter, as `ssr-gpu info` prints it.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub driver_info: String,
}

impl From<&wgpu::AdapterInfo> for AdapterSummary {
    fn from(i: &wgpu::AdapterInfo) -> Self {
        Self {
            name: i.name.clone(),
            backend: format!("{:?}", i.backend),
            device_type: format!("{:?}", i.device_type),
            driver: i.driver.clone(),
            driver_info: i.driver_info.clone(),
        }
    }
}

fn type_rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    }
}

fn env_nonempty(name: &str) -> Option<String> {
    std::env::var(name).ok().filter(|s| !s.trim().is_empty())
}

/// The instance flags of a release build in every build, so that a test build writes the same
/// SPIR-V as the release binaries. wgpu's debug-build default adds `DEBUG` (naga embeds the WGSL
/// and line info in the SPIR-V), which changes every shader's key in Mesa's on-disk cache, so a
/// release run after the tests (bench, the Python module) would JIT-compile every pipeline again
/// (tests/README.md, session 12). `WGPU_DEBUG=1` and `WGPU_VALIDATION=1` still turn them on.
fn instance_flags() -> wgpu::InstanceFlags {
    wgpu::InstanceFlags::VALIDATION_INDIRECT_CALL.with_env()
}

fn make_instance(backends: wgpu::Backends) -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends,
        flags: instance_flags(),
        ..wgpu::InstanceDescriptor::new_without_display_handle()
    })
}

/// All adapters visible on the given backends (both primary and GL when `backends` is `None`).
pub fn enumerate_adapters(backend: Option<BackendChoice>) -> Vec<AdapterSummary> {
    let backends = backend.map(|b| b.backends()).unwrap_or(wgpu::Backends::PRIMARY | wgpu::Backends::GL);
    let instance = make_instance(backends);
    pollster::block_on(instance.enumerate_adapters(backends))
        .iter()
        .map(|a| AdapterSummary::from(&a.get_info()))
        .collect()
}

/// `required` (else [`REQUIRE_BACKEND_ENV`]), when set: the adapter must be on that backend.
fn check_required_backend(info: &wgpu::AdapterInfo, required: Option<BackendChoice>) -> Result<()> {
    let want = match required {
        Some(b) => format!("{b:?}"),
        None => match env_nonempty(REQUIRE_BACKEND_ENV) {
            Some(w) => w,
            None => return Ok(()),
        },
    };
    let have = format!("{:?}", info.backend);
    if have.eq_ignore_ascii_case(want.trim()) {
        return Ok(());
    }
    Err(Error::NoAdapter(format!(
        "{REQUIRE_BACKEND_ENV}={want}, but the adapter picked is '{}' on {have}; install a {want} driver \
         (without a GPU: Mesa's lavapipe, apt-get install -y mesa-vulkan-drivers libvulkan1) or unset \
         {REQUIRE_BACKEND_ENV}",
        info.name
    )))
}

impl GpuContext {
    /// Pick an adapter and open a device on it.
    ///
    /// Order of preference: discrete GPU, integrated, virtual, CPU (Mesa lavapipe). A name filter
    /// (option or [`ADAPTER_ENV`]) picks among all adapters of the chosen backends. With no forced
    /// backend only the primary backends are tried first; GL is a last resort because it lacks f16
    /// and subgroups (a warning is logged when it is used).
    pub fn new(opts: &DeviceOptions) -> Result<Self> {
        // A simulated adapter is described by the options alone (no environment).
        if let Some(sim) = &opts.simulate {
            return Self::simulated(sim, opts.limits.as_ref(), opts.class);
        }
        let class = match opts.class {
            Some(c) => Some(c),
            None => env_nonempty(ADAPTER_CLASS_ENV).map(|s| AdapterClass::parse(&s)).transpose()?,
        };
        let backend = match &opts.backend {
            Some(b) => Some(*b),
            None => match env_nonempty(BACKEND_ENV).or_else(|| env_nonempty("WGPU_BACKEND")) {
                Some(s) => Some(BackendChoice::parse(&s)?),
                None => None,
            },
        };
        let name_filter = opts.adapter.clone().or_else(|| env_nonempty(ADAPTER_ENV));

        let tries: Vec<wgpu::Backends> = match backend {
            Some(b) => vec![b.backends()],
            None => vec![wgpu::Backends::PRIMARY, wgpu::Backends::GL],
        };
        let mut seen: Vec<AdapterSummary> = Vec::new();
        for backends in tries {
            let instance = make_instance(backends);
            let mut adapters = pollster::block_on(instance.enumerate_adapters(backends));
            seen.extend(adapters.iter().map(|a| AdapterSummary::from(&a.get_info())));
            if let Some(filter) = &name_filter {
                let f = filter.to_lowercase();
                adapters.retain(|a| a.get_info().name.to_lowercase().contains(&f));
            }
            adapters.sort_by_key(|a| type_rank(a.get_info().device_type));
            if let Some(adapter) = adapters.into_iter().next() {
                check_required_backend(&adapter.get_info(), opts.required_backend)?;
                if adapter.get_info().backend == wgpu::Backend::Gl && backend.is_none() {
                    log::warn!(
                        "no Vulkan/Metal/DX12 adapter found; falling back to GL ({}), which has no f16 \
                         or subgroups. On Linux install mesa-vulkan-drivers and libvulkan1.",
                        adapter.get_info().name
                    );
                }
                return Self::open(instance, adapter, opts.limits.as_ref(), class, None);
            }
        }
        let list = if seen.is_empty() {
            "none".to_string()
        } else {
            seen.iter()
                .map(|a| format!("'{}' ({}, {})", a.name, a.backend, a.device_type))
                .collect::<Vec<_>>()
                .join(", ")
        };
        Err(Error::NoAdapter(match name_filter {
            Some(f) => {
                format!("no adapter name contains '{f}' (set by --adapter or {ADAPTER_ENV}); adapters seen: {list}")
            }
            None => format!(
                "no GPU adapter found (adapters seen: {list}). On Linux without a GPU install Mesa's \
                 software Vulkan: apt-get install -y mesa-vulkan-drivers libvulkan1"
            ),
        }))
    }

    /// A context on wgpu's noop backend reporting `sim`'s properties ([`DeviceOptions::simulate`]).
    fn simulated(
        sim: &SimulatedAdapter,
        requested: Option<&wgpu::Limits>,
        class: Option<AdapterClass>,
    ) -> Result<Self> {
        let noop = wgpu::NoopBackendOptions {
            enable: true,
            limits: Some(sim.limits.clone()),
            features: Some(sim.features),
            device_type: Some(sim.device_type),
            subgroup_min_size: Some(sim.subgroup_sizes.0),
            subgroup_max_size: Some(sim.subgroup_sizes.1),
        };
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::NOOP,
            flags: instance_flags(),
            backend_options: wgpu::BackendOptions { noop, ..Default::default() },
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        let adapter = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::NOOP))
            .into_iter()
            .next()
            .ok_or_else(|| Error::NoAdapter("wgpu's noop backend has no adapter (built without it?)".into()))?;
        // wgpu 30's noop adapter reports itself as a CPU whatever NoopBackendOptions::device_type
        // says (the option is read but not used), so the device type is set here.
        Self::open(instance, adapter, requested, class, Some(sim.device_type))
    }

    /// Open a device on `adapter`; `device_type` replaces the adapter's own report of its type.
    fn open(
        instance: wgpu::Instance,
        adapter: wgpu::Adapter,
        requested: Option<&wgpu::Limits>,
        class: Option<AdapterClass>,
        device_type: Option<wgpu::DeviceType>,
    ) -> Result<Self> {
        let mut info = adapter.get_info();
        info.device_type = device_type.unwrap_or(info.device_type);
        let al = adapter.limits();
        let af = adapter.features();

        // Check the limits we rely on, naming each one that is missing.
        let missing = unmet_needs(&al, "adapter offers");
        if !missing.is_empty() {
            return Err(Error::AdapterLimit { adapter: info.name.clone(), details: missing.join("; ") });
        }

        // Request exactly what we use: defaults raised to our needs (and to the adapter's workgroup
        // storage, which larger tiles may use).
        let limits = wgpu::Limits {
            max_storage_buffer_binding_size: RequiredLimits::STORAGE_BINDING,
            max_buffer_size: al.max_buffer_size.min(1 << 31),
            max_storage_buffers_per_shader_stage: al.max_storage_buffers_per_shader_stage.min(16),
            max_compute_workgroup_storage_size: al.max_compute_workgroup_storage_size.min(32768),
            max_compute_invocations_per_workgroup: al.max_compute_invocations_per_workgroup.min(1024),
            max_compute_workgroup_size_x: al.max_compute_workgroup_size_x.min(1024),
            max_compute_workgroup_size_y: al.max_compute_workgroup_size_y.min(1024),
            max_compute_workgroup_size_z: al.max_compute_workgroup_size_z.min(64),
            max_compute_workgroups_per_dimension: al.max_compute_workgroups_per_dimension,
            max_bind_groups: 4,
            ..wgpu::Limits::downlevel_defaults()
        }
        .using_alignment(al.clone());
        let limits = match requested {
            None => limits,
            Some(l) => {
                let mut over = Vec::new();
                l.check_limits_with_fail_fn(&al, false, |name, want, have| {
                    over.push(format!("{name}: requested {want}, adapter allows {have}"))
                });
                if !over.is_empty() {
                    let details = format!("requested limits beyond the adapter's: {}", over.join("; "));
                    return Err(Error::AdapterLimit { adapter: info.name.clone(), details });
                }
                let missing = unmet_needs(l, "requested");
                if !missing.is_empty() {
                    return Err(Error::AdapterLimit { adapter: info.name.clone(), details: missing.join("; ") });
                }
                l.clone()
            }
        };

        let wanted = wgpu::Features::SHADER_F16
            | wgpu::Features::SUBGROUP
            | wgpu::Features::TIMESTAMP_QUERY
            | wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS
            | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES
            | wgpu::Features::PIPELINE_CACHE;
        let features = af & wanted;

        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("ssr-gpu"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::Device(format!("request_device on '{}' failed: {e}", info.name)))?;

        let errors = Arc::new(Mutex::new(Vec::new()));
        {
            let errors = errors.clone();
            device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
                if let Ok(mut v) = errors.lock() {
                    v.push(e.to_string());
                }
            }));
        }
        let lost = Arc::new(Mutex::new(None));
        let lost_flag = Arc::new(AtomicBool::new(false));
        {
            let lost = lost.clone();
            let flag = lost_flag.clone();
            device.set_device_lost_callback(move |reason, msg| {
                flag.store(true, Ordering::SeqCst);
                if let Ok(mut l) = lost.lock() {
                    *l = Some(format!("{reason:?}: {msg}"));
                }
            });
        }

        let dl = device.limits();
        let caps = Capabilities {
            shader_f16: features.contains(wgpu::Features::SHADER_F16),
            subgroups: features.contains(wgpu::Features::SUBGROUP),
            fixed_subgroup_size: (features.contains(wgpu::Features::SUBGROUP)
                && info.subgroup_min_size == info.subgroup_max_size
                && info.subgroup_min_size > 0)
                .then_some(info.subgroup_min_size),
            timestamps: features.contains(wgpu::Features::TIMESTAMP_QUERY),
            timestamps_inside_passes: features
                .contains(wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES),
            pipeline_cache: features.contains(wgpu::Features::PIPELINE_CACHE),
            max_storage_buffer_binding_size: dl.max_storage_buffer_binding_size,
            max_buffer_size: dl.max_buffer_size,
            max_storage_buffers_per_shader_stage: dl.max_storage_buffers_per_shader_stage,
            max_compute_workgroup_storage_size: dl.max_compute_workgroup_storage_size,
            max_compute_invocations_per_workgroup: dl.max_compute_invocations_per_workgroup,
            max_compute_workgroups_per_dimension: dl.max_compute_workgroups_per_dimension,
            min_uniform_buffer_offset_alignment: dl.min_uniform_buffer_offset_alignment,
            min_storage_buffer_offset_alignment: dl.min_storage_buffer_offset_alignment,
            timestamp_period_ns: queue.get_timestamp_period(),
        };
        let class = class.unwrap_or(AdapterClass::of(info.device_type));
        log::info!(
            "ssr-gpu adapter: {} ({:?}, {:?}), {} class",
            info.name,
            info.backend,
            info.device_type,
            class.name()
        );
        Ok(Self {
            device,
            queue,
            adapter_info: info,
            caps,
            class,
            errors,
            lost,
            lost_flag,
            submits: AtomicU64::new(0),
            _adapter: adapter,
            _instance: instance,
        })
    }

    /// A one-line description: adapter name, backend, device type, driver.
    pub fn describe(&self) -> String {
        let i = &self.adapter_info;
        format!("{} ({:?}, {:?}, driver {} {})", i.name, i.backend, i.device_type, i.driver, i.driver_info)
    }

    /// The chosen adapter, its class, features and limits as one JSON object: what
    /// `ssr-gpu info --json` prints and the Python module's `Engine.info()` returns.
    pub fn summary_json(&self) -> serde_json::Value {
        let c = &self.caps;
        let adapter = AdapterSummary::from(&self.adapter_info);
        serde_json::json!({
            "backend": adapter.backend,
            "chosen": adapter,
            "description": self.describe(),
            "class": self.class.name(),
            "class_forced": self.class_forced(),
            "features": {
                "shader_f16": c.shader_f16, "subgroups": c.subgroups, "timestamps": c.timestamps,
                "timestamps_inside_passes": c.timestamps_inside_passes, "pipeline_cache": c.pipeline_cache,
            },
            "limits": {
                "max_storage_buffer_binding_size": c.max_storage_buffer_binding_size,
                "max_buffer_size": c.max_buffer_size,
                "max_storage_buffers_per_shader_stage": c.max_storage_buffers_per_shader_stage,
                "max_compute_workgroup_storage_size": c.max_compute_workgroup_storage_size,
                "max_compute_invocations_per_workgroup": c.max_compute_invocations_per_workgroup,
                "max_compute_workgroups_per_dimension": c.max_compute_workgroups_per_dimension,
            },
        })
    }

    /// Turn any error wgpu reported asynchronously since the last check into an [`Error`].
    pub fn check_errors(&self) -> Result<()> {
        if self.lost_flag.load(Ordering::SeqCst) {
            let why = self.lost.lock().ok().and_then(|l| l.clone()).unwrap_or_default();
            return Err(Error::DeviceLost(why));
        }
        let mut errs = self.errors.lock().map_err(|_| Error::Device("error sink poisoned".into()))?;
        if !errs.is_empty() {
            let msg = errs.join("\n");
            errs.clear();
            return Err(Error::Device(msg));
        }
        Ok(())
    }

    /// Run `f` inside a validation + out-of-memory error scope and return its value, or the error
    /// wgpu reported for what `f` created (shader compile errors, bad bindings, allocation failures).
    pub fn scoped<T>(&self, what: &str, f: impl FnOnce() -> T) -> Result<T> {
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let val = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let out = f();
        let v = pollster::block_on(val.pop());
        let o = pollster::block_on(oom.pop());
        if let Some(e) = o {
            return Err(self.lost_or(Error::OutOfMemory(format!("{what}: {e}"))));
        }
        if let Some(e) = v {
            return Err(self.lost_or(Error::Device(format!("{what}: {e}"))));
        }
        self.check_errors()?;
        Ok(out)
    }

    /// Submit `commands` to the queue. Every submit of the crate goes through here (clippy.toml
    /// disallows `Queue::submit` elsewhere), so that [`submits`](Self::submits) counts them all.
    #[allow(clippy::disallowed_methods)]
    pub fn submit(&self, commands: wgpu::CommandBuffer) -> wgpu::SubmissionIndex {
        self.submits.fetch_add(1, Ordering::SeqCst);
        self.queue.submit([commands])
    }

    /// Queue submits made on this device so far (by every plan, read-back and session).
    pub fn submits(&self) -> u64 {
        self.submits.load(Ordering::SeqCst)
    }

    /// Wait for all submitted work; device loss and errors become [`Error`]s.
    pub fn wait(&self, idx: Option<wgpu::SubmissionIndex>) -> Result<()> {
        let polled = self.device.poll(wgpu::PollType::Wait { submission_index: idx, timeout: None });
        if let Err(e) = polled {
            return Err(self.lost_or(Error::Device(format!("waiting for the GPU failed: {e}"))));
        }
        self.check_errors()
    }

    /// `e`, unless the device is lost: then [`Error::DeviceLost`] (the error that tells the caller
    /// to rebuild), because every later operation fails as a consequence.
    pub fn lost_or(&self, e: Error) -> Error {
        // After `destroy()` (or a driver loss) operations fail before wgpu has run the device-lost
        // callback; a non-blocking poll delivers it.
        let _ = self.device.poll(wgpu::PollType::Poll);
        if self.lost_flag.load(Ordering::SeqCst) {
            let why = self.lost.lock().ok().and_then(|l| l.clone()).unwrap_or_default();
            return Error::DeviceLost(format!("{why} (then: {e})"));
        }
        e
    }

    /// Whether this adapter is the software rasteriser (lavapipe/llvmpipe/SwiftShader/WARP),
    /// whatever class it was given ([`DeviceOptions::class`]).
    pub fn is_software(&self) -> bool {
        self.adapter_info.device_type == wgpu::DeviceType::Cpu
    }

    /// Whether the class was forced ([`DeviceOptions::class`]) to other than the device type's.
    pub fn class_forced(&self) -> bool {
        self.class != AdapterClass::of(self.adapter_info.device_type)
    }

    /// An error on a simulated adapter ([`DeviceOptions::simulate`]), where nothing executes and
    /// every output would read back as zeros.
    pub fn check_executes(&self) -> Result<()> {
        if self.adapter_info.backend == wgpu::Backend::Noop {
            return Err(Error::InvalidArgument(format!(
                "'{}' is a simulated adapter: it validates shaders and pipelines but runs nothing",
                self.adapter_info.name
            )));
        }
        Ok(())
    }
}
