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
    assert_eq!(
        std::fs::read_dir(d.path()).unwrap().count(),
        0,
        "no temporary directory left"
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
