//! Embedding caches built by PyTorch modules: the [`Encoder`] the cache builder runs is a Python
//! callable, so any `torch.nn.Module` (a torchvision ResNet, a DINOv2, the user's own) fills a
//! normal cache entry — same layout, same key scheme, same `ptpdata cache list|verify|gc`, usable
//! by `ptpdata train decoder` — while reading, decoding and preprocessing frames stay on Rust
//! threads. The key's checkpoint hash is computed by the Python side from the module's class and
//! its `state_dict` bytes ([`Hasher`]); the preprocessing enters through the spec as for every
//! entry.

use std::sync::{Arc, Mutex};

use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use ptpdata_cache_store::{
    build, BuildOptions, EmbeddingDtype, Encoder, EncoderInfo, EncoderSpec, PreparedBatch, Progress,
};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyList};

use crate::errors::{err, value_err};
use crate::store::Store;

/// blake3 over length-prefixed parts (so that `["ab", "c"]` and `["a", "bc"]` differ).
#[pyclass(module = "ptpdata._native")]
pub struct Hasher(blake3::Hasher);

#[pymethods]
impl Hasher {
    #[new]
    fn new() -> Self {
        Hasher(blake3::Hasher::new())
    }

    /// Adds one part (`bytes`).
    fn update(&mut self, data: &Bound<'_, PyBytes>) {
        let bytes = data.as_bytes();
        self.0.update(&(bytes.len() as u64).to_le_bytes());
        self.0.update(bytes);
    }

    /// The hex digest.
    fn hexdigest(&self) -> String {
        self.0.finalize().to_hex().to_string()
    }
}

/// A Python callable `encode(images: list[ndarray[B, C, H, W] f32], lowdim: ndarray[B, d] | None)
/// -> ndarray[B, out] f32` as an [`Encoder`].
struct PyEncoder {
    info: EncoderInfo,
    spec: EncoderSpec,
    encode: Py<PyAny>,
    /// The exception the callable raised, re-raised once the build has cleaned up.
    raised: Arc<Mutex<Option<PyErr>>>,
}

impl Encoder for PyEncoder {
    fn info(&self) -> &EncoderInfo {
        &self.info
    }

    fn spec(&self) -> &EncoderSpec {
        &self.spec
    }

    fn encode(&mut self, batch: &PreparedBatch) -> ptpdata_cache_store::Result<(Vec<f32>, usize)> {
        let rows = batch.rows;
        Python::attach(|py| {
            let run = || -> PyResult<(Vec<f32>, usize)> {
                let images = PyList::empty(py);
                for (v, s) in batch.images.iter().zip(&batch.image_shapes) {
                    let a = PyArray1::from_slice(py, &v[..rows * s[0] * s[1] * s[2]])
                        .reshape(vec![rows, s[0], s[1], s[2]])?;
                    images.append(a)?;
                }
                let lowdim: Option<Bound<'_, PyAny>> = if batch.lowdim.is_empty() {
                    None
                } else {
                    let d = batch.lowdim.len() / rows.max(1);
                    Some(
                        PyArray1::from_slice(py, &batch.lowdim)
                            .reshape(vec![rows, d])?
                            .into_any(),
                    )
                };
                let out = self.encode.bind(py).call1((images, lowdim))?;
                let arr: PyReadonlyArray2<'_, f32> = out.extract().map_err(|_| {
                    value_err(format!(
                        "the encoder must return a float32 array of shape [{rows}, dim]; it \
                         returned {}",
                        out.repr().map(|r| r.to_string()).unwrap_or_default()
                    ))
                })?;
                let shape = arr.shape().to_vec();
                if shape[0] != rows {
                    return Err(value_err(format!(
                        "the encoder returned {} rows for a batch of {rows} frames",
                        shape[0]
                    )));
                }
                Ok((arr.as_array().iter().copied().collect(), shape[1]))
            };
            run().map_err(|e| {
                let msg = e.to_string();
                if let Ok(mut r) = self.raised.lock() {
                    *r = Some(e);
                }
                ptpdata_cache_store::Error::Forward(msg)
            })
        })
    }
}

/// Builds (or finds) the cache entry of `encode` over `store`; returns the build report as JSON
/// text. `progress(done, total)` is called after every batch.
#[pyfunction]
#[pyo3(signature = (store, encode, checkpoint_blake3, spec_json, description, batch=64,
                    dtype="f32", threads=1, device="cpu", progress=None, shard=None))]
#[allow(clippy::too_many_arguments)]
pub fn build_cache(
    py: Python<'_>,
    store: &Store,
    encode: Py<PyAny>,
    checkpoint_blake3: String,
    spec_json: &str,
    description: String,
    batch: usize,
    dtype: &str,
    threads: usize,
    device: &str,
    progress: Option<Py<PyAny>>,
    shard: Option<(usize, usize)>,
) -> PyResult<String> {
    let shard = match shard {
        Some((index, count)) if count > 0 && index < count => {
            Some(ptpdata_schemas::shard::ShardSpec { index, count })
        }
        Some((i, n)) => {
            return Err(value_err(format!(
                "shard=({i}, {n}): the shard number must be below the count"
            )))
        }
        None => None,
    };
    let spec: EncoderSpec = serde_json::from_str(spec_json)
        .map_err(|e| value_err(format!("invalid encoder spec {spec_json}: {e}")))?;
    let dtype: EmbeddingDtype = dtype.parse().map_err(value_err)?;
    let raised = Arc::new(Mutex::new(None));
    let mut enc = PyEncoder {
        info: EncoderInfo {
            kind: "pytorch".into(),
            path: None,
            checkpoint_blake3,
            spec_source: description,
        },
        spec,
        encode,
        raised: raised.clone(),
    };
    let opts = BuildOptions {
        batch: batch.max(1),
        dtype,
        threads: threads.max(1),
        device: device.to_string(),
        shard,
    };
    let st = &store.inner;
    let report = py.detach(|| {
        let mut cb = |p: Progress| {
            if let Some(f) = &progress {
                Python::attach(|py| {
                    if let Err(e) = f.bind(py).call1((p.done, p.total)) {
                        e.print(py);
                    }
                });
            }
        };
        build(st, &mut enc, &opts, &mut cb)
    });
    match report {
        Ok(r) => serde_json::to_string(&r).map_err(err),
        Err(e) => match raised.lock().ok().and_then(|mut r| r.take()) {
            Some(py_err) => Err(py_err),
            None => Err(err(e)),
        },
    }
}
