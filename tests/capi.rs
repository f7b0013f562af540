//! The C ABI (src/capi.rs, include/ssr_gpu.h), used the way a C host uses it:
//!
//! * the header declares exactly the `extern "C"` functions of src/capi.rs (names, parameter and
//!   return types) and its return codes, the built `libssr_gpu.so` exports exactly those functions,
//!   and the header compiles as C89, C99 and C++17;
//! * a C99 program built with `cc` against the header and the library runs and gets errors;
//! * every error path returns nonzero with a message naming the problem, and writes nothing;
//! * `examples/c/embed` (built by its Makefile) on seed-7 frame bundles prints the trajectories of
//!   `ssr-gpu infer --tensors` bit for bit, and a new scene token resets its session; it refuses
//!   bad bundles before starting the engine;
//! * two sessions on two threads of one engine give `embed`'s results bit for bit: its frame 1
//!   (which is `infer`'s) and its frame 3 after the reset (which must be a fresh session's).
//!
//! The C and C++ programs link the `libssr_gpu.so` that this `cargo test` built with the library
//! it tests (target/<profile>/deps), so they never test a stale library.
//!
//! Cost: 4 full frames (15–30 s each on lavapipe): `embed` runs frame 1 then frame 3 (2), the two
//! threads frames 1 and 3 (2). `infer`'s frame 1 is shared run `seed7-f32` (tests/shared_runs.json),
//! which tests/end_to_end.rs checks against the goldens and the Python module's tests reuse: made
//! here when this binary runs first, else reused.

mod common;

use std::collections::BTreeMap;
use std::ffi::{c_char, c_int, CStr, CString};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Barrier, OnceLock};

use ssr_gpu::capi::*;
use ssr_gpu::engine::{Frame, IMG_SHAPE};
use ssr_gpu::io::frame_bundle::read_frame_bundle;
use ssr_gpu::synthetic::{generate_frame, write_frame_safetensors, write_weights_safetensors, Recipe};
use ssr_gpu::weights::{encode_f32, write_safetensors, Dtype, Weights};

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The directory of this build's `libssr_gpu.so`: cargo builds the cdylib with the library this
/// test links, next to the test executable (target/<profile>/deps).
fn lib_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe.parent().expect("test executable directory").to_path_buf();
    let lib = dir.join(format!("{}ssr_gpu{}", std::env::consts::DLL_PREFIX, std::env::consts::DLL_SUFFIX));
    assert!(lib.is_file(), "{} is missing: cargo should have built the cdylib with this test", lib.display());
    dir
}

fn last_error() -> String {
    let p = ssr_last_error();
    assert!(!p.is_null(), "ssr_last_error returned NULL");
    unsafe { CStr::from_ptr(p) }.to_str().expect("UTF-8 message").to_string()
}

/// Run `cmd`; panic with its output unless it succeeds.
fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"));
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{cmd:?} failed ({}):\n{stdout}\n{stderr}", out.status);
    stdout
}

// ---- The header against src/capi.rs and the library --------------------------------------------

/// A C declaration as tokens: identifiers, keywords and `*` (so spacing never matters).
fn c_tokens(s: &str) -> Vec<String> {
    s.replace('*', " * ").split_whitespace().map(String::from).collect()
}

/// Return type and (type, name) of each parameter.
type Signature = (Vec<String>, Vec<(Vec<String>, String)>);

/// The functions the header declares.
fn header_functions(header: &str) -> BTreeMap<String, Signature> {
    let mut text = String::new();
    let mut rest = header;
    while let Some(i) = rest.find("/*") {
        text.push_str(&rest[..i]);
        let end = rest[i..].find("*/").expect("unterminated comment in the header");
        rest = &rest[i + end + 2..];
    }
    text.push_str(rest);
    assert!(!text.contains("//"), "the header must stay C89: no // comments");
    let code: String = text.lines().filter(|l| !l.trim_start().starts_with('#')).collect::<Vec<_>>().join("\n");
    let mut out = BTreeMap::new();
    for decl in code.split(';') {
        let decl = decl.replace("extern \"C\" {", "").replace('}', "");
        let decl = decl.trim();
        if decl.is_empty() || decl.starts_with("typedef") {
            continue;
        }
        let (head, params) = decl.split_once('(').unwrap_or_else(|| panic!("not a function: {decl}"));
        let params = params.strip_suffix(')').unwrap_or_else(|| panic!("no ')' at the end: {decl}"));
        let mut head = c_tokens(head);
        let name = head.pop().expect("function name");
        let params = if params.trim() == "void" {
            Vec::new()
        } else {
            params
                .split(',')
                .map(|p| {
                    let mut t = c_tokens(p);
                    let n = t.pop().expect("parameter name");
                    (t, n)
                })
                .collect()
        };
        assert!(out.insert(name.clone(), (head, params)).is_none(), "{name} declared twice");
    }
    out
}

/// The C spelling of a Rust FFI type of src/capi.rs.
fn c_type(rust: &str) -> Vec<String> {
    let rust = rust.trim();
    if let Some(inner) = rust.strip_prefix("*const ") {
        let mut t = c_type(inner);
        if t.contains(&"*".to_string()) {
            t.push("const".into());
        } else {
            t.insert(0, "const".into());
        }
        t.push("*".into());
        return t;
    }
    if let Some(inner) = rust.strip_prefix("*mut ") {
        let mut t = c_type(inner);
        t.push("*".into());
        return t;
    }
    let base = match rust {
        "c_char" => "char",
        "c_int" => "int",
        "f32" => "float",
        "f64" => "double",
        "SsrEngine" | "SsrSession" => rust,
        other => panic!("src/capi.rs: no C spelling for the type `{other}`; extend c_type"),
    };
    vec![base.to_string()]
}

/// The `extern "C"` functions of src/capi.rs, in C spelling.
fn rust_functions(src: &str) -> BTreeMap<String, Signature> {
    let mut out = BTreeMap::new();
    for (i, _) in src.match_indices("extern \"C\" fn ") {
        let before = &src[..i];
        let attrs = &before[before.rfind("\n\n").unwrap_or(0)..];
        let sig = &src[i + "extern \"C\" fn ".len()..];
        let sig = &sig[..sig.find('{').expect("function body")];
        let (name, rest) = sig.split_once('(').expect("parameter list");
        let (params, ret) = rest.rsplit_once(')').expect("parameter list end");
        let name = name.trim().to_string();
        assert!(attrs.contains("#[no_mangle]"), "src/capi.rs: {name} is not #[no_mangle]");
        let ret = match ret.trim().strip_prefix("->") {
            Some(r) => c_type(r),
            None => vec!["void".to_string()],
        };
        let params = params
            .split(',')
            .filter(|p| !p.trim().is_empty())
            .map(|p| {
                let (n, t) = p.split_once(':').expect("name: type");
                (c_type(t), n.trim().to_string())
            })
            .collect();
        assert!(out.insert(name.clone(), (ret, params)).is_none(), "{name} defined twice");
    }
    out
}

/// `#define SSR_* N` of the header, or `pub const SSR_*: c_int = N;` of src/capi.rs.
fn return_codes(text: &str, prefix: &str, sep: &str) -> BTreeMap<String, i64> {
    text.lines()
        .filter_map(|l| l.trim().strip_prefix(prefix))
        .filter_map(|l| l.split_once(sep))
        .map(|(n, v)| (n.trim().to_string(), v.trim().trim_end_matches(';').parse().expect("code value")))
        .collect()
}

fn header_text() -> String {
    std::fs::read_to_string(repo().join("include/ssr_gpu.h")).unwrap()
}

#[test]
fn header_declares_exactly_the_functions_and_codes_of_src_capi() {
    let header = header_text();
    let src = std::fs::read_to_string(repo().join("src/capi.rs")).unwrap();
    let h = header_functions(&header);
    let r = rust_functions(&src);
    assert_eq!(h.keys().collect::<Vec<_>>(), r.keys().collect::<Vec<_>>(), "functions: header vs src/capi.rs");
    for (name, sig) in &h {
        assert_eq!(sig, &r[name], "{name}: header (left) vs src/capi.rs (right)");
    }
    // The issue's list, so that neither side drifts away from it together.
    let issue = [
        "ssr_engine_free",
        "ssr_engine_new",
        "ssr_last_error",
        "ssr_session_free",
        "ssr_session_new",
        "ssr_session_run",
        "ssr_version",
    ];
    assert_eq!(h.keys().map(String::as_str).collect::<Vec<_>>(), issue);
    let hc = return_codes(&header, "#define SSR_", " ");
    let rc = return_codes(&src, "pub const SSR_", ": c_int =");
    assert_eq!(hc.len(), 7, "{hc:?}");
    assert_eq!(hc, rc, "return codes: header vs src/capi.rs");
    assert!(hc.get("OK") == Some(&0) && hc.iter().filter(|(n, _)| *n != "OK").all(|(_, &v)| v != 0));
}

#[test]
fn library_exports_exactly_the_header_functions() {
    let lib = lib_dir().join("libssr_gpu.so");
    let nm = run_ok(Command::new("nm").args(["-D", "--defined-only"]).arg(&lib));
    let exported: Vec<&str> = nm
        .lines()
        .filter_map(|l| {
            let mut f = l.split_whitespace().rev();
            let (name, kind) = (f.next()?, f.next()?);
            (kind == "T" && name.starts_with("ssr_")).then_some(name)
        })
        .collect();
    let declared: Vec<String> = header_functions(&header_text()).into_keys().collect();
    let mut exported: Vec<String> = exported.into_iter().map(String::from).collect();
    exported.sort();
    assert_eq!(exported, declared, "exported by {} vs declared in the header", lib.display());
}

#[test]
fn header_compiles_as_c89_c99_and_cpp17() {
    let h = repo().join("include/ssr_gpu.h");
    for std in ["-std=c89", "-std=c99"] {
        run_ok(Command::new("cc").args([std, "-pedantic", "-Wall", "-Wextra", "-Werror", "-fsyntax-only"]).arg(&h));
    }
    run_ok(
        Command::new("c++").args(["-x", "c++", "-std=c++17", "-pedantic", "-Wall", "-Werror", "-fsyntax-only"]).arg(&h),
    );
}

#[test]
fn a_c_program_links_and_gets_errors_not_crashes() {
    let dir = tempfile::tempdir().unwrap();
    let lib = lib_dir();
    let exe = dir.path().join("smoke");
    run_ok(
        Command::new("cc")
            .args(["-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-I"])
            .arg(repo().join("include"))
            .arg(repo().join("tests/fixtures/capi/smoke.c"))
            .arg("-o")
            .arg(&exe)
            .arg(format!("-L{}", lib.display()))
            .arg("-lssr_gpu")
            .arg(format!("-Wl,-rpath,{}", lib.display())),
    );
    let out = run_ok(Command::new(&exe).arg(dir.path().join("no such weights.safetensors")));
    assert!(out.contains(&format!("version {}", env!("CARGO_PKG_VERSION"))) && out.ends_with("ok\n"), "{out}");
}

// ---- Error paths --------------------------------------------------------------------------------

fn cstr(s: &str) -> CString {
    CString::new(s).unwrap()
}

#[track_caller]
fn assert_error(code: c_int, want: c_int, words: &[&str]) {
    let e = last_error();
    assert_eq!(code, want, "return code (message: {e})");
    for w in words {
        assert!(e.contains(w), "message {e:?} does not name {w:?}");
    }
}

#[test]
fn engine_new_errors() {
    let missing = tempfile::tempdir().unwrap().path().join("missing.safetensors");
    let missing = cstr(missing.to_str().unwrap());
    let mut e: *mut SsrEngine = std::ptr::NonNull::dangling().as_ptr();
    unsafe {
        assert_error(ssr_engine_new(missing.as_ptr(), std::ptr::null(), std::ptr::null_mut()), 1, &["`out`", "NULL"]);
        assert_error(ssr_engine_new(std::ptr::null(), std::ptr::null(), &mut e), 1, &["weights_path", "NULL"]);
        assert!(e.is_null(), "*out must be NULL after a failure");
        assert_error(
            ssr_engine_new(missing.as_ptr(), std::ptr::null(), &mut e),
            SSR_ERR_WEIGHTS_IO,
            &[missing.to_str().unwrap()],
        );
        for bad in ["f64", "F16", ""] {
            let p = cstr(bad);
            assert_error(
                ssr_engine_new(missing.as_ptr(), p.as_ptr(), &mut e),
                1,
                &["precision", &format!("\"{bad}\"")],
            );
        }
        let not_utf8 = b"w\xff.safetensors\0";
        assert_error(ssr_engine_new(not_utf8.as_ptr().cast(), std::ptr::null(), &mut e), 1, &["weights_path", "UTF-8"]);
        assert_error(ssr_engine_new(missing.as_ptr(), not_utf8.as_ptr().cast(), &mut e), 1, &["precision", "UTF-8"]);
        assert!(e.is_null());
        ssr_engine_free(std::ptr::null_mut());
        ssr_session_free(std::ptr::null_mut());
        assert_eq!(last_error(), "", "a successful call clears the message");
    }
}

/// Weights, frame bundles and one engine (through the C ABI), shared by the tests of this file.
struct Case {
    dir: tempfile::TempDir,
    engine: EnginePtr,
    /// frame1 (scene-a, straight): F64 lidar2img and can_bus, as tools/make_case.py writes it.
    b1: PathBuf,
    /// frame3 (scene-b, left): F32 lidar2img and can_bus (io.md §2 allows both).
    b3: PathBuf,
}

struct EnginePtr(*mut SsrEngine);
// SAFETY: the header's promise under test: an engine may be used from several threads.
unsafe impl Send for EnginePtr {}
unsafe impl Sync for EnginePtr {}
impl EnginePtr {
    fn get(&self) -> *const SsrEngine {
        self.0
    }
}

impl Case {
    fn weights(&self) -> PathBuf {
        self.dir.path().join("weights.safetensors")
    }
}

fn case() -> &'static Case {
    static CASE: OnceLock<Case> = OnceLock::new();
    CASE.get_or_init(|| {
        let recipe = Recipe::load(repo().join("tests/golden/seed7/recipe.json")).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let weights = dir.path().join("weights.safetensors");
        write_weights_safetensors(&recipe, &weights).unwrap();
        let b1 = dir.path().join("frame1.safetensors");
        write_frame_safetensors(&generate_frame(recipe.frame("frame1").unwrap(), recipe.seed).unwrap(), &b1).unwrap();
        let f3 = generate_frame(recipe.frame("frame3").unwrap(), recipe.seed).unwrap();
        let b3 = dir.path().join("frame3.safetensors");
        let as_f32 = |v: &[f64]| encode_f32(&v.iter().map(|&x| x as f32).collect::<Vec<_>>());
        let l2i = as_f32(&f3.lidar2img.concat());
        let (img, cb, cmd) = (encode_f32(&f3.img), as_f32(&f3.can_bus), encode_f32(&f3.command));
        let tensors: Vec<(&str, &[usize], Dtype, &[u8])> = vec![
            ("img", &IMG_SHAPE, Dtype::F32, &img),
            ("lidar2img", &[6, 4, 4], Dtype::F32, &l2i),
            ("can_bus", &[18], Dtype::F32, &cb),
            ("command", &[3], Dtype::F32, &cmd),
        ];
        let meta = [("scene_token".to_string(), f3.scene_token.clone())].into();
        write_safetensors(&b3, &tensors, Some(meta)).unwrap();
        let w = cstr(weights.to_str().unwrap());
        let f32_ = cstr("f32");
        let mut engine = std::ptr::null_mut();
        let rc = unsafe { ssr_engine_new(w.as_ptr(), f32_.as_ptr(), &mut engine) };
        assert_eq!(rc, SSR_OK, "ssr_engine_new: {}", last_error());
        assert!(!engine.is_null());
        Case { dir, engine: EnginePtr(engine), b1, b3 }
    })
}

/// A frame's arguments for `ssr_session_run`.
struct CFrame {
    img: Vec<f32>,
    lidar2img: Vec<f64>,
    can_bus: Vec<f64>,
    command: c_int,
}

impl From<&Frame> for CFrame {
    fn from(f: &Frame) -> Self {
        CFrame {
            img: f.img.clone(),
            lidar2img: f.lidar2img.concat(),
            can_bus: f.can_bus.to_vec(),
            command: f.command.iter().position(|&v| v == 1.0).expect("one-hot") as c_int,
        }
    }
}

const SENTINEL: f32 = 12345.0;

#[test]
fn session_and_run_errors_write_nothing() {
    let case = case();
    let null: *mut SsrSession = std::ptr::null_mut();
    let mut s: *mut SsrSession = std::ptr::NonNull::dangling().as_ptr();
    unsafe {
        assert_error(ssr_session_new(std::ptr::null(), &mut s), 1, &["`engine`", "NULL"]);
        assert!(s.is_null());
        assert_error(ssr_session_new(case.engine.get(), std::ptr::null_mut()), 1, &["`out`", "NULL"]);
        assert_eq!(ssr_session_new(case.engine.get(), &mut s), SSR_OK, "{}", last_error());
        assert_eq!(last_error(), "");
    }
    // Finite, valid inputs (the image is all zeros): every case below breaks one thing.
    let good = CFrame { img: vec![0.0; IMG_LEN], lidar2img: vec![0.0; 96], can_bus: vec![0.0; 18], command: 2 };
    let token = cstr("scene-x");
    let mut traj = [SENTINEL; TRAJECTORY_LEN];
    let mut trajs = [SENTINEL; TRAJECTORIES_LEN];
    let run = |s: *mut SsrSession,
               f: &CFrame,
               img: *const f32,
               token: *const c_char,
               traj: *mut f32,
               trajs: *mut f32| unsafe {
        ssr_session_run(s, img, f.lidar2img.as_ptr(), f.can_bus.as_ptr(), f.command, token, traj, trajs)
    };
    let (tp, tsp) = (traj.as_mut_ptr(), trajs.as_mut_ptr());
    assert_error(run(null, &good, good.img.as_ptr(), token.as_ptr(), tp, tsp), 1, &["`session`", "NULL"]);
    assert_error(run(s, &good, std::ptr::null(), token.as_ptr(), tp, tsp), 1, &["`img`", "NULL"]);
    let misaligned = unsafe { good.img.as_ptr().cast::<u8>().add(1).cast::<f32>() };
    assert_error(run(s, &good, misaligned, token.as_ptr(), tp, tsp), 1, &["`img`", "aligned"]);
    assert_error(run(s, &good, good.img.as_ptr(), token.as_ptr(), null.cast(), tsp), 1, &["`trajectory`", "NULL"]);
    let f = &good;
    let rc =
        unsafe { ssr_session_run(s, f.img.as_ptr(), std::ptr::null(), f.can_bus.as_ptr(), 2, token.as_ptr(), tp, tsp) };
    assert_error(rc, 1, &["`lidar2img`", "NULL"]);
    let rc = unsafe {
        ssr_session_run(s, f.img.as_ptr(), f.lidar2img.as_ptr(), std::ptr::null(), 2, token.as_ptr(), tp, tsp)
    };
    assert_error(rc, 1, &["`can_bus`", "NULL"]);
    for command in [-1, 3, c_int::MIN, c_int::MAX] {
        let bad = CFrame { command, ..CFrame::from_parts(&good) };
        let rc = run(s, &bad, good.img.as_ptr(), token.as_ptr(), tp, tsp);
        assert_error(rc, 1, &[&format!("command {command}"), "go straight"]);
    }
    let not_utf8 = b"scene\xff\0";
    assert_error(run(s, &good, good.img.as_ptr(), not_utf8.as_ptr().cast(), tp, tsp), 1, &["scene_token", "UTF-8"]);
    let mut nan_img = good.img.clone();
    nan_img[123_456] = f32::NAN;
    assert_error(
        run(s, &good, nan_img.as_ptr(), token.as_ptr(), tp, tsp),
        SSR_ERR_INVALID_INPUT,
        &["img[123456]", "NaN"],
    );
    let mut bad = CFrame::from_parts(&good);
    bad.lidar2img[21] = f64::INFINITY;
    assert_error(
        run(s, &bad, good.img.as_ptr(), std::ptr::null(), tp, tsp),
        SSR_ERR_INVALID_INPUT,
        &["lidar2img of camera 1, element 5", "inf"],
    );
    let mut bad = CFrame::from_parts(&good);
    bad.can_bus[17] = f64::NAN;
    assert_error(
        run(s, &bad, good.img.as_ptr(), std::ptr::null(), tp, std::ptr::null_mut()),
        2,
        &["can_bus[17]", "NaN"],
    );
    assert!(traj.iter().chain(&trajs).all(|&v| v == SENTINEL), "a failed call wrote to the outputs");
    unsafe { ssr_session_free(s) };
    assert_eq!(last_error(), "");
}

impl CFrame {
    /// A copy (the image left out: the callers pass their own image pointer).
    fn from_parts(f: &CFrame) -> CFrame {
        CFrame { img: Vec::new(), lidar2img: f.lidar2img.clone(), can_bus: f.can_bus.clone(), command: f.command }
    }
}

#[test]
fn last_error_is_per_thread() {
    unsafe { ssr_session_free(std::ptr::null_mut()) };
    let mut e = std::ptr::null_mut();
    unsafe { ssr_engine_new(std::ptr::null(), std::ptr::null(), &mut e) };
    let mine = last_error();
    assert!(mine.contains("weights_path"), "{mine}");
    std::thread::spawn(|| {
        assert_eq!(last_error(), "", "another thread sees no error");
        unsafe { ssr_session_new(std::ptr::null(), std::ptr::null_mut()) };
        assert!(last_error().contains("`out`"));
    })
    .join()
    .unwrap();
    assert_eq!(last_error(), mine, "another thread's error must not replace this thread's");
}

#[test]
fn version_is_the_crate_version() {
    let v = unsafe { CStr::from_ptr(ssr_version()) }.to_str().unwrap();
    assert_eq!(v, env!("CARGO_PKG_VERSION"));
}

// ---- Whole frames: the C++ example, the command line, two threads -------------------------------

/// A float as C's `%a` prints it (exact); None for anything else (NaN and infinities included).
fn parse_hex_float(s: &str) -> Option<f32> {
    let (neg, s) = s.strip_prefix('-').map_or((false, s), |r| (true, r));
    let (mantissa, exp) = s.strip_prefix("0x")?.split_once('p')?;
    let exp: i32 = exp.parse().ok()?;
    let (int, frac) = mantissa.split_once('.').unwrap_or((mantissa, ""));
    if int.len() != 1 || frac.len() > 13 {
        return None;
    }
    let m = u64::from_str_radix(&format!("{int}{frac}"), 16).ok()?;
    let v = m as f64 * 2f64.powi(exp - 4 * frac.len() as i32);
    let f = v as f32;
    (f as f64 == v && f.is_finite()).then_some(if neg { -f } else { f })
}

/// Trajectory and trajectories of one frame.
#[derive(Clone, Debug, PartialEq)]
struct Plan {
    trajectory: Vec<f32>,
    trajectories: Vec<f32>,
}

#[track_caller]
fn assert_bits(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    assert!(want.iter().chain(got).all(|v| v.is_finite()), "{what}: non-finite values {got:?} / {want:?}");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            g.to_bits() == w.to_bits(),
            "{what}[{i}]: {g:e} ({:#010x}) != {w:e} ({:#010x})",
            g.to_bits(),
            w.to_bits()
        );
    }
}

/// `embed`'s plans, per frame, from its output.
fn parse_embed_output(out: &str) -> Vec<Plan> {
    let mut plans: Vec<Plan> = Vec::new();
    for line in out.lines() {
        let hex = |s: &str| {
            s.split_whitespace()
                .map(|t| parse_hex_float(t).unwrap_or_else(|| panic!("{t:?} in {line:?}")))
                .collect::<Vec<_>>()
        };
        if line.starts_with("frame ") {
            plans.push(Plan { trajectory: Vec::new(), trajectories: Vec::new() });
        } else if let Some(rest) = line.trim().strip_prefix("trajectory step ") {
            let exact = rest.split_once('(').and_then(|(_, r)| r.strip_suffix(')')).expect("(hex hex)");
            plans.last_mut().expect("a frame line first").trajectory.extend(hex(exact));
        } else if let Some(rest) = line.trim().strip_prefix("trajectories mode ") {
            let (_, values) = rest.split_once(':').expect("mode N: values");
            plans.last_mut().expect("a frame line first").trajectories.extend(hex(values));
        }
    }
    plans
}

/// examples/c/embed built by its Makefile against this build's library.
fn embed_binary() -> &'static Path {
    static BIN: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    let (_, exe) = BIN.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        run_ok(
            Command::new("make")
                .arg("-C")
                .arg(repo().join("examples/c"))
                .arg(format!("LIBDIR={}", lib_dir().display()))
                .arg(format!("BUILD={}", dir.path().display())),
        );
        let exe = dir.path().join("embed");
        (dir, exe)
    });
    exe
}

/// `embed W frame1 frame3`: one session, frame 3 starts a new scene. 2 full frames.
fn embed_plans() -> &'static [Plan] {
    static PLANS: OnceLock<(String, Vec<Plan>)> = OnceLock::new();
    let (out, plans) = PLANS.get_or_init(|| {
        let c = case();
        let out = run_ok(Command::new(embed_binary()).arg(c.weights()).arg(&c.b1).arg(&c.b3));
        eprintln!("embed:\n{out}");
        let plans = parse_embed_output(&out);
        (out, plans)
    });
    assert_eq!(plans.len(), 2, "embed printed {} frames:\n{out}", plans.len());
    assert!(out.contains("scene_token \"scene-a\", command 2 (go straight)"), "{out}");
    assert!(out.contains("scene_token \"scene-b\", command 1 (turn left)"), "{out}");
    for p in plans {
        assert_eq!((p.trajectory.len(), p.trajectories.len()), (12, 36), "{out}");
    }
    plans
}

/// `ssr-gpu infer --tensors`' frame 1: shared run `seed7-f32` (frames 1 and 2 in one session,
/// with `--future-bev` and dumps, which do not change the plans: tests/end_to_end.rs and
/// python/tests/test_wheel.py compare them with runs without), made here or reused.
fn cli_plan_frame1() -> &'static Plan {
    static PLAN: OnceLock<Plan> = OnceLock::new();
    PLAN.get_or_init(|| {
        let c = case();
        let run = "seed7-f32";
        let frames = c.dir.path().join(format!("{run}-frames"));
        std::fs::create_dir_all(&frames).unwrap();
        let recipe = Recipe::load(repo().join("tests/golden/seed7/recipe.json")).unwrap();
        for name in common::shared_run::run_spec(run).0 {
            let f = generate_frame(recipe.frame(&name).unwrap(), recipe.seed).unwrap();
            write_frame_safetensors(&f, &frames.join(format!("{name}.safetensors"))).unwrap();
        }
        let out = common::shared_run::infer_tensors(env!("CARGO_BIN_EXE_ssr-gpu"), run, &c.weights(), &frames);
        let w = Weights::open_unchecked(&out.join("frame1.out.safetensors")).unwrap();
        Plan {
            trajectory: w.get_f32("trajectory").unwrap().into_owned(),
            trajectories: w.get_f32("trajectories").unwrap().into_owned(),
        }
    })
}

/// One session per thread on the shared engine, both frames at once: thread A runs frame 1 with a
/// NULL token and no `trajectories`, thread B frame 3. 2 full frames.
fn thread_plans() -> &'static [Plan] {
    static PLANS: OnceLock<Vec<Plan>> = OnceLock::new();
    PLANS.get_or_init(|| {
        let c = case();
        let inputs = [
            (read_frame_bundle(&c.b1).unwrap(), None, false),
            (read_frame_bundle(&c.b3).unwrap(), Some(cstr("scene-b")), true),
        ];
        let barrier = Barrier::new(inputs.len());
        let engine = &c.engine;
        std::thread::scope(|s| {
            let handles: Vec<_> = inputs
                .iter()
                .map(|(frame, token, modes)| {
                    let barrier = &barrier;
                    s.spawn(move || {
                        let f = CFrame::from(frame);
                        let mut session = std::ptr::null_mut();
                        assert_eq!(unsafe { ssr_session_new(engine.get(), &mut session) }, SSR_OK, "{}", last_error());
                        let mut traj = [f32::NAN; TRAJECTORY_LEN];
                        let mut trajs = [f32::NAN; TRAJECTORIES_LEN];
                        let token = token.as_ref().map_or(std::ptr::null(), |t| t.as_ptr());
                        let trajs_ptr = if *modes { trajs.as_mut_ptr() } else { std::ptr::null_mut() };
                        barrier.wait();
                        let rc = unsafe {
                            ssr_session_run(
                                session,
                                f.img.as_ptr(),
                                f.lidar2img.as_ptr(),
                                f.can_bus.as_ptr(),
                                f.command,
                                token,
                                traj.as_mut_ptr(),
                                trajs_ptr,
                            )
                        };
                        assert_eq!(rc, SSR_OK, "{}", last_error());
                        assert_eq!(last_error(), "");
                        unsafe { ssr_session_free(session) };
                        Plan {
                            trajectory: traj.to_vec(),
                            trajectories: if *modes { trajs.to_vec() } else { Vec::new() },
                        }
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        })
    })
}

/// The C++ example prints `infer`'s frame 1 bit for bit, and its frame 3 (after frame 1 of another
/// scene in the same session) is a fresh session's frame 3 bit for bit (thread B's of
/// [`thread_plans`]): the new token reset the history.
#[test]
fn cpp_example_matches_infer_bit_for_bit_and_resets_on_a_new_scene() {
    let embed = embed_plans();
    let cli = cli_plan_frame1();
    assert_bits("frame1 trajectory: embed vs infer", &embed[0].trajectory, &cli.trajectory);
    assert_bits("frame1 trajectories: embed vs infer", &embed[0].trajectories, &cli.trajectories);
    let fresh = &thread_plans()[1];
    assert_bits("frame3 trajectory: embed vs a fresh session", &embed[1].trajectory, &fresh.trajectory);
    assert_bits("frame3 trajectories: embed vs a fresh session", &embed[1].trajectories, &fresh.trajectories);
    assert!(embed[0].trajectory != embed[1].trajectory, "frames 1 and 3 gave the same plan");
}

/// Bad bundles are refused, naming the file and the problem, before the engine starts (the
/// weights path does not exist, so reaching the engine would give another message).
#[test]
fn cpp_example_refuses_bad_bundles() {
    let dir = tempfile::tempdir().unwrap();
    let good = std::fs::read(&case().b1).unwrap();
    let short = dir.path().join("short.safetensors");
    std::fs::write(&short, &good[..4000]).unwrap();
    let garbage = dir.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"\xff\xff\xff\xff\xff\xff\xff\x7fnot a bundle").unwrap();
    let small = dir.path().join("small.safetensors");
    let z = encode_f32(&[0.0; 3 * 384 * 640]);
    let t: Vec<(&str, &[usize], Dtype, &[u8])> = vec![("img", &[1, 3, 384, 640], Dtype::F32, &z)];
    write_safetensors(&small, &t, None).unwrap();
    let no_cmd = dir.path().join("no_cmd.safetensors");
    let f = read_frame_bundle(&case().b1).unwrap();
    let (img, l2i, cb) = (encode_f32(&f.img), encode_f32(&[0.0; 96]), encode_f32(&[0.0; 18]));
    let t: Vec<(&str, &[usize], Dtype, &[u8])> = vec![
        ("img", &IMG_SHAPE, Dtype::F32, &img),
        ("lidar2img", &[6, 4, 4], Dtype::F32, &l2i),
        ("can_bus", &[18], Dtype::F32, &cb),
    ];
    write_safetensors(&no_cmd, &t, None).unwrap();
    let cases: [(&Path, &str); 4] = [
        (&short, "data_offsets"),
        (&garbage, "header length"),
        (&small, "tensor 'img' has shape [1, 3, 384, 640], expected [6, 3, 384, 640]"),
        (&no_cmd, "tensor 'command' is missing"),
    ];
    for (path, words) in cases {
        let out =
            Command::new(embed_binary()).arg(dir.path().join("no weights")).arg(&case().b1).arg(path).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{}: {err}", path.display());
        assert!(err.contains(&path.display().to_string()) && err.contains(words), "{}: {err}", path.display());
        assert!(!err.contains("no weights") && out.stdout.is_empty(), "the engine was started: {err}");
    }
}

/// Two sessions on two threads of one engine ([`thread_plans`]: frames 1 and 3 at once) give the
/// single-threaded results bit for bit: `embed`'s frame 1 (= `infer`'s, checked above) and its
/// frame 3.
#[test]
fn two_sessions_on_two_threads_match_single_threaded_runs() {
    let results = thread_plans();
    let embed = embed_plans();
    assert_bits("thread A frame1 trajectory vs embed", &results[0].trajectory, &embed[0].trajectory);
    assert_bits("thread B frame3 trajectory vs embed", &results[1].trajectory, &embed[1].trajectory);
    assert_bits("thread B frame3 trajectories vs embed", &results[1].trajectories, &embed[1].trajectories);
}
