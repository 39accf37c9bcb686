//! `ptpdata`: the command-line front of the ptpdata libraries.
//!
//! This binary only parses arguments, calls the libraries and owns the exit codes:
//! 0 success, 1 a check that ran and found problems (`validate`), 2 an error (bad input, I/O).
//! Data goes to stdout (tables, or JSON with `--json`); progress and messages go to stderr.

mod choices;
mod commands;
mod util;

use clap::Parser;

fn main() {
    // Output piped into `head` or a pager that quits early ends the command quietly, by SIGPIPE,
    // as `cat` and `ls` end. SIGPIPE itself stays ignored (Rust's default): the S3 client writes
    // to sockets with `writev`, and a server that dies during an upload would otherwise kill the
    // process by signal with no message. So each write decides: a closed *stdout* (seen by the
    // panic `println!` raises, or by an error that reaches `main`) re-raises SIGPIPE with its
    // default action; any other broken pipe is an error like any other.
    let prev = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let msg = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("");
        if msg.starts_with("failed printing to stdout") && util::stdout_closed() {
            util::die_of_sigpipe();
        }
        prev(info);
    }));
    // MKL inside libtorch chooses GEMM kernels by buffer alignment unless asked for conditional
    // numerical reproducibility; exact training resume needs bit-identical results, which STRICT
    // gives at a small cost. It must be set before libtorch first runs.
    if std::env::var_os("MKL_CBWR").is_none() {
        std::env::set_var("MKL_CBWR", "AUTO,STRICT");
    }
    // Mesa's llvmpipe splits every frame over its own threads (one per core); for 84x84 camera
    // frames the hand-off buys little and the collector's workers already use every core, so
    // W workers would run W x cores render threads. Rendering on the calling thread instead
    // (LP_NUM_THREADS=0): in alternating `bench collect` runs on the noisy 2-core machine, 2
    // workers scaled 1.93x vs 1.58x for aloha-return (medians of 3) and square-long's one-worker
    // time was 3.5 vs 4.2 s per 400 steps. Read when EGL starts, so set it here, before any
    // thread exists; a value the user set is kept.
    if std::env::var_os("LP_NUM_THREADS").is_none() {
        std::env::set_var("LP_NUM_THREADS", "0");
    }
    let cli = match commands::Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            // --help, --version and usage errors: clap ignores a failed write of its text, so a
            // closed stdout is told apart here, as everywhere else.
            let _ = e.print();
            if !e.use_stderr() && util::stdout_closed() {
                util::die_of_sigpipe();
            }
            std::process::exit(e.exit_code());
        }
    };
    init_logging(cli.verbosity());
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if cli.ingests() {
        // Ingest allocates and frees episode-sized buffers (megabytes) in a loop. glibc would map
        // and unmap each one, paying a page fault per 4 KiB every time; keeping freed memory (up
        // to 32 MiB buffers, 64 MiB of free heap) makes the next episode reuse it. Larger
        // buffers (episodes of very wide features) are mapped and returned on free, so they do
        // not pile up in the heap.
        // SAFETY: mallopt only tunes the allocator; called before any other thread exists.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
            libc::mallopt(libc::M_TRIM_THRESHOLD, 64 << 20);
            // Reader, encoder and pool threads each got an arena of their own (8 per core by
            // default), and memory freed in one arena is not reused by another: a wide-feature
            // ingest peaked ~200 MiB higher with the default than with two arenas.
            libc::mallopt(libc::M_ARENA_MAX, 2);
        }
    }
    let code = match cli.run() {
        Ok(code) => code,
        Err(e) => {
            if util::is_broken_pipe(&e) && util::stdout_closed() {
                util::die_of_sigpipe()
            } else {
                eprintln!("error: {}", util::error_message(&e));
                2
            }
        }
    };
    std::process::exit(code);
}

/// Logs through `tracing` to standard error: `RUST_LOG` when set, else the ptpdata crates at the
/// level `-v` asks for (warnings only without it), everything else at warnings.
fn init_logging(verbose: u8) {
    use std::io::IsTerminal;
    use tracing_subscriber::EnvFilter;
    let filter = match std::env::var("RUST_LOG") {
        Ok(spec) if !spec.trim().is_empty() => EnvFilter::new(spec),
        _ => {
            let level = ["warn", "info", "debug", "trace"][verbose.min(3) as usize];
            let crates = [
                "ptpdata",
                "ptpdata_schemas",
                "ptpdata_ingest",
                "ptpdata_sampler",
                "ptpdata_cache_store",
                "ptpdata_trainer",
                "ptpdata_sim",
            ];
            let spec: Vec<String> = std::iter::once("warn".to_string())
                .chain(crates.iter().map(|c| format!("{c}={level}")))
                .collect();
            EnvFilter::new(spec.join(","))
        }
    };
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .try_init();
}
