//! The cache store on real stores with real TorchScript modules (traced from Rust with
//! `CModule::create_by_tracing`, saved, and loaded back as a user's exported encoder would be).
//!
//! The fixture encoder computes per-channel means and maxima of each preprocessed image, so every
//! embedding row can be checked against the store's pixels computed independently here: a
//! misaligned row, a wrong crop or a wrong normalisation shows up as a wrong value.

use std::path::{Path, PathBuf};

use ptpdata_cache_store::tch::{self, CModule, Kind, Tensor};
use ptpdata_cache_store::{
    build, cached_sampler, cached_streaming_sampler, gc, list, open_encoder, verify, Access,
    BuildOptions, BuildOutcome, BuildReport, CacheEntry, CachedFrames, EmbeddingDtype, EncoderSpec,
    Error, ImageInput, Result,
};
use ptpdata_sampler::{Selection, WindowSpec};
use ptpdata_schemas::*;

const H: usize = 10;
const W: usize = 12;

fn pixel(ep: usize, t: usize, y: usize, x: usize, c: usize) -> u8 {
    ((ep * 37 + t * 11 + y * 7 + x * 3 + c * 50) % 251) as u8
}

fn episode(ep: usize, len: usize) -> EpisodeData {
    let mut img = Vec::with_capacity(len * H * W * 3);
    for t in 0..len {
        for y in 0..H {
            for x in 0..W {
                for c in 0..3 {
                    img.push(pixel(ep, t, y, x, c));
                }
            }
        }
    }
    EpisodeData {
        len,
        columns: vec![
            Values::Uint8(img),
            Values::Float64((0..len * 2).map(|i| (ep * 100 + i) as f64).collect()),
            Values::Float32((0..len).map(|t| (ep * 1000 + t) as f32).collect()),
        ],
        timestamps: None,
    }
}

fn features() -> Vec<Feature> {
    vec![
        Feature {
            name: "obs.cam".into(),
            dtype: DType::Uint8,
            shape: vec![H, W, 3],
            kind: FeatureKind::Image,
        },
        Feature {
            name: "obs.pos".into(),
            dtype: DType::Float64,
            shape: vec![2],
            kind: FeatureKind::State,
        },
        Feature {
            name: "actions".into(),
            dtype: DType::Float32,
            shape: vec![1],
            kind: FeatureKind::Action,
        },
    ]
}

/// Writes episodes `eps` (index, length) with small row groups (~3 episodes each).
fn write(dir: &Path, eps: &[(usize, usize)], mode: WriteMode) -> Store {
    let opts = WriterOptions {
        row_group_bytes: 3 * 20 * H * W * 3,
        ..WriterOptions::default()
    };
    let data = eps.iter().map(|&(e, len)| (e as u64, episode(e, len)));
    write_store(dir, features(), mode, opts, data).unwrap()
}

fn lens(from: usize, to: usize) -> Vec<(usize, usize)> {
    (from..to).map(|e| (e, 15 + (e * 7) % 11)).collect()
}

/// Saves the per-channel mean/max encoder to `dir/enc.pt` (+ `enc.json` with `spec`).
fn mean_max_encoder(dir: &Path, spec: &EncoderSpec, image_shape: [i64; 3]) -> PathBuf {
    let [c, h, w] = image_shape;
    let x = Tensor::zeros([2, c, h, w], (Kind::Float, tch::Device::Cpu));
    let m = CModule::create_by_tracing("MeanMax", "forward", &[x], &mut |xs| {
        vec![Tensor::cat(
            &[
                xs[0].mean_dim(&[2i64, 3][..], false, Kind::Float),
                xs[0].amax(&[2i64, 3][..], false),
            ],
            1,
        )]
    })
    .unwrap();
    let p = dir.join("enc.pt");
    m.save(&p).unwrap();
    std::fs::write(dir.join("enc.json"), serde_json::to_vec(spec).unwrap()).unwrap();
    p
}

fn crop_spec() -> EncoderSpec {
    EncoderSpec {
        images: vec![ImageInput {
            feature: "obs.cam".into(),
            resize: None,
            crop: Some([6, 8]),
            mean: Some(vec![0.5, 0.5, 0.5]),
            std: Some(vec![0.5, 0.25, 1.0]),
        }],
        lowdim: vec![],
        append: vec!["obs.pos".into()],
        output_dim: Some(6),
    }
}

/// What the embedding of (episode, t) must be for `crop_spec`.
fn expected_row(ep: usize, t: usize) -> Vec<f32> {
    let (oy, ox) = ((H - 6) / 2, (W - 8) / 2);
    let (mean, std) = ([0.5f32; 3], [0.5f32, 0.25, 1.0]);
    let mut row = vec![0f32; 6];
    for c in 0..3 {
        let vals: Vec<f32> = (0..6)
            .flat_map(|y| (0..8).map(move |x| (y, x)))
            .map(|(y, x)| (pixel(ep, t, y + oy, x + ox, c) as f32 / 255.0 - mean[c]) / std[c])
            .collect();
        row[c] = vals.iter().sum::<f32>() / vals.len() as f32;
        row[3 + c] = vals.iter().cloned().fold(f32::MIN, f32::max);
    }
    row.push((ep * 100 + 2 * t) as f32);
    row.push((ep * 100 + 2 * t + 1) as f32);
    row
}

fn build_with(store: &Store, ckpt: &Path, opts: &BuildOptions) -> Result<BuildReport> {
    let mut enc = open_encoder(ckpt.to_str().unwrap(), None, tch::Device::Cpu, &[])?;
    build(store, enc.as_mut(), opts, &mut |_| {})
}

fn opts(batch: usize) -> BuildOptions {
    BuildOptions {
        batch,
        threads: 2,
        ..BuildOptions::default()
    }
}

#[test]
fn build_hit_values_and_sampler_backends() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let store = write(
        &tmp.path().join("store"),
        &lens(0, 10),
        WriteMode::CreateNew,
    );
    let ckpt = mean_max_encoder(tmp.path(), &crop_spec(), [3, 6, 8]);

    let r = build_with(&store, &ckpt, &opts(7)).unwrap();
    assert_eq!(r.outcome, BuildOutcome::Built);
    assert_eq!(r.embedding_dim, 8);
    assert_eq!(r.frames, store.manifest().num_frames);
    assert_eq!(r.encoded_frames, r.frames);
    let again = build_with(&store, &ckpt, &opts(16)).unwrap();
    assert_eq!(
        (again.outcome, again.key.clone()),
        (BuildOutcome::Hit, r.key.clone())
    );

    let entry = CacheEntry::open(&store, &r.key[..8]).unwrap();
    assert!(entry.manifest.shards.len() >= 3, "row groups → shards");
    {
        // The bytes a verify bar advances by add up to the total it announced.
        struct Counted(std::sync::Mutex<(u64, u64)>);
        impl ByteProgress for Counted {
            fn start(&self, total: u64) {
                self.0.lock().unwrap().0 = total;
            }
            fn advance(&self, n: u64) {
                self.0.lock().unwrap().1 += n;
            }
        }
        let c = Counted(Default::default());
        assert!(ptpdata_cache_store::verify_with_progress(&store, &entry, &c).ok());
        let (total, done) = *c.0.lock().unwrap();
        assert!(total > 0 && done == total, "{done} of {total}");
    }
    assert!(
        verify(&store, &entry).ok(),
        "{:?}",
        verify(&store, &entry).problems
    );

    // every row equals the independently computed embedding of its frame
    let frames = CachedFrames::open(&entry, Access::Mmap).unwrap();
    let mem = CachedFrames::open(&entry, Access::InMemory).unwrap();
    for e in store.episodes() {
        for t in 0..e.length {
            let mut a = vec![0f32; 8];
            let mut b = vec![0f32; 8];
            ptpdata_sampler::Frames::gather(&frames, 0, &[e.from_row + t], &mut a);
            ptpdata_sampler::Frames::gather(&mem, 0, &[e.from_row + t], &mut b);
            let want = expected_row(e.episode_index as usize, t as usize);
            for k in 0..8 {
                assert!(
                    (a[k] - want[k]).abs() < 1e-5,
                    "ep {} t {t}: {a:?} vs {want:?}",
                    e.episode_index
                );
            }
            assert_eq!(a, b);
        }
    }

    // the sampler serves cached embeddings + store actions; mmap, in-memory and streaming agree
    let spec = WindowSpec {
        n_obs: 4,
        horizon: 6,
        subsample: 1,
        pad_before: 3,
        pad_after: 2,
    };
    let s = cached_sampler(
        &store,
        &entry,
        spec,
        "actions",
        &Selection::All,
        Access::Mmap,
    )
    .unwrap();
    let s2 = cached_sampler(
        &store,
        &entry,
        spec,
        "actions",
        &Selection::All,
        Access::InMemory,
    )
    .unwrap();
    let ids: Vec<usize> = (0..s.len()).collect();
    let (mut b1, mut b2) = (
        ptpdata_sampler::Batch::default(),
        ptpdata_sampler::Batch::default(),
    );
    s.fill_batch(&ids, &mut b1);
    s2.fill_batch(&ids, &mut b2);
    assert_eq!(b1.obs, b2.obs);
    assert_eq!(b1.actions, b2.actions);
    for (w, &(ep, t)) in b1.anchors.iter().enumerate() {
        let row = &b1.obs[0][(w * 4 + 3) * 8..(w * 4 + 4) * 8];
        let want = expected_row(ep as usize, t as usize);
        assert!(row.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5));
        assert_eq!(b1.actions[w * 6 + 3], (ep * 1000) as f32 + t as f32);
    }
    let stream =
        cached_streaming_sampler(&store, &entry, spec, "actions", &Selection::All, 4096, 3)
            .unwrap();
    let mut seen = std::collections::BTreeMap::new();
    let st = stream
        .epoch(0, 5, |b| {
            for (w, a) in b.anchors.iter().enumerate() {
                seen.insert(
                    *a,
                    (
                        b.obs[0][w * 32..(w + 1) * 32].to_vec(),
                        b.actions[w * 6..(w + 1) * 6].to_vec(),
                    ),
                );
            }
        })
        .unwrap();
    assert_eq!(st.windows as usize, s.len());
    for (w, a) in b1.anchors.iter().enumerate() {
        let (o, act) = &seen[a];
        assert_eq!(o.as_slice(), &b1.obs[0][w * 32..(w + 1) * 32]);
        assert_eq!(act.as_slice(), &b1.actions[w * 6..(w + 1) * 6]);
    }
}

#[test]
fn append_encodes_only_new_episodes_and_gc_removes_the_stale_entry() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("store");
    let store = write(&root, &lens(0, 8), WriteMode::CreateNew);
    let ckpt = mean_max_encoder(tmp.path(), &crop_spec(), [3, 6, 8]);
    let first = build_with(&store, &ckpt, &opts(8)).unwrap();

    let store = write(&root, &lens(8, 13), WriteMode::Append);
    let old_frames = first.frames;
    let r = build_with(&store, &ckpt, &opts(8)).unwrap();
    assert_ne!(r.key, first.key, "the store changed, so the key did");
    assert_eq!(r.reused_frames, old_frames);
    assert_eq!(r.encoded_frames, store.manifest().num_frames - old_frames);
    let entry = CacheEntry::open(&store, &r.key).unwrap();
    assert!(
        verify(&store, &entry).ok(),
        "{:?}",
        verify(&store, &entry).problems
    );
    let frames = CachedFrames::open(&entry, Access::Mmap).unwrap();
    let last = store.episodes().last().unwrap();
    let mut a = vec![0f32; 8];
    ptpdata_sampler::Frames::gather(&frames, 0, &[last.from_row + 2], &mut a);
    let want = expected_row(last.episode_index as usize, 2);
    assert!(a.iter().zip(&want).all(|(x, y)| (x - y).abs() < 1e-5));

    let l = list(&store).unwrap();
    let status: Vec<(&str, &str)> = l
        .iter()
        .map(|e| (e.key.as_str(), e.status.as_str()))
        .collect();
    assert!(
        status.contains(&(first.key.as_str(), "stale")),
        "{status:?}"
    );
    assert!(status.contains(&(r.key.as_str(), "complete")), "{status:?}");
    assert!(matches!(
        CacheEntry::open(&store, &first.key)
            .unwrap()
            .check_current(&store),
        Err(Error::Stale { .. })
    ));
    let g = gc(&store, &[], false).unwrap();
    assert_eq!(g.removed, vec![first.key.clone()]);
    // the shards it shared with the new entry are hard links: nothing of those was freed
    assert!(g.bytes_freed < CacheEntry::open(&store, &r.key).unwrap().bytes());
    assert!(verify(&store, &CacheEntry::open(&store, &r.key).unwrap()).ok());
    let g = gc(&store, &[r.key[..6].to_string()], false).unwrap();
    assert!(g.removed.is_empty());
}

#[test]
fn interrupted_build_resumes_from_finished_shards() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let store = write(
        &tmp.path().join("store"),
        &lens(0, 12),
        WriteMode::CreateNew,
    );
    let ckpt = mean_max_encoder(tmp.path(), &crop_spec(), [3, 6, 8]);
    // stop the first run (as a crash would) once a few batches are through
    let mut enc = open_encoder(ckpt.to_str().unwrap(), None, tch::Device::Cpu, &[]).unwrap();
    let crashed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        build(&store, enc.as_mut(), &opts(4), &mut |p| {
            if p.done >= p.total / 2 {
                panic!("simulated crash");
            }
        })
    }));
    assert!(crashed.is_err());
    assert!(list(&store)
        .unwrap()
        .iter()
        .any(|e| e.status == "interrupted"));
    assert!(
        CacheEntry::open(&store, "").is_err(),
        "no complete entry is visible"
    );
    let r = build_with(&store, &ckpt, &opts(4)).unwrap();
    assert!(r.resumed_frames > 0, "{r:?}");
    assert_eq!(r.resumed_frames + r.encoded_frames, r.frames);
    let entry = CacheEntry::open(&store, &r.key).unwrap();
    assert!(
        verify(&store, &entry).ok(),
        "{:?}",
        verify(&store, &entry).problems
    );
    assert!(list(&store).unwrap().iter().all(|e| e.status == "complete"));
}

#[test]
fn f16_identity_and_lowdim_inputs() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let store = write(&tmp.path().join("store"), &lens(0, 4), WriteMode::CreateNew);
    // identity: the embedding is obs.pos then actions
    let spec = EncoderSpec {
        append: vec!["obs.pos".into(), "actions".into()],
        ..EncoderSpec::default()
    };
    let mut id = open_encoder("identity", Some(spec), tch::Device::Cpu, &[]).unwrap();
    let r = build(
        &store,
        id.as_mut(),
        &BuildOptions {
            dtype: EmbeddingDtype::F16,
            ..opts(5)
        },
        &mut |_| {},
    )
    .unwrap();
    assert_eq!(r.embedding_dim, 3);
    let entry = CacheEntry::open(&store, &r.key).unwrap();
    assert_eq!(entry.manifest.raw.bytes, r.frames * 3 * 2);
    let f = CachedFrames::open(&entry, Access::Mmap).unwrap();
    let e = &store.episodes()[2];
    let mut v = vec![0f32; 3];
    ptpdata_sampler::Frames::gather(&f, 0, &[e.from_row + 1], &mut v);
    assert_eq!(v, vec![202.0, 203.0, 2001.0]); // exactly representable in f16

    // a module taking an image and a low-dim tensor
    let x = Tensor::zeros([2, 3, H as i64, W as i64], (Kind::Float, tch::Device::Cpu));
    let l = Tensor::zeros([2, 2], (Kind::Float, tch::Device::Cpu));
    let m = CModule::create_by_tracing("Two", "forward", &[x, l], &mut |xs| {
        vec![Tensor::cat(
            &[
                xs[0]
                    .mean_dim(&[1i64, 2, 3][..], false, Kind::Float)
                    .unsqueeze(1),
                &xs[1] * 2.0,
            ],
            1,
        )]
    })
    .unwrap();
    let p = tmp.path().join("two.pt");
    m.save(&p).unwrap();
    let spec = EncoderSpec {
        images: vec![ImageInput {
            feature: "obs.cam".into(),
            resize: None,
            crop: None,
            mean: None,
            std: None,
        }],
        lowdim: vec!["obs.pos".into()],
        append: vec![],
        output_dim: None,
    };
    let mut enc = open_encoder(p.to_str().unwrap(), Some(spec), tch::Device::Cpu, &[]).unwrap();
    let r = build(&store, enc.as_mut(), &opts(3), &mut |_| {}).unwrap();
    assert_eq!(r.embedding_dim, 3, "output_dim read off the probe");
    let entry = CacheEntry::open(&store, &r.key).unwrap();
    let f = CachedFrames::open(&entry, Access::InMemory).unwrap();
    ptpdata_sampler::Frames::gather(&f, 0, &[e.from_row + 1], &mut v);
    assert_eq!(&v[1..], &[404.0, 406.0]);
}

#[test]
fn bad_encoders_and_specs_fail_before_writing() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("store");
    let store = write(&root, &lens(0, 3), WriteMode::CreateNew);
    let nothing_written = || assert!(!root.join("cache").exists(), "cache/ was created");

    let e = open_encoder(
        tmp.path().join("nope.pt").to_str().unwrap(),
        None,
        tch::Device::Cpu,
        &[],
    )
    .err()
    .unwrap();
    assert!(matches!(e, Error::EncoderNotFound(_)), "{e}");

    let junk = tmp.path().join("junk.pt");
    std::fs::write(&junk, b"not a model").unwrap();
    let e = open_encoder(
        junk.to_str().unwrap(),
        Some(crop_spec()),
        tch::Device::Cpu,
        &[],
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("not a TorchScript module"), "{e}");

    // spec says 5 outputs, the module makes 6
    let mut spec = crop_spec();
    spec.output_dim = Some(5);
    let ckpt = mean_max_encoder(tmp.path(), &spec, [3, 6, 8]);
    let e = build_with(&store, &ckpt, &opts(4)).unwrap_err();
    assert!(matches!(e, Error::OutputShape { expected: 5, .. }), "{e}");
    nothing_written();

    // an image key the store lacks: the error lists the store's features
    let mut spec = crop_spec();
    spec.images[0].feature = "obs.wrist".into();
    let mut enc = open_encoder(ckpt.to_str().unwrap(), Some(spec), tch::Device::Cpu, &[]).unwrap();
    let e = build(&store, enc.as_mut(), &opts(4), &mut |_| {}).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("obs.wrist") && msg.contains("obs.cam uint8 [10, 12, 3]"),
        "{msg}"
    );
    nothing_written();

    // no spec at all
    let bare = tmp.path().join("bare.pt");
    std::fs::copy(&ckpt, &bare).unwrap();
    let e = open_encoder(bare.to_str().unwrap(), None, tch::Device::Cpu, &[])
        .err()
        .unwrap();
    assert!(e.to_string().contains("no input spec"), "{e}");

    let e = ptpdata_cache_store::encoder::parse_device("cuda").map(|_| ());
    if !tch::Cuda::is_available() {
        assert!(e.unwrap_err().to_string().contains("not available"));
    }
}

#[test]
fn verify_finds_a_corrupted_shard() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let store = write(&tmp.path().join("store"), &lens(0, 5), WriteMode::CreateNew);
    let ckpt = mean_max_encoder(tmp.path(), &crop_spec(), [3, 6, 8]);
    let r = build_with(&store, &ckpt, &opts(8)).unwrap();
    let entry = CacheEntry::open(&store, &r.key).unwrap();
    let shard = entry.dir.join(&entry.manifest.shards[1].path);
    let mut bytes = std::fs::read(&shard).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&shard, bytes).unwrap();
    let v = verify(&store, &entry);
    assert!(!v.ok());
    assert!(
        v.problems
            .iter()
            .any(|p| p.contains("p00000-rg00001") && p.contains("blake3")),
        "{:?}",
        v.problems
    );
}

/// Live frames encoded through an entry's manifest give the rows the build stored (same crop,
/// normalisation, appended features, dtype); a checkpoint changed since the build is refused.
#[test]
fn live_frames_encode_like_the_entry() {
    use ptpdata_cache_store::{LiveEncoder, LiveFrame};
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let store = write(&tmp.path().join("store"), &lens(0, 3), WriteMode::CreateNew);
    let ckpt = mean_max_encoder(tmp.path(), &crop_spec(), [3, 6, 8]);
    for dtype in [EmbeddingDtype::F32, EmbeddingDtype::F16] {
        let r = build_with(&store, &ckpt, &BuildOptions { dtype, ..opts(4) }).unwrap();
        let entry = CacheEntry::open(&store, &r.key).unwrap();
        let cached = CachedFrames::open(&entry, Access::InMemory).unwrap();
        let mut live = LiveEncoder::open(&entry, tch::Device::Cpu, &[]).unwrap();
        assert_eq!(live.dim(), 8);
        let ep = 1;
        let e = &store.episodes()[ep];
        let vals = store.read_episode_values(ep, &[0, 1]).unwrap();
        let (Values::Uint8(img), Values::Float64(pos)) = (&vals[0], &vals[1]) else {
            panic!("fixture dtypes")
        };
        for t in [0usize, 3, 7] {
            let px = &img[t * H * W * 3..(t + 1) * H * W * 3];
            let p: Vec<f32> = pos[2 * t..2 * t + 2].iter().map(|&v| v as f32).collect();
            let frame = LiveFrame {
                images: &[("obs.cam", px, [H, W, 3])],
                lowdim: &[("obs.pos", &p), ("actions", &[0.0])],
            };
            let got = live.encode(&frame).unwrap();
            let mut want = vec![0f32; 8];
            ptpdata_sampler::Frames::gather(&cached, 0, &[e.from_row + t as u64], &mut want);
            assert_eq!(got, want, "{dtype:?} frame {t}");
        }
        let frame = LiveFrame {
            images: &[],
            lowdim: &[("obs.pos", &[0.0, 0.0])],
        };
        let err = live.encode(&frame).unwrap_err().to_string();
        assert!(err.contains("\"obs.cam\""), "{err}");
    }
    // The checkpoint changed after the build: its embeddings would differ.
    let r = build_with(&store, &ckpt, &opts(4)).unwrap();
    let entry = CacheEntry::open(&store, &r.key).unwrap();
    let mut bytes = std::fs::read(&ckpt).unwrap();
    bytes.extend_from_slice(b"\0");
    std::fs::write(&ckpt, bytes).unwrap();
    let err = LiveEncoder::open(&entry, tch::Device::Cpu, &[])
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("changed since cache entry"), "{err}");
}

/// `BuildOptions::shard`: three shards of one build, run at once on threads (each its own
/// encoder, as separate processes would have), stage their row groups and the last one
/// finalises; the entry is the one a single build writes, shard for shard and byte for byte. A
/// shard rerun after that is a hit.
#[test]
fn a_sharded_build_is_the_single_build() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let a = write(&tmp.path().join("a"), &lens(0, 12), WriteMode::CreateNew);
    let b = write(&tmp.path().join("b"), &lens(0, 12), WriteMode::CreateNew);
    let ckpt = mean_max_encoder(tmp.path(), &crop_spec(), [3, 6, 8]);
    let single = build_with(&a, &ckpt, &opts(5)).unwrap();
    assert!(
        CacheEntry::open(&a, &single.key)
            .unwrap()
            .manifest
            .shards
            .len()
            >= 3
    );

    let outcomes: Vec<BuildOutcome> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..3)
            .map(|i| {
                let (b, ckpt) = (&b, &ckpt);
                s.spawn(move || {
                    let o = BuildOptions {
                        shard: Some(ptpdata_schemas::shard::ShardSpec { index: i, count: 3 }),
                        ..opts(5)
                    };
                    build_with(b, ckpt, &o).unwrap().outcome
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert!(
        outcomes.contains(&BuildOutcome::Built),
        "one shard finalised: {outcomes:?}"
    );
    let sharded = CacheEntry::open(&b, &single.key).unwrap();
    let one = CacheEntry::open(&a, &single.key).unwrap();
    let strip = |e: &CacheEntry| {
        e.manifest
            .shards
            .iter()
            .map(|s| (s.path.clone(), s.rows, s.blake3.clone()))
            .collect::<Vec<_>>()
    };
    assert_eq!(strip(&sharded), strip(&one));
    assert_eq!(sharded.manifest.raw, one.manifest.raw);
    assert!(verify(&b, &sharded).ok());

    // a rerun of one shard is a hit; a shard number past the count is refused by the parser
    let again = BuildOptions {
        shard: Some(ptpdata_schemas::shard::ShardSpec { index: 1, count: 3 }),
        ..opts(5)
    };
    assert_eq!(
        build_with(&b, &ckpt, &again).unwrap().outcome,
        BuildOutcome::Hit
    );
    assert!("3/3".parse::<ptpdata_schemas::shard::ShardSpec>().is_err());
}

/// Shards that have not all run leave the entry unbuilt (staged, resumable); a whole build
/// afterwards uses what the shards staged.
#[test]
fn a_partial_sharded_build_stays_staged_and_a_whole_build_finishes_it() {
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let store = write(&tmp.path().join("s"), &lens(0, 12), WriteMode::CreateNew);
    let ckpt = mean_max_encoder(tmp.path(), &crop_spec(), [3, 6, 8]);
    let o = BuildOptions {
        shard: Some(ptpdata_schemas::shard::ShardSpec { index: 0, count: 2 }),
        ..opts(5)
    };
    let r = build_with(&store, &ckpt, &o).unwrap();
    assert_eq!(r.outcome, BuildOutcome::Staged);
    assert!(r.encoded_frames > 0 && r.encoded_frames < store.manifest().num_frames);
    assert!(CacheEntry::open(&store, &r.key).is_err(), "no entry yet");
    let whole = build_with(&store, &ckpt, &opts(5)).unwrap();
    assert_eq!(whole.outcome, BuildOutcome::Built);
    assert_eq!(whole.resumed_frames, r.encoded_frames);
    assert_eq!(
        whole.encoded_frames + whole.resumed_frames,
        store.manifest().num_frames
    );
}
