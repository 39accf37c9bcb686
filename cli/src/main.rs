//! `ptpdata`: the command-line front of the ptpdata libraries.
//!
//! This binary only parses arguments, calls the libraries and owns the exit codes:
//! 0 success, 1 a check that ran and found problems (`validate`), 2 an error (bad input, I/O).
//! Data goes to stdout (tables, or JSON with `--json`); progress and messages go to stderr.

mod commands;
mod util;

use clap::Parser;

fn main() {
    let cli = commands::Cli::parse();
    let code = match cli.run() {
        Ok(code) => code,
        Err(e) => {
            if util::is_broken_pipe(&e) {
                0
            } else {
                eprintln!("error: {e:#}");
                2
            }
        }
    };
    std::process::exit(code);
}
