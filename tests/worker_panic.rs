//! A panic in any thread the library starts comes back as `Error::WorkerPanic`, never as an abort
//! or a panic in the caller: the pipeline-compile workers of `KernelRegistry::precompile`, the
//! camera threads of `load_frame_on` and `run_scene`'s next-frame loader. The panics are injected
//! (`ssr_gpu::error::fault`, one kind per test, so the tests of this binary do not disarm each
//! other's); after each, the same call works again.

mod common;
use common::*;

use ssr_gpu::error::fault::{arm, Worker};
use ssr_gpu::io::preprocess::load_frame_on;
use ssr_gpu::io::scene::Scene;
use ssr_gpu::kernels::registry::{Define, KernelKey, KernelRegistry};
use ssr_gpu::Error;

fn demo_scene() -> Scene {
    Scene::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo_scene")).unwrap()
}

#[track_caller]
fn assert_worker_panic(r: Result<impl std::fmt::Debug, Error>, what: &str) {
    match r {
        Err(Error::WorkerPanic { what: w, message }) => {
            assert!(w.contains(what), "{w}");
            assert!(message.contains("injected fault"), "{message}");
            let e = Error::WorkerPanic { what: w, message };
            eprintln!("as expected: {e}");
        }
        other => panic!("expected WorkerPanic ({what}), got {other:?}"),
    }
}

#[test]
fn a_panicking_compile_worker_is_a_typed_error() {
    let gpu = gpu();
    let registry = KernelRegistry::new(&gpu.ctx);
    let keys: Vec<KernelKey> =
        [16, 32, 64, 128].map(|wg| KernelKey::new("softmax", "row_wg", vec![Define::U32("WG", wg)])).to_vec();
    let threads = KernelRegistry::compile_threads(&gpu.ctx, keys.len());
    assert!(threads > 1, "needs a parallel compile to test its workers ({threads} thread)");
    arm(Worker::PipelineCompile);
    assert_worker_panic(registry.precompile(&gpu.ctx, &keys), "pipeline compile");
    // The registry is still usable: what the panicked worker left is compiled now.
    registry.precompile(&gpu.ctx, &keys).unwrap();
    assert_eq!(registry.len(), keys.len());
    gpu.ctx.check_errors().unwrap();
}

#[test]
fn a_panicking_camera_thread_is_a_typed_error() {
    let scene = demo_scene();
    arm(Worker::Camera);
    assert_worker_panic(load_frame_on(&scene, 0, false, 6).map(|_| ()), "frame 0 (token 'demo-sample-0001') camera");
    assert!(load_frame_on(&scene, 0, false, 6).is_ok());
}

/// The loader of frame 0 panics: run_scene returns the error before any frame runs (so no GPU
/// work) and writes no results.
#[test]
fn a_panicking_frame_loader_is_a_typed_error() {
    use ssr_gpu::engine::{CacheDir, Engine, EngineOptions};
    use ssr_gpu::synthetic::{write_weights_safetensors, Recipe};
    let dir = tempfile::tempdir().unwrap();
    let recipe =
        Recipe::load(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/seed7/recipe.json")).unwrap();
    let wp = dir.path().join("weights.safetensors");
    write_weights_safetensors(&recipe, &wp).unwrap();
    let engine = Engine::new(&wp, EngineOptions { cache: CacheDir::Off, ..Default::default() }).unwrap();
    let mut session = engine.session().unwrap();
    let out = dir.path().join("out");
    arm(Worker::FrameLoader);
    let r = ssr_gpu::io::scene_run::run_scene(&mut session, &demo_scene(), &out, false, |_| {});
    assert_worker_panic(r.map(|_| ()), "frame 0 (token 'demo-sample-0001') loader");
    assert!(listing(&out).is_empty(), "{:?}", listing(&out));
    assert_eq!(session.submits(), 0);
}
