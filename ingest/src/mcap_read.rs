//! Reading MCAP files at the record level (the `mcap` crate): the record stream as the MCAP
//! conformance suite defines it, and `ptpdata mcap info` — channels, schemas, counts and rates.
//!
//! This is the foundation the MCAP source builds on (message decoding and topic alignment come
//! on top). Messages are read by a linear scan with chunks unpacked, so files without a summary
//! section (streamed recordings, crashed writers) are read the same way; damage is an error
//! naming the file, never a panic.
//!
//! Recordings are often larger than RAM, so a file is never read into memory whole: it is
//! memory-mapped ([`McapFile`]), the scan copies one record (at most one chunk) at a time out of
//! the map, and the pages it has passed are handed back to the kernel every
//! [`RELEASE_EVERY`] bytes (`madvise(DONTNEED)`), so resident memory stays at about one chunk
//! plus that window however long the file is. `mcap info` reads the summary section (statistics,
//! chunk and message indexes: a few pages at the end and beside each chunk) when the file has
//! one, and scans only when it does not.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ptpdata_schemas::ByteProgress;

use mcap::records::Record;
use serde::Serialize;
use serde_json::{json, Value};

/// MCAP reading failed.
#[derive(Debug, thiserror::Error)]
#[error("{}: {why}", file.display())]
pub struct McapError {
    /// The file.
    pub file: PathBuf,
    /// What went wrong.
    pub why: String,
}

/// Bytes a scan passes before it hands the pages behind it back to the kernel.
pub const RELEASE_EVERY: usize = 64 << 20;

/// An MCAP file opened for reading: memory-mapped, so only the pages a reader touches are read,
/// and those a scan has passed can be dropped again.
///
/// The map assumes the file is not truncated while it is read (a recording still being written
/// should be copied or finished first): a page that vanished would fault (`SIGBUS`).
pub struct McapFile {
    path: PathBuf,
    map: Option<memmap2::Mmap>,
}

impl McapFile {
    /// Opens and maps `path`.
    pub fn open(path: &Path) -> Result<Self, McapError> {
        let err = |e: std::io::Error| McapError {
            file: path.to_path_buf(),
            why: e.to_string(),
        };
        let f = std::fs::File::open(path).map_err(err)?;
        let len = f.metadata().map_err(err)?.len();
        // A zero-length map is an error on some systems; an empty file is simply no bytes.
        let map = if len == 0 {
            None
        } else {
            // SAFETY: the map is read-only and private; see the type's note on truncation.
            Some(unsafe { memmap2::Mmap::map(&f) }.map_err(err)?)
        };
        Ok(McapFile {
            path: path.to_path_buf(),
            map,
        })
    }

    /// The file's bytes.
    pub fn bytes(&self) -> &[u8] {
        self.map.as_deref().unwrap_or(&[])
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A scan over the file that hands the pages it passed back to the kernel.
    pub fn records(&self) -> FlatRecords<'_> {
        let mut r = FlatRecords::new(&self.path, self.bytes());
        r.release = Some(self);
        r
    }

    /// Drops the resident pages of `from..to` (whole pages inside it); a later read faults them
    /// in again from the file. Best effort.
    fn release(&self, from: usize, to: usize) {
        let Some(map) = &self.map else { return };
        let page = 4096;
        let (a, b) = (from.div_ceil(page) * page, to / page * page);
        if b > a {
            // SAFETY: the map is a private read-only file mapping: dropped pages are read back
            // from the file on the next access, and nothing here holds a reference into them
            // (the scan copied every record out of the map).
            let _ =
                unsafe { map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, a, b - a) };
        }
    }
}

/// The most a chunk may declare as its uncompressed size: 250× the file (zstd and lz4 on robot
/// data stay far below that), at least 16 MiB. A damaged or hostile size field is an error here
/// instead of an allocation of whatever the field says.
pub fn chunk_size_limit(file_len: usize) -> u64 {
    (file_len as u64).saturating_mul(250).max(16 << 20)
}

/// Every record of an MCAP file in file order, each chunk replaced by the records inside it,
/// with every length the file declares bounded before anything is allocated: a record can be no
/// longer than the file, a chunk no larger than [`chunk_size_limit`] unpacked. The `mcap` crate's
/// own `ChunkFlattener` sets no such limit, so a flipped size field became an allocation of
/// exabytes (abort) or a capacity overflow (panic).
pub struct FlatRecords<'a> {
    file: &'a Path,
    buf: &'a [u8],
    reader: mcap::sans_io::LinearReader,
    pending: std::collections::VecDeque<Record<'static>>,
    limit: u64,
    /// Bytes of the whole file (for messages).
    len: usize,
    done: bool,
    /// Chunks met so far.
    pub chunks: u64,
    /// Their compressions, in order of first appearance (empty string: none).
    pub compressions: Vec<String>,
    /// The mapped file whose passed pages are released, if any.
    release: Option<&'a McapFile>,
    /// Bytes consumed, and released, so far.
    consumed: usize,
    released: usize,
    progress: Option<&'a dyn ByteProgress>,
}

impl<'a> FlatRecords<'a> {
    /// Reads `buf`, the bytes of `file` (named in errors).
    pub fn new(file: &'a Path, buf: &'a [u8]) -> Self {
        let opts = mcap::sans_io::LinearReaderOptions::default()
            .with_emit_chunks(true)
            .with_record_length_limit(buf.len());
        FlatRecords {
            file,
            buf,
            reader: mcap::sans_io::LinearReader::new_with_options(opts),
            pending: Default::default(),
            limit: chunk_size_limit(buf.len()),
            len: buf.len(),
            done: false,
            chunks: 0,
            compressions: Vec::new(),
            release: None,
            consumed: 0,
            released: 0,
            progress: None,
        }
    }

    /// Reports the bytes scanned to `progress` (the file's length in all).
    pub fn with_progress(mut self, progress: &'a dyn ByteProgress) -> Self {
        progress.start(self.len as u64);
        self.progress = Some(progress);
        self
    }

    fn fail(&mut self, why: String) -> Option<Result<Record<'static>, McapError>> {
        self.done = true;
        self.pending.clear();
        Some(Err(McapError {
            file: self.file.to_path_buf(),
            why,
        }))
    }
}

impl Iterator for FlatRecords<'_> {
    type Item = Result<Record<'static>, McapError>;

    fn next(&mut self) -> Option<Self::Item> {
        use mcap::sans_io::LinearReadEvent;
        if let Some(r) = self.pending.pop_front() {
            return Some(Ok(r));
        }
        if self.done {
            return None;
        }
        loop {
            let rec = match self.reader.next_event()? {
                Err(e) => {
                    let why = format!("not a readable MCAP file: {e}");
                    return self.fail(why);
                }
                Ok(LinearReadEvent::ReadRequest(need)) => {
                    let len = need.min(self.buf.len());
                    self.reader.insert(len).copy_from_slice(&self.buf[..len]);
                    self.reader.notify_read(len);
                    self.buf = &self.buf[len..];
                    self.consumed += len;
                    if let Some(p) = self.progress {
                        p.advance(len as u64);
                    }
                    if let Some(f) = self.release {
                        if self.consumed - self.released >= RELEASE_EVERY {
                            f.release(self.released, self.consumed);
                            self.released = self.consumed;
                        }
                    }
                    continue;
                }
                Ok(LinearReadEvent::Record { data, opcode }) => {
                    if let Err(why) = check_record(opcode, data) {
                        return self.fail(why);
                    }
                    match mcap::parse_record(opcode, data) {
                        Ok(r) => r.into_owned(),
                        Err(e) => {
                            let why = format!("not a readable MCAP file: {e}");
                            return self.fail(why);
                        }
                    }
                }
            };
            let Record::Chunk { header, data } = rec else {
                return Some(Ok(rec));
            };
            self.chunks += 1;
            if !self.compressions.contains(&header.compression) {
                self.compressions.push(header.compression.clone());
            }
            if header.uncompressed_size > self.limit {
                let why = format!(
                    "a chunk declares {} bytes uncompressed, more than the {} this reader allows                      for a file of {} bytes (damaged size field?)",
                    header.uncompressed_size,
                    self.limit,
                    self.len
                );
                return self.fail(why);
            }
            match unpack_chunk(&header, &data) {
                Ok(records) => self.pending.extend(records),
                Err(why) => return self.fail(why),
            }
            if let Some(r) = self.pending.pop_front() {
                return Some(Ok(r));
            }
        }
    }
}

/// Checks every length prefix inside a record body against the bytes that are left, walking the
/// record's layout (MCAP spec, by opcode), before `mcap::parse_record` sees it: that parser
/// reserves whatever a string's or a byte array's u32/u64 length says (a flipped length in a
/// Channel's topic became a 1.7 GB allocation under the fuzzer). Unknown opcodes pass: the parser
/// does not look inside them.
pub fn check_record(op: u8, body: &[u8]) -> Result<(), String> {
    struct C<'a>(&'a [u8], &'static str);
    impl<'a> C<'a> {
        fn take(&mut self, n: u64, what: &str) -> Result<&'a [u8], String> {
            if n > self.0.len() as u64 {
                return Err(format!(
                    "a {} record's {what} declares {n} bytes, but only {} remain in the record",
                    self.1,
                    self.0.len()
                ));
            }
            let (a, b) = self.0.split_at(n as usize);
            self.0 = b;
            Ok(a)
        }
        fn fixed(&mut self, n: u64) -> Result<(), String> {
            self.take(n, "fixed fields").map(|_| ())
        }
        fn len32(&mut self, what: &str) -> Result<u64, String> {
            let b = self.take(4, what)?;
            Ok(u32::from_le_bytes(b.try_into().expect("4 bytes")) as u64)
        }
        fn len64(&mut self, what: &str) -> Result<u64, String> {
            let b = self.take(8, what)?;
            Ok(u64::from_le_bytes(b.try_into().expect("8 bytes")))
        }
        fn string(&mut self, what: &str) -> Result<(), String> {
            let n = self.len32(what)?;
            self.take(n, what).map(|_| ())
        }
        fn bytes32(&mut self, what: &str) -> Result<(), String> {
            self.string(what)
        }
        /// A u32-length-prefixed array of fixed-size entries: the length must be a whole
        /// number of entries, or the `mcap` crate's parser reads the last one past the array
        /// and every field after it from the wrong place (a 1.2 GB string length, found by the
        /// fuzzer in a ChunkIndex).
        fn entries32(&mut self, what: &str, size: u64) -> Result<(), String> {
            let n = self.len32(what)?;
            if n % size != 0 {
                return Err(format!(
                    "a {} record's {what} is {n} bytes, not a whole number of {size}-byte entries",
                    self.1
                ));
            }
            self.take(n, what).map(|_| ())
        }
        fn bytes64(&mut self, what: &str) -> Result<(), String> {
            let n = self.len64(what)?;
            self.take(n, what).map(|_| ())
        }
        fn string_map(&mut self, what: &str) -> Result<(), String> {
            let n = self.len32(what)?;
            let kind = self.1;
            let mut inner = C(self.take(n, what)?, kind);
            while !inner.0.is_empty() {
                inner.string(what)?;
                inner.string(what)?;
            }
            Ok(())
        }
    }
    let name = match op {
        0x01 => "Header",
        0x03 => "Schema",
        0x04 => "Channel",
        0x06 => "Chunk",
        0x07 => "MessageIndex",
        0x08 => "ChunkIndex",
        0x09 => "Attachment",
        0x0A => "AttachmentIndex",
        0x0B => "Statistics",
        0x0C => "Metadata",
        0x0D => "MetadataIndex",
        _ => return Ok(()),
    };
    let mut c = C(body, name);
    match op {
        0x01 => {
            c.string("profile")?;
            c.string("library")?;
        }
        0x03 => {
            c.fixed(2)?;
            c.string("name")?;
            c.string("encoding")?;
            c.bytes32("data")?;
        }
        0x04 => {
            c.fixed(4)?;
            c.string("topic")?;
            c.string("message encoding")?;
            c.string_map("metadata")?;
        }
        0x06 => {
            c.fixed(28)?;
            c.string("compression")?;
            c.bytes64("records")?;
        }
        0x07 => {
            c.fixed(2)?;
            c.entries32("records", 16)?;
        }
        0x08 => {
            c.fixed(32)?;
            c.entries32("message index offsets", 10)?;
            c.fixed(8)?;
            c.string("compression")?;
        }
        0x09 => {
            c.fixed(16)?;
            c.string("name")?;
            c.string("media type")?;
            c.bytes64("data")?;
            // The CRC after the data: the `mcap` crate slices `body[..len - 4]` without checking
            // (a slice panic, found by the fuzzer).
            c.take(4, "crc")?;
        }
        0x0A => {
            c.fixed(40)?;
            c.string("name")?;
            c.string("media type")?;
        }
        0x0B => {
            c.fixed(42)?;
            c.entries32("channel message counts", 10)?;
        }
        0x0C => {
            c.string("name")?;
            c.string_map("metadata")?;
        }
        0x0D => {
            c.fixed(16)?;
            c.string("name")?;
        }
        _ => {}
    }
    Ok(())
}

/// The records inside a chunk: decompressed into a buffer of exactly the declared size (which the
/// caller has bounded), CRC-checked, and split with every record length checked against what is
/// left. The `mcap` crate's `ChunkReader` instead reserved whatever an inner length field said.
fn unpack_chunk(
    header: &mcap::records::ChunkHeader,
    data: &[u8],
) -> Result<Vec<Record<'static>>, String> {
    use std::io::Read;
    let size = header.uncompressed_size as usize;
    let raw = match header.compression.as_str() {
        "" => data.to_vec(),
        "zstd" => zstd::bulk::decompress(data, size)
            .map_err(|e| format!("a zstd chunk does not decompress to its {size} bytes: {e}"))?,
        "lz4" => {
            let mut out = Vec::with_capacity(size);
            lz4::Decoder::new(data)
                .and_then(|d| d.take(size as u64 + 1).read_to_end(&mut out))
                .map_err(|e| format!("an lz4 chunk does not decompress: {e}"))?;
            out
        }
        other => {
            return Err(format!(
                "a chunk is compressed with {other:?}; expected zstd, lz4 or none"
            ))
        }
    };
    if raw.len() != size {
        return Err(format!(
            "a chunk holds {} bytes uncompressed, but declares {size}",
            raw.len()
        ));
    }
    if header.uncompressed_crc != 0 && crc32fast::hash(&raw) != header.uncompressed_crc {
        return Err("a chunk's CRC does not match its contents (damaged file)".into());
    }
    let mut out = Vec::new();
    let mut at = 0usize;
    while at < raw.len() {
        let Some(head) = raw.get(at..at + 9) else {
            return Err("a chunk ends inside a record header".into());
        };
        let op = head[0];
        let len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes"));
        let body = at + 9;
        if len > (raw.len() - body) as u64 {
            return Err(format!(
                "a record inside a chunk declares {len} bytes, but only {} remain",
                raw.len() - body
            ));
        }
        let end = body + len as usize;
        check_record(op, &raw[body..end])?;
        let rec = mcap::parse_record(op, &raw[body..end])
            .map_err(|e| format!("not a readable MCAP file: {e}"))?;
        out.push(rec.into_owned());
        at = end;
    }
    Ok(out)
}

fn s<T: ToString>(v: T) -> Value {
    Value::String(v.to_string())
}

fn bytes(b: &[u8]) -> Value {
    Value::Array(b.iter().map(s).collect())
}

fn map<K: ToString, V: ToString>(m: &BTreeMap<K, V>) -> Value {
    Value::Object(
        m.iter()
            .map(|(k, v)| (k.to_string(), s(v.to_string())))
            .collect(),
    )
}

fn rec(kind: &str, mut fields: Vec<(&str, Value)>) -> Value {
    fields.sort_by(|a, b| a.0.cmp(b.0));
    json!({
        "type": kind,
        "fields": fields.into_iter().map(|(k, v)| json!([k, v])).collect::<Vec<_>>(),
    })
}

/// The record stream of an MCAP file in the conformance suite's form: every record in file
/// order with chunks replaced by the records inside them and message indexes left out; each
/// record `{"type", "fields": [[name, value], …]}` with fields sorted by name, integers as
/// strings, byte fields as lists of strings, maps as objects.
pub fn record_stream(file: &Path, buf: &[u8]) -> Result<Vec<Value>, McapError> {
    let mut out = Vec::new();
    for r in FlatRecords::new(file, buf) {
        let r = r?;
        let v = match r {
            Record::Header(h) => rec(
                "Header",
                vec![("library", s(h.library)), ("profile", s(h.profile))],
            ),
            Record::Footer(f) => rec(
                "Footer",
                vec![
                    ("summary_crc", s(f.summary_crc)),
                    ("summary_offset_start", s(f.summary_offset_start)),
                    ("summary_start", s(f.summary_start)),
                ],
            ),
            Record::Schema { header, data } => rec(
                "Schema",
                vec![
                    ("data", bytes(&data)),
                    ("encoding", s(header.encoding)),
                    ("id", s(header.id)),
                    ("name", s(header.name)),
                ],
            ),
            Record::Channel(c) => rec(
                "Channel",
                vec![
                    ("id", s(c.id)),
                    ("message_encoding", s(c.message_encoding)),
                    ("metadata", map(&c.metadata)),
                    ("schema_id", s(c.schema_id)),
                    ("topic", s(c.topic)),
                ],
            ),
            Record::Message { header, data } => rec(
                "Message",
                vec![
                    ("channel_id", s(header.channel_id)),
                    ("data", bytes(&data)),
                    ("log_time", s(header.log_time)),
                    ("publish_time", s(header.publish_time)),
                    ("sequence", s(header.sequence)),
                ],
            ),
            Record::Chunk { .. } | Record::MessageIndex(_) | Record::Unknown { .. } => continue,
            Record::ChunkIndex(c) => rec(
                "ChunkIndex",
                vec![
                    ("chunk_length", s(c.chunk_length)),
                    ("chunk_start_offset", s(c.chunk_start_offset)),
                    ("compressed_size", s(c.compressed_size)),
                    ("compression", s(c.compression)),
                    ("message_end_time", s(c.message_end_time)),
                    ("message_index_length", s(c.message_index_length)),
                    ("message_index_offsets", map(&c.message_index_offsets)),
                    ("message_start_time", s(c.message_start_time)),
                    ("uncompressed_size", s(c.uncompressed_size)),
                ],
            ),
            Record::Attachment { header, data, .. } => rec(
                "Attachment",
                vec![
                    ("create_time", s(header.create_time)),
                    ("data", bytes(&data)),
                    ("log_time", s(header.log_time)),
                    ("media_type", s(header.media_type)),
                    ("name", s(header.name)),
                ],
            ),
            Record::AttachmentIndex(a) => rec(
                "AttachmentIndex",
                vec![
                    ("create_time", s(a.create_time)),
                    ("data_size", s(a.data_size)),
                    ("length", s(a.length)),
                    ("log_time", s(a.log_time)),
                    ("media_type", s(a.media_type)),
                    ("name", s(a.name)),
                    ("offset", s(a.offset)),
                ],
            ),
            Record::Statistics(st) => rec(
                "Statistics",
                vec![
                    ("attachment_count", s(st.attachment_count)),
                    ("channel_count", s(st.channel_count)),
                    ("channel_message_counts", map(&st.channel_message_counts)),
                    ("chunk_count", s(st.chunk_count)),
                    ("message_count", s(st.message_count)),
                    ("message_end_time", s(st.message_end_time)),
                    ("message_start_time", s(st.message_start_time)),
                    ("metadata_count", s(st.metadata_count)),
                    ("schema_count", s(st.schema_count)),
                ],
            ),
            Record::Metadata(m) => rec(
                "Metadata",
                vec![("metadata", map(&m.metadata)), ("name", s(m.name))],
            ),
            Record::MetadataIndex(m) => rec(
                "MetadataIndex",
                vec![
                    ("length", s(m.length)),
                    ("name", s(m.name)),
                    ("offset", s(m.offset)),
                ],
            ),
            Record::SummaryOffset(o) => rec(
                "SummaryOffset",
                vec![
                    ("group_length", s(o.group_length)),
                    ("group_opcode", s(o.group_opcode)),
                    ("group_start", s(o.group_start)),
                ],
            ),
            Record::DataEnd(d) => rec("DataEnd", vec![("data_section_crc", s(d.data_section_crc))]),
        };
        out.push(v);
    }
    Ok(out)
}

/// One channel of `ptpdata mcap info`.
#[derive(Clone, Debug, Serialize)]
pub struct ChannelInfo {
    /// Channel id.
    pub id: u16,
    /// Topic.
    pub topic: String,
    /// Message encoding (`cdr`, `json`, `protobuf`, `ros1`, …).
    pub message_encoding: String,
    /// Schema name (`sensor_msgs/msg/JointState`, …), if any.
    pub schema: Option<String>,
    /// Schema encoding (`ros2msg`, `jsonschema`, `protobuf`, …), if any.
    pub schema_encoding: Option<String>,
    /// Messages on it.
    pub messages: u64,
    /// First and last log time (ns).
    pub log_time: Option<(u64, u64)>,
    /// Mean rate over its own span, Hz.
    pub rate_hz: Option<f64>,
}

/// `ptpdata mcap info FILE`.
#[derive(Clone, Debug, Serialize)]
pub struct McapInfo {
    /// The file.
    pub file: PathBuf,
    /// Its size.
    pub bytes: u64,
    /// Header profile (`ros2`, …).
    pub profile: String,
    /// Header library.
    pub library: String,
    /// All messages.
    pub messages: u64,
    /// First and last log time (ns).
    pub log_time: Option<(u64, u64)>,
    /// Chunks, and their compressions.
    pub chunks: u64,
    /// Compression names used by the chunks (empty string: none).
    pub compressions: Vec<String>,
    /// Channels by id.
    pub channels: Vec<ChannelInfo>,
    /// Attachments.
    pub attachments: u64,
    /// Metadata records.
    pub metadata: u64,
    /// How the numbers were read: `summary` (the file's statistics and indexes) or `scan`
    /// (every record, chunks unpacked: a file without a usable summary).
    pub read_from: &'static str,
}

/// Summarises a file: from its summary section when it has a usable one, else (no summary, one
/// that leaves numbers out, or a damaged one) by a scan.
pub fn info(file: &Path) -> Result<McapInfo, McapError> {
    info_with_progress(file, &ptpdata_schemas::NoProgress)
}

/// [`info`], reporting a scan's progress (a summary is read at once).
pub fn info_with_progress(file: &Path, progress: &dyn ByteProgress) -> Result<McapInfo, McapError> {
    let m = McapFile::open(file)?;
    // A summary that cannot be read (damaged, or not what its footer says) is no reason to
    // refuse a file whose records may be fine: the scan decides then, and reports their damage.
    if let Ok(Some(i)) = info_from_summary(file, m.bytes()) {
        return Ok(i);
    }
    let mut records = m.records().with_progress(progress);
    info_scan(file, &mut records)
}

/// The Footer's place: the last record before the closing magic (opcode, length, 20 bytes).
const FOOTER_LEN: usize = 1 + 8 + 20;
const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// The record at `at` of `buf`, bounded and checked like every other record here.
fn record_at(buf: &[u8], at: u64) -> Result<(Record<'static>, u64), String> {
    let at = usize::try_from(at).map_err(|_| "an offset beyond the file".to_string())?;
    let head = buf
        .get(at..at.saturating_add(9))
        .ok_or_else(|| format!("an index points at offset {at}, past the end of the file"))?;
    let op = head[0];
    let len = u64::from_le_bytes(head[1..9].try_into().expect("8 bytes"));
    let body = at + 9;
    if len > (buf.len() - body) as u64 {
        return Err(format!(
            "a record at offset {at} declares {len} bytes, but only {} remain",
            buf.len() - body
        ));
    }
    let end = body + len as usize;
    check_record(op, &buf[body..end])?;
    let r = mcap::parse_record(op, &buf[body..end])
        .map_err(|e| format!("not a readable MCAP file: {e}"))?;
    Ok((r.into_owned(), end as u64))
}

/// [`info`] from the summary section alone: `None` when the file has none, or one that cannot
/// give every number a scan would (no statistics, messages outside chunks, chunks without
/// message indexes) — the caller scans then. A summary that is there but damaged is an error.
pub fn info_from_summary(file: &Path, buf: &[u8]) -> Result<Option<McapInfo>, McapError> {
    let bad = |why: String| McapError {
        file: file.to_path_buf(),
        why: format!("summary section: {why}"),
    };
    if buf.len() < 2 * MAGIC.len() + FOOTER_LEN || !buf.starts_with(MAGIC) || !buf.ends_with(MAGIC)
    {
        return Ok(None);
    }
    let footer_at = buf.len() - MAGIC.len() - FOOTER_LEN;
    let Ok((Record::Footer(footer), _)) = record_at(buf, footer_at as u64) else {
        return Ok(None);
    };
    if footer.summary_start == 0 {
        return Ok(None);
    }
    let (mut stats, mut chunk_indexes) = (None, Vec::new());
    let (mut schemas, mut channels) = (BTreeMap::new(), BTreeMap::new());
    let end = if footer.summary_offset_start != 0 {
        footer.summary_offset_start
    } else {
        footer_at as u64
    };
    let mut at = footer.summary_start;
    while at < end {
        let (r, next) = record_at(buf, at).map_err(bad)?;
        match r {
            Record::Statistics(st) => stats = Some(st),
            Record::ChunkIndex(c) => chunk_indexes.push(c),
            Record::Schema { header, .. } => {
                schemas.insert(header.id, (header.name, header.encoding));
            }
            Record::Channel(c) => {
                channels.entry(c.id).or_insert(c);
            }
            _ => {}
        }
        at = next;
    }
    let Some(stats) = stats else { return Ok(None) };
    if (stats.message_count > 0 && chunk_indexes.is_empty())
        || stats.chunk_count as usize != chunk_indexes.len()
        || stats.channel_count as usize > channels.len()
        || stats.schema_count as usize > schemas.len()
    {
        // Messages outside chunks (no index: only a scan finds their times), or a summary that
        // leaves out chunk indexes, channels or schemas the statistics count.
        return Ok(None);
    }
    let (attachments, metadata) = (stats.attachment_count as u64, stats.metadata_count as u64);
    let (header, _) = record_at(buf, MAGIC.len() as u64).map_err(bad)?;
    let Record::Header(header) = header else {
        return Err(bad("the file does not start with a Header record".into()));
    };
    let mut out = McapInfo {
        file: file.to_path_buf(),
        bytes: buf.len() as u64,
        profile: header.profile,
        library: header.library,
        messages: 0,
        log_time: None,
        chunks: chunk_indexes.len() as u64,
        compressions: Vec::new(),
        channels: Vec::new(),
        attachments,
        metadata,
        read_from: "summary",
    };
    let mut per: BTreeMap<u16, ChannelInfo> = channels
        .into_values()
        .map(|c| {
            let sch = schemas.get(&c.schema_id).cloned();
            (
                c.id,
                ChannelInfo {
                    id: c.id,
                    topic: c.topic,
                    message_encoding: c.message_encoding,
                    schema: sch.as_ref().map(|s| s.0.clone()),
                    schema_encoding: sch.map(|s| s.1),
                    messages: 0,
                    log_time: None,
                    rate_hz: None,
                },
            )
        })
        .collect();
    for c in &chunk_indexes {
        if !out.compressions.contains(&c.compression) {
            out.compressions.push(c.compression.clone());
        }
        for (&ch, &offset) in &c.message_index_offsets {
            let (r, _) = record_at(buf, offset).map_err(bad)?;
            let Record::MessageIndex(mi) = r else {
                return Err(bad(format!(
                    "the chunk index of the chunk at {} points at a record that is not a \
                     message index for channel {ch}",
                    c.chunk_start_offset
                )));
            };
            let Some(info) = per.get_mut(&mi.channel_id) else {
                return Err(bad(format!(
                    "a message index names channel {}, which the summary does not list",
                    mi.channel_id
                )));
            };
            for e in &mi.records {
                info.messages += 1;
                out.messages += 1;
                widen(&mut info.log_time, e.log_time);
                widen(&mut out.log_time, e.log_time);
            }
        }
    }
    if out.messages != stats.message_count {
        // Indexes that do not add up to the statistics (chunks without message indexes,
        // messages outside chunks): the records decide instead.
        return Ok(None);
    }
    set_rates(&mut per);
    out.channels = per.into_values().collect();
    Ok(Some(out))
}

fn widen(span: &mut Option<(u64, u64)>, t: u64) {
    *span = Some(span.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
}

fn set_rates(channels: &mut BTreeMap<u16, ChannelInfo>) {
    for c in channels.values_mut() {
        c.rate_hz = c.log_time.and_then(|(a, b)| {
            (b > a && c.messages > 1).then(|| (c.messages - 1) as f64 / ((b - a) as f64 * 1e-9))
        });
    }
}

/// [`info`] by a scan of every record, chunks unpacked.
pub fn info_scan(file: &Path, records: &mut FlatRecords<'_>) -> Result<McapInfo, McapError> {
    let mut out = McapInfo {
        file: file.to_path_buf(),
        bytes: records.len as u64,
        profile: String::new(),
        library: String::new(),
        messages: 0,
        log_time: None,
        chunks: 0,
        compressions: Vec::new(),
        channels: Vec::new(),
        attachments: 0,
        metadata: 0,
        read_from: "scan",
    };
    let mut schemas: BTreeMap<u16, (String, String)> = BTreeMap::new();
    let mut channels: BTreeMap<u16, ChannelInfo> = BTreeMap::new();
    // one linear pass; each chunk's records are read where the chunk is met
    let mut visit = |r: Record, out: &mut McapInfo| match r {
        Record::Header(h) => {
            out.profile = h.profile;
            out.library = h.library;
        }
        Record::Schema { header, .. } => {
            schemas.insert(header.id, (header.name, header.encoding));
        }
        Record::Channel(c) => {
            let sch = schemas.get(&c.schema_id).cloned();
            channels.entry(c.id).or_insert(ChannelInfo {
                id: c.id,
                topic: c.topic,
                message_encoding: c.message_encoding,
                schema: sch.as_ref().map(|s| s.0.clone()),
                schema_encoding: sch.map(|s| s.1),
                messages: 0,
                log_time: None,
                rate_hz: None,
            });
        }
        Record::Message { header, .. } => {
            out.messages += 1;
            widen(&mut out.log_time, header.log_time);
            if let Some(c) = channels.get_mut(&header.channel_id) {
                c.messages += 1;
                widen(&mut c.log_time, header.log_time);
            }
        }
        Record::Attachment { .. } => out.attachments += 1,
        Record::Metadata(_) => out.metadata += 1,
        _ => {}
    };
    for r in records.by_ref() {
        visit(r?, &mut out);
    }
    out.chunks = records.chunks;
    out.compressions = records.compressions.clone();
    set_rates(&mut channels);
    out.channels = channels.into_values().collect();
    Ok(out)
}

/// One decoded message.
#[derive(Clone, Debug)]
pub struct Decoded {
    /// Topic.
    pub topic: String,
    /// Log time (ns).
    pub log_time: u64,
    /// Publish time (ns).
    pub publish_time: u64,
    /// The message.
    pub value: crate::ros2msg::RosValue,
    /// Its place among its topic's messages in file order (0, 1, …).
    pub ordinal: usize,
}

/// How a channel's messages are decoded.
enum Codec {
    Cdr(std::sync::Arc<crate::ros2msg::Schema>),
    Json,
    Protobuf(prost_reflect::MessageDescriptor),
}

/// A protobuf value as a [`RosValue`](crate::ros2msg::RosValue): messages become structs (every
/// field, unset ones at their defaults, as protobuf readers see them), repeated fields arrays,
/// enums their numbers, maps structs keyed by the map key's text.
fn proto_value(v: &prost_reflect::Value) -> crate::ros2msg::RosValue {
    use crate::ros2msg::RosValue as R;
    use prost_reflect::{MapKey, Value as P};
    match v {
        P::Bool(b) => R::Bool(*b),
        P::I32(i) => R::Int(*i as i64),
        P::I64(i) => R::Int(*i),
        P::U32(u) => R::UInt(*u as u64),
        P::U64(u) => R::UInt(*u),
        P::F32(f) => R::Float(*f as f64),
        P::F64(f) => R::Float(*f),
        P::String(s) => R::Str(s.clone()),
        P::Bytes(b) => R::Bytes(b.to_vec()),
        P::EnumNumber(n) => R::Int(*n as i64),
        P::Message(m) => proto_message(m),
        P::List(l) => R::Array(l.iter().map(proto_value).collect()),
        P::Map(m) => R::Struct(
            m.iter()
                .map(|(k, v)| {
                    let key = match k {
                        MapKey::Bool(b) => b.to_string(),
                        MapKey::I32(i) => i.to_string(),
                        MapKey::I64(i) => i.to_string(),
                        MapKey::U32(u) => u.to_string(),
                        MapKey::U64(u) => u.to_string(),
                        MapKey::String(s) => s.clone(),
                    };
                    (key, proto_value(v))
                })
                .collect(),
        ),
    }
}

/// The message type `name` of a serialized FileDescriptorSet (an MCAP `protobuf` schema).
pub fn protobuf_descriptor(
    set: &[u8],
    name: &str,
) -> Result<prost_reflect::MessageDescriptor, String> {
    // prost-reflect indexes out of bounds while describing some malformed sets (found by the
    // protobuf fuzz target): guarded, so that is an error too.
    let pool = ptpdata_schemas::guard(|| prost_reflect::DescriptorPool::decode(set))
        .and_then(|r| r.map_err(|e| e.to_string()))
        .map_err(|e| format!("schema {name}: not a FileDescriptorSet: {e}"))?;
    pool.get_message_by_name(name)
        .ok_or_else(|| format!("the FileDescriptorSet has no message {name}"))
}

/// Decodes one protobuf message of type `desc` into a [`RosValue`](crate::ros2msg::RosValue).
pub fn decode_protobuf(
    desc: &prost_reflect::MessageDescriptor,
    data: &[u8],
) -> Result<crate::ros2msg::RosValue, String> {
    ptpdata_schemas::guard(|| prost_reflect::DynamicMessage::decode(desc.clone(), data))
        .and_then(|r| r.map_err(|e| e.to_string()))
        .map(|m| proto_message(&m))
        .map_err(|e| format!("not a valid {} protobuf: {e}", desc.full_name()))
}

fn proto_message(m: &prost_reflect::DynamicMessage) -> crate::ros2msg::RosValue {
    use prost_reflect::ReflectMessage;
    crate::ros2msg::RosValue::Struct(
        m.descriptor()
            .fields()
            .map(|f| (f.name().to_string(), proto_value(&m.get_field(&f))))
            .collect(),
    )
}

/// Decodes the messages of `topics` (all when empty) in file order, calling `f` on each until it
/// returns false. Channels must be `cdr` with a `ros2msg` schema, `protobuf` with a
/// FileDescriptorSet schema, or `json`; any other encoding on a wanted topic is an error naming
/// the topic.
pub fn for_each_message(
    file: &Path,
    buf: &[u8],
    topics: &[String],
    f: &mut dyn FnMut(Decoded) -> bool,
) -> Result<(), McapError> {
    messages_of(
        file,
        FlatRecords::new(file, buf),
        topics,
        &mut |_, _| true,
        f,
    )
}

/// [`for_each_message`] over a mapped file, its passed pages released as the scan goes. `keep`
/// sees each message's topic and ordinal before it is decoded: a message it refuses is skipped
/// undecoded (the image pass of an episode wants a few frames of a long recording).
pub fn for_each_message_in(
    m: &McapFile,
    topics: &[String],
    keep: &mut dyn FnMut(&str, usize) -> bool,
    f: &mut dyn FnMut(Decoded) -> bool,
) -> Result<(), McapError> {
    messages_of(m.path(), m.records(), topics, keep, f)
}

fn messages_of(
    file: &Path,
    records: FlatRecords<'_>,
    topics: &[String],
    keep: &mut dyn FnMut(&str, usize) -> bool,
    f: &mut dyn FnMut(Decoded) -> bool,
) -> Result<(), McapError> {
    // Ordinals per topic name (two channels of one topic, a recorder restarted, count as one).
    let mut ordinals: std::collections::HashMap<String, usize> = Default::default();
    use crate::ros2msg::Schema;
    let mut schemas: BTreeMap<u16, (String, String, Vec<u8>)> = BTreeMap::new();
    let mut channels: BTreeMap<u16, Option<(String, Codec)>> = BTreeMap::new();
    let bad = |why: String| McapError {
        file: file.to_path_buf(),
        why,
    };
    for r in records {
        match r? {
            Record::Schema { header, data } => {
                schemas.insert(header.id, (header.name, header.encoding, data.into_owned()));
            }
            Record::Channel(c) => {
                if channels.contains_key(&c.id) {
                    continue;
                }
                if !topics.is_empty() && !topics.contains(&c.topic) {
                    channels.insert(c.id, None);
                    continue;
                }
                if c.message_encoding == "json" {
                    channels.insert(c.id, Some((c.topic.clone(), Codec::Json)));
                    continue;
                }
                let (name, enc, text) = schemas.get(&c.schema_id).ok_or_else(|| {
                    bad(format!(
                        "topic {}: schema {} is not defined before its channel",
                        c.topic, c.schema_id
                    ))
                })?;
                if c.message_encoding == "protobuf" && enc == "protobuf" {
                    let desc = protobuf_descriptor(text, name)
                        .map_err(|e| bad(format!("topic {}: {e}", c.topic)))?;
                    channels.insert(c.id, Some((c.topic.clone(), Codec::Protobuf(desc))));
                    continue;
                }
                if c.message_encoding != "cdr" || enc != "ros2msg" {
                    return Err(bad(format!(
                        "topic {}: message encoding {:?} with schema encoding {:?} is not supported \
                         (ptpdata decodes cdr messages with ros2msg schemas, protobuf messages \
                         with FileDescriptorSet schemas, and json messages)",
                        c.topic, c.message_encoding, enc
                    )));
                }
                let s = Schema::parse(name, &String::from_utf8_lossy(text))
                    .map_err(|e| bad(format!("topic {}: schema {name}: {e}", c.topic)))?;
                channels.insert(
                    c.id,
                    Some((c.topic.clone(), Codec::Cdr(std::sync::Arc::new(s)))),
                );
            }
            Record::Message { header, data } => {
                let Some(Some((topic, codec))) = channels.get(&header.channel_id) else {
                    continue;
                };
                let ordinal = {
                    let o = match ordinals.get_mut(topic.as_str()) {
                        Some(o) => o,
                        None => ordinals.entry(topic.clone()).or_insert(0),
                    };
                    *o += 1;
                    *o - 1
                };
                if !keep(topic, ordinal) {
                    continue;
                }
                let value = match codec {
                    Codec::Cdr(schema) => schema.decode(&data),
                    Codec::Json => serde_json::from_slice::<Value>(&data)
                        .map(|j| crate::ros2msg::RosValue::from_json(&j))
                        .map_err(|e| format!("not JSON: {e}")),
                    Codec::Protobuf(desc) => decode_protobuf(desc, &data),
                }
                .map_err(|e| {
                    bad(format!(
                        "topic {topic}: message at log time {}: {e}",
                        header.log_time
                    ))
                })?;
                let go = f(Decoded {
                    topic: topic.clone(),
                    log_time: header.log_time,
                    publish_time: header.publish_time,
                    value,
                    ordinal,
                });
                if !go {
                    return Ok(());
                }
            }
            _ => {}
        }
    }
    Ok(())
}
