//! Kernel families. Each module owns one shader file's dispatches: the function that adds the op
//! to a [`crate::graph::Graph`] and, beside it, the plain CPU reference the tests compare against.

pub mod attention;
pub mod conv;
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

/// The module graph has no circle between `graph` and `kernels`, nor among the kernel modules
/// (conv2d and winograd share `conv` instead of importing each other): the graph names only the
/// two kernel modules that name neither the graph nor another kernel module (the registry's key
/// and `tiles`, whose `Target` it carries), and `tiles` is a leaf. A source scan (code lines, not
/// comments), so that a new import that would close a circle fails here.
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

    /// The module a file is: `graph` for src/graph/*, `kernels::X` for src/kernels/X.rs and
    /// src/kernels/X/*.
    fn module_of(rel: &str) -> String {
        let parts: Vec<&str> = rel.trim_end_matches(".rs").split('/').collect();
        match parts.as_slice() {
            ["graph", ..] => "graph".into(),
            ["kernels", m, ..] => format!("kernels::{m}"),
            _ => rel.into(),
        }
    }

    /// The import graph of src/graph and src/kernels (module -> modules it names), self-edges and
    /// `kernels` itself (mod.rs) left out.
    fn import_graph() -> std::collections::BTreeMap<String, std::collections::BTreeSet<String>> {
        let mut edges: std::collections::BTreeMap<String, std::collections::BTreeSet<String>> = Default::default();
        let mut files = Vec::new();
        for dir in ["graph", "kernels", "kernels/tuning"] {
            for e in std::fs::read_dir(src(dir)).unwrap() {
                let f = e.unwrap().path();
                let name = f.file_name().unwrap().to_string_lossy().into_owned();
                // kernels/mod.rs only declares the modules (and holds these tests).
                if name.ends_with(".rs") && !(dir == "kernels" && name == "mod.rs") {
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
                } else if p.starts_with("kernels::") {
                    p.clone()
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
        assert!(c.contains(&"kernels::conv2d".to_string()) && c.contains(&"kernels::winograd".to_string()), "{c:?}");
    }
}
