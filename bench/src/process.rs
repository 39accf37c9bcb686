//! Timing child processes: wall time and peak RSS from `wait4` — what every benchmark and
//! every step of the experiment reports — and pinning a child to one core, so that "one core"
//! in a benchmark means one core.

use std::process::Command;
use std::time::Instant;

use serde::Serialize;

use crate::{Error, Result};

/// One timed child process.
#[derive(Clone, Copy, Serialize)]
pub struct Run {
    pub seconds: f64,
    pub peak_rss_bytes: u64,
}

/// Runs `cmd` to completion and returns wall time and the child's peak RSS (from `wait4`).
pub fn timed(cmd: &mut Command) -> Result<(Run, String)> {
    let t0 = Instant::now();
    let child = cmd
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .map_err(|source| Error::Start {
            command: format!("{cmd:?}"),
            source,
        })?;
    let pid = child.id() as libc::pid_t;
    let mut status: libc::c_int = 0;
    // SAFETY: rusage is plain old data; wait4 fills it for our own child.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let stdout = child.stdout;
    let stderr = child.stderr;
    let out_reader = std::thread::spawn(move || {
        let mut s = String::new();
        if let Some(mut o) = stdout {
            use std::io::Read;
            let _ = o.read_to_string(&mut s);
        }
        s
    });
    let err_reader = std::thread::spawn(move || {
        let mut s = String::new();
        if let Some(mut o) = stderr {
            use std::io::Read;
            let _ = o.read_to_string(&mut s);
        }
        s
    });
    // SAFETY: pid is our child, not yet reaped.
    let rc = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
    let seconds = t0.elapsed().as_secs_f64();
    let out = out_reader.join().unwrap_or_default();
    let err = err_reader.join().unwrap_or_default();
    if rc < 0 || !libc::WIFEXITED(status) || libc::WEXITSTATUS(status) != 0 {
        return Err(Error::Failed {
            command: format!("{cmd:?}"),
            stderr: err,
        });
    }
    Ok((
        Run {
            seconds,
            peak_rss_bytes: maxrss_bytes(usage.ru_maxrss),
        },
        out,
    ))
}

/// Restricts the child to the first CPU this process may use, so that "one core" means one
/// core (ptpdata overlaps reading and encoding on two threads even with `--threads 1`). Linux
/// only: macOS has no CPU affinity, and there the child runs unpinned.
#[cfg(not(target_os = "linux"))]
pub fn pin_to_one_cpu(_cmd: &mut Command) {}

/// Restricts the child to the first CPU this process may use, so that "one core" means one
/// core (ptpdata overlaps reading and encoding on two threads even with `--threads 1`).
#[cfg(target_os = "linux")]
pub fn pin_to_one_cpu(cmd: &mut Command) {
    use std::os::unix::process::CommandExt;
    // SAFETY: the closure only calls async-signal-safe sched_{get,set}affinity between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
                return Ok(());
            }
            let first = (0..libc::CPU_SETSIZE as usize).find(|&c| libc::CPU_ISSET(c, &set));
            if let Some(c) = first {
                let mut one: libc::cpu_set_t = std::mem::zeroed();
                libc::CPU_SET(c, &mut one);
                libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &one);
            }
            Ok(())
        });
    }
}

pub fn median(mut v: Vec<Run>) -> Run {
    v.sort_by(|a, b| a.seconds.total_cmp(&b.seconds));
    let mut m = v[v.len() / 2];
    m.peak_rss_bytes = v.iter().map(|r| r.peak_rss_bytes).max().unwrap_or(0);
    m
}

/// `ru_maxrss` in bytes: Linux reports KiB, macOS bytes.
pub fn maxrss_bytes(ru_maxrss: libc::c_long) -> u64 {
    let v = ru_maxrss.max(0) as u64;
    if cfg!(target_os = "macos") {
        v
    } else {
        v * 1024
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
    Some(maxrss_bytes(usage.ru_maxrss) as f64 / (1024.0 * 1024.0))
}

#[cfg(test)]
mod tests {
    /// Both ways of reading the peak RSS agree (the second is what macOS takes).
    #[test]
    fn peak_rss_from_proc_and_from_getrusage_agree() {
        // Large enough to dominate both: getrusage's peak also counts what the kernel charged the
        // process before exec (the forking parent's pages: ~110 MiB under `cargo test` here, which
        // made a 64 MiB buffer read 67 vs 110 MiB once this test ran in a binary of its own).
        let big: Vec<u8> = vec![1; 512 << 20];
        std::hint::black_box(&big);
        let (a, b) = (
            super::proc_peak_rss_mib().unwrap(),
            super::rusage_peak_rss_mib().unwrap(),
        );
        assert!(
            a >= 512.0 && b >= 512.0 && (a - b).abs() < 0.25 * a,
            "{a} vs {b}"
        );
    }
}
