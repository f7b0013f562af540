//! `ssr-gpu soak`: a long run through one session that must neither leak nor drift. Frames cycle
//! through a few base frames under a new scene token every `frames / scenes` frames (each scene
//! change resets the temporal state), and the run reports host memory (VmRSS / VmHWM of
//! /proc/self/status) and GPU memory (the wgpu allocator's report, where the backend has one:
//! Vulkan and DX12) at the first frame, after warm-up, periodically and at the end. It fails on
//! memory growth beyond the tolerances, or when a scene's first frame — the same input with no
//! history each time — is not bit-identical to the very first frame, or when the first frame
//! repeated at the end after a reset is not.

use std::time::Instant;

use crate::engine::{Engine, Frame, Outputs};
use crate::error::{Error, Result};
use crate::io::scene_run::StopFlag;

/// What to run and what counts as growth.
#[derive(Clone, Debug)]
pub struct SoakOptions {
    pub frames: usize,
    pub scenes: usize,
    /// Print a memory sample every this many frames (0: only first, warm-up and end).
    pub every: usize,
    /// Allowed host RSS growth from the warm-up sample to the end (bytes).
    pub host_tolerance: u64,
    /// Allowed growth of the GPU allocator's allocated bytes from warm-up to the end (bytes).
    pub gpu_tolerance: u64,
    /// Stop between frames when this is requested (`ssr-gpu soak`: SIGINT): [`Error::Interrupted`]
    /// with the frames done and the memory samples so far.
    pub stop: Option<StopFlag>,
}

/// One memory sample.
#[derive(Clone, Debug, serde::Serialize)]
pub struct MemorySample {
    /// Frames completed when the sample was taken.
    pub frames_done: usize,
    pub host_rss_bytes: Option<u64>,
    pub host_hwm_bytes: Option<u64>,
    /// Bytes in live GPU allocations and in the allocator's memory blocks (None: no report on
    /// this backend).
    pub gpu_allocated_bytes: Option<u64>,
    pub gpu_reserved_bytes: Option<u64>,
}

/// The result of a soak run.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SoakReport {
    pub adapter: String,
    pub frames: usize,
    pub scene_changes: usize,
    pub wall_s: f64,
    pub median_frame_ms: f64,
    /// Scene-start frames compared bit for bit with the first frame (all equal, or the run fails).
    pub identical_checks: usize,
    pub samples: Vec<MemorySample>,
    pub host_growth_bytes: i64,
    pub gpu_growth_bytes: Option<i64>,
}

/// VmRSS and VmHWM of this process in bytes (None where /proc is not available).
pub fn host_memory() -> (Option<u64>, Option<u64>) {
    let Ok(s) = std::fs::read_to_string("/proc/self/status") else {
        return (None, None);
    };
    let field = |name: &str| {
        s.lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|kb| kb.parse::<u64>().ok())
            .map(|kb| kb * 1024)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

fn sample(engine: &Engine, frames_done: usize) -> MemorySample {
    let (rss, hwm) = host_memory();
    let report = engine.context().device.generate_allocator_report();
    MemorySample {
        frames_done,
        host_rss_bytes: rss,
        host_hwm_bytes: hwm,
        gpu_allocated_bytes: report.as_ref().map(|r| r.total_allocated_bytes),
        gpu_reserved_bytes: report.as_ref().map(|r| r.total_reserved_bytes),
    }
}

fn mib(b: Option<u64>) -> String {
    b.map_or("n/a".into(), |b| format!("{:.1} MiB", b as f64 / (1 << 20) as f64))
}

impl MemorySample {
    pub fn line(&self) -> String {
        format!(
            "after {:>5} frames: host RSS {} (peak {}), GPU allocated {} (reserved {})",
            self.frames_done,
            mib(self.host_rss_bytes),
            mib(self.host_hwm_bytes),
            mib(self.gpu_allocated_bytes),
            mib(self.gpu_reserved_bytes)
        )
    }
}

/// Whether two outputs are bit-identical in every returned tensor.
fn same_bits(a: &Outputs, b: &Outputs) -> bool {
    let eq = |x: &[f32], y: &[f32]| x.len() == y.len() && x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits());
    eq(&a.trajectories, &b.trajectories)
        && eq(&a.ego_fut_preds, &b.ego_fut_preds)
        && eq(&a.bev, &b.bev)
        && eq(&a.scene_tokens, &b.scene_tokens)
        && eq(&a.token_attention, &b.token_attention)
        && match (&a.future_bev, &b.future_bev) {
            (Some(x), Some(y)) => eq(x, y),
            (None, None) => true,
            _ => false,
        }
}

/// Run the soak. `base` frames are cycled within each scene (their scene tokens are replaced);
/// `on_sample` sees every memory sample as it is taken, `on_frame` every frame's outputs (frame
/// index, the repeat after the reset last, as frame `opts.frames`).
pub fn run(
    engine: &Engine,
    base: &[Frame],
    opts: &SoakOptions,
    mut on_sample: impl FnMut(&MemorySample),
    mut on_frame: impl FnMut(usize, &Outputs),
) -> Result<SoakReport> {
    if base.is_empty() || opts.frames == 0 || opts.scenes == 0 || opts.scenes > opts.frames {
        return Err(Error::InvalidArgument(format!(
            "soak needs base frames and 1 <= scenes <= frames (got {} base frames, {} frames, {} scenes)",
            base.len(),
            opts.frames,
            opts.scenes
        )));
    }
    let per_scene = opts.frames / opts.scenes;
    // Frame i: (scene, index within the scene); the last scene takes the remainder.
    let place = |i: usize| {
        let scene = (i / per_scene).min(opts.scenes - 1);
        (scene, i - scene * per_scene)
    };
    // Growth is measured from the warm-up sample, taken once both plans (no history, history) are
    // compiled: after the first frame with history, which is frame 2 unless the first scenes have
    // one frame each (3 frames over 2 scenes: frame 3). Without any history frame there is one
    // plan, compiled by frame 1.
    let warm = (0..opts.frames).find(|&i| place(i).1 > 0).map_or(1, |i| i + 1);
    let mut session = engine.session()?;
    let mut samples = vec![sample(engine, 0)];
    on_sample(&samples[0]);
    let mut first: Option<Outputs> = None;
    let mut identical_checks = 0;
    let mut times = Vec::with_capacity(opts.frames);
    let mut scene_changes = 0;
    let t0 = Instant::now();
    for i in 0..opts.frames {
        if opts.stop.as_ref().is_some_and(|s| s.is_requested()) {
            let last = samples.last().expect("the start sample");
            return Err(Error::Interrupted(format!(
                "soak stopped before frame {i} of {} ({} bit-identity checks passed); last memory sample: {}",
                opts.frames,
                identical_checks,
                last.line()
            )));
        }
        let (scene, j) = place(i);
        let mut frame = base[j % base.len()].clone();
        frame.scene_token = Some(format!("soak-scene-{scene}"));
        let t = Instant::now();
        let out = session.run(&frame).map_err(|e| e.context(format!("soak frame {i} (scene {scene})")))?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        on_frame(i, &out);
        if j == 0 {
            if i > 0 {
                scene_changes += 1;
            }
            match &first {
                None => first = Some(out),
                Some(f) => {
                    if !same_bits(&out, f) {
                        return Err(Error::Graph(format!(
                            "soak frame {i}: the first frame of scene {scene} (the same input as frame 0, no \
                             history) is not bit-identical to frame 0"
                        )));
                    }
                    identical_checks += 1;
                }
            }
        }
        let done = i + 1;
        if done == 1 || done == warm || (opts.every > 0 && done % opts.every == 0) {
            samples.push(sample(engine, done));
            on_sample(samples.last().expect("just pushed"));
        }
    }
    // The very first input once more, after a reset: still bit-identical.
    session.reset();
    let mut frame = base[0].clone();
    frame.scene_token = Some("soak-scene-0".into());
    let again = session.run(&frame)?;
    on_frame(opts.frames, &again);
    if !same_bits(&again, first.as_ref().expect("at least one frame ran")) {
        return Err(Error::Graph("soak: frame 0 repeated after a reset is not bit-identical to frame 0".into()));
    }
    identical_checks += 1;
    let wall_s = t0.elapsed().as_secs_f64();
    let end = sample(engine, opts.frames + 1);
    on_sample(&end);
    samples.push(end.clone());

    let warm_sample = samples.iter().find(|s| s.frames_done == warm).cloned().unwrap_or_else(|| samples[0].clone());
    let diff = |a: Option<u64>, b: Option<u64>| Some(a? as i64 - b? as i64);
    let host_growth = diff(end.host_rss_bytes, warm_sample.host_rss_bytes).unwrap_or(0);
    let gpu_growth = diff(end.gpu_allocated_bytes, warm_sample.gpu_allocated_bytes);
    times.sort_by(|a, b| a.total_cmp(b));
    let report = SoakReport {
        adapter: engine.context().describe(),
        frames: opts.frames + 1,
        scene_changes,
        wall_s,
        median_frame_ms: times[times.len() / 2],
        identical_checks,
        samples,
        host_growth_bytes: host_growth,
        gpu_growth_bytes: gpu_growth,
    };
    let mut growth = Vec::new();
    if host_growth > opts.host_tolerance as i64 {
        growth.push(format!("host RSS grew by {host_growth} bytes (tolerance {})", opts.host_tolerance));
    }
    if let Some(g) = gpu_growth.filter(|&g| g > opts.gpu_tolerance as i64) {
        growth.push(format!("GPU allocations grew by {g} bytes (tolerance {})", opts.gpu_tolerance));
    }
    if !growth.is_empty() {
        return Err(Error::Graph(format!("soak: memory is not flat after warm-up: {}", growth.join("; "))));
    }
    Ok(report)
}
