//! File-system plumbing for atomic stores: hashing writers, fsync, and the directory swap.
//!
//! A store is built in a hidden temporary directory beside its target (same file system, so the
//! final step is a rename), with `manifest.json` written last. The temporary directory is removed
//! when the writer is dropped without committing, so an error or a panic leaves nothing behind; a
//! `kill -9` can leave a `.NAME.tmp-*` directory, which the next writer for the same target
//! removes.

use std::ffi::CString;
use std::fs::{self, File};
use std::io::{self, Read, Write};
use std::os::unix::ffi::OsStrExt;
use std::path::{Path, PathBuf};

/// A `Write` that hashes and counts everything passing through, so that data files never need a
/// second read to be hashed.
pub struct HashingWriter<W> {
    inner: W,
    hasher: blake3::Hasher,
    bytes: u64,
}

impl<W: Write> HashingWriter<W> {
    /// Wraps `inner`.
    pub fn new(inner: W) -> Self {
        HashingWriter {
            inner,
            hasher: blake3::Hasher::new(),
            bytes: 0,
        }
    }

    /// The inner writer, the hex blake3 and the byte count.
    pub fn finish(self) -> (W, String, u64) {
        (
            self.inner,
            self.hasher.finalize().to_hex().to_string(),
            self.bytes,
        )
    }
}

impl<W: Write> Write for HashingWriter<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

/// blake3 (hex) and size of a file.
pub fn hash_file(path: &Path) -> io::Result<(String, u64)> {
    let mut f = File::open(path)?;
    let mut h = blake3::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut n = 0u64;
    loop {
        let k = f.read(&mut buf)?;
        if k == 0 {
            break;
        }
        h.update(&buf[..k]);
        n += k as u64;
    }
    Ok((h.finalize().to_hex().to_string(), n))
}

/// fsyncs a directory so that renames and creations inside it are durable.
pub fn fsync_dir(path: &Path) -> io::Result<()> {
    File::open(path)?.sync_all()
}

/// Writes `bytes` to `path` and fsyncs it.
pub fn write_synced(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let mut f = File::create(path)?;
    f.write_all(bytes)?;
    f.sync_all()
}

/// A temporary directory beside a target path, removed on drop unless [`TempDir::keep`] is called.
pub struct TempDir {
    path: PathBuf,
    armed: bool,
}

impl TempDir {
    /// Creates `.NAME.tmp-PID-NANOS` in the target's parent, after removing stale temporary
    /// directories left for the same target by killed writers.
    pub fn beside(target: &Path) -> io::Result<TempDir> {
        let parent = parent_of(target);
        fs::create_dir_all(&parent)?;
        let name = target
            .file_name()
            .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "target has no file name"))?
            .to_string_lossy()
            .into_owned();
        let prefix = format!(".{name}.tmp-");
        if let Ok(rd) = fs::read_dir(&parent) {
            for e in rd.flatten() {
                let n = e.file_name().to_string_lossy().into_owned();
                if let Some(rest) = n.strip_prefix(&prefix) {
                    let pid: Option<i32> = rest.split('-').next().and_then(|p| p.parse().ok());
                    if pid.is_some_and(|p| !process_alive(p)) {
                        let _ = fs::remove_dir_all(e.path());
                    }
                }
            }
        }
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let path = parent.join(format!("{prefix}{}-{nanos}", std::process::id()));
        fs::create_dir(&path)?;
        Ok(TempDir { path, armed: true })
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Disarms the guard: the directory is no longer removed on drop.
    pub fn keep(mut self) -> PathBuf {
        self.armed = false;
        self.path.clone()
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if self.armed {
            let _ = fs::remove_dir_all(&self.path);
        }
    }
}

fn process_alive(pid: i32) -> bool {
    // SAFETY: kill with signal 0 only checks for existence and permission.
    unsafe { libc::kill(pid, 0) == 0 || *libc::__errno_location() == libc::EPERM }
}

/// Recreates the tree `src` at `dst` with hard links to its files (copies where linking fails,
/// e.g. across file systems). Used to carry a store's embedding caches into its replacement.
pub fn link_tree(src: &Path, dst: &Path) -> io::Result<()> {
    fs::create_dir_all(dst)?;
    for e in fs::read_dir(src)? {
        let e = e?;
        let (from, to) = (e.path(), dst.join(e.file_name()));
        if e.file_type()?.is_dir() {
            link_tree(&from, &to)?;
        } else if fs::hard_link(&from, &to).is_err() {
            fs::copy(&from, &to)?;
        }
    }
    Ok(())
}

/// The parent directory of `p` (`.` for a bare name).
pub fn parent_of(p: &Path) -> PathBuf {
    match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Moves the finished directory `src` to `dst`.
///
/// If `dst` does not exist this is one `rename`. If it does, the two are exchanged atomically
/// with `renameat2(RENAME_EXCHANGE)` and the old tree (now at `src`) is removed, so a reader sees
/// either the old store or the new one, never a mix. File systems without `RENAME_EXCHANGE` fall
/// back to rename-aside-then-rename, which has a short window where `dst` is missing.
pub fn swap_into_place(src: &Path, dst: &Path) -> io::Result<()> {
    if !dst.exists() {
        fs::rename(src, dst)?;
    } else {
        let a = CString::new(src.as_os_str().as_bytes())?;
        let b = CString::new(dst.as_os_str().as_bytes())?;
        // SAFETY: both are valid NUL-terminated paths; the syscall only reads them.
        let rc = unsafe {
            libc::renameat2(
                libc::AT_FDCWD,
                a.as_ptr(),
                libc::AT_FDCWD,
                b.as_ptr(),
                libc::RENAME_EXCHANGE,
            )
        };
        if rc == 0 {
            fs::remove_dir_all(src)?;
        } else {
            let err = io::Error::last_os_error();
            if !matches!(err.raw_os_error(), Some(libc::EINVAL) | Some(libc::ENOSYS)) {
                return Err(err);
            }
            let aside = src.with_extension("old");
            fs::rename(dst, &aside)?;
            fs::rename(src, dst)?;
            fs::remove_dir_all(&aside)?;
        }
    }
    fsync_dir(&parent_of(dst))
}
