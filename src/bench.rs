//! `ssr-gpu bench`: whole-frame latency (median, p90, FPS) and a per-stage table from GPU
//! timestamps, with each stage's FLOPs and compulsory bytes so its GFLOP/s and GB/s can be read
//! against the floor.

use std::time::Instant;

use crate::engine::{Engine, Frame};
use crate::error::{Error, Result};
use crate::graph::StageWork;

/// What to run.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub warmup: usize,
    pub frames: usize,
    /// The adapter's attainable peaks, for the "of floor" column; None: [`Peaks::known`].
    pub peaks: Option<Peaks>,
    /// One row per dispatch instead of per stage ([`crate::Session::set_profile_dispatches`]).
    pub per_dispatch: bool,
}

impl BenchOptions {
    /// The options make sense together: no warm-up frames with `frames == 0` (the first frame
    /// alone), which would run frames the report never shows. [`run`] checks this; a caller that
    /// builds an engine first can check before it.
    pub fn check(&self) -> Result<()> {
        if self.frames == 0 && self.warmup > 0 {
            return Err(Error::InvalidArgument(format!(
                "bench --frames 0 times the first frame alone; --warmup {} would run frames it never \
                 reports (leave --warmup out or make it 0, or pass --frames 1 or more)",
                self.warmup
            )));
        }
        Ok(())
    }
}

/// Attainable peaks of an adapter: a stage's floor is max(FLOPs / gflops, bytes / gbytes_per_s).
#[derive(Clone, Debug, serde::Serialize)]
pub struct Peaks {
    pub gflops: f64,
    /// 0: no bandwidth bound known (the floor is the FLOP floor alone).
    pub gbytes_per_s: f64,
    /// Where the figures come from.
    pub source: String,
}

impl Peaks {
    /// Built-in figures: on a CPU rasteriser (lavapipe) the best f32 GEMM measured on it (the
    /// value and its measurement are in docs/perf.md, session 7; the CPU's memory is not the limit
    /// at these rates). GPUs have none built in: pass `--peak-gflops` /
    /// `--peak-gbs` (the card's datasheet f32 FLOP rate and memory bandwidth, as
    /// tools/bench_gpu.sh does).
    pub fn known(class: crate::device::AdapterClass) -> Option<Peaks> {
        match class {
            crate::device::AdapterClass::Cpu => Some(Peaks {
                gflops: 27.5,
                gbytes_per_s: 0.0,
                source: "CPU adapter: best f32 GEMM measured on lavapipe, 2 cores (docs/perf.md)".into(),
            }),
            crate::device::AdapterClass::Gpu => None,
        }
    }

    /// The floor of `gflop` / `mbytes` of work, in ms.
    pub fn floor_ms(&self, gflop: f64, mbytes: f64) -> f64 {
        let compute = gflop / self.gflops * 1e3;
        let memory = if self.gbytes_per_s > 0.0 { mbytes * 1e-3 / self.gbytes_per_s * 1e3 } else { 0.0 };
        compute.max(memory)
    }
}

/// One row of the per-stage table.
#[derive(Clone, Debug, serde::Serialize)]
pub struct StageRow {
    pub stage: String,
    pub dispatches: usize,
    /// Median GPU time over the timed frames (ms).
    pub median_ms: f64,
    pub gflop: f64,
    pub mbytes: f64,
    pub gflops_per_s: f64,
    pub gbytes_per_s: f64,
    /// The stage's floor under the report's peaks (ms), and floor / measured (1 = at the floor).
    pub floor_ms: Option<f64>,
    pub of_floor: Option<f64>,
}

/// The result of a benchmark run.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchReport {
    pub adapter: String,
    pub backend: String,
    /// The engine's numeric precision ("f32" or "f16").
    pub precision: &'static str,
    /// The 3×3 stride-1 conv algorithm (`--conv-algo`).
    pub conv_algo: &'static str,
    pub timing: &'static str,
    pub engine_build_ms: f64,
    /// First frame, including the graph compilation of the session (pipelines, bind groups).
    pub first_frame_ms: f64,
    /// GPU time per stage of the first frame, ms (empty without timestamps). Against the
    /// stages' steady times it shows where a cold start goes: a CPU rasteriser such as lavapipe
    /// JIT-compiles each pipeline at its first dispatch, inside these times.
    pub first_frame_stages: Vec<(String, f64)>,
    /// Pipelines compiled during the run, and their total compile time (part of the first frame).
    pub pipelines_compiled: usize,
    pub pipeline_compile_ms: f64,
    /// Bytes of driver pipeline cache loaded from disk at engine start (0: cold start).
    pub pipeline_cache_loaded_bytes: usize,
    /// The pipeline cache file (None: disk cache off, or a backend without one).
    pub pipeline_cache_file: Option<String>,
    /// Tiles per shape class in use: (class, tiles).
    pub tiles: Vec<(String, String)>,
    /// Where the tile table came from: defaults, cache (file) or fresh tune (seconds).
    pub tile_source: String,
    /// Time of a fresh tune inside engine_build_ms (0 unless tuned in this run).
    pub tune_ms: f64,
    /// The slowest pipeline compiles: (kernel label, ms), slowest first.
    pub slowest_compiles: Vec<(String, f64)>,
    /// Every pipeline compiled: (kernel label, ms, WGSL bytes), slowest first.
    pub compiles: Vec<(String, f64, usize)>,
    /// Timed frames (0 with `first_frame_only`).
    pub frames: usize,
    /// `--frames 0`: no timed frames; the latency figures and the per-stage table are the first
    /// frame's, pipeline compiles and lavapipe's JIT included.
    pub first_frame_only: bool,
    pub median_ms: f64,
    pub p90_ms: f64,
    /// Median process CPU time per timed frame, all threads (ms; Linux only). On a CPU adapter it
    /// is the work itself, which a shared machine's load does not stretch as it stretches the wall
    /// clock: CPU / cores estimates the frame on an idle machine.
    pub cpu_ms: Option<f64>,
    pub fps: f64,
    pub frame_gflop: f64,
    /// The peaks the floors are computed from (None: unknown for this adapter).
    pub peaks: Option<Peaks>,
    /// Sum of the stages' floors (ms) and that over the median frame.
    pub frame_floor_ms: Option<f64>,
    pub frame_of_floor: Option<f64>,
    pub stages: Vec<StageRow>,
}

impl StageRow {
    /// A row from the stage's median time and work; the floor columns need `peaks`.
    pub fn new(stage: &str, dispatches: usize, ms: f64, gflop: f64, mbytes: f64, peaks: Option<&Peaks>) -> Self {
        let floor_ms = peaks.map(|p| p.floor_ms(gflop, mbytes));
        StageRow {
            stage: stage.to_string(),
            dispatches,
            median_ms: ms,
            gflop,
            mbytes,
            gflops_per_s: gflop / (ms * 1e-3),
            gbytes_per_s: mbytes * 1e-3 / (ms * 1e-3),
            floor_ms,
            of_floor: floor_ms.map(|f| f / ms),
        }
    }
}

/// Sum of the stages' floors (None without peaks).
fn frame_floor_ms(stages: &[StageRow], peaks: Option<&Peaks>) -> Option<f64> {
    peaks.map(|_| stages.iter().filter_map(|r| r.floor_ms).sum())
}

/// User + system CPU seconds of this process so far, all threads (`/proc/self/stat` fields 14 and
/// 15, in the kernel's fixed USER_HZ of 100 ticks per second); None where that file is missing.
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // The command name (field 2) may contain spaces: count from the closing parenthesis.
    let fields: Vec<&str> = stat.get(stat.rfind(')')? + 1..)?.split_whitespace().collect();
    let ticks = |i: usize| fields.get(i)?.parse::<f64>().ok();
    Some((ticks(11)? + ticks(12)?) / 100.0)
}

/// Passes of the same stage within a frame summed: (stage, ms) in first-seen order.
fn sum_by_stage(stage_ns: &[(String, u64)]) -> Vec<(String, f64)> {
    let mut out: Vec<(String, f64)> = Vec::new();
    for (name, ns) in stage_ns {
        match out.iter_mut().find(|(n, _)| n == name) {
            Some(e) => e.1 += *ns as f64 * 1e-6,
            None => out.push((name.clone(), *ns as f64 * 1e-6)),
        }
    }
    out
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Run `frames` cyclically through one session (so every frame after the first has history, as in
/// a driving stream), `opts.warmup` untimed frames first. `engine_build_ms` is the caller's
/// measurement of `Engine::new`. With `opts.frames == 0` only the first frame runs, and the report
/// is of it ([`BenchReport::first_frame_only`]): a cold start in one frame instead of two.
pub fn run(engine: &Engine, frames: &[Frame], opts: &BenchOptions, engine_build_ms: f64) -> Result<BenchReport> {
    if frames.is_empty() {
        return Err(Error::InvalidArgument("bench needs at least one frame to run".into()));
    }
    opts.check()?;
    let first_frame_only = opts.frames == 0;
    let ctx = engine.context();
    let mut session = engine.session()?;
    let timestamps = ctx.caps.timestamps;
    session.set_profiling(timestamps);
    session.set_profile_dispatches(opts.per_dispatch && timestamps);

    let t0 = Instant::now();
    let c0 = process_cpu_seconds();
    let first = session.run(&frames[0])?;
    let first_frame_ms = t0.elapsed().as_secs_f64() * 1e3;
    let first_cpu_ms = c0.zip(process_cpu_seconds()).map(|(c0, c1)| (c1 - c0) * 1e3);
    let first_frame_stages = sum_by_stage(&first.stage_ns);

    let mut wall = Vec::with_capacity(opts.frames.max(1));
    let mut cpu = Vec::with_capacity(opts.frames);
    let mut per_stage: Vec<(String, Vec<f64>)> = Vec::new();
    if first_frame_only {
        wall.push(first_frame_ms);
        cpu.extend(first_cpu_ms);
        per_stage = first_frame_stages.iter().map(|(n, ms)| (n.clone(), vec![*ms])).collect();
    }
    for i in 0..opts.warmup + opts.frames {
        let f = &frames[(i + 1) % frames.len()];
        let t = Instant::now();
        let c0 = process_cpu_seconds();
        let out = session.run(f)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let c1 = process_cpu_seconds();
        if i < opts.warmup {
            continue;
        }
        wall.push(ms);
        if let (Some(c0), Some(c1)) = (c0, c1) {
            cpu.push((c1 - c0) * 1e3);
        }
        for (name, ms) in sum_by_stage(&out.stage_ns) {
            match per_stage.iter_mut().find(|(n, _)| *n == name) {
                Some(e) => e.1.push(ms),
                None => per_stage.push((name, vec![ms])),
            }
        }
    }
    wall.sort_by(|a, b| a.total_cmp(b));
    let median_ms = percentile(&wall, 0.5);
    cpu.sort_by(|a, b| a.total_cmp(b));
    let cpu_ms = (cpu.len() == wall.len()).then(|| percentile(&cpu, 0.5));

    // The graph the reported frames ran: the history graph, or the first frame's.
    let work: Vec<StageWork> = session.stage_work(!first_frame_only).map(|w| w.to_vec()).unwrap_or_default();
    // The device's peaks, whatever class its kernels were forced to (`--adapter-class`).
    let peaks =
        opts.peaks.clone().or_else(|| Peaks::known(crate::device::AdapterClass::of(ctx.adapter_info.device_type)));
    let mut stages = Vec::new();
    for w in &work {
        let mut times = per_stage.iter().find(|(n, _)| *n == w.stage).map(|e| e.1.clone()).unwrap_or_default();
        times.sort_by(|a, b| a.total_cmp(b));
        let ms = percentile(&times, 0.5);
        let (gflop, mb) = (w.flops as f64 * 1e-9, w.bytes as f64 * 1e-6);
        stages.push(StageRow::new(&w.stage, w.dispatches, ms, gflop, mb, peaks.as_ref()));
    }
    let frame_floor_ms = frame_floor_ms(&stages, peaks.as_ref());
    let mut records: Vec<(String, f64, usize)> =
        engine.pipeline_compile_records().into_iter().map(|(l, t, n)| (l, t * 1e3, n)).collect();
    records.sort_by(|a, b| b.1.total_cmp(&a.1));
    Ok(BenchReport {
        adapter: ctx.adapter_info.name.clone(),
        backend: format!("{:?}", ctx.adapter_info.backend),
        precision: engine.precision().name(),
        conv_algo: engine.conv_algo().name(),
        timing: if timestamps {
            "GPU timestamps per stage; wall clock per frame"
        } else {
            "wall clock only (no timestamp queries)"
        },
        engine_build_ms,
        first_frame_ms,
        first_frame_stages,
        pipelines_compiled: records.len(),
        pipeline_compile_ms: records.iter().map(|c| c.1).sum(),
        slowest_compiles: records.iter().take(3).map(|(l, t, _)| (l.clone(), *t)).collect(),
        compiles: records,
        pipeline_cache_loaded_bytes: engine.pipeline_cache_loaded_bytes(),
        pipeline_cache_file: engine.pipeline_cache_file().map(|p| p.display().to_string()),
        tiles: engine.tile_table().rows(),
        tile_source: engine.tile_source().to_string(),
        tune_ms: match engine.tile_source() {
            crate::engine::TileSource::Tuned { seconds } => seconds * 1e3,
            _ => 0.0,
        },
        frames: if first_frame_only { 0 } else { wall.len() },
        first_frame_only,
        median_ms,
        p90_ms: percentile(&wall, 0.9),
        cpu_ms,
        fps: 1e3 / median_ms,
        frame_gflop: work.iter().map(|w| w.flops as f64).sum::<f64>() * 1e-9,
        frame_floor_ms,
        frame_of_floor: frame_floor_ms.map(|f| f / median_ms),
        peaks,
        stages,
    })
}

impl BenchReport {
    /// The human-readable table.
    pub fn table(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "adapter: {} ({}), precision {}, conv algorithm {}",
            self.adapter, self.backend, self.precision, self.conv_algo
        );
        let _ = writeln!(
            s,
            "engine build {:.0} ms, first frame (incl. graph compile) {:.0} ms",
            self.engine_build_ms, self.first_frame_ms
        );
        let _ = writeln!(
            s,
            "pipelines: {} compiled, {:.0} ms of compile time (summed over the compile threads); slowest: {}",
            self.pipelines_compiled,
            self.pipeline_compile_ms,
            self.slowest_compiles.iter().map(|(l, t)| format!("{l} {t:.0} ms")).collect::<Vec<_>>().join(", ")
        );
        let cache = match (&self.pipeline_cache_file, self.pipeline_cache_loaded_bytes) {
            (None, _) => "off".to_string(),
            (Some(f), 0) => format!("cold start (nothing loaded; saving to {f})"),
            (Some(f), n) => format!("warm start ({n} bytes loaded from {f})"),
        };
        let _ = writeln!(s, "pipeline cache: {cache}");
        let tiles: Vec<String> = self.tiles.iter().map(|(c, t)| format!("{c}: {t}")).collect();
        let _ = writeln!(s, "tiles ({}): {}", self.tile_source, tiles.join("; "));
        if self.first_frame_only {
            let _ = writeln!(
                s,
                "first frame only (--frames 0: compiles included): {:.2} ms, {:.1} GFLOP/frame ({:.2} GFLOP/s)",
                self.median_ms,
                self.frame_gflop,
                self.frame_gflop / (self.median_ms * 1e-3)
            );
        } else {
            let _ = writeln!(
                s,
                "{} frames: median {:.2} ms, p90 {:.2} ms, {:.2} FPS, {:.1} GFLOP/frame ({:.2} GFLOP/s)",
                self.frames,
                self.median_ms,
                self.p90_ms,
                self.fps,
                self.frame_gflop,
                self.frame_gflop / (self.median_ms * 1e-3)
            );
        }
        if let Some(c) = self.cpu_ms {
            let _ = writeln!(
                s,
                "process CPU time per frame (all threads): median {:.2} s ({:.1} x the wall clock)",
                c * 1e-3,
                c / self.median_ms
            );
        }
        let _ = writeln!(s, "timing: {}", self.timing);
        match (&self.peaks, self.frame_floor_ms, self.frame_of_floor) {
            (Some(p), Some(f), Some(of)) => {
                let bw = if p.gbytes_per_s > 0.0 { format!(", {:.0} GB/s", p.gbytes_per_s) } else { String::new() };
                let _ = writeln!(
                    s,
                    "floor: {:.1} GFLOP/s{bw} ({}); frame floor {f:.2} ms = {:.1} % of the median frame",
                    p.gflops,
                    p.source,
                    of * 100.0
                );
            }
            _ => {
                let _ = writeln!(s, "floor: unknown for this adapter (pass --peak-gflops and --peak-gbs)");
            }
        }
        let _ = writeln!(
            s,
            "{:<28} {:>5} {:>10} {:>9} {:>9} {:>9} {:>8} {:>10} {:>7}",
            "stage", "disp", "GPU ms", "GFLOP", "GFLOP/s", "MB", "GB/s", "floor ms", "floor%"
        );
        let opt =
            |v: Option<f64>, scale: f64, prec: usize| v.map_or("-".to_string(), |v| format!("{:.*}", prec, v * scale));
        for r in &self.stages {
            let _ = writeln!(
                s,
                "{:<28} {:>5} {:>10.3} {:>9.3} {:>9.2} {:>9.1} {:>8.2} {:>10} {:>7}",
                r.stage,
                r.dispatches,
                r.median_ms,
                r.gflop,
                r.gflops_per_s,
                r.mbytes,
                r.gbytes_per_s,
                opt(r.floor_ms, 1.0, 3),
                opt(r.of_floor, 100.0, 1)
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn process_cpu_time_grows_with_work() {
        let Some(c0) = process_cpu_seconds() else {
            eprintln!("no /proc/self/stat: CPU time not reported on this system");
            return;
        };
        // Spin until the counter has advanced by 0.1 s (or give up after a minute of wall clock).
        let t = Instant::now();
        let mut x = 0u64;
        let mut c1 = c0;
        while c1 - c0 < 0.1 && t.elapsed().as_secs() < 60 {
            for _ in 0..100_000 {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
            c1 = process_cpu_seconds().unwrap();
        }
        assert!(c1 - c0 >= 0.1, "process CPU time did not advance while spinning: {c0} -> {c1}");
    }

    #[test]
    fn floor_is_the_slower_of_compute_and_memory() {
        let p = Peaks { gflops: 100.0, gbytes_per_s: 1000.0, source: "test".into() };
        // 1 GFLOP at 100 GFLOP/s = 10 ms; 2 GB at 1000 GB/s = 2 ms.
        assert!((p.floor_ms(1.0, 2000.0) - 10.0).abs() < 1e-9);
        // 0.1 GFLOP = 1 ms; 5 GB = 5 ms.
        assert!((p.floor_ms(0.1, 5000.0) - 5.0).abs() < 1e-9);
        let compute_only = Peaks { gbytes_per_s: 0.0, ..p };
        assert!((compute_only.floor_ms(0.1, 5000.0) - 1.0).abs() < 1e-9);
    }

    fn report(peaks: Option<Peaks>) -> BenchReport {
        let row = |stage: &str, ms: f64, gflop: f64| StageRow::new(stage, 3, ms, gflop, 10.0, peaks.as_ref());
        let stages = vec![row("backbone.stem", 40.0, 2.0), row("head.navi", 5.0, 0.0)];
        let frame_floor_ms = frame_floor_ms(&stages, peaks.as_ref());
        BenchReport {
            adapter: "test".into(),
            backend: "Vulkan".into(),
            precision: "f32",
            conv_algo: "auto",
            timing: "wall",
            engine_build_ms: 1.0,
            first_frame_ms: 2.0,
            first_frame_stages: vec![],
            pipelines_compiled: 0,
            pipeline_compile_ms: 0.0,
            pipeline_cache_loaded_bytes: 0,
            pipeline_cache_file: None,
            tiles: vec![],
            tile_source: "defaults".into(),
            tune_ms: 0.0,
            slowest_compiles: vec![],
            compiles: vec![],
            frames: 1,
            first_frame_only: false,
            median_ms: 50.0,
            p90_ms: 50.0,
            cpu_ms: None,
            fps: 20.0,
            frame_gflop: 2.0,
            frame_floor_ms,
            frame_of_floor: frame_floor_ms.map(|f| f / 50.0),
            peaks,
            stages,
        }
    }

    #[test]
    fn table_has_floor_columns() {
        let r = report(Some(Peaks { gflops: 100.0, gbytes_per_s: 0.0, source: "test".into() }));
        let t = r.table();
        // stem: 2 GFLOP at 100 GFLOP/s = 20 ms of 40 ms measured = 50 %.
        let stem = t.lines().find(|l| l.starts_with("backbone.stem")).unwrap();
        assert!(stem.contains("20.000") && stem.trim_end().ends_with("50.0"), "{stem}");
        assert!(t.contains("frame floor 20.00 ms = 40.0 % of the median frame"), "{t}");
        let unknown = report(None).table();
        assert!(unknown.contains("floor: unknown"), "{unknown}");
        assert!(unknown.lines().find(|l| l.starts_with("backbone.stem")).unwrap().trim_end().ends_with('-'));
    }

    #[test]
    fn first_frame_only_table_says_so_and_has_no_percentiles() {
        let r = BenchReport { frames: 0, first_frame_only: true, ..report(None) };
        let t = r.table();
        assert!(t.contains("first frame only (--frames 0: compiles included): 50.00 ms"), "{t}");
        assert!(!t.contains("p90") && !t.contains("FPS"), "{t}");
        assert!(t.lines().any(|l| l.starts_with("backbone.stem")), "{t}");
    }
}
