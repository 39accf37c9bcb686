//! The store contract through the library API: parts, row groups aligned to episodes, single
//! episode reads, append, and the guarantee that an uncommitted write leaves nothing.

use ptpdata_schemas::writer::WriterOptions;
use ptpdata_schemas::*;

fn features() -> Vec<Feature> {
    vec![
        Feature {
            name: "actions".into(),
            dtype: DType::Float32,
            shape: vec![2],
            kind: FeatureKind::Action,
        },
        Feature {
            name: "done".into(),
            dtype: DType::Bool,
            shape: vec![],
            kind: FeatureKind::Other,
        },
        Feature {
            name: "cam".into(),
            dtype: DType::Uint8,
            shape: vec![2, 2, 3],
            kind: FeatureKind::Image,
        },
    ]
}

fn episode(ep: u64, len: usize) -> EpisodeData {
    EpisodeData {
        len,
        columns: vec![
            Values::Float32((0..len * 2).map(|i| ep as f32 * 100.0 + i as f32).collect()),
            Values::Bool((0..len).map(|t| t + 1 == len).collect()),
            Values::Uint8((0..len * 12).map(|i| (ep as usize * 7 + i) as u8).collect()),
        ],
        timestamps: Some((0..len).map(|t| t as f64 * 0.1).collect()),
    }
}

/// Writes episodes `lens` as parts of `per_part` episodes each.
fn write(
    dir: &std::path::Path,
    lens: &[usize],
    per_part: usize,
    mode: WriteMode,
    opts: WriterOptions,
) -> Manifest {
    let w = StoreWriter::create(dir, features(), mode, opts).unwrap();
    let first = w.first_episode_index();
    let mut outputs = Vec::new();
    for (k, chunk) in lens.chunks(per_part).enumerate() {
        let mut pw = w.part_writer(w.first_part_index() + k).unwrap();
        let mut stats = StatsBuilder::new(w.features());
        for (j, &len) in chunk.iter().enumerate() {
            let idx = first + (k * per_part + j) as u64;
            let data = episode(idx, len);
            stats.add_episode(idx, &data);
            let info = EpisodeInfo {
                episode_index: idx,
                source_name: format!("ep{idx}"),
                splits: vec!["train".into()],
                metadata: "{}".into(),
            };
            pw.write_episode(info, data).unwrap();
        }
        outputs.push(pw.finish(stats).unwrap());
    }
    w.commit(
        outputs,
        DatasetMeta {
            dataset_name: "t".into(),
            fps: Some(10.0),
            ..DatasetMeta::default()
        },
    )
    .unwrap()
}

#[test]
fn episodes_read_back_exactly_from_their_row_group() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("s");
    // 21 raw bytes a frame (8 + 1 + 12) under a 100-byte row-group bound: several row groups.
    let opts = WriterOptions {
        row_group_bytes: 100,
        ..WriterOptions::default()
    };
    let lens = [3usize, 1, 4, 2, 5];
    let m = write(&root, &lens, 2, WriteMode::CreateNew, opts);
    assert_eq!(m.num_episodes, 5);
    assert_eq!(m.num_frames, 15);
    let store = Store::open(&root).unwrap();
    let eps = store.episodes();
    assert_eq!(
        eps.iter().map(|e| e.part).collect::<Vec<_>>(),
        [0, 0, 1, 1, 2]
    );
    assert!(
        eps.iter().any(|e| e.row_group > 0),
        "the small bound must split parts into row groups"
    );
    for (i, &len) in lens.iter().enumerate() {
        let b = store.read_episode(i).unwrap();
        assert_eq!(b.num_rows(), len);
        let want = episode(i as u64, len);
        for (f, col) in store.manifest().features.iter().zip(want.columns.iter()) {
            let got = reader::values_from_arrow(f, b.column_by_name(&f.name).unwrap()).unwrap();
            assert_eq!(&got, col, "episode {i} feature {}", f.name);
        }
    }
    assert!(validate(&store).ok(), "{:?}", validate(&store).problems);
    // The progress a bar draws adds up to the total it was given (files hashed + parts decoded).
    let counted = Counted::default();
    assert!(validate_with_progress(&store, &counted).ok());
    let (total, done) = counted.get();
    let listed: u64 = store.manifest().files.iter().map(|f| f.bytes).sum();
    assert!(total > listed && done == total, "{done} of {total}");
    let st = store.stats().unwrap();
    assert_eq!(st.features["actions"].count, 15);
    assert_eq!(st.episodes.len(), 5);
}

#[test]
fn append_continues_indices_and_parts() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("s");
    write(
        &root,
        &[2, 3],
        1,
        WriteMode::CreateNew,
        WriterOptions::default(),
    );
    let m = write(&root, &[4], 1, WriteMode::Append, WriterOptions::default());
    assert_eq!((m.version, m.num_episodes, m.num_frames), (2, 3, 9));
    let store = Store::open(&root).unwrap();
    assert_eq!(store.episodes()[2].part, 2);
    assert_eq!(store.episodes()[2].from_row, 5);
    let b = store.read_episode(2).unwrap();
    let got =
        reader::values_from_arrow(&features()[0], b.column_by_name("actions").unwrap()).unwrap();
    assert_eq!(got, episode(2, 4).columns[0]);
    assert!(validate(&store).ok());
    assert_eq!(store.stats().unwrap().features["cam"].count, 9);
}

#[test]
fn dropped_writer_leaves_nothing_and_refuses_existing() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("s");
    {
        let w = StoreWriter::create(
            &root,
            features(),
            WriteMode::CreateNew,
            WriterOptions::default(),
        )
        .unwrap();
        let mut pw = w.part_writer(0).unwrap();
        pw.write_episode(
            EpisodeInfo {
                episode_index: 0,
                ..EpisodeInfo::default()
            },
            episode(0, 3),
        )
        .unwrap();
        // dropped without commit
    }
    assert!(!root.exists());
    let left: Vec<String> = std::fs::read_dir(d.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        left,
        vec![".s.lock".to_string()],
        "no temporary directory left (only the writers' lock file)"
    );
    write(
        &root,
        &[1],
        1,
        WriteMode::CreateNew,
        WriterOptions::default(),
    );
    assert!(matches!(
        StoreWriter::create(
            &root,
            features(),
            WriteMode::CreateNew,
            WriterOptions::default()
        ),
        Err(Error::Exists(_))
    ));
    let wrong = vec![features()[0].clone()];
    assert!(matches!(
        StoreWriter::create(&root, wrong, WriteMode::Append, WriterOptions::default()),
        Err(Error::FeatureMismatch { .. })
    ));
}

#[test]
fn mismatched_episode_data_is_an_error_not_a_panic() {
    let d = tempfile::tempdir().unwrap();
    let w = StoreWriter::create(
        &d.path().join("s"),
        features(),
        WriteMode::CreateNew,
        WriterOptions::default(),
    )
    .unwrap();
    let mut pw = w.part_writer(0).unwrap();
    let mut bad = episode(0, 3);
    bad.columns[2] = Values::Uint8(vec![0; 5]);
    assert!(matches!(
        pw.write_episode(EpisodeInfo::default(), bad),
        Err(Error::Schema(_))
    ));
    let mut bad = episode(0, 3);
    bad.columns[0] = Values::Float64(vec![0.0; 6]);
    assert!(pw.write_episode(EpisodeInfo::default(), bad).is_err());
}

fn no_wait() -> WriterOptions {
    WriterOptions {
        lock_wait: std::time::Duration::ZERO,
        ..WriterOptions::default()
    }
}

fn commit_one(w: StoreWriter, len: usize) -> Result<Manifest> {
    let first = w.first_episode_index();
    let mut pw = w.part_writer(w.first_part_index()).unwrap();
    let mut stats = StatsBuilder::new(w.features());
    let data = episode(first, len);
    stats.add_episode(first, &data);
    pw.write_episode(
        EpisodeInfo {
            episode_index: first,
            source_name: format!("ep{first}"),
            splits: vec![],
            metadata: "{}".into(),
        },
        data,
    )
    .unwrap();
    let out = pw.finish(stats).unwrap();
    w.commit(vec![out], DatasetMeta::default())
}

#[test]
fn writers_of_one_store_exclude_each_other() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("s");
    let w1 = StoreWriter::create(&root, features(), WriteMode::CreateNew, no_wait()).unwrap();
    // a second writer of the same target, fresh or appending, cannot start while w1 runs
    for mode in [
        WriteMode::CreateNew,
        WriteMode::Append,
        WriteMode::Overwrite,
    ] {
        match StoreWriter::create(&root, features(), mode, no_wait()) {
            Err(Error::Busy { holder, lock, .. }) => {
                assert_eq!(holder, Some(std::process::id()));
                assert!(lock.ends_with(".s.lock"), "{}", lock.display());
            }
            other => panic!("{mode:?}: expected Busy, got {:?}", other.map(|_| ())),
        }
    }
    commit_one(w1, 3).unwrap();
    // after it, a fresh write is refused and an append builds on its version
    assert!(matches!(
        StoreWriter::create(&root, features(), WriteMode::CreateNew, no_wait()),
        Err(Error::Exists(_))
    ));
    let w = StoreWriter::create(&root, features(), WriteMode::Append, no_wait()).unwrap();
    assert_eq!(commit_one(w, 2).unwrap().version, 2);
    // a waiting writer proceeds once the holder is done
    let w1 = StoreWriter::create(&root, features(), WriteMode::Append, no_wait()).unwrap();
    let r2 = root.clone();
    let waiter = std::thread::spawn(move || {
        let w = StoreWriter::create(
            &r2,
            features(),
            WriteMode::Append,
            WriterOptions {
                lock_wait: std::time::Duration::from_secs(30),
                ..WriterOptions::default()
            },
        )
        .unwrap();
        commit_one(w, 4).unwrap().version
    });
    std::thread::sleep(std::time::Duration::from_millis(200));
    assert_eq!(commit_one(w1, 5).unwrap().version, 3);
    assert_eq!(waiter.join().unwrap(), 4);
    let s = Store::open(&root).unwrap();
    let lens: Vec<u64> = s.episodes().iter().map(|e| e.length).collect();
    assert_eq!(lens, vec![3, 2, 5, 4], "no append was lost");
}

#[test]
fn commit_never_replaces_what_it_did_not_read() {
    let d = tempfile::tempdir().unwrap();
    // a directory made at the target while a fresh write runs (empty, or with a file) survives
    for with_file in [false, true] {
        let root = d.path().join(format!("new-{with_file}"));
        let w = StoreWriter::create(&root, features(), WriteMode::CreateNew, no_wait()).unwrap();
        std::fs::create_dir(&root).unwrap();
        if with_file {
            std::fs::write(root.join("notes.txt"), b"mine").unwrap();
        }
        match commit_one(w, 3) {
            Err(Error::Changed { what, .. }) => assert!(what.contains("appeared"), "{what}"),
            other => panic!("expected Changed, got {:?}", other.map(|_| ())),
        }
        assert!(!root.join("manifest.json").exists());
        if with_file {
            assert_eq!(std::fs::read(root.join("notes.txt")).unwrap(), b"mine");
        }
    }
    // a store rewritten by a writer that did not lock is not overwritten by an append
    let root = d.path().join("s");
    write(
        &root,
        &[2],
        1,
        WriteMode::CreateNew,
        WriterOptions::default(),
    );
    let w = StoreWriter::create(&root, features(), WriteMode::Append, no_wait()).unwrap();
    let mpath = root.join("manifest.json");
    let mut m = std::fs::read(&mpath).unwrap();
    m.push(b'\n');
    std::fs::write(&mpath, &m).unwrap();
    assert!(matches!(commit_one(w, 3), Err(Error::Changed { .. })));
    assert_eq!(std::fs::read(&mpath).unwrap(), m, "the other version stays");
    let left: Vec<String> = std::fs::read_dir(d.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp-"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn appending_through_a_symlink_updates_the_store_and_keeps_the_link() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("real");
    write(
        &root,
        &[2],
        1,
        WriteMode::CreateNew,
        WriterOptions::default(),
    );
    let link = d.path().join("link");
    std::os::unix::fs::symlink(&root, &link).unwrap();
    let w = StoreWriter::create(&link, features(), WriteMode::Append, no_wait()).unwrap();
    assert_eq!(commit_one(w, 3).unwrap().version, 2);
    assert!(std::fs::symlink_metadata(&link)
        .unwrap()
        .file_type()
        .is_symlink());
    assert_eq!(Store::open(&root).unwrap().manifest().version, 2);
    assert_eq!(Store::open(&link).unwrap().manifest().num_episodes, 2);
}

#[test]
fn readers_refuse_damaged_files_and_inconsistent_indexes() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("s");
    write(
        &root,
        &[3, 4, 2],
        2,
        WriteMode::CreateNew,
        WriterOptions::default(),
    );
    let pristine = d.path().join("pristine");
    copy_tree(&root, &pristine);
    let reset = || {
        let _ = std::fs::remove_dir_all(&root);
        copy_tree(&pristine, &root);
    };
    let flip = |rel: &str| {
        let p = root.join(rel);
        let mut b = std::fs::read(&p).unwrap();
        let mid = b.len() / 2;
        b[mid] ^= 0x01;
        std::fs::write(&p, b).unwrap();
    };
    // a bit flip in a frame part: reads of its episodes fail, naming the file; other parts read
    flip("frames/part-00001.parquet");
    let s = Store::open(&root).unwrap();
    assert!(s.read_episode(0).is_ok());
    match s.read_episode(2) {
        Err(Error::Corrupt { file, what }) => {
            assert_eq!(file, "frames/part-00001.parquet");
            assert!(what.contains("blake3"), "{what}");
        }
        other => panic!("expected Corrupt, got {:?}", other.map(|b| b.num_rows())),
    }
    assert!(s.for_each_column_values(&[0], |_, _| {}).is_err());
    reset();
    // stats.json edited
    let sp = root.join("stats.json");
    let t = std::fs::read_to_string(&sp)
        .unwrap()
        .replacen("\"count\": 9", "\"count\": 8", 1);
    std::fs::write(&sp, t).unwrap();
    assert!(matches!(
        Store::open(&root).unwrap().stats(),
        Err(Error::Corrupt { file, .. }) if file == "stats.json"
    ));
    reset();
    // episodes.parquet damaged
    flip("episodes.parquet");
    assert!(matches!(
        Store::open(&root),
        Err(Error::Corrupt { file, .. }) if file == "episodes.parquet"
    ));
    reset();
}

fn copy_tree(src: &std::path::Path, dst: &std::path::Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), to).unwrap();
        }
    }
}

#[test]
fn feature_names_must_be_usable() {
    let d = tempfile::tempdir().unwrap();
    for (name, want) in [
        ("", "empty name"),
        ("timestamp", "index column"),
        ("actions", "two features"),
    ] {
        let mut f = features();
        if want == "two features" {
            f[1].name = "actions".into();
        } else {
            f[0].name = name.into();
        }
        match StoreWriter::create(&d.path().join("s"), f, WriteMode::CreateNew, no_wait()) {
            Err(Error::Schema(m)) => assert!(m.contains(want), "{m}"),
            other => panic!(
                "{name:?}: expected a schema error, got {:?}",
                other.map(|_| ())
            ),
        }
    }
    assert!(!d.path().join("s").exists());
}

/// Names that could leave a folder are refused by the writer too (issue 34), whatever source
/// or program writes the store.
#[test]
fn feature_names_that_are_paths_are_refused() {
    let d = tempfile::tempdir().unwrap();
    for name in ["../../../x", "a/b", ".cam", "a..b", "nul\0"] {
        let mut f = features();
        f[2].name = name.into();
        match StoreWriter::create(&d.path().join("s"), f, WriteMode::CreateNew, no_wait()) {
            Err(e @ Error::BadName { .. }) => {
                assert!(e.to_string().contains(&format!("{name:?}")), "{e}")
            }
            other => panic!("{name:?}: expected BadName, got {:?}", other.map(|_| ())),
        }
    }
    assert!(!d.path().join("s").exists());
}

/// A reader holds the version it opened (issue 34, item 7): after the store is replaced
/// (`--overwrite`, `--append`) its reads fail with `Replaced`, naming the store — before, a
/// reader whose parts had the same sizes served the new store's frames under the old manifest.
/// A file the reader had already read stays what it read.
#[test]
fn a_reader_of_a_replaced_store_fails_instead_of_reading_the_new_version() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("s");
    write(&dir, &[5, 6], 1, WriteMode::CreateNew, no_wait());
    let old = Store::open(&dir).unwrap();
    let first = old.read_episode(0).unwrap();
    // The same shapes, other values: what an overwrite with a re-recorded dataset looks like.
    let m = write(&dir, &[5, 6], 1, WriteMode::Overwrite, no_wait());
    // An overwrite is the next version, as on object storage (it used to start again at 1).
    assert_eq!(m.version, 2);
    for r in [
        old.read_episode(0).map(|_| ()),
        old.read_episode(1).map(|_| ()),
        old.stats().map(|_| ()),
    ] {
        match r {
            Err(e @ Error::Replaced { .. }) => {
                assert!(e.to_string().contains(&dir.display().to_string()), "{e}")
            }
            other => panic!("expected Replaced, got {other:?}"),
        }
    }
    let new = Store::open(&dir).unwrap();
    assert_eq!(new.read_episode(0).unwrap(), first);
    // An append replaces the store too.
    write(&dir, &[3], 1, WriteMode::Append, no_wait());
    assert!(matches!(new.read_episode(1), Err(Error::Replaced { .. })));
    assert_eq!(Store::open(&dir).unwrap().episodes().len(), 3);
}

/// A [`ByteProgress`] that counts.
#[derive(Default)]
struct Counted(std::sync::Mutex<(u64, u64)>);

impl Counted {
    fn get(&self) -> (u64, u64) {
        *self.0.lock().unwrap()
    }
}

impl ByteProgress for Counted {
    fn start(&self, total: u64) {
        self.0.lock().unwrap().0 = total;
    }
    fn advance(&self, n: u64) {
        self.0.lock().unwrap().1 += n;
    }
}
