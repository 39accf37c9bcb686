//! `ptpdata._native`: the Rust core of the `ptpdata` Python package.
//!
//! Researchers train in Python, so the sampler, the stores and the embedding caches have to be
//! reachable from PyTorch without giving up what makes them fast: windows are assembled in Rust by
//! threads that run while Python holds nothing (the GIL is released around every wait), and their
//! buffers become numpy arrays — and through `torch.from_numpy` tensors — without a copy. Store
//! reads leave as Arrow streams through the Arrow PyCapsule interface (`__arrow_c_stream__`), which
//! pyarrow, polars and duckdb import without copying.
//!
//! This crate deliberately does not link libtorch (the cache store is built without its `torch`
//! feature): users bring their own PyTorch, and the encoders a cache is built from are PyTorch
//! modules called back through Python ([`cache`]). The pure-Python layer beside it
//! (`python/ptpdata/`) holds the `torch.utils.data` classes, `build_cache` and the PyTorch port of
//! the trained decoder.
//!
//! Errors are raised as `ptpdata.PtpdataError` carrying the Rust message (file, feature, what was
//! expected); argument mistakes are `ValueError`s.

use pyo3::prelude::*;

mod cache;
mod errors;
mod pool;
mod prefetch;
mod store;
mod windows;

/// The extension module.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("PtpdataError", m.py().get_type::<errors::PtpdataError>())?;
    m.add_class::<store::Store>()?;
    m.add_class::<store::ArrowStream>()?;
    m.add_class::<windows::Windows>()?;
    m.add_class::<windows::BatchIter>()?;
    m.add_class::<cache::Hasher>()?;
    m.add_class::<pool::Lease>()?;
    m.add_function(wrap_pyfunction!(cache::build_cache, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
