//! Strict loading of the SSR weights file (io.md §1).
//!
//! The file is one safetensors file whose tensor names are the original checkpoint's state-dict
//! keys. [`Weights::open`] memory-maps it (no host copy of the data), validates the container
//! itself (header length, JSON, duplicate keys, data offsets, truncation) and then checks it against
//! a key table ([`crate::model::keys::model_keys`]): every required key present, no unknown key,
//! every shape exact, accepted dtypes only, and no NaN/Inf in any tensor that will be read.
//! All content problems are collected and reported together; nothing runs on partial weights.
//!
//! Accepted dtypes: F32, F16, BF16 (converted to f32 by [`WeightView::to_f32`]); I64 only for
//! `*.num_batches_tracked` keys (which are never read).

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt;
use std::fs::File;
use std::path::{Path, PathBuf};

use memmap2::Mmap;
use serde::de::{Deserialize, Deserializer, MapAccess, Visitor};
use serde_json::Value;
use thiserror::Error;

use crate::model::keys::{KeyGroup, KeySpec};

pub use safetensors::Dtype;

/// What the user should do about a bad weights file.
pub const CONVERT_HINT: &str = "convert the released .pth checkpoint with `.venv/bin/python tools/convert_checkpoint.py` (`bash scripts/setup.sh --python` makes the venv)";

impl WeightsError {
    /// The problem without the file and without the advice on converting the checkpoint, for
    /// safetensors files that are not weights (frame and output bundles share the container; the
    /// caller names the file as what it is and gives its own advice). The container problems'
    /// messages are built from this text, so the two cannot drift apart.
    pub fn container_message(&self) -> String {
        match self {
            WeightsError::Io { source, .. } => format!("cannot read the file: {source}"),
            WeightsError::Truncated { detail, .. } => format!("the file is truncated: {detail}"),
            WeightsError::HeaderLength { declared, available, file_len, .. } => format!(
                "the header-length field says {declared} bytes but only {available} bytes follow it \
                 (file size {file_len} bytes); this is not a safetensors file or it is damaged"
            ),
            WeightsError::HeaderTooLarge { declared, .. } => format!(
                "the header-length field says {declared} bytes, more than the safetensors limit of \
                 {MAX_HEADER_SIZE}; this is not a safetensors file"
            ),
            WeightsError::CorruptHeader { detail, .. } => format!("corrupt safetensors header: {detail}"),
            WeightsError::DuplicateKey { keys, .. } => format!(
                "{} key(s) occur more than once in the safetensors header: {}; the file is malformed",
                keys.len(),
                join_capped(keys, ", ")
            ),
            WeightsError::DataLayout { key, detail, .. } => {
                format!("bad data offsets for tensor `{key}`: {detail}; the file is malformed")
            }
            WeightsError::NotFound { key, .. } => format!("no tensor named `{key}`"),
            WeightsError::BadDtype { .. } | WeightsError::ShapeMismatch { .. } | WeightsError::NonFinite { .. } => {
                self.problem_line()
            }
            WeightsError::Write { detail, .. } => format!("cannot write the file: {detail}"),
            WeightsError::MissingKeys { .. } | WeightsError::UnexpectedKeys { .. } | WeightsError::Multiple { .. } => {
                self.problem_block().trim_end().to_string()
            }
        }
    }
}

/// The safetensors dtype named `name` (whether this engine takes it or not), None for a name the
/// format does not define.
fn safetensors_dtype(name: &str) -> Option<Dtype> {
    serde_json::from_value(Value::String(name.to_string())).ok()
}

/// Largest header the safetensors format allows (same limit as the `safetensors` crate).
pub const MAX_HEADER_SIZE: u64 = 100_000_000;

/// At most this many problem lines are printed in one error message.
pub const MAX_MESSAGE_LINES: usize = 20;

/// Everything that can go wrong when reading or writing a weights file.
///
/// Container problems (`Io` … `DataLayout`) stop loading at once. Content problems (`BadDtype`,
/// `MissingKeys`, `UnexpectedKeys`, `ShapeMismatch`, `NonFinite`) are all collected: one problem
/// is returned as itself, several as [`WeightsError::Multiple`].
#[derive(Debug, Error)]
pub enum WeightsError {
    /// The file could not be opened, measured or mapped.
    #[error("cannot read weights file {}: {source}; check the path", path.display())]
    Io { path: PathBuf, source: std::io::Error },

    /// The file ends before the end its header declares (cut mid-header or mid-data).
    #[error("weights file {} is truncated: {detail}; re-copy the file or {CONVERT_HINT}", path.display())]
    Truncated { path: PathBuf, detail: String },

    /// The 8-byte header-length field is larger than the rest of the file.
    #[error("weights file {}: {}; {CONVERT_HINT}", path.display(), self.container_message())]
    HeaderLength { path: PathBuf, declared: u64, available: u64, file_len: u64 },

    /// The header-length field exceeds the safetensors limit (100 MB).
    #[error("weights file {}: {}; {CONVERT_HINT}", path.display(), self.container_message())]
    HeaderTooLarge { path: PathBuf, declared: u64 },

    /// The JSON header is not valid UTF-8 / JSON / safetensors metadata.
    #[error("weights file {}: {}; {CONVERT_HINT}", path.display(), self.container_message())]
    CorruptHeader { path: PathBuf, detail: String },

    /// A key occurs more than once in the header (JSON parsers would silently keep the last).
    #[error("weights file {}: {}; {CONVERT_HINT}", path.display(), self.container_message())]
    DuplicateKey { path: PathBuf, keys: Vec<String> },

    /// Data offsets out of order, overlapping, with gaps, of the wrong size, or trailing bytes.
    #[error("weights file {}: {}; {CONVERT_HINT}", path.display(), self.container_message())]
    DataLayout { path: PathBuf, key: String, detail: String },

    /// A tensor with a dtype the engine does not accept.
    #[error("weights file {}: {}; {CONVERT_HINT}", path.display(), self.problem_line())]
    BadDtype { path: PathBuf, key: String, dtype: String },

    /// Required keys absent from the file (`keys` in key-table order).
    #[error("weights file {}: {}{}", path.display(), self.problem_block(), missing_hint(keys))]
    MissingKeys { path: PathBuf, keys: Vec<String> },

    /// Keys in the file that are not part of the model.
    #[error(
        "weights file {}: {}is this an SSR checkpoint? keys must be the original state_dict names \
         (no `module.` prefix); {CONVERT_HINT}",
        path.display(), self.problem_block()
    )]
    UnexpectedKeys { path: PathBuf, keys: Vec<String> },

    /// A tensor whose shape differs from the key table.
    #[error("weights file {}: {}; {CONVERT_HINT}", path.display(), self.problem_line())]
    ShapeMismatch { path: PathBuf, key: String, expected: Vec<usize>, found: Vec<usize> },

    /// NaN or ±Inf in a tensor that will be read.
    #[error(
        "weights file {}: {}; the checkpoint is damaged; {CONVERT_HINT}",
        path.display(), self.problem_line()
    )]
    NonFinite { path: PathBuf, key: String, index: usize, value: String },

    /// [`Weights::get`] of a name that is not in the file.
    #[error("weights file {}: {}", path.display(), self.container_message())]
    NotFound { path: PathBuf, key: String },

    /// [`write_safetensors`] failed.
    #[error("cannot write safetensors file {}: {detail}", path.display())]
    Write { path: PathBuf, detail: String },

    /// Several content problems; one line each (capped), see [`WeightsError::problems`].
    #[error(
        "weights file {}: {} problems found ({}):\n{}\n{CONVERT_HINT}",
        path.display(), self.lines().len(), breakdown(problems), self.problem_block()
    )]
    Multiple { path: PathBuf, problems: Vec<WeightsError> },
}

fn missing_hint(keys: &[String]) -> &'static str {
    if !keys.is_empty()
        && keys.iter().all(|k| {
            k.starts_with("latent_world_model.")
                || k.starts_with("tokenfuser.")
                || k.starts_with("pts_bbox_head.action_mln.")
        })
    {
        "the Future Feature Predictor keys are needed for the predicted-future-BEV output: \
         use the full checkpoint or disable that output"
    } else {
        "nothing runs on partial weights; the file must hold the complete SSR checkpoint; \
         convert the released .pth checkpoint with tools/convert_checkpoint.py"
    }
}

fn join_capped(items: &[String], sep: &str) -> String {
    let shown: Vec<String> = items.iter().take(MAX_MESSAGE_LINES).map(|k| format!("`{k}`")).collect();
    let mut s = shown.join(sep);
    if items.len() > MAX_MESSAGE_LINES {
        s.push_str(&format!("{sep}and {} more", items.len() - MAX_MESSAGE_LINES));
    }
    s
}

fn fmt_shape(shape: &[usize]) -> String {
    format!("{shape:?}")
}

impl WeightsError {
    /// The individual problems: the list of a `Multiple`, else just this error.
    pub fn problems(&self) -> Vec<&WeightsError> {
        match self {
            WeightsError::Multiple { problems, .. } => problems.iter().collect(),
            other => vec![other],
        }
    }

    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            WeightsError::Io { path, .. }
            | WeightsError::Truncated { path, .. }
            | WeightsError::HeaderLength { path, .. }
            | WeightsError::HeaderTooLarge { path, .. }
            | WeightsError::CorruptHeader { path, .. }
            | WeightsError::DuplicateKey { path, .. }
            | WeightsError::DataLayout { path, .. }
            | WeightsError::BadDtype { path, .. }
            | WeightsError::MissingKeys { path, .. }
            | WeightsError::UnexpectedKeys { path, .. }
            | WeightsError::ShapeMismatch { path, .. }
            | WeightsError::NonFinite { path, .. }
            | WeightsError::NotFound { path, .. }
            | WeightsError::Write { path, .. }
            | WeightsError::Multiple { path, .. } => path,
        }
    }

    /// One line per elementary problem, without the file name.
    fn lines(&self) -> Vec<String> {
        match self {
            WeightsError::MissingKeys { keys, .. } => keys.iter().map(|k| format!("missing key `{k}`")).collect(),
            WeightsError::UnexpectedKeys { keys, .. } => {
                keys.iter().map(|k| format!("unexpected key `{k}` (not part of the SSR model)")).collect()
            }
            WeightsError::Multiple { problems, .. } => problems.iter().flat_map(|p| p.lines()).collect(),
            WeightsError::BadDtype { .. } | WeightsError::ShapeMismatch { .. } | WeightsError::NonFinite { .. } => {
                vec![self.problem_line()]
            }
            other => vec![other.to_string()],
        }
    }

    fn problem_line(&self) -> String {
        match self {
            WeightsError::BadDtype { key, dtype, .. } if safetensors_dtype(dtype).is_none() => {
                format!("tensor `{key}` has dtype {dtype}, which is not a safetensors dtype: the file is malformed")
            }
            WeightsError::BadDtype { key, dtype, .. } => format!(
                "tensor `{key}` has dtype {dtype}; accepted are F32, F16, BF16 \
                 (I64 only for *.num_batches_tracked)"
            ),
            WeightsError::ShapeMismatch { key, expected, found, .. } => {
                format!("tensor `{key}`: shape mismatch: expected {}, found {}", fmt_shape(expected), fmt_shape(found))
            }
            WeightsError::NonFinite { key, index, value, .. } => {
                format!("tensor `{key}` holds a non-finite value ({value}) at flat index {index}")
            }
            other => other.lines().join("; "),
        }
    }

    /// The problem lines, capped at [`MAX_MESSAGE_LINES`], each indented and ending in '\n'
    /// (for MissingKeys/UnexpectedKeys preceded by a count line).
    fn problem_block(&self) -> String {
        let lines = self.lines();
        let mut s = String::new();
        match self {
            WeightsError::MissingKeys { keys, .. } => s.push_str(&format!("{} required key(s) missing:\n", keys.len())),
            WeightsError::UnexpectedKeys { keys, .. } => s.push_str(&format!("{} unexpected key(s):\n", keys.len())),
            _ => {}
        }
        for l in lines.iter().take(MAX_MESSAGE_LINES) {
            s.push_str("  ");
            s.push_str(l);
            s.push('\n');
        }
        if lines.len() > MAX_MESSAGE_LINES {
            s.push_str(&format!("  ... and {} more\n", lines.len() - MAX_MESSAGE_LINES));
        }
        if matches!(self, WeightsError::Multiple { .. }) {
            s.pop(); // the variant's format adds the newline
        }
        s
    }
}

// ---------------------------------------------------------------------------------------------
// Options, views, summary
// ---------------------------------------------------------------------------------------------

/// What the caller intends to run, which decides the required keys.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LoadOptions {
    /// Require (and NaN-check) the Future Feature Predictor keys (ssr-head §7.3). When false they
    /// may be absent; if present they are still shape- and dtype-checked.
    pub future_predictor: bool,
}

/// One tensor of the file, borrowed from the memory map.
#[derive(Debug, Clone, Copy)]
pub struct WeightView<'a> {
    pub name: &'a str,
    pub shape: &'a [usize],
    pub dtype: Dtype,
    /// Raw little-endian bytes, straight from the map.
    pub data: &'a [u8],
}

impl<'a> WeightView<'a> {
    /// Number of elements (1 for a scalar).
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// The values as f32: borrowed from the map when the tensor is F32 and 4-byte aligned (on a
    /// little-endian host), otherwise converted (F16, BF16, I64 → f32).
    pub fn to_f32(&self) -> Cow<'a, [f32]> {
        let data: &'a [u8] = self.data;
        match self.dtype {
            Dtype::F32 => {
                if cfg!(target_endian = "little") {
                    if let Ok(s) = bytemuck::try_cast_slice::<u8, f32>(data) {
                        return Cow::Borrowed(s);
                    }
                }
                Cow::Owned(data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
            }
            Dtype::F16 => {
                use half::slice::HalfFloatSliceExt;
                if cfg!(target_endian = "little") {
                    if let Ok(s) = bytemuck::try_cast_slice::<u8, half::f16>(data) {
                        let mut out = vec![0f32; s.len()];
                        s.convert_to_f32_slice(&mut out);
                        return Cow::Owned(out);
                    }
                }
                Cow::Owned(
                    data.chunks_exact(2)
                        .map(|c| half::f16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32())
                        .collect(),
                )
            }
            Dtype::BF16 => Cow::Owned(
                data.chunks_exact(2).map(|c| f32::from_bits((u16::from_le_bytes([c[0], c[1]]) as u32) << 16)).collect(),
            ),
            Dtype::I64 => Cow::Owned(
                data.chunks_exact(8)
                    .map(|c| {
                        let mut b = [0u8; 8];
                        b.copy_from_slice(c);
                        i64::from_le_bytes(b) as f32
                    })
                    .collect(),
            ),
            // Never reached for a loaded file: `open` rejects every other dtype.
            _ => Cow::Owned(Vec::new()),
        }
    }
}

/// Facts about a loaded file, for `ssr-gpu info --weights`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WeightsSummary {
    pub path: PathBuf,
    /// Number of tensors in the file.
    pub tensors: usize,
    /// Bytes of tensor data (excluding the header).
    pub data_bytes: u64,
    /// Size of the whole file.
    pub file_bytes: u64,
    /// Total number of elements.
    pub elements: u64,
    /// Tensor count per dtype name ("F32", "F16", …).
    pub per_dtype: BTreeMap<String, usize>,
    /// Whether all Future Feature Predictor keys of the key table are present.
    pub future_predictor: bool,
    /// How many Future Feature Predictor keys are present.
    pub future_predictor_keys: usize,
    /// How many keys of the `Unused` group are present.
    pub unused_keys: usize,
    /// How many `num_batches_tracked` keys are present.
    pub num_batches_tracked_keys: usize,
    /// The safetensors `__metadata__` entries.
    pub metadata: BTreeMap<String, String>,
}

impl fmt::Display for WeightsSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "weights: {}", self.path.display())?;
        writeln!(
            f,
            "  tensors: {} ({} elements, {} data bytes, file {} bytes)",
            self.tensors, self.elements, self.data_bytes, self.file_bytes
        )?;
        let dt: Vec<String> = self.per_dtype.iter().map(|(k, v)| format!("{k}: {v}")).collect();
        writeln!(f, "  dtypes: {}", dt.join(", "))?;
        writeln!(
            f,
            "  future feature predictor: {} ({} keys)",
            if self.future_predictor { "present" } else { "absent" },
            self.future_predictor_keys
        )?;
        writeln!(
            f,
            "  unused keys present: {}, num_batches_tracked present: {}",
            self.unused_keys, self.num_batches_tracked_keys
        )?;
        for (k, v) in &self.metadata {
            writeln!(f, "  metadata {k}: {v}")?;
        }
        Ok(())
    }
}

#[derive(Debug, Clone)]
struct Entry {
    name: String,
    dtype: Dtype,
    shape: Vec<usize>,
    /// Absolute byte range in the file.
    start: usize,
    end: usize,
    group: Option<KeyGroup>,
}

/// The bytes of a weights file: memory-mapped from disk, or owned (for [`Weights::from_bytes`]).
enum FileBytes {
    Mapped(Mmap),
    Owned(Vec<u8>),
}

impl std::ops::Deref for FileBytes {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            FileBytes::Mapped(m) => m,
            FileBytes::Owned(v) => v,
        }
    }
}

/// A validated weights file (memory-mapped when opened from disk).
pub struct Weights {
    path: PathBuf,
    bytes: FileBytes,
    /// Tensors in file (offset) order.
    entries: Vec<Entry>,
    index: HashMap<String, usize>,
    metadata: BTreeMap<String, String>,
    ffp_total: usize,
}

impl fmt::Debug for Weights {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Weights").field("path", &self.path).field("tensors", &self.entries.len()).finish()
    }
}

impl Weights {
    /// Open and validate `path` against `key_table` (normally
    /// [`crate::model::keys::model_keys`]). See the module docs for the rules.
    pub fn open(path: &Path, key_table: &[KeySpec], opts: &LoadOptions) -> Result<Weights, WeightsError> {
        let mut w = Self::open_container(path)?;
        w.check_against(key_table, opts)?;
        Ok(w)
    }

    /// Open and validate only the container (header, offsets, sizes), with no key table, dtype
    /// or value checks. For tools that inspect arbitrary safetensors files.
    pub fn open_unchecked(path: &Path) -> Result<Weights, WeightsError> {
        Self::open_container(path)
    }

    /// [`Weights::open`] on the bytes of a file already in memory; `label` stands for the file
    /// name in error messages. Same checks, same errors.
    pub fn from_bytes(
        label: &Path,
        bytes: Vec<u8>,
        key_table: &[KeySpec],
        opts: &LoadOptions,
    ) -> Result<Weights, WeightsError> {
        let mut w = Self::from_container_bytes(label, FileBytes::Owned(bytes))?;
        w.check_against(key_table, opts)?;
        Ok(w)
    }

    /// [`Weights::open_unchecked`] on bytes in memory (container checks only).
    pub fn from_bytes_unchecked(label: &Path, bytes: Vec<u8>) -> Result<Weights, WeightsError> {
        Self::from_container_bytes(label, FileBytes::Owned(bytes))
    }

    /// The file this was loaded from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    /// Tensor names in file order.
    pub fn names(&self) -> impl Iterator<Item = &str> + '_ {
        self.entries.iter().map(|e| e.name.as_str())
    }

    /// The safetensors `__metadata__` entries.
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    /// One tensor.
    pub fn get(&self, name: &str) -> Result<WeightView<'_>, WeightsError> {
        let &i = self
            .index
            .get(name)
            .ok_or_else(|| WeightsError::NotFound { path: self.path.clone(), key: name.to_string() })?;
        Ok(self.view(&self.entries[i]))
    }

    /// Shortcut for `get(name)?.to_f32()`.
    pub fn get_f32(&self, name: &str) -> Result<Cow<'_, [f32]>, WeightsError> {
        Ok(self.get(name)?.to_f32())
    }

    fn view<'a>(&'a self, e: &'a Entry) -> WeightView<'a> {
        WeightView {
            name: &e.name,
            shape: &e.shape,
            dtype: e.dtype,
            data: self.bytes.get(e.start..e.end).unwrap_or(&[]),
        }
    }

    /// Counts and sizes, for `ssr-gpu info --weights`.
    pub fn summary(&self) -> WeightsSummary {
        let mut per_dtype = BTreeMap::new();
        let mut elements = 0u64;
        let mut data_bytes = 0u64;
        let (mut ffp, mut unused, mut nbt) = (0, 0, 0);
        for e in &self.entries {
            *per_dtype.entry(e.dtype.to_string()).or_insert(0) += 1;
            elements += e.shape.iter().product::<usize>() as u64;
            data_bytes += (e.end - e.start) as u64;
            match e.group {
                Some(KeyGroup::FuturePredictor) => ffp += 1,
                Some(KeyGroup::Unused) => unused += 1,
                Some(KeyGroup::NumBatchesTracked) => nbt += 1,
                _ => {}
            }
        }
        WeightsSummary {
            path: self.path.clone(),
            tensors: self.entries.len(),
            data_bytes,
            file_bytes: self.bytes.len() as u64,
            elements,
            per_dtype,
            future_predictor: self.ffp_total > 0 && ffp == self.ffp_total,
            future_predictor_keys: ffp,
            unused_keys: unused,
            num_batches_tracked_keys: nbt,
            metadata: self.metadata.clone(),
        }
    }

    // -----------------------------------------------------------------------------------------

    fn open_container(path: &Path) -> Result<Weights, WeightsError> {
        let p = || path.to_path_buf();
        let io = |source| WeightsError::Io { path: p(), source };
        let file = File::open(path).map_err(io)?;
        let file_len = file.metadata().map_err(io)?.len();
        if file_len < 8 {
            return Err(WeightsError::Truncated {
                path: p(),
                detail: format!("the file is {file_len} bytes long, shorter than the 8-byte header-length field"),
            });
        }
        // SAFETY: the map is read-only; as with any memory map, the file must not be modified
        // by another process while it is open (weights files are written by rename, never in place).
        let mmap = unsafe { Mmap::map(&file) }.map_err(io)?;
        if mmap.len() < 8 {
            return Err(WeightsError::Truncated {
                path: p(),
                detail: format!("the file shrank to {} bytes while being opened", mmap.len()),
            });
        }
        Self::from_container_bytes(path, FileBytes::Mapped(mmap))
    }

    /// The container checks of [`Weights::open_unchecked`] on the file's bytes.
    fn from_container_bytes(path: &Path, bytes: FileBytes) -> Result<Weights, WeightsError> {
        let p = || path.to_path_buf();
        let buf: &[u8] = &bytes;
        let file_len = buf.len() as u64;
        if file_len < 8 {
            return Err(WeightsError::Truncated {
                path: p(),
                detail: format!("the file is {file_len} bytes long, shorter than the 8-byte header-length field"),
            });
        }

        // --- header length ---
        let mut nb = [0u8; 8];
        nb.copy_from_slice(&buf[..8]);
        let n = u64::from_le_bytes(nb);
        let available = file_len - 8;
        if n > available {
            // A real file cut inside its header ends in the middle of a JSON object; anything else
            // means the length field itself is wrong.
            let rest = &buf[8..];
            if n <= MAX_HEADER_SIZE && is_cut_json_object(rest) {
                return Err(WeightsError::Truncated {
                    path: p(),
                    detail: format!(
                        "the file ends inside the header: the header-length field says {n} bytes \
                         but only {available} bytes follow it"
                    ),
                });
            }
            return Err(WeightsError::HeaderLength { path: p(), declared: n, available, file_len });
        }
        if n > MAX_HEADER_SIZE {
            return Err(WeightsError::HeaderTooLarge { path: p(), declared: n });
        }
        let n = n as usize; // <= 100 MB
        let header_end = 8 + n;
        let header_bytes = &buf[8..header_end];

        // --- header JSON, duplicates ---
        let text = std::str::from_utf8(header_bytes).map_err(|e| WeightsError::CorruptHeader {
            path: p(),
            detail: format!("the header is not valid UTF-8 ({e})"),
        })?;
        let raw = parse_header(text).map_err(|detail| WeightsError::CorruptHeader { path: p(), detail })?;
        let mut seen = HashSet::new();
        let mut dups: Vec<String> = Vec::new();
        for (k, _) in &raw {
            if !seen.insert(k.as_str()) && !dups.contains(k) {
                dups.push(k.clone());
            }
        }
        if !dups.is_empty() {
            return Err(WeightsError::DuplicateKey { path: p(), keys: dups });
        }

        // --- entries ---
        let mut metadata = BTreeMap::new();
        let mut infos: Vec<RawInfo> = Vec::with_capacity(raw.len());
        for (k, v) in raw {
            if k == "__metadata__" {
                metadata = parse_metadata(&v).map_err(|detail| WeightsError::CorruptHeader {
                    path: p(),
                    detail: format!("`__metadata__`: {detail}"),
                })?;
                continue;
            }
            let info = parse_info(&k, &v).map_err(|detail| WeightsError::CorruptHeader {
                path: p(),
                detail: format!("entry `{k}`: {detail}"),
            })?;
            infos.push(info);
        }

        // Unknown dtype strings cannot be sized; they are fatal (the layout cannot be verified).
        let unknown: Vec<WeightsError> = infos
            .iter()
            .filter(|i| i.dtype.is_none())
            .map(|i| WeightsError::BadDtype { path: p(), key: i.name.clone(), dtype: i.dtype_str.clone() })
            .collect();
        if !unknown.is_empty() {
            return Err(combine(path, unknown));
        }

        // --- layout: contiguous from 0, sizes exact, ends at end of file ---
        infos.sort_by(|a, b| (a.start, a.end, &a.name).cmp(&(b.start, b.end, &b.name)));
        let mut expected_start = 0u64;
        let mut prev: Option<&str> = None;
        for info in &infos {
            let layout = |detail: String| WeightsError::DataLayout { path: p(), key: info.name.clone(), detail };
            if info.end < info.start {
                return Err(layout(format!("data_offsets [{}, {}] end before they start", info.start, info.end)));
            }
            if info.start < expected_start {
                return Err(layout(format!(
                    "data_offsets [{}, {}] overlap the previous tensor `{}`, which ends at {}",
                    info.start,
                    info.end,
                    prev.unwrap_or("?"),
                    expected_start
                )));
            }
            if info.start > expected_start {
                return Err(layout(format!(
                    "data_offsets [{}, {}] leave a gap of {} bytes after {}",
                    info.start,
                    info.end,
                    info.start - expected_start,
                    prev.map(|s| format!("tensor `{s}`")).unwrap_or_else(|| "the header".into())
                )));
            }
            let dtype = info.dtype.unwrap_or(Dtype::U8);
            let need = info
                .shape
                .iter()
                .try_fold(1u64, |acc, &d| acc.checked_mul(d as u64))
                .and_then(|ne| ne.checked_mul(dtype.bitsize() as u64))
                .filter(|bits| bits % 8 == 0)
                .map(|bits| bits / 8);
            let have = info.end - info.start;
            if need != Some(have) {
                return Err(layout(format!(
                    "data_offsets [{}, {}] span {} bytes but shape {} of {} needs {}",
                    info.start,
                    info.end,
                    have,
                    fmt_shape(&info.shape),
                    dtype,
                    need.map(|b| b.to_string()).unwrap_or_else(|| "an impossible size".into())
                )));
            }
            expected_start = info.end;
            prev = Some(&info.name);
        }
        let data_len = expected_start;
        let data_available = available - n as u64;
        if data_len > data_available {
            let key = infos.iter().find(|i| i.end > data_available).map(|i| i.name.clone()).unwrap_or_default();
            return Err(WeightsError::Truncated {
                path: p(),
                detail: format!(
                    "the header describes {data_len} bytes of tensor data but the file holds only \
                     {data_available} after the header (file size {file_len}, expected {}); \
                     the data of tensor `{key}` is cut off",
                    // u128: the offsets may add up to nearly 2^64 (several huge tensors).
                    8 + n as u128 + data_len as u128
                ),
            });
        }
        if data_len < data_available {
            let key = infos.last().map(|i| i.name.clone()).unwrap_or_else(|| "(none)".into());
            return Err(WeightsError::DataLayout {
                path: p(),
                key,
                detail: format!(
                    "the file has {} bytes after the end of the last tensor's data",
                    data_available - data_len
                ),
            });
        }

        // Second opinion from the reference implementation (should agree after the checks above).
        if let Err(e) = safetensors::SafeTensors::read_metadata(buf) {
            return Err(WeightsError::CorruptHeader {
                path: p(),
                detail: format!("rejected by the safetensors crate: {e}"),
            });
        }

        let mut entries = Vec::with_capacity(infos.len());
        let mut index = HashMap::with_capacity(infos.len());
        for info in infos {
            // All offsets are <= file length, which fits in usize (it is mapped).
            let start = header_end + info.start as usize;
            let end = header_end + info.end as usize;
            index.insert(info.name.clone(), entries.len());
            entries.push(Entry {
                name: info.name,
                dtype: info.dtype.unwrap_or(Dtype::U8),
                shape: info.shape,
                start,
                end,
                group: None,
            });
        }
        Ok(Weights { path: path.to_path_buf(), bytes, entries, index, metadata, ffp_total: 0 })
    }

    fn check_against(&mut self, key_table: &[KeySpec], opts: &LoadOptions) -> Result<(), WeightsError> {
        let path = self.path.clone();
        let table: HashMap<&str, &KeySpec> = key_table.iter().map(|k| (k.name.as_str(), k)).collect();
        self.ffp_total = key_table.iter().filter(|k| k.group == KeyGroup::FuturePredictor).count();
        let mut problems: Vec<WeightsError> = Vec::new();
        let mut unexpected = Vec::new();
        let mut to_scan: Vec<usize> = Vec::new();

        for (i, e) in self.entries.iter_mut().enumerate() {
            let Some(spec) = table.get(e.name.as_str()) else {
                unexpected.push(e.name.clone());
                continue;
            };
            e.group = Some(spec.group);
            let nbt = spec.group == KeyGroup::NumBatchesTracked || e.name.ends_with(".num_batches_tracked");
            let float = matches!(e.dtype, Dtype::F32 | Dtype::F16 | Dtype::BF16);
            let dtype_ok = float || (e.dtype == Dtype::I64 && nbt);
            if !dtype_ok {
                problems.push(WeightsError::BadDtype {
                    path: path.clone(),
                    key: e.name.clone(),
                    dtype: e.dtype.to_string(),
                });
            }
            if e.shape != spec.shape {
                problems.push(WeightsError::ShapeMismatch {
                    path: path.clone(),
                    key: e.name.clone(),
                    expected: spec.shape.clone(),
                    found: e.shape.clone(),
                });
            } else if dtype_ok && float && spec.group.is_read(opts.future_predictor) {
                to_scan.push(i);
            }
        }
        let missing: Vec<String> = key_table
            .iter()
            .filter(|k| k.group.is_read(opts.future_predictor) && !self.index.contains_key(&k.name))
            .map(|k| k.name.clone())
            .collect();
        if !missing.is_empty() {
            problems.push(WeightsError::MissingKeys { path: path.clone(), keys: missing });
        }
        if !unexpected.is_empty() {
            problems.push(WeightsError::UnexpectedKeys { path: path.clone(), keys: unexpected });
        }
        for i in to_scan {
            let e = &self.entries[i];
            if let Some((index, value)) = first_non_finite(e.dtype, self.bytes.get(e.start..e.end).unwrap_or(&[])) {
                problems.push(WeightsError::NonFinite { path: path.clone(), key: e.name.clone(), index, value });
            }
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(combine(&path, problems))
        }
    }
}

/// Order in which problems are listed: short, specific ones first, long key lists last.
fn rank(e: &WeightsError) -> u8 {
    match e {
        WeightsError::BadDtype { .. } => 0,
        WeightsError::ShapeMismatch { .. } => 1,
        WeightsError::NonFinite { .. } => 2,
        WeightsError::UnexpectedKeys { .. } => 3,
        WeightsError::MissingKeys { .. } => 4,
        _ => 5,
    }
}

/// "2 shape mismatches, 1 bad dtype, 412 missing keys".
fn breakdown(problems: &[WeightsError]) -> String {
    let mut counts = [0usize; 6];
    for p in problems {
        counts[rank(p) as usize] += p.lines().len();
    }
    const NAMES: [(&str, &str); 6] = [
        ("bad dtype", "bad dtypes"),
        ("shape mismatch", "shape mismatches"),
        ("non-finite tensor", "non-finite tensors"),
        ("unexpected key", "unexpected keys"),
        ("missing key", "missing keys"),
        ("other problem", "other problems"),
    ];
    counts
        .iter()
        .zip(NAMES)
        .filter(|(&c, _)| c > 0)
        .map(|(&c, (one, many))| format!("{c} {}", if c == 1 { one } else { many }))
        .collect::<Vec<_>>()
        .join(", ")
}

fn combine(path: &Path, mut problems: Vec<WeightsError>) -> WeightsError {
    problems.sort_by_key(rank); // stable: file / table order within a kind
    if problems.len() == 1 {
        problems.pop().expect("one element")
    } else {
        WeightsError::Multiple { path: path.to_path_buf(), problems }
    }
}

/// First NaN/Inf in little-endian float data: (flat index, "NaN" / "inf" / "-inf").
fn first_non_finite(dtype: Dtype, data: &[u8]) -> Option<(usize, String)> {
    let describe = |nan: bool, neg: bool| {
        if nan {
            "NaN".to_string()
        } else if neg {
            "-inf".to_string()
        } else {
            "inf".to_string()
        }
    };
    match dtype {
        Dtype::F32 => data.chunks_exact(4).enumerate().find_map(|(i, c)| {
            let b = u32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            ((b & 0x7f80_0000) == 0x7f80_0000).then(|| (i, describe(b & 0x007f_ffff != 0, b >> 31 == 1)))
        }),
        Dtype::F16 => data.chunks_exact(2).enumerate().find_map(|(i, c)| {
            let b = u16::from_le_bytes([c[0], c[1]]);
            ((b & 0x7c00) == 0x7c00).then(|| (i, describe(b & 0x03ff != 0, b >> 15 == 1)))
        }),
        Dtype::BF16 => data.chunks_exact(2).enumerate().find_map(|(i, c)| {
            let b = u16::from_le_bytes([c[0], c[1]]);
            ((b & 0x7f80) == 0x7f80).then(|| (i, describe(b & 0x007f != 0, b >> 15 == 1)))
        }),
        _ => None,
    }
}

// ---------------------------------------------------------------------------------------------
// Header parsing
// ---------------------------------------------------------------------------------------------

struct RawInfo {
    name: String,
    dtype_str: String,
    dtype: Option<Dtype>,
    shape: Vec<usize>,
    start: u64,
    end: u64,
}

/// The header object's entries in file order, duplicates kept (serde_json maps keep only the last).
struct RawHeader(Vec<(String, Value)>);

impl<'de> Deserialize<'de> for RawHeader {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = RawHeader;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a JSON object mapping tensor names to {dtype, shape, data_offsets}")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<RawHeader, A::Error> {
                let mut entries = Vec::new();
                while let Some(k) = map.next_key::<String>()? {
                    let v: Value = map.next_value()?;
                    entries.push((k, v));
                }
                Ok(RawHeader(entries))
            }
        }
        d.deserialize_map(V)
    }
}

fn parse_header(text: &str) -> Result<Vec<(String, Value)>, String> {
    let mut de = serde_json::Deserializer::from_str(text);
    let raw = RawHeader::deserialize(&mut de).map_err(|e| format!("the header is not a valid JSON object: {e}"))?;
    de.end().map_err(|e| format!("unexpected bytes after the header's JSON object: {e}"))?;
    Ok(raw.0)
}

/// Whether `rest` (the bytes after the length field) looks like a JSON object cut short.
fn is_cut_json_object(rest: &[u8]) -> bool {
    let rest = &rest[..rest.len().min(MAX_HEADER_SIZE as usize)];
    let text = match std::str::from_utf8(rest) {
        Ok(t) => t,
        Err(e) => match std::str::from_utf8(&rest[..e.valid_up_to()]) {
            // Cut inside a multi-byte character at the very end: still a cut header.
            Ok(t) if rest.len() - e.valid_up_to() < 4 && e.error_len().is_none() => t,
            _ => return false,
        },
    };
    if !text.trim_start().starts_with('{') {
        return false;
    }
    let mut de = serde_json::Deserializer::from_str(text);
    match RawHeader::deserialize(&mut de) {
        Err(e) => e.is_eof(),
        // A complete object followed only by (padding) whitespace up to the end of the file: cut
        // inside the padding. Followed by anything else: the length field is wrong.
        Ok(_) => de.end().is_ok(),
    }
}

fn parse_metadata(v: &Value) -> Result<BTreeMap<String, String>, String> {
    if v.is_null() {
        return Ok(BTreeMap::new());
    }
    let obj = v.as_object().ok_or("must be a JSON object of strings")?;
    obj.iter()
        .map(|(k, v)| match v {
            Value::String(s) => Ok((k.clone(), s.clone())),
            other => Err(format!("value of `{k}` must be a string, found {other}")),
        })
        .collect()
}

fn parse_info(name: &str, v: &Value) -> Result<RawInfo, String> {
    let obj = v.as_object().ok_or("must be an object {dtype, shape, data_offsets}")?;
    let dtype_str = match obj.get("dtype") {
        Some(Value::String(s)) => s.clone(),
        Some(other) => return Err(format!("`dtype` must be a string, found {other}")),
        None => return Err("no `dtype`".into()),
    };
    let dtype = safetensors_dtype(&dtype_str);
    let shape = match obj.get("shape") {
        Some(Value::Array(a)) => a
            .iter()
            .map(|d| {
                d.as_u64()
                    .and_then(|d| usize::try_from(d).ok())
                    .ok_or_else(|| format!("`shape` entries must be non-negative integers, found {d}"))
            })
            .collect::<Result<Vec<usize>, String>>()?,
        Some(other) => return Err(format!("`shape` must be an array, found {other}")),
        None => return Err("no `shape`".into()),
    };
    let (start, end) = match obj.get("data_offsets") {
        Some(Value::Array(a)) if a.len() == 2 => match (a[0].as_u64(), a[1].as_u64()) {
            (Some(s), Some(e)) => (s, e),
            _ => {
                return Err(format!(
                    "`data_offsets` must be two non-negative integers, found {}",
                    Value::Array(a.clone())
                ))
            }
        },
        Some(other) => return Err(format!("`data_offsets` must be [begin, end], found {other}")),
        None => return Err("no `data_offsets`".into()),
    };
    Ok(RawInfo { name: name.to_string(), dtype_str, dtype, shape, start, end })
}

// ---------------------------------------------------------------------------------------------
// Writing
// ---------------------------------------------------------------------------------------------

/// Write a safetensors file: `(name, shape, dtype, little-endian bytes)` per tensor, plus optional
/// `__metadata__`. Written to a temporary file in the same directory and renamed into place, so
/// `path` is never left half-written.
pub fn write_safetensors(
    path: &Path,
    tensors: &[(&str, &[usize], Dtype, &[u8])],
    metadata: Option<HashMap<String, String>>,
) -> Result<(), WeightsError> {
    let werr = |detail: String| WeightsError::Write { path: path.to_path_buf(), detail };
    let mut seen = HashSet::new();
    let mut views = Vec::with_capacity(tensors.len());
    for &(name, shape, dtype, data) in tensors {
        if !seen.insert(name) {
            return Err(werr(format!("tensor `{name}` is given twice")));
        }
        let view = safetensors::tensor::TensorView::new(dtype, shape.to_vec(), data)
            .map_err(|e| werr(format!("tensor `{name}` ({dtype} {}): {e}", fmt_shape(shape))))?;
        views.push((name, view));
    }
    crate::io::atomic::write_atomic_with(
        path,
        |tmp| safetensors::serialize_to_file(views, metadata, tmp).map_err(|e| werr(format!("{e}"))),
        |e| werr(format!("{e}")),
    )
}

/// f32 values as little-endian F32 bytes.
pub fn encode_f32(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// f32 values as little-endian F16 bytes (round to nearest even).
pub fn encode_f16(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|&v| half::f16::from_f32(v).to_le_bytes()).collect()
}

/// f32 values as little-endian BF16 bytes (round to nearest even).
pub fn encode_bf16(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|&v| half::bf16::from_f32(v).to_le_bytes()).collect()
}

/// i64 values as little-endian I64 bytes.
pub fn encode_i64(values: &[i64]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_visitor_keeps_duplicates() {
        let h = parse_header(r#"{"a": 1, "b": {"x": 2}, "a": 3}  "#).unwrap();
        let names: Vec<&str> = h.iter().map(|(k, _)| k.as_str()).collect();
        assert_eq!(names, ["a", "b", "a"]);
        assert!(parse_header("[1, 2]").is_err());
        assert!(parse_header("{} x").is_err());
        assert!(parse_header("{\"a\": ").is_err());
    }

    #[test]
    fn cut_json_is_detected() {
        assert!(is_cut_json_object(br#"{"a": {"dtype": "F3"#));
        assert!(is_cut_json_object(b"  {"));
        assert!(is_cut_json_object(b"{\"a\": 1}   "));
        assert!(!is_cut_json_object(b"{}        rest of file"));
        assert!(!is_cut_json_object(b"\x00\x01garbage"));
        assert!(!is_cut_json_object(b""));
    }

    #[test]
    fn non_finite_scan() {
        assert_eq!(first_non_finite(Dtype::F32, &encode_f32(&[1.0, 2.0, f32::NAN])), Some((2, "NaN".into())));
        assert_eq!(first_non_finite(Dtype::F32, &encode_f32(&[f32::NEG_INFINITY])), Some((0, "-inf".into())));
        assert_eq!(first_non_finite(Dtype::F32, &encode_f32(&[f32::MAX, -0.0, 1e-42])), None);
        assert_eq!(first_non_finite(Dtype::F16, &encode_f16(&[0.0, f32::INFINITY])), Some((1, "inf".into())));
        assert_eq!(first_non_finite(Dtype::F16, &encode_f16(&[65504.0])), None);
        assert_eq!(first_non_finite(Dtype::BF16, &encode_bf16(&[3.0, 4.0, f32::NAN])), Some((2, "NaN".into())));
        assert_eq!(first_non_finite(Dtype::BF16, &encode_bf16(&[3.0e38])), None);
    }

    #[test]
    fn conversions() {
        let vals = [0.5f32, -2.25, 3.0];
        let bytes = encode_bf16(&vals);
        let v = WeightView { name: "x", shape: &[3], dtype: Dtype::BF16, data: &bytes };
        assert_eq!(&*v.to_f32(), &vals);
        let bytes = encode_f16(&vals);
        // Unaligned F16 path.
        let mut shifted = vec![0u8];
        shifted.extend_from_slice(&bytes);
        let v = WeightView { name: "x", shape: &[3], dtype: Dtype::F16, data: &shifted[1..] };
        assert_eq!(&*v.to_f32(), &vals);
        let bytes = encode_i64(&[7, -3]);
        let v = WeightView { name: "x", shape: &[2], dtype: Dtype::I64, data: &bytes };
        assert_eq!(&*v.to_f32(), &[7.0, -3.0]);
    }

    #[test]
    fn message_caps_lines() {
        let keys: Vec<String> = (0..30).map(|i| format!("k{i}")).collect();
        let e = WeightsError::MissingKeys { path: "w.safetensors".into(), keys };
        let s = e.to_string();
        assert!(s.contains("30 required key(s) missing"), "{s}");
        assert!(s.contains("missing key `k19`"), "{s}");
        assert!(!s.contains("`k20`"), "{s}");
        assert!(s.contains("and 10 more"), "{s}");
    }
}
