//! Reference runs of `ssr-gpu infer --tensors` shared by the test binaries of one suite run
//! (issue 27: a full-model claim runs once, not once per binary).
//!
//! Several binaries compare something with the command line on the same seed-7 frames:
//! end_to_end.rs (the bundles against the goldens), capi.rs (the C++ example, bit for bit) and the
//! Python module's tests (python/tests/conftest.py `shared_infer`, the same protocol). Each names
//! the run it needs; the first to need it runs it into `$SSR_GPU_SUITE_DIR/<name>/out` and writes
//! `manifest.json` beside it. Later ones reuse it only when their own manifest is equal: the same
//! arguments, and input files of the same names, sizes and CRC-32. A manifest that differs is a
//! test bug and fails loudly rather than comparing against another run.
//!
//! `scripts/test.sh` makes `SSR_GPU_SUITE_DIR` a fresh directory per suite run, so a reused run
//! always comes from the same source tree. Without it each process keeps its own.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, OnceLock};

fn suite_dir() -> &'static Path {
    static DIR: OnceLock<(PathBuf, Option<tempfile::TempDir>)> = OnceLock::new();
    let (p, _keep) = DIR.get_or_init(|| match std::env::var_os("SSR_GPU_SUITE_DIR") {
        Some(d) if !d.is_empty() => {
            std::fs::create_dir_all(&d).unwrap();
            (PathBuf::from(d), None)
        }
        _ => {
            let t = tempfile::tempdir().unwrap();
            (t.path().to_path_buf(), Some(t))
        }
    });
    p
}

/// `{"name", "bytes", "crc32"}` of an input file: what makes two runs the same run.
fn file_id(p: &Path) -> serde_json::Value {
    let bytes = std::fs::read(p).unwrap_or_else(|e| panic!("shared run: cannot read {}: {e}", p.display()));
    serde_json::json!({
        "name": p.file_name().unwrap().to_string_lossy(),
        "bytes": bytes.len(),
        "crc32": format!("{:08x}", crc32fast::hash(&bytes)),
    })
}

/// The runs, by name (`tests/shared_runs.json`, which the Python tests read too): the seed-7
/// frames each takes and the arguments after `--out DIR`.
pub fn run_spec(name: &str) -> (Vec<String>, Vec<String>) {
    let v: serde_json::Value = serde_json::from_str(include_str!("../shared_runs.json")).unwrap();
    let r = v.get(name).unwrap_or_else(|| panic!("no shared run '{name}' in tests/shared_runs.json"));
    let strings = |k: &str| r[k].as_array().unwrap().iter().map(|s| s.as_str().unwrap().to_string()).collect();
    (strings("frames"), strings("args"))
}

/// The output directory of shared run `name` (`ssr-gpu infer --weights W --tensors
/// DIR/<frame>.safetensors... --out OUT <args>`, [`run_spec`]), the bundles named
/// `<frame>.out.safetensors` (io.md §3.1): reused from an earlier binary of this suite run when its
/// manifest is this one, else run now by `exe` (this crate's `ssr-gpu`). `frames_dir` holds the
/// caller's frame bundles.
pub fn infer_tensors(exe: &str, name: &str, weights: &Path, frames_dir: &Path) -> PathBuf {
    static LOCK: Mutex<()> = Mutex::new(());
    let _one_at_a_time = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let (names, extra) = run_spec(name);
    let frames: Vec<PathBuf> = names.iter().map(|n| frames_dir.join(format!("{n}.safetensors"))).collect();
    let mut weights_id = file_id(weights);
    // The weights' file name does not change the run; the frames' names name the outputs.
    weights_id.as_object_mut().unwrap().remove("name");
    let manifest = serde_json::json!({
        "command": "infer",
        "weights": weights_id,
        "tensors": frames.iter().map(|f| file_id(f)).collect::<Vec<_>>(),
        "args": extra,
    });
    let dir = suite_dir().join(name);
    let out = dir.join("out");
    let done = dir.join("manifest.json");
    let reuse = || {
        let have: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&done).unwrap()).unwrap();
        assert_eq!(have["run"], manifest, "shared run '{name}' in {} was made from other inputs", dir.display());
        eprintln!("shared run '{name}': reusing {} (made by {})", out.display(), have["made_by"]);
        out.clone()
    };
    if done.exists() {
        return reuse();
    }
    let tmp = suite_dir().join(format!("{name}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    let t0 = std::time::Instant::now();
    let r = Command::new(exe)
        .args(["infer", "--weights"])
        .arg(weights)
        .arg("--tensors")
        .args(&frames)
        .arg("--out")
        .arg(tmp.join("out"))
        .args(&extra)
        .output()
        .unwrap();
    assert!(
        r.status.success(),
        "shared run '{name}': ssr-gpu infer failed ({}):\n{}",
        r.status,
        String::from_utf8_lossy(&r.stderr)
    );
    eprintln!("shared run '{name}': {} frames in {:.1} s", frames.len(), t0.elapsed().as_secs_f64());
    let record = serde_json::json!({"run": manifest, "made_by": format!("{exe} (tests, pid {})", std::process::id())});
    std::fs::write(tmp.join("manifest.json"), serde_json::to_string_pretty(&record).unwrap()).unwrap();
    // Publish whole or not at all: a rename onto a missing directory is atomic.
    if std::fs::rename(&tmp, &dir).is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
        assert!(done.exists(), "shared run '{name}': cannot publish into {}", dir.display());
        return reuse();
    }
    out
}
