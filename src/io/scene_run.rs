//! `infer --scene DIR --out OUT [--png]` as a library function: every frame of a scene directory
//! is decoded, pre-processed (bev-encoder.md §1.1), run through one [`Session`] in order (the
//! scene tokens drive the temporal state, io.md §2) and written to
//!
//! * `OUT/<token>.out.safetensors` — the io.md §3 output bundle;
//! * `OUT/results.jsonl` — one JSON line per frame ([`FrameReport::to_json`]);
//! * `OUT/predictions.json` — `{ "predictions": { token: [[x, y] × 6] } }`, the format
//!   `eval --predictions` reads (io.md §5);
//! * with `png`: `OUT/<token>.attention.png`, `.bev.png`, `.front.png`, `.frame.png`
//!   ([`crate::viz::write_frame_pngs`]).
//!
//! Every file is written atomically, so a run that is killed leaves complete files only, and
//! results.jsonl / predictions.json only once every frame is done. With
//! [`RunOptions::resume`] a rerun keeps the frames whose output bundle reads back and verifies
//! ([`read_output_bundle`]: its CRC-32 and shapes) and computes the others; the first frame it
//! computes after a kept one starts from the kept frame's saved BEV and pose
//! ([`Session::restore`]), so every output is bit-identical to an uninterrupted run's.
//! [`RunOptions::stop`] (SIGINT through [`stop_on_sigint`]) ends a run between frames with
//! [`Error::Interrupted`], the frame in flight finished and written.
//!
//! [`run_bundles`] is the same for `infer --tensors` (frame bundles), [`predict_scenes`] for
//! `eval --weights` (scene directories, one session each).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use serde_json::{json, Value};

use super::atomic::{write_atomic, AtomicFile};
use super::frame_bundle::{
    output_path, output_tensor_names, read_frame_bundle, read_output_bundle, write_output_bundle, SavedOutputs,
};
use super::preprocess::load_frame;
use super::scene::{can_bus_rotation_warning, Command, Scene};
use crate::engine::Session;
use crate::error::{Error, Result};
use crate::viz;

/// What one frame produced.
#[derive(Clone, Debug)]
pub struct FrameReport {
    pub index: usize,
    pub token: String,
    pub scene_token: Option<String>,
    pub command: Command,
    /// Whether the previous frame's BEV was used.
    pub history: bool,
    /// [6, 2] selected plan (cumulative positions, m).
    pub trajectory: Vec<f32>,
    /// [3, 6, 2] all modes.
    pub trajectories: Vec<f32>,
    /// Wall time: image decode + pre-processing (on the loader thread, overlapped with the previous
    /// frame's run), model run, writing outputs (ms).
    pub load_ms: f64,
    pub run_ms: f64,
    pub write_ms: f64,
    pub output: PathBuf,
    pub pngs: Option<viz::FramePngs>,
    /// A warning about the input (can_bus slots 3–6 not [w, w, w, w]), if any.
    pub warning: Option<String>,
    /// Kept from an earlier run ([`RunOptions::resume`]): the outputs were read back, not
    /// computed; `load_ms` is the time the check took, `run_ms` and `write_ms` are 0.
    pub resumed: bool,
}

fn pairs(v: &[f32]) -> Vec<[f32; 2]> {
    v.chunks_exact(2).map(|c| [c[0], c[1]]).collect()
}

impl FrameReport {
    /// The JSON line: token, command, selected trajectory, all modes, timing.
    /// A kept frame ([`FrameReport::resumed`]) also has `"resumed": true`; its other fields are
    /// those of the run that computed it, except the timings.
    pub fn to_json(&self) -> Value {
        let mut v = json!({
            "frame": self.index,
            "token": self.token,
            "scene_token": self.scene_token,
            "command": self.command.name(),
            "k_cmd": self.command.index(),
            "history": self.history,
            "trajectory": pairs(&self.trajectory),
            "trajectories": self.trajectories.chunks_exact(12).map(pairs).collect::<Vec<_>>(),
            "timing_ms": { "load": self.load_ms, "run": self.run_ms, "write": self.write_ms,
                           "total": self.load_ms + self.run_ms + self.write_ms },
            "output": self.output.display().to_string(),
        });
        if self.resumed {
            v["resumed"] = json!(true);
        }
        v
    }
}

/// A token made safe as a file name.
pub fn file_stem_for(token: &str) -> String {
    let s: String =
        token.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect();
    if s.is_empty() || s.starts_with('.') {
        format!("frame{s}")
    } else {
        s
    }
}

/// A request to stop a run between frames. Cloned handles share one flag.
#[derive(Clone, Debug, Default)]
pub struct StopFlag(Arc<AtomicBool>);

impl StopFlag {
    pub fn new() -> Self {
        Self::default()
    }

    /// Ask the run to stop after the frame in flight.
    pub fn request(&self) {
        self.0.store(true, Ordering::SeqCst);
    }

    pub fn is_requested(&self) -> bool {
        self.0.load(Ordering::SeqCst)
    }
}

/// The process's SIGINT (Ctrl-C) flag: the first SIGINT requests a stop after the frame in flight;
/// a second one while the first is pending ends the process at once with status 130 (the files
/// already written are complete, being atomic). Installed on the first call; later calls return
/// the same flag.
pub fn stop_on_sigint() -> Result<StopFlag> {
    static FLAG: OnceLock<std::result::Result<StopFlag, String>> = OnceLock::new();
    let r = FLAG.get_or_init(|| {
        let flag = StopFlag::new();
        let install = || -> std::io::Result<()> {
            use signal_hook::{consts::SIGINT, flag as sig};
            // In this order: a SIGINT that finds the flag already set exits; otherwise it sets it.
            sig::register_conditional_shutdown(SIGINT, 130, flag.0.clone())?;
            sig::register(SIGINT, flag.0.clone())?;
            Ok(())
        };
        install().map(|()| flag.clone()).map_err(|e| e.to_string())
    });
    r.clone().map_err(|e| Error::io("installing the SIGINT handler", std::io::Error::other(e)))
}

/// How [`run_scene_with`] and [`run_bundles`] run.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Also write the PNGs of each frame (scenes only).
    pub png: bool,
    /// Keep the frames whose outputs are already in the output directory and verify; compute the
    /// rest, each scene continuing from its last kept frame's saved BEV (see the module docs).
    pub resume: bool,
    /// Stop between frames when this is requested: [`Error::Interrupted`], with every frame before
    /// it complete on disk and no results.jsonl / predictions.json.
    pub stop: Option<StopFlag>,
    /// A route (global frame, metres): every frame's navigation command is derived from it and the
    /// frame's can_bus ([`crate::io::route::command_from_route`]) instead of the frame's own.
    pub route: Option<Vec<[f64; 2]>>,
}

impl RunOptions {
    /// With [`RunOptions::route`], replace `frame`'s command by the route's; `what` names the frame
    /// in the error.
    fn apply_route(&self, frame: &mut crate::engine::Frame, what: &str) -> Result<()> {
        if let Some(route) = &self.route {
            let r = crate::io::route::command_from_route(route, &frame.can_bus).map_err(|e| e.context(what))?;
            frame.command = r.command.one_hot();
        }
        Ok(())
    }

    fn check_stop(&self, done: usize, total: usize, out: &Path) -> Result<()> {
        match &self.stop {
            Some(s) if s.is_requested() => Err(Error::Interrupted(format!(
                "stopped before frame {done} of {total}; the outputs of the frames before it in {} are complete, \
                 nothing partial was written (no results.jsonl or predictions.json); run again with --resume to \
                 go on from there",
                out.display()
            ))),
            _ => Ok(()),
        }
    }
}

/// The scene token each frame runs under in one session: its own, else the previous frame's, else
/// "" (as [`Session::run`] resolves a frame without one).
fn resolved_tokens<'a>(tokens: impl IntoIterator<Item = Option<&'a str>>) -> Vec<String> {
    let mut cur = String::new();
    tokens
        .into_iter()
        .map(|t| {
            if let Some(t) = t {
                cur = t.to_string();
            }
            cur.clone()
        })
        .collect()
}

/// Frame indices as "2, 4..=9" for a message.
fn ranges(idx: &[usize]) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && idx[j + 1] == idx[j] + 1 {
            j += 1;
        }
        parts.push(if i == j { idx[i].to_string() } else { format!("{}..={}", idx[i], idx[j]) });
        i = j + 1;
    }
    parts.join(", ")
}

/// Remove what a killed run left half-written in `out`: the temporaries ([`super::atomic::temp_path`]:
/// `.<name>.<pid>.<n>.tmp`) of the files named in `targets`, from other processes.
fn remove_stale_temps(out: &Path, targets: &[String]) {
    let Ok(rd) = std::fs::read_dir(out) else { return };
    let own = std::process::id().to_string();
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(inner) = name.strip_prefix('.').and_then(|n| n.strip_suffix(".tmp")) else { continue };
        let mut parts = inner.rsplitn(3, '.');
        let (_n, pid, target) = (parts.next(), parts.next(), parts.next());
        if pid.is_some_and(|p| p != own) && target.is_some_and(|t| targets.iter().any(|x| x == t)) {
            if std::fs::remove_file(e.path()).is_ok() {
                eprintln!("resume: removed {}, left unfinished by an earlier run", e.path().display());
            }
        }
    }
}

/// The resume check of every frame's output: `Some` for the ones to keep, each with its BEV only
/// where the next frame is computed (the others' BEVs are not needed). Prints to stderr which
/// frames are recomputed and why. `outputs[i]` is frame i's bundle, `extra[i]` other files it
/// needs (PNGs); `names[i]` names it in messages.
fn check_outputs(
    session: &Session,
    outputs: &[PathBuf],
    extra: &[Vec<PathBuf>],
    names: &[String],
) -> Vec<Option<(SavedOutputs, f64)>> {
    let engine = session.engine();
    let expected = output_tensor_names(engine.future_bev(), engine.dumps());
    let mut kept: Vec<Option<(SavedOutputs, f64)>> = Vec::with_capacity(outputs.len());
    let mut missing = Vec::new();
    for (i, path) in outputs.iter().enumerate() {
        let t0 = Instant::now();
        if !path.exists() {
            missing.push(i);
            kept.push(None);
            continue;
        }
        let checked = read_output_bundle(path).and_then(|s| {
            if s.tensors != expected {
                return Err(Error::InvalidInput(format!(
                    "{} holds {:?}, this run writes {expected:?} (other --future-bev / --dump options)",
                    path.display(),
                    s.tensors
                )));
            }
            match extra[i].iter().find(|p| !p.exists()) {
                Some(p) => Err(Error::InvalidInput(format!("{} is missing", p.display()))),
                None => Ok(s),
            }
        });
        match checked {
            Ok(s) => kept.push(Some((s, t0.elapsed().as_secs_f64() * 1e3))),
            Err(e) => {
                eprintln!("resume: {}: {e}; computing it again", names[i]);
                kept.push(None);
            }
        }
    }
    let n_kept = kept.iter().filter(|k| k.is_some()).count();
    eprintln!("resume: {n_kept} of {} frames verified and kept", outputs.len());
    if !missing.is_empty() {
        let (s, them) = if missing.len() > 1 { ("s", "them") } else { ("", "it") };
        eprintln!("resume: no output yet for frame{s} {}; computing {them}", ranges(&missing));
    }
    for i in 0..kept.len() {
        let next_computed = kept.get(i + 1).is_some_and(|k| k.is_none());
        if let Some((s, _)) = &mut kept[i] {
            if !next_computed {
                s.bev = Vec::new();
            }
        }
    }
    kept
}

/// Run every frame of `scene` through `session`, writing into `out` (created if needed).
/// `on_frame` is called after each frame (progress, printing).
pub fn run_scene(
    session: &mut Session,
    scene: &Scene,
    out: &Path,
    png: bool,
    on_frame: impl FnMut(&FrameReport),
) -> Result<Vec<FrameReport>> {
    run_scene_with(session, scene, out, &RunOptions { png, ..Default::default() }, on_frame)
}

/// [`run_scene`] with [`RunOptions`]: resume, a stop request.
pub fn run_scene_with(
    session: &mut Session,
    scene: &Scene,
    out: &Path,
    opts: &RunOptions,
    mut on_frame: impl FnMut(&FrameReport),
) -> Result<Vec<FrameReport>> {
    let png = opts.png;
    let n = scene.frames.len();
    std::fs::create_dir_all(out).map_err(|e| Error::io(format!("creating {}", out.display()), e))?;
    let jsonl_path = out.join("results.jsonl");
    // Committed (renamed into place) only after the last frame: a failed run leaves no results.jsonl.
    let mut jsonl =
        AtomicFile::create(&jsonl_path).map_err(|e| Error::io(format!("creating {}", jsonl_path.display()), e))?;
    let mut reports = Vec::with_capacity(n);
    let mut predictions = serde_json::Map::new();
    let stems: Vec<String> = scene.frames.iter().map(|f| file_stem_for(&f.token)).collect();
    let outputs: Vec<PathBuf> = stems.iter().map(|s| out.join(format!("{s}.out.safetensors"))).collect();
    let what = |i: usize| format!("frame {i} (token '{}')", scene.frames[i].token);
    let mut kept: Vec<Option<(SavedOutputs, f64)>> = if opts.resume {
        let pngs: Vec<Vec<PathBuf>> =
            stems.iter().map(|s| if png { viz::FramePngs::in_dir(out, s).all() } else { Vec::new() }).collect();
        let names: Vec<String> = (0..n).map(what).collect();
        let mut targets: Vec<String> = vec!["results.jsonl".into(), "predictions.json".into()];
        targets.extend(
            outputs
                .iter()
                .chain(pngs.iter().flatten())
                .filter_map(|p| p.file_name().map(|f| f.to_string_lossy().into_owned())),
        );
        remove_stale_temps(out, &targets);
        check_outputs(session, &outputs, &pngs, &names)
    } else {
        (0..n).map(|_| None).collect()
    };
    let tokens = resolved_tokens(scene.frames.iter().map(|f| f.scene_token.as_deref()));
    let todo: Vec<usize> = (0..n).filter(|&i| kept[i].is_none()).collect();
    // Frame i + 1 is decoded and pre-processed on a second thread while frame i runs: on a GPU the
    // six images can take longer than the model (~10 ms). A load error surfaces at its own frame, after the
    // frames before it are written, as in a sequential loop.
    let load = |i: usize| {
        crate::error::fault::hit(crate::error::fault::Worker::FrameLoader);
        let t0 = Instant::now();
        let lf = load_frame(scene, i, false);
        (lf, t0.elapsed().as_secs_f64() * 1e3)
    };
    std::thread::scope(|s| -> Result<()> {
        let mut next = todo.first().map(|&i| (i, s.spawn(move || load(i))));
        let mut todo_pos = 0;
        let mut restore: Option<(usize, Vec<f32>)> = None;
        let result = (|| -> Result<()> {
            for (i, sf) in scene.frames.iter().enumerate() {
                opts.check_stop(i, n, out)?;
                let report = if let Some((saved, check_ms)) = kept[i].take() {
                    if !saved.bev.is_empty() {
                        restore = Some((i, saved.bev));
                    }
                    FrameReport {
                        index: i,
                        token: sf.token.clone(),
                        scene_token: sf.scene_token.clone(),
                        command: Command::from_index(saved.k_cmd).unwrap_or(sf.command),
                        history: saved.history,
                        trajectory: saved.trajectory,
                        trajectories: saved.trajectories,
                        load_ms: check_ms,
                        run_ms: 0.0,
                        write_ms: 0.0,
                        output: outputs[i].clone(),
                        pngs: png.then(|| viz::FramePngs::in_dir(out, &stems[i])),
                        warning: can_bus_rotation_warning(&what(i), &sf.can_bus),
                        resumed: true,
                    }
                } else {
                    let (j, loader) = next.take().expect("frame i was being loaded");
                    debug_assert_eq!(i, j);
                    let (lf, load_ms) =
                        loader.join().map_err(|p| Error::worker_panic(format!("{} loader", what(i)), p))?;
                    let mut lf = lf?;
                    opts.apply_route(&mut lf.frame, &what(i))?;
                    todo_pos += 1;
                    next = todo.get(todo_pos).map(|&k| (k, s.spawn(move || load(k))));
                    if let Some((k, bev)) = restore.take() {
                        session.restore(&tokens[k], &scene.frames[k].can_bus, &bev)?;
                        eprintln!("resume: {} continues from {}'s saved BEV", what(i), what(k));
                    }
                    let t1 = Instant::now();
                    let o = session.run(&lf.frame).map_err(|e| e.context(what(i)))?;
                    let t2 = Instant::now();
                    let output = outputs[i].clone();
                    write_output_bundle(&output, &o)?;
                    let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
                    let pngs = if png {
                        let fo = viz::FrameOutputs {
                            token_attention: &o.token_attention,
                            trajectories: &o.trajectories,
                            selected: o.k_cmd,
                            stage_ns: &o.stage_ns,
                            load_ms,
                            run_ms: ms(t1, t2),
                        };
                        Some(viz::write_frame_pngs(out, &stems[i], scene, i, &fo)?)
                    } else {
                        None
                    };
                    let t3 = Instant::now();
                    FrameReport {
                        index: i,
                        token: sf.token.clone(),
                        scene_token: sf.scene_token.clone(),
                        command: Command::from_index(o.k_cmd).unwrap_or(sf.command),
                        history: o.history,
                        trajectory: o.trajectory,
                        trajectories: o.trajectories,
                        load_ms,
                        run_ms: ms(t1, t2),
                        write_ms: ms(t2, t3),
                        output,
                        pngs,
                        warning: can_bus_rotation_warning(&what(i), &sf.can_bus),
                        resumed: false,
                    }
                };
                writeln!(jsonl, "{}", report.to_json())
                    .map_err(|e| Error::io(format!("writing {}", jsonl_path.display()), e))?;
                predictions.insert(sf.token.clone(), json!(pairs(&report.trajectory)));
                on_frame(&report);
                reports.push(report);
            }
            Ok(())
        })();
        // A frame still being loaded when the run stopped early: joined (and dropped) here, so
        // that a panic in it cannot escape the scope.
        if let Some((_, h)) = next {
            let _ = h.join();
        }
        result
    })?;
    // A stop requested during the last frame: the run is complete, so it is written out.
    let pred_path = out.join("predictions.json");
    let text = serde_json::to_string_pretty(&json!({ "predictions": predictions })).expect("JSON of plain values");
    write_atomic(&pred_path, text.as_bytes()).map_err(|e| Error::io(format!("writing {}", pred_path.display()), e))?;
    jsonl.commit().map_err(|e| Error::io(format!("writing {}", jsonl_path.display()), e))?;
    Ok(reports)
}

/// What one frame bundle of [`run_bundles`] produced.
#[derive(Clone, Debug)]
pub struct BundleReport {
    pub index: usize,
    pub input: PathBuf,
    pub output: PathBuf,
    pub k_cmd: usize,
    pub history: bool,
    /// [6, 2] selected plan (cumulative positions, m).
    pub trajectory: Vec<f32>,
    /// Model run (0 for a kept frame), ms.
    pub run_ms: f64,
    /// Kept from an earlier run ([`RunOptions::resume`]), not computed.
    pub resumed: bool,
    /// A warning about the input (can_bus slots 3–6 not [w, w, w, w]), if any.
    pub warning: Option<String>,
}

/// `infer --tensors F1 F2 … --out DIR`: one session over the frame bundles in the given order, one
/// `DIR/<stem>.out.safetensors` per frame (io.md §3, §5). With [`RunOptions::resume`], bundles
/// whose output verifies are kept, as [`run_scene_with`] keeps scene frames; the frame after a
/// kept one continues from its saved BEV and the kept input bundle's can_bus and scene token.
pub fn run_bundles(
    session: &mut Session,
    inputs: &[PathBuf],
    out: &Path,
    opts: &RunOptions,
    mut on_frame: impl FnMut(&BundleReport),
) -> Result<Vec<BundleReport>> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(format!("creating {}", out.display()), e))?;
    let n = inputs.len();
    let outputs: Vec<PathBuf> = inputs.iter().map(|f| output_path(out, f)).collect();
    let mut kept = if opts.resume {
        let names: Vec<String> = inputs.iter().map(|f| f.display().to_string()).collect();
        let targets: Vec<String> =
            outputs.iter().filter_map(|p| p.file_name().map(|f| f.to_string_lossy().into_owned())).collect();
        remove_stale_temps(out, &targets);
        check_outputs(session, &outputs, &vec![Vec::new(); n], &names)
    } else {
        (0..n).map(|_| None).collect()
    };
    let mut reports = Vec::with_capacity(n);
    let mut restore: Option<(usize, Vec<f32>)> = None;
    for (i, f) in inputs.iter().enumerate() {
        opts.check_stop(i, n, out)?;
        let report = if let Some((saved, _)) = kept[i].take() {
            if !saved.bev.is_empty() {
                restore = Some((i, saved.bev));
            }
            BundleReport {
                index: i,
                input: f.clone(),
                output: outputs[i].clone(),
                k_cmd: saved.k_cmd,
                history: saved.history,
                trajectory: saved.trajectory,
                run_ms: 0.0,
                resumed: true,
                warning: None,
            }
        } else {
            let mut frame = read_frame_bundle(f)?;
            opts.apply_route(&mut frame, &f.display().to_string())?;
            if let Some((k, bev)) = restore.take() {
                // The kept frame's pose and scene token, resolved as the session would have.
                let mut tokens = Vec::with_capacity(k + 1);
                for p in &inputs[..=k] {
                    tokens.push(super::frame_bundle::frame_bundle_scene_token(p)?);
                }
                let token = resolved_tokens(tokens.iter().map(|t| t.as_deref())).pop().unwrap_or_default();
                let prev = read_frame_bundle(&inputs[k])?;
                session.restore(&token, &prev.can_bus, &bev)?;
                eprintln!("resume: {} continues from {}'s saved BEV", f.display(), inputs[k].display());
            }
            let t = Instant::now();
            let o = session.run(&frame).map_err(|e| e.context(f.display()))?;
            let run_ms = t.elapsed().as_secs_f64() * 1e3;
            write_output_bundle(&outputs[i], &o)?;
            BundleReport {
                index: i,
                input: f.clone(),
                output: outputs[i].clone(),
                k_cmd: o.k_cmd,
                history: o.history,
                trajectory: o.trajectory,
                run_ms,
                resumed: false,
                warning: can_bus_rotation_warning(&f.display().to_string(), &frame.can_bus),
            }
        };
        on_frame(&report);
        reports.push(report);
    }
    Ok(reports)
}

/// `eval --weights`: the selected plan of every frame of each scene directory, each scene through a
/// fresh session of `engine` (temporal state never crosses scene files), in order. With
/// `frames_out`, scene `i` runs as [`run_scene_with`] into `frames_out/<i>_<directory name>/` (so
/// that [`RunOptions::resume`] can continue a stopped evaluation; the scenes must be given in the
/// same order); without it nothing is written and `opts.resume` is an error. `on_frame` gets the
/// scene directory and each frame's report.
pub fn predict_scenes(
    engine: &crate::engine::Engine,
    scenes: &[PathBuf],
    frames_out: Option<&Path>,
    opts: &RunOptions,
    mut on_frame: impl FnMut(&Path, &FrameReport),
) -> Result<crate::eval::Predictions> {
    if opts.resume && frames_out.is_none() {
        return Err(Error::InvalidArgument(
            "resuming an evaluation needs the directory its frames were written to (eval --frames-out DIR)".into(),
        ));
    }
    let mut preds = crate::eval::Predictions::default();
    for (si, dir) in scenes.iter().enumerate() {
        let scene = Scene::load(dir)?;
        let mut session = engine.session()?;
        let reports = match frames_out {
            Some(base) => {
                let name = dir.file_name().map_or_else(|| "scene".into(), |s| file_stem_for(&s.to_string_lossy()));
                let out = base.join(format!("{si:03}_{name}"));
                run_scene_with(&mut session, &scene, &out, opts, |r| on_frame(dir, r))
                    .map_err(|e| e.context(dir.display()))?
            }
            None => {
                let mut reports = Vec::with_capacity(scene.frames.len());
                for (i, sf) in scene.frames.iter().enumerate() {
                    opts.check_stop(i, scene.frames.len(), dir)?;
                    let t0 = Instant::now();
                    let mut lf = load_frame(&scene, i, false).map_err(|e| e.context(dir.display()))?;
                    let t1 = Instant::now();
                    let what = format!("{}: frame {i} (token '{}')", dir.display(), sf.token);
                    opts.apply_route(&mut lf.frame, &what)?;
                    let o = session.run(&lf.frame).map_err(|e| e.context(&what))?;
                    let r = FrameReport {
                        index: i,
                        token: sf.token.clone(),
                        scene_token: sf.scene_token.clone(),
                        command: Command::from_index(o.k_cmd).unwrap_or(sf.command),
                        history: o.history,
                        trajectory: o.trajectory,
                        trajectories: o.trajectories,
                        load_ms: (t1 - t0).as_secs_f64() * 1e3,
                        run_ms: t1.elapsed().as_secs_f64() * 1e3,
                        write_ms: 0.0,
                        output: PathBuf::new(),
                        pngs: None,
                        warning: can_bus_rotation_warning(&what, &sf.can_bus),
                        resumed: false,
                    };
                    on_frame(dir, &r);
                    reports.push(r);
                }
                reports
            }
        };
        for r in reports {
            if r.trajectory.len() != 12 {
                return Err(Error::Graph(format!(
                    "frame '{}': {} trajectory values, expected 12",
                    r.token,
                    r.trajectory.len()
                )));
            }
            let traj: [[f64; 2]; 6] =
                std::array::from_fn(|t| [r.trajectory[2 * t] as f64, r.trajectory[2 * t + 1] as f64]);
            preds.order.push(r.token.clone());
            preds.by_token.insert(r.token, traj);
        }
    }
    Ok(preds)
}
