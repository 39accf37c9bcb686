//! `ptpdata demo`: the embedded default job — the whole pipeline on a generated dataset.
//!
//! generate a robomimic file → ingest → validate → stage 1 (short-context encoder, small CNN)
//! → cache (the stage-1 encoder, exported as TorchScript) → stage 2 (PTP decoder at history 16 on
//! the cache) → self-verified prediction. Each stage runs through the same subcommand a user
//! would type, in this process.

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
    /// Print the store info as JSON (with --no-train).
    #[arg(long, requires = "no_train")]
    pub json: bool,
    /// Stop after the store (no training, cache or prediction).
    #[arg(long)]
    pub no_train: bool,
    /// Stage-1 steps.
    #[arg(long, default_value_t = 300)]
    pub encoder_steps: u64,
    /// Stage-2 steps.
    #[arg(long, default_value_t = 300)]
    pub decoder_steps: u64,
}

/// Runs `ptpdata ARGS` in this process.
fn sub(args: &[&str]) -> anyhow::Result<()> {
    use clap::Parser;
    let cli = super::Cli::try_parse_from(std::iter::once("ptpdata").chain(args.iter().copied()))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let code = cli.run()?;
    anyhow::ensure!(code == 0, "ptpdata {} exited {code}", args.join(" "));
    Ok(())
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
        if self.no_train {
            if !self.json {
                eprintln!(
                    "validated OK. Next: ptpdata stats {0}   ptpdata validate {0}",
                    store_dir.display()
                );
            }
            return Ok(0);
        }
        let st = store_dir.to_str().context("non-UTF-8 path")?;
        let runs = self.out.join("runs");
        let (stage1, stage2) = (runs.join("stage1"), runs.join("ptp"));
        let (s1, s2) = (
            stage1.to_str().context("non-UTF-8 path")?,
            stage2.to_str().context("non-UTF-8 path")?,
        );
        let _ = std::fs::remove_dir_all(&runs);
        let quiet = "--val-every=50";
        let (es, ds) = (
            self.encoder_steps.to_string(),
            self.decoder_steps.to_string(),
        );
        eprintln!(
            "stage 1: short-context policy (n_obs 2, horizon 16), small CNN encoder, {es} steps"
        );
        sub(&[
            "train",
            "encoder",
            st,
            "--out",
            s1,
            "--backbone",
            "small-cnn",
            "--steps",
            &es,
            "--batch",
            "32",
            "--lr",
            "1e-3",
            "--layers",
            "2",
            "--width",
            "64",
            "--dropout",
            "0.1",
            "--ckpt-every",
            &es,
            quiet,
        ])?;
        let enc = stage1.join("checkpoint/encoder.pt");
        eprintln!("cache: encoding every frame once with the frozen stage-1 encoder");
        sub(&[
            "cache",
            "--encoder",
            enc.to_str().context("non-UTF-8 path")?,
            st,
            "-q",
        ])?;
        let key = ptpdata_cache_store::entry::complete_entries(&store_dir)?
            .into_iter()
            .rev()
            .find(|e| e.manifest.encoder.path.as_deref() == Some(enc.as_path()))
            .map(|e| e.manifest.key)
            .context("the cache entry of the stage-1 encoder is missing")?;
        eprintln!(
            "stage 2: PTP decoder (n_obs 16, horizon 32, --ptp full) on the cache, {ds} steps"
        );
        sub(&[
            "train",
            "decoder",
            st,
            "--cache",
            &key,
            "--out",
            s2,
            "--n-obs",
            "16",
            "--horizon",
            "32",
            "--ptp",
            "full",
            "--steps",
            &ds,
            "--batch",
            "32",
            "--lr",
            "1e-3",
            "--layers",
            "4",
            "--width",
            "128",
            "--ckpt-every",
            &ds,
            quiet,
        ])?;
        eprintln!("predict: 8 samples, self-verified against the executed past, episode 1 step 20");
        sub(&[
            "predict",
            s2,
            "--store",
            st,
            "--episode",
            "1",
            "--t",
            "20",
            "--samples",
            "8",
            "--steps",
            "20",
        ])?;
        eprintln!(
            "done. Look at {}/loss.png; list the cache with: ptpdata cache list {}",
            stage2.display(),
            store_dir.display()
        );
        Ok(0)
    }
}
