//! HDF5 helpers: typed reads into [`Values`], strings of any HDF5 flavour, and the fast path for
//! gzip-chunked byte datasets.
//!
//! Why the fast path: libhdf5 serialises every call behind one global lock and inflates chunks
//! with zlib on the calling thread, so reading gzip-compressed images through `H5Dread` uses one
//! core at zlib speed no matter how many threads ask. For `uint8`/`int8` datasets whose filter
//! pipeline is only deflate (optionally with shuffle, a no-op on 1-byte elements) we instead take
//! each chunk's compressed bytes with `H5Dread_chunk` (a short, locked copy) and inflate the chunks
//! in parallel with libdeflate, which is 2-3× faster than zlib per core. Other datasets (low-dim,
//! any other filter, big-endian files) go through `H5Dread` and libhdf5's type conversion.

use hdf5::types::{FloatSize, IntSize, TypeDescriptor, VarLenAscii, VarLenUnicode};
use hdf5::{Attribute, Dataset, Location};
use hdf5_sys::h5d::H5Dread_chunk;
use hdf5_sys::h5p::H5P_DEFAULT;
use ptpdata_schemas::{DType, Values};
use rayon::prelude::*;

/// The store dtype of an HDF5 type, if it has one.
pub fn dtype_of(td: &TypeDescriptor) -> Option<DType> {
    Some(match td {
        TypeDescriptor::Boolean => DType::Bool,
        TypeDescriptor::Integer(IntSize::U1) => DType::Int8,
        TypeDescriptor::Integer(IntSize::U2) => DType::Int16,
        TypeDescriptor::Integer(IntSize::U4) => DType::Int32,
        TypeDescriptor::Integer(IntSize::U8) => DType::Int64,
        TypeDescriptor::Unsigned(IntSize::U1) => DType::Uint8,
        TypeDescriptor::Unsigned(IntSize::U2) => DType::Uint16,
        TypeDescriptor::Unsigned(IntSize::U4) => DType::Uint32,
        TypeDescriptor::Unsigned(IntSize::U8) => DType::Uint64,
        TypeDescriptor::Float(FloatSize::U4) => DType::Float32,
        TypeDescriptor::Float(FloatSize::U8) => DType::Float64,
        // h5py writes numpy bools as an enum {FALSE, TRUE} over int8.
        TypeDescriptor::Enum(e) if e.members.len() == 2 && e.size == IntSize::U1 => DType::Bool,
        _ => return None,
    })
}

/// Reads a whole dataset as `dtype`, using the parallel chunk path where it applies.
pub fn read_values(ds: &Dataset, dtype: DType) -> hdf5::Result<Values> {
    if matches!(dtype, DType::Uint8 | DType::Int8) {
        if let Some(bytes) = read_deflate_chunks(ds)? {
            return Ok(match dtype {
                DType::Uint8 => Values::Uint8(bytes),
                _ => Values::Int8(bytes.into_iter().map(|b| b as i8).collect()),
            });
        }
    }
    Ok(match dtype {
        DType::Bool => Values::Bool(ds.read_raw::<bool>().or_else(|_| {
            ds.read_raw::<u8>()
                .map(|v| v.into_iter().map(|b| b != 0).collect())
        })?),
        DType::Uint8 => Values::Uint8(ds.read_raw()?),
        DType::Int8 => Values::Int8(ds.read_raw()?),
        DType::Uint16 => Values::Uint16(ds.read_raw()?),
        DType::Int16 => Values::Int16(ds.read_raw()?),
        DType::Uint32 => Values::Uint32(ds.read_raw()?),
        DType::Int32 => Values::Int32(ds.read_raw()?),
        DType::Uint64 => Values::Uint64(ds.read_raw()?),
        DType::Int64 => Values::Int64(ds.read_raw()?),
        DType::Float32 => Values::Float32(ds.read_raw()?),
        DType::Float64 => Values::Float64(ds.read_raw()?),
    })
}

/// Chunks are inflated on the current rayon pool when called inside one (the ingest pipeline
/// installs a pool when it has threads to spare), sequentially otherwise.
fn in_pool() -> bool {
    rayon::current_thread_index().is_some()
}

/// The parallel path for 1-byte, deflate-only chunked datasets; `None` when it does not apply.
fn read_deflate_chunks(ds: &Dataset) -> hdf5::Result<Option<Vec<u8>>> {
    use hdf5::filters::Filter;
    let Some(chunk) = ds.chunk() else {
        return Ok(None);
    };
    let filters = ds.filters();
    let deflate_pos = match filters.as_slice() {
        [Filter::Deflate(_)] => 0,
        [Filter::Shuffle, Filter::Deflate(_)] => 1,
        _ => return Ok(None),
    };
    let shape = ds.shape();
    let total: usize = shape.iter().product();
    let nchunks = ds.num_chunks().unwrap_or(0);
    let chunk_elems: usize = chunk.iter().product();
    // Take the compressed chunks (locked, but only a copy from the file).
    let mut raw = Vec::with_capacity(nchunks);
    for i in 0..nchunks {
        let Some(info) = ds.chunk_info(i) else {
            return Ok(None);
        };
        let mut buf: Vec<u8> = Vec::with_capacity(info.size as usize);
        let mut mask: u32 = 0;
        let rc = hdf5::sync::sync(|| unsafe {
            // SAFETY: buf has capacity for the chunk's stored size, as reported by
            // H5Dget_chunk_info; H5Dread_chunk writes exactly that many bytes.
            H5Dread_chunk(
                ds.id(),
                H5P_DEFAULT,
                info.offset.as_ptr(),
                &mut mask,
                buf.as_mut_ptr().cast(),
            )
        });
        if rc < 0 {
            return Err(hdf5::Error::from(format!(
                "H5Dread_chunk failed for chunk {i} of {}",
                ds.name()
            )));
        }
        // SAFETY: the call succeeded, so the first info.size bytes are initialised.
        unsafe { buf.set_len(info.size as usize) };
        raw.push((info.offset, mask, buf));
    }
    if nchunks == 0 {
        return Ok(Some(vec![0u8; total])); // never written: the fill value, zero
    }
    if shape.len() > 1 && chunk[1..] == shape[1..] {
        // Chunked along time only (robomimic's usual layout): every chunk is one contiguous run
        // of the output. When the chunks tile the whole dataset, inflate them straight into an
        // uninitialised output buffer, in parallel: no zero-fill, no scatter copy.
        let frame: usize = shape[1..].iter().product();
        raw.sort_by_key(|(o, _, _)| o[0]);
        let mut pos = 0usize;
        let mut tiles = true;
        for (offset, _, _) in &raw {
            let start = offset[0] as usize * frame;
            tiles &= start == pos;
            pos = (start + chunk_elems).min(total);
        }
        if tiles && pos == total {
            let mut out: Vec<u8> = Vec::with_capacity(total);
            let base = SendPtr(out.as_mut_ptr());
            let name = ds.name();
            let job = |(offset, mask, buf): &(Vec<u64>, u32, Vec<u8>)| -> hdf5::Result<()> {
                let start = offset[0] as usize * frame;
                let len = chunk_elems.min(total - start);
                // SAFETY: chunks tile [0, total) without overlap, so each job writes its own
                // range of the allocation.
                unsafe {
                    inflate_into(
                        *mask & (1 << deflate_pos) != 0,
                        buf,
                        base.get().add(start),
                        len,
                        chunk_elems,
                        &name,
                    )
                }
            };
            if in_pool() {
                raw.par_iter().try_for_each(job)?;
            } else {
                raw.iter().try_for_each(job)?;
            }
            // SAFETY: every job succeeded, and together they wrote all `total` bytes.
            unsafe { out.set_len(total) };
            return Ok(Some(out));
        }
    }
    let mut out = vec![0u8; total];
    let inflate = |mask: u32, buf: &[u8], dst: &mut [u8]| -> hdf5::Result<()> {
        // SAFETY: dst is a valid, initialised slice of dst.len() bytes.
        unsafe {
            inflate_into(
                mask & (1 << deflate_pos) != 0,
                buf,
                dst.as_mut_ptr(),
                dst.len(),
                dst.len(),
                &ds.name(),
            )
        }
    };
    // General chunk shapes (h5py's automatic chunking splits every axis): inflate in parallel,
    // then scatter each chunk's valid region.
    let one = |(_, mask, buf): &(Vec<u64>, u32, Vec<u8>)| {
        let mut full = vec![0u8; chunk_elems];
        inflate(*mask, buf, &mut full)?;
        Ok(full)
    };
    let inflated: Vec<Vec<u8>> = if in_pool() {
        raw.par_iter().map(one).collect::<hdf5::Result<_>>()?
    } else {
        raw.iter().map(one).collect::<hdf5::Result<_>>()?
    };
    for ((offset, _, _), data) in raw.iter().zip(&inflated) {
        scatter_chunk(&mut out, &shape, &chunk, offset, data);
    }
    Ok(Some(out))
}

/// A raw output pointer shared by inflate jobs that write disjoint ranges.
#[derive(Clone, Copy)]
struct SendPtr(*mut u8);
// SAFETY: only used to hand disjoint ranges of one allocation to parallel jobs.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}
impl SendPtr {
    fn get(self) -> *mut u8 {
        self.0
    }
}

/// Inflates one zlib-wrapped chunk (or copies a stored one when `skipped`) into `dst[..len]`.
/// The chunk holds `chunk_bytes` bytes when inflated; the last chunk of a dataset is stored
/// padded to the full chunk, so `len` may be smaller.
///
/// # Safety
/// `dst` must be valid for writes of `len` bytes (it may be uninitialised).
unsafe fn inflate_into(
    skipped: bool,
    buf: &[u8],
    dst: *mut u8,
    len: usize,
    chunk_bytes: usize,
    name: &str,
) -> hdf5::Result<()> {
    use libdeflate_sys::*;
    if skipped {
        if buf.len() < len {
            return Err(hdf5::Error::from(format!(
                "stored chunk in {name} has {} bytes, expected {len}",
                buf.len()
            )));
        }
        std::ptr::copy_nonoverlapping(buf.as_ptr(), dst, len);
        return Ok(());
    }
    let mut tmp = Vec::new();
    let target = if len == chunk_bytes {
        dst
    } else {
        tmp = vec![0u8; chunk_bytes];
        tmp.as_mut_ptr()
    };
    let d = libdeflate_alloc_decompressor();
    if d.is_null() {
        return Err(hdf5::Error::from(
            "out of memory allocating a decompressor".to_string(),
        ));
    }
    let mut actual = 0usize;
    let rc = libdeflate_zlib_decompress(
        d,
        buf.as_ptr().cast(),
        buf.len(),
        target.cast(),
        chunk_bytes,
        &mut actual,
    );
    libdeflate_free_decompressor(d);
    if rc != libdeflate_result_LIBDEFLATE_SUCCESS || actual != chunk_bytes {
        let why = if rc == libdeflate_result_LIBDEFLATE_SUCCESS {
            format!("inflated to {actual} bytes, expected {chunk_bytes}")
        } else if rc == libdeflate_result_LIBDEFLATE_BAD_DATA {
            "bad deflate data".to_string()
        } else {
            format!("does not inflate to the chunk size {chunk_bytes}")
        };
        return Err(hdf5::Error::from(format!(
            "corrupt gzip chunk in {name}: {why}"
        )));
    }
    if len != chunk_bytes {
        std::ptr::copy_nonoverlapping(tmp.as_ptr(), dst, len);
    }
    Ok(())
}

/// Copies one decoded chunk (full chunk shape, edge chunks padded) into a row-major array.
/// Trailing axes that the chunk spans completely are merged into one contiguous run per copy.
fn scatter_chunk(out: &mut [u8], shape: &[usize], chunk: &[usize], offset: &[u64], data: &[u8]) {
    let r = shape.len();
    if r == 0 {
        out.copy_from_slice(&data[..out.len()]);
        return;
    }
    let valid: Vec<usize> = (0..r)
        .map(|k| chunk[k].min(shape[k].saturating_sub(offset[k] as usize)))
        .collect();
    if valid.contains(&0) {
        return;
    }
    // Axis j is the last one iterated; axes after it are spanned whole by the chunk.
    let mut j = r - 1;
    while j > 0 && chunk[j] == shape[j] && offset[j] == 0 {
        j -= 1;
    }
    let inner: usize = shape[j + 1..].iter().product();
    let run = valid[j] * inner;
    // Strides of the output and of the chunk.
    let mut os = vec![1usize; r];
    let mut cs = vec![1usize; r];
    for k in (0..r - 1).rev() {
        os[k] = os[k + 1] * shape[k + 1];
        cs[k] = cs[k + 1] * chunk[k + 1];
    }
    let mut idx = vec![0usize; j];
    loop {
        let mut o = offset[j] as usize * os[j];
        let mut c = 0;
        for k in 0..j {
            o += (offset[k] as usize + idx[k]) * os[k];
            c += idx[k] * cs[k];
        }
        out[o..o + run].copy_from_slice(&data[c..c + run]);
        // advance the multi-index over axes 0..j (the last of them fastest)
        let mut k = j;
        loop {
            if k == 0 {
                return;
            }
            k -= 1;
            idx[k] += 1;
            if idx[k] < valid[k] {
                break;
            }
            idx[k] = 0;
        }
    }
}

/// Text from bytes a file calls a string: valid UTF-8 as is; otherwise losslessly escaped —
/// each byte that is not part of valid UTF-8 as `\xNN` and every backslash doubled — with
/// `escaped` set, so that nothing ingest writes (JSON in the manifest, Parquet utf8 columns) is
/// unreadable and the caller can say so. (hdf5-metno's string types assume valid UTF-8.)
pub fn text(bytes: &[u8], escaped: &mut bool) -> String {
    if let Ok(s) = std::str::from_utf8(bytes) {
        return s.to_string();
    }
    *escaped = true;
    let mut out = String::with_capacity(bytes.len() + 8);
    for chunk in bytes.utf8_chunks() {
        out.push_str(&chunk.valid().replace('\\', "\\\\"));
        for b in chunk.invalid() {
            out.push_str(&format!("\\x{b:02x}"));
        }
    }
    out
}

/// Reads a string or numeric attribute as JSON (strings that hold JSON are parsed). Sets
/// `escaped` when its text was not valid UTF-8 (see [`text`]).
pub fn attr_json(attr: &Attribute, escaped: &mut bool) -> hdf5::Result<serde_json::Value> {
    let td = attr.dtype()?.to_descriptor()?;
    let scalar = attr.is_scalar();
    let s = match &td {
        TypeDescriptor::VarLenUnicode => Some(if scalar {
            text(attr.read_scalar::<VarLenUnicode>()?.as_bytes(), escaped)
        } else {
            let v = attr.read_raw::<VarLenUnicode>()?;
            join(v.iter().map(|x| text(x.as_bytes(), escaped)))
        }),
        TypeDescriptor::VarLenAscii => Some(if scalar {
            text(attr.read_scalar::<VarLenAscii>()?.as_bytes(), escaped)
        } else {
            let v = attr.read_raw::<VarLenAscii>()?;
            join(v.iter().map(|x| text(x.as_bytes(), escaped)))
        }),
        TypeDescriptor::FixedAscii(n) | TypeDescriptor::FixedUnicode(n) => {
            Some(read_fixed_strings(attr.id(), *n, attr.size(), true, escaped)?.join("\n"))
        }
        _ => None,
    };
    if let Some(s) = s {
        let t = s.trim_start();
        if t.starts_with('{') || t.starts_with('[') {
            if let Ok(v) = serde_json::from_str(&s) {
                return Ok(v);
            }
        }
        return Ok(serde_json::Value::String(s));
    }
    let num = |v: Vec<f64>| -> serde_json::Value {
        let j: Vec<serde_json::Value> = v.into_iter().map(json_num).collect();
        if scalar || j.len() == 1 {
            j.into_iter().next().unwrap_or(serde_json::Value::Null)
        } else {
            serde_json::Value::Array(j)
        }
    };
    Ok(match dtype_of(&td) {
        Some(DType::Float32 | DType::Float64) => num(attr.read_raw::<f64>()?),
        Some(DType::Bool) => {
            serde_json::Value::Bool(attr.read_raw::<u8>()?.first().is_some_and(|&b| b != 0))
        }
        Some(DType::Uint64) => {
            let v = attr.read_raw::<u64>()?;
            if scalar || v.len() == 1 {
                v[0].into()
            } else {
                v.into()
            }
        }
        Some(_) => {
            let v = attr.read_raw::<i64>()?;
            if scalar || v.len() == 1 {
                v[0].into()
            } else {
                v.into()
            }
        }
        None => serde_json::Value::String(format!("<unsupported attribute type {td}>")),
    })
}

fn json_num(x: f64) -> serde_json::Value {
    serde_json::Number::from_f64(x).map_or(serde_json::Value::Null, serde_json::Value::Number)
}

fn join(v: impl Iterator<Item = String>) -> String {
    v.collect::<Vec<_>>().join("\n")
}

/// All attributes of an object as a JSON object, and the names of those whose text had to be
/// escaped (not valid UTF-8; see [`text`]).
pub fn attrs_json(
    loc: &Location,
) -> hdf5::Result<(serde_json::Map<String, serde_json::Value>, Vec<String>)> {
    let mut m = serde_json::Map::new();
    let mut escaped_names = Vec::new();
    for name in loc.attr_names()? {
        let mut escaped = false;
        m.insert(name.clone(), attr_json(&loc.attr(&name)?, &mut escaped)?);
        if escaped {
            escaped_names.push(name);
        }
    }
    Ok((m, escaped_names))
}

/// Reads a 1-d dataset of strings (fixed or variable length, ASCII or UTF-8); bytes that are not
/// valid UTF-8 are escaped (see [`text`]).
pub fn read_strings(ds: &Dataset) -> hdf5::Result<Vec<String>> {
    let td = ds.dtype()?.to_descriptor()?;
    let mut escaped = false;
    match td {
        TypeDescriptor::VarLenUnicode => Ok(ds
            .read_raw::<VarLenUnicode>()?
            .iter()
            .map(|s| text(s.as_bytes(), &mut escaped))
            .collect()),
        TypeDescriptor::VarLenAscii => Ok(ds
            .read_raw::<VarLenAscii>()?
            .iter()
            .map(|s| text(s.as_bytes(), &mut escaped))
            .collect()),
        TypeDescriptor::FixedAscii(n) | TypeDescriptor::FixedUnicode(n) => {
            read_fixed_strings(ds.id(), n, ds.size(), false, &mut escaped)
        }
        other => Err(hdf5::Error::from(format!(
            "expected strings, found {other}"
        ))),
    }
}

/// Reads fixed-length strings of `n` bytes each from a dataset or attribute, in the file's own
/// string type (no conversion), trimming NUL and space padding.
fn read_fixed_strings(
    id: hdf5_sys::h5i::hid_t,
    n: usize,
    count: usize,
    is_attr: bool,
    escaped: &mut bool,
) -> hdf5::Result<Vec<String>> {
    use hdf5_sys::h5a::{H5Aget_type, H5Aread};
    use hdf5_sys::h5d::{H5Dget_type, H5Dread};
    use hdf5_sys::h5s::H5S_ALL;
    use hdf5_sys::h5t::H5Tclose;
    let mut buf = vec![0u8; n * count.max(1)];
    let rc = hdf5::sync::sync(|| unsafe {
        // SAFETY: buf holds count elements of the n-byte file type being read.
        let t = if is_attr {
            H5Aget_type(id)
        } else {
            H5Dget_type(id)
        };
        if t < 0 {
            return -1;
        }
        let rc = if is_attr {
            H5Aread(id, t, buf.as_mut_ptr().cast())
        } else {
            H5Dread(
                id,
                t,
                H5S_ALL,
                H5S_ALL,
                H5P_DEFAULT,
                buf.as_mut_ptr().cast(),
            )
        };
        H5Tclose(t);
        rc
    });
    if rc < 0 {
        return Err(hdf5::Error::from(
            "could not read fixed-length strings".to_string(),
        ));
    }
    Ok(buf
        .chunks(n.max(1))
        .map(|c| {
            let end = c
                .iter()
                .rposition(|&b| b != 0 && b != b' ')
                .map_or(0, |i| i + 1);
            text(&c[..end], escaped)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::scatter_chunk;

    #[test]
    fn scatter_merges_whole_trailing_axes() {
        // 5x2x3 array, chunks 2x2x3 (whole trailing axes): three chunks, the last one padded.
        let shape = [5usize, 2, 3];
        let chunk = [2usize, 2, 3];
        let want: Vec<u8> = (0..30).collect();
        let mut out = vec![0u8; 30];
        for o in [0usize, 2, 4] {
            let mut data = vec![77u8; 12];
            let n = (12).min(30 - o * 6);
            data[..n].copy_from_slice(&want[o * 6..o * 6 + n]);
            scatter_chunk(&mut out, &shape, &chunk, &[o as u64, 0, 0], &data);
        }
        assert_eq!(out, want);
    }

    #[test]
    fn scatter_handles_edge_chunks() {
        // 3x5 array, chunks 2x2: chunk (2,4) covers only element (2,4).
        let shape = [3usize, 5];
        let chunk = [2usize, 2];
        let mut out = vec![0u8; 15];
        for oi in (0..3).step_by(2) {
            for oj in (0..5).step_by(2) {
                let mut data = vec![0u8; 4];
                for a in 0..2 {
                    for b in 0..2 {
                        let (i, j) = (oi + a, oj + b);
                        data[a * 2 + b] = if i < 3 && j < 5 {
                            (i * 5 + j) as u8
                        } else {
                            99
                        };
                    }
                }
                scatter_chunk(&mut out, &shape, &chunk, &[oi as u64, oj as u64], &data);
            }
        }
        assert_eq!(out, (0..15).collect::<Vec<u8>>());
    }
}
