//! Opening Parquet files that may be damaged or hostile.
//!
//! The `parquet` crate trusts its footer: a negative column offset or size, or a column chunk
//! past the end of the file, reaches an `assert!` or a slice index deep inside the reader (the
//! store fuzz target found `byte_range`'s "column start and length should not be negative").
//! Every reader of ptpdata opens Parquet through [`check_metadata`] first, so such a footer is an
//! error naming the file instead of a panic.

use std::fs::File;

use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::file::metadata::ParquetMetaData;
use parquet::file::reader::ChunkReader;

/// Checks the footer's row groups and column chunks against the file's length: offsets and
/// sizes non-negative, every column chunk inside the file, row counts non-negative.
pub fn check_metadata(meta: &ParquetMetaData, file_len: u64) -> Result<(), String> {
    for (g, rg) in meta.row_groups().iter().enumerate() {
        if rg.num_rows() < 0 {
            return Err(format!("row group {g} has {} rows", rg.num_rows()));
        }
        for (c, col) in rg.columns().iter().enumerate() {
            let start = col
                .dictionary_page_offset()
                .unwrap_or_else(|| col.data_page_offset());
            let (dp, len) = (col.data_page_offset(), col.compressed_size());
            let end = start.checked_add(len);
            if start < 0 || dp < 0 || len < 0 || end.is_none_or(|e| e as u64 > file_len) {
                return Err(format!(
                    "row group {g}, column {c}: the footer places the column at bytes {start}..{} \
                     of a {file_len}-byte file",
                    end.map_or("?".to_string(), |e| e.to_string())
                ));
            }
            if col.num_values() < 0 {
                return Err(format!(
                    "row group {g}, column {c}: {} values",
                    col.num_values()
                ));
            }
        }
    }
    Ok(())
}

/// [`ParquetRecordBatchReaderBuilder::try_new`] followed by [`check_metadata`]; the error is the
/// message to put after the file's name.
pub fn open(file: File) -> Result<ParquetRecordBatchReaderBuilder<File>, String> {
    open_reader(file)
}

/// [`open`] for any [`ChunkReader`] (a file, or bytes fetched from object storage).
pub fn open_reader<R: ChunkReader + 'static>(
    r: R,
) -> Result<ParquetRecordBatchReaderBuilder<R>, String> {
    let len = r.len();
    let b = ParquetRecordBatchReaderBuilder::try_new(r).map_err(|e| e.to_string())?;
    check_metadata(b.metadata(), len)?;
    Ok(b)
}

/// A Parquet file for the blocking reader: a local file, or the bytes of a remote one.
pub enum Blob {
    /// A local file.
    File(File),
    /// Bytes fetched whole.
    Mem(bytes::Bytes),
}

/// The reader [`Blob::get_read`] returns.
pub enum BlobRead {
    /// From a file.
    File(<File as ChunkReader>::T),
    /// From bytes.
    Mem(<bytes::Bytes as ChunkReader>::T),
}

impl std::io::Read for BlobRead {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        match self {
            BlobRead::File(r) => r.read(buf),
            BlobRead::Mem(r) => r.read(buf),
        }
    }
}

impl parquet::file::reader::Length for Blob {
    fn len(&self) -> u64 {
        match self {
            Blob::File(f) => parquet::file::reader::Length::len(f),
            Blob::Mem(b) => b.len() as u64,
        }
    }
}

impl ChunkReader for Blob {
    type T = BlobRead;

    fn get_read(&self, start: u64) -> parquet::errors::Result<BlobRead> {
        Ok(match self {
            Blob::File(f) => BlobRead::File(f.get_read(start)?),
            Blob::Mem(b) => BlobRead::Mem(b.get_read(start)?),
        })
    }

    fn get_bytes(&self, start: u64, length: usize) -> parquet::errors::Result<bytes::Bytes> {
        match self {
            Blob::File(f) => f.get_bytes(start, length),
            Blob::Mem(b) => b.get_bytes(start, length),
        }
    }
}

thread_local! {
    static GUARDED: std::cell::Cell<u32> = const { std::cell::Cell::new(0) };
}

/// Runs `f`, turning a panic inside it into `Err(message)`.
///
/// For third-party decoders that panic on damaged input instead of returning an error (the
/// `parquet` crate's "Decoder for dict should have been set" on a data page that claims a
/// dictionary the column chunk lacks; found by the store fuzz target). Footer checks
/// ([`check_metadata`]) catch what can be seen up front; this is the net under what cannot. While
/// `f` runs, the panic is not printed: the caller reports it as an error naming the file.
pub fn guard<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let prev = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if GUARDED.with(|g| g.get()) == 0 {
                prev(info);
            }
        }));
    });
    GUARDED.with(|g| g.set(g.get() + 1));
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    GUARDED.with(|g| g.set(g.get() - 1));
    r.map_err(|p| {
        let msg = p
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown panic".into());
        format!("the decoder failed on damaged data ({msg})")
    })
}
