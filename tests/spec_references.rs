//! The specification is in the repository (docs/spec/) and every citation of it resolves.
//!
//! Code, tests, tools and docs cite the spec as `io.md §5`, `bev-encoder.md §7.3`,
//! `bev-encoder §7.3`, `ssr-head §2.6`, `head §2.6` (tests/README.md's table), ranges
//! (`§4–§10`, `§5.3–5.5`, `§11.1–2`, `§2.4-§2.12`), lists (`§6.2, §6.4, §6.5`, `§4/§5`,
//! `§§3, 4`) and `Appendix A` / `App. A`. Each cited section must have its heading in the named
//! file. Headings are `## N. Title` and `### N.M Title` (docs/spec/io.md §0 states the
//! convention); in addition, item k of a numbered list that sits directly under the heading of
//! section N (the traps and open questions) is §N.k. A bare `§N` is checked against the spec
//! files its own file names (and against the file itself for the spec files): it must exist in
//! at least one of them.
//!
//! Also: the spec files exist, and no tracked text file names a path outside the repository
//! (the spec once lived in a directory beside it). No GPU, no engine.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const SPEC_DIR: &str = "docs/spec";
const SPEC_FILES: [&str; 3] = ["io.md", "bev-encoder.md", "ssr-head.md"];
/// Folders and files scanned for citations.
const SCAN_DIRS: [&str; 10] =
    ["src", "tests", "tools", "shaders", "docs", "include", "examples", "benches", "scripts", "fuzz"];
const SCAN_FILES: [&str; 2] = ["README.md", "weights/README.md"];
const TEXT_EXTS: [&str; 10] = ["rs", "py", "wgsl", "md", "h", "c", "cpp", "sh", "toml", "txt"];

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The sections of one spec file: `"5.4"`, `"12.29"`, `"Appendix A"`.
fn sections_of(text: &str) -> Result<BTreeSet<String>, Vec<String>> {
    let mut headings: Vec<(usize, String)> = Vec::new();
    let mut list_items: Vec<String> = Vec::new();
    // Section of the last numbered heading (None after an unnumbered one): its list items are §N.k.
    let mut current: Option<String> = None;
    let mut in_fence = false;
    for (i, line) in text.lines().enumerate() {
        if line.trim_start().starts_with("```") {
            in_fence = !in_fence;
            continue;
        }
        if in_fence {
            continue;
        }
        if let Some(rest) = line.strip_prefix('#') {
            let rest = rest.trim_start_matches('#').trim_start();
            let rest = rest.strip_prefix('§').unwrap_or(rest);
            if let Some(app) = rest.strip_prefix("Appendix ") {
                let letter: String = app.chars().take_while(|c| c.is_ascii_uppercase()).collect();
                if !letter.is_empty() {
                    headings.push((i + 1, format!("Appendix {letter}")));
                }
                current = None;
                continue;
            }
            let (num, after) = take_number(rest);
            current = match num {
                Some(n) if after.starts_with(". ") || after.starts_with(' ') || after.is_empty() => {
                    headings.push((i + 1, n.clone()));
                    Some(n)
                }
                _ => None,
            };
            continue;
        }
        if let Some(sec) = &current {
            // A numbered list item at column 0: "12. text".
            let (num, after) = take_number(line);
            if let Some(n) = num {
                if !n.contains('.') && after.starts_with(". ") {
                    list_items.push(format!("{sec}.{n}"));
                }
            }
        }
    }
    let mut set = BTreeSet::new();
    let mut dups = Vec::new();
    for (line, h) in &headings {
        if !set.insert(h.clone()) {
            dups.push(format!("line {line}: heading §{h} appears twice"));
        }
    }
    if !dups.is_empty() {
        return Err(dups);
    }
    set.extend(list_items);
    Ok(set)
}

/// A section number at the start of `s` ("5", "5.4", "5.4.1"; a trailing '.' is not part of it).
fn take_number(s: &str) -> (Option<String>, &str) {
    let b = s.as_bytes();
    let digits = |mut e: usize| {
        while e < b.len() && b[e].is_ascii_digit() {
            e += 1;
        }
        e
    };
    let mut end = digits(0);
    if end == 0 {
        return (None, s);
    }
    while end + 1 < b.len() && b[end] == b'.' && b[end + 1].is_ascii_digit() {
        end = digits(end + 1);
    }
    (Some(s[..end].to_string()), &s[end..])
}

/// One citation found in a file.
#[derive(Debug, Clone, PartialEq)]
struct Citation {
    line: usize,
    /// The spec file, or `None` for a bare `§N`.
    file: Option<&'static str>,
    section: String,
    /// The text as written, for the report.
    text: String,
}

/// The spec file named by the text just before byte `at` (`io.md`, `bev-encoder`, `ssr-head.md`,
/// `head`, possibly in backticks), if the `§` at `at` belongs to it.
fn named_before(line: &str, at: usize) -> Option<&'static str> {
    let before = line[..at].trim_end().trim_end_matches(['`', '*']);
    const NAMES: [(&str, &str); 6] = [
        ("io.md", "io.md"),
        ("bev-encoder.md", "bev-encoder.md"),
        ("bev-encoder", "bev-encoder.md"),
        ("ssr-head.md", "ssr-head.md"),
        ("ssr-head", "ssr-head.md"),
        ("head", "ssr-head.md"),
    ];
    for (written, file) in NAMES {
        if let Some(head) = before.strip_suffix(written) {
            let boundary = head.chars().last().is_none_or(|c| !(c.is_alphanumeric() || c == '_' || c == '.'));
            if boundary && !(written == "head" && head.ends_with('-')) {
                return Some(file);
            }
        }
    }
    None
}

/// Whether the text before `at` is another document's name (`docs/reliability.md §7`).
fn other_doc_before(line: &str, at: usize) -> bool {
    let before = line[..at].trim_end().trim_end_matches(['`', '*']);
    before.ends_with(".md") && named_before(line, at).is_none()
}

/// Expand `a`–`b` (`4`–`10`, `5.3`–`5.5`, `11.1`–`2` meaning 11.2) into every section between.
fn expand_range(a: &str, b: &str) -> Vec<String> {
    let pa: Vec<&str> = a.split('.').collect();
    let pb: Vec<&str> = b.split('.').collect();
    // A shorter end replaces the trailing components: 11.1–2 is 11.1–11.2.
    let full_b: Vec<String> = if pb.len() < pa.len() {
        pa[..pa.len() - pb.len()].iter().map(|s| s.to_string()).chain(pb.iter().map(|s| s.to_string())).collect()
    } else {
        pb.iter().map(|s| s.to_string()).collect()
    };
    let b = full_b.join(".");
    if full_b.len() == pa.len() && full_b[..pa.len() - 1].iter().zip(&pa).all(|(x, y)| x == y) {
        let (lo, hi) = (pa[pa.len() - 1].parse::<u32>(), full_b[pa.len() - 1].parse::<u32>());
        if let (Ok(lo), Ok(hi)) = (lo, hi) {
            if lo <= hi && hi - lo < 100 {
                let prefix = pa[..pa.len() - 1].join(".");
                return (lo..=hi)
                    .map(|k| if prefix.is_empty() { k.to_string() } else { format!("{prefix}.{k}") })
                    .collect();
            }
        }
    }
    vec![a.to_string(), b]
}

/// Every citation in `text`.
fn citations(text: &str) -> Vec<Citation> {
    let mut out = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        // "Appendix A" / "App. A" after a spec file name.
        for marker in ["Appendix ", "App. "] {
            let mut from = 0;
            while let Some(p) = line[from..].find(marker) {
                let at = from + p;
                from = at + marker.len();
                let letter: String = line[from..].chars().take_while(|c| c.is_ascii_uppercase()).collect();
                if letter.len() != 1 {
                    continue;
                }
                // "bev-encoder.md Appendix A" or "bev-encoder.md §11 / Appendix A".
                let mut file = named_before(line, at);
                if file.is_none() {
                    if let Some(b) = line[..at].trim_end().strip_suffix('/') {
                        if let Some(s) = b.rfind('§') {
                            file = named_before(line, s);
                        }
                    }
                }
                if let Some(f) = file {
                    out.push(Citation {
                        line: ln + 1,
                        file: Some(f),
                        section: format!("Appendix {letter}"),
                        text: format!("{f} Appendix {letter}"),
                    });
                }
            }
        }
        let mut i = 0;
        while let Some(p) = line[i..].find('§') {
            let at = i + p;
            // Another document's sections (`docs/reliability.md §7`) are parsed and dropped.
            let other = other_doc_before(line, at);
            let run_start = out.len();
            let file = named_before(line, at);
            let mut j = at;
            let mut double = false;
            let mut first = true;
            // Parse: § N [–§? M] ( (, | / | and) §? N [–§? M] )*
            loop {
                let mut k = j;
                let mut had_sign = false;
                while line[k..].starts_with('§') {
                    k += '§'.len_utf8();
                    had_sign = true;
                    if first && line[k..].starts_with('§') {
                        double = true;
                    }
                }
                if !had_sign && !(double && !first) {
                    break;
                }
                let (num, rest) = take_number(&line[k..]);
                let Some(a) = num else { break };
                let mut end = line.len() - rest.len();
                let mut secs = vec![a.clone()];
                let mut written = format!("§{a}");
                for dash in ["–", "—", "-"] {
                    if let Some(r) = rest.strip_prefix(dash) {
                        let r2 = r.strip_prefix('§').unwrap_or(r);
                        if let (Some(b), rest2) = take_number(r2) {
                            secs = expand_range(&a, &b);
                            written = format!("§{a}{dash}{b}");
                            end = line.len() - rest2.len();
                        }
                        break;
                    }
                }
                for s in secs {
                    out.push(Citation { line: ln + 1, file, section: s, text: written.clone() });
                }
                first = false;
                // A list separator followed by another section?
                let tail = &line[end..];
                let mut next = None;
                for sep in [", and ", " and ", ", ", "/", " / "] {
                    if let Some(t) = tail.strip_prefix(sep) {
                        let starts_sec = t.starts_with('§') || (double && t.starts_with(|c: char| c.is_ascii_digit()));
                        if starts_sec {
                            next = Some(line.len() - t.len());
                            break;
                        }
                    }
                }
                match next {
                    Some(n) => j = n,
                    None => {
                        j = end;
                        break;
                    }
                }
            }
            if other {
                out.truncate(run_start);
            }
            i = j.max(at + '§'.len_utf8());
        }
    }
    out
}

fn is_text(p: &Path) -> bool {
    p.extension().and_then(|e| e.to_str()).is_some_and(|e| TEXT_EXTS.contains(&e))
}

/// The files scanned for citations (relative to the repository root), sorted.
fn scanned_files(root: &Path) -> Vec<PathBuf> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(rd) = std::fs::read_dir(dir) else { return };
        for e in rd.flatten() {
            let p = e.path();
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') || name == "target" || name == "__pycache__" || name == "node_modules" {
                continue;
            }
            if p.is_dir() {
                walk(root, &p, out);
            } else if is_text(&p) {
                out.push(p.strip_prefix(root).expect("under root").to_path_buf());
            }
        }
    }
    let mut out = Vec::new();
    for d in SCAN_DIRS {
        walk(root, &root.join(d), &mut out);
    }
    for f in SCAN_FILES {
        if root.join(f).is_file() {
            out.push(PathBuf::from(f));
        }
    }
    out.sort();
    out.dedup();
    out
}

/// The spec's sections per file, or a failure naming the file.
fn load_spec(root: &Path) -> BTreeMap<&'static str, BTreeSet<String>> {
    let mut spec = BTreeMap::new();
    let mut problems = Vec::new();
    for f in SPEC_FILES {
        let p = root.join(SPEC_DIR).join(f);
        match std::fs::read_to_string(&p) {
            Ok(t) => match sections_of(&t) {
                Ok(s) => {
                    spec.insert(f, s);
                }
                Err(d) => problems.extend(d.into_iter().map(|m| format!("{}: {m}", p.display()))),
            },
            Err(e) => problems.push(format!("{}: {e} (the specification must be in the repository)", p.display())),
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
    spec
}

/// Unresolved citations of one file's text, as `path:line: text`.
fn check_text(
    path: &str,
    text: &str,
    spec: &BTreeMap<&'static str, BTreeSet<String>>,
    checked: &mut usize,
) -> Vec<String> {
    let cites = citations(text);
    let own = Path::new(path)
        .strip_prefix(SPEC_DIR)
        .ok()
        .and_then(|f| SPEC_FILES.iter().find(|s| Path::new(s) == f).copied());
    let mut named: BTreeSet<&str> = cites.iter().filter_map(|c| c.file).collect();
    named.extend(own);
    let mut bad = Vec::new();
    for c in &cites {
        *checked += 1;
        match c.file {
            Some(f) => match spec.get(f) {
                None => bad.push(format!("{path}:{}: {} cites {f}, which is not a file of {SPEC_DIR}", c.line, c.text)),
                Some(s) if !s.contains(&c.section) => {
                    bad.push(format!("{path}:{}: {f} {} — {SPEC_DIR}/{f} has no §{}", c.line, c.text, c.section))
                }
                _ => {}
            },
            None => {
                if named.is_empty() {
                    bad.push(format!(
                        "{path}:{}: bare {} in a file that names no spec file (write e.g. `io.md {}`)",
                        c.line, c.text, c.text
                    ));
                } else if !named.iter().any(|f| spec.get(f).is_some_and(|s| s.contains(&c.section))) {
                    bad.push(format!(
                        "{path}:{}: bare {} — none of the spec files this file names ({}) has §{}",
                        c.line,
                        c.text,
                        named.iter().copied().collect::<Vec<_>>().join(", "),
                        c.section
                    ));
                }
            }
        }
    }
    bad
}

#[test]
fn spec_files_are_in_the_repository() {
    let root = repo();
    for f in SPEC_FILES {
        let p = root.join(SPEC_DIR).join(f);
        let t = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        assert!(t.len() > 1000, "{} is only {} bytes", p.display(), t.len());
    }
    // Sections the whole tree leans on.
    let spec = load_spec(&root);
    for (f, s) in [("io.md", "5"), ("bev-encoder.md", "Appendix A"), ("ssr-head.md", "7.6")] {
        assert!(spec[f].contains(s), "{f} has no §{s}");
    }
}

#[test]
fn every_spec_citation_resolves() {
    let root = repo();
    let spec = load_spec(&root);
    let files = scanned_files(&root);
    let mut bad = Vec::new();
    let mut checked = 0;
    for rel in &files {
        // This file's own examples (and the made-up sections it must reject) are not citations.
        if rel == Path::new("tests/spec_references.rs") {
            continue;
        }
        let Ok(text) = std::fs::read_to_string(root.join(rel)) else { continue };
        bad.extend(check_text(&rel.to_string_lossy(), &text, &spec, &mut checked));
    }
    eprintln!("{checked} spec citations checked in {} files", files.len());
    assert!(checked > 150, "only {checked} citations found: is the parser broken?");
    assert!(bad.is_empty(), "{} unresolved spec citations:\n{}", bad.len(), bad.join("\n"));
}

/// The parser on every form the tree uses, and a made-up section that must be reported.
#[test]
fn parser_reads_every_form_and_reports_a_missing_section() {
    let secs = |t: &str| -> Vec<(Option<&'static str>, String)> {
        citations(t).into_iter().map(|c| (c.file, c.section)).collect()
    };
    let io = Some("io.md");
    let be = Some("bev-encoder.md");
    let sh = Some("ssr-head.md");
    assert_eq!(secs("see io.md §5.4 here"), vec![(io, "5.4".into())]);
    assert_eq!(secs("(bev-encoder §7.3)"), vec![(be, "7.3".into())]);
    assert_eq!(secs("ssr-head §2.6, head §2.8"), vec![(sh, "2.6".into()), (sh, "2.8".into())]);
    assert_eq!(secs("ssr-head.md §§2.6–2.8"), vec![(sh, "2.6".into()), (sh, "2.7".into()), (sh, "2.8".into())]);
    assert_eq!(secs("io.md §§3, 4"), vec![(io, "3".into()), (io, "4".into())]);
    assert_eq!(secs("io.md §5.4.1."), vec![(io, "5.4.1".into())]);
    assert_eq!(secs("bev-encoder.md §4–§6"), vec![(be, "4".into()), (be, "5".into()), (be, "6".into())]);
    assert_eq!(secs("bev-encoder.md §11.1–2"), vec![(be, "11.1".into()), (be, "11.2".into())]);
    assert_eq!(secs("§2.4-§2.5"), vec![(None, "2.4".into()), (None, "2.5".into())]);
    assert_eq!(secs("io.md §4/§5"), vec![(io, "4".into()), (io, "5".into())]);
    assert_eq!(secs("ssr-head.md §6.2, §6.4, §6.5"), vec![(sh, "6.2".into()), (sh, "6.4".into()), (sh, "6.5".into())]);
    assert_eq!(secs("ssr-head.md §7.3, 42 keys"), vec![(sh, "7.3".into())]);
    assert_eq!(secs("io.md §1, §2"), vec![(io, "1".into()), (io, "2".into())]);
    assert_eq!(secs("bev-encoder.md §11 / Appendix A"), vec![(be, "Appendix A".into()), (be, "11".into())]);
    assert_eq!(secs("bev-encoder.md App. A"), vec![(be, "Appendix A".into())]);
    assert_eq!(secs("docs/reliability.md §7 and notes/x.md §4"), vec![]);
    assert_eq!(secs("Step 5 of §1.3"), vec![(None, "1.3".into())]);
    assert_eq!(secs("scenario.md §3"), vec![]);

    let spec = load_spec(&repo());
    let mut n = 0;
    let bad = check_text("scratch.rs", "// io.md §99 and io.md §2\n// ssr-head §9.99", &spec, &mut n);
    assert_eq!(n, 3);
    assert_eq!(bad.len(), 2, "{bad:?}");
    assert!(bad[0].starts_with("scratch.rs:1: io.md §99"), "{}", bad[0]);
    assert!(bad[1].starts_with("scratch.rs:2: ssr-head.md §9.99"), "{}", bad[1]);
    let bad = check_text("scratch.md", "bare §2 only", &spec, &mut n);
    assert_eq!(bad.len(), 1, "a bare § with no spec file named must be reported: {bad:?}");
    // Traps are list items: bev-encoder §12.29 exists, §12.31 does not.
    assert!(spec["bev-encoder.md"].contains("12.29"));
    assert!(!spec["bev-encoder.md"].contains("12.31"));
}

/// Nothing tracked directs a reader to a path outside the repository.
#[test]
fn no_tracked_file_names_a_path_outside_the_repository() {
    let root = repo();
    // Built from pieces so that this file does not contain them itself.
    let forbidden = [["shared", "spec"].join("/"), format!("/{}/", "work")];
    let listed = std::process::Command::new("git").arg("ls-files").arg("-z").current_dir(&root).output();
    let files: Vec<PathBuf> = match listed {
        Ok(o) if o.status.success() => o
            .stdout
            .split(|&b| b == 0)
            .filter(|s| !s.is_empty())
            .map(|s| PathBuf::from(String::from_utf8_lossy(s).into_owned()))
            .collect(),
        // Not a git checkout (an unpacked archive): every text file the citation scan reads.
        _ => scanned_files(&root),
    };
    assert!(files.len() > 50, "only {} files listed", files.len());
    let mut bad = Vec::new();
    for rel in &files {
        let Ok(text) = std::fs::read_to_string(root.join(rel)) else { continue }; // binary or gone
        for (i, line) in text.lines().enumerate() {
            for f in &forbidden {
                if line.contains(f.as_str()) {
                    bad.push(format!("{}:{}: names '{f}': {}", rel.display(), i + 1, line.trim()));
                }
            }
        }
    }
    assert!(bad.is_empty(), "paths outside the repository:\n{}", bad.join("\n"));
}

/// `key  [shape]` lines of the fenced blocks after a file's `## Appendix A` heading, with the
/// title line that precedes each block (ssr-head.md groups its keys by §7.2 / §7.3 / §7.4).
fn appendix_keys(text: &str) -> Vec<(String, Vec<usize>, String)> {
    let start = text.find("\n## Appendix A").expect("an Appendix A heading");
    let mut out = Vec::new();
    let mut title = String::new();
    let mut in_fence = false;
    for line in text[start..].lines() {
        if line.starts_with("```") {
            in_fence = !in_fence;
            continue;
        }
        if !in_fence {
            if !line.trim().is_empty() {
                title = line.to_string();
            }
            continue;
        }
        let (name, shape) = line.split_once("  [").unwrap_or_else(|| panic!("appendix line {line:?}"));
        let shape = shape.strip_suffix(']').unwrap_or_else(|| panic!("appendix line {line:?}"));
        let shape: Vec<usize> = shape
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|s| s.parse().unwrap_or_else(|_| panic!("appendix line {line:?}")))
            .collect();
        out.push((name.to_string(), shape, title.clone()));
    }
    out
}

/// The two appendices are the engine's key table (src/model/keys.rs), key for key and shape for
/// shape, and ssr-head.md's groups are the loader's groups.
#[test]
fn spec_appendices_are_the_key_table() {
    use ssr_gpu::model::keys::{model_keys, KeyGroup};
    let root = repo();
    let read = |f: &str| std::fs::read_to_string(root.join(SPEC_DIR).join(f)).expect("spec file");
    let enc = appendix_keys(&read("bev-encoder.md"));
    let head = appendix_keys(&read("ssr-head.md"));
    assert_eq!(enc.len(), 415, "bev-encoder.md Appendix A");
    assert_eq!(head.len(), 174, "ssr-head.md Appendix A");
    let table: BTreeMap<String, (Vec<usize>, KeyGroup)> =
        model_keys().into_iter().map(|k| (k.name, (k.shape, k.group))).collect();
    assert_eq!(table.len(), 583);
    let mut spec: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    let mut problems = Vec::new();
    for (name, shape, _) in enc.iter().chain(&head) {
        if let Some(prev) = spec.insert(name.clone(), shape.clone()) {
            if &prev != shape {
                problems.push(format!("{name}: {prev:?} in one appendix, {shape:?} in the other"));
            }
        }
        match table.get(name) {
            None => problems.push(format!("{name}: in the spec, not in src/model/keys.rs")),
            Some((s, _)) if s != shape => problems.push(format!("{name}: spec {shape:?}, keys.rs {s:?}")),
            _ => {}
        }
    }
    for name in table.keys().filter(|k| !spec.contains_key(*k)) {
        problems.push(format!("{name}: in src/model/keys.rs, in neither appendix"));
    }
    // ssr-head.md's blocks: planning path (§7.2), Future Feature Predictor (§7.3), never used (§7.4).
    for (name, _, title) in &head {
        let Some((_, group)) = table.get(name) else { continue };
        let want: &[KeyGroup] = if title.contains("§7.2") {
            &[KeyGroup::Head, KeyGroup::Encoder] // the 2 positional-encoding keys are shared
        } else if title.contains("§7.3") {
            &[KeyGroup::FuturePredictor]
        } else if title.contains("§7.4") {
            &[KeyGroup::Unused]
        } else {
            problems.push(format!("{name}: under {title:?}, which names no group of §7"));
            continue;
        };
        if !want.contains(group) {
            problems.push(format!("{name}: listed under {title:?}, keys.rs group {group:?}"));
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
    assert_eq!(spec.len(), 583, "415 + 174 − 6 shared keys");
}
