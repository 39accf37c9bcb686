//! End-to-end tests: the real `ptpdata` binary on real files (../shared/testdata) and on files
//! written by h5py, checked by an independent h5py + pyarrow oracle (`py/check_store.py`).
//!
//! The Python side runs in the project venv made by `scripts/setup.sh` (`PTPDATA_PYTHON`).

mod bad_input;
mod cache;
mod cli_docs;
mod experiment;
mod export;
mod hardening;
mod lerobot;
mod mcap;
mod mcap_ingest;
mod robomimic;
mod s3;
mod sampler;
mod shard;
mod sim;
mod store_ops;
mod train;
mod util;
mod view;
mod zarr;
