//! `ptpdata export STORE --to lerobot-v3|robomimic OUT`.

use std::path::PathBuf;

use anyhow::Context;
use clap::ValueEnum;
use ptpdata_ingest::export::{export_lerobot, export_robomimic, ExportNames, LerobotExportOptions};
use ptpdata_ingest::video::Codec;

use crate::util::{human_bytes, print_json, EpisodeBar};

/// Export formats.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum To {
    /// A LeRobot v3.0 dataset directory (Parquet data + meta, cameras as mp4).
    #[value(name = "lerobot-v3")]
    LerobotV3,
    /// One robomimic HDF5 file (data/demo_N/..., mask/<split>).
    Robomimic,
}

/// Video codecs for LeRobot export.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum VideoCodec {
    /// AV1 (libsvtav1), LeRobot's default.
    Av1,
    /// H.264 (libx264).
    H264,
}

/// Feature names of a LeRobot export.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Names {
    /// The store's own names (a robomimic store keeps `obs.agentview_image`, `actions`).
    Keep,
    /// What LeRobot's policies look for: `observation.images.<camera>`, the low-dim
    /// observations concatenated (float32) into `observation.state` (element names in
    /// info.json), the actions into `action`, `next.reward` / `next.done`.
    Lerobot,
}

/// Arguments of `ptpdata export`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The store to export.
    pub store: PathBuf,
    /// The format to write.
    #[arg(long)]
    pub to: To,
    /// The output: a directory (lerobot-v3) or an .hdf5 file (robomimic).
    pub out: PathBuf,
    /// Video codec of image features (lerobot-v3).
    #[arg(long, value_enum, default_value = "av1")]
    pub codec: VideoCodec,
    /// Feature names (lerobot-v3).
    #[arg(long, value_enum, default_value = "keep")]
    pub names: Names,
    /// Frame rate to record when the store has none (lerobot-v3).
    #[arg(long)]
    pub fps: Option<f64>,
    /// Replace an existing output (atomically).
    #[arg(long)]
    pub overwrite: bool,
    /// No progress bar.
    #[arg(long, short)]
    pub quiet: bool,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

impl Args {
    pub fn run(&self) -> anyhow::Result<i32> {
        if matches!(self.to, To::Robomimic) && matches!(self.names, Names::Lerobot) {
            anyhow::bail!(
                "--names lerobot applies to --to lerobot-v3; a robomimic export uses robomimic's names"
            );
        }
        let bar = EpisodeBar::new(self.quiet || self.json, "export");
        let t0 = std::time::Instant::now();
        let res = match self.to {
            To::LerobotV3 => export_lerobot(
                &self.store,
                &self.out,
                &LerobotExportOptions {
                    codec: match self.codec {
                        VideoCodec::Av1 => Codec::Av1,
                        VideoCodec::H264 => Codec::H264,
                    },
                    fps: self.fps,
                    overwrite: self.overwrite,
                    names: match self.names {
                        Names::Keep => ExportNames::Keep,
                        Names::Lerobot => ExportNames::Lerobot,
                    },
                },
                &bar,
            ),
            To::Robomimic => export_robomimic(&self.store, &self.out, self.overwrite, &bar),
        };
        bar.finish();
        let report = res.with_context(|| {
            format!(
                "export of {} failed; nothing was written to {}",
                self.store.display(),
                self.out.display()
            )
        })?;
        if self.json {
            print_json(&report)?;
        } else {
            eprintln!(
                "exported {} episodes / {} frames ({} video files) to {} in {:.2} s, {}",
                report.episodes,
                report.frames,
                report.videos,
                report.path,
                t0.elapsed().as_secs_f64(),
                human_bytes(report.bytes)
            );
        }
        Ok(0)
    }
}
