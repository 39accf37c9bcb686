//! Entry points for fuzzing: each takes untrusted bytes and runs them through the same code a
//! user's file goes through, returning whatever error that code returns. None may panic, abort
//! or allocate without bound, whatever the bytes.
//!
//! `fuzz/` (a cargo-fuzz workspace, nightly) calls these from its targets, and the ordinary test
//! suite (stable) replays every committed input of `fuzz/regressions/` and `fuzz/seeds/` through
//! them (`ingest/tests/fuzz_regressions.rs`), so what the fuzzers found stays fixed without
//! nightly. Inputs that name several files (a LeRobot `meta/`, a zarr buffer, a store) are split
//! on [`SEP`]; the files are written into a per-process scratch directory, because the readers
//! take paths, as users' files do.

use std::path::{Path, PathBuf};

use ptpdata_schemas::Store;

use crate::source::{Source, SourceSettings};

/// Separates the files of a multi-file input.
pub const SEP: &[u8] = b"\n#####\n";

/// A fuzz entry point.
pub type Entry = fn(&[u8]);

/// The targets, by name (the `fuzz/fuzz_targets/NAME.rs` files and the corpus folders).
pub const TARGETS: &[(&str, Entry)] = &[
    ("mcap", mcap),
    ("ros2_cdr", ros2_cdr),
    ("protobuf", protobuf),
    ("mcap_mapping", mcap_mapping),
    ("lerobot_meta", lerobot_meta),
    ("zarr", zarr),
    ("store", store),
];

fn split(data: &[u8], n: usize) -> Vec<&[u8]> {
    let mut out = Vec::with_capacity(n);
    let mut rest = data;
    while out.len() + 1 < n {
        match rest.windows(SEP.len()).position(|w| w == SEP) {
            Some(i) => {
                out.push(&rest[..i]);
                rest = &rest[i + SEP.len()..];
            }
            None => break,
        }
    }
    out.push(rest);
    while out.len() < n {
        out.push(&[]);
    }
    out
}

/// A fresh scratch directory of this process for `target`.
fn scratch(target: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "ptpdata-fuzz-{}-{target}-{:?}",
        std::process::id(),
        std::thread::current().id()
    ));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch directory");
    d
}

fn put(root: &Path, rel: &str, bytes: &[u8]) {
    let p = root.join(rel);
    std::fs::create_dir_all(p.parent().expect("has a parent")).expect("scratch directory");
    std::fs::write(p, bytes).expect("scratch file");
}

/// An MCAP file: the record stream, `mcap info`'s pass, and every message decoded.
pub fn mcap(data: &[u8]) {
    let file = Path::new("fuzz.mcap");
    let _ = crate::mcap_read::record_stream(file, data);
    let _ = crate::mcap_read::info_from_summary(file, data);
    for r in crate::mcap_read::FlatRecords::new(file, data) {
        if r.is_err() {
            break;
        }
    }
    let _ = crate::mcap_read::for_each_message(file, data, &[], &mut |_| true);
}

/// ROS 2 schema texts the CDR target decodes against (its first byte picks one).
const ROS2_SCHEMAS: &[(&str, &str)] = &[
    (
        "sensor_msgs/msg/JointState",
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n\
         ================================================================================\nMSG: std_msgs/Header\n\
         builtin_interfaces/Time stamp\nstring frame_id\n\
         ================================================================================\nMSG: builtin_interfaces/Time\n\
         int32 sec\nuint32 nanosec\n",
    ),
    (
        "std_msgs/msg/Float64MultiArray",
        "std_msgs/MultiArrayLayout layout\nfloat64[] data\n\
         ================================================================================\nMSG: std_msgs/MultiArrayLayout\n\
         MultiArrayDimension[] dim\nuint32 data_offset\n\
         ================================================================================\nMSG: std_msgs/MultiArrayDimension\n\
         string label\nuint32 size\nuint32 stride\n",
    ),
    (
        "test_msgs/msg/Arrays",
        "bool[3] bool_values\nbyte[3] byte_values\nchar[3] char_values\nfloat32[3] float32_values\n\
         float64[3] float64_values\nint8[3] int8_values\nuint8[3] uint8_values\nint16[3] int16_values\n\
         uint16[3] uint16_values\nint32[3] int32_values\nuint32[3] uint32_values\nint64[3] int64_values\n\
         uint64[3] uint64_values\nstring[3] string_values\nint32[<=5] bounded\nstring<=4 short\n\
         uint8 CONST=7\n",
    ),
    (
        "sensor_msgs/msg/CompressedImage",
        "std_msgs/Header header\nstring format\nuint8[] data\n\
         ================================================================================\nMSG: std_msgs/Header\n\
         builtin_interfaces/Time stamp\nstring frame_id\n\
         ================================================================================\nMSG: builtin_interfaces/Time\n\
         int32 sec\nuint32 nanosec\n",
    ),
];

/// A CDR message against one of [`ROS2_SCHEMAS`] (first byte), then the image decoder on it.
pub fn ros2_cdr(data: &[u8]) {
    let Some((&pick, msg)) = data.split_first() else {
        return;
    };
    let (name, text) = ROS2_SCHEMAS[pick as usize % ROS2_SCHEMAS.len()];
    let schema = crate::ros2msg::Schema::parse(name, text).expect("the built-in schemas parse");
    if let Ok(v) = schema.decode(msg) {
        let _ = crate::source_mcap::decode_image(&v);
    }
}

/// `[u16 LE n][n bytes FileDescriptorSet][u8 m][m bytes message name][message]`.
pub fn protobuf(data: &[u8]) {
    let Some((n, rest)) = data.split_first_chunk::<2>() else {
        return;
    };
    let n = u16::from_le_bytes(*n) as usize;
    if rest.len() < n + 1 {
        return;
    }
    let (set, rest) = rest.split_at(n);
    let m = rest[0] as usize;
    if rest.len() < 1 + m {
        return;
    }
    let name = String::from_utf8_lossy(&rest[1..1 + m]);
    if let Ok(desc) = crate::mcap_read::protobuf_descriptor(set, &name) {
        let _ = crate::mcap_read::decode_protobuf(&desc, &rest[1 + m..]);
    }
}

/// A mapping file: first byte even → TOML, odd → JSON; the rest is its text.
pub fn mcap_mapping(data: &[u8]) {
    let Some((&kind, text)) = data.split_first() else {
        return;
    };
    let d = scratch("mapping");
    let p = d.join(if kind % 2 == 0 {
        "mapping.toml"
    } else {
        "mapping.json"
    });
    std::fs::write(&p, text).expect("scratch file");
    let _ = crate::source_mcap::Mapping::load(&p);
}

/// `meta/info.json`, `meta/episodes.jsonl`, `meta/tasks.jsonl`, `meta/episodes_stats.jsonl`
/// (split on [`SEP`]), opened as a LeRobot dataset without video and read.
pub fn lerobot_meta(data: &[u8]) {
    let p = split(data, 4);
    let d = scratch("lerobot");
    put(&d, "meta/info.json", p[0]);
    put(&d, "meta/episodes.jsonl", p[1]);
    put(&d, "meta/tasks.jsonl", p[2]);
    put(&d, "meta/episodes_stats.jsonl", p[3]);
    read_all(&crate::source_lerobot::LerobotSource, &d);
}

/// A zarr replay buffer: `data/action/.zarray`, its chunk, `meta/episode_ends/.zarray`, its
/// chunk (split on [`SEP`]); chunks are written under both 1-d and 2-d names.
pub fn zarr(data: &[u8]) {
    let p = split(data, 4);
    let d = scratch("zarr");
    put(&d, ".zgroup", br#"{"zarr_format": 2}"#);
    put(&d, "data/.zgroup", br#"{"zarr_format": 2}"#);
    put(&d, "meta/.zgroup", br#"{"zarr_format": 2}"#);
    put(&d, "data/action/.zarray", p[0]);
    put(&d, "data/action/0.0", p[1]);
    put(&d, "data/action/0", p[1]);
    put(&d, "meta/episode_ends/.zarray", p[2]);
    put(&d, "meta/episode_ends/0", p[3]);
    read_all(&crate::source_zarr::ZarrSource, &d);
    // The same parts as zarr v3 metadata and chunks (`zarr.json`, `c/` keys) …
    let d3 = scratch("zarr3");
    put(&d3, "data/action/zarr.json", p[0]);
    put(&d3, "data/action/c/0/0", p[1]);
    put(&d3, "meta/episode_ends/zarr.json", p[2]);
    put(&d3, "meta/episode_ends/c/0", p[3]);
    read_all(&crate::source_zarr::ZarrSource, &d3);
    // … and the whole input as a zip store.
    let z = scratch("zarrzip");
    put(&z, "buffer.zarr.zip", data);
    read_all(&crate::source_zarr::ZarrSource, &z.join("buffer.zarr.zip"));
}

/// Opens `dir` with `source` and reads its first episodes.
fn read_all(source: &dyn Source, dir: &Path) {
    let settings = SourceSettings {
        no_video: true,
        ..SourceSettings::default()
    };
    if let Ok(o) = source.open(dir, &settings) {
        let n = o.plan().episodes.len().min(4);
        for i in 0..n {
            let _ = o.read_episode(i);
        }
    }
}

/// A store's `manifest.json`, `stats.json`, `episodes.parquet` and first frame part (split on
/// [`SEP`]): opened the way readers and `validate` open it, statistics and episodes read.
pub fn store(data: &[u8]) {
    let p = split(data, 4);
    let d = scratch("store");
    put(&d, "manifest.json", p[0]);
    put(&d, "stats.json", p[1]);
    put(&d, "episodes.parquet", p[2]);
    put(&d, "frames/part-00000.parquet", p[3]);
    for s in [Store::open(&d), Store::open_unverified(&d)]
        .into_iter()
        .flatten()
    {
        let _ = s.stats();
        for i in 0..s.episodes().len().min(4) {
            let _ = s.read_episode(i);
        }
        let _ = ptpdata_schemas::validate(&s);
    }
}
