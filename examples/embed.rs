//! The smallest complete embedding of ssr-gpu in a Rust program: one engine on a weights file, one
//! session, the frames of a scene directory (io.md §4) or of frame bundles (io.md §2) in order,
//! each frame's plan printed.
//!
//! ```text
//! cargo run --release --example embed -- WEIGHTS.safetensors --scene SCENE_DIR
//! cargo run --release --example embed -- WEIGHTS.safetensors F1.safetensors [F2.safetensors …]
//! ```

use std::path::PathBuf;

use anyhow::Context;
use ssr_gpu::engine::{Engine, EngineOptions, Frame, Session};
use ssr_gpu::io::{frame_bundle::read_frame_bundle, preprocess::load_frame, scene::Scene};

fn usage() -> ! {
    eprintln!("usage: embed WEIGHTS.safetensors (--scene SCENE_DIR | FRAME.safetensors ...)");
    std::process::exit(2)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<PathBuf> = std::env::args_os().skip(1).map(PathBuf::from).collect();
    let (weights, inputs) = match args.split_first() {
        Some((w, inputs)) if !inputs.is_empty() => (w, inputs),
        _ => usage(),
    };
    let scene = match inputs {
        [flag, dir] if flag.as_os_str() == "--scene" => Some(Scene::load(dir)?),
        [flag, ..] if flag.as_os_str() == "--scene" => usage(),
        _ => None,
    };
    let engine = Engine::new(weights, EngineOptions::default())?;
    let mut session = engine.session()?;
    match scene {
        Some(scene) => {
            for (i, f) in scene.frames.iter().enumerate() {
                let frame = load_frame(&scene, i, false)?.frame;
                run(&mut session, &f.token, &frame)?;
            }
        }
        None => {
            for path in inputs {
                let frame = read_frame_bundle(path)?;
                run(&mut session, &path.display().to_string(), &frame)?;
            }
        }
    }
    Ok(())
}

/// Run one frame and print its selected plan: (x, y) in metres per 0.5 s step.
fn run(session: &mut Session, name: &str, frame: &Frame) -> anyhow::Result<()> {
    let out = session.run(frame).with_context(|| format!("frame {name}"))?;
    let steps: Vec<String> = out.trajectory.chunks_exact(2).map(|p| format!("({:.3}, {:.3})", p[0], p[1])).collect();
    println!("{name}: command {}, history {}, plan {}", out.k_cmd, out.history, steps.join(" "));
    Ok(())
}
