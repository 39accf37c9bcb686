//! Diffusion Policy zarr replay buffers → store episodes.
//!
//! Layout read (REFERENCE §5): `data/<key>` arrays that concatenate every step of every episode
//! along axis 0 and `meta/episode_ends` (cumulative int64 ends), in a directory store or a zip
//! store (`.zarr.zip`, Diffusion Policy's real-robot datasets; zarr writes their entries stored).
//! An array is zarr **v2** — `.zarray` metadata (shape, chunks, `<f4`-style dtype, compressor,
//! fill value, C order) plus one file per chunk, named by chunk coordinates joined by the
//! array's `dimension_separator` — or zarr **v3**, what zarr-python 3 writes by default:
//! `zarr.json` (shape, `data_type`, a regular `chunk_grid`, `chunk_key_encoding` default
//! `c/0/0` or v2 `0.0`, `fill_value`, and a codec chain of `bytes` (either endian) and at most one
//! of blosc, zstd, gzip). Sharded v3 arrays, `transpose` and checksum codecs, and Diffusion
//! Policy's JPEG 2000 image codec (`imagecodecs_jpeg2k`) are refused with an error that names
//! them.
//!
//! Decisions:
//! - a small reader of our own rather than a general zarr library (the `zarrs` crate): the
//!   replay buffer uses a narrow slice of zarr (no filters, C order, one compressor), the v3
//!   metadata and the zip store are each a page on top of the v2 reader, and reading only the
//!   chunks an episode overlaps keeps memory at one episode; chunks may be split along any axis;
//! - compressors: Blosc (through the system c-blosc, any inner codec and shuffle — what
//!   zarr-python and Diffusion Policy write by default), zstd, zlib and gzip; a missing chunk
//!   file is the array's fill value, as zarr defines;
//! - feature kinds by name (`action*` → action, uint8 rank-4 arrays → images, anything else →
//!   state), names kept (`img`, `state`, `action`);
//! - everything is validated at open from metadata: every array must have `episode_ends[-1]`
//!   rows, `episode_ends` must increase.

use std::path::{Path, PathBuf};

use ptpdata_schemas::{DType, EpisodeData, Feature, FeatureKind, SourceInfo, Values};
use serde_json::Value as Json;

use crate::source::{DatasetPlan, EpisodePlan, OpenedSource, Source, SourceSettings};
use crate::{layout, Error, Result};

/// The Diffusion Policy zarr source.
pub struct ZarrSource;

impl Source for ZarrSource {
    fn name(&self) -> &'static str {
        "zarr"
    }

    fn expects(&self) -> &'static str {
        "a Diffusion Policy zarr replay buffer (data/<key>, meta/episode_ends; zarr v2 or v3, a directory or a .zip store)"
    }

    fn can_read(&self, path: &Path) -> bool {
        if path.is_dir() {
            return ["meta/episode_ends/.zarray", "meta/episode_ends/zarr.json"]
                .iter()
                .any(|m| path.join(m).is_file());
        }
        path.extension().is_some_and(|e| e == "zip")
            && Backing::zip(path).is_ok_and(|b| {
                b.exists("meta/episode_ends/.zarray") || b.exists("meta/episode_ends/zarr.json")
            })
    }

    fn open(&self, path: &Path, settings: &SourceSettings) -> Result<Box<dyn OpenedSource>> {
        Ok(Box::new(Zarr::open(path, settings)?))
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Compressor {
    None,
    Blosc,
    Zstd,
    Zlib,
    Gzip,
}

/// Where a buffer's files are: a directory, or the entries of a zip file.
enum Backing {
    Dir(PathBuf),
    Zip {
        path: PathBuf,
        archive: std::sync::Mutex<zip::ZipArchive<std::fs::File>>,
        names: std::collections::BTreeSet<String>,
    },
}

impl std::fmt::Debug for Backing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.root().display())
    }
}

impl Backing {
    fn zip(path: &Path) -> Result<Backing> {
        let io = |e: std::io::Error| Error::Io {
            path: path.to_path_buf(),
            source: e,
        };
        let f = std::fs::File::open(path).map_err(io)?;
        let archive = zip::ZipArchive::new(f)
            .map_err(|e| layout(path, "file", format!("a zip archive ({e})")))?;
        let names = archive.file_names().map(|n| n.to_string()).collect();
        Ok(Backing::Zip {
            path: path.to_path_buf(),
            archive: std::sync::Mutex::new(archive),
            names,
        })
    }

    fn root(&self) -> &Path {
        match self {
            Backing::Dir(p) | Backing::Zip { path: p, .. } => p,
        }
    }

    /// The path errors name for `key` (`buffer.zarr.zip/data/img/.zarray` inside a zip).
    fn display(&self, key: &str) -> PathBuf {
        self.root().join(key)
    }

    fn exists(&self, key: &str) -> bool {
        match self {
            Backing::Dir(d) => d.join(key).is_file(),
            Backing::Zip { names, .. } => names.contains(key),
        }
    }

    /// The bytes of `key`; `None` when there is no such file (a missing chunk).
    fn read(&self, key: &str) -> Result<Option<Vec<u8>>> {
        match self {
            // Bounded and regular files only: a chunk or `.zarray` that is /dev/zero or a FIFO
            // is refused by name instead of read without end.
            Backing::Dir(d) => {
                match ptpdata_schemas::fsutil::read_regular(&d.join(key), MAX_CHUNK_BYTES as u64) {
                    Ok(b) => Ok(Some(b)),
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
                    Err(e) => Err(Error::Io {
                        path: d.join(key),
                        source: e,
                    }),
                }
            }
            Backing::Zip {
                archive,
                names,
                path,
            } => {
                if !names.contains(key) {
                    return Ok(None);
                }
                let file_len = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
                let mut a = archive.lock().unwrap_or_else(|p| p.into_inner());
                let mut entry = a
                    .by_name(key)
                    .map_err(|e| layout(&self.display(key), "zip entry", format!("a readable entry ({e}); ptpdata reads stored (uncompressed) entries, as zarr's ZipStore writes them")))?;
                // The declared size comes from the archive: reserve no more than the file holds
                // (a stored entry is no bigger than the archive) nor than a chunk may be.
                let cap = entry.size().min(file_len).min(MAX_CHUNK_BYTES as u64) as usize;
                let mut out = Vec::with_capacity(cap);
                std::io::Read::read_to_end(&mut entry, &mut out).map_err(|e| Error::Io {
                    path: self.display(key),
                    source: e,
                })?;
                Ok(Some(out))
            }
        }
    }

    /// The names directly below `prefix` (`data` → the array keys).
    fn children(&self, prefix: &str) -> Result<Vec<String>> {
        match self {
            Backing::Dir(d) => {
                let dir = d.join(prefix);
                Ok(std::fs::read_dir(&dir)
                    .map_err(|e| Error::Io {
                        path: dir.clone(),
                        source: e,
                    })?
                    .flatten()
                    .filter(|e| e.path().is_dir())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .collect())
            }
            Backing::Zip { names, .. } => {
                let head = format!("{prefix}/");
                let mut out: Vec<String> = names
                    .iter()
                    .filter_map(|n| {
                        n.strip_prefix(&head)?
                            .split_once('/')
                            .map(|x| x.0.to_string())
                    })
                    .collect();
                out.dedup();
                Ok(out)
            }
        }
    }
}

/// How chunk coordinates become file names.
#[derive(Clone, Debug)]
enum ChunkKeys {
    /// v2 (and v3's `v2` encoding): `0.0.0` with the separator.
    V2(String),
    /// v3's `default` encoding: `c/0/0/0` (or `c.0.0.0`).
    Default(String),
}

/// One zarr array (v2 or v3).
#[derive(Clone, Debug)]
struct Array {
    store: Arc<Backing>,
    /// The array's key (`data/img`).
    key: String,
    /// Its metadata file, for errors.
    dir: PathBuf,
    shape: Vec<usize>,
    chunks: Vec<usize>,
    dtype: DType,
    big_endian: bool,
    compressor: Compressor,
    fill: Vec<u8>,
    chunk_keys: ChunkKeys,
    /// The last few decoded chunks: episodes are usually shorter than a chunk, so consecutive
    /// episodes (read by one worker, in order) would otherwise decode the same chunk again.
    recent: Arc<std::sync::Mutex<RecentChunks>>,
    /// Non-uint8 images stored as uint8: chunks are converted (and checked) once, when decoded,
    /// and cached and copied as bytes.
    as_u8: bool,
}

use std::sync::Arc;

/// Decoded chunks by chunk coordinates, oldest first.
type RecentChunks = std::collections::VecDeque<(Vec<usize>, Arc<Vec<u8>>)>;

/// Largest decoded chunk an array may declare (DP's are tens of MB).
const MAX_CHUNK_BYTES: usize = 1 << 31;
/// Largest frame (one row of an array) an array may declare.
const MAX_FRAME_BYTES: usize = 1 << 30;

/// Decoded chunks an array keeps (per array, shared by the workers).
const RECENT_CHUNKS: usize = 8;
/// Bytes of decoded chunks an array keeps at most (beyond its newest chunk).
const RECENT_BYTES: usize = 48 << 20;

/// Checks that sizes read from metadata are within what the reader allocates.
fn check_sizes(
    shape: &[usize],
    chunks: &[usize],
    bad: &dyn Fn(&str, String) -> Error,
) -> Result<()> {
    if shape.is_empty() || chunks.len() != shape.len() || chunks.contains(&0) {
        return Err(bad(
            "chunks",
            format!("one positive chunk size per dimension of {shape:?}, found {chunks:?}"),
        ));
    }
    let elems = |dims: &[usize]| dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if elems(chunks).is_none_or(|n| n.saturating_mul(8) > MAX_CHUNK_BYTES) {
        return Err(bad(
            "chunks",
            format!("chunks of at most {MAX_CHUNK_BYTES} bytes, found {chunks:?}"),
        ));
    }
    if elems(&shape[1..]).is_none_or(|n| n.saturating_mul(8) > MAX_FRAME_BYTES)
        || elems(shape).is_none()
    {
        return Err(bad(
            "shape",
            format!("frames of at most {MAX_FRAME_BYTES} bytes, found shape {shape:?}"),
        ));
    }
    Ok(())
}

/// The fill value's bytes for `dtype` (little-endian); `NaN`/`Infinity` strings for floats (v3).
fn fill_bytes(v: Option<&Json>, dtype: DType) -> Vec<u8> {
    let size = dtype.size();
    let float = |f: f64| match dtype {
        DType::Float32 => (f as f32).to_le_bytes().to_vec(),
        _ => f.to_le_bytes().to_vec(),
    };
    let mut b = match v {
        Some(Json::Number(n)) => match dtype {
            DType::Float32 | DType::Float64 => float(n.as_f64().unwrap_or(0.0)),
            _ => (n.as_i64().unwrap_or(n.as_f64().unwrap_or(0.0) as i64)).to_le_bytes()[..size]
                .to_vec(),
        },
        Some(Json::String(s)) if matches!(dtype, DType::Float32 | DType::Float64) => {
            float(match s.as_str() {
                "Infinity" => f64::INFINITY,
                "-Infinity" => f64::NEG_INFINITY,
                _ => f64::NAN,
            })
        }
        Some(Json::Bool(x)) => vec![*x as u8],
        _ => vec![0u8; size],
    };
    b.resize(size, 0);
    b
}

/// A compressor's id as a [`Compressor`]; DP's JPEG 2000 and anything else are refused by name.
fn compressor_of(id: Option<&str>, bad: &dyn Fn(&str, String) -> Error) -> Result<Compressor> {
    match id {
        Some("blosc") => Ok(Compressor::Blosc),
        Some("zstd") => Ok(Compressor::Zstd),
        Some("zlib") => Ok(Compressor::Zlib),
        Some("gzip") => Ok(Compressor::Gzip),
        Some(j2k) if j2k.contains("jpeg2k") || j2k.contains("jpeg2000") => Err(bad(
            "compressor",
            format!(
                "blosc, zstd, zlib or gzip, found {j2k:?}: Diffusion Policy's JPEG 2000 image \
                 codec (imagecodecs) is not decoded by ptpdata; read the array with imagecodecs \
                 registered (`from imagecodecs.numcodecs import register_codecs`) and write it \
                 back with zarr's default Blosc compressor"
            ),
        )),
        other => Err(bad(
            "compressor",
            format!("blosc, zstd, zlib or gzip, found {other:?}"),
        )),
    }
}

impl Array {
    fn open(store: &Arc<Backing>, key: &str) -> Result<Array> {
        if !store.exists(&format!("{key}/.zarray")) && store.exists(&format!("{key}/zarr.json")) {
            return Array::open_v3(store, key);
        }
        let meta = store.display(&format!("{key}/.zarray"));
        let text = store.read(&format!("{key}/.zarray"))?.ok_or_else(|| {
            layout(
                &store.display(key),
                key,
                "a zarr array (.zarray for v2, zarr.json for v3)",
            )
        })?;
        let j: Json = serde_json::from_slice(&text)
            .map_err(|e| layout(&meta, "file", format!("zarr v2 array metadata ({e})")))?;
        let bad = |what: &str, exp: String| layout(&meta, what, exp);
        if j.get("zarr_format").and_then(|v| v.as_u64()) != Some(2) {
            return Err(bad("zarr_format", "2".into()));
        }
        let ints = |k: &str| -> Result<Vec<usize>> {
            j.get(k)
                .and_then(|v| serde_json::from_value::<Vec<usize>>(v.clone()).ok())
                .ok_or_else(|| bad(k, "a list of integers".into()))
        };
        let shape = ints("shape")?;
        let chunks = ints("chunks")?;
        // Sizes come from the file: bound them before anything is allocated from them.
        check_sizes(&shape, &chunks, &bad)?;
        let dt = j
            .get("dtype")
            .and_then(|v| v.as_str())
            .ok_or_else(|| bad("dtype", "a string such as \"<f4\"".into()))?;
        let (big_endian, code) = match dt.as_bytes().first() {
            Some(b'<') | Some(b'|') | Some(b'=') => (false, &dt[1..]),
            Some(b'>') => (true, &dt[1..]),
            _ => (false, dt),
        };
        let dtype = match code {
            "f4" => DType::Float32,
            "f8" => DType::Float64,
            "u1" => DType::Uint8,
            "i1" => DType::Int8,
            "u2" => DType::Uint16,
            "i2" => DType::Int16,
            "u4" => DType::Uint32,
            "i4" => DType::Int32,
            "u8" => DType::Uint64,
            "i8" => DType::Int64,
            "b1" => DType::Bool,
            other => {
                return Err(bad(
                    "dtype",
                    format!("a numeric dtype (f4, f8, u1, i8, b1, …), found {other:?}"),
                ))
            }
        };
        if j.get("order").and_then(|v| v.as_str()).unwrap_or("C") != "C" {
            return Err(bad("order", "C (row-major) order".into()));
        }
        if !j
            .get("filters")
            .is_none_or(|f| f.is_null() || f.as_array().is_some_and(|a| a.is_empty()))
        {
            return Err(bad(
                "filters",
                format!("no filters, found {}", j["filters"]),
            ));
        }
        let compressor = match j.get("compressor") {
            None | Some(Json::Null) => Compressor::None,
            Some(c) => compressor_of(c.get("id").and_then(|v| v.as_str()), &bad)?,
        };
        let fill = fill_bytes(j.get("fill_value"), dtype);
        Ok(Array {
            store: store.clone(),
            key: key.to_string(),
            dir: store.display(key),
            shape,
            chunks,
            dtype,
            big_endian,
            compressor,
            fill,
            chunk_keys: ChunkKeys::V2(
                j.get("dimension_separator")
                    .and_then(|v| v.as_str())
                    .unwrap_or(".")
                    .to_string(),
            ),
            recent: Default::default(),
            as_u8: false,
        })
    }

    /// A zarr v3 array (`zarr.json`).
    fn open_v3(store: &Arc<Backing>, key: &str) -> Result<Array> {
        let meta = store.display(&format!("{key}/zarr.json"));
        let text = store
            .read(&format!("{key}/zarr.json"))?
            .ok_or_else(|| layout(&meta, "file", "zarr v3 array metadata"))?;
        let j: Json = serde_json::from_slice(&text)
            .map_err(|e| layout(&meta, "file", format!("zarr v3 array metadata ({e})")))?;
        let bad = |what: &str, exp: String| layout(&meta, what, exp);
        if j.get("zarr_format").and_then(|v| v.as_u64()) != Some(3) {
            return Err(bad("zarr_format", "3".into()));
        }
        if j.get("node_type").and_then(|v| v.as_str()) != Some("array") {
            return Err(bad("node_type", "\"array\"".into()));
        }
        let list = |v: Option<&Json>, what: &str| -> Result<Vec<usize>> {
            v.and_then(|v| serde_json::from_value::<Vec<usize>>(v.clone()).ok())
                .ok_or_else(|| bad(what, "a list of integers".into()))
        };
        let shape = list(j.get("shape"), "shape")?;
        let grid = j.get("chunk_grid");
        if grid.and_then(|g| g.get("name")).and_then(|n| n.as_str()) != Some("regular") {
            return Err(bad("chunk_grid", "a regular chunk grid".into()));
        }
        let chunks = list(
            grid.and_then(|g| g.pointer("/configuration/chunk_shape")),
            "chunk_grid.configuration.chunk_shape",
        )?;
        check_sizes(&shape, &chunks, &bad)?;
        let dtype = match j.get("data_type").and_then(|v| v.as_str()) {
            Some("bool") => DType::Bool,
            Some("int8") => DType::Int8,
            Some("int16") => DType::Int16,
            Some("int32") => DType::Int32,
            Some("int64") => DType::Int64,
            Some("uint8") => DType::Uint8,
            Some("uint16") => DType::Uint16,
            Some("uint32") => DType::Uint32,
            Some("uint64") => DType::Uint64,
            Some("float32") => DType::Float32,
            Some("float64") => DType::Float64,
            other => {
                return Err(bad(
                    "data_type",
                    format!(
                        "a numeric data type (float32, int64, uint8, bool, …), found {other:?}"
                    ),
                ))
            }
        };
        let enc = j.get("chunk_key_encoding");
        let sep = enc
            .and_then(|e| e.pointer("/configuration/separator"))
            .and_then(|v| v.as_str());
        let chunk_keys = match enc.and_then(|e| e.get("name")).and_then(|n| n.as_str()) {
            None | Some("default") => ChunkKeys::Default(sep.unwrap_or("/").to_string()),
            Some("v2") => ChunkKeys::V2(sep.unwrap_or(".").to_string()),
            Some(other) => {
                return Err(bad(
                    "chunk_key_encoding",
                    format!("default or v2, found {other:?}"),
                ))
            }
        };
        let codecs = j
            .get("codecs")
            .and_then(|c| c.as_array())
            .ok_or_else(|| bad("codecs", "a list of codecs".into()))?;
        let (mut big_endian, mut compressor, mut seen_bytes) = (false, Compressor::None, false);
        for c in codecs {
            let name = c.get("name").and_then(|n| n.as_str()).unwrap_or("?");
            match name {
                "bytes" if !seen_bytes => {
                    seen_bytes = true;
                    big_endian =
                        c.pointer("/configuration/endian").and_then(|e| e.as_str()) == Some("big");
                }
                "blosc" | "zstd" | "gzip" if seen_bytes && compressor == Compressor::None => {
                    compressor = compressor_of(Some(name), &bad)?;
                }
                "sharding_indexed" => {
                    return Err(bad(
                        "codecs",
                        "an unsharded array: sharding_indexed (zarr v3 shards) is not read; \
                         rewrite the array without shards (zarr.create_array(..., shards=None))"
                            .into(),
                    ))
                }
                other => {
                    return Err(bad(
                        "codecs",
                        format!(
                            "the codec chain [bytes] + one of blosc, zstd, gzip, found {other:?} \
                             in {}",
                            serde_json::Value::Array(codecs.clone())
                        ),
                    ))
                }
            }
        }
        if !seen_bytes {
            return Err(bad("codecs", "a bytes codec".into()));
        }
        Ok(Array {
            store: store.clone(),
            key: key.to_string(),
            dir: store.display(key),
            shape,
            chunks,
            dtype,
            big_endian,
            compressor,
            fill: fill_bytes(j.get("fill_value"), dtype),
            chunk_keys,
            recent: Default::default(),
            as_u8: false,
        })
    }

    /// The store key of chunk `coords`.
    fn chunk_key(&self, coords: &[usize]) -> String {
        let c: Vec<String> = coords.iter().map(|c| c.to_string()).collect();
        match &self.chunk_keys {
            ChunkKeys::V2(sep) => format!("{}/{}", self.key, c.join(sep)),
            ChunkKeys::Default(sep) => format!("{}/c{sep}{}", self.key, c.join(sep)),
        }
    }

    /// Bytes of one element.
    fn item(&self) -> usize {
        self.dtype.size()
    }

    /// Elements of one row (all axes after the first).
    /// Bytes of one element as rows are handed out (1 for images stored as uint8).
    fn out_item(&self) -> usize {
        if self.as_u8 {
            1
        } else {
            self.item()
        }
    }

    fn row_elems(&self) -> usize {
        self.shape[1..].iter().product()
    }

    /// The decoded bytes of chunk `coords` (full chunk shape, fill value when absent).
    fn chunk(&self, coords: &[usize]) -> Result<Vec<u8>> {
        let key = self.chunk_key(coords);
        let path = self.store.display(&key);
        let n: usize = self.chunks.iter().product::<usize>() * self.item();
        let Some(raw) = self.store.read(&key)? else {
            return Ok(self.fill.iter().copied().cycle().take(n).collect());
        };
        let bad = |why: String| layout(&path, "chunk", why);
        let mut out = match self.compressor {
            Compressor::None => raw,
            Compressor::Blosc => blosc_decompress(&raw, n).map_err(bad)?,
            Compressor::Zstd => zstd::bulk::decompress(&raw, n)
                .map_err(|e| bad(format!("a zstd frame of {n} bytes ({e})")))?,
            Compressor::Zlib | Compressor::Gzip => {
                let mut d = libdeflater::Decompressor::new();
                let mut buf = vec![0u8; n];
                let got = if self.compressor == Compressor::Zlib {
                    d.zlib_decompress(&raw, &mut buf)
                } else {
                    d.gzip_decompress(&raw, &mut buf)
                }
                .map_err(|e| bad(format!("a {:?} stream of {n} bytes ({e})", self.compressor)))?;
                buf.truncate(got);
                buf
            }
        };
        if out.len() != n {
            return Err(bad(format!(
                "{n} bytes once decompressed ({:?} chunk of {:?}), found {}",
                self.compressor,
                self.chunks,
                out.len()
            )));
        }
        if self.big_endian && self.item() > 1 {
            for e in out.chunks_exact_mut(self.item()) {
                e.reverse();
            }
        }
        Ok(out)
    }

    /// [`Array::chunk`] through the small cache of recently decoded chunks.
    fn cached_chunk(&self, coords: &[usize]) -> Result<Arc<Vec<u8>>> {
        if let Ok(r) = self.recent.lock() {
            if let Some((_, c)) = r.iter().find(|(k, _)| k == coords) {
                return Ok(c.clone());
            }
        }
        let mut raw = self.chunk(coords)?;
        if self.as_u8 {
            let conv = if self.dtype == DType::Float32 {
                f32_bytes_to_u8(&raw)
            } else {
                to_u8(&bytes_to_values(self.dtype, raw.clone()))
            };
            raw = conv.map_err(|at| {
                let v = bytes_to_values(self.dtype, raw);
                let per_frame = self.row_elems().max(1);
                layout(
                    &self.dir,
                    format!("chunk {coords:?}"),
                    format!(
                        "integers 0-255 (its first and last chunks held only those, so it is stored as a uint8 image), but frame {} of the chunk, element {}, is {}",
                        at / per_frame,
                        at % per_frame,
                        v.get_f64(at)
                    ),
                )
            })?;
        }
        let c = Arc::new(raw);
        if let Ok(mut r) = self.recent.lock() {
            // at most RECENT_CHUNKS chunks and RECENT_BYTES bytes (but always the newest)
            r.push_back((coords.to_vec(), c.clone()));
            while r.len() > RECENT_CHUNKS
                || r.len() > 1 && r.iter().map(|(_, c)| c.len()).sum::<usize>() > RECENT_BYTES
            {
                r.pop_front();
            }
        }
        Ok(c)
    }

    /// Rows `a..b` (C order, native endian), assembled from every chunk they overlap.
    fn rows(&self, a: usize, b: usize) -> Result<Vec<u8>> {
        let mut out = vec![0u8; (b - a) * self.row_elems() * self.out_item()];
        self.rows_into(a, b, &mut out)?;
        Ok(out)
    }

    /// Rows `a..b` as typed values, decoded straight into their buffer (no byte copy beside).
    fn values(&self, a: usize, b: usize) -> Result<Values> {
        macro_rules! typed {
            ($t:ty, $v:ident) => {{
                let mut out: Vec<$t> = vec![<$t>::default(); (b - a) * self.row_elems()];
                // SAFETY: any byte pattern is a valid value of these plain number types, and
                // the byte view covers exactly the vector's initialised elements.
                let bytes = unsafe {
                    std::slice::from_raw_parts_mut(
                        out.as_mut_ptr().cast::<u8>(),
                        out.len() * std::mem::size_of::<$t>(),
                    )
                };
                self.rows_into(a, b, bytes)?;
                Values::$v(out)
            }};
        }
        if self.as_u8 {
            return Ok(Values::Uint8(self.rows(a, b)?));
        }
        Ok(match self.dtype {
            DType::Uint16 => typed!(u16, Uint16),
            DType::Int16 => typed!(i16, Int16),
            DType::Uint32 => typed!(u32, Uint32),
            DType::Int32 => typed!(i32, Int32),
            DType::Uint64 => typed!(u64, Uint64),
            DType::Int64 => typed!(i64, Int64),
            DType::Float32 => typed!(f32, Float32),
            DType::Float64 => typed!(f64, Float64),
            other => bytes_to_values(other, self.rows(a, b)?),
        })
    }

    fn rows_into(&self, a: usize, b: usize, out: &mut [u8]) -> Result<()> {
        let nd = self.shape.len();
        if b <= a {
            return Ok(());
        }
        let grid: Vec<usize> = (0..nd)
            .map(|d| self.shape[d].div_ceil(self.chunks[d]))
            .collect();
        let others: usize = grid[1..].iter().product();
        let c0 = self.chunks[0];
        for ci0 in a / c0..=(b - 1) / c0 {
            for k in 0..others {
                // k → chunk indices along axes 1.. (row-major)
                let mut coords = vec![0usize; nd];
                coords[0] = ci0;
                let mut rem = k;
                for d in (1..nd).rev() {
                    coords[d] = rem % grid[d];
                    rem /= grid[d];
                }
                let chunk = self.cached_chunk(&coords)?;
                self.copy_chunk(&chunk, &coords, a, b, out);
            }
        }
        Ok(())
    }

    /// Copies the part of `chunk` (at chunk coordinates `coords`) inside rows `a..b` into `out`
    /// (rows `a..b` of the full array), one contiguous run along the last axis at a time.
    fn copy_chunk(&self, chunk: &[u8], coords: &[usize], a: usize, b: usize, out: &mut [u8]) {
        let item = self.out_item();
        let nd = self.shape.len();
        let start: Vec<usize> = (0..nd).map(|d| coords[d] * self.chunks[d]).collect();
        let ext: Vec<usize> = (0..nd)
            .map(|d| self.chunks[d].min(self.shape[d] - start[d]))
            .collect();
        let mut cstride = vec![1usize; nd];
        let mut ostride = vec![1usize; nd];
        for d in (0..nd - 1).rev() {
            cstride[d] = cstride[d + 1] * self.chunks[d + 1];
            ostride[d] = ostride[d + 1] * self.shape[d + 1];
        }
        let (r0, r1) = (
            start[0].max(a) - start[0],
            (start[0] + ext[0]).min(b) - start[0],
        );
        if r0 >= r1 {
            return;
        }
        // Chunks spanning every axis but the first (the usual layout: whole frames per chunk)
        // hold rows r0..r1 as one contiguous run, as does any 1-d array.
        if (1..nd).all(|d| self.chunks[d] == self.shape[d]) {
            let frame = cstride[0] * item;
            let (src, dst) = (r0 * frame, (start[0] + r0 - a) * frame);
            let len = (r1 - r0) * frame;
            out[dst..dst + len].copy_from_slice(&chunk[src..src + len]);
            return;
        }
        let run = ext[nd - 1] * item;
        // Odometer over the chunk-local indices of axes 0..nd-1 (the last axis is the run).
        let mut idx = vec![0usize; nd - 1];
        idx[0] = r0;
        loop {
            let mut coff = 0;
            let mut ooff = (start[0] + idx[0] - a) * ostride[0] + start[nd - 1];
            coff += idx[0] * cstride[0];
            for d in 1..nd - 1 {
                coff += idx[d] * cstride[d];
                ooff += (start[d] + idx[d]) * ostride[d];
            }
            out[ooff * item..ooff * item + run]
                .copy_from_slice(&chunk[coff * item..coff * item + run]);
            let mut d = nd - 2;
            loop {
                idx[d] += 1;
                let lim = if d == 0 { r1 } else { ext[d] };
                if idx[d] < lim {
                    break;
                }
                if d == 0 {
                    return;
                }
                idx[d] = 0;
                d -= 1;
            }
        }
    }
}

/// Decompresses one Blosc frame of `n` bytes with the system c-blosc.
fn blosc_decompress(src: &[u8], n: usize) -> std::result::Result<Vec<u8>, String> {
    let mut nbytes = 0usize;
    // SAFETY: blosc_cbuffer_validate reads at most `src.len()` bytes of `src`.
    let ok =
        unsafe { blosc_sys::blosc_cbuffer_validate(src.as_ptr().cast(), src.len(), &mut nbytes) };
    if ok < 0 {
        return Err(format!(
            "a Blosc frame ({} bytes do not form one)",
            src.len()
        ));
    }
    if nbytes != n {
        return Err(format!("a Blosc frame of {n} bytes, it holds {nbytes}"));
    }
    let mut out = vec![0u8; n];
    // SAFETY: `out` has room for `n` bytes, the frame was validated to hold exactly `n`.
    let got = unsafe {
        blosc_sys::blosc_decompress_ctx(src.as_ptr().cast(), out.as_mut_ptr().cast(), n, 1)
    };
    if got < 0 || got as usize != n {
        return Err(format!("a decodable Blosc frame (c-blosc returned {got})"));
    }
    Ok(out)
}

/// An opened replay buffer.
pub struct Zarr {
    root: PathBuf,
    store: Arc<Backing>,
    arrays: Vec<Array>,
    ends: Vec<usize>,
    plan: DatasetPlan,
    allow_nonfinite: bool,
}

/// The first value that is not an integer 0–255, if any.
fn first_not_u8(v: &Values) -> Option<usize> {
    to_u8(v).err()
}

/// [`to_u8`] for little-endian float32 bytes, in one pass without a float vector: adding 2^23
/// to a float in [0, 256) rounds it to an integer held in the low mantissa bits, so the byte is
/// those bits, and the value was an integer exactly when subtracting 2^23 gives it back. Only
/// adds, compares and bit moves: vectorised on plain x86-64 (where `round` and saturating casts
/// are not).
fn f32_bytes_to_u8(raw: &[u8]) -> std::result::Result<Vec<u8>, usize> {
    const MAGIC: f32 = 8_388_608.0;
    #[inline(always)]
    #[allow(clippy::manual_range_contains)] // non-short-circuit `&`, so the loop vectorises
    fn one(f: f32, bad: &mut u32) -> u8 {
        let t = f + MAGIC;
        *bad |= u32::from(!((f >= 0.0) & (f <= 255.0) & (t - MAGIC == f)));
        t.to_bits() as u8
    }
    let n = raw.len() / 4;
    let mut out = vec![0u8; n];
    let mut bad = 0u32;
    // SAFETY: any 4 bytes are a valid f32; align_to hands out only the aligned middle.
    let (head, mid, _) = unsafe { raw[..n * 4].align_to::<f32>() };
    if head.is_empty() && cfg!(target_endian = "little") {
        for (o, &f) in out.iter_mut().zip(mid) {
            *o = one(f, &mut bad);
        }
    } else {
        for (o, c) in out.iter_mut().zip(raw.chunks_exact(4)) {
            *o = one(f32::from_le_bytes([c[0], c[1], c[2], c[3]]), &mut bad);
        }
    }
    if bad == 0 {
        return Ok(out);
    }
    Err(raw
        .chunks_exact(4)
        .position(|c| {
            let f = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            !((0.0..=255.0).contains(&f) && f.fract() == 0.0)
        })
        .unwrap_or(0))
}

/// The values as bytes if every one is an integer 0–255, else the index of the first that is
/// not. `x as u8` saturates, so the round trip is exact only for integers in range; conversion
/// and check are two straight passes the compiler vectorises.
fn to_u8(v: &Values) -> std::result::Result<Vec<u8>, usize> {
    fn conv<T: Copy + PartialEq>(
        x: &[T],
        to: impl Fn(T) -> u8,
        back: impl Fn(u8) -> T,
    ) -> std::result::Result<Vec<u8>, usize> {
        let out: Vec<u8> = x.iter().map(|&e| to(e)).collect();
        let ok = x
            .iter()
            .zip(&out)
            .fold(true, |ok, (&e, &b)| ok & (back(b) == e));
        if ok {
            Ok(out)
        } else {
            Err(x
                .iter()
                .zip(&out)
                .position(|(&e, &b)| back(b) != e)
                .unwrap_or(0))
        }
    }
    match v {
        Values::Float32(x) => conv(x, |f| f as u8, |b| b as f32),
        Values::Float64(x) => conv(x, |f| f as u8, |b| b as f64),
        _ => {
            let x: Vec<f64> = (0..v.len()).map(|i| v.get_f64(i)).collect();
            conv(&x, |f| f as u8, |b| b as f64)
        }
    }
}

fn bytes_to_values(dtype: DType, b: Vec<u8>) -> Values {
    macro_rules! cast {
        ($t:ty, $n:literal) => {
            b.chunks_exact($n)
                .map(|c| <$t>::from_le_bytes(c.try_into().expect("sized")))
                .collect()
        };
    }
    match dtype {
        DType::Bool => Values::Bool(b.iter().map(|&x| x != 0).collect()),
        DType::Uint8 => Values::Uint8(b),
        DType::Int8 => Values::Int8(b.iter().map(|&x| x as i8).collect()),
        DType::Uint16 => Values::Uint16(cast!(u16, 2)),
        DType::Int16 => Values::Int16(cast!(i16, 2)),
        DType::Uint32 => Values::Uint32(cast!(u32, 4)),
        DType::Int32 => Values::Int32(cast!(i32, 4)),
        DType::Uint64 => Values::Uint64(cast!(u64, 8)),
        DType::Int64 => Values::Int64(cast!(i64, 8)),
        DType::Float32 => Values::Float32(cast!(f32, 4)),
        DType::Float64 => Values::Float64(cast!(f64, 8)),
    }
}

impl Zarr {
    /// Opens the replay buffer at `root`.
    pub fn open(root: &Path, settings: &SourceSettings) -> Result<Zarr> {
        let store = Arc::new(if root.is_file() {
            Backing::zip(root)?
        } else {
            Backing::Dir(root.to_path_buf())
        });
        let ends_arr = Array::open(&store, "meta/episode_ends")?;
        let meta = ends_arr.dir.clone();
        if ends_arr.shape.len() != 1
            || !matches!(
                ends_arr.dtype,
                DType::Int64 | DType::Int32 | DType::Uint64 | DType::Uint32
            )
        {
            return Err(layout(
                &meta,
                "meta/episode_ends",
                format!(
                    "a 1-d integer array, found {:?} of shape {:?}",
                    ends_arr.dtype, ends_arr.shape
                ),
            ));
        }
        let raw = ends_arr.rows(0, ends_arr.shape[0])?;
        let ends: Vec<usize> = match bytes_to_values(ends_arr.dtype, raw) {
            Values::Int64(v) => v.into_iter().map(|x| x.max(0) as usize).collect(),
            Values::Int32(v) => v.into_iter().map(|x| x.max(0) as usize).collect(),
            Values::Uint64(v) => v.into_iter().map(|x| x as usize).collect(),
            Values::Uint32(v) => v.into_iter().map(|x| x as usize).collect(),
            _ => unreachable!("checked"),
        };
        if ends.is_empty() {
            return Err(layout(&meta, "meta/episode_ends", "at least one episode"));
        }
        let mut prev = 0;
        for (i, &e) in ends.iter().enumerate() {
            if e <= prev {
                return Err(layout(&meta, "meta/episode_ends", format!("strictly increasing cumulative ends (episode {i} ends at {e}, the one before at {prev})")));
            }
            prev = e;
        }
        let total = *ends.last().expect("non-empty");
        let data = store.display("data");
        let mut keys: Vec<String> = store
            .children("data")?
            .into_iter()
            .filter(|k| {
                store.exists(&format!("data/{k}/.zarray"))
                    || store.exists(&format!("data/{k}/zarr.json"))
            })
            .collect();
        keys.sort();
        if let Some(want) = &settings.obs_keys {
            for k in want {
                if !keys.contains(k) {
                    return Err(Error::UnknownObsKey {
                        file: root.to_path_buf(),
                        key: k.clone(),
                        group: "data".into(),
                        available: keys.clone(),
                    });
                }
            }
            keys.retain(|k| want.contains(k) || k.starts_with("action"));
        }
        if keys.is_empty() {
            return Err(layout(
                &data,
                "data",
                "at least one array (data/<key>/.zarray or data/<key>/zarr.json)",
            ));
        }
        let mut arrays = Vec::new();
        let mut features = Vec::new();
        let mut warnings = Vec::new();
        for k in &keys {
            let a = Array::open(&store, &format!("data/{k}"))?;
            if a.shape[0] != total {
                return Err(layout(
                    &a.dir,
                    format!("data/{k}"),
                    format!("{total} rows (meta/episode_ends[-1]), found {}", a.shape[0]),
                ));
            }
            // Images by shape (frames × H × W × 1/3/4 channels), whatever the dtype: Diffusion
            // Policy keeps PushT's as float32 0–255. Those whose first and last chunks hold only
            // integers 0–255 are stored as uint8 images (each frame is checked again as it is
            // read); others stay float images, with statistics per channel.
            let image = a.shape.len() == 4 && matches!(a.shape[3], 1 | 3 | 4);
            let mut dtype = a.dtype;
            let mut to_u8 = false;
            if image && a.dtype != DType::Uint8 && a.shape[0] > 0 {
                let edge = a.chunks[0].min(a.shape[0]);
                let first = bytes_to_values(a.dtype, a.rows(0, edge)?);
                let last = bytes_to_values(a.dtype, a.rows(a.shape[0] - edge, a.shape[0])?);
                if first_not_u8(&first).is_none() && first_not_u8(&last).is_none() {
                    to_u8 = true;
                    dtype = DType::Uint8;
                    warnings.push(format!(
                        "data/{k}: {} images holding only integers 0-255 are stored as uint8 images (lossless)",
                        a.dtype
                    ));
                } else {
                    warnings.push(format!(
                        "data/{k}: {} images with values other than the integers 0-255 are stored as {} images, with statistics per channel",
                        a.dtype, a.dtype
                    ));
                }
            }
            let mut a = a;
            a.as_u8 = to_u8;
            // the probe above cached chunks in the source dtype
            if let Ok(mut r) = a.recent.lock() {
                r.clear();
            }
            let kind = if image {
                FeatureKind::Image
            } else if k.starts_with("action") {
                FeatureKind::Action
            } else if k.contains("reward") {
                FeatureKind::Reward
            } else {
                FeatureKind::State
            };
            features.push(Feature {
                name: k.clone(),
                dtype,
                shape: a.shape[1..].to_vec(),
                kind,
            });
            arrays.push(a);
        }
        let mut start = 0;
        let episodes = ends
            .iter()
            .enumerate()
            .map(|(i, &e)| {
                let p = EpisodePlan {
                    source_name: format!("episode_{i}"),
                    len: e - start,
                    splits: Vec::new(),
                    metadata: serde_json::json!({"from_step": start, "to_step": e}),
                };
                start = e;
                p
            })
            .collect();
        let plan = DatasetPlan {
            dataset_name: root
                .file_stem()
                .map(|s| s.to_string_lossy().trim_end_matches(".zarr").to_string())
                .unwrap_or_else(|| "zarr".into()),
            fps: None,
            env: serde_json::json!({"zarr": {"arrays": keys}}),
            features,
            episodes,
            sources: vec![SourceInfo {
                path: std::fs::canonicalize(root)
                    .unwrap_or_else(|_| root.to_path_buf())
                    .display()
                    .to_string(),
                format: "zarr".into(),
                blake3: String::new(),
                bytes: 0,
                episodes: ends.len() as u64,
            }],
            warnings,
        };
        Ok(Zarr {
            root: root.to_path_buf(),
            store,
            arrays,
            ends,
            plan,
            allow_nonfinite: settings.allow_nonfinite,
        })
    }
}

impl OpenedSource for Zarr {
    fn plan(&self) -> &DatasetPlan {
        &self.plan
    }

    fn provenance(&self) -> Result<Vec<SourceInfo>> {
        // blake3 over (relative path, blake3) of every file of the store, in path order.
        fn walk(d: &Path, out: &mut Vec<PathBuf>) {
            if let Ok(rd) = std::fs::read_dir(d) {
                for e in rd.flatten() {
                    let p = e.path();
                    if p.is_dir() {
                        walk(&p, out);
                    } else {
                        out.push(p);
                    }
                }
            }
        }
        let mut files = Vec::new();
        if let Backing::Zip { path, .. } = &*self.store {
            // A zip store is one file: its own hash.
            let (hash, n) = ptpdata_schemas::fsutil::hash_file(path).map_err(|e| Error::Io {
                path: path.clone(),
                source: e,
            })?;
            let mut s = self.plan.sources.clone();
            s[0].blake3 = hash;
            s[0].bytes = n;
            return Ok(s);
        }
        walk(&self.root, &mut files);
        files.sort();
        let mut h = blake3::Hasher::new();
        let mut total = 0;
        for f in &files {
            let (hash, n) = ptpdata_schemas::fsutil::hash_file(f).map_err(|e| Error::Io {
                path: f.clone(),
                source: e,
            })?;
            total += n;
            h.update(
                f.strip_prefix(&self.root)
                    .unwrap_or(f)
                    .to_string_lossy()
                    .as_bytes(),
            );
            h.update(b"\0");
            h.update(hash.as_bytes());
            h.update(b"\n");
        }
        let mut s = self.plan.sources.clone();
        s[0].blake3 = h.finalize().to_hex().to_string();
        s[0].bytes = total;
        Ok(s)
    }

    fn read_episode(&self, index: usize) -> Result<EpisodeData> {
        let b = self.ends[index];
        let a = if index == 0 { 0 } else { self.ends[index - 1] };
        let mut columns = Vec::with_capacity(self.arrays.len());
        for (arr, f) in self.arrays.iter().zip(&self.plan.features) {
            let v = arr.values(a, b)?;
            if !self.allow_nonfinite {
                if let Some(at) = v.first_nonfinite() {
                    let n = f.elements().max(1);
                    return Err(Error::NonFinite {
                        file: arr.dir.clone(),
                        object: format!("data/{}", f.name),
                        frame: at / n,
                        element: at % n,
                    });
                }
            }
            columns.push(v);
        }
        Ok(EpisodeData {
            len: b - a,
            columns,
            timestamps: None,
        })
    }
}
