//! MCAP recordings → store episodes, through a mapping file.
//!
//! A robot log is a set of asynchronous topics, not a table of frames, so the user says what
//! a frame is: a mapping file (TOML, or JSON) names each feature's topic and field path, the
//! target `fps`, the clock (`log` time, which is usually the reliable one, or the message's
//! `header.stamp`), how old a message may be at a tick (`max_age`), and what an episode is (one
//! file each, or split on a time gap or on the messages of a marker topic):
//!
//! ```toml
//! fps = 10
//! time = "log"         # or "header"
//! max_age = 0.25       # seconds
//! [episodes]
//! split = "file"       # or { split = "gap", gap = 1.0 } / { split = "topic", topic = "/episode" }
//! [[features]]
//! name = "observation.state"
//! topic = "/joint_states"
//! field = "position"
//! [[features]]
//! name = "action"
//! topic = "/cmd"
//! field = "data"
//! kind = "action"
//! [[features]]
//! name = "observation.images.top"
//! topic = "/camera/top/compressed"   # sensor_msgs/CompressedImage, Image, foxglove images
//! ```
//!
//! A feature may set its own `time` (a topic without headers in a recording aligned on header
//! stamps). Alignment is **as-of**: at each tick `t = start + k / fps` every feature takes the latest
//! message at or before `t`; a tick where some feature has no message yet, or only one older
//! than `max_age`, is dropped (stale). The sync report — per feature the p50/p95/max lag of the
//! messages used and the ticks it made stale — is printed by the CLI and stored in the manifest
//! under `env.mcap.sync_report`, next to the mapping itself.
//!
//! Low-dim values are decoded once at open (they are small); images are decoded per episode on a
//! second pass over the file, only for the messages the kept ticks use.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use ptpdata_schemas::{DType, EpisodeData, Feature, FeatureKind, SourceInfo, Values};
use serde::{Deserialize, Serialize};
use serde_json::Value as Json;

use crate::mcap_read::{for_each_message_in, Decoded};
use crate::ros2msg::RosValue;
use crate::source::{DatasetPlan, EpisodePlan, OpenedSource, Source, SourceSettings};
use crate::{layout, Error, Result};

const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";
/// Highest `fps` a mapping may ask for.
pub const MAX_FPS: f64 = 10_000.0;
/// Most ticks one file may be aligned to (fps × its duration): 55 hours at 100 fps.
pub const MAX_TICKS_PER_FILE: f64 = 2e7;

/// The MCAP source.
pub struct McapSource;

/// The clock ticks are laid on.
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum TimeSource {
    /// The MCAP message's log time (receive time).
    #[default]
    Log,
    /// The message's `header.stamp` (ROS) or `timestamp` (foxglove).
    Header,
}

/// What an episode is.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(tag = "split", rename_all = "lowercase", deny_unknown_fields)]
pub enum EpisodeSplit {
    /// Each input file is one episode.
    #[default]
    File,
    /// A new episode starts wherever no mapped topic has a message for `gap` seconds.
    Gap {
        /// Seconds.
        gap: f64,
    },
    /// A new episode starts at every message on `topic` (at its log time).
    Topic {
        /// The marker topic.
        topic: String,
    },
}

/// One feature of the mapping.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct FeatureMap {
    /// Store feature name.
    pub name: String,
    /// MCAP topic.
    pub topic: String,
    /// Dotted field path of the numbers (`position`, `pose.position`); several with `fields`.
    #[serde(default)]
    pub field: Option<String>,
    /// Several field paths, concatenated in order.
    #[serde(default)]
    pub fields: Option<Vec<String>>,
    /// action | state | image | reward | other (default: image for image messages, action for
    /// names starting with `action`, state otherwise).
    #[serde(default)]
    pub kind: Option<String>,
    /// float32 (default) or float64, for low-dim features.
    #[serde(default)]
    pub dtype: Option<String>,
    /// This topic's clock, when it differs from the mapping's (a topic without headers in a
    /// recording aligned on header stamps).
    #[serde(default)]
    pub time: Option<TimeSource>,
}

/// The mapping file.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Mapping {
    /// Ticks per second.
    pub fps: f64,
    /// Which clock.
    #[serde(default)]
    pub time: TimeSource,
    /// Largest allowed lag of a message at a tick, seconds (default 2 / fps).
    #[serde(default)]
    pub max_age: Option<f64>,
    /// Episode boundaries.
    #[serde(default)]
    pub episodes: EpisodeSplit,
    /// The features.
    pub features: Vec<FeatureMap>,
}

impl Mapping {
    /// Reads a mapping file (`.json` as JSON, anything else as TOML) and checks it.
    pub fn load(path: &Path) -> Result<Mapping> {
        // A mapping is a few kilobytes; a FIFO or /dev/zero given as one is refused, not read.
        let text =
            ptpdata_schemas::fsutil::read_regular_text(path, 16 << 20).map_err(|e| Error::Io {
                path: path.to_path_buf(),
                source: e,
            })?;
        let bad = |what: String| Error::Layout {
            file: path.to_path_buf(),
            object: "mapping".into(),
            expected: what,
        };
        let m: Mapping = if path.extension().and_then(|e| e.to_str()) == Some("json") {
            serde_json::from_str(&text).map_err(|e| bad(format!("a valid mapping ({e})")))?
        } else {
            toml::from_str(&text).map_err(|e| bad(format!("a valid mapping ({e})")))?
        };
        if !(m.fps > 0.0 && m.fps <= MAX_FPS) {
            return Err(bad(format!(
                "fps > 0 and at most {MAX_FPS} (ticks per second of the aligned store), found {}",
                m.fps
            )));
        }
        if let Some(a) = m.max_age {
            if !(a > 0.0 && a.is_finite()) {
                return Err(bad(format!("max_age > 0 seconds, found {a}")));
            }
        }
        // serde ignores unknown keys beside a unit variant's tag (`split = "file"`), though the
        // other tables refuse them: check the [episodes] keys by hand.
        let generic: std::result::Result<serde_json::Value, String> =
            if path.extension().and_then(|e| e.to_str()) == Some("json") {
                serde_json::from_str(&text).map_err(|e| e.to_string())
            } else {
                toml::from_str::<toml::Value>(&text)
                    .map_err(|e| e.to_string())
                    .and_then(|v| serde_json::to_value(v).map_err(|e| e.to_string()))
            };
        if let Some(ep) = generic.ok().as_ref().and_then(|v| v.get("episodes")) {
            let allowed: &[&str] = match m.episodes {
                EpisodeSplit::File => &["split"],
                EpisodeSplit::Gap { .. } => &["split", "gap"],
                EpisodeSplit::Topic { .. } => &["split", "topic"],
            };
            if let Some(k) = ep
                .as_object()
                .and_then(|o| o.keys().find(|k| !allowed.contains(&k.as_str())))
            {
                return Err(bad(format!(
                    "[episodes] keys {allowed:?} for this split, found unknown key {k:?}"
                )));
            }
        }
        if m.features.is_empty() {
            return Err(bad("at least one [[features]] entry".into()));
        }
        let mut names = std::collections::BTreeSet::new();
        for f in &m.features {
            if f.name.trim().is_empty() {
                return Err(bad(
                    "features with non-empty names; one has name \"\"".into()
                ));
            }
            if !names.insert(f.name.as_str()) {
                return Err(bad(format!(
                    "unique feature names; {:?} appears twice",
                    f.name
                )));
            }
            if f.field.is_some() && f.fields.is_some() {
                return Err(bad(format!(
                    "feature {:?}: either field or fields, not both",
                    f.name
                )));
            }
            if let Some(d) = &f.dtype {
                if d != "float32" && d != "float64" {
                    return Err(bad(format!(
                        "feature {:?}: dtype float32 or float64, found {d:?}",
                        f.name
                    )));
                }
            }
            if let Some(k) = &f.kind {
                if !["action", "state", "image", "reward", "other"].contains(&k.as_str()) {
                    return Err(bad(format!(
                        "feature {:?}: kind action|state|image|reward|other, found {k:?}",
                        f.name
                    )));
                }
            }
        }
        if let EpisodeSplit::Gap { gap } = m.episodes {
            if gap.is_nan() || gap <= 0.0 {
                return Err(bad(format!("episodes.gap > 0, found {gap}")));
            }
        }
        Ok(m)
    }

    fn max_age_ns(&self) -> i64 {
        (self.max_age.unwrap_or(2.0 / self.fps) * 1e9) as i64
    }
}

impl Source for McapSource {
    fn name(&self) -> &'static str {
        "mcap"
    }

    fn expects(&self) -> &'static str {
        "an MCAP file (or a directory of them) and a --mapping file"
    }

    fn can_read(&self, path: &Path) -> bool {
        if path.is_dir() {
            return mcap_files(path).map(|v| !v.is_empty()).unwrap_or(false);
        }
        let mut head = [0u8; 8];
        std::fs::File::open(path)
            .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut head))
            .is_ok()
            && head == MCAP_MAGIC
    }

    fn open(&self, path: &Path, settings: &SourceSettings) -> Result<Box<dyn OpenedSource>> {
        Ok(Box::new(Mcap::open(path, settings)?))
    }
}

fn mcap_files(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().and_then(|e| e.to_str()) == Some("mcap"))
        .collect();
    v.sort();
    Ok(v)
}

/// Per file, per feature: message times (ns on the chosen clock) and, for low-dim features, the
/// numbers; images keep the ordinal of the message within its topic.
struct FileData {
    path: PathBuf,
    /// Per feature: (time, payload index) sorted by time.
    times: Vec<Vec<(i64, usize)>>,
    /// Per low-dim feature: values per message (payload index).
    values: Vec<Vec<Vec<f64>>>,
    /// Marker message times (split = topic).
    markers: Vec<i64>,
    bytes: u64,
}

/// One planned episode.
struct McapEpisode {
    file: usize,
    /// Tick times (ns) kept.
    ticks: Vec<i64>,
    /// Per feature, per kept tick: payload index.
    picks: Vec<Vec<usize>>,
}

/// An opened MCAP input.
pub struct Mcap {
    mapping: Mapping,
    /// `--allow-nonfinite`: NaN and Inf values are ingested instead of refused.
    allow_nonfinite: bool,
    features: Vec<Feature>,
    files: Vec<FileData>,
    episodes: Vec<McapEpisode>,
    plan: DatasetPlan,
}

fn is_image_message(v: &RosValue) -> bool {
    v.get("data").is_some() && (v.get("format").is_some() || v.get("encoding").is_some())
}

fn header_time(v: &RosValue) -> Option<i64> {
    let stamp = v.path("header.stamp").or_else(|| v.get("timestamp"))?;
    let sec = stamp
        .get("sec")
        .or_else(|| stamp.get("seconds"))?
        .as_f64s()?[0];
    let ns = stamp
        .get("nanosec")
        .or_else(|| stamp.get("nsec"))
        .or_else(|| stamp.get("nanos"))
        .and_then(|n| n.as_f64s())
        .map_or(0.0, |n| n[0]);
    Some(sec as i64 * 1_000_000_000 + ns as i64)
}

fn numbers(fm: &FeatureMap, v: &RosValue) -> std::result::Result<Vec<f64>, String> {
    let paths: Vec<&str> = match (&fm.field, &fm.fields) {
        (Some(f), _) => vec![f.as_str()],
        (None, Some(fs)) => fs.iter().map(|s| s.as_str()).collect(),
        (None, None) => vec![],
    };
    if paths.is_empty() {
        return v
            .as_f64s()
            .ok_or_else(|| "the message is not numbers; name a field".to_string());
    }
    let mut out = Vec::new();
    for p in paths {
        let x = v
            .path(p)
            .ok_or_else(|| format!("no field {p:?} in the message"))?;
        out.extend(
            x.as_f64s()
                .ok_or_else(|| format!("field {p:?} is not a number or an array of numbers"))?,
        );
    }
    Ok(out)
}

/// Bytes of an image message's `data` (CDR bytes, a JSON list, or JSON base64).
fn data_bytes(v: &RosValue) -> Option<Vec<u8>> {
    match v.get("data")? {
        RosValue::Bytes(b) => Some(b.clone()),
        RosValue::Str(s) => base64_decode(s),
        a @ RosValue::Array(_) => a.as_f64s().map(|x| x.iter().map(|&b| b as u8).collect()),
        _ => None,
    }
}

fn base64_decode(s: &str) -> Option<Vec<u8>> {
    let val = |c: u8| -> Option<u32> {
        Some(match c {
            b'A'..=b'Z' => (c - b'A') as u32,
            b'a'..=b'z' => (c - b'a' + 26) as u32,
            b'0'..=b'9' => (c - b'0' + 52) as u32,
            b'+' | b'-' => 62,
            b'/' | b'_' => 63,
            _ => return None,
        })
    };
    let clean: Vec<u8> = s
        .bytes()
        .filter(|c| !c.is_ascii_whitespace() && *c != b'=')
        .collect();
    let mut out = Vec::with_capacity(clean.len() * 3 / 4);
    for chunk in clean.chunks(4) {
        let mut acc = 0u32;
        for (i, &c) in chunk.iter().enumerate() {
            acc |= val(c)? << (18 - 6 * i);
        }
        let n = match chunk.len() {
            4 => 3,
            3 => 2,
            2 => 1,
            _ => return None,
        };
        for i in 0..n {
            out.push((acc >> (16 - 8 * i)) as u8);
        }
    }
    Some(out)
}

/// Decodes an image message into (height, width, RGB8 HWC).
pub fn decode_image(v: &RosValue) -> std::result::Result<(usize, usize, Vec<u8>), String> {
    let data = data_bytes(v).ok_or("no image bytes in `data`")?;
    if let Some(RosValue::Str(fmt)) = v.get("format") {
        let f = fmt.to_ascii_lowercase();
        if f.contains("png") {
            let mut dec = png::Decoder::new(std::io::Cursor::new(&data));
            dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
            let mut r = dec.read_info().map_err(|e| format!("PNG: {e}"))?;
            let mut buf = vec![0u8; r.output_buffer_size()];
            let info = r.next_frame(&mut buf).map_err(|e| format!("PNG: {e}"))?;
            let ch = info.color_type.samples();
            let mut out = Vec::with_capacity(info.width as usize * info.height as usize * 3);
            for p in buf[..info.buffer_size()].chunks_exact(ch) {
                match ch {
                    1 | 2 => out.extend_from_slice(&[p[0], p[0], p[0]]),
                    _ => out.extend_from_slice(&p[..3]),
                }
            }
            return Ok((info.height as usize, info.width as usize, out));
        }
        if f.contains("jpeg") || f.contains("jpg") {
            let mut dec = jpeg_decoder::Decoder::new(std::io::Cursor::new(&data));
            let px = dec.decode().map_err(|e| format!("JPEG: {e}"))?;
            let info = dec.info().ok_or("JPEG: no header")?;
            let (w, h) = (info.width as usize, info.height as usize);
            let out = match info.pixel_format {
                jpeg_decoder::PixelFormat::RGB24 => px,
                jpeg_decoder::PixelFormat::L8 => px.iter().flat_map(|&g| [g, g, g]).collect(),
                other => return Err(format!("JPEG pixel format {other:?} is not supported")),
            };
            return Ok((h, w, out));
        }
        return Err(format!(
            "compressed image format {fmt:?} (ptpdata reads png and jpeg)"
        ));
    }
    let num = |k: &str| v.get(k).and_then(|x| x.as_f64s()).map(|x| x[0] as usize);
    let (h, w) = (
        num("height").ok_or("no height")?,
        num("width").ok_or("no width")?,
    );
    let enc = match v.get("encoding") {
        Some(RosValue::Str(s)) => s.as_str(),
        _ => return Err("no encoding".into()),
    };
    let ch = match enc {
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "mono8" | "8UC1" => 1,
        other => {
            return Err(format!(
                "image encoding {other:?} (ptpdata reads rgb8, bgr8, rgba8, bgra8, mono8)"
            ))
        }
    };
    let step = num("step").unwrap_or(w * ch);
    if data.len() < step * h || step < w * ch {
        return Err(format!(
            "{} bytes for a {w}×{h} {enc} image with step {step}",
            data.len()
        ));
    }
    let mut out = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        let row = &data[y * step..y * step + w * ch];
        for p in row.chunks_exact(ch) {
            match enc {
                "rgb8" | "rgba8" => out.extend_from_slice(&p[..3]),
                "bgr8" | "bgra8" => out.extend_from_slice(&[p[2], p[1], p[0]]),
                _ => out.extend_from_slice(&[p[0], p[0], p[0]]),
            }
        }
    }
    Ok((h, w, out))
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

impl Mcap {
    /// Opens `path` (a file or a directory of `.mcap` files) with the mapping of `settings`.
    pub fn open(path: &Path, settings: &SourceSettings) -> Result<Mcap> {
        let mpath = settings.mapping.as_ref().ok_or_else(|| {
            layout(path, "mapping", "a mapping file (--mapping FILE) that says which topic and field make each feature; see `ptpdata ingest --help`")
        })?;
        let mapping = Mapping::load(mpath)?;
        let inputs = if path.is_dir() {
            mcap_files(path).map_err(|e| Error::Io {
                path: path.to_path_buf(),
                source: e,
            })?
        } else {
            vec![path.to_path_buf()]
        };
        if inputs.is_empty() {
            return Err(layout(path, "directory", "at least one .mcap file"));
        }
        let nf = mapping.features.len();
        let mut topics: Vec<String> = mapping.features.iter().map(|f| f.topic.clone()).collect();
        if let EpisodeSplit::Topic { topic } = &mapping.episodes {
            topics.push(topic.clone());
        }
        topics.sort();
        topics.dedup();
        let by_topic: HashMap<&str, Vec<usize>> =
            mapping
                .features
                .iter()
                .enumerate()
                .fold(HashMap::new(), |mut m, (i, f)| {
                    m.entry(f.topic.as_str()).or_default().push(i);
                    m
                });
        let mut is_image: Vec<Option<bool>> = vec![None; nf];
        let mut widths: Vec<Option<usize>> = vec![None; nf];
        let mut image_hw: Vec<Option<(usize, usize)>> = vec![None; nf];
        let mut files = Vec::new();
        for file in &inputs {
            let mapped = crate::mcap_read::McapFile::open(file).map_err(Error::from)?;
            let mut times: Vec<Vec<(i64, usize)>> = vec![Vec::new(); nf];
            let mut values: Vec<Vec<Vec<f64>>> = vec![Vec::new(); nf];
            let mut markers = Vec::new();
            let mut failure: Option<Error> = None;
            let marker_topic = match &mapping.episodes {
                EpisodeSplit::Topic { topic } => Some(topic.clone()),
                _ => None,
            };
            for_each_message_in(&mapped, &topics, &mut |_, _| true, &mut |d: Decoded| {
                let ord = d.ordinal;
                let log = d.log_time as i64;
                let hdr = header_time(&d.value);
                if marker_topic.as_deref() == Some(d.topic.as_str()) {
                    // Markers are often plain strings without a stamp: always on log time.
                    markers.push(log);
                }
                for &fi in by_topic.get(d.topic.as_str()).map(|v| v.as_slice()).unwrap_or(&[]) {
                    let fm = &mapping.features[fi];
                    let t = match fm.time.unwrap_or(mapping.time) {
                        TimeSource::Log => log,
                        TimeSource::Header => match hdr {
                            Some(h) => h,
                            None => {
                                failure = Some(layout(file, format!("topic {}", d.topic), format!("messages with header.stamp or timestamp for feature {:?} (time = \"header\"); set time = \"log\" for it", fm.name)));
                                return false;
                            }
                        },
                    };
                    let img = *is_image[fi].get_or_insert_with(|| {
                        fm.kind.as_deref() == Some("image") || (fm.kind.is_none() && is_image_message(&d.value))
                    });
                    if img {
                        if image_hw[fi].is_none() {
                            match decode_image(&d.value) {
                                Ok((h, w, _)) => image_hw[fi] = Some((h, w)),
                                Err(e) => {
                                    failure = Some(layout(file, format!("topic {}, message at {} ns", d.topic, d.log_time), format!("an image ({e})")));
                                    return false;
                                }
                            }
                        }
                        times[fi].push((t, ord));
                    } else {
                        match numbers(fm, &d.value) {
                            Ok(x) => {
                                if let Some(w) = widths[fi] {
                                    if x.len() != w {
                                        failure = Some(layout(file, format!("topic {}, message at {} ns", d.topic, d.log_time), format!("{w} numbers for feature {:?} (as in its first message), found {}", fm.name, x.len())));
                                        return false;
                                    }
                                } else if x.is_empty() {
                                    failure = Some(layout(file, format!("topic {}", d.topic), format!("numbers for feature {:?}; the field is empty", fm.name)));
                                    return false;
                                } else {
                                    widths[fi] = Some(x.len());
                                }
                                times[fi].push((t, values[fi].len()));
                                values[fi].push(x);
                            }
                            Err(e) => {
                                failure = Some(layout(file, format!("topic {}, message at {} ns", d.topic, d.log_time), format!("feature {:?}: {e}", fm.name)));
                                return false;
                            }
                        }
                    }
                }
                true
            })
            .map_err(Error::from)?;
            if let Some(e) = failure {
                return Err(e);
            }
            for (fi, fm) in mapping.features.iter().enumerate() {
                if times[fi].is_empty() {
                    let info = crate::mcap_read::info(file).map_err(Error::from)?;
                    return Err(layout(
                        file,
                        format!("topic {}", fm.topic),
                        format!(
                            "messages for feature {:?}; the file's topics are {:?}",
                            fm.name,
                            info.channels
                                .iter()
                                .map(|c| c.topic.clone())
                                .collect::<Vec<_>>()
                        ),
                    ));
                }
                times[fi].sort_by_key(|x| x.0);
            }
            markers.sort();
            files.push(FileData {
                path: file.clone(),
                times,
                values,
                markers,
                bytes: mapped.bytes().len() as u64,
            });
        }

        // Features of the store.
        let features: Vec<Feature> = mapping
            .features
            .iter()
            .enumerate()
            .map(|(i, fm)| {
                if is_image[i] == Some(true) {
                    let (h, w) = image_hw[i].expect("decoded the first image");
                    Feature {
                        name: fm.name.clone(),
                        dtype: DType::Uint8,
                        shape: vec![h, w, 3],
                        kind: FeatureKind::Image,
                    }
                } else {
                    let kind = match fm.kind.as_deref() {
                        Some("action") => FeatureKind::Action,
                        Some("reward") => FeatureKind::Reward,
                        Some("other") => FeatureKind::Other,
                        Some("state") => FeatureKind::State,
                        _ if fm.name.starts_with("action") => FeatureKind::Action,
                        _ => FeatureKind::State,
                    };
                    Feature {
                        name: fm.name.clone(),
                        dtype: if fm.dtype.as_deref() == Some("float64") {
                            DType::Float64
                        } else {
                            DType::Float32
                        },
                        shape: vec![widths[i].unwrap_or(1)],
                        kind,
                    }
                }
            })
            .collect();

        // Segments → ticks → as-of picks.
        let step = 1e9 / mapping.fps;
        let max_age = mapping.max_age_ns();
        let mut lags: Vec<Vec<f64>> = vec![Vec::new(); nf];
        let mut stale: Vec<u64> = vec![0; nf];
        let (mut ticks_total, mut ticks_kept) = (0u64, 0u64);
        let mut episodes = Vec::new();
        let mut plans = Vec::new();
        let mut warnings = Vec::new();
        for (fidx, fd) in files.iter().enumerate() {
            let mut all: Vec<i64> = fd
                .times
                .iter()
                .flat_map(|v| v.iter().map(|x| x.0))
                .collect();
            all.sort();
            let (first, last) = (all[0], *all.last().expect("non-empty"));
            let ticks = (last - first) as f64 / step;
            if ticks > MAX_TICKS_PER_FILE {
                return Err(layout(
                    &fd.path,
                    "mapping fps",
                    format!(
                        "at most {MAX_TICKS_PER_FILE} ticks per file; {:.3} s at {} fps would be {ticks:.0} (lower fps, or check the clock)",
                        (last - first) as f64 * 1e-9,
                        mapping.fps
                    ),
                ));
            }
            let segments: Vec<(i64, i64)> = match &mapping.episodes {
                EpisodeSplit::File => vec![(first, last)],
                EpisodeSplit::Gap { gap } => {
                    let g = (gap * 1e9) as i64;
                    let mut segs = Vec::new();
                    let mut start = first;
                    for w in all.windows(2) {
                        if w[1] - w[0] > g {
                            segs.push((start, w[0]));
                            start = w[1];
                        }
                    }
                    segs.push((start, last));
                    segs
                }
                EpisodeSplit::Topic { topic } => {
                    if fd.markers.is_empty() {
                        return Err(layout(
                            &fd.path,
                            format!("topic {topic}"),
                            "at least one episode marker message",
                        ));
                    }
                    let mut segs = Vec::new();
                    for (k, &m) in fd.markers.iter().enumerate() {
                        let end = fd.markers.get(k + 1).map_or(last, |&n| n - 1);
                        segs.push((m, end));
                    }
                    segs
                }
            };
            for (a, b) in segments {
                let n_ticks = ((b - a) as f64 / step).floor() as i64 + 1;
                let mut kept = Vec::new();
                let mut picks: Vec<Vec<usize>> = vec![Vec::new(); nf];
                let mut cursor = vec![0usize; nf];
                for k in 0..n_ticks.max(0) {
                    let t = a + (k as f64 * step).round() as i64;
                    ticks_total += 1;
                    let mut ok = true;
                    let mut chosen = vec![(0usize, 0i64); nf];
                    for fi in 0..nf {
                        let tv = &fd.times[fi];
                        while cursor[fi] < tv.len() && tv[cursor[fi]].0 <= t {
                            cursor[fi] += 1;
                        }
                        if cursor[fi] == 0 {
                            stale[fi] += 1;
                            ok = false;
                            continue;
                        }
                        let (mt, payload) = tv[cursor[fi] - 1];
                        if t - mt > max_age {
                            stale[fi] += 1;
                            ok = false;
                            continue;
                        }
                        chosen[fi] = (payload, t - mt);
                    }
                    if ok {
                        ticks_kept += 1;
                        kept.push(t);
                        for fi in 0..nf {
                            picks[fi].push(chosen[fi].0);
                            lags[fi].push(chosen[fi].1 as f64 * 1e-6);
                        }
                    }
                }
                if kept.is_empty() {
                    warnings.push(format!("{}: the episode from {:.3} s to {:.3} s has no tick where every feature is fresh; skipped", fd.path.display(), a as f64 * 1e-9, b as f64 * 1e-9));
                    continue;
                }
                plans.push(EpisodePlan {
                    source_name: format!(
                        "{}@{:.3}",
                        fd.path
                            .file_stem()
                            .map(|s| s.to_string_lossy().into_owned())
                            .unwrap_or_default(),
                        a as f64 * 1e-9
                    ),
                    len: kept.len(),
                    splits: Vec::new(),
                    metadata: serde_json::json!({
                        "file": fd.path.display().to_string(),
                        "start_ns": a,
                        "end_ns": b,
                        "ticks": n_ticks,
                        "dropped_ticks": n_ticks as usize - kept.len(),
                    }),
                });
                episodes.push(McapEpisode {
                    file: fidx,
                    ticks: kept,
                    picks,
                });
            }
        }
        if episodes.is_empty() {
            return Err(layout(path, "episodes", format!("at least one episode with ticks where every feature has a message younger than max_age = {} s", max_age as f64 * 1e-9)));
        }
        let mut report = serde_json::Map::new();
        for (fi, fm) in mapping.features.iter().enumerate() {
            let mut l = lags[fi].clone();
            l.sort_by(f64::total_cmp);
            let messages: usize = files.iter().map(|f| f.times[fi].len()).sum();
            report.insert(
                fm.name.clone(),
                serde_json::json!({
                    "topic": fm.topic,
                    "messages": messages,
                    "lag_ms_p50": percentile(&l, 0.5),
                    "lag_ms_p95": percentile(&l, 0.95),
                    "lag_ms_max": l.last().copied().unwrap_or(f64::NAN),
                    "stale_ticks": stale[fi],
                }),
            );
        }
        let sync = serde_json::json!({
            "fps": mapping.fps,
            "time": mapping.time,
            "max_age_s": max_age as f64 * 1e-9,
            "ticks": ticks_total,
            "kept_ticks": ticks_kept,
            "dropped_ticks": ticks_total - ticks_kept,
            "features": report,
        });
        let plan = DatasetPlan {
            dataset_name: path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "mcap".into()),
            fps: Some(mapping.fps),
            env: serde_json::json!({
                "mcap": {
                    "mapping": serde_json::to_value(&mapping).unwrap_or(Json::Null),
                    "sync_report": sync,
                }
            }),
            features: features.clone(),
            episodes: plans,
            sources: files
                .iter()
                .map(|f| SourceInfo {
                    path: std::fs::canonicalize(&f.path)
                        .unwrap_or_else(|_| f.path.clone())
                        .display()
                        .to_string(),
                    format: "mcap".into(),
                    blake3: String::new(),
                    bytes: f.bytes,
                    episodes: episodes
                        .iter()
                        .filter(|e| files[e.file].path == f.path)
                        .count() as u64,
                })
                .collect(),
            warnings,
        };
        Ok(Mcap {
            mapping,
            allow_nonfinite: settings.allow_nonfinite,
            features,
            files,
            episodes,
            plan,
        })
    }
}

impl OpenedSource for Mcap {
    fn plan(&self) -> &DatasetPlan {
        &self.plan
    }

    fn provenance(&self) -> Result<Vec<SourceInfo>> {
        let mut s = self.plan.sources.clone();
        for (info, f) in s.iter_mut().zip(&self.files) {
            let (hash, bytes) =
                ptpdata_schemas::fsutil::hash_file(&f.path).map_err(|e| Error::Io {
                    path: f.path.clone(),
                    source: e,
                })?;
            info.blake3 = hash;
            info.bytes = bytes;
        }
        Ok(s)
    }

    fn read_episode(&self, index: usize) -> Result<EpisodeData> {
        let ep = &self.episodes[index];
        let fd = &self.files[ep.file];
        let n = ep.ticks.len();
        let mut columns: Vec<Values> = Vec::with_capacity(self.features.len());
        let mut images: BTreeMap<String, Vec<usize>> = BTreeMap::new();
        for (fi, f) in self.features.iter().enumerate() {
            if f.is_image() {
                images
                    .entry(self.mapping.features[fi].topic.clone())
                    .or_default()
                    .push(fi);
                columns.push(Values::Uint8(vec![0u8; n * f.frame_bytes()]));
                continue;
            }
            let mut v = Vec::with_capacity(n * f.elements());
            for &p in &ep.picks[fi] {
                v.extend_from_slice(&fd.values[fi][p]);
            }
            let v = match f.dtype {
                DType::Float64 => Values::Float64(v),
                _ => Values::Float32(v.into_iter().map(|x| x as f32).collect()),
            };
            // NaN/Inf are refused as the other sources refuse them (a NaN in a condition token
            // or an action trains a model on nothing), unless --allow-nonfinite.
            if !self.allow_nonfinite {
                if let Some(at) = v.first_nonfinite() {
                    let per = f.elements().max(1);
                    let m = &self.mapping.features[fi];
                    return Err(Error::NonFinite {
                        file: fd.path.clone(),
                        object: format!(
                            "feature {:?} (topic {}, field {})",
                            f.name,
                            m.topic,
                            m.field
                                .clone()
                                .or_else(|| m.fields.as_ref().map(|f| f.join(",")))
                                .unwrap_or_default()
                        ),
                        frame: at / per,
                        element: at % per,
                    });
                }
            }
            columns.push(v);
        }
        if !images.is_empty() {
            // Which ordinal of which topic fills which (feature, frame) slots.
            let mut wanted: HashMap<(String, usize), Vec<(usize, usize)>> = HashMap::new();
            for fis in images.values() {
                for &fi in fis {
                    let topic = &self.mapping.features[fi].topic;
                    for (t, &ord) in ep.picks[fi].iter().enumerate() {
                        wanted
                            .entry((topic.clone(), ord))
                            .or_default()
                            .push((fi, t));
                    }
                }
            }
            let topics: Vec<String> = images.keys().cloned().collect();
            let mapped = crate::mcap_read::McapFile::open(&fd.path).map_err(Error::from)?;
            let mut left = wanted.len();
            let mut failure: Option<Error> = None;
            // Only the frames this episode uses are decoded; the scan stops after the last.
            let keep_set: std::collections::HashSet<(String, usize)> =
                wanted.keys().cloned().collect();
            let mut keep = |topic: &str, ord: usize| keep_set.contains(&(topic.to_string(), ord));
            for_each_message_in(&mapped, &topics, &mut keep, &mut |d: Decoded| {
                let ord = d.ordinal;
                if let Some(slots) = wanted.get(&(d.topic.clone(), ord)) {
                    match decode_image(&d.value) {
                        Ok((h, w, px)) => {
                            for &(fi, t) in slots {
                                let f = &self.features[fi];
                                if h != f.shape[0] || w != f.shape[1] {
                                    failure = Some(layout(
                                        &fd.path,
                                        format!("topic {}, message at {} ns", d.topic, d.log_time),
                                        format!(
                                            "a {}×{} image like the topic's first, found {w}×{h}",
                                            f.shape[1], f.shape[0]
                                        ),
                                    ));
                                    return false;
                                }
                                let fb = f.frame_bytes();
                                let Values::Uint8(col) = &mut columns[fi] else {
                                    unreachable!("images are uint8")
                                };
                                col[t * fb..(t + 1) * fb].copy_from_slice(&px);
                            }
                        }
                        Err(e) => {
                            failure = Some(layout(
                                &fd.path,
                                format!("topic {}, message at {} ns", d.topic, d.log_time),
                                format!("an image ({e})"),
                            ));
                            return false;
                        }
                    }
                    left -= 1;
                }
                left > 0
            })
            .map_err(Error::from)?;
            if let Some(e) = failure {
                return Err(e);
            }
        }
        let t0 = ep.ticks[0];
        Ok(EpisodeData {
            len: n,
            columns,
            timestamps: Some(ep.ticks.iter().map(|&t| (t - t0) as f64 * 1e-9).collect()),
        })
    }
}

/// The alignment's sync report (`env.mcap.sync_report`, what `ingest` prints) as a table: the
/// ticks kept and dropped, then per feature its topic, messages, lag percentiles and stale ticks.
pub fn sync_report_table(r: &serde_json::Value) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let f = |v: &serde_json::Value| v.as_f64().map_or("-".to_string(), |x| format!("{x:.1}"));
    let _ = writeln!(
        s,
        "sync: {} ticks at {} fps on {} time, {} kept, {} dropped as stale (max_age {:.3} s)",
        r["ticks"],
        r["fps"],
        r["time"].as_str().unwrap_or("?"),
        r["kept_ticks"],
        r["dropped_ticks"],
        r["max_age_s"].as_f64().unwrap_or(f64::NAN)
    );
    let _ = writeln!(
        s,
        "  {:32} {:24} {:>9} {:>9} {:>9} {:>9} {:>7}",
        "feature", "topic", "messages", "p50 ms", "p95 ms", "max ms", "stale"
    );
    if let Some(feats) = r["features"].as_object() {
        for (name, x) in feats {
            let _ = writeln!(
                s,
                "  {name:32} {:24} {:>9} {:>9} {:>9} {:>9} {:>7}",
                x["topic"].as_str().unwrap_or(""),
                x["messages"].to_string(),
                f(&x["lag_ms_p50"]),
                f(&x["lag_ms_p95"]),
                f(&x["lag_ms_max"]),
                x["stale_ticks"].to_string()
            );
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64() {
        assert_eq!(base64_decode("aGVsbG8=").unwrap(), b"hello");
        assert_eq!(base64_decode("aGVsbG8h").unwrap(), b"hello!");
        assert!(base64_decode("a$==").is_none());
    }

    #[test]
    fn percentiles() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(percentile(&v, 0.5), 2.5);
        assert_eq!(percentile(&v, 1.0), 4.0);
    }

    #[test]
    fn mapping_parses_and_refuses_nonsense() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("m.toml");
        std::fs::write(&p, "fps = 10\n[episodes]\nsplit = \"gap\"\ngap = 0.5\n[[features]]\nname = \"a\"\ntopic = \"/a\"\nfield = \"data\"\n").unwrap();
        let m = Mapping::load(&p).unwrap();
        assert_eq!(m.episodes, EpisodeSplit::Gap { gap: 0.5 });
        assert_eq!(m.max_age_ns(), 200_000_000);
        std::fs::write(&p, "fps = 0\n[[features]]\nname = \"a\"\ntopic = \"/a\"\n").unwrap();
        assert!(Mapping::load(&p)
            .unwrap_err()
            .to_string()
            .contains("fps > 0"));
        std::fs::write(&p, "fps = 5\nfeatures = []\n").unwrap();
        assert!(Mapping::load(&p).is_err());
        std::fs::write(
            &p,
            "fps = 5\nbogus = 1\n[[features]]\nname = \"a\"\ntopic = \"/a\"\n",
        )
        .unwrap();
        assert!(Mapping::load(&p).unwrap_err().to_string().contains("bogus"));
        for (text, want) in [
            (
                "fps = 1e12\n[[features]]\nname = \"a\"\ntopic = \"/a\"\n",
                "at most 10000",
            ),
            (
                "fps = 5\n[episodes]\nsplit = \"file\"\ngap = 3\n[[features]]\nname = \"a\"\ntopic = \"/a\"\n",
                "unknown key \"gap\"",
            ),
            (
                "fps = 5\n[episodes]\nsplit = \"gap\"\ngap = 3\ntopik = \"/e\"\n[[features]]\nname = \"a\"\ntopic = \"/a\"\n",
                "topik",
            ),
            (
                "fps = 5\n[[features]]\nname = \"\"\ntopic = \"/a\"\n",
                "non-empty names",
            ),
            (
                "fps = 5\nmax_age = -1\n[[features]]\nname = \"a\"\ntopic = \"/a\"\n",
                "max_age > 0",
            ),
        ] {
            std::fs::write(&p, text).unwrap();
            let e = Mapping::load(&p).unwrap_err().to_string();
            assert!(e.contains(want), "{text}: {e}");
        }
        let j = d.path().join("m.json");
        std::fs::write(
            &j,
            r#"{"fps": 5, "episodes": {"split": "file", "extra": 1}, "features": [{"name": "a", "topic": "/a"}]}"#,
        )
        .unwrap();
        assert!(Mapping::load(&j).unwrap_err().to_string().contains("extra"));
    }
}
