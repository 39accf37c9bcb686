//! File-system plumbing for atomic stores: hashing writers, fsync, and the directory swap.
//!
//! A store is built in a hidden temporary directory beside its target (same file system, so the
//! final step is a rename), with `manifest.json` written last. The temporary directory is removed
//! when the writer is dropped without committing, so an error or a panic leaves nothing behind; a
//! `kill -9` can leave a `.NAME.tmp-*` directory, which the next writer for the same target
//! removes.
//!
//! Writers of one target exclude each other through [`PathLock`] (`flock` on `.NAME.lock` beside
//! it, released by the kernel when the process dies), and the final move never replaces what it
//! did not read: [`rename_noreplace`] for a new target, and for a replacement the caller checks
//! the target against what it saw at the start (compare-and-swap) before [`swap_into_place`].

use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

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

/// blake3 (hex) and size of a file, read in 4 MiB blocks each hashed on the rayon pool (several
/// GB/s), which is what makes checking every frame part on first read affordable. Not memory
/// mapped: mapped file pages count as the process's resident memory, and hashing a 1 GiB input
/// that way put an ingest at 1.3 GiB peak RSS.
pub fn hash_file(path: &Path) -> io::Result<(String, u64)> {
    use std::io::Read;
    let mut f = File::open(path)?;
    let mut h = blake3::Hasher::new();
    let mut buf = vec![0u8; 4 << 20];
    let mut n = 0u64;
    loop {
        let mut filled = 0;
        while filled < buf.len() {
            let k = f.read(&mut buf[filled..])?;
            if k == 0 {
                break;
            }
            filled += k;
        }
        if filled == 0 {
            break;
        }
        h.update_rayon(&buf[..filled]);
        n += filled as u64;
    }
    Ok((h.finalize().to_hex().to_string(), n))
}

/// The bytes of the regular file `path` (a symbolic link is followed), at most `limit` of them.
///
/// Inputs name files (a zarr chunk, an `info.json`, a mapping file); one that is a FIFO, a
/// device (`/dev/zero`) or a socket would make `fs::read` block forever or grow without bound,
/// so anything but a regular file is refused by name (`InvalidInput`), and the read stops at the
/// size the file had when it was opened: a file that grows while it is read cannot make it
/// allocate more. A file larger than `limit` is refused too (`InvalidData`).
pub fn read_regular(path: &Path, limit: u64) -> io::Result<Vec<u8>> {
    use std::io::Read;
    // Looked at before opening (opening a FIFO blocks until someone writes to it) and again on
    // the opened file (the path may have been replaced in between).
    regular(&fs::metadata(path)?)?;
    let f = fs::File::open(path)?;
    let meta = f.metadata()?;
    regular(&meta)?;
    let len = meta.len();
    if len > limit {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            format!("{len} bytes, more than the {limit} this file may have"),
        ));
    }
    let mut out = Vec::with_capacity(len as usize);
    f.take(len).read_to_end(&mut out)?;
    Ok(out)
}

/// [`read_regular`] as UTF-8 text.
pub fn read_regular_text(path: &Path, limit: u64) -> io::Result<String> {
    String::from_utf8(read_regular(path, limit)?)
        .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, format!("not UTF-8 text ({e})")))
}

/// `InvalidInput` naming what `m` is, unless it is a regular file.
fn regular(m: &fs::Metadata) -> io::Result<()> {
    if m.is_file() {
        return Ok(());
    }
    Err(io::Error::new(
        io::ErrorKind::InvalidInput,
        format!("not a regular file ({}); refusing to read it", file_kind(m)),
    ))
}

/// Refuses an input path that exists but is no regular file or directory (a FIFO, a device, a
/// socket), naming what it is: reading one would block or never end.
pub fn check_input_kind(path: &Path) -> io::Result<()> {
    match fs::metadata(path) {
        Ok(m) if !(m.is_file() || m.is_dir()) => Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!(
                "not a regular file or directory ({}); refusing to read it",
                file_kind(&m)
            ),
        )),
        _ => Ok(()),
    }
}

/// What kind of file `m` describes, in words.
fn file_kind(m: &fs::Metadata) -> &'static str {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        let t = m.file_type();
        if t.is_fifo() {
            return "a FIFO";
        }
        if t.is_char_device() {
            return "a character device";
        }
        if t.is_block_device() {
            return "a block device";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    if m.is_dir() {
        "a directory"
    } else {
        "a special file"
    }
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

pub(crate) fn process_alive(pid: i32) -> bool {
    // SAFETY: kill with signal 0 only checks for existence and permission.
    let rc = unsafe { libc::kill(pid, 0) };
    rc == 0 || io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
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
/// (`renameat2(RENAME_EXCHANGE)` on Linux, `renamex_np(RENAME_SWAP)` on macOS) and the old tree
/// (now at `src`) is removed, so a reader sees either the old store or the new one, never a mix.
/// File systems (and platforms) without an atomic exchange fall back to rename-aside-then-rename,
/// which has a short window where `dst` is missing.
pub fn swap_into_place(src: &Path, dst: &Path) -> io::Result<()> {
    if !dst.exists() {
        fs::rename(src, dst)?;
    } else {
        match rename_flags::exchange(src, dst) {
            Ok(()) => fs::remove_dir_all(src)?,
            Err(err) if rename_flags::unsupported(&err) => swap_by_renames(src, dst)?,
            Err(err) => return Err(err),
        }
    }
    fsync_dir(&parent_of(dst))
}

/// The portable replacement: `dst` aside, `src` into its place, the old tree removed.
fn swap_by_renames(src: &Path, dst: &Path) -> io::Result<()> {
    let aside = src.with_extension("old");
    fs::rename(dst, &aside)?;
    fs::rename(src, dst)?;
    fs::remove_dir_all(&aside)
}

/// Moves `src` to `dst` only if nothing is at `dst` (`renameat2(RENAME_NOREPLACE)` on Linux,
/// `renamex_np(RENAME_EXCL)` on macOS): a directory made at the target while the writer ran is
/// never replaced, even an empty one. Fails with `ErrorKind::AlreadyExists` when `dst` exists.
/// File systems (and platforms) without such a flag fall back to a check followed by `rename`.
pub fn rename_noreplace(src: &Path, dst: &Path) -> io::Result<()> {
    match rename_flags::noreplace(src, dst) {
        Ok(()) => {}
        Err(err) if rename_flags::unsupported(&err) => rename_checked(src, dst)?,
        Err(err) => return Err(err),
    }
    fsync_dir(&parent_of(dst))
}

/// The portable no-replace move: a check, then `rename` (a race window between the two).
fn rename_checked(src: &Path, dst: &Path) -> io::Result<()> {
    if fs::symlink_metadata(dst).is_ok() {
        return Err(io::Error::from(io::ErrorKind::AlreadyExists));
    }
    fs::rename(src, dst)
}

/// Renames with an exchange or no-replace flag, where the platform has one. Everything outside
/// this module is portable POSIX; these are the only calls that differ between Linux and macOS,
/// and elsewhere both report "unsupported" so the callers take their portable fallbacks.
mod rename_flags {
    use std::io;
    use std::path::Path;

    /// Whether an error means the file system (or platform) lacks the flag.
    pub(super) fn unsupported(err: &io::Error) -> bool {
        err.kind() == io::ErrorKind::Unsupported
            || matches!(
                err.raw_os_error(),
                Some(libc::EINVAL) | Some(libc::ENOSYS) | Some(libc::ENOTSUP)
            )
    }

    #[cfg(any(target_os = "linux", target_os = "macos"))]
    fn c_paths(src: &Path, dst: &Path) -> io::Result<(std::ffi::CString, std::ffi::CString)> {
        use std::os::unix::ffi::OsStrExt;
        Ok((
            std::ffi::CString::new(src.as_os_str().as_bytes())?,
            std::ffi::CString::new(dst.as_os_str().as_bytes())?,
        ))
    }

    #[cfg(any(target_os = "linux", target_os = "macos"))]
    fn check(rc: libc::c_int) -> io::Result<()> {
        if rc == 0 {
            Ok(())
        } else {
            Err(io::Error::last_os_error())
        }
    }

    /// `renameat2(src, dst, flags)` on paths relative to the working directory.
    #[cfg(target_os = "linux")]
    fn rename(src: &Path, dst: &Path, flags: libc::c_uint) -> io::Result<()> {
        let (a, b) = c_paths(src, dst)?;
        // SAFETY: both are valid NUL-terminated paths; the syscall only reads them.
        check(unsafe {
            libc::renameat2(
                libc::AT_FDCWD,
                a.as_ptr(),
                libc::AT_FDCWD,
                b.as_ptr(),
                flags,
            )
        })
    }

    /// `renamex_np(src, dst, flags)`.
    #[cfg(target_os = "macos")]
    fn rename(src: &Path, dst: &Path, flags: libc::c_uint) -> io::Result<()> {
        let (a, b) = c_paths(src, dst)?;
        // SAFETY: both are valid NUL-terminated paths; the call only reads them.
        check(unsafe { libc::renamex_np(a.as_ptr(), b.as_ptr(), flags) })
    }

    #[cfg(target_os = "linux")]
    const EXCHANGE: libc::c_uint = libc::RENAME_EXCHANGE;
    #[cfg(target_os = "linux")]
    const NOREPLACE: libc::c_uint = libc::RENAME_NOREPLACE;
    #[cfg(target_os = "macos")]
    const EXCHANGE: libc::c_uint = libc::RENAME_SWAP;
    #[cfg(target_os = "macos")]
    const NOREPLACE: libc::c_uint = libc::RENAME_EXCL;

    /// Exchanges `src` and `dst` atomically.
    pub(super) fn exchange(src: &Path, dst: &Path) -> io::Result<()> {
        #[cfg(any(target_os = "linux", target_os = "macos"))]
        return rename(src, dst, EXCHANGE);
        #[cfg(not(any(target_os = "linux", target_os = "macos")))]
        return Err(io::Error::from(io::ErrorKind::Unsupported));
    }

    /// Moves `src` to `dst`, failing with `AlreadyExists` if `dst` exists.
    pub(super) fn noreplace(src: &Path, dst: &Path) -> io::Result<()> {
        #[cfg(any(target_os = "linux", target_os = "macos"))]
        return rename(src, dst, NOREPLACE);
        #[cfg(not(any(target_os = "linux", target_os = "macos")))]
        return Err(io::Error::from(io::ErrorKind::Unsupported));
    }
}

/// The directory a write to `target` really replaces: a symlink's target (so that appending
/// through a link updates the store it points to and leaves the link alone), else `target`.
pub fn resolve_target(target: &Path) -> io::Result<PathBuf> {
    match fs::symlink_metadata(target) {
        Ok(m) if m.file_type().is_symlink() => fs::canonicalize(target).map_err(|e| {
            io::Error::new(
                e.kind(),
                format!(
                    "is a symbolic link to {}, which cannot be resolved ({e})",
                    fs::read_link(target)
                        .map(|p| p.display().to_string())
                        .unwrap_or_else(|_| "?".into())
                ),
            )
        }),
        _ => Ok(target.to_path_buf()),
    }
}

/// An advisory lock on a store (or other target) path: `flock` on the file `.NAME.lock` beside
/// it. Writers take it exclusively for the whole write; readers that add files inside the target
/// (cache builds) take it shared, so the target is not swapped away under them. The kernel drops
/// the lock when the process dies, so a killed writer never blocks the next one; the lock file
/// itself stays (empty but for the last exclusive holder's PID) and is harmless.
pub struct PathLock {
    _file: File,
    path: PathBuf,
}

/// Who holds a lock that could not be taken in time.
#[derive(Debug)]
pub struct LockBusy {
    /// The lock file.
    pub lock: PathBuf,
    /// The PID the last exclusive holder wrote into it, if any.
    pub holder: Option<u32>,
    /// How long we waited.
    pub waited: Duration,
}

impl PathLock {
    /// The lock file of `target`.
    pub fn lock_path(target: &Path) -> PathBuf {
        let name = target
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "store".into());
        parent_of(target).join(format!(".{name}.lock"))
    }

    /// Takes the exclusive lock of `target`, waiting up to `wait` for other holders.
    pub fn exclusive(target: &Path, wait: Duration) -> io::Result<Result<PathLock, LockBusy>> {
        let mut r = Self::take(target, libc::LOCK_EX, wait)?;
        if let Ok(l) = &mut r {
            // Name the holder for whoever has to wait on us.
            let _ = l._file.set_len(0);
            let _ = (&l._file).write_all(std::process::id().to_string().as_bytes());
        }
        Ok(r)
    }

    /// Takes the shared lock of `target`, waiting up to `wait` for an exclusive holder.
    pub fn shared(target: &Path, wait: Duration) -> io::Result<Result<PathLock, LockBusy>> {
        Self::take(target, libc::LOCK_SH, wait)
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn take(target: &Path, op: i32, wait: Duration) -> io::Result<Result<PathLock, LockBusy>> {
        use std::os::fd::AsRawFd;
        let path = Self::lock_path(target);
        fs::create_dir_all(parent_of(target))?;
        let file = fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(&path)?;
        let t0 = Instant::now();
        loop {
            // SAFETY: flock on a file descriptor we own.
            if unsafe { libc::flock(file.as_raw_fd(), op | libc::LOCK_NB) } == 0 {
                return Ok(Ok(PathLock { _file: file, path }));
            }
            let err = io::Error::last_os_error();
            if err.raw_os_error() != Some(libc::EWOULDBLOCK) {
                return Err(err);
            }
            if t0.elapsed() >= wait {
                let holder = fs::read_to_string(&path)
                    .ok()
                    .and_then(|s| s.trim().parse().ok());
                return Ok(Err(LockBusy {
                    lock: path,
                    holder,
                    waited: t0.elapsed(),
                }));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tree(dir: &Path, file: &str, text: &str) {
        fs::create_dir_all(dir).unwrap();
        fs::write(dir.join(file), text).unwrap();
    }

    /// The flagged moves and the portable fallbacks the other platforms take give the same
    /// result: both are run here, on Linux, where only the first is otherwise reached.
    #[test]
    fn swap_and_noreplace_with_and_without_the_platform_flags() {
        let tmp = tempfile::tempdir().unwrap();
        type Swap = fn(&Path, &Path) -> io::Result<()>;
        let swaps: [(&str, Swap); 2] = [
            ("flag", |s, d| swap_into_place(s, d)),
            ("fallback", |s, d| swap_by_renames(s, d)),
        ];
        for (name, swap) in swaps {
            let (new, old) = (
                tmp.path().join(format!("{name}.new")),
                tmp.path().join(name),
            );
            tree(&old, "a", "old");
            tree(&new, "b", "new");
            swap(&new, &old).unwrap();
            assert!(!new.exists(), "{name}: the replaced tree is removed");
            assert!(!old.join("a").exists() && old.join("b").exists(), "{name}");
            assert!(
                !new.with_extension("old").exists(),
                "{name}: nothing left aside"
            );
        }
        type Move = fn(&Path, &Path) -> io::Result<()>;
        let moves: [(&str, Move); 2] = [
            ("nr-flag", |s, d| rename_noreplace(s, d)),
            ("nr-fallback", |s, d| rename_checked(s, d)),
        ];
        for (name, mv) in moves {
            let (src, dst) = (
                tmp.path().join(format!("{name}.src")),
                tmp.path().join(name),
            );
            tree(&src, "x", "1");
            fs::create_dir(&dst).unwrap();
            let err = mv(&src, &dst).unwrap_err();
            assert_eq!(err.kind(), io::ErrorKind::AlreadyExists, "{name}: {err}");
            assert!(src.join("x").exists(), "{name}: the source is kept");
            fs::remove_dir(&dst).unwrap();
            mv(&src, &dst).unwrap();
            assert!(dst.join("x").exists() && !src.exists(), "{name}");
        }
    }

    #[test]
    fn process_alive_tells_a_live_pid_from_a_gone_one() {
        assert!(process_alive(std::process::id() as i32));
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id() as i32;
        child.wait().unwrap();
        assert!(!process_alive(pid));
    }
}
