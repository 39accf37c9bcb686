//! The streaming sampler against the in-memory one on a real store: same windows, same
//! contents, memory bounded by the shuffle buffer.

use std::collections::BTreeMap;

use ptpdata_sampler::{Batch, Sampler, Selection, StreamingSampler, WindowSpec};
use ptpdata_schemas::*;

fn store(dir: &std::path::Path, lens: &[usize]) -> Store {
    let features = vec![
        Feature {
            name: "obs.x".into(),
            dtype: DType::Float64,
            shape: vec![3],
            kind: FeatureKind::State,
        },
        Feature {
            name: "actions".into(),
            dtype: DType::Float32,
            shape: vec![2],
            kind: FeatureKind::Action,
        },
    ];
    let w = StoreWriter::create(
        dir,
        features.clone(),
        WriteMode::CreateNew,
        WriterOptions {
            row_group_bytes: 200,
            ..WriterOptions::default()
        },
    )
    .unwrap();
    let mut pw = w.part_writer(0).unwrap();
    let mut stats = StatsBuilder::new(&features);
    for (e, &len) in lens.iter().enumerate() {
        let data = EpisodeData {
            len,
            columns: vec![
                Values::Float64((0..len * 3).map(|i| (e * 1000 + i) as f64 * 0.5).collect()),
                Values::Float32((0..len * 2).map(|i| -((e * 1000 + i) as f32)).collect()),
            ],
            timestamps: None,
        };
        stats.add_episode(e as u64, &data);
        pw.write_episode(
            EpisodeInfo {
                episode_index: e as u64,
                source_name: format!("ep{e}"),
                splits: vec![],
                metadata: "{}".into(),
            },
            data,
        )
        .unwrap();
    }
    w.commit(vec![pw.finish(stats).unwrap()], DatasetMeta::default())
        .unwrap();
    Store::open(dir).unwrap()
}

type Key = (u64, i64);
type Contents = (Vec<u32>, Vec<u32>, Vec<u8>, Vec<u8>);

fn windows_of(b: &Batch, spec: &WindowSpec, out: &mut BTreeMap<Key, Contents>) {
    let (n, h) = (spec.n_obs, spec.horizon);
    for k in 0..b.size {
        let obs = b.obs[0][k * n * 3..(k + 1) * n * 3]
            .iter()
            .map(|x| x.to_bits())
            .collect();
        let act = b.actions[k * h * 2..(k + 1) * h * 2]
            .iter()
            .map(|x| x.to_bits())
            .collect();
        let prev = out.insert(
            b.anchors[k],
            (
                obs,
                act,
                b.obs_is_pad[k * n..(k + 1) * n].to_vec(),
                b.action_is_pad[k * h..(k + 1) * h].to_vec(),
            ),
        );
        assert!(prev.is_none(), "window {:?} produced twice", b.anchors[k]);
    }
}

#[test]
fn streaming_equals_in_memory_and_stays_within_its_buffer() {
    let d = tempfile::tempdir().unwrap();
    let lens = [7, 30, 2, 18, 25, 11, 40, 9];
    let s = store(&d.path().join("s"), &lens);
    let spec = WindowSpec {
        n_obs: 3,
        horizon: 6,
        subsample: 2,
        pad_before: 2,
        pad_after: 3,
    };
    let keys = vec!["obs.x".to_string()];
    let mem = Sampler::from_store(&s, spec, &keys, "actions", &Selection::All).unwrap();
    let mut want = BTreeMap::new();
    let all: Vec<usize> = (0..mem.len()).collect();
    for ids in all.chunks(16) {
        let mut b = Batch::default();
        mem.fill_batch(ids, &mut b);
        windows_of(&b, &spec, &mut want);
    }
    let frame_bytes = (3 + 2) * 4;
    let bound = 60 * frame_bytes; // less than two of the long episodes
    let st = StreamingSampler::new(&s, spec, &keys, "actions", &Selection::All, bound, 9).unwrap();
    for epoch in 0..2 {
        let mut got = BTreeMap::new();
        let mut order = Vec::new();
        let stats = st
            .epoch(epoch, 16, |b| {
                assert!(b.size <= 16);
                order.extend(b.anchors.iter().copied());
                windows_of(b, &spec, &mut got);
            })
            .unwrap();
        assert_eq!(got, want, "epoch {epoch}: same windows, same contents");
        assert_eq!(stats.windows as usize, mem.len());
        let largest = lens.iter().max().unwrap() * frame_bytes;
        assert!(
            stats.max_buffered_bytes <= bound.max(largest),
            "buffer held {} bytes, bound {bound}",
            stats.max_buffered_bytes
        );
        assert!(stats.max_buffered_bytes > 0);
        let eligible = lens.iter().filter(|&&l| !spec.starts(l).is_empty()).count() as u64;
        assert_eq!(stats.episodes_read, eligible);
        // the order is shuffled: not DP's episode-by-episode order
        let mut sorted = order.clone();
        sorted.sort();
        assert_ne!(order, sorted);
        // reading several episodes at a time (as for a store on object storage) changes
        // nothing: the same batches in the same order
        for readers in [3, 8] {
            let par = StreamingSampler::new(&s, spec, &keys, "actions", &Selection::All, bound, 9)
                .unwrap()
                .with_readers(readers);
            let (mut again, mut batches_a, mut batches_b) = (Vec::new(), Vec::new(), Vec::new());
            let pstats = par
                .epoch(epoch, 16, |b| {
                    again.extend(b.anchors.iter().copied());
                    batches_a.push((b.obs.clone(), b.actions.clone()));
                })
                .unwrap();
            st.epoch(epoch, 16, |b| {
                batches_b.push((b.obs.clone(), b.actions.clone()))
            })
            .unwrap();
            assert_eq!(again, order, "{readers} readers: the same order");
            assert_eq!(batches_a, batches_b, "{readers} readers: the same batches");
            assert_eq!(pstats, stats);
        }
    }
}

#[test]
fn a_buffer_smaller_than_an_episode_still_streams_one_at_a_time() {
    let d = tempfile::tempdir().unwrap();
    let s = store(&d.path().join("s"), &[12, 15, 13]);
    let spec = WindowSpec {
        n_obs: 2,
        horizon: 4,
        subsample: 1,
        pad_before: 0,
        pad_after: 0,
    };
    let st = StreamingSampler::new(
        &s,
        spec,
        &["obs.x".into()],
        "actions",
        &Selection::All,
        1,
        0,
    )
    .unwrap();
    let stats = st.epoch(0, 8, |_| {}).unwrap();
    assert_eq!(stats.max_buffered_bytes, 15 * 20, "one episode at a time");
    assert_eq!(stats.windows, (12 - 3) + (15 - 3) + (13 - 3));
}

#[test]
fn f16_observations_are_within_half_precision_and_actions_exact() {
    let d = tempfile::tempdir().unwrap();
    let s = store(&d.path().join("s"), &[12, 15, 13]);
    let spec = WindowSpec {
        n_obs: 2,
        horizon: 4,
        subsample: 1,
        pad_before: 1,
        pad_after: 1,
    };
    let keys = vec!["obs.x".to_string()];
    let full = Sampler::from_store(&s, spec, &keys, "actions", &Selection::All).unwrap();
    let half = Sampler::from_store_as(
        &s,
        spec,
        &keys,
        "actions",
        &Selection::All,
        ptpdata_sampler::Precision::F16,
    )
    .unwrap();
    let ids: Vec<usize> = (0..full.len()).collect();
    let (mut a, mut b) = (Batch::default(), Batch::default());
    full.fill_batch(&ids, &mut a);
    half.fill_batch(&ids, &mut b);
    assert_eq!(a.actions, b.actions, "actions stay f32");
    assert_eq!(a.obs_is_pad, b.obs_is_pad);
    for (x, y) in a.obs[0].iter().zip(&b.obs[0]) {
        assert!((x - y).abs() <= x.abs() * 1e-3 + 1e-3, "{x} vs {y}");
    }
}
