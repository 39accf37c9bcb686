//! `ptpdata demo`: the embedded default job.

use std::path::PathBuf;

use anyhow::Context;
use ptpdata_ingest::synth::{write_robomimic, SynthSpec};
use ptpdata_ingest::IngestOptions;
use ptpdata_schemas::{Store, WriteMode};

use crate::util::EpisodeBar;

/// Arguments of `ptpdata demo`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Directory for the generated `demo.hdf5` and the `store/` made from it (replaced each run).
    #[arg(long, default_value = "ptpdata-demo")]
    pub out: PathBuf,
    /// Number of demos to generate.
    #[arg(long, default_value_t = 12)]
    pub episodes: usize,
    /// Print the store info as JSON.
    #[arg(long)]
    pub json: bool,
}

impl Args {
    pub fn run(&self) -> anyhow::Result<i32> {
        std::fs::create_dir_all(&self.out)
            .with_context(|| format!("cannot create {}", self.out.display()))?;
        let src = self.out.join("demo.hdf5");
        let spec = SynthSpec {
            episodes: self.episodes,
            numbers: Some((0..self.episodes as u64).map(|i| i * 2 + 1).collect()),
            ..SynthSpec::default()
        };
        let (_, frames) = write_robomimic(&src, &spec)
            .with_context(|| format!("cannot write {}", src.display()))?;
        eprintln!(
            "wrote {} ({} demos, {frames} frames, two 84x84 cameras + low-dim, gzip chunks)",
            src.display(),
            self.episodes
        );
        let store_dir = self.out.join("store");
        let opts = IngestOptions {
            mode: WriteMode::Overwrite,
            ..IngestOptions::default()
        };
        let bar = EpisodeBar::new(self.json, "ingest");
        let report = ptpdata_ingest::ingest(&src, &store_dir, &opts, &bar);
        bar.finish();
        report.with_context(|| format!("ingest of {} failed", src.display()))?;
        let store = Store::open(&store_dir)?;
        let check = ptpdata_schemas::validate(&store);
        anyhow::ensure!(
            check.ok(),
            "the demo store failed validation: {:?}",
            check.problems
        );
        super::info::print_info(&store, self.json)?;
        if !self.json {
            eprintln!(
                "validated OK. Next: ptpdata stats {0}   ptpdata validate {0}",
                store_dir.display()
            );
        }
        Ok(0)
    }
}
