//! Stage 2 on a real store and a real cache: the loss falls, checkpoints load back to identical
//! predictions, resume is exact, bad settings and NaN losses stop with a message.

use std::path::Path;

use ptpdata_cache_store::{
    build, cached_sampler, open_encoder, Access, BuildOptions, CacheEntry, EncoderSpec,
};
use ptpdata_sampler::{Batch, Sampler, Selection, WindowSpec};
use ptpdata_schemas::*;
use ptpdata_trainer::agent::{Agent, History, LiveFrame};
use ptpdata_trainer::diffusion::SamplerKind;
use ptpdata_trainer::policy::{Normalizer, Policy, SampleOptions};
use ptpdata_trainer::ptp::Ptp;
use ptpdata_trainer::tch::{self, Device};
use ptpdata_trainer::train::{policy_of, train_decoder, DecoderData, DecoderTrainer, TrainOptions};
use ptpdata_trainer::transformer::DecoderConfig;
use ptpdata_trainer::Error;

/// Episodes whose 2-d action is a smooth function of a 3-d state (learnable), 40 frames each.
fn store(dir: &Path) -> Store {
    let f = vec![
        Feature {
            name: "obs.state".into(),
            dtype: DType::Float32,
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
    let episodes = (0..12usize).map(|e| {
        let len = 40;
        let phase = e as f32 * 0.7;
        let mut s = Vec::new();
        let mut a = Vec::new();
        for t in 0..len {
            let x = t as f32 / len as f32;
            s.extend([x, (phase + x * 3.0).sin(), phase.cos()]);
            a.extend([(phase + x * 3.0).cos(), x * 2.0 - 1.0]);
        }
        let data = EpisodeData {
            len,
            columns: vec![Values::Float32(s), Values::Float32(a)],
            timestamps: None,
        };
        (e as u64, data)
    });
    write_store(
        dir,
        f,
        WriteMode::CreateNew,
        WriterOptions::default(),
        episodes,
    )
    .unwrap()
}

/// libtorch's random generator is process-global: tests that seed it must not interleave.
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

struct Fixture {
    _lock: std::sync::MutexGuard<'static, ()>,
    _tmp: tempfile::TempDir,
    store: Store,
    entry: CacheEntry,
}

fn fixture() -> Fixture {
    let lock = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let store = store(&tmp.path().join("store"));
    let spec = EncoderSpec {
        append: vec!["obs.state".into()],
        ..EncoderSpec::default()
    };
    let mut id = open_encoder("identity", Some(spec), Device::Cpu, &[]).unwrap();
    let r = build(&store, id.as_mut(), &BuildOptions::default(), &mut |_| {}).unwrap();
    let entry = CacheEntry::open(&store, &r.key).unwrap();
    Fixture {
        _lock: lock,
        _tmp: tmp,
        store,
        entry,
    }
}

const SPEC: WindowSpec = WindowSpec {
    n_obs: 4,
    horizon: 8,
    subsample: 1,
    pad_before: 3,
    pad_after: 4,
};

fn sampler(f: &Fixture, sel: Selection) -> Sampler {
    cached_sampler(&f.store, &f.entry, SPEC, "actions", &sel, Access::Mmap).unwrap()
}

fn normalizer(store: &Store) -> Normalizer {
    let st = store.stats().unwrap();
    let a = &st.features["actions"];
    Normalizer::from_min_max(&a.min, &a.max)
}

fn cfg() -> DecoderConfig {
    DecoderConfig {
        layers: 2,
        heads: 2,
        width: 32,
        dropout: 0.0,
        ..DecoderConfig::paper(2, 3, SPEC.n_obs, SPEC.horizon)
    }
}

fn opts(steps: u64) -> TrainOptions {
    TrainOptions {
        batch: 16,
        steps,
        lr: 3e-3,
        warmup: 5,
        val_every: 10,
        val_batches: 2,
        ckpt_every: 10,
        ..TrainOptions::default()
    }
}

fn data<'a>(f: &Fixture, train: &'a Sampler, val: Option<&'a Sampler>) -> DecoderData<'a> {
    DecoderData {
        train,
        val,
        normalizer: normalizer(&f.store),
        obs_normalizer: None,
        action_key: "actions".into(),
        cache_key: Some(f.entry.manifest.key.clone()),
        store_content_hash: f.store.manifest().content_hash.clone(),
    }
}

#[test]
fn loss_falls_and_checkpoint_reloads_to_identical_predictions() {
    let f = fixture();
    let train = sampler(
        &f,
        Selection::Train {
            val_ratio: 0.2,
            seed: 1,
        },
    );
    let val = sampler(
        &f,
        Selection::Val {
            val_ratio: 0.2,
            seed: 1,
        },
    );
    let d = data(&f, &train, Some(&val));
    let out = f.store.root().join("run");
    let mut losses = Vec::new();
    let r = train_decoder(&d, cfg(), opts(120), Device::Cpu, &out, false, &mut |s| {
        losses.push(s.loss)
    })
    .unwrap();
    assert_eq!(r.step, 120);
    let first: f64 = losses[..10].iter().sum::<f64>() / 10.0;
    let last: f64 = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    assert!(last < 0.6 * first, "loss {first} -> {last}");
    assert!(r.last_val_loss.is_some_and(|v| v.is_finite()));
    let csv = std::fs::read_to_string(out.join("metrics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 121, "header + one row per step");

    // the saved checkpoint predicts exactly what the in-memory EMA weights predict
    let mut tr = DecoderTrainer::new(cfg(), opts(120), Device::Cpu).unwrap();
    tr.resume(&out.join("checkpoint")).unwrap();
    let live = policy_of(&tr, &d);
    let loaded = Policy::load(&out, Device::Cpu).unwrap();
    let obs: Vec<f32> = (0..SPEC.n_obs * 3)
        .map(|i| (i as f32 * 0.1).sin())
        .collect();
    let a = live.sample(&obs, 3, 10, SamplerKind::Ddim, 5).unwrap();
    let b = loaded.sample(&obs, 3, 10, SamplerKind::Ddim, 5).unwrap();
    assert_eq!(a, b);
    let so = SampleOptions {
        samples: 4,
        action_steps: 2,
        steps: 10,
        kind: SamplerKind::Ddpm,
        seed: 9,
    };
    let p1 = loaded.predict(&obs, &[0.1, -0.2, 0.0, 0.3], &so).unwrap();
    let p2 = loaded.predict(&obs, &[0.1, -0.2, 0.0, 0.3], &so).unwrap();
    assert_eq!(p1.actions, p2.actions);
    assert_eq!(p1.actions.len(), 2);
    assert_eq!(p1.scores.len(), 4);
    assert_eq!(
        p1.scores[p1.chosen],
        p1.scores.iter().cloned().fold(f32::MAX, f32::min)
    );
    let first = loaded.predict(&obs, &[], &so).unwrap();
    assert_eq!(first.samples, 1, "no executed past yet: one sample");
}

/// What the closed-loop agent hands the policy at every step of an episode is what the sampler's
/// training window at that step holds — the observations and the executed past inside the
/// episode — for dense and strided (subsample) histories; a strided run records its stride, will
/// not resume on other windows, and the agent acts through it.
#[test]
fn live_history_is_the_training_window_dense_and_strided() {
    let f = fixture();
    let one = WindowSpec {
        n_obs: 1,
        horizon: 1,
        subsample: 1,
        pad_before: 0,
        pad_after: 0,
    };
    let dense = cached_sampler(
        &f.store,
        &f.entry,
        one,
        "actions",
        &Selection::All,
        Access::Mmap,
    )
    .unwrap();
    let mut b = Batch::default();
    let mut steps = std::collections::BTreeMap::new(); // t -> (embedding, action) of episode 3
    for i in 0..dense.len() {
        let info = dense.window_info(i);
        if info.episode_index == 3 {
            dense.fill_batch(&[i], &mut b);
            steps.insert(info.t, (b.obs[0].clone(), b.actions.clone()));
        }
    }
    assert_eq!(steps.len(), 40);
    let strided = |stride: usize| WindowSpec {
        n_obs: 4,
        horizon: 8,
        subsample: stride,
        pad_before: 4 * stride - 1,
        pad_after: 4,
    };
    for stride in [1, 3] {
        let s = cached_sampler(
            &f.store,
            &f.entry,
            strided(stride),
            "actions",
            &Selection::All,
            Access::Mmap,
        )
        .unwrap();
        let windows: std::collections::HashMap<i64, usize> = (0..s.len())
            .map(|i| (s.window_info(i), i))
            .filter(|(info, _)| info.episode_index == 3)
            .map(|(info, i)| (info.t, i))
            .collect();
        assert_eq!(
            windows.len(),
            40,
            "pad_before n_obs * stride - 1: a window at every step"
        );
        let mut h = History::new(4, stride).unwrap();
        let mut short_past = 0;
        for (&t, (obs, action)) in &steps {
            h.push_frame(obs.clone());
            if let Some(&w) = windows.get(&t) {
                s.fill_batch(&[w], &mut b);
                assert_eq!(h.obs(), b.obs[0], "stride {stride} t {t}: observations");
                let pad = &s.window_info(w).action_is_pad;
                let past: Vec<f32> = (0..3)
                    .filter(|&i| !pad[i])
                    .flat_map(|i| b.actions[i * 2..(i + 1) * 2].to_vec())
                    .collect();
                assert_eq!(h.past(), past, "stride {stride} t {t}: executed past");
                short_past += usize::from(past.len() < 6);
            }
            h.push_action(action.clone());
        }
        // the past fills up after n_obs - 1 strides
        assert_eq!(short_past, 3 * stride, "stride {stride}");
    }
    assert!(History::new(4, 0).is_err());

    let train = cached_sampler(
        &f.store,
        &f.entry,
        strided(3),
        "actions",
        &Selection::All,
        Access::Mmap,
    )
    .unwrap();
    let out = f.store.root().join("run-strided");
    let o = TrainOptions {
        val_every: 0,
        ..opts(2)
    };
    let d = data(&f, &train, None);
    train_decoder(&d, cfg(), o.clone(), Device::Cpu, &out, false, &mut |_| {}).unwrap();
    assert_eq!(Policy::load(&out, Device::Cpu).unwrap().config.subsample, 3);
    let dense4 = sampler(&f, Selection::All);
    let more = TrainOptions { steps: 4, ..o };
    let e = train_decoder(
        &data(&f, &dense4, None),
        cfg(),
        more,
        Device::Cpu,
        &out,
        true,
        &mut |_| {},
    )
    .expect_err("resume on dense windows refused");
    assert!(e.to_string().contains("subsample) 3"), "{e}");

    let so = SampleOptions {
        samples: 2,
        steps: 3,
        ..SampleOptions::default()
    };
    let mut agent = Agent::open(&out, f.store.root(), so, Device::Cpu).unwrap();
    for t in 0..8 {
        let state = &steps[&t].0;
        let frame = LiveFrame {
            images: &[],
            lowdim: &[("obs.state", state)],
        };
        assert_eq!(agent.act(&frame).unwrap().len(), 2);
    }
    assert_eq!(agent.plans(), 8);
    assert_eq!(
        agent.last.as_ref().unwrap().samples,
        2,
        "verified against the past"
    );
}

/// A resumed run keeps its observation normaliser: resuming with another rule (`--obs-norm
/// auto` changed from minmax to maxabs for identity caches) is an error naming the rule to pass,
/// not a decoder that sees other inputs half way.
#[test]
fn resume_refuses_another_observation_normaliser() {
    let f = fixture();
    let train = sampler(&f, Selection::All);
    let (lo, hi) = (vec![0.0, -1.0, -1.0], vec![1.0, 1.0, 1.0]);
    let mut d = data(&f, &train, None);
    d.obs_normalizer = Some(Normalizer::from_range(&lo, &hi));
    let out = f.store.root().join("obsnorm");
    train_decoder(&d, cfg(), opts(10), Device::Cpu, &out, false, &mut |_| {}).unwrap();
    d.obs_normalizer = Some(Normalizer::from_max_abs(&lo, &hi));
    match train_decoder(&d, cfg(), opts(20), Device::Cpu, &out, true, &mut |_| {}) {
        Err(Error::Input(m)) => assert!(
            m.contains("trained with observation normalisation minmax")
                && m.contains("asks for maxabs")
                && m.contains("--obs-norm minmax"),
            "{m}"
        ),
        other => panic!("expected a refusal, got {:?}", other.map(|_| ())),
    }
    d.obs_normalizer = Some(Normalizer::from_range(&lo, &hi));
    let r = train_decoder(&d, cfg(), opts(20), Device::Cpu, &out, true, &mut |_| {}).unwrap();
    assert_eq!(r.resumed_from, 10);
}

#[test]
fn resume_matches_an_uninterrupted_run() {
    let f = fixture();
    let train = sampler(&f, Selection::All);
    let d = data(&f, &train, None);
    let root = f.store.root().to_path_buf();
    let straight = root.join("straight");
    train_decoder(
        &d,
        cfg(),
        opts(30),
        Device::Cpu,
        &straight,
        false,
        &mut |_| {},
    )
    .unwrap();
    let split = root.join("split");
    let crashed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        train_decoder(&d, cfg(), opts(30), Device::Cpu, &split, false, &mut |s| {
            if s.step == 25 {
                panic!("interrupted") // as a crash would, 5 steps after the step-20 checkpoint
            }
        })
    }));
    assert!(crashed.is_err());
    let r = train_decoder(&d, cfg(), opts(30), Device::Cpu, &split, true, &mut |_| {}).unwrap();
    assert_eq!(r.resumed_from, 20);
    let load = |p: &Path, f: &str| -> Vec<(String, Vec<f32>)> {
        let mut v: Vec<(String, Vec<f32>)> =
            tch::Tensor::read_safetensors(p.join("checkpoint").join(f))
                .unwrap()
                .into_iter()
                .map(|(n, t)| (n, Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()))
                .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    for file in ["train.safetensors", "weights.safetensors"] {
        assert_eq!(
            load(&straight, file),
            load(&split, file),
            "{file} differs after resume"
        );
    }
}

#[test]
fn bad_ptp_and_nan_loss_stop_with_a_message() {
    let e = DecoderTrainer::new(
        cfg(),
        TrainOptions {
            ptp: Ptp::Past(3),
            ..opts(1)
        },
        Device::Cpu,
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("--ptp 3"), "{e}");

    let f = fixture();
    let train = sampler(&f, Selection::All);
    let d = data(&f, &train, None);
    let out = f.store.root().join("run");
    // a decoder of another shape than the windows: refused before anything is written
    let wide = DecoderConfig { n_obs: 6, ..cfg() };
    let e = train_decoder(&d, wide, opts(10), Device::Cpu, &out, false, &mut |_| {}).unwrap_err();
    assert!(
        e.to_string()
            .contains("the sampler's windows have n_obs 4 horizon 8, the decoder takes n_obs 6"),
        "{e}"
    );
    assert!(!out.exists());
    train_decoder(&d, cfg(), opts(10), Device::Cpu, &out, false, &mut |_| {}).unwrap();
    // continue with an absurd learning rate until the loss overflows
    let e = train_decoder(
        &d,
        cfg(),
        TrainOptions {
            lr: 1e30,
            warmup: 0,
            grad_clip: Some(1e30),
            ..opts(40)
        },
        Device::Cpu,
        &out,
        true,
        &mut |_| {},
    )
    .unwrap_err();
    match e {
        Error::NonFinite { step, .. } => assert!(step > 10, "step {step}"),
        other => panic!("{other}"),
    }
    assert!(e_message_names_step(&out));
}

/// The last good checkpoint is still the one from before the blow-up.
fn e_message_names_step(out: &Path) -> bool {
    let cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("checkpoint/config.json")).unwrap())
            .unwrap();
    let step = cfg["step"].as_u64().unwrap();
    step >= 10 && Policy::load(out, Device::Cpu).is_ok()
}

/// A store with one small camera whose brightness encodes the phase that the actions follow.
fn image_store(dir: &Path) -> Store {
    let (h, w) = (12usize, 12usize);
    let f = vec![
        Feature {
            name: "obs.cam".into(),
            dtype: DType::Uint8,
            shape: vec![h, w, 3],
            kind: FeatureKind::Image,
        },
        Feature {
            name: "actions".into(),
            dtype: DType::Float32,
            shape: vec![2],
            kind: FeatureKind::Action,
        },
    ];
    let episodes = (0..8usize).map(|e| {
        let len = 30;
        let mut img = Vec::new();
        let mut a = Vec::new();
        for t in 0..len {
            let x = t as f32 / len as f32;
            let v = ((x + e as f32 * 0.1).fract() * 255.0) as u8;
            img.extend(std::iter::repeat_n(v, h * w * 3));
            a.extend([(x * 6.0 + e as f32).sin(), x]);
        }
        let data = EpisodeData {
            len,
            columns: vec![Values::Uint8(img), Values::Float32(a)],
            timestamps: None,
        };
        (e as u64, data)
    });
    write_store(
        dir,
        f,
        WriteMode::CreateNew,
        WriterOptions::default(),
        episodes,
    )
    .unwrap()
}

/// The data of an image model trained with its encoder in the loop on `train` (no validation).
fn image_data<'a>(store: &Store, train: &'a Sampler) -> DecoderData<'a> {
    DecoderData {
        train,
        val: None,
        normalizer: normalizer(store),
        obs_normalizer: None,
        action_key: "actions".into(),
        cache_key: None,
        store_content_hash: store.manifest().content_hash.clone(),
    }
}

/// A one-layer decoder of 2-d actions over `obs_dim`-d tokens, no dropout.
fn tiny_cfg(obs_dim: usize, spec: WindowSpec) -> DecoderConfig {
    DecoderConfig {
        layers: 1,
        heads: 2,
        width: 32,
        dropout: 0.0,
        ..DecoderConfig::paper(2, obs_dim, spec.n_obs, spec.horizon)
    }
}

/// The columns an image model's sampler reads: the camera `obs.cam`, then `lowdim`, then the
/// actions.
fn image_frames(store: &Store, lowdim: &[&str]) -> std::sync::Arc<ptpdata_sampler::StackedFrames> {
    use ptpdata_sampler::{Frames, ImageFrames, InMemoryFrames, StackedFrames};
    use std::sync::Arc;
    let mut cols: Vec<Arc<dyn Frames>> = vec![Arc::new(
        ImageFrames::load(store, &["obs.cam".into()]).unwrap(),
    )];
    for k in lowdim.iter().chain(&["actions"]) {
        cols.push(Arc::new(
            InMemoryFrames::load(store, &[k.to_string()]).unwrap(),
        ));
    }
    Arc::new(StackedFrames::new(cols))
}

#[test]
fn stage1_loss_falls_and_its_encoder_builds_a_cache() {
    use ptpdata_trainer::models::{Backbone, EncoderConfig};
    use ptpdata_trainer::train::{train_model, ImageModel};
    let _lock = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let store = image_store(&tmp.path().join("store"));
    let frames = image_frames(&store, &[]);
    let spec = WindowSpec {
        n_obs: 2,
        horizon: 8,
        subsample: 1,
        pad_before: 1,
        pad_after: 6,
    };
    let eps = ptpdata_sampler::select_episodes(&store, &Selection::All).unwrap();
    let train = Sampler::new(spec, eps, frames, vec![0], 1).unwrap();
    let encoder = EncoderConfig {
        backbone: Backbone::SmallCnn,
        cameras: 1,
        image: [3, 10, 10],
        keypoints: 4,
        feature_dim: 8,
        lowdim_dim: 0,
        lowdim_scale: vec![],
        lowdim_offset: vec![],
        signed_images: true,
    };
    let image = ImageModel {
        encoder: encoder.clone(),
        store_image: [12, 12, 3],
        image_keys: vec!["obs.cam".into()],
        lowdim_keys: vec![],
        lowdim_dims: vec![],
    };
    let d = image_data(&store, &train);
    let cfg = tiny_cfg(encoder.output_dim(), spec);
    let out = tmp.path().join("stage1");
    let mut losses = Vec::new();
    train_model(
        &d,
        cfg,
        Some(image),
        TrainOptions {
            ptp: Ptp::None,
            color_jitter: true,
            ..opts(80)
        },
        Device::Cpu,
        &out,
        false,
        &mut |s| losses.push(s.loss),
    )
    .unwrap();
    let first: f64 = losses[..10].iter().sum::<f64>() / 10.0;
    let last: f64 = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    assert!(last < 0.7 * first, "stage-1 loss {first} -> {last}");
    // the exported encoder is a TorchScript module with its spec: the cache store runs it
    let pt = out.join("checkpoint/encoder.pt");
    let mut enc = open_encoder(pt.to_str().unwrap(), None, Device::Cpu, &[]).unwrap();
    let r = build(&store, enc.as_mut(), &BuildOptions::default(), &mut |_| {}).unwrap();
    assert_eq!(r.embedding_dim, 8);
    assert_eq!(r.frames, store.manifest().num_frames);
    // encoder.pt holds the live weights (what ldp caches), encoder_ema.pt the EMA: two
    // different modules, so two different cache keys; the run directory means the live one
    let ema = out.join("checkpoint/encoder_ema.pt");
    assert!(ema.is_file() && out.join("checkpoint/encoder_ema.json").is_file());
    let mut enc_ema = open_encoder(ema.to_str().unwrap(), None, Device::Cpu, &[]).unwrap();
    let r_ema = build(
        &store,
        enc_ema.as_mut(),
        &BuildOptions::default(),
        &mut |_| {},
    )
    .unwrap();
    assert_ne!(r.key, r_ema.key, "live and EMA exports share a cache key");
    let loader = ptpdata_trainer::stage1::Stage1Loader;
    let mut by_run = open_encoder(out.to_str().unwrap(), None, Device::Cpu, &[&loader]).unwrap();
    let r_run = build(
        &store,
        by_run.as_mut(),
        &BuildOptions::default(),
        &mut |_| {},
    )
    .unwrap();
    assert_eq!(
        r_run.key, r.key,
        "the run directory caches the live encoder"
    );
    // the live export computes what the live weights compute, the EMA one does not
    let x = tch::Tensor::rand([2, 3, 10, 10], (tch::Kind::Float, Device::Cpu));
    let live = tch::CModule::load(&pt).unwrap().forward_ts(&[&x]).unwrap();
    let avg = tch::CModule::load(&ema).unwrap().forward_ts(&[&x]).unwrap();
    assert!(f64::try_from((live - avg).abs().max()).unwrap() > 1e-6);
    // the recipe is recorded
    let cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("checkpoint/config.json")).unwrap())
            .unwrap();
    let recipe = &cfg["recipe"];
    assert_eq!(recipe["color_jitter"], true);
    assert_eq!(recipe["image_range"], "[-1, 1]");
    assert!(recipe["grad_clip"].is_null());
    assert_eq!(cfg["image"]["encoder"]["signed_images"], true);
}

#[test]
fn gradients_are_not_clipped_unless_asked() {
    assert_eq!(TrainOptions::default().grad_clip, None, "ldp does not clip");
    let f = fixture();
    let tr_s = sampler(&f, Selection::All);
    let d = data(&f, &tr_s, None);
    let mut batch = ptpdata_sampler::Batch::default();
    tr_s.fill_batch(&(0..16).collect::<Vec<_>>(), &mut batch);
    let step = |clip: Option<f64>| {
        let mut t = DecoderTrainer::new(
            cfg(),
            TrainOptions {
                grad_clip: clip,
                // no warm-up: its first step runs at lr 0 (as diffusers' schedule has it)
                warmup: 0,
                ..opts(10)
            },
            Device::Cpu,
        )
        .unwrap();
        let before: Vec<tch::Tensor> =
            t.vs.trainable_variables()
                .iter()
                .map(|v| v.copy())
                .collect();
        let (_, norm, _) = t.train_step(&batch, &d.normalizer);
        let moved: f64 =
            t.vs.trainable_variables()
                .iter()
                .zip(&before)
                .map(|(a, b)| f64::try_from((a - b).abs().sum(tch::Kind::Double)).unwrap())
                .sum();
        (norm, moved)
    };
    let (n0, free) = step(None);
    let (n1, clipped) = step(Some(1e-12));
    assert_eq!(n0, n1, "the reported norm is the norm before clipping");
    // AdamW is scale-free until the gradients fall to its epsilon: clipped to 1e-12 they do
    assert!(
        clipped < 0.1 * free,
        "clipping had no effect: {free} vs {clipped}"
    );
}

#[test]
fn a_time_limit_stops_with_a_checkpoint_and_resume_keeps_it() {
    let f = fixture();
    let train = sampler(&f, Selection::All);
    let d = data(&f, &train, None);
    let out = f.store.root().join("timed");
    let timed = TrainOptions {
        time_limit: Some(1e-9),
        ..opts(50)
    };
    let r = train_decoder(
        &d,
        cfg(),
        timed.clone(),
        Device::Cpu,
        &out,
        false,
        &mut |_| {},
    )
    .unwrap();
    assert_eq!(r.step, 1, "one step is over any positive limit");
    assert!(r.stopped_by_time_limit && r.train_seconds > 0.0);
    assert_eq!(Policy::load(&out, Device::Cpu).unwrap().config.step, 1);
    // resumed under the same limit: the time is spent, nothing more is trained
    let again = train_decoder(&d, cfg(), timed, Device::Cpu, &out, true, &mut |_| {}).unwrap();
    assert_eq!((again.step, again.resumed_from), (1, 1));
    assert!(again.stopped_by_time_limit);
    assert!(
        again.train_seconds >= r.train_seconds,
        "the time is summed over resumes"
    );
    // without it the run goes on to its steps, and the time keeps adding up
    let done = train_decoder(&d, cfg(), opts(50), Device::Cpu, &out, true, &mut |_| {}).unwrap();
    assert_eq!((done.step, done.resumed_from), (50, 1));
    assert!(!done.stopped_by_time_limit && done.train_seconds > r.train_seconds);
}

#[test]
fn an_end_to_end_policy_acts_through_its_own_encoder_as_it_was_trained() {
    use ptpdata_trainer::agent::policy_encoder;
    use ptpdata_trainer::models::{Backbone, EncoderConfig};
    use ptpdata_trainer::train::{train_model, ImageModel};
    let _lock = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    tch::set_num_threads(1);
    let tmp = tempfile::tempdir().unwrap();
    let store = textured_store(&tmp.path().join("store"));
    let frames = image_frames(&store, &["obs.state"]);
    let spec = WindowSpec {
        n_obs: 3,
        horizon: 8,
        subsample: 2,
        pad_before: 5,
        pad_after: 5,
    };
    let eps = ptpdata_sampler::select_episodes(&store, &Selection::All).unwrap();
    let train = Sampler::new(spec, eps, frames, vec![0, 1], 2).unwrap();
    let image = ImageModel {
        encoder: EncoderConfig {
            backbone: Backbone::SmallCnn,
            cameras: 1,
            image: [3, 10, 10],
            keypoints: 4,
            feature_dim: 8,
            lowdim_dim: 2,
            lowdim_scale: vec![2.0, 0.5],
            lowdim_offset: vec![-1.0, 0.0],
            signed_images: true,
        },
        store_image: [12, 12, 3],
        image_keys: vec!["obs.cam".into()],
        lowdim_keys: vec!["obs.state".into()],
        lowdim_dims: vec![2],
    };
    let d = image_data(&store, &train);
    let cfg = tiny_cfg(10, spec);
    let out = tmp.path().join("e2e");
    let o = TrainOptions {
        ptp: Ptp::Full,
        ..opts(30)
    };
    train_model(
        &d,
        cfg.clone(),
        Some(image.clone()),
        o.clone(),
        Device::Cpu,
        &out,
        false,
        &mut |_| {},
    )
    .unwrap();
    // the trainer's own view of a window (EMA weights, evaluation mode: centre crop) …
    let mut tr = DecoderTrainer::with_encoder(cfg, Some(image), o, Device::Cpu).unwrap();
    tr.vs
        .load(out.join("checkpoint/weights.safetensors"))
        .unwrap();
    let policy = Policy::load(&out, Device::Cpu).unwrap();
    let (mut enc, _) = policy_encoder(&out, &policy, Device::Cpu).unwrap();
    let (cam, _) = store.feature("obs.cam").unwrap();
    let (st, _) = store.feature("obs.state").unwrap();
    let mut b = Batch::default();
    for i in [7, train.len() / 2, train.len() - 1] {
        train.fill_batch(&[i], &mut b);
        let tokens = tch::no_grad(|| tr.obs_tokens(&b, false));
        let want = Vec::<f32>::try_from(tokens.get(0).get(2).contiguous()).unwrap();
        // … is what the agent's encoder makes of the same frame, given as a live render
        let w = train.window_info(i);
        let k = store
            .episodes()
            .iter()
            .position(|e| e.episode_index == w.episode_index)
            .unwrap();
        let vals = store.read_episode_values(k, &[cam, st]).unwrap();
        let t = w.t as usize;
        let (Values::Uint8(px), Values::Float32(sv)) = (&vals[0], &vals[1]) else {
            panic!("types")
        };
        let px = &px[t * 12 * 12 * 3..][..12 * 12 * 3];
        let images = [("obs.cam", px, [12usize, 12, 3])];
        let lowdim = [("obs.state", &sv[t * 2..t * 2 + 2])];
        let got = enc
            .encode(&LiveFrame {
                images: &images,
                lowdim: &lowdim,
            })
            .unwrap();
        assert_eq!(got.len(), 10);
        let diff = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(diff < 1e-5, "window {i}: live {got:?} vs trained {want:?}");
    }
    // and the agent opens it without a cache entry and acts in the store's units
    let opts = SampleOptions {
        samples: 2,
        steps: 3,
        ..SampleOptions::default()
    };
    let mut agent = Agent::open(&out, store.root(), opts, Device::Cpu).unwrap();
    let px = vec![128u8; 12 * 12 * 3];
    let images = [("obs.cam", px.as_slice(), [12usize, 12, 3])];
    let lowdim = [("obs.state", &[0.5f32, -0.5][..])];
    for _ in 0..3 {
        let a = agent
            .act(&LiveFrame {
                images: &images,
                lowdim: &lowdim,
            })
            .unwrap();
        assert_eq!(a.len(), 2);
    }
    // a checkpoint without the export is refused by name
    std::fs::remove_file(out.join("checkpoint/encoder_ema.pt")).unwrap();
    let e = Agent::open(&out, store.root(), opts, Device::Cpu)
        .err()
        .unwrap();
    assert!(e.to_string().contains("encoder_ema.pt"), "{e}");
}

/// Camera frames with structure (every pixel differs, so a crop off by one shows) and a 2-d state.
fn textured_store(dir: &Path) -> Store {
    let (h, w) = (12usize, 12usize);
    let f = vec![
        Feature {
            name: "obs.cam".into(),
            dtype: DType::Uint8,
            shape: vec![h, w, 3],
            kind: FeatureKind::Image,
        },
        Feature {
            name: "obs.state".into(),
            dtype: DType::Float32,
            shape: vec![2],
            kind: FeatureKind::State,
        },
        Feature {
            name: "actions".into(),
            dtype: DType::Float32,
            shape: vec![2],
            kind: FeatureKind::Action,
        },
    ];
    let episodes = (0..6usize).map(|e| {
        let len = 24;
        let (mut img, mut st, mut a) = (Vec::new(), Vec::new(), Vec::new());
        for t in 0..len {
            for y in 0..h {
                for x in 0..w {
                    for c in 0..3 {
                        img.push(((y * 37 + x * 11 + c * 71 + t * 5 + e * 13) % 256) as u8);
                    }
                }
            }
            let p = t as f32 / len as f32;
            st.extend([p, (p * 4.0 + e as f32).cos()]);
            a.extend([(p * 6.0 + e as f32).sin(), p]);
        }
        let data = EpisodeData {
            len,
            columns: vec![Values::Uint8(img), Values::Float32(st), Values::Float32(a)],
            timestamps: None,
        };
        (e as u64, data)
    });
    write_store(
        dir,
        f,
        WriteMode::CreateNew,
        WriterOptions::default(),
        episodes,
    )
    .unwrap()
}

#[test]
fn keep_best_copies_the_checkpoint_at_the_lowest_validation_loss() {
    let f = fixture();
    let (tr, va) = (
        Selection::Train {
            val_ratio: 0.2,
            seed: 1,
        },
        Selection::Val {
            val_ratio: 0.2,
            seed: 1,
        },
    );
    let (train, val) = (sampler(&f, tr), sampler(&f, va));
    let d = data(&f, &train, Some(&val));
    let out = f.store.root().join("best");
    let o = TrainOptions {
        keep_best: true,
        // a high learning rate, so that the validation loss is not monotone
        lr: 3e-2,
        ckpt_every: 1000,
        ..opts(60)
    };
    let mut vals = Vec::new();
    let r = train_decoder(&d, cfg(), o.clone(), Device::Cpu, &out, false, &mut |s| {
        if let Some(v) = s.val_loss {
            vals.push((v, s.step));
        }
    })
    .unwrap();
    let min = vals
        .iter()
        .copied()
        .fold((f64::MAX, 0), |a, b| if b.0 < a.0 { b } else { a });
    assert_eq!(r.best_val, Some(min), "{vals:?}");
    let best = Policy::load(&out.join("checkpoint-best"), Device::Cpu).unwrap();
    assert_eq!(best.config.step, min.1);
    // a resumed run remembers the best so far: a longer run keeps or improves on it
    let more = TrainOptions { steps: 80, ..o };
    let r2 = train_decoder(&d, cfg(), more, Device::Cpu, &out, true, &mut |_| {}).unwrap();
    let (b2, s2) = r2.best_val.unwrap();
    assert!(b2 <= min.0 && s2 >= min.1, "{:?} vs {min:?}", r2.best_val);
    let best = Policy::load(&out.join("checkpoint-best"), Device::Cpu).unwrap();
    assert_eq!(best.config.step, s2);
}
