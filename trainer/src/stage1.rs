//! The cache store's hook for stage-1 checkpoints: `ptpdata cache --encoder RUN` with a run
//! directory of `ptpdata train encoder` (or its `checkpoint/`) encodes with the TorchScript export
//! the trainer wrote there (`encoder.pt` + `encoder.json`, the EMA weights). The entry's key is
//! that of the export's bytes, so naming the run or the `.pt` file is the same cache.

use std::path::{Path, PathBuf};

use ptpdata_cache_store::{Encoder, EncoderLoader, EncoderSpec, TorchScriptEncoder};

/// Loads stage-1 run directories.
pub struct Stage1Loader;

fn export(path: &Path) -> Option<PathBuf> {
    [path.join("checkpoint/encoder.pt"), path.join("encoder.pt")]
        .into_iter()
        .find(|p| p.is_file())
}

impl EncoderLoader for Stage1Loader {
    fn name(&self) -> &'static str {
        "ptpdata-stage1"
    }

    fn can_load(&self, path: &Path) -> bool {
        path.is_dir() && export(path).is_some()
    }

    fn load(
        &self,
        path: &Path,
        spec: Option<EncoderSpec>,
        device: tch::Device,
    ) -> ptpdata_cache_store::Result<Box<dyn Encoder>> {
        let pt = export(path).ok_or_else(|| {
            ptpdata_cache_store::Error::EncoderNotFound(path.join("checkpoint/encoder.pt"))
        })?;
        Ok(Box::new(TorchScriptEncoder::load(&pt, spec, device)?))
    }
}
