//! Kernel families. Each module owns one shader file's dispatches: the function that adds the op
//! to a [`crate::graph::Graph`] and, beside it, the plain CPU reference the tests compare against.

pub mod activation;
pub mod attention;
pub mod conv;
pub mod conv2d;
pub mod deformable;
pub mod elementwise;
pub mod im2col;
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
pub use tiles::Target;

/// The graph the kernels and the model build: [`crate::graph::Graph`] carrying the [`Target`]
/// the kernels read (class, tiles, f16, subgroup size).
pub type Graph = crate::graph::Graph<Target>;

impl Graph {
    /// An empty graph for `ctx`'s device, with its class's default tiles.
    pub fn new(ctx: &crate::device::GpuContext) -> Self {
        Self::with_target(ctx, Target::for_device(ctx))
    }
}

/// The module graph has no circle between `graph` and `kernels`, nor among the kernel modules
/// (conv2d and winograd share `conv` instead of importing each other): `graph` names no kernel
/// module at all (it carries the kernels' [`Target`] as an opaque type parameter, and asks for
/// pipelines through its own `Pipelines` trait), and `tiles` is a leaf. A source scan (code lines,
/// not comments), so that a new import that would close a circle fails here.
#[cfg(test)]
mod import_tests {
    use std::path::Path;

    /// Every `crate::PATH` a file's code lines name, as `PATH` up to its second segment.
    fn crate_paths(file: &Path) -> Vec<String> {
        let src = std::fs::read_to_string(file).unwrap();
        let mut out = Vec::new();
        // This file's own tests name paths in strings; its code ends where they begin.
        let code = if file.ends_with("kernels/mod.rs") { src.split("#[cfg(test)]").next().unwrap_or("") } else { &src };
        for line in code.lines().filter(|l| !l.trim_start().starts_with("//")) {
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
                if p.starts_with("kernels") {
                    bad.push(format!("{}: crate::{p}", f.display()));
                }
            }
        }
        for (file, allowed) in [
            ("kernels/tiles.rs", &["device"][..]),
            ("kernels/registry.rs", &["device", "error", "tensor", "io", "graph::kernel"][..]),
        ] {
            for p in crate_paths(&src(file)) {
                if !allowed.iter().any(|a| p == *a || p.starts_with(&format!("{a}::"))) {
                    bad.push(format!("{file}: crate::{p}"));
                }
            }
        }
        assert!(
            bad.is_empty(),
            "graph names a kernel module (it must not: kernels build on the graph), or tiles.rs or registry.rs depend on more:\n{}",
            bad.join("\n")
        );
    }

    /// The module a file is: `graph` for src/graph/*, `kernels` for src/kernels/mod.rs,
    /// `kernels::X` for src/kernels/X.rs and src/kernels/X/*.
    fn module_of(rel: &str) -> String {
        let parts: Vec<&str> = rel.trim_end_matches(".rs").split('/').collect();
        match parts.as_slice() {
            ["graph", ..] => "graph".into(),
            ["kernels", "mod"] => "kernels".into(),
            ["kernels", m, ..] => format!("kernels::{m}"),
            _ => rel.into(),
        }
    }

    /// The import graph of src/graph and src/kernels (module -> modules it names), self-edges
    /// left out; an item re-exported by kernels/mod.rs (`crate::kernels::Graph`) counts as
    /// `kernels`, and mod.rs's own edges are read from its code above these tests.
    fn import_graph() -> std::collections::BTreeMap<String, std::collections::BTreeSet<String>> {
        let mut edges: std::collections::BTreeMap<String, std::collections::BTreeSet<String>> = Default::default();
        let mut files = Vec::new();
        for dir in ["graph", "kernels", "kernels/tuning"] {
            for e in std::fs::read_dir(src(dir)).unwrap() {
                let f = e.unwrap().path();
                let name = f.file_name().unwrap().to_string_lossy().into_owned();
                if name.ends_with(".rs") {
                    files.push(format!("{dir}/{name}"));
                }
            }
        }
        for rel in files {
            let from = module_of(&rel);
            let to = edges.entry(from.clone()).or_default();
            for p in crate_paths(&src(&rel)) {
                let m = if p == "graph" || p.starts_with("graph::") {
                    "graph".to_string()
                } else if p == "kernels" || p.starts_with("kernels::") {
                    let item = p.strip_prefix("kernels::").unwrap_or("");
                    if item.is_empty() || item.starts_with(char::is_uppercase) {
                        "kernels".to_string()
                    } else {
                        p.clone()
                    }
                } else {
                    continue;
                };
                if m != from {
                    to.insert(m);
                }
            }
        }
        edges
    }

    /// A circle in `edges`, as the modules along it, if there is one.
    fn find_circle(
        edges: &std::collections::BTreeMap<String, std::collections::BTreeSet<String>>,
    ) -> Option<Vec<String>> {
        fn visit(
            n: &str,
            edges: &std::collections::BTreeMap<String, std::collections::BTreeSet<String>>,
            path: &mut Vec<String>,
            done: &mut std::collections::BTreeSet<String>,
        ) -> Option<Vec<String>> {
            if let Some(i) = path.iter().position(|p| p == n) {
                let mut c = path[i..].to_vec();
                c.push(n.to_string());
                return Some(c);
            }
            if done.contains(n) {
                return None;
            }
            path.push(n.to_string());
            for m in edges.get(n).into_iter().flatten() {
                if let Some(c) = visit(m, edges, path, done) {
                    return Some(c);
                }
            }
            path.pop();
            done.insert(n.to_string());
            None
        }
        let mut done = Default::default();
        edges.keys().find_map(|n| visit(n, edges, &mut Vec::new(), &mut done))
    }

    #[test]
    fn no_import_circle_among_graph_and_kernel_modules() {
        let edges = import_graph();
        assert!(edges.contains_key("kernels::conv2d") && edges.contains_key("kernels::winograd"), "{edges:?}");
        assert!(edges["kernels::matmul"].contains("kernels") && edges["kernels"].contains("graph"), "{edges:?}");
        assert!(!edges["graph"].iter().any(|m| m.starts_with("kernels")), "graph names a kernel module: {edges:?}");
        if let Some(c) = find_circle(&edges) {
            panic!("import circle: {}", c.join(" -> "));
        }
    }

    /// The scan sees an import, and the circle search finds the conv2d <-> winograd circle this
    /// tree once had (else the tests above could not fail).
    #[test]
    fn the_scan_finds_imports_and_circles() {
        let p = crate_paths(&src("kernels/matmul.rs"));
        assert!(p.iter().any(|p| p == "graph"), "{p:?}");
        let mut edges = import_graph();
        assert!(edges["kernels::conv2d"].contains("kernels::winograd"), "{edges:?}");
        assert_eq!(find_circle(&edges), None);
        edges.get_mut("kernels::winograd").unwrap().insert("kernels::conv2d".into());
        let c = find_circle(&edges).expect("the circle is found");
        // The graph's former imports are seen as kernel modules (what the first test refuses).
        let old = std::env::temp_dir().join(format!("ssr_gpu_import_scan_{}.rs", std::process::id()));
        std::fs::write(&old, "use crate::kernels::registry::KernelKey;\nuse crate::kernels::tiles::Target;\n").unwrap();
        let seen = crate_paths(&old);
        let _ = std::fs::remove_file(&old);
        assert_eq!(seen, ["kernels::registry", "kernels::tiles"]);
        assert!(c.contains(&"kernels::conv2d".to_string()) && c.contains(&"kernels::winograd".to_string()), "{c:?}");
    }
}
