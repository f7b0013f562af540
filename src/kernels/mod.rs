//! Kernel families. Each module owns one shader file's dispatches: the function that adds the op
//! to a [`crate::graph::Graph`] and, beside it, the plain CPU reference the tests compare against.

pub mod attention;
pub mod conv2d;
pub mod deformable;
pub mod elementwise;
pub mod matmul;
pub mod non_finite;
pub mod norm;
pub mod permute;
pub mod pool;
pub mod registry;
pub mod softmax;
pub mod tiles;
pub mod tuning;
pub mod winograd;

pub use matmul::Activation;

/// The module graph has no circle between `graph` and `kernels`: the graph names only the two
/// kernel modules that name neither the graph nor another kernel module (the registry's key and
/// the tile table), and `tiles` is a leaf. A source scan (code lines, not comments), so that a
/// new import that would close a circle fails here.
#[cfg(test)]
mod import_tests {
    use std::path::Path;

    /// Every `crate::PATH` a file's code lines name, as `PATH` up to its second segment.
    fn crate_paths(file: &Path) -> Vec<String> {
        let src = std::fs::read_to_string(file).unwrap();
        let mut out = Vec::new();
        for line in src.lines().filter(|l| !l.trim_start().starts_with("//")) {
            for (i, _) in line.match_indices("crate::") {
                let rest = &line[i + "crate::".len()..];
                let path: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_' || *c == ':').collect();
                let two: Vec<&str> = path.split("::").filter(|s| !s.is_empty()).take(2).collect();
                out.push(two.join("::"));
            }
        }
        out
    }

    fn src(rel: &str) -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("src").join(rel)
    }

    #[test]
    fn graph_and_kernels_import_no_circle() {
        let mut bad = Vec::new();
        let graph_dir = src("graph");
        for e in std::fs::read_dir(&graph_dir).unwrap() {
            let f = e.unwrap().path();
            for p in crate_paths(&f) {
                if p.starts_with("kernels") && !["kernels::registry", "kernels::tiles"].contains(&p.as_str()) {
                    bad.push(format!("{}: crate::{p}", f.display()));
                }
            }
        }
        for (file, allowed) in
            [("kernels/tiles.rs", &["device"][..]), ("kernels/registry.rs", &["device", "error", "tensor", "io"][..])]
        {
            for p in crate_paths(&src(file)) {
                if !allowed.iter().any(|a| p == *a || p.starts_with(&format!("{a}::"))) {
                    bad.push(format!("{file}: crate::{p}"));
                }
            }
        }
        assert!(
            bad.is_empty(),
            "imports that close a graph <-> kernels circle or make tiles.rs depend on more:\n{}",
            bad.join("\n")
        );
    }

    /// The scan sees an import (else the test above could not fail).
    #[test]
    fn the_scan_finds_imports() {
        let p = crate_paths(&src("kernels/matmul.rs"));
        assert!(p.iter().any(|p| p == "graph"), "{p:?}");
    }
}
