//! Atomic output files. Every file the engine writes (output bundles, JSON, JSON lines, PNGs, eval
//! metrics, bench reports, the pipeline cache) goes to a temporary name in the target's directory
//! and is renamed into place only when complete, so a failed or killed run never leaves half a
//! file under the real name; on error (or drop without [`AtomicFile::commit`]) the temporary is
//! removed. Same directory, because a rename is only atomic within one file system.
//!
//! The temporary is synced (`fsync`) before the rename and the directory after it, so that after a
//! crash or power loss the target is the complete new file or the old one, never an empty or
//! partial file under the real name (a rename alone orders nothing on disk). The cost is measured
//! in docs/reliability.md.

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
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    Ok(dir_of(path).join(format!(".{}.{}.{n}.tmp", name.to_string_lossy(), std::process::id())))
}

/// The directory `path` is in (`.` for a bare file name).
fn dir_of(path: &Path) -> &Path {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    }
}

/// Rename the (synced) temporary onto the target, then sync the directory so the rename itself is
/// on disk. Where a directory cannot be opened for syncing (not Unix), the rename is all there is.
fn rename_durably(tmp: &Path, target: &Path) -> io::Result<()> {
    std::fs::rename(tmp, target)?;
    #[cfg(unix)]
    File::open(dir_of(target))?.sync_all()?;
    Ok(())
}

/// A file being written under a temporary name; [`commit`](Self::commit) renames it to its target.
pub struct AtomicFile {
    target: PathBuf,
    tmp: PathBuf,
    file: Option<BufWriter<File>>,
    /// A write or flush failed: part of the data may be missing, so the file is never committed.
    failed: bool,
}

impl AtomicFile {
    pub fn create(target: &Path) -> io::Result<Self> {
        let tmp = temp_path(target)?;
        let file = File::create(&tmp)?;
        Ok(Self { target: target.to_path_buf(), tmp, file: Some(BufWriter::new(file)), failed: false })
    }

    /// Flush, sync and rename into place. On failure, or after any failed write (even one the
    /// caller ignored), the temporary is removed and the target left as it was.
    pub fn commit(mut self) -> io::Result<()> {
        let Some(w) = self.file.take() else {
            return Err(io::Error::other("atomic file already committed"));
        };
        if self.failed {
            drop(w);
            let _ = std::fs::remove_file(&self.tmp);
            return Err(io::Error::other(format!("{}: an earlier write failed, not committed", self.target.display())));
        }
        let res = w
            .into_inner()
            .map_err(|e| e.into_error())
            .and_then(|f| f.sync_all())
            .and_then(|()| rename_durably(&self.tmp, &self.target));
        if res.is_err() {
            let _ = std::fs::remove_file(&self.tmp);
        }
        res
    }

    /// `r`, remembering a failure (other than an interrupted call, which is retried).
    fn note<T>(&mut self, r: io::Result<T>) -> io::Result<T> {
        if r.as_ref().is_err_and(|e| e.kind() != io::ErrorKind::Interrupted) {
            self.failed = true;
        }
        r
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let r = match &mut self.file {
            Some(f) => f.write(buf),
            None => Err(io::Error::other("atomic file already committed")),
        };
        self.note(r)
    }
    fn flush(&mut self) -> io::Result<()> {
        let r = match &mut self.file {
            Some(f) => f.flush(),
            None => Ok(()),
        };
        self.note(r)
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
/// file at a temporary path, which is then synced and renamed to `path`; on any error the
/// temporary is removed. `io_err` turns the sync's or rename's I/O error into the writer's error
/// type.
pub fn write_atomic_with<E>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
    io_err: impl FnOnce(io::Error) -> E,
) -> Result<(), E> {
    let tmp = match temp_path(path) {
        Ok(t) => t,
        Err(e) => return Err(io_err(e)),
    };
    // Opened for writing: Windows syncs only through a handle with write access.
    let sync = || std::fs::OpenOptions::new().write(true).open(&tmp)?.sync_all();
    let res = write(&tmp).and_then(|()| sync().and_then(|()| rename_durably(&tmp, path)).map_err(io_err));
    if res.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    res
}
