//! `ptpdata validate STORE`.

use std::path::PathBuf;

use anyhow::Context;
use ptpdata_schemas::{Problem, Store, ValidationReport};

use crate::util::{print_json, ByteBar};

/// Arguments of `ptpdata validate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The store directory.
    pub store: PathBuf,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

impl Args {
    pub fn run(&self) -> anyhow::Result<i32> {
        let t0 = std::time::Instant::now();
        // A store whose manifest or episode table cannot even be read is a finding of the check
        // (exit 1), not an error of the command; a path that is not a store is an error (exit 2).
        let report = match Store::open_unverified(&self.store) {
            Ok(store) => {
                let bar = ByteBar::new(false, "validate");
                ptpdata_schemas::validate_with_progress(&store, &bar)
            }
            Err(ptpdata_schemas::Error::Corrupt { file, what }) => ValidationReport {
                problems: vec![Problem {
                    file,
                    location: None,
                    message: what,
                }],
                ..ValidationReport::default()
            },
            Err(e) => {
                return Err(anyhow::Error::new(e))
                    .with_context(|| format!("cannot open store {}", self.store.display()))
            }
        };
        if self.json {
            print_json(&report)?;
        } else {
            for w in &report.warnings {
                eprintln!(
                    "warning: {}: {}{}",
                    w.file,
                    w.location
                        .as_deref()
                        .map(|l| format!("{l}: "))
                        .unwrap_or_default(),
                    w.message
                );
            }
            for p in &report.problems {
                eprintln!(
                    "FAIL {}: {}{}",
                    p.file,
                    p.location
                        .as_deref()
                        .map(|l| format!("{l}: "))
                        .unwrap_or_default(),
                    p.message
                );
            }
            eprintln!(
                "{}: {} files, {} episodes, {} frames checked in {:.2} s; {} problem(s), {} warning(s)",
                if report.ok() { "OK" } else { "INVALID" },
                report.files_checked,
                report.episodes,
                report.frames,
                t0.elapsed().as_secs_f64(),
                report.problems.len(),
                report.warnings.len()
            );
        }
        Ok(if report.ok() { 0 } else { 1 })
    }
}
