//! The portability gate (issue 19): every kernel variant an engine can compile goes through naga's
//! WGSL front end, its validator and its Metal (MSL 2.4), DirectX (HLSL shader model 6.2) and
//! Vulkan (SPIR-V 1.6) back ends, with the options wgpu 30's back ends use; any error fails.
//!
//! The variants are not listed by hand: real engines are built on simulated adapters (wgpu's noop
//! backend standing in for lavapipe, a CPU device without subgroups, and a discrete GPU; no device
//! is needed) from the seed-7 weights, with the Future Feature Predictor and every dump, in f32
//! and f16, and [`Engine::kernel_variants`] walks their frame graphs (with and without history)
//! under the default tile table, under every table the autotuner could pick and through the
//! tuner's own problems. A kernel added to the model is covered without editing this file; an
//! engine option that changes which kernels run must be added to [`configurations`].
//!
//! It also checks which naga capabilities each variant really needs (by validating without
//! them): f16 exactly where the registry asks for SHADER_F16, subgroups only on the CPU class with
//! a fixed subgroup size (never on the GPU class), and writes that down in docs/portability.md,
//! whose table must match (`SSR_GPU_UPDATE_DOCS=1 cargo test --test portability` rewrites it).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use naga::back::{hlsl, msl, spv};
use naga::valid::{Capabilities, ModuleInfo, ValidationFlags, Validator};
use naga::{AddressSpace, Module, ShaderStage, StorageAccess};

use ssr_gpu::device::{AdapterClass, DeviceOptions, SimulatedAdapter};
use ssr_gpu::engine::{CacheDir, ConvAlgo, Engine, EngineOptions, Precision, WinogradTile, DUMP_NAMES};
use ssr_gpu::kernels::registry::KernelKey;
use ssr_gpu::synthetic::{write_weights_safetensors, Recipe};

/// The adapters the engine is built for: (name in reports, adapter).
fn profiles() -> Vec<(&'static str, SimulatedAdapter)> {
    vec![
        ("CPU class, subgroups of 8 (lavapipe)", SimulatedAdapter::lavapipe()),
        ("CPU class, no subgroups", SimulatedAdapter::cpu_without_subgroups()),
        ("GPU class", SimulatedAdapter::discrete_gpu()),
    ]
}

/// Engine options that change which kernels are built, besides the adapter.
/// (name in reports, precision, algorithm of the 3×3 stride-1 convs): both precisions with each
/// conv algorithm (`auto` is Winograd F(4×4,3×3); `implicit-gemm` and `winograd-f2` build other
/// conv kernels).
fn configurations() -> Vec<(&'static str, Precision, ConvAlgo)> {
    vec![
        ("f32", Precision::F32, ConvAlgo::Auto),
        ("f16", Precision::F16, ConvAlgo::Auto),
        ("f32 implicit-gemm", Precision::F32, ConvAlgo::ImplicitGemm),
        ("f16 implicit-gemm", Precision::F16, ConvAlgo::ImplicitGemm),
        ("f32 winograd-f2", Precision::F32, ConvAlgo::Winograd(WinogradTile::F2)),
        ("f16 winograd-f2", Precision::F16, ConvAlgo::Winograd(WinogradTile::F2)),
    ]
}

fn case_weights(dir: &Path) -> PathBuf {
    let recipe = Recipe::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/seed7/recipe.json")).unwrap();
    let path = dir.join("weights.safetensors");
    write_weights_safetensors(&recipe, &path).unwrap();
    path
}

fn engine(
    weights: &Path,
    sim: &SimulatedAdapter,
    class: Option<AdapterClass>,
    (precision, conv_algo): (Precision, ConvAlgo),
) -> Engine {
    let opts = EngineOptions {
        device: DeviceOptions { simulate: Some(sim.clone()), class, ..Default::default() },
        future_bev: true,
        dumps: DUMP_NAMES.iter().map(|d| d.to_string()).collect(),
        precision,
        conv_algo,
        cache: CacheDir::Off,
        ..Default::default()
    };
    Engine::new(weights, opts).unwrap()
}

/// Where a variant is built: profile (index into [`profiles`]) -> built there with the default
/// tiles (else only under one of the tuner's candidates).
type Seen = BTreeMap<usize, bool>;

/// Of the variants built for any profile of `set`: [with the default tiles, of them f16, with the
/// tuner's candidates too, of them f16].
fn tally(variants: &[(KernelKey, Seen)], set: &[usize]) -> [usize; 4] {
    let mut t = [0; 4];
    for (k, s) in variants {
        let here: Vec<bool> = set.iter().filter_map(|p| s.get(p).copied()).collect();
        if here.is_empty() {
            continue;
        }
        let default = here.contains(&true);
        t[0] += default as usize;
        t[1] += (default && k.f16) as usize;
        t[2] += 1;
        t[3] += k.f16 as usize;
    }
    t
}

/// The naga capabilities of a device with these features, as wgpu maps them.
fn capabilities(f16: bool, subgroups: bool) -> Capabilities {
    let mut c = Capabilities::empty();
    c.set(Capabilities::SHADER_FLOAT16, f16);
    c.set(Capabilities::SUBGROUP | Capabilities::SUBGROUP_BARRIER, subgroups);
    c
}

/// What one variant needs and how it fared.
struct Checked {
    needs_f16: bool,
    needs_subgroups: bool,
    /// Per back end (as [`BACKENDS`]), its error.
    backends: [Result<(), String>; 3],
    /// Invocations per workgroup and bytes of workgroup memory.
    workgroup: (u32, u32),
}

/// The entry point's workgroup against the WebGPU default limits, which every adapter offers (the
/// engine requests more only where the adapter has it): invocations, each dimension, and the
/// workgroup memory of the module's `var<workgroup>`s.
fn check_workgroup(module: &Module, entry: &naga::EntryPoint) -> Result<(u32, u32), String> {
    let l = wgpu::Limits::default();
    let [x, y, z] = entry.workgroup_size;
    let dims =
        [(x, l.max_compute_workgroup_size_x), (y, l.max_compute_workgroup_size_y), (z, l.max_compute_workgroup_size_z)];
    if x * y * z > l.max_compute_invocations_per_workgroup || dims.iter().any(|(d, max)| d > max) {
        return Err(format!(
            "workgroup {x}x{y}x{z} exceeds the WebGPU default limits ({} invocations, {}x{}x{})",
            l.max_compute_invocations_per_workgroup,
            l.max_compute_workgroup_size_x,
            l.max_compute_workgroup_size_y,
            l.max_compute_workgroup_size_z
        ));
    }
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(module.to_ctx()).map_err(|e| format!("layout: {e}"))?;
    let bytes: u32 = module
        .global_variables
        .iter()
        .filter(|(_, g)| g.space == AddressSpace::WorkGroup)
        .map(|(_, g)| layouter[g.ty].size)
        .sum();
    if bytes > l.max_compute_workgroup_storage_size {
        return Err(format!(
            "{bytes} bytes of workgroup memory exceed the WebGPU default {}",
            l.max_compute_workgroup_storage_size
        ));
    }
    Ok((x * y * z, bytes))
}

const BACKENDS: [&str; 3] = ["MSL 2.4", "HLSL SM 6.2", "SPIR-V 1.6"];

/// Parse and validate `src` with `caps`, check the workgroup of `entry` against the WebGPU default
/// limits, derive the capabilities it needs, and run the three back ends on `entry`. Errors name
/// the stage and carry naga's message (with the WGSL excerpt where naga has a span).
fn check(src: &str, entry: &str, caps: Capabilities) -> Result<Checked, String> {
    let module = naga::front::wgsl::parse_str(src).map_err(|e| format!("WGSL parse: {}", e.emit_to_string(src)))?;
    let validate = |caps| Validator::new(ValidationFlags::all(), caps).validate(&module).map_err(Box::new);
    let info = validate(caps).map_err(|e| format!("validation ({caps:?}): {}", e.emit_to_string(src)))?;
    let needs_f16 = validate(caps - Capabilities::SHADER_FLOAT16).is_err();
    let needs_subgroups = validate(caps - Capabilities::SUBGROUP - Capabilities::SUBGROUP_BARRIER).is_err();
    let Some(ep) = module.entry_points.iter().find(|e| e.name == entry && e.stage == ShaderStage::Compute) else {
        return Err(format!("no compute entry point '{entry}'"));
    };
    let workgroup = check_workgroup(&module, ep)?;
    // As wgpu-hal does before every back end (the kernels have no overrides today).
    let (module, info) = naga::back::pipeline_constants::process_overrides(
        &module,
        &info,
        Some((ShaderStage::Compute, entry)),
        &Default::default(),
    )
    .map_err(|e| format!("pipeline constants: {e}"))?;
    let f16 = caps.contains(Capabilities::SHADER_FLOAT16);
    let subgroups = caps.contains(Capabilities::SUBGROUP);
    let backends = [
        write_msl(&module, &info, entry),
        write_hlsl(&module, &info, entry),
        write_spirv(&module, &info, entry, f16, subgroups),
    ];
    Ok(Checked { needs_f16, needs_subgroups, backends, workgroup })
}

/// (binding, storage access) of every buffer the module binds, in binding order; None: uniform.
fn buffers(module: &Module) -> Vec<(naga::ResourceBinding, Option<StorageAccess>)> {
    let mut v: Vec<_> = module
        .global_variables
        .iter()
        .filter_map(|(_, g)| {
            let access = match g.space {
                AddressSpace::Storage { access } => Some(access),
                AddressSpace::Uniform => None,
                _ => return None,
            };
            g.binding.map(|b| (b, access))
        })
        .collect();
    v.sort_by_key(|(b, _)| (b.group, b.binding));
    v
}

fn restrict() -> naga::proc::BoundsCheckPolicies {
    let r = naga::proc::BoundsCheckPolicy::Restrict;
    naga::proc::BoundsCheckPolicies {
        index: r,
        buffer: r,
        image_load: r,
        binding_array: naga::proc::BoundsCheckPolicy::Unchecked,
    }
}

/// wgpu-hal's Metal path: one buffer slot per binding in order, a sizes buffer after them (the
/// runtime-sized arrays' lengths), bounds checks Restrict, loops bounded.
fn write_msl(module: &Module, info: &ModuleInfo, entry: &str) -> Result<(), String> {
    let bufs = buffers(module);
    let mut resources = msl::BindingMap::new();
    for (slot, (b, access)) in bufs.iter().enumerate() {
        let mutable = access.is_some_and(|a| a.contains(StorageAccess::STORE));
        resources.insert(*b, msl::BindTarget { buffer: Some(slot as u8), mutable, ..Default::default() });
    }
    let sizes_buffer = bufs.iter().any(|(_, a)| a.is_some()).then_some(bufs.len() as u8);
    let ep = msl::EntryPointResources { resources, immediates_buffer: None, sizes_buffer };
    let options = msl::Options {
        lang_version: (2, 4),
        per_entry_point_map: msl::EntryPointResourceMap::from([(entry.to_string(), ep)]),
        fake_missing_bindings: false,
        bounds_check_policies: restrict(),
        zero_initialize_workgroup_memory: false,
        force_loop_bounding: true,
        ..Default::default()
    };
    let pipeline =
        msl::PipelineOptions { entry_point: Some((ShaderStage::Compute, entry.into())), ..Default::default() };
    msl::write_string(module, info, &options, &pipeline).map(|_| ()).map_err(|e| format!("{e:?}"))
}

/// wgpu-hal's DX12 path: uniforms in CBV registers, read-only storage buffers in SRVs, writable ones
/// in UAVs, the special constants (num_workgroups) in the next CBV; indexing restricted.
fn write_hlsl(module: &Module, info: &ModuleInfo, entry: &str) -> Result<(), String> {
    let (mut cbv, mut srv, mut uav) = (0u32, 0u32, 0u32);
    let mut binding_map = hlsl::BindingMap::new();
    for (b, access) in buffers(module) {
        let reg = match access {
            None => &mut cbv,
            Some(a) if a.contains(StorageAccess::STORE) => &mut uav,
            Some(_) => &mut srv,
        };
        binding_map.insert(b, hlsl::BindTarget { space: 0, register: *reg, ..Default::default() });
        *reg += 1;
    }
    let options = hlsl::Options {
        shader_model: hlsl::ShaderModel::V6_2,
        binding_map,
        fake_missing_bindings: false,
        special_constants_binding: Some(hlsl::BindTarget { space: 0, register: cbv, ..Default::default() }),
        zero_initialize_workgroup_memory: false,
        restrict_indexing: true,
        force_loop_bounding: true,
        ..Default::default()
    };
    let pipeline = hlsl::PipelineOptions { entry_point: Some((ShaderStage::Compute, entry.into())) };
    let mut out = String::new();
    hlsl::Writer::new(&mut out, &options, &pipeline).write(module, info, None).map(|_| ()).map_err(|e| format!("{e}"))
}

/// wgpu-hal's Vulkan path on a Vulkan 1.3 device: the capabilities it declares for the device's
/// features (and no others), bounds checks Restrict.
fn write_spirv(module: &Module, info: &ModuleInfo, entry: &str, f16: bool, subgroups: bool) -> Result<(), String> {
    use spv::Capability as C;
    let mut caps = vec![
        C::Shader,
        C::Matrix,
        C::Sampled1D,
        C::Image1D,
        C::ImageQuery,
        C::DerivativeControl,
        C::StorageImageExtendedFormats,
    ];
    if f16 {
        caps.push(C::Float16);
    }
    if subgroups {
        caps.extend([
            C::GroupNonUniform,
            C::GroupNonUniformVote,
            C::GroupNonUniformArithmetic,
            C::GroupNonUniformBallot,
            C::GroupNonUniformShuffle,
            C::GroupNonUniformShuffleRelative,
            C::GroupNonUniformQuad,
        ]);
    }
    // Each bind group's bindings renumbered densely, in order, as wgpu-hal's descriptor set layouts do.
    let mut binding_map = spv::BindingMap::new();
    let mut next: BTreeMap<u32, u32> = BTreeMap::new();
    for (b, _) in buffers(module) {
        let n = next.entry(b.group).or_default();
        binding_map.insert(b, spv::BindingInfo { descriptor_set: b.group, binding: *n, binding_array_size: None });
        *n += 1;
    }
    let options = spv::Options {
        lang_version: (1, 6),
        binding_map,
        flags: spv::WriterFlags::LABEL_VARYINGS | spv::WriterFlags::FORCE_POINT_SIZE,
        fake_missing_bindings: false,
        capabilities: Some(caps.into_iter().collect()),
        bounds_check_policies: restrict(),
        zero_initialize_workgroup_memory: spv::ZeroInitializeWorkgroupMemoryMode::None,
        force_loop_bounding: true,
        use_storage_input_output_16: f16,
        ..Default::default()
    };
    let pipeline = spv::PipelineOptions { shader_stage: ShaderStage::Compute, entry_point: entry.into() };
    spv::write_vec(module, info, &options, Some(&pipeline)).map(|_| ()).map_err(|e| format!("{e}"))
}

/// A failing variant's WGSL, kept for a look: `<tmp>/ssr-gpu-portability/<FNV-1a of it>.wgsl`.
fn keep_source(src: &str) -> PathBuf {
    let dir = std::env::temp_dir().join("ssr-gpu-portability");
    let _ = std::fs::create_dir_all(&dir);
    let h = src.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3));
    let p = dir.join(format!("{h:016x}.wgsl"));
    let _ = std::fs::write(&p, src);
    p
}

/// Run `f` over `items` on both cores.
fn par_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let out: Mutex<Vec<(usize, R)>> = Mutex::new(Vec::with_capacity(items.len()));
    std::thread::scope(|s| {
        for _ in 0..2 {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(item) = items.get(i) else { break };
                let r = f(item);
                out.lock().unwrap().push((i, r));
            });
        }
    });
    let mut out = out.into_inner().unwrap();
    out.sort_by_key(|(i, _)| *i);
    out.into_iter().map(|(_, r)| r).collect()
}

const DOC: &str = "docs/portability.md";
const BEGIN: &str = "<!-- portability-table: generated by tests/portability.rs -->";
const END: &str = "<!-- end of portability-table -->";

/// One engine to enumerate: profile, precision, and whether the GPU class is forced on it.
struct Job {
    profile: usize,
    config: (&'static str, Precision, ConvAlgo),
    force_gpu: bool,
}

/// What an engine lists: (its class, default-tile variants, variants with the tuner's candidates).
type Listed = (AdapterClass, Vec<KernelKey>, Vec<KernelKey>);

#[test]
fn every_kernel_variant_passes_naga_and_its_msl_hlsl_spirv_back_ends() {
    let t0 = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let weights = case_weights(dir.path());
    let profiles = profiles();
    let (lavapipe, gpu) = (0, 2);

    // Enumerate: every profile and configuration, and the GPU class forced on lavapipe.
    let mut jobs = Vec::new();
    for profile in 0..profiles.len() {
        jobs.extend(configurations().into_iter().map(|config| Job { profile, config, force_gpu: false }));
    }
    jobs.extend(configurations().into_iter().map(|config| Job { profile: lavapipe, config, force_gpu: true }));
    let listed: Vec<Listed> = par_map(&jobs, |j| {
        let class = j.force_gpu.then_some(AdapterClass::Gpu);
        let e = engine(&weights, &profiles[j.profile].1, class, (j.config.1, j.config.2));
        (e.context().class, e.kernel_variants(false).unwrap(), e.kernel_variants(true).unwrap())
    });
    let mut seen: HashMap<KernelKey, Seen> = HashMap::new();
    let mut counts: Vec<(&str, &str, usize, usize)> = Vec::new();
    for (j, (class, default, all)) in jobs.iter().zip(&listed) {
        let pname = profiles[j.profile].0;
        if j.force_gpu {
            // Forcing the GPU class on a CPU device builds exactly a GPU's kernels (GPU tiles, no
            // subgroup broadcast): what the GPU-class test in tests/end_to_end.rs runs on lavapipe.
            assert_eq!(*class, AdapterClass::Gpu);
            let (_, g_default, g_all) = jobs
                .iter()
                .zip(&listed)
                .find(|(g, _)| g.profile == gpu && !g.force_gpu && g.config.0 == j.config.0)
                .map(|(_, l)| l)
                .unwrap();
            assert!(
                default == g_default && all == g_all,
                "{}: GPU class forced on lavapipe builds other kernels",
                j.config.0
            );
            continue;
        }
        assert_eq!(*class, AdapterClass::of(profiles[j.profile].1.device_type), "{pname}: class");
        assert!(default.iter().all(|k| all.contains(k)), "{pname} {}: tuner's list lacks a default", j.config.0);
        for k in all {
            let d = default.contains(k);
            *seen.entry(k.clone()).or_default().entry(j.profile).or_default() |= d;
        }
        counts.push((pname, j.config.0, default.len(), all.len()));
    }
    let t1 = t0.elapsed().as_secs_f64();
    eprintln!("seed-7 weights and {} engines: {} distinct variants in {t1:.1} s", jobs.len(), seen.len());

    // Check every distinct variant once, with the capabilities of the weakest adapter it is built for.
    let mut variants: Vec<(KernelKey, Seen)> = seen.into_iter().collect();
    variants.sort_by_cached_key(|(k, s)| (k.label(), s.keys().copied().collect::<Vec<_>>()));
    let results = par_map(&variants, |(key, s)| {
        let has = |f: wgpu::Features| s.keys().all(|&p| profiles[p].1.features.contains(f));
        let caps = capabilities(has(wgpu::Features::SHADER_F16), has(wgpu::Features::SUBGROUP));
        let src = key.source().map_err(|e| format!("source: {e}"))?;
        check(&src, key.entry, caps).map_err(|e| format!("{e}\n(whole WGSL in {})", keep_source(&src).display()))
    });
    let t2 = t0.elapsed().as_secs_f64();
    eprintln!("naga front end, validator, 3 back ends on {} variants in {:.1} s", variants.len(), t2 - t1);

    let mut failures = Vec::new();
    for ((key, s), r) in variants.iter().zip(&results) {
        let names: Vec<&str> = s.keys().map(|&p| profiles[p].0).collect();
        let gpu_class = s.keys().any(|&p| AdapterClass::of(profiles[p].1.device_type) == AdapterClass::Gpu);
        let wgsl = || format!("(whole WGSL in {})", keep_source(&key.source().unwrap_or_default()).display());
        if let Ok(c) = r {
            for (b, e) in BACKENDS.iter().zip(&c.backends) {
                if let Err(e) = e {
                    failures.push(format!("{} [{}]: {b}: {e}\n{}", key.label(), names.join("; "), wgsl()));
                }
            }
        }
        match r {
            Err(e) => failures.push(format!("{} [{}]: {e}", key.label(), names.join("; "))),
            Ok(c) if c.needs_f16 != key.f16 => failures.push(format!(
                "{}: needs SHADER_FLOAT16 = {}, but the registry asks for SHADER_F16 = {}",
                key.label(),
                c.needs_f16,
                key.f16
            )),
            Ok(c) if c.needs_subgroups && gpu_class => {
                failures.push(format!("{} [{}]: a GPU-class variant uses subgroups", key.label(), names.join("; ")))
            }
            Ok(_) => {}
        }
    }

    // Counts.
    eprintln!("{:<38} {:<5} {:>13} {:>11}", "adapter", "prec", "default tiles", "with tuner");
    for (p, c, d, a) in &counts {
        eprintln!("{p:<38} {c:<5} {d:>13} {a:>11}");
    }
    for (name, set) in union_rows(&profiles) {
        let [d, df16, a, af16] = tally(&variants, &set);
        eprintln!("{name}: {d} variants with the default tiles ({df16} f16), {a} with the tuner's ({af16} f16)");
    }
    for (i, b) in BACKENDS.iter().enumerate() {
        let n = results.iter().filter(|r| r.as_ref().is_ok_and(|c| c.backends[i].is_ok())).count();
        eprintln!("{b}: {n} of {} variants written", variants.len());
    }
    for (pi, (pname, _)) in profiles.iter().enumerate() {
        for (what, default_only) in [("default tiles", true), ("with the tuner's", false)] {
            let (inv, bytes) = variants
                .iter()
                .zip(&results)
                .filter(|((_, s), _)| s.get(&pi).is_some_and(|&d| d || !default_only))
                .filter_map(|(_, r)| r.as_ref().ok())
                .fold((0, 0), |(i, b), c| (i.max(c.workgroup.0), b.max(c.workgroup.1)));
            eprintln!("{pname}, {what}: largest workgroup {inv} invocations, {bytes} bytes of workgroup memory");
        }
    }
    let needs = |f: fn(&Checked) -> bool| results.iter().filter(|r| r.as_ref().is_ok_and(f)).count();
    let sub_n = needs(|c| c.needs_subgroups);
    eprintln!("need SUBGROUP: {sub_n}; need SHADER_FLOAT16: {}", needs(|c| c.needs_f16));
    assert!(failures.is_empty(), "{} of {} variants fail:\n{}", failures.len(), variants.len(), failures.join("\n\n"));
    // The enumeration reaches the CPU class's subgroup variants (else it missed a code path).
    assert!(sub_n > 0, "no variant uses subgroups: the lavapipe profile's broadcast variants are missing");

    // The documented tables.
    let table = doc_table(&profiles, &counts, &variants, &results);
    let doc_path = Path::new(env!("CARGO_MANIFEST_DIR")).join(DOC);
    let doc = std::fs::read_to_string(&doc_path).unwrap_or_default();
    let (Some(b), Some(e)) = (doc.find(BEGIN), doc.find(END)) else {
        panic!("{DOC} lacks the markers {BEGIN} ... {END}");
    };
    if doc[b + BEGIN.len()..e].trim() != table.trim() {
        if std::env::var_os("SSR_GPU_UPDATE_DOCS").is_some() {
            std::fs::write(&doc_path, format!("{}{BEGIN}\n{table}\n{}", &doc[..b], &doc[e..])).unwrap();
            eprintln!("rewrote the tables in {DOC}");
        } else {
            panic!("{DOC} is out of date (`SSR_GPU_UPDATE_DOCS=1 cargo test --test portability` rewrites it); now:\n{table}");
        }
    }
    eprintln!("total {:.1} s", t0.elapsed().as_secs_f64());
}

/// Sets of profiles counted together: the two a default engine meets in practice, and all.
fn union_rows(profiles: &[(&'static str, SimulatedAdapter)]) -> Vec<(String, Vec<usize>)> {
    vec![
        (format!("{} or {}", profiles[0].0, profiles[2].0), vec![0, 2]),
        ("any of the three".to_string(), (0..profiles.len()).collect()),
    ]
}

/// The tables of docs/portability.md: variants per adapter and precision, and per kernel the
/// variants per adapter and the naga capabilities they need.
fn doc_table(
    profiles: &[(&'static str, SimulatedAdapter)],
    counts: &[(&str, &str, usize, usize)],
    variants: &[(KernelKey, Seen)],
    results: &[Result<Checked, String>],
) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(s, "| adapter | precision | variants with the default tiles | with the tuner's candidates |");
    let _ = writeln!(s, "|---|---|---:|---:|");
    for (p, c, d, a) in counts {
        let _ = writeln!(s, "| {p} | {c} | {d} | {a} |");
    }
    for (name, set) in union_rows(profiles) {
        let [d, df16, a, af16] = tally(variants, &set);
        let _ = writeln!(s, "| **{name}** (distinct) | f32 + f16 | **{d}** ({df16} f16) | **{a}** ({af16} f16) |");
    }
    let _ = writeln!(s);
    // Per kernel: variants per profile, variants needing f16 and subgroups; each as "default /
    // with the tuner's candidates" (one number where equal).
    #[derive(Default)]
    struct Row {
        per_profile: BTreeMap<usize, [usize; 2]>,
        f16: [usize; 2],
        sub: [usize; 2],
    }
    let mut rows: BTreeMap<String, Row> = BTreeMap::new();
    for ((k, seen), r) in variants.iter().zip(results) {
        let Ok(c) = r else { continue };
        let row = rows.entry(format!("{}/{}", k.shader, k.entry)).or_default();
        let default = seen.values().any(|&d| d);
        for (i, counted) in [default, true].into_iter().enumerate() {
            row.f16[i] += (counted && c.needs_f16) as usize;
            row.sub[i] += (counted && c.needs_subgroups) as usize;
        }
        for (&p, &d) in seen {
            let n = row.per_profile.entry(p).or_default();
            n[0] += d as usize;
            n[1] += 1;
        }
    }
    let pair = |x: [usize; 2]| if x[0] == x[1] { format!("{}", x[0]) } else { format!("{} / {}", x[0], x[1]) };
    let heads: Vec<&str> = profiles.iter().map(|p| p.0).collect();
    let _ = writeln!(s, "| kernel (shader/entry) | {} | need SHADER_FLOAT16 | need SUBGROUP |", heads.join(" | "));
    let _ = writeln!(s, "|---|{}---:|---:|", "---:|".repeat(heads.len()));
    for (name, r) in &rows {
        let per: Vec<String> =
            (0..profiles.len()).map(|p| pair(r.per_profile.get(&p).copied().unwrap_or([0; 2]))).collect();
        let _ = writeln!(s, "| `{name}` | {} | {} | {} |", per.join(" | "), pair(r.f16), pair(r.sub));
    }
    s
}

/// `src` with its f32 storage and literal turned into f16.
fn f16_src(src: &str) -> String {
    format!("enable f16;\n{}", src.replace("array<f32>", "array<f16>").replace("1.0", "1.0h"))
}

/// The checker itself catches what it is there for: a shader a back end or the validator
/// rejects, f16 without the capability, and subgroups without it.
#[test]
fn the_checker_rejects_bad_shaders() {
    let ok = "@group(0) @binding(0) var<storage, read_write> y: array<f32>;\n\
              @compute @workgroup_size(64) fn main(@builtin(global_invocation_id) i: vec3<u32>) { y[i.x] = 1.0; }";
    let c = check(ok, "main", capabilities(false, false)).expect("a plain kernel passes");
    assert!(!c.needs_f16 && !c.needs_subgroups);
    assert!(c.backends.iter().all(|b| b.is_ok()), "{:?}", c.backends);
    // A back end's own error is reported: SPIR-V without the Float16 capability the device lacks.
    let c = check(&f16_src(ok), "main", capabilities(true, false)).unwrap();
    assert!(c.backends.iter().all(|b| b.is_ok()), "{:?}", c.backends);
    let module = naga::front::wgsl::parse_str(&f16_src(ok)).unwrap();
    let info = Validator::new(ValidationFlags::all(), capabilities(true, false)).validate(&module).unwrap();
    let e = write_spirv(&module, &info, "main", false, false).unwrap_err();
    assert!(e.contains("Float16"), "{e}");
    let f16 = f16_src(ok);
    let c = check(&f16, "main", capabilities(true, false)).expect("f16 with the capability");
    assert!(c.needs_f16);
    let e = check(&f16, "main", capabilities(false, false)).err().expect("f16 without SHADER_FLOAT16");
    assert!(e.contains("validation"), "{e}");
    let sub = ok.replace("y[i.x] = 1.0;", "y[subgroupBroadcastFirst(i.x)] = 1.0;");
    assert!(check(&sub, "main", capabilities(false, true)).unwrap().needs_subgroups);
    assert!(check(&sub, "main", capabilities(false, false)).is_err(), "subgroups without SUBGROUP");
    let e = check(ok, "other", capabilities(false, false)).err().expect("missing entry point");
    assert!(e.contains("other"), "{e}");
    let big = ok.replace("@workgroup_size(64)", "@workgroup_size(512)");
    let e = check(&big, "main", capabilities(false, false)).err().expect("512 invocations");
    assert!(e.contains("exceeds the WebGPU default"), "{e}");
    let shared = format!("var<workgroup> t: array<f32, 4097>;\n{}", ok.replace("= 1.0;", "= t[i.x];"));
    let e = check(&shared, "main", capabilities(false, false)).err().expect("16388 bytes of workgroup memory");
    assert!(e.contains("16388 bytes"), "{e}");
    let e = check("fn f( {", "main", capabilities(false, false)).err().expect("syntax error");
    assert!(e.contains("WGSL parse"), "{e}");
}

/// A simulated adapter reports what it was given, compiles through wgpu's validation, and refuses
/// to run (every output would be zeros).
#[test]
fn a_simulated_adapter_compiles_but_runs_nothing() {
    use ssr_gpu::kernels::registry::KernelRegistry;
    use ssr_gpu::kernels::Graph;
    use ssr_gpu::{Error, GpuContext};
    let sim = |s: SimulatedAdapter, class| DeviceOptions { simulate: Some(s), class, ..Default::default() };
    let cpu = GpuContext::new(&sim(SimulatedAdapter::lavapipe(), None)).unwrap();
    assert_eq!((cpu.class, cpu.caps.fixed_subgroup_size, cpu.caps.shader_f16), (AdapterClass::Cpu, Some(8), true));
    assert!(cpu.is_software() && !cpu.class_forced());
    let gpu = GpuContext::new(&sim(SimulatedAdapter::discrete_gpu(), None)).unwrap();
    assert_eq!((gpu.class, gpu.caps.fixed_subgroup_size), (AdapterClass::Gpu, None));
    assert_eq!(gpu.adapter_info.device_type, wgpu::DeviceType::DiscreteGpu);
    // The CPU class forced on a GPU: CPU tiles, but no subgroup broadcast (a GPU's subgroups are
    // not promised to be rows of consecutive invocations).
    let forced = GpuContext::new(&sim(SimulatedAdapter::discrete_gpu(), Some(AdapterClass::Cpu))).unwrap();
    assert!(forced.class_forced() && !forced.is_software());
    let mut sg = SimulatedAdapter::discrete_gpu();
    sg.subgroup_sizes = (8, 8);
    let forced_sg = GpuContext::new(&sim(sg, Some(AdapterClass::Cpu))).unwrap();
    assert_eq!(forced_sg.caps.fixed_subgroup_size, Some(8));
    assert_eq!(Graph::new(&forced_sg).target().cpu_subgroup_size, None);
    assert_eq!(Graph::new(&cpu).target().cpu_subgroup_size, Some(8));

    let mut g = Graph::new(&cpu);
    let a = g.input("a", &[64], ssr_gpu::tensor::DType::F32);
    let b = g.input("b", &[64], ssr_gpu::tensor::DType::F32);
    let c = ssr_gpu::kernels::elementwise::add(&mut g, "add", a, b).unwrap();
    g.mark_output(c).unwrap();
    let plan = g.compile(&cpu, &KernelRegistry::new(&cpu)).expect("wgpu validates and 'compiles' on noop");
    let x = vec![1f32; 64];
    match plan.run(&cpu, &[("a", &x), ("b", &x)]) {
        Err(Error::InvalidArgument(m)) => assert!(m.contains("simulated adapter"), "{m}"),
        other => panic!("a run on a simulated adapter must be refused, got {other:?}"),
    }
}

#[test]
fn adapter_class_names() {
    assert_eq!(AdapterClass::parse(" GPU ").unwrap(), AdapterClass::Gpu);
    assert_eq!(AdapterClass::parse("cpu").unwrap(), AdapterClass::Cpu);
    let e = AdapterClass::parse("tpu").unwrap_err().to_string();
    assert!(e.contains("'tpu'") && e.contains("gpu or cpu"), "{e}");
    assert_eq!(AdapterClass::of(wgpu::DeviceType::Cpu), AdapterClass::Cpu);
    for t in [wgpu::DeviceType::DiscreteGpu, wgpu::DeviceType::IntegratedGpu, wgpu::DeviceType::VirtualGpu] {
        assert_eq!(AdapterClass::of(t), AdapterClass::Gpu);
    }
}

/// What a shader declares at one `@binding` its entry point uses: the uniform's size, or for a
/// storage array whether the entry point writes it (a module's entry points share one
/// `read_write` declaration, which some of them only read) and the scalar and byte size of one
/// element.
#[derive(Clone, Debug, PartialEq)]
enum Declared {
    Uniform { size: u32 },
    Storage { writable: bool, scalar: naga::Scalar, stride: u32 },
}

/// naga's reflection of a kernel variant's final WGSL: every `@group(0) @binding` global its
/// entry point uses.
fn interface(key: &KernelKey) -> Result<BTreeMap<u32, Declared>, String> {
    let src = key.source().map_err(|e| format!("source: {e}"))?;
    let module = naga::front::wgsl::parse_str(&src).map_err(|e| format!("WGSL parse: {}", e.emit_to_string(&src)))?;
    let caps = Capabilities::all();
    let info = Validator::new(ValidationFlags::all(), caps)
        .validate(&module)
        .map_err(|e| format!("validation: {}", e.emit_to_string(&src)))?;
    let (ei, _) = module
        .entry_points
        .iter()
        .enumerate()
        .find(|(_, e)| e.name == key.entry)
        .ok_or_else(|| format!("no entry point '{}'", key.entry))?;
    let used = info.get_entry_point(ei);
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(module.to_ctx()).map_err(|e| format!("layout: {e}"))?;
    let mut out = BTreeMap::new();
    for (h, g) in module.global_variables.iter() {
        let Some(b) = g.binding else { continue };
        if used[h].is_empty() {
            continue;
        }
        if b.group != 0 {
            return Err(format!("binding {} is in group {}, the executor binds group 0 only", b.binding, b.group));
        }
        let d = match g.space {
            AddressSpace::Uniform => Declared::Uniform { size: layouter[g.ty].size },
            AddressSpace::Storage { access } => {
                let naga::TypeInner::Array { base, stride, .. } = module.types[g.ty].inner else {
                    return Err(format!("binding {}: storage that is not an array", b.binding));
                };
                let scalar = match module.types[base].inner {
                    naga::TypeInner::Scalar(s) | naga::TypeInner::Vector { scalar: s, .. } => s,
                    ref t => return Err(format!("binding {}: array of {t:?}", b.binding)),
                };
                let writes = access.contains(StorageAccess::STORE) && used[h].contains(naga::valid::GlobalUse::WRITE);
                Declared::Storage { writable: writes, scalar, stride }
            }
            s => return Err(format!("binding {}: address space {s:?}", b.binding)),
        };
        out.insert(b.binding, d);
    }
    Ok(out)
}

/// One dispatch against its shader's interface: the params at binding 0 are exactly the size of
/// the WGSL `struct Params`; every other binding the entry point uses is bound once, as a storage
/// buffer whose `Access` matches what the entry point does with it (Read: never written; Write,
/// ReadWrite: written; WGSL cannot say write-only, so Write and ReadWrite are not told apart),
/// holding a tensor of the declared element type (an `array<u32>` may view any tensor's bits)
/// and a whole number of elements.
fn check_dispatch(
    g: &ssr_gpu::kernels::Graph,
    d: &ssr_gpu::graph::Dispatch,
    declared: &BTreeMap<u32, Declared>,
) -> Result<(), String> {
    use ssr_gpu::graph::{Access, Storage};
    use ssr_gpu::tensor::DType;
    let mut errors = Vec::new();
    match declared.get(&0) {
        Some(Declared::Uniform { size }) if *size as usize == d.params.len() => {}
        Some(Declared::Uniform { size }) => {
            errors.push(format!("params are {} bytes, the WGSL struct Params {size}", d.params.len()))
        }
        other => errors.push(format!("binding 0 is {other:?}, not the uniform Params")),
    }
    let mut bound = std::collections::BTreeSet::new();
    for b in &d.bindings {
        let t = g.info(b.tensor).map_err(|e| e.to_string())?;
        if b.slot == 0 || !bound.insert(b.slot) {
            errors.push(format!("slot {} ('{}') bound twice", b.slot, t.name));
            continue;
        }
        let Some(Declared::Storage { writable, scalar, stride }) = declared.get(&b.slot) else {
            errors.push(format!("slot {} ('{}'): the shader declares {:?}", b.slot, t.name, declared.get(&b.slot)));
            continue;
        };
        if *writable != matches!(b.access, Access::Write | Access::ReadWrite) {
            let does = if *writable { "writes" } else { "never writes" };
            errors
                .push(format!("slot {} ('{}'): Access::{:?}, but the entry point {does} it", b.slot, t.name, b.access));
        }
        // A placeholder is never read: any type fills the slot.
        if matches!(t.storage, Storage::Placeholder) {
            continue;
        }
        let want = match t.dtype {
            DType::F32 => naga::Scalar::F32,
            DType::F16 => naga::Scalar::F16,
            DType::U32 => naga::Scalar::U32,
        };
        if *scalar != want && *scalar != naga::Scalar::U32 {
            errors.push(format!(
                "slot {} ('{}'): a {:?} tensor, but the shader's elements are {scalar:?}",
                b.slot, t.name, t.dtype
            ));
        }
        if t.byte_len() % *stride as usize != 0 {
            errors.push(format!(
                "slot {} ('{}'): {} bytes are not whole {stride}-byte elements",
                b.slot,
                t.name,
                t.byte_len()
            ));
        }
    }
    for (slot, decl) in declared {
        if *slot != 0 && !bound.contains(slot) {
            errors.push(format!("slot {slot} ({decl:?}) is used by the shader but not bound"));
        }
    }
    if errors.is_empty() {
        Ok(())
    } else {
        Err(errors.join("; "))
    }
}

/// Every dispatch of the frame graphs (both adapter classes, f32 and f16, every conv algorithm,
/// every tile table the tuner could pick, with and without history) against naga's reflection of
/// its final WGSL: the params size and each binding's slot, access and element type. The params
/// bytes and the `Access` of each binding are written by hand in the kernel modules; the planner
/// reuses a buffer by `Access`, so a wrong one would alias a live tensor without any error.
#[test]
fn every_dispatch_matches_its_wgsl_interface() {
    use ssr_gpu::graph::OpKind;
    let t0 = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let weights = case_weights(dir.path());
    let profiles = profiles();
    let jobs: Vec<(usize, (&str, Precision, ConvAlgo))> =
        (0..profiles.len()).flat_map(|p| configurations().into_iter().map(move |c| (p, c))).collect();
    type Reflected = std::sync::Arc<Result<BTreeMap<u32, Declared>, String>>;
    let cache: Mutex<HashMap<KernelKey, Reflected>> = Mutex::new(HashMap::new());
    let reflect = |key: &KernelKey| -> Reflected {
        if let Some(r) = cache.lock().unwrap().get(key) {
            return r.clone();
        }
        let r = std::sync::Arc::new(interface(key));
        cache.lock().unwrap().insert(key.clone(), r.clone());
        r
    };
    let per_job = par_map(&jobs, |(p, (_, precision, algo))| {
        let e = engine(&weights, &profiles[*p].1, None, (*precision, *algo));
        let classes = e.context().class;
        let mut dispatches = 0usize;
        let mut reflected: HashMap<KernelKey, Reflected> = HashMap::new();
        let mut failures = std::collections::BTreeSet::new();
        for g in e.frame_graphs(true).unwrap() {
            for op in g.ops() {
                let OpKind::Dispatch(d) = &op.kind else { continue };
                dispatches += 1;
                let declared = reflected.entry(d.key.clone()).or_insert_with(|| reflect(&d.key));
                let r = declared.as_ref().as_ref().map_err(Clone::clone).and_then(|decl| check_dispatch(&g, d, decl));
                if let Err(e) = r {
                    failures.insert(format!("{} ({}): {e}", op.label, d.key.label()));
                }
            }
        }
        (classes, dispatches, reflected.len(), failures)
    });
    let mut classes = std::collections::BTreeSet::new();
    let mut failures = Vec::new();
    let (mut dispatches, mut keys) = (0, 0);
    for ((p, (c, _, _)), (class, n, k, f)) in jobs.iter().zip(per_job) {
        classes.insert(format!("{class:?}"));
        dispatches += n;
        keys += k;
        failures.extend(f.into_iter().map(|f| format!("[{}, {c}] {f}", profiles[*p].0)));
    }
    eprintln!(
        "{dispatches} dispatches of {} engines ({keys} kernel variants counted per engine, {} distinct) in {:.1} s",
        jobs.len(),
        cache.lock().unwrap().len(),
        t0.elapsed().as_secs_f64()
    );
    assert_eq!(classes.len(), 2, "both adapter classes: {classes:?}");
    assert!(failures.is_empty(), "{} dispatches disagree with their WGSL:\n{}", failures.len(), failures.join("\n"));
}
