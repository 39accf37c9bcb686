//! `Store`: a committed ptpdata store, its metadata as JSON and its tables as Arrow streams.

use std::path::PathBuf;

use arrow_array::ffi_stream::FFI_ArrowArrayStream;
use arrow_array::{RecordBatch, RecordBatchIterator, RecordBatchReader};
use arrow_schema::{ArrowError, SchemaRef};
use pyo3::prelude::*;
use pyo3::types::PyCapsule;

use crate::errors::{err, err_ctx, value_err};

/// An open store (`ptpdata.Store` wraps it).
#[pyclass(module = "ptpdata._native", frozen)]
pub struct Store {
    pub(crate) inner: ptpdata_schemas::Store,
}

/// Columns every frame part has before the features, at these root positions.
const BASE_COLUMNS: [&str; 3] = ["episode_index", "frame_index", "timestamp"];

#[pymethods]
impl Store {
    #[new]
    fn new(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let inner = py
            .detach(|| ptpdata_schemas::Store::open(&path))
            .map_err(|e| err_ctx(format!("cannot open store {}", path.display()), e))?;
        Ok(Store { inner })
    }

    /// The store directory.
    #[getter]
    fn path(&self) -> PathBuf {
        self.inner.root().to_path_buf()
    }

    /// `manifest.json` as parsed (JSON text).
    fn manifest_json(&self) -> PyResult<String> {
        serde_json::to_string(self.inner.manifest()).map_err(err)
    }

    /// `stats.json` after its hash check (its own text: a parse and re-print would round the
    /// last digit of some floats).
    fn stats_json(&self, py: Python<'_>) -> PyResult<String> {
        py.detach(|| self.inner.stats()).map_err(err)?;
        let b = py
            .detach(|| self.inner.read_file(ptpdata_schemas::manifest::STATS_FILE))
            .map_err(err)?;
        String::from_utf8(b.to_vec()).map_err(|e| {
            err(format!(
                "{}/{}: {e}",
                self.inner.root().display(),
                ptpdata_schemas::manifest::STATS_FILE
            ))
        })
    }

    /// The cache entries beside the store, as `ptpdata cache list --json` shows them.
    fn caches_json(&self, py: Python<'_>) -> PyResult<String> {
        let list = py
            .detach(|| ptpdata_cache_store::list(&self.inner))
            .map_err(err)?;
        serde_json::to_string(&list).map_err(err)
    }

    /// The episode table (`episodes.parquet`'s rows) as one Arrow batch.
    fn episodes(&self) -> PyResult<ArrowStream> {
        let batch =
            ptpdata_schemas::episodes::episodes_batch(self.inner.episodes()).map_err(err)?;
        let schema = batch.schema();
        Ok(ArrowStream::new(
            schema.clone(),
            Box::new(move || {
                Box::new(RecordBatchIterator::new(
                    vec![Ok(batch.clone())],
                    schema.clone(),
                ))
            }),
        ))
    }

    /// Frames of `episodes` (default: all, in the given order) with `columns` (default: all;
    /// `episode_index`, `frame_index`, `timestamp` and feature names), one batch per episode, read
    /// lazily as the consumer pulls. Columns come in the store's order; the Python side reorders.
    #[pyo3(signature = (columns=None, episodes=None))]
    fn frames(
        &self,
        py: Python<'_>,
        columns: Option<Vec<String>>,
        episodes: Option<Vec<i64>>,
    ) -> PyResult<ArrowStream> {
        let m = self.inner.manifest();
        let roots: Option<Vec<usize>> = match &columns {
            None => None,
            Some(cols) => {
                let mut r = Vec::with_capacity(cols.len());
                for c in cols {
                    let pos = BASE_COLUMNS
                        .iter()
                        .position(|b| b == c)
                        .or_else(|| self.inner.feature(c).map(|(i, _)| 3 + i));
                    match pos {
                        Some(p) => r.push(p),
                        None => {
                            let mut have: Vec<&str> = BASE_COLUMNS.to_vec();
                            have.extend(m.features.iter().map(|f| f.name.as_str()));
                            return Err(value_err(format!(
                                "no column {c:?} in store {}; columns: {}",
                                self.inner.root().display(),
                                have.join(", ")
                            )));
                        }
                    }
                }
                r.sort_unstable();
                r.dedup();
                Some(r)
            }
        };
        let n = self.inner.episodes().len();
        let eps: Vec<usize> = match episodes {
            None => (0..n).collect(),
            Some(list) => list
                .into_iter()
                .map(|e| {
                    usize::try_from(e).ok().filter(|&e| e < n).ok_or_else(|| {
                        value_err(format!(
                            "no episode {e} in store {}: it has episodes 0..{n}",
                            self.inner.root().display()
                        ))
                    })
                })
                .collect::<PyResult<_>>()?,
        };
        if n == 0 {
            return Err(err(format!(
                "store {} has no episodes",
                self.inner.root().display()
            )));
        }
        // The schema comes from a read of the first selected (or the first) episode, which is
        // kept as the stream's first batch when it was selected.
        let store = self.inner.clone();
        let first_idx = eps.first().copied().unwrap_or(0);
        let first = py
            .detach(|| store.read_episode_columns(first_idx, roots.as_deref()))
            .map_err(err)?;
        let schema = first.schema();
        let make_schema = schema.clone();
        Ok(ArrowStream::new(
            schema,
            Box::new(move || {
                Box::new(EpisodeReader {
                    store: store.clone(),
                    roots: roots.clone(),
                    episodes: eps.clone(),
                    next: 0,
                    first: Some(first.clone()),
                    schema: make_schema.clone(),
                })
            }),
        ))
    }

    fn __repr__(&self) -> String {
        format!(
            "Store({:?}: {} episodes, {} frames)",
            self.inner.root().display().to_string(),
            self.inner.episodes().len(),
            self.inner.manifest().num_frames
        )
    }
}

/// Reads one episode per batch.
struct EpisodeReader {
    store: ptpdata_schemas::Store,
    roots: Option<Vec<usize>>,
    episodes: Vec<usize>,
    next: usize,
    first: Option<RecordBatch>,
    schema: SchemaRef,
}

impl Iterator for EpisodeReader {
    type Item = Result<RecordBatch, ArrowError>;

    fn next(&mut self) -> Option<Self::Item> {
        let &e = self.episodes.get(self.next)?;
        self.next += 1;
        if self.next == 1 {
            if let Some(b) = self.first.take() {
                return Some(Ok(b));
            }
        }
        Some(
            self.store
                .read_episode_columns(e, self.roots.as_deref())
                .map_err(|e| ArrowError::ExternalError(Box::new(e))),
        )
    }
}

impl RecordBatchReader for EpisodeReader {
    fn schema(&self) -> SchemaRef {
        self.schema.clone()
    }
}

/// Makes a fresh reader of the same data.
type MakeReader = Box<dyn Fn() -> Box<dyn RecordBatchReader + Send> + Send + Sync>;

/// An Arrow stream, exported through the Arrow PyCapsule interface: `pyarrow.table(s)`,
/// `polars.DataFrame(s)`, `duckdb.from_arrow(s)` and `pyarrow.RecordBatchReader.from_stream(s)`
/// read it without a copy. Every export starts a new pass over the data (duckdb asks twice: once
/// for the schema, once for the rows).
#[pyclass(module = "ptpdata._native", frozen)]
pub struct ArrowStream {
    make: MakeReader,
    schema: SchemaRef,
}

impl ArrowStream {
    pub fn new(schema: SchemaRef, make: MakeReader) -> Self {
        ArrowStream { make, schema }
    }
}

#[pymethods]
impl ArrowStream {
    /// The Arrow PyCapsule stream protocol. `requested_schema` is not supported (the stream is
    /// handed out as it is; consumers cast).
    #[pyo3(signature = (requested_schema=None))]
    fn __arrow_c_stream__<'py>(
        &self,
        py: Python<'py>,
        requested_schema: Option<Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyCapsule>> {
        let _ = requested_schema;
        let stream = FFI_ArrowArrayStream::new((self.make)());
        PyCapsule::new_with_value(py, stream, c"arrow_array_stream")
    }

    /// Column names of the stream.
    fn column_names(&self) -> Vec<String> {
        self.schema
            .fields()
            .iter()
            .map(|f| f.name().clone())
            .collect()
    }
}
