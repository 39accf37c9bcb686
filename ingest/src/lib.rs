//! Input formats → the ptpdata episode store.
//!
//! Each format is a [`Source`] (`source_<format>.rs`), registered in [`source::iter_sources`] and
//! auto-detected by its own [`Source::can_read`]; the CLI never matches file extensions.
//! [`ingest()`] runs any source through the store writer:
//!
//! 1. open the source — metadata only, the whole layout validated before anything is written;
//! 2. plan frame parts of bounded raw size from the episode lengths;
//! 3. `threads` workers each fill whole parts, reading episodes one at a time (so memory is
//!    bounded by a few episodes plus one row group per worker, never by the file), while the
//!    source may parallelise inside an episode (robomimic inflates gzip chunks on rayon);
//! 4. commit atomically (temporary directory, fsync, manifest last, rename).
//!
//! Any error drops the writer, which removes the temporary directory: a failed ingest leaves
//! nothing on disk.
#![warn(missing_docs)]

#[cfg(all(feature = "lerobot", feature = "video", feature = "robomimic"))]
pub mod export;
#[cfg(all(feature = "mcap", feature = "lerobot", feature = "zarr"))]
pub mod fuzz_entry;
#[cfg(feature = "robomimic")]
mod h5util;
#[cfg(feature = "mcap")]
pub mod mcap_read;
pub mod ros2msg;
pub mod source;
#[cfg(feature = "lerobot")]
pub mod source_lerobot;
#[cfg(feature = "mcap")]
pub mod source_mcap;
#[cfg(feature = "robomimic")]
pub mod source_robomimic;
#[cfg(feature = "zarr")]
pub mod source_zarr;
#[cfg(feature = "robomimic")]
pub mod synth;
#[cfg(feature = "video")]
pub mod video;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use ptpdata_schemas::{
    DatasetMeta, EpisodeInfo, Manifest, PartOutput, StatsBuilder, StoreWriter, WriteMode,
    WriterOptions,
};

pub use ptpdata_schemas::shard::ShardSpec;
use ptpdata_schemas::shard::{ShardStart, ShardWriter};
pub use source::{
    find_source, iter_sources, DatasetPlan, EpisodePlan, OpenedSource, Source, SourceSettings,
};

/// Errors of ingest. Messages name the file, the object inside it and what was expected.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// This worker stopped because another one failed; that worker's error is the one to report
    /// (a multi-worker ingest returns it, never this one, unless nothing else failed).
    #[error("ingest aborted: another worker failed")]
    Aborted,
    /// I/O on a path.
    #[error("{}: {source}", path.display())]
    Io {
        /// The path.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// `--format` names no source.
    #[error("unknown format {name:?}; known formats: {known}")]
    UnknownFormat {
        /// The name given.
        name: String,
        /// The known names.
        known: String,
    },
    /// No source recognises the input.
    #[error("{}: no source can read this input (tried: {tried})", path.display())]
    NoSource {
        /// The input.
        path: PathBuf,
        /// The sources tried.
        tried: String,
    },
    /// The file has no HDF5 signature.
    #[error("{}: not an HDF5 file (no HDF5 signature at offset 0, 512, 1024, …)", path.display())]
    NotHdf5 {
        /// The file.
        path: PathBuf,
    },
    /// libhdf5 failed on an object (often a truncated or damaged file).
    #[error("{}: {object}: HDF5 error: {message} (is the file truncated or damaged?)", file.display())]
    Hdf5 {
        /// The file.
        file: PathBuf,
        /// The HDF5 object path.
        object: String,
        /// libhdf5's message.
        message: String,
    },
    /// The layout differs from what the format requires.
    #[error("{}: {object}: expected {expected}", file.display())]
    Layout {
        /// The file.
        file: PathBuf,
        /// The HDF5 object path (or other location).
        object: String,
        /// What was expected, and what was found.
        expected: String,
    },
    /// A demo without frames.
    #[error("{}: {demo}: empty demo (0 frames); remove it or ingest with a --filter-key that excludes it", file.display())]
    EmptyDemo {
        /// The file.
        file: PathBuf,
        /// The demo group.
        demo: String,
    },
    /// `--filter-key` is not in the file.
    #[error("{}: no filter key {key:?} under /mask; the file has {}", file.display(), if available.is_empty() { "no filter keys".to_string() } else { format!("{available:?}") })]
    UnknownFilterKey {
        /// The file.
        file: PathBuf,
        /// The key asked for.
        key: String,
        /// The keys present.
        available: Vec<String>,
    },
    /// `--obs-keys` names a key that is not there.
    #[error("{}: {group}: no observation key {key:?}; available: {available:?}", file.display())]
    UnknownObsKey {
        /// The file.
        file: PathBuf,
        /// The key asked for.
        key: String,
        /// The group searched.
        group: String,
        /// The keys present.
        available: Vec<String>,
    },
    /// NaN or Inf where finite values are required.
    #[error("{}: {object}: NaN or Inf at frame {frame}, element {element}; pass --allow-nonfinite to ingest it anyway", file.display())]
    NonFinite {
        /// The file.
        file: PathBuf,
        /// The dataset.
        object: String,
        /// Frame within the episode.
        frame: usize,
        /// Element within the frame.
        element: usize,
    },
    /// A video file an episode needs is not there.
    #[error("{}: missing video for episode {episode} ({missing} episode(s) in all lack a video); pass --skip-missing-video to ingest the others, or --no-video to ingest without cameras", file.display())]
    MissingVideo {
        /// The first missing file.
        file: PathBuf,
        /// Its episode.
        episode: u64,
        /// How many episodes lack a video.
        missing: usize,
    },
    /// A video could not be decoded at the episode's timestamps.
    #[cfg(feature = "video")]
    #[error("episode {episode}: cannot read its video")]
    Video {
        /// The episode (the source's own index).
        episode: u64,
        /// The cause.
        #[source]
        source: video::VideoError,
    },
    /// A file that cannot be read as what it claims to be (damaged, truncated, hostile sizes).
    #[error("{}: {why}", file.display())]
    Unreadable {
        /// The file.
        file: PathBuf,
        /// What is wrong with it.
        why: String,
    },
    /// The store rejected the data.
    #[error(transparent)]
    Store(#[from] ptpdata_schemas::Error),
}

/// An [`Error::Layout`]: `file`, the object inside it, and what was expected there.
pub(crate) fn layout(file: &Path, object: impl Into<String>, expected: impl Into<String>) -> Error {
    Error::Layout {
        file: file.to_path_buf(),
        object: object.into(),
        expected: expected.into(),
    }
}

#[cfg(feature = "mcap")]
impl From<mcap_read::McapError> for Error {
    fn from(e: mcap_read::McapError) -> Self {
        Error::Unreadable {
            file: e.file,
            why: e.why,
        }
    }
}

/// Result with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Options of [`ingest()`].
#[derive(Clone, Debug)]
pub struct IngestOptions {
    /// Source name, or `None`/`"auto"` to detect.
    pub format: Option<String>,
    /// Settings handed to the source.
    pub settings: SourceSettings,
    /// What to do if the output exists.
    pub mode: WriteMode,
    /// Store writer knobs.
    pub writer: WriterOptions,
    /// Worker threads (parts written at once, and the pool for in-episode parallelism).
    pub threads: usize,
    /// Dataset name override.
    pub dataset_name: Option<String>,
}

impl Default for IngestOptions {
    fn default() -> Self {
        IngestOptions {
            format: None,
            settings: SourceSettings::default(),
            mode: WriteMode::CreateNew,
            writer: WriterOptions::default(),
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            dataset_name: None,
        }
    }
}

/// Receives progress from [`ingest()`]; called from worker threads.
pub trait Progress: Sync {
    /// The plan is known.
    fn start(&self, _episodes: u64, _frames: u64) {}
    /// One episode was written.
    fn episode_done(&self, _frames: u64) {}
}

/// No progress reporting.
pub struct NoProgress;
impl Progress for NoProgress {}

/// What [`ingest()`] did.
#[derive(Debug)]
pub struct IngestReport {
    /// The committed manifest.
    pub manifest: Manifest,
    /// The source used.
    pub source: &'static str,
    /// Episodes added by this run.
    pub episodes_added: u64,
    /// Frames added by this run.
    pub frames_added: u64,
    /// Source warnings.
    pub warnings: Vec<String>,
}

/// Writes one frame part as a two-stage pipeline: a reader thread reads episodes (inflating on
/// the pool) and computes their statistics while this thread encodes the previous one, with one
/// episode in flight between them, so reading and Parquet/zstd encoding overlap even when a
/// store has a single part.
#[allow(clippy::too_many_arguments)]
fn write_part(
    make_part: &PartFactory<'_>,
    opened: &dyn OpenedSource,
    plan: &DatasetPlan,
    episodes: &[usize],
    part: usize,
    first_episode: u64,
    pool: Option<&rayon::ThreadPool>,
    abort: &AtomicBool,
    progress: &dyn Progress,
    src: &Path,
) -> Result<PartOutput> {
    let mut pw = make_part(part)?;
    // One episode waits between the reader and the encoder; for very large episodes (a wide
    // feature) none does, so a worker holds two episodes at most, not three.
    let frame_bytes: usize = plan.features.iter().map(|f| f.frame_bytes()).sum();
    let biggest = episodes
        .iter()
        .map(|&i| plan.episodes[i].len)
        .max()
        .unwrap_or(0);
    let depth = if biggest.saturating_mul(frame_bytes) > 32 << 20 {
        0
    } else {
        1
    };
    let (tx, rx) =
        std::sync::mpsc::sync_channel::<Result<(usize, ptpdata_schemas::EpisodeData)>>(depth);
    std::thread::scope(|s| {
        let reader = s.spawn(move || {
            let mut stats = StatsBuilder::new(&plan.features);
            let mut blocked = Duration::ZERO;
            for &i in episodes {
                if abort.load(Ordering::SeqCst) {
                    break;
                }
                let t0 = Instant::now();
                // A decoder that panics on damaged data (a third-party one) is an error of
                // this input, not a crash (see ptpdata_schemas::pq::guard).
                let read = ptpdata_schemas::pq::guard(|| match pool {
                    Some(p) => p.install(|| opened.read_episode(i)),
                    None => opened.read_episode(i),
                })
                .unwrap_or_else(|why| {
                    Err(Error::Unreadable {
                        file: src.to_path_buf(),
                        why: format!("episode {i}: {why}"),
                    })
                });
                match read {
                    Ok(data) => {
                        let t1 = Instant::now();
                        stats.add_episode(first_episode + i as u64, &data);
                        let t2 = Instant::now();
                        tracing::debug!(
                            part,
                            episode = i,
                            frames = plan.episodes[i].len,
                            read_ms = ms(t1 - t0),
                            stats_ms = ms(t2 - t1),
                            "episode read"
                        );
                        if tx.send(Ok((i, data))).is_err() {
                            break;
                        }
                        blocked += t2.elapsed();
                    }
                    Err(e) => {
                        let _ = tx.send(Err(e));
                        break;
                    }
                }
            }
            (stats, blocked)
        });
        // The encoder side runs in a closure that owns the receiver: when it stops on an error
        // (a full disk inside a frame part, say) the receiver is dropped before the reader is
        // joined, so a reader blocked in `send` wakes up with an error and ends instead of
        // holding the scope — and the store's lock and temporary directory — open forever.
        let encode = || -> Result<(usize, Duration, Duration)> {
            let rx = rx;
            let mut written = 0usize;
            let (mut waited, mut writing) = (Duration::ZERO, Duration::ZERO);
            let mut t_wait = Instant::now();
            for msg in rx.iter() {
                waited += t_wait.elapsed();
                let (i, data) = msg?;
                let ep = &plan.episodes[i];
                let info = EpisodeInfo {
                    episode_index: first_episode + i as u64,
                    source_name: ep.source_name.clone(),
                    splits: ep.splits.clone(),
                    metadata: ep.metadata.to_string(),
                };
                let t0 = Instant::now();
                pw.write_episode(info, data)?;
                let dt = t0.elapsed();
                writing += dt;
                tracing::debug!(
                    part,
                    episode = i,
                    frames = ep.len,
                    encode_ms = ms(dt),
                    "episode written"
                );
                progress.episode_done(ep.len as u64);
                written += 1;
                t_wait = Instant::now();
            }
            Ok((written, waited, writing))
        };
        let encoded = encode();
        if encoded.is_err() {
            // Stops the reader before its next episode as well (its `send` already fails).
            abort.store(true, Ordering::SeqCst);
        }
        let (stats, blocked) = reader.join().expect("reader thread does not panic");
        let (written, waited, writing) = encoded?;
        // Which side of the pipeline held the other up: the encoder waiting on the reader means
        // the source (disk, decompression, video decoding) is the limit; the reader blocked on a
        // full channel means Parquet/zstd encoding is.
        tracing::info!(
            part,
            episodes = written,
            encode_ms = ms(writing),
            encoder_waited_for_reader_ms = ms(waited),
            reader_waited_for_encoder_ms = ms(blocked),
            "part encoded"
        );
        if written != episodes.len() {
            // aborted by another worker's error
            return Err(Error::Aborted);
        }
        Ok(pw.finish(stats)?)
    })
}

/// Makes the writer of frame part `index` (a store's temporary directory, or a shard's).
type PartFactory<'a> =
    dyn Fn(usize) -> ptpdata_schemas::Result<ptpdata_schemas::PartWriter> + Sync + 'a;

/// An opened source and the store's part plan.
struct Prepared {
    source: &'static dyn Source,
    opened: Box<dyn OpenedSource>,
    plan: DatasetPlan,
    /// Frame parts of bounded raw size, whole episodes each (plan indices), in episode order.
    parts: Vec<Vec<usize>>,
}

fn prepare(src: &Path, opts: &IngestOptions) -> Result<Prepared> {
    let t_open = Instant::now();
    let source = find_source(opts.format.as_deref(), src)?;
    let opened =
        ptpdata_schemas::pq::guard(|| source.open(src, &opts.settings)).unwrap_or_else(|why| {
            Err(Error::Unreadable {
                file: src.to_path_buf(),
                why,
            })
        })?;
    let plan = opened.plan().clone();
    // Names become file and folder names downstream (an export's videos/<camera>/…): one rule
    // for every source, checked before anything is written (see ptpdata_schemas::feature).
    let bad_name = |what: &str, name: &str| {
        ptpdata_schemas::feature::name_problem(name).map(|why| Error::Layout {
            file: src.to_path_buf(),
            object: format!("{what} {name:?}"),
            expected: format!(
                "a name that is not a path ({why}; no '/', '\\', '..' or control characters, no leading '.')"
            ),
        })
    };
    for f in &plan.features {
        if let Some(e) = bad_name("feature", &f.name) {
            return Err(e);
        }
    }
    if let Some(name) = opts.dataset_name.as_deref() {
        if let Some(e) = bad_name("dataset name", name) {
            return Err(e);
        }
    }
    tracing::info!(
        source = source.name(),
        file = %src.display(),
        episodes = plan.episodes.len(),
        features = plan.features.len(),
        open_ms = ms(t_open.elapsed()),
        "source opened"
    );
    // Parts of bounded raw size, whole episodes each: a function of the episode lengths alone,
    // so every shard of a sharded ingest computes the same plan.
    let frame_bytes: usize = plan
        .features
        .iter()
        .map(|f| f.frame_bytes())
        .sum::<usize>()
        .max(1);
    let mut parts: Vec<Vec<usize>> = Vec::new();
    let mut acc = usize::MAX;
    for (i, e) in plan.episodes.iter().enumerate() {
        let b = e.len.saturating_mul(frame_bytes);
        if acc != usize::MAX && acc.saturating_add(b) <= opts.writer.part_bytes {
            acc += b;
            parts.last_mut().expect("a part exists").push(i);
        } else {
            parts.push(vec![i]);
            acc = b;
        }
    }
    Ok(Prepared {
        source,
        opened,
        plan,
        parts,
    })
}

/// Converts `src` into the store `out`.
pub fn ingest(
    src: &Path,
    out: &Path,
    opts: &IngestOptions,
    progress: &dyn Progress,
) -> Result<IngestReport> {
    if ptpdata_schemas::is_remote(out) {
        return ingest_remote(src, out, opts, progress);
    }
    ingest_local(src, out, opts, progress)
}

/// [`ingest`] into a store on object storage (`s3://bucket/prefix`): the store is written in a
/// local staging directory (`$PTPDATA_STAGING`, else the system's temporary directory; for
/// `--append` the latest version is downloaded there first), uploaded into a new version
/// directory and committed by creating its version record with put-if-absent
/// (`ptpdata_schemas::remote`).
#[cfg(feature = "object-store")]
fn ingest_remote(
    src: &Path,
    out: &Path,
    opts: &IngestOptions,
    progress: &dyn Progress,
) -> Result<IngestReport> {
    let staging = ptpdata_schemas::remote::staging_root();
    let url = out.to_str().unwrap_or_default();
    let w = ptpdata_schemas::remote::write_via_local(
        url,
        opts.mode,
        &staging,
        &|_| {},
        |local, mode| {
            let o = IngestOptions {
                mode,
                ..opts.clone()
            };
            ingest_local(src, local, &o, progress)
        },
    )?;
    let mut report = w.local;
    report.manifest = w.record.manifest;
    Ok(report)
}

#[cfg(not(feature = "object-store"))]
fn ingest_remote(
    _src: &Path,
    out: &Path,
    _opts: &IngestOptions,
    _progress: &dyn Progress,
) -> Result<IngestReport> {
    Err(ptpdata_schemas::Error::Remote {
        url: out.display().to_string(),
        what: "this build has no object-store support (feature `object-store`)".into(),
    }
    .into())
}

fn ingest_local(
    src: &Path,
    out: &Path,
    opts: &IngestOptions,
    progress: &dyn Progress,
) -> Result<IngestReport> {
    let p = prepare(src, opts)?;
    let writer = StoreWriter::create(out, p.plan.features.clone(), opts.mode, opts.writer.clone())?;
    let all: Vec<usize> = (0..p.parts.len()).collect();
    let outputs = write_parts(
        &p,
        &all,
        writer.first_episode_index(),
        writer.first_part_index(),
        &|i| writer.part_writer(i),
        opts,
        progress,
        src,
    )?;
    let meta = DatasetMeta {
        // An append keeps the store's name unless a new one is asked for.
        dataset_name: opts
            .dataset_name
            .clone()
            .or_else(|| writer.base_dataset_name().map(String::from))
            .unwrap_or(p.plan.dataset_name.clone()),
        fps: p.plan.fps,
        env: p.plan.env.clone(),
        sources: p.opened.provenance()?,
        allow_nonfinite: opts.settings.allow_nonfinite,
    };
    let t_commit = Instant::now();
    let manifest = writer.commit(outputs, meta)?;
    tracing::info!(commit_ms = ms(t_commit.elapsed()), "store committed");
    Ok(IngestReport {
        manifest,
        source: p.source.name(),
        episodes_added: p.plan.episodes.len() as u64,
        frames_added: p.plan.episodes.iter().map(|e| e.len as u64).sum(),
        warnings: p.plan.warnings,
    })
}

/// What [`ingest_shard`] did.
#[derive(Debug)]
pub struct ShardReport {
    /// The shard.
    pub shard: ShardSpec,
    /// The plan every shard of this set shares (its staging directory's name).
    pub plan: String,
    /// The source used.
    pub source: &'static str,
    /// Frame parts of this shard (final numbers).
    pub parts: std::ops::Range<usize>,
    /// Episodes written by this run (0 when the shard was already staged or committed).
    pub episodes_written: u64,
    /// Frames written by this run.
    pub frames_written: u64,
    /// `already staged`, `already committed` or `written`.
    pub outcome: &'static str,
    /// The shards still missing after this one.
    pub missing: Vec<usize>,
    /// When this was the last shard (and `commit` was asked for): the committed store.
    pub committed: Option<Manifest>,
    /// Source warnings.
    pub warnings: Vec<String>,
}

/// Ingests shard `shard` of `src` into the staging of `out` (see [`ptpdata_schemas::shard`]): the
/// shard's contiguous slice of the store's part plan, under the parts' final numbers. With
/// `commit`, the shard that completes the set merges it into the store.
pub fn ingest_shard(
    src: &Path,
    out: &Path,
    shard: ShardSpec,
    commit: bool,
    opts: &IngestOptions,
    progress: &dyn Progress,
) -> Result<ShardReport> {
    if opts.mode != WriteMode::CreateNew {
        return Err(Error::Store(ptpdata_schemas::Error::Schema(
            "a sharded ingest writes a new store: --append and --overwrite cannot be combined \
             with --shard (ingest the new episodes into a store of their own)"
                .into(),
        )));
    }
    if out.join(ptpdata_schemas::manifest::MANIFEST_FILE).is_file()
        && !ptpdata_schemas::shard::staging_dir(out).is_dir()
    {
        return Err(Error::Store(ptpdata_schemas::Error::Exists(
            out.to_path_buf(),
        )));
    }
    let p = prepare(src, opts)?;
    let plan_id = plan_id(src, &p, shard.count, opts)?;
    let range = shard.range(p.parts.len());
    let mine: Vec<usize> = range.clone().collect();
    let mut report = ShardReport {
        shard,
        plan: plan_id.clone(),
        source: p.source.name(),
        parts: range.clone(),
        episodes_written: 0,
        frames_written: 0,
        outcome: "written",
        missing: Vec::new(),
        committed: None,
        warnings: p.plan.warnings.clone(),
    };
    match ShardWriter::start(
        out,
        &plan_id,
        shard,
        p.plan.features.clone(),
        opts.writer.clone(),
    )? {
        ShardStart::Committed => {
            report.outcome = "already committed";
            report.committed = Some(ptpdata_schemas::Store::open(out)?.manifest().clone());
            return Ok(report);
        }
        ShardStart::Done(_) => report.outcome = "already staged",
        ShardStart::Write(w) => {
            let outputs = write_parts(&p, &mine, 0, 0, &|i| w.part_writer(i), opts, progress, src)?;
            let meta = DatasetMeta {
                dataset_name: opts
                    .dataset_name
                    .clone()
                    .unwrap_or(p.plan.dataset_name.clone()),
                fps: p.plan.fps,
                env: p.plan.env.clone(),
                sources: p.opened.provenance()?,
                allow_nonfinite: opts.settings.allow_nonfinite,
            };
            let rec = w.finish(outputs, meta)?;
            for part in &rec.parts {
                report.episodes_written += part.episodes.len() as u64;
                report.frames_written += part.episodes.iter().map(|e| e.length).sum::<u64>();
            }
        }
    }
    report.missing = ptpdata_schemas::shard::plan_status(out, &plan_id)?.missing;
    if commit && report.missing.is_empty() {
        // Two shards finishing at once both try; the store's lock orders them and the second
        // finds the first one's commit.
        let c = ptpdata_schemas::shard::commit_plan(out, &plan_id, opts.writer.clone())?;
        report.committed = Some(c.manifest);
    }
    Ok(report)
}

/// What every shard of a set must agree on, hashed: the source (path and format), the features,
/// the episodes (names, lengths), the part plan, the shard count and the writer's settings.
fn plan_id(src: &Path, p: &Prepared, count: usize, opts: &IngestOptions) -> Result<String> {
    let abs = std::fs::canonicalize(src).unwrap_or_else(|_| src.to_path_buf());
    let eps: Vec<(&str, usize)> = p
        .plan
        .episodes
        .iter()
        .map(|e| (e.source_name.as_str(), e.len))
        .collect();
    let key = serde_json::json!({
        "source": abs.display().to_string(),
        "format": p.source.name(),
        "features": p.plan.features,
        "episodes": eps,
        "parts": p.parts,
        "shards": count,
        "zstd_level": opts.writer.zstd_level,
        "row_group_bytes": opts.writer.row_group_bytes,
        "dataset_name": opts.dataset_name,
    });
    let bytes = serde_json::to_vec(&key).map_err(|e| Error::Store(e.into()))?;
    Ok(blake3::hash(&bytes).to_hex()[..16].to_string())
}

/// Writes the parts `which` (indices into `p.parts`) on `opts.threads` workers; the merged
/// statistics ride on the first output (the commit merges every part's builder).
#[allow(clippy::too_many_arguments)]
fn write_parts(
    p: &Prepared,
    which: &[usize],
    first_episode: u64,
    first_part: usize,
    make_part: &PartFactory<'_>,
    opts: &IngestOptions,
    progress: &dyn Progress,
    src: &Path,
) -> Result<Vec<PartOutput>> {
    let plan = &p.plan;
    let opened = &*p.opened;
    let parts: Vec<&Vec<usize>> = which.iter().map(|&k| &p.parts[k]).collect();
    let frames: u64 = parts
        .iter()
        .flat_map(|e| e.iter())
        .map(|&i| plan.episodes[i].len as u64)
        .sum();
    progress.start(parts.iter().map(|e| e.len() as u64).sum(), frames);
    // Whole parts are the unit of parallelism; threads left over (a store with fewer parts than
    // threads) inflate chunks inside each episode. A pool of one is not used at all: rayon's
    // idle workers spin, which costs more than it brings when every core already has a part.
    let threads = opts.threads.max(1);
    let workers = threads.min(parts.len()).max(1);
    let inner = threads / workers;
    tracing::info!(
        parts = parts.len(),
        workers,
        threads_per_episode = inner,
        frames,
        "ingest plan"
    );
    let pool = if inner > 1 {
        Some(
            rayon::ThreadPoolBuilder::new()
                .num_threads(inner)
                .build()
                .map_err(|e| Error::Io {
                    path: src.to_path_buf(),
                    source: std::io::Error::other(e.to_string()),
                })?,
        )
    } else {
        None
    };
    let next = AtomicUsize::new(0);
    let abort = AtomicBool::new(false);
    let outputs: Mutex<Vec<PartOutput>> = Mutex::new(Vec::new());
    // Statistics are merged as parts finish, in part order (the order the commit would use), so
    // only the parts still out of order keep a builder of their own: statistics memory stays
    // at a few builders' budgets however many parts the store has.
    let merged: Mutex<(
        usize,
        std::collections::BTreeMap<usize, StatsBuilder>,
        StatsBuilder,
    )> = Mutex::new((0, Default::default(), StatsBuilder::new(&plan.features)));
    let errors: Mutex<Vec<(usize, Error)>> = Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..workers {
            s.spawn(|| loop {
                let k = next.fetch_add(1, Ordering::SeqCst);
                if k >= parts.len() || abort.load(Ordering::SeqCst) {
                    return;
                }
                let res = write_part(
                    make_part,
                    opened,
                    plan,
                    parts[k],
                    first_part + which[k],
                    first_episode,
                    pool.as_ref(),
                    &abort,
                    progress,
                    src,
                );
                match res {
                    Ok(mut o) => {
                        let st = std::mem::replace(&mut o.stats, StatsBuilder::new(&plan.features));
                        {
                            let mut m = merged.lock().expect("not poisoned");
                            let (next, pending, all) = &mut *m;
                            pending.insert(k, st);
                            while let Some(s) = pending.remove(next) {
                                all.merge(s);
                                *next += 1;
                            }
                        }
                        outputs.lock().expect("not poisoned").push(o)
                    }
                    Err(e) => {
                        abort.store(true, Ordering::SeqCst);
                        errors.lock().expect("not poisoned").push((k, e));
                        return;
                    }
                }
            });
        }
    });
    let mut errors = errors.into_inner().expect("not poisoned");
    if !errors.is_empty() {
        // The first part's own failure: a part that only stopped because another failed says
        // nothing of why (the disk that filled up, say), so it comes last.
        errors.sort_by_key(|(k, e)| (matches!(e, Error::Aborted), *k));
        return Err(errors.remove(0).1);
    }
    let mut outputs = outputs.into_inner().expect("not poisoned");
    outputs.sort_by_key(|o| o.index);
    if let Some(first) = outputs.first_mut() {
        first.stats = merged.into_inner().expect("not poisoned").2;
    }
    Ok(outputs)
}

/// Milliseconds, for log fields.
fn ms(d: Duration) -> u64 {
    d.as_millis() as u64
}
