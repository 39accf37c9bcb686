//! Where per-frame vectors come from: the [`Frames`] trait and its in-memory implementation.
//!
//! The sampler only ever asks "copy the `f32` rows with these global row numbers of column `c`
//! into this buffer". Low-dim store features answer it from memory ([`InMemoryFrames`]); the
//! embedding cache answers it from its own (memory-mapped) shards; a streaming backend answers it
//! from the episodes currently in its shuffle buffer. None of them needs changes here.

use ptpdata_schemas::Store;

use crate::{Error, Result};

/// Per-frame `f32` vectors addressed by global row (the store's row numbering).
pub trait Frames: Send + Sync {
    /// Number of columns.
    fn columns(&self) -> usize;

    /// Width of column `c`.
    fn dim(&self, c: usize) -> usize;

    /// Copies the rows `rows` of column `c` into `out` (`rows.len() * dim(c)` values, row-major).
    fn gather(&self, c: usize, rows: &[u64], out: &mut [f32]);
}

/// The feature `name` of `store` with its position.
fn feature<'a>(store: &'a Store, name: &str) -> Result<(usize, &'a ptpdata_schemas::Feature)> {
    store.feature(name).ok_or_else(|| Error::UnknownFeature {
        name: name.to_string(),
        available: store
            .manifest()
            .features
            .iter()
            .map(|f| f.name.clone())
            .collect(),
    })
}

/// Reads the store features at positions `idx` (repeats allowed) in one pass over the parts,
/// calling `f(slot, values)` for each slot of `idx` in row order.
fn for_each_slot(
    store: &Store,
    idx: &[usize],
    mut f: impl FnMut(usize, &ptpdata_schemas::Values),
) -> Result<()> {
    let mut unique = idx.to_vec();
    unique.sort_unstable();
    unique.dedup();
    store.for_each_column_values(&unique, |fi, v| {
        for (slot, &i) in idx.iter().enumerate() {
            if i == fi {
                f(slot, v);
            }
        }
    })?;
    Ok(())
}

/// The feature `name` of `store` with its position, if it can be sampled as a vector.
pub(crate) fn lowdim_feature<'a>(
    store: &'a Store,
    name: &str,
) -> Result<(usize, &'a ptpdata_schemas::Feature)> {
    let (i, f) = feature(store, name)?;
    if f.is_image() {
        return Err(Error::NotLowDim {
            name: name.to_string(),
            why: format!(
                "it is a {:?} {} image; encode it into the embedding cache first",
                f.shape, f.dtype
            ),
        });
    }
    Ok((i, f))
}

/// Copies rows `rows` of a row-major `[_, d]` array into `out`.
fn copy_rows(src: &[f32], d: usize, rows: &[u64], out: &mut [f32]) {
    for (dst, &r) in out.chunks_exact_mut(d).zip(rows) {
        let r = r as usize * d;
        dst.copy_from_slice(&src[r..r + d]);
    }
}

/// Contiguous `[rows, dim]` `f32` columns: the storage of [`InMemoryFrames`] and of each episode
/// in the streaming buffer.
pub(crate) struct Columns {
    pub(crate) dims: Vec<usize>,
    pub(crate) data: Vec<Vec<f32>>,
}

impl Frames for Columns {
    fn columns(&self) -> usize {
        self.dims.len()
    }

    fn dim(&self, c: usize) -> usize {
        self.dims[c]
    }

    fn gather(&self, c: usize, rows: &[u64], out: &mut [f32]) {
        copy_rows(&self.data[c], self.dims[c], rows, out)
    }
}

/// How [`InMemoryFrames`] holds its values.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Precision {
    /// 32-bit floats, exact for `f32` sources.
    #[default]
    F32,
    /// 16-bit floats: half the memory and bandwidth, about 3 significant digits.
    F16,
}

/// One in-memory column.
enum ColumnData {
    F32(Vec<f32>),
    /// Widened to `f32` as rows are gathered: half the bytes to hold and to read.
    F16(Vec<half::f16>),
}

/// Columns of a store held in memory as contiguous `[frames, dim]` arrays, each `f32` or `f16`
/// (batches are always `f32`).
pub struct InMemoryFrames {
    names: Vec<String>,
    dims: Vec<usize>,
    data: Vec<ColumnData>,
}

impl InMemoryFrames {
    /// Loads the named features of `store` (low-dim, numeric) as `f32`.
    pub fn load(store: &Store, names: &[String]) -> Result<Self> {
        Self::load_as(store, names, &vec![Precision::F32; names.len()])
    }

    /// Loads the named features of `store` (low-dim, numeric), column `i` at `precisions[i]`.
    pub fn load_as(store: &Store, names: &[String], precisions: &[Precision]) -> Result<Self> {
        let mut idx = Vec::with_capacity(names.len());
        for n in names {
            let (i, _) = lowdim_feature(store, n)?;
            idx.push(i);
        }
        let frames = store.manifest().num_frames as usize;
        let feats = &store.manifest().features;
        let dims: Vec<usize> = idx.iter().map(|&i| feats[i].elements().max(1)).collect();
        let mut data: Vec<Vec<f32>> = dims
            .iter()
            .map(|d| Vec::with_capacity(frames * d))
            .collect();
        for_each_slot(store, &idx, |slot, v| v.extend_f32(&mut data[slot]))?;
        for (slot, d) in data.iter().enumerate() {
            if d.len() != frames * dims[slot] {
                return Err(Error::Store(ptpdata_schemas::Error::Corrupt {
                    file: "frames".into(),
                    what: format!(
                        "feature {:?} has {} values for {frames} frames",
                        names[slot],
                        d.len()
                    ),
                }));
            }
        }
        let data = data
            .into_iter()
            .zip(precisions.iter().chain(std::iter::repeat(&Precision::F32)))
            .map(|(v, p)| match p {
                Precision::F32 => ColumnData::F32(v),
                Precision::F16 => ColumnData::F16(v.into_iter().map(half::f16::from_f32).collect()),
            })
            .collect();
        Ok(InMemoryFrames {
            names: names.to_vec(),
            dims,
            data,
        })
    }

    /// Column names, in column order.
    pub fn names(&self) -> &[String] {
        &self.names
    }
}

impl Frames for InMemoryFrames {
    fn columns(&self) -> usize {
        self.dims.len()
    }

    fn dim(&self, c: usize) -> usize {
        self.dims[c]
    }

    fn gather(&self, c: usize, rows: &[u64], out: &mut [f32]) {
        let d = self.dims[c];
        match &self.data[c] {
            ColumnData::F32(src) => copy_rows(src, d, rows, out),
            ColumnData::F16(src) => {
                use half::slice::HalfFloatSliceExt;
                for (dst, &r) in out.chunks_exact_mut(d).zip(rows) {
                    let r = r as usize * d;
                    src[r..r + d].convert_to_f32_slice(dst);
                }
            }
        }
    }
}

/// Several backends side by side: column `c` of the stack is the `c`-th column counting through
/// the parts in order. This is how cached embeddings (one column) and the store's actions (from
/// [`InMemoryFrames`]) feed one [`crate::Sampler`].
pub struct StackedFrames {
    parts: Vec<std::sync::Arc<dyn Frames>>,
    /// `(part, column in part)` per stacked column.
    map: Vec<(usize, usize)>,
}

impl StackedFrames {
    /// Stacks `parts`.
    pub fn new(parts: Vec<std::sync::Arc<dyn Frames>>) -> Self {
        let map = parts
            .iter()
            .enumerate()
            .flat_map(|(p, f)| (0..f.columns()).map(move |c| (p, c)))
            .collect();
        StackedFrames { parts, map }
    }
}

impl Frames for StackedFrames {
    fn columns(&self) -> usize {
        self.map.len()
    }

    fn dim(&self, c: usize) -> usize {
        let (p, k) = self.map[c];
        self.parts[p].dim(k)
    }

    fn gather(&self, c: usize, rows: &[u64], out: &mut [f32]) {
        let (p, k) = self.map[c];
        self.parts[p].gather(k, rows, out)
    }
}

/// Image features held in memory as `uint8` (a quarter of the bytes of `f32`), gathered as `f32`
/// pixel values `0..=255` in the store's `[H, W, C]` layout. This is what an end-to-end policy
/// (encoder in the loop) samples from — the baseline that the embedding cache replaces.
pub struct ImageFrames {
    dims: Vec<usize>,
    data: Vec<Vec<u8>>,
}

impl ImageFrames {
    /// Loads the named `uint8` image features of `store`.
    pub fn load(store: &Store, names: &[String]) -> Result<Self> {
        let mut idx = Vec::new();
        let mut dims = Vec::new();
        for n in names {
            let (i, f) = feature(store, n)?;
            if !f.is_image() || f.dtype != ptpdata_schemas::DType::Uint8 {
                return Err(Error::NotLowDim {
                    name: n.clone(),
                    why: format!("{} {:?} is not a uint8 image", f.dtype, f.shape),
                });
            }
            idx.push(i);
            dims.push(f.elements());
        }
        let mut data: Vec<Vec<u8>> = vec![Vec::new(); names.len()];
        for_each_slot(store, &idx, |slot, v| {
            if let ptpdata_schemas::Values::Uint8(px) = v {
                data[slot].extend_from_slice(px);
            }
        })?;
        Ok(ImageFrames { dims, data })
    }
}

impl Frames for ImageFrames {
    fn columns(&self) -> usize {
        self.dims.len()
    }

    fn dim(&self, c: usize) -> usize {
        self.dims[c]
    }

    fn gather(&self, c: usize, rows: &[u64], out: &mut [f32]) {
        let d = self.dims[c];
        for (dst, &r) in out.chunks_exact_mut(d).zip(rows) {
            let r = r as usize * d;
            for (o, &p) in dst.iter_mut().zip(&self.data[c][r..r + d]) {
                *o = p as f32;
            }
        }
    }
}
