//! Device faults become typed errors, and the process can carry on: limits beyond the adapter's,
//! limits too small for the engine, a buffer over the binding limit, a shader that does not
//! compile, and a device lost in steady state (`device.destroy()`); after each, a new context (or
//! the same one, where the fault did not kill it) runs a graph correctly. Small graphs only; the
//! full-engine rebuild after a device loss is in tests/reliability_engine.rs.

mod common;
use common::*;

use ssr_gpu::graph::Plan;
use ssr_gpu::kernels::registry::{KernelKey, KernelRegistry};
use ssr_gpu::kernels::softmax::{softmax, softmax_reference};
use ssr_gpu::kernels::Graph;
use ssr_gpu::tensor::{DType, GpuTensor};
use ssr_gpu::{DeviceOptions, Error, GpuContext};

const ROWS: usize = 37;
const LEN: usize = 300;

/// softmax over [ROWS, LEN]: a small graph that needs a working device.
fn softmax_plan(ctx: &GpuContext, registry: &KernelRegistry) -> Plan {
    let mut g = Graph::new(ctx);
    let x = g.input("x", &[ROWS, LEN], DType::F32);
    let y = softmax(&mut g, "y", x, 0.7).unwrap();
    g.mark_output(y).unwrap();
    g.compile(ctx, registry).unwrap()
}

/// Compile and run the softmax graph on `ctx`, poisoned, against the CPU reference.
fn check_context_works(ctx: &GpuContext, registry: &KernelRegistry, seed: u64) {
    let x = Rng::new(seed).vec(ROWS * LEN, -3.0, 3.0);
    let plan = softmax_plan(ctx, registry);
    plan.poison(ctx, f32::NAN);
    let out = plan.run(ctx, &[("x", &x)]).unwrap();
    assert_close("softmax after a fault", &out.tensors["y"], &softmax_reference(&x, LEN, 0.7), 1e-4);
}

fn fresh_context() -> GpuContext {
    GpuContext::new(&DeviceOptions::default()).expect("a default context")
}

fn with_limits(limits: wgpu::Limits) -> DeviceOptions {
    DeviceOptions { limits: Some(limits), ..Default::default() }
}

#[test]
fn limits_beyond_the_adapter_are_a_typed_error_then_a_normal_context_works() {
    let base = fresh_context().device.limits();
    let too_much = wgpu::Limits { max_buffer_size: u64::MAX, max_compute_workgroups_per_dimension: u32::MAX, ..base };
    match GpuContext::new(&with_limits(too_much)) {
        Err(Error::AdapterLimit { details, .. }) => {
            assert!(
                details.contains("max_buffer_size") && details.contains("max_compute_workgroups_per_dimension"),
                "{details}"
            );
            assert!(details.contains("requested"), "{details}");
        }
        other => panic!("expected AdapterLimit, got {other:?}"),
    }
    let ctx = fresh_context();
    let registry = KernelRegistry::new(&ctx);
    check_context_works(&ctx, &registry, 1);
}

#[test]
fn limits_below_the_engine_needs_are_a_typed_error() {
    let base = fresh_context().device.limits();
    let small = wgpu::Limits { max_storage_buffer_binding_size: 1 << 20, ..base };
    match GpuContext::new(&with_limits(small)) {
        Err(Error::AdapterLimit { details, .. }) => {
            assert!(details.contains("max_storage_buffer_binding_size: need 134217728, requested 1048576"), "{details}")
        }
        other => panic!("expected AdapterLimit, got {other:?}"),
    }
}

#[test]
fn buffer_over_the_binding_limit_is_a_typed_error() {
    let gpu = gpu();
    let max = gpu.ctx.caps.max_storage_buffer_binding_size.min(gpu.ctx.caps.max_buffer_size);
    let n = (max / 4 + 1) as usize;
    match GpuTensor::empty(&gpu.ctx, "huge activation", &[n], DType::F32) {
        Err(Error::AdapterLimit { details, .. }) => assert!(details.contains("'huge activation'"), "{details}"),
        other => panic!("expected AdapterLimit, got {other:?}"),
    }
    // The same through a graph: an intermediate too large for one binding fails at compile.
    let mut g = Graph::new(&gpu.ctx);
    let x = g.input("x", &[n / LEN + 1, LEN], DType::F32);
    let y = softmax(&mut g, "too big", x, 1.0).unwrap();
    g.mark_output(y).unwrap();
    match g.compile(&gpu.ctx, &gpu.registry) {
        Err(Error::AdapterLimit { details, .. }) => {
            assert!(details.contains("max_storage_buffer_binding_size"), "{details}")
        }
        Err(other) => panic!("expected AdapterLimit, got {other:?}"),
        Ok(_) => panic!("a {}-byte binding compiled", 4 * n),
    }
    gpu.ctx.check_errors().unwrap();
    check_context_works(&gpu.ctx, &gpu.registry, 2);
}

#[test]
fn shader_compile_failure_is_a_typed_error_and_the_device_survives() {
    let gpu = gpu();
    // softmax.wgsl needs the header constant WG; without it the module does not compile.
    let key = KernelKey::new("softmax", "row_wg", vec![]);
    match gpu.registry.get(&gpu.ctx, &key) {
        Err(Error::Shader { kernel, message }) => {
            assert!(kernel.starts_with("softmax/row_wg"), "{kernel}");
            assert!(message.contains("WG"), "{message}");
        }
        other => panic!("expected Error::Shader, got {other:?}"),
    }
    // An entry point that does not exist fails at pipeline creation.
    let key = KernelKey::new("softmax", "no_such_entry", vec![ssr_gpu::kernels::registry::Define::U32("WG", 16)]);
    assert!(matches!(gpu.registry.get(&gpu.ctx, &key), Err(Error::Shader { .. })));
    gpu.ctx.check_errors().unwrap();
    check_context_works(&gpu.ctx, &gpu.registry, 3);
}

#[test]
fn device_lost_in_steady_state_is_device_lost_then_a_new_context_works() {
    let ctx = fresh_context();
    let registry = KernelRegistry::new(&ctx);
    let x = Rng::new(4).vec(ROWS * LEN, -3.0, 3.0);
    let plan = softmax_plan(&ctx, &registry);
    plan.run(&ctx, &[("x", &x)]).unwrap();
    ctx.device.destroy();
    match plan.run(&ctx, &[("x", &x)]) {
        Err(Error::DeviceLost(why)) => eprintln!("device lost as expected: {why}"),
        Err(other) => panic!("expected DeviceLost, got {other:?}"),
        Ok(_) => panic!("a run on a destroyed device returned outputs"),
    }
    // Everything after the loss keeps saying so, never returns results.
    assert!(matches!(ctx.check_errors(), Err(Error::DeviceLost(_))));
    drop(plan);
    drop(registry);
    drop(ctx);
    let ctx = fresh_context();
    let registry = KernelRegistry::new(&ctx);
    check_context_works(&ctx, &registry, 5);
}

/// Context added on the way up (e.g. the frame of a scene) keeps the variant, so a caller can still
/// tell a lost device (rebuild) from bad input (skip the frame).
#[test]
fn context_keeps_the_error_variant() {
    match Error::DeviceLost("Destroyed".into()).context("frame 3 (token 'a')") {
        Error::DeviceLost(m) => assert_eq!(m, "frame 3 (token 'a'): Destroyed"),
        other => panic!("{other:?}"),
    }
    assert!(matches!(Error::NonFiniteOutput("bev".into()).context("f"), Error::NonFiniteOutput(m) if m == "f: bev"));
}
