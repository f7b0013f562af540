//! Atomic output files. Every file the engine writes (output bundles, JSON, JSON lines, PNGs, eval
//! metrics, bench reports, the pipeline cache) goes to a temporary name in the target's directory
//! and is renamed into place only when complete, so a failed or killed run never leaves half a
//! file under the real name; on error (or drop without [`AtomicFile::commit`]) the temporary is
//! removed. Same directory, because a rename is only atomic within one file system.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// The temporary name for `path`: hidden, in the same directory, unique per process and call (two
/// threads writing the same target never share a temporary).
pub fn temp_path(path: &Path) -> io::Result<PathBuf> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, format!("{} has no file name", path.display())))?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    Ok(dir.join(format!(".{}.{}.{n}.tmp", name.to_string_lossy(), std::process::id())))
}

/// A file being written under a temporary name; [`commit`](Self::commit) renames it to its target.
pub struct AtomicFile {
    target: PathBuf,
    tmp: PathBuf,
    file: Option<BufWriter<File>>,
}

impl AtomicFile {
    pub fn create(target: &Path) -> io::Result<Self> {
        let tmp = temp_path(target)?;
        let file = File::create(&tmp)?;
        Ok(Self { target: target.to_path_buf(), tmp, file: Some(BufWriter::new(file)) })
    }

    /// Flush, sync and rename into place. On failure the temporary is removed.
    pub fn commit(mut self) -> io::Result<()> {
        let Some(w) = self.file.take() else {
            return Err(io::Error::other("atomic file already committed"));
        };
        let res = w
            .into_inner()
            .map_err(|e| e.into_error())
            .and_then(|f| f.sync_all())
            .and_then(|()| std::fs::rename(&self.tmp, &self.target));
        if res.is_err() {
            let _ = std::fs::remove_file(&self.tmp);
        }
        res
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        match &mut self.file {
            Some(f) => f.write(buf),
            None => Err(io::Error::other("atomic file already committed")),
        }
    }
    fn flush(&mut self) -> io::Result<()> {
        match &mut self.file {
            Some(f) => f.flush(),
            None => Ok(()),
        }
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        // Not committed: the run failed part-way, so the target must stay untouched.
        if self.file.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Write `bytes` to `path` atomically (the target is either the complete new file or untouched).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let mut f = AtomicFile::create(path)?;
    f.write_all(bytes)?;
    f.commit()
}

/// For writers that insist on a path (e.g. `safetensors::serialize_to_file`): `write` creates the
/// file at a temporary path, which is then renamed to `path`; on any error the temporary is
/// removed. `io_err` turns the rename's I/O error into the writer's error type.
pub fn write_atomic_with<E>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
    io_err: impl FnOnce(io::Error) -> E,
) -> Result<(), E> {
    let tmp = match temp_path(path) {
        Ok(t) => t,
        Err(e) => return Err(io_err(e)),
    };
    let res = write(&tmp).and_then(|()| std::fs::rename(&tmp, path).map_err(io_err));
    if res.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    res
}
