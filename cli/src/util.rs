//! Small helpers shared by the subcommands: progress bars, byte formatting, JSON output.

use std::io::IsTerminal;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};

/// True when the error chain ends in a broken pipe (`ptpdata info | head`), which is not a failure.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            || c.downcast_ref::<serde_json::Error>()
                .is_some_and(|j| j.io_error_kind() == Some(std::io::ErrorKind::BrokenPipe))
    })
}

/// The error and its causes joined by `: `, as anyhow's `{:#}` prints them, without a cause whose
/// text the message already ends with: the libraries' I/O errors name their path *and* their
/// cause (`st: Device or resource busy (os error 16)`), which the chain would repeat.
pub fn error_message(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for c in e.chain() {
        let s = c.to_string();
        if !out.is_empty() && out.ends_with(&s) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&s);
    }
    out
}

/// Whether standard output is a pipe or socket whose reading end has gone (`| head` after its
/// lines): `poll` reports POLLERR or POLLHUP on it. A broken pipe seen elsewhere (a socket of
/// the S3 client) is not this.
pub fn stdout_closed() -> bool {
    let mut fd = libc::pollfd {
        fd: libc::STDOUT_FILENO,
        events: libc::POLLOUT,
        revents: 0,
    };
    // SAFETY: one valid pollfd, no timeout.
    let n = unsafe { libc::poll(&mut fd, 1, 0) };
    n > 0 && fd.revents & (libc::POLLERR | libc::POLLHUP) != 0
}

/// Ends the process by SIGPIPE with its default action, as `cat` ends when its reader has gone.
pub fn die_of_sigpipe() -> ! {
    // SAFETY: restoring a signal's default action and raising it; nothing runs after.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        libc::raise(libc::SIGPIPE);
    }
    std::process::exit(141)
}

pub use ptpdata_bench::output::{human_bytes, print_json};

/// `--threads` / `--workers`: the given number, else every core.
pub fn threads(given: Option<usize>) -> usize {
    given.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

/// A progress bar on stderr counting bytes (validate, cache verify, mcap info), with the rate.
/// Drawn only when stderr is a terminal, so scripts and logs see no `\r` lines.
pub struct ByteBar {
    bar: ProgressBar,
}

impl ByteBar {
    /// A bar with `what` in front (hidden when `quiet` or stderr is not a terminal).
    pub fn new(quiet: bool, what: &str) -> Self {
        let bar = if quiet || !std::io::stderr().is_terminal() {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(0)
        };
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix} [{bar:30}] {bytes}/{total_bytes} {binary_bytes_per_sec} ETA {eta}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        bar.set_prefix(what.to_string());
        ByteBar { bar }
    }
}

impl ptpdata_schemas::ByteProgress for ByteBar {
    fn start(&self, total: u64) {
        self.bar.set_length(total);
        self.bar.enable_steady_tick(Duration::from_millis(200));
    }
    fn advance(&self, n: u64) {
        self.bar.inc(n);
    }
}

impl Drop for ByteBar {
    fn drop(&mut self) {
        self.bar.finish_and_clear();
    }
}

/// A progress bar on stderr counting episodes, with frames/s in the message.
pub struct EpisodeBar {
    bar: ProgressBar,
    frames: std::sync::atomic::AtomicU64,
    start: std::time::Instant,
}

impl EpisodeBar {
    /// A bar (hidden when `quiet` or stderr is not a terminal).
    pub fn new(quiet: bool, what: &str) -> Self {
        let bar = if quiet {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(0)
        };
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix} [{bar:30}] {pos}/{len} {wide_msg} {elapsed_precise} ETA {eta}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        bar.set_prefix(what.to_string());
        bar.enable_steady_tick(Duration::from_millis(200));
        EpisodeBar {
            bar,
            frames: 0.into(),
            start: std::time::Instant::now(),
        }
    }

    /// Clears the bar.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }

    /// Sets the number of episodes.
    pub fn set_length(&self, n: u64) {
        self.bar.set_length(n);
    }

    /// Sets the episodes done and the message beside them.
    pub fn set(&self, done: u64, msg: String) {
        self.bar.set_position(done);
        self.bar.set_message(msg);
    }
}

impl ptpdata_ingest::Progress for EpisodeBar {
    fn start(&self, episodes: u64, _frames: u64) {
        self.bar.set_length(episodes);
    }
    fn episode_done(&self, frames: u64) {
        let f = self
            .frames
            .fetch_add(frames, std::sync::atomic::Ordering::Relaxed)
            + frames;
        let secs = self.start.elapsed().as_secs_f64().max(1e-9);
        self.bar.inc(1);
        self.bar.set_message(format!(
            "demos  {f} frames  {:.0} frames/s",
            f as f64 / secs
        ));
    }
}
