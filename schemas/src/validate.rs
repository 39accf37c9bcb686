//! `validate`: re-read every file of a store and check it against its manifest.
//!
//! Checks, each reported with the file and the place inside it:
//! - every listed file exists with the recorded size and blake3; the content hash matches;
//! - no unlisted frame part lies in `frames/`;
//! - the episode table is contiguous (indices `0..n`, row ranges adjacent, lengths consistent,
//!   totals equal the manifest's);
//! - each frame part has the manifest's schema; every row belongs to the episode the table says,
//!   frame indices run `0, 1, …, length-1`, and each episode sits in the row group recorded;
//! - float features hold no NaN/Inf (unless the store was ingested with `--allow-nonfinite`, in
//!   which case they are counted as warnings);
//! - `stats.json` parses and covers every feature and episode.
//!
//! Validation never stops at the first problem: it collects them all.

use std::collections::BTreeSet;

use arrow_array::{Array, Int64Array};
use serde::Serialize;

use crate::manifest::{content_hash, part_path, FRAMES_DIR};
use crate::reader::{values_from_arrow, Store};
use crate::writer::frames_schema;

/// One thing wrong with a store.
#[derive(Clone, Debug, Serialize)]
pub struct Problem {
    /// File relative to the store root.
    pub file: String,
    /// Where inside it (episode, frame, column), when known.
    pub location: Option<String>,
    /// What is wrong.
    pub message: String,
}

/// The outcome of [`validate`].
#[derive(Clone, Debug, Serialize, Default)]
pub struct ValidationReport {
    /// Files whose bytes were re-read and hashed.
    pub files_checked: usize,
    /// Episodes checked.
    pub episodes: u64,
    /// Frames checked.
    pub frames: u64,
    /// Failures.
    pub problems: Vec<Problem>,
    /// Tolerated oddities (non-finite values in an `--allow-nonfinite` store).
    pub warnings: Vec<Problem>,
}

impl ValidationReport {
    /// True when nothing failed.
    pub fn ok(&self) -> bool {
        self.problems.is_empty()
    }
}

/// Progress of a long check, in bytes: `start` once with the total, then `advance` as work is
/// done. The CLI draws a bar with it; libraries pass [`NoProgress`].
pub trait ByteProgress: Sync {
    /// The total amount of work, in bytes.
    fn start(&self, _total: u64) {}
    /// `n` more bytes are done.
    fn advance(&self, _n: u64) {}
}

/// Reports nothing.
pub struct NoProgress;

impl ByteProgress for NoProgress {}

/// Validates an opened store.
pub fn validate(store: &Store) -> ValidationReport {
    validate_with_progress(store, &NoProgress)
}

/// [`validate`], reporting progress: every file is hashed once and every frame part decoded
/// once, so the total is the listed files' bytes plus the frame parts' bytes.
pub fn validate_with_progress(store: &Store, progress: &dyn ByteProgress) -> ValidationReport {
    crate::pq::guard(|| validate_unguarded(store, progress)).unwrap_or_else(|what| {
        ValidationReport {
            problems: vec![Problem {
                file: "frames".into(),
                location: None,
                message: what,
            }],
            ..ValidationReport::default()
        }
    })
}

fn validate_unguarded(store: &Store, progress: &dyn ByteProgress) -> ValidationReport {
    let mut r = ValidationReport::default();
    let m = store.manifest();
    let part_bytes = |rel: &str| {
        m.files
            .iter()
            .find(|f| f.path == rel)
            .map(|f| f.bytes)
            .unwrap_or(0)
    };
    let listed_bytes: u64 = m.files.iter().map(|f| f.bytes).sum();
    let frames_bytes: u64 = m
        .files
        .iter()
        .filter(|f| f.path.starts_with(FRAMES_DIR))
        .map(|f| f.bytes)
        .sum();
    progress.start(listed_bytes + frames_bytes);
    let p = |file: &str, loc: Option<String>, msg: String| Problem {
        file: file.to_string(),
        location: loc,
        message: msg,
    };

    // 1. files, sizes, hashes, content hash
    for f in &m.files {
        let hashed = store.hash_file(&f.path);
        progress.advance(f.bytes);
        match hashed {
            Ok((h, n)) => {
                r.files_checked += 1;
                if n != f.bytes {
                    r.problems.push(p(
                        &f.path,
                        None,
                        format!("size is {n} bytes, manifest says {}", f.bytes),
                    ));
                } else if h != f.blake3 {
                    r.problems.push(p(
                        &f.path,
                        None,
                        format!("blake3 is {h}, manifest says {}", f.blake3),
                    ));
                }
            }
            Err(e) => r
                .problems
                .push(p(&f.path, None, format!("cannot read: {e}"))),
        }
    }
    if content_hash(&m.files) != m.content_hash {
        r.problems.push(p(
            "manifest.json",
            Some("content_hash".into()),
            "content hash does not match the file list".into(),
        ));
    }
    let listed: BTreeSet<&str> = m.files.iter().map(|f| f.path.as_str()).collect();
    for rel in store.list_dir(FRAMES_DIR).unwrap_or_default() {
        if !listed.contains(rel.as_str()) {
            r.problems
                .push(p(&rel, None, "file is not listed in the manifest".into()));
        }
    }

    // 2. episode table
    let eps = store.episodes();
    let mut row = 0u64;
    for (i, e) in eps.iter().enumerate() {
        let loc = Some(format!("episode {i} ({})", e.source_name));
        if e.episode_index != i as u64 {
            r.problems.push(p(
                "episodes.parquet",
                loc.clone(),
                format!("episode_index is {}, expected {i}", e.episode_index),
            ));
        }
        if e.from_row != row || e.to_row != e.from_row + e.length {
            r.problems.push(p(
                "episodes.parquet",
                loc.clone(),
                format!(
                    "rows {}..{} for length {}, expected {row}..{}",
                    e.from_row,
                    e.to_row,
                    e.length,
                    row + e.length
                ),
            ));
        }
        if e.length == 0 {
            r.problems
                .push(p("episodes.parquet", loc, "episode has no frames".into()));
        }
        row = e.from_row.max(row) + e.length;
    }
    if eps.len() as u64 != m.num_episodes || row != m.num_frames {
        r.problems.push(p(
            "episodes.parquet",
            None,
            format!(
                "{} episodes / {row} frames, manifest says {} / {}",
                eps.len(),
                m.num_episodes,
                m.num_frames
            ),
        ));
    }

    // 3. frame parts
    let expected_schema = frames_schema(&m.features);
    let mut parts: Vec<u32> = eps.iter().map(|e| e.part).collect();
    parts.dedup();
    for part in parts {
        let rel = part_path(part as usize);
        // Decoding advances the bar by the part's share of bytes per batch of rows; whatever
        // is left (a part that stopped early) is added when the part is done.
        let (bytes, mut done) = (part_bytes(&rel), 0u64);
        let rows: u64 = eps
            .iter()
            .filter(|e| e.part == part)
            .map(|e| e.length)
            .sum::<u64>()
            .max(1);
        'part: {
            let file = match store.open_blob(&rel) {
                Ok(f) => f,
                Err(e) => {
                    r.problems.push(p(&rel, None, format!("cannot open: {e}")));
                    break 'part;
                }
            };
            let builder = match crate::pq::open_reader(file) {
                Ok(b) => b,
                Err(e) => {
                    r.problems
                        .push(p(&rel, None, format!("not a readable parquet file: {e}")));
                    break 'part;
                }
            };
            let got: Vec<_> = builder
                .schema()
                .fields()
                .iter()
                .map(|f| (f.name().clone(), f.data_type().clone()))
                .collect();
            let want: Vec<_> = expected_schema
                .fields()
                .iter()
                .map(|f| (f.name().clone(), f.data_type().clone()))
                .collect();
            if got != want {
                r.problems.push(p(
                    &rel,
                    None,
                    format!("schema {got:?} differs from the manifest's features {want:?}"),
                ));
                break 'part;
            }
            let groups = builder.metadata().num_row_groups();
            let row_group_rows: Vec<i64> = (0..groups)
                .map(|g| builder.metadata().row_group(g).num_rows())
                .collect();
            let reader = match builder.with_batch_size(8192).build() {
                Ok(rd) => rd,
                Err(e) => {
                    r.problems.push(p(&rel, None, format!("cannot read: {e}")));
                    break 'part;
                }
            };
            // Expected sequence of (episode, length, row_group) in this part.
            let mine: Vec<(usize, &crate::episodes::EpisodeRecord)> = eps
                .iter()
                .enumerate()
                .filter(|(_, e)| e.part == part)
                .collect();
            let mut group_rows = vec![0i64; groups];
            for (_, e) in &mine {
                if let Some(g) = group_rows.get_mut(e.row_group as usize) {
                    *g += e.length as i64;
                } else {
                    r.problems.push(p(
                        &rel,
                        Some(format!("episode {}", e.episode_index)),
                        format!(
                            "row group {} does not exist ({groups} in file)",
                            e.row_group
                        ),
                    ));
                }
            }
            if group_rows != row_group_rows {
                r.problems.push(p(&rel, None, format!("row groups hold {row_group_rows:?} rows, the episode table says {group_rows:?}")));
            }
            let (mut k, mut frame) = (0usize, 0u64);
            let mut reported_order = false;
            for batch in reader {
                let batch = match batch {
                    Ok(b) => b,
                    Err(e) => {
                        r.problems.push(p(&rel, None, format!("decode error: {e}")));
                        break;
                    }
                };
                let share = bytes * batch.num_rows() as u64 / rows;
                progress.advance(share.min(bytes - done));
                done = (done + share).min(bytes);
                let epi = batch
                    .column(0)
                    .as_any()
                    .downcast_ref::<Int64Array>()
                    .cloned();
                let fri = batch
                    .column(1)
                    .as_any()
                    .downcast_ref::<Int64Array>()
                    .cloned();
                let (Some(epi), Some(fri)) = (epi, fri) else {
                    break;
                };
                let mut first_row_ep = Vec::with_capacity(batch.num_rows());
                for row in 0..batch.num_rows() {
                    while k < mine.len() && frame >= mine[k].1.length {
                        k += 1;
                        frame = 0;
                    }
                    let Some((_, e)) = mine.get(k) else {
                        if !reported_order {
                            r.problems.push(p(
                                &rel,
                                None,
                                "more rows than the episode table lists".into(),
                            ));
                            reported_order = true;
                        }
                        break;
                    };
                    first_row_ep.push((e.episode_index, frame));
                    if !reported_order
                        && (epi.value(row) as u64 != e.episode_index
                            || fri.value(row) as u64 != frame)
                    {
                        r.problems.push(p(
                        &rel,
                        Some(format!("episode {} frame {frame}", e.episode_index)),
                        format!("row has episode_index {} frame_index {}: frame indices must run 0..length-1 in episode order", epi.value(row), fri.value(row)),
                    ));
                        reported_order = true;
                    }
                    frame += 1;
                    r.frames += 1;
                }
                for (fi, feat) in m.features.iter().enumerate() {
                    if !feat.dtype.is_float() {
                        continue;
                    }
                    let Ok(v) = values_from_arrow(feat, batch.column(3 + fi)) else {
                        continue;
                    };
                    if let Some(at) = v.first_nonfinite() {
                        let row = at / feat.elements().max(1);
                        let (ep, fr) = first_row_ep.get(row).copied().unwrap_or((u64::MAX, 0));
                        let prob = p(
                            &rel,
                            Some(format!("episode {ep} frame {fr} column {}", feat.name)),
                            "NaN or Inf value".into(),
                        );
                        if m.allow_nonfinite {
                            r.warnings.push(prob);
                        } else {
                            r.problems.push(prob);
                        }
                    }
                }
            }
            if k + 1 < mine.len() || (k < mine.len() && frame < mine[k].1.length) {
                r.problems.push(p(
                    &rel,
                    None,
                    "fewer rows than the episode table lists".into(),
                ));
            }
        }
        progress.advance(bytes - done);
    }
    r.episodes = eps.len() as u64;

    // 4. stats
    match store.stats() {
        Ok(s) => {
            for f in &m.features {
                if !s.features.contains_key(&f.name) {
                    r.problems.push(p(
                        "stats.json",
                        None,
                        format!("no statistics for feature {:?}", f.name),
                    ));
                }
            }
            if s.episodes.len() != eps.len() {
                r.problems.push(p(
                    "stats.json",
                    None,
                    format!(
                        "{} per-episode entries for {} episodes",
                        s.episodes.len(),
                        eps.len()
                    ),
                ));
            }
        }
        Err(e) => r.problems.push(p("stats.json", None, e.to_string())),
    }
    r
}
