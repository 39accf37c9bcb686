//! Small helpers shared by the subcommands: progress bars, byte formatting, JSON output.

use std::io::IsTerminal;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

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

/// Bytes as `12.3 MiB`.
pub fn human_bytes(n: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = n as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{n} B")
    } else {
        format!("{v:.1} {}", UNITS[u])
    }
}

/// Writes `v` as pretty JSON to stdout.
pub fn print_json<T: Serialize>(v: &T) -> anyhow::Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    serde_json::to_writer_pretty(&mut out, v)?;
    writeln!(out)?;
    Ok(())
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

/// This process's peak resident set size so far, MiB: `VmHWM` of /proc/self/status where there
/// is one (Linux), `getrusage`'s `ru_maxrss` elsewhere (macOS).
pub fn peak_rss_mib() -> Option<f64> {
    proc_peak_rss_mib().or_else(rusage_peak_rss_mib)
}

fn proc_peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: f64 = s
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb / 1024.0)
}

fn rusage_peak_rss_mib() -> Option<f64> {
    // SAFETY: rusage is plain old data that getrusage fills.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) } != 0 {
        return None;
    }
    Some(ptpdata_bench::process::maxrss_bytes(usage.ru_maxrss) as f64 / (1024.0 * 1024.0))
}

#[cfg(test)]
mod tests {
    /// Both ways of reading the peak RSS agree (the second is what macOS takes).
    #[test]
    fn peak_rss_from_proc_and_from_getrusage_agree() {
        let big: Vec<u8> = vec![1; 64 << 20];
        std::hint::black_box(&big);
        let (a, b) = (
            super::proc_peak_rss_mib().unwrap(),
            super::rusage_peak_rss_mib().unwrap(),
        );
        // Both see the 64 MiB; they count the rest of the process (the test harness's threads,
        // what the kernel charged before exec) a little differently.
        assert!(
            a >= 64.0 && b >= 64.0 && (a - b).abs() < 0.25 * a,
            "{a} vs {b}"
        );
    }
}
