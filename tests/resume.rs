//! A scene run stopped part-way and resumed (`RunOptions::resume`) writes exactly what an
//! uninterrupted run writes, byte for byte; a SIGINT stops a run cleanly. On the demo scene (3
//! frames, synthetic seed-7 weights), with the runs in child processes (this test binary again,
//! `child_run`, through the library's `run_scene_with`, as `infer --scene --resume` calls it):
//!
//! 1. an uninterrupted run, in this process: the reference outputs;
//! 2. as `infer --tensors --resume`: the demo scene's exported frame bundles with frames 0 and 1's
//!    outputs in place: frame 2, computed from frame 1's saved BEV, equals the reference's;
//! 3. a child sent SIGINT once frame 0 is reported: it finishes frame 1 (in flight), writes no
//!    results.jsonl / predictions.json and nothing partial, and exits with `Error::Interrupted`;
//! 4. a resuming child (frames 0 and 1 kept) is SIGKILLed at a random moment after it started
//!    computing frame 2 from frame 1's saved BEV;
//! 5. a second resume finishes the run: every file equals the reference's (results.jsonl up to
//!    its timings and `resumed` marks).
//!
//! A damaged bundle is recomputed, not kept: `read_output_bundle`'s checksum is tested in
//! src/io/frame_bundle.rs (a frame less here).
//!
//! Cost: 7 full frames and part of one (3 + 1 + 2, the killed run's frame 2, the final frame 2).

mod common;
use common::listing;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use ssr_gpu::engine::{CacheDir, Engine, EngineOptions};
use ssr_gpu::io::scene::Scene;
use ssr_gpu::io::scene_run::{file_stem_for, run_scene_with, stop_on_sigint, RunOptions};
use ssr_gpu::synthetic::{write_weights_safetensors, Recipe};
use ssr_gpu::Error;

const CHILD_ENV: &str = "SSR_GPU_TEST_RESUME_CHILD";
/// Exit status of a child whose run was interrupted.
const INTERRUPTED: i32 = 3;

fn demo_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo_scene")
}

fn engine_options(cache: &Path) -> EngineOptions {
    EngineOptions { cache: CacheDir::Dir(cache.to_path_buf()), ..Default::default() }
}

/// The run of a child process: `CHILD_ENV` = "weights\ncache\nout\nresume" (0 or 1). Exits 0 when
/// the run completes, [`INTERRUPTED`] on `Error::Interrupted`, 1 on any other error.
#[test]
#[ignore = "the child process of scene_run_resumes_bit_identically (run with SSR_GPU_TEST_RESUME_CHILD)"]
fn child_run() {
    let Ok(spec) = std::env::var(CHILD_ENV) else {
        eprintln!("child_run is started by scene_run_resumes_bit_identically; nothing to do on its own");
        return;
    };
    let parts: Vec<&str> = spec.lines().collect();
    let [weights, cache, out, resume] = parts[..] else { panic!("bad {CHILD_ENV}: {spec:?}") };
    let stop = stop_on_sigint().unwrap();
    let engine = Engine::new(Path::new(weights), engine_options(Path::new(cache))).unwrap();
    let mut session = engine.session().unwrap();
    let scene = Scene::load(&demo_dir()).unwrap();
    let opts = RunOptions { png: true, resume: resume == "1", stop: Some(stop), ..Default::default() };
    let r = run_scene_with(&mut session, &scene, Path::new(out), &opts, |r| {
        eprintln!("child: frame {} written (resumed {})", r.index, r.resumed)
    });
    match r {
        Ok(_) => std::process::exit(0),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(if matches!(e, Error::Interrupted(_)) { INTERRUPTED } else { 1 })
        }
    }
}

struct Run {
    child: Child,
    stderr: PathBuf,
}

impl Run {
    fn start(weights: &Path, cache: &Path, out: &Path, resume: bool, stderr: PathBuf) -> Run {
        let spec = format!("{}\n{}\n{}\n{}", weights.display(), cache.display(), out.display(), resume as u8);
        let child = Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "child_run", "--ignored", "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, spec)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&stderr).unwrap())
            .spawn()
            .unwrap();
        Run { child, stderr }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }

    /// Wait (up to 10 min) until `cond` holds; panics with the child's log if it exits first.
    fn wait_until(&mut self, what: &str, cond: impl Fn(&Run) -> bool) {
        let t0 = Instant::now();
        while !cond(self) {
            if let Some(st) = self.child.try_wait().unwrap() {
                panic!("child exited ({st}) before {what}:\n{}", self.log());
            }
            assert!(t0.elapsed() < Duration::from_secs(600), "timed out waiting for {what}:\n{}", self.log());
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn wait(mut self) -> (std::process::ExitStatus, String) {
        let st = self.child.wait().unwrap();
        (st, self.log())
    }
}

/// results.jsonl without what differs between runs: the timings, the `resumed` marks and the
/// output directory.
fn comparable_jsonl(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            let o = v.as_object_mut().unwrap();
            o.remove("timing_ms").expect("timing_ms");
            o.remove("resumed");
            let out = PathBuf::from(o["output"].as_str().unwrap());
            o.insert("output".into(), out.file_name().unwrap().to_string_lossy().into_owned().into());
            v
        })
        .collect()
}

/// Every file of `got` named in `names` (the frame outputs and PNGs) has the same bytes as in
/// `want`; a frame figure (`*.frame.png`), whose caption prints the frame's measured times, the
/// same picture size.
fn assert_same_files(want: &Path, got: &Path, names: &[String]) {
    for n in names {
        let (a, b) = (std::fs::read(want.join(n)).unwrap(), std::fs::read(got.join(n)));
        let b = b.unwrap_or_else(|e| panic!("{}: {e}", got.join(n).display()));
        if n.ends_with(".frame.png") {
            let size = |bytes: &[u8]| image::load_from_memory(bytes).map(|i| (i.width(), i.height())).unwrap();
            assert_eq!(size(&a), size(&b), "{n}: the frame figure's size differs from the uninterrupted run's");
            continue;
        }
        assert!(a == b, "{n} differs from the uninterrupted run's ({} vs {} bytes)", a.len(), b.len());
    }
}

#[test]
#[ignore = "7 full frames: run by `bash scripts/test.sh --full` (out of the default suite until it is trimmed under CI's limit, issue 27)"]
fn scene_run_resumes_bit_identically_after_sigkill_and_stops_cleanly_on_sigint() {
    let tmp = tempfile::tempdir().unwrap();
    let recipe = Recipe::load(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/seed7/recipe.json")).unwrap();
    let weights = tmp.path().join("weights.safetensors");
    write_weights_safetensors(&recipe, &weights).unwrap();
    let cache = tmp.path().join("cache");
    let scene = Scene::load(&demo_dir()).unwrap();
    let stems: Vec<String> = scene.frames.iter().map(|f| file_stem_for(&f.token)).collect();
    let frame_files = |i: usize| -> Vec<String> {
        ["out.safetensors", "attention.png", "bev.png", "front.png", "frame.png"]
            .iter()
            .map(|k| format!("{}.{k}", stems[i]))
            .collect()
    };

    // 1. The reference: uninterrupted, in this process (its pipeline cache serves the children).
    let reference = tmp.path().join("reference");
    let engine = Engine::new(&weights, engine_options(&cache)).unwrap();
    let mut session = engine.session().unwrap();
    let opts = RunOptions { png: true, ..Default::default() };
    let reports = run_scene_with(&mut session, &scene, &reference, &opts, |_| {}).unwrap();
    drop(session);

    // 2. Frame bundles (`infer --tensors --resume`): the demo scene exported (the same frames, bit
    // for bit: tests/export_scene.rs), the reference's bundles of frames 0 and 1 in place; the
    // resumed run computes frame 2 only, from frame 1's BEV and its bundle's pose and token.
    let bundles = tmp.path().join("bundles");
    let inputs: Vec<PathBuf> =
        ssr_gpu::io::export::export_scene(&scene, &bundles, |_| {}).unwrap().into_iter().map(|r| r.output).collect();
    let tensors_out = tmp.path().join("tensors_out");
    std::fs::create_dir_all(&tensors_out).unwrap();
    let outputs: Vec<PathBuf> =
        inputs.iter().map(|f| ssr_gpu::io::frame_bundle::output_path(&tensors_out, f)).collect();
    for i in 0..2 {
        std::fs::copy(reference.join(format!("{}.out.safetensors", stems[i])), &outputs[i]).unwrap();
    }
    let mut session = engine.session().unwrap();
    let opts = RunOptions { resume: true, ..Default::default() };
    let r = ssr_gpu::io::scene_run::run_bundles(&mut session, &inputs, &tensors_out, &opts, |_| {}).unwrap();
    assert_eq!(r.iter().map(|r| r.resumed).collect::<Vec<_>>(), [true, true, false]);
    assert!(r[2].history, "frame 2 continues frame 1's scene");
    let want = std::fs::read(reference.join(format!("{}.out.safetensors", stems[2]))).unwrap();
    assert!(std::fs::read(&outputs[2]).unwrap() == want, "frame 2 resumed from bundles differs from the scene run's");
    drop(session);
    drop(engine);
    let frame_s = reports[1].run_ms / 1e3;
    eprintln!("reference: frames {:?} ms", reports.iter().map(|r| r.run_ms.round()).collect::<Vec<_>>());
    let mut all: Vec<String> = (0..3).flat_map(frame_files).collect();
    all.extend(["predictions.json".to_string(), "results.jsonl".to_string()]);
    all.sort();
    assert_eq!(listing(&reference), all);

    // 3. SIGINT while frame 1 runs: frame 1 is finished, then the run stops.
    let out = tmp.path().join("out");
    let mut run = Run::start(&weights, &cache, &out, false, tmp.path().join("sigint.log"));
    // After frame 0 is reported (its bundle and PNGs written), so the signal lands in frame 1 (or,
    // rarely, just before it: then the run stops before frame 1).
    run.wait_until("frame 0 is written", |r| r.log().contains("child: frame 0 written"));
    let pid = run.child.id().to_string();
    assert!(Command::new("kill").args(["-INT", &pid]).status().unwrap().success());
    let (st, log) = run.wait();
    eprintln!("SIGINT child:\n{log}");
    assert_eq!(st.code(), Some(INTERRUPTED), "{st}:\n{log}");
    let done = if out.join(&frame_files(1)[0]).exists() { 2 } else { 1 };
    assert!(log.contains(&format!("error: interrupted: stopped before frame {done} of 3")), "{log}");
    let mut finished: Vec<String> = (0..done).flat_map(frame_files).collect();
    finished.sort();
    assert_eq!(listing(&out), finished, "after SIGINT: the finished frames, nothing partial, no results");
    assert_same_files(&reference, &out, &finished);

    // 4. A resume (the finished frames kept) SIGKILLed at a random moment within 0.6 frame times
    // after it started computing the next frame from the last kept one's saved BEV: inside that
    // frame (its first frame with history also compiles the history plan, so it takes longer
    // than a reference frame). The kill must be what ended it (session 11's run drew 1.35 frame
    // times, and the child had finished before the signal).
    let mut run = Run::start(&weights, &cache, &out, true, tmp.path().join("sigkill.log"));
    run.wait_until("the resumed run starts computing", |r| r.log().contains("continues from"));
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().subsec_nanos();
    let delay = frame_s * 0.6 * (nanos % 1000) as f64 / 1000.0;
    eprintln!("SIGKILL in {delay:.1} s (a frame takes {frame_s:.1} s)");
    std::thread::sleep(Duration::from_secs_f64(delay));
    let _ = run.child.kill(); // an error only if it already finished, which the assert below reports
    let (st, log) = run.wait();
    eprintln!("SIGKILLed child ({st}):\n{log}");
    {
        use std::os::unix::process::ExitStatusExt;
        assert_eq!(st.signal(), Some(9), "the child was not SIGKILLed mid-frame ({st}):\n{log}");
    }
    assert!(!log.contains(&format!("child: frame {done} written")), "frame {done} finished before the kill:\n{log}");
    assert!(log.contains(&format!("resume: {done} of 3 frames verified and kept")), "{log}");
    let token = &scene.frames[done].token;
    assert!(log.contains(&format!("frame {done} (token '{token}') continues from frame {}", done - 1)), "{log}");

    // 5. Resume to the end.
    let run = Run::start(&weights, &cache, &out, true, tmp.path().join("resume.log"));
    let (st, log) = run.wait();
    eprintln!("final resume:\n{log}");
    assert!(st.success(), "{st}:\n{log}");
    assert!(log.contains("frames verified and kept"), "{log}");
    assert_eq!(listing(&out), all, "the resumed directory holds what the reference holds, no leftovers");
    let files: Vec<String> = all.iter().filter(|n| *n != "results.jsonl").cloned().collect();
    assert_same_files(&reference, &out, &files);
    assert_eq!(comparable_jsonl(&out.join("results.jsonl")), comparable_jsonl(&reference.join("results.jsonl")));
}
