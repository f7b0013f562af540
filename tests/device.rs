//! Adapter selection errors are typed and name what was asked for; the context reports its backend.

mod common;

use ssr_gpu::device::{BackendChoice, DeviceOptions};
use ssr_gpu::{Error, GpuContext};

#[test]
fn unknown_adapter_name_is_a_clear_error() {
    let opts = DeviceOptions { adapter: Some("no-such-gpu-xyz".into()), backend: None, ..Default::default() };
    match GpuContext::new(&opts) {
        Err(Error::NoAdapter(msg)) => {
            assert!(msg.contains("no-such-gpu-xyz") && msg.contains("adapters seen"), "{msg}")
        }
        other => panic!("expected NoAdapter, got {other:?}"),
    }
}

#[test]
fn unknown_backend_is_a_clear_error() {
    let e = BackendChoice::parse("cuda").unwrap_err().to_string();
    assert!(e.contains("unknown backend 'cuda'") && e.contains("vulkan"), "{e}");
}

#[test]
fn context_reports_adapter_and_capabilities() {
    let gpu = common::gpu();
    let d = gpu.ctx.describe();
    assert!(d.contains(&gpu.ctx.adapter_info.name));
    assert!(gpu.ctx.caps.max_storage_buffer_binding_size >= 128 << 20);
    gpu.ctx.check_errors().unwrap();
}

/// `DeviceOptions::class` forces the tiles and code paths of a class on the real adapter; the
/// device stays what it is.
#[test]
fn adapter_class_can_be_forced() {
    use ssr_gpu::device::AdapterClass;
    use ssr_gpu::kernels::tuning::TileTable;
    use ssr_gpu::kernels::Graph;
    let natural = common::gpu().ctx.class;
    let other = match natural {
        AdapterClass::Cpu => AdapterClass::Gpu,
        AdapterClass::Gpu => AdapterClass::Cpu,
    };
    let ctx = GpuContext::new(&DeviceOptions { class: Some(other), ..Default::default() }).unwrap();
    assert_eq!(ctx.class, other);
    assert!(ctx.class_forced());
    assert_eq!(ctx.is_software(), common::gpu().ctx.is_software(), "the device type is unchanged");
    let g = Graph::new(&ctx);
    assert_eq!(*g.target().tiles, TileTable::defaults(other));
    if other == AdapterClass::Gpu {
        assert_eq!(g.target().cpu_subgroup_size, None, "no CPU-only subgroup broadcast on the GPU class");
    }
    let same = GpuContext::new(&DeviceOptions { class: Some(natural), ..Default::default() }).unwrap();
    assert!(!same.class_forced());
}

/// SSR_GPU_REQUIRE_BACKEND holds for every context the process opens (engines and command-line
/// runs included, not only the tests' shared one): `ssr-gpu info` passes with the backend in use
/// and fails, naming both, with another.
#[test]
fn required_backend_is_enforced_for_every_context() {
    let have = format!("{:?}", common::gpu().ctx.adapter_info.backend);
    let other = if have == "Vulkan" { "Metal" } else { "Vulkan" };
    let info = |want: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_ssr-gpu"))
            .arg("info")
            .env(ssr_gpu::device::REQUIRE_BACKEND_ENV, want)
            .output()
            .unwrap()
    };
    let ok = info(&have.to_lowercase());
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    let bad = info(other);
    let err = String::from_utf8_lossy(&bad.stderr);
    assert_eq!(bad.status.code(), Some(1), "{err}");
    assert!(err.contains(&format!("SSR_GPU_REQUIRE_BACKEND={other}")) && err.contains(&have), "{err}");
}
