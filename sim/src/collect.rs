//! Scripted collection into an episode store, and the statistic that says a task needs memory.
//!
//! Episode `i` is a pure function of `seed + i` (scene draw and policy noise), so collection
//! parallelises over episodes: `workers` threads each own an environment (and its EGL context)
//! and write a contiguous block of episodes as one store part; the writer commits the parts
//! atomically, like ingest. With `only_success`, a blind pre-pass (physics only, no cameras)
//! finds the seeds whose scripted episode fails, so the kept episodes can be numbered before any
//! frame is written.
//!
//! Memory statistic: for every episode the robot state halfway through (at the meeting point)
//! and the episode's target are kept; a leave-one-out nearest-neighbour classifier then guesses
//! each episode's target from that state alone. Near the majority-class rate means the state
//! does not tell the target — the policy has to remember where the cube came from.

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use ptpdata_schemas::{
    DType, DatasetMeta, EpisodeData, EpisodeInfo, Feature, FeatureKind, StatsBuilder, StoreWriter,
    Values, WriteMode, WriterOptions,
};
use serde::Serialize;

use crate::aloha::{AlohaEnv, ScriptedPolicy, FPS, IMAGE, STEPS};
use crate::{Env, Result};

/// Options of [`collect_aloha`].
#[derive(Clone, Debug)]
pub struct CollectOptions {
    /// Episodes to collect (before dropping failures).
    pub episodes: usize,
    /// Seed of episode 0 (episode i uses seed + i).
    pub seed: u64,
    /// Waypoint noise, metres (uniform ±).
    pub noise: f64,
    /// Worker threads.
    pub workers: usize,
    /// Drop failed episodes instead of flagging them.
    pub only_success: bool,
    /// Cameras to render.
    pub cameras: Vec<String>,
    /// Replace an existing store.
    pub mode: WriteMode,
}

/// The memory statistic.
#[derive(Clone, Debug, Serialize)]
pub struct MemoryStat {
    /// Control step at which the state was taken.
    pub at_step: usize,
    /// Leave-one-out 1-NN accuracy of guessing the target from the state.
    pub nn_accuracy: f64,
    /// The majority-class rate (what always guessing the commoner target gets).
    pub chance: f64,
    /// Episodes used.
    pub episodes: usize,
}

/// What a collection did.
#[derive(Clone, Debug, Serialize)]
pub struct CollectReport {
    /// Task.
    pub task: &'static str,
    /// Episodes run.
    pub episodes_run: usize,
    /// Episodes in the store.
    pub episodes_written: usize,
    /// Scripted successes among those run.
    pub successes: usize,
    /// Success rate of the scripted policy.
    pub success_rate: f64,
    /// Frames written.
    pub frames: u64,
    /// Wall seconds.
    pub seconds: f64,
    /// Seconds per episode per worker (the per-episode cost on one core).
    pub seconds_per_episode: f64,
    /// The memory statistic.
    pub memory: MemoryStat,
}

/// What collection keeps of each written episode: (index, mid-episode state, target mode, success).
type Kept = (usize, Vec<f32>, usize, bool);

/// One scripted episode: frames (if `record`), success, mid-episode state, target mode.
struct Rollout {
    data: Option<EpisodeData>,
    success: bool,
    mid_state: Vec<f32>,
    mode: usize,
    meta: serde_json::Value,
}

fn features(cameras: &[String]) -> Vec<Feature> {
    let mut f = vec![Feature {
        name: "observation.state".into(),
        dtype: DType::Float32,
        shape: vec![7],
        kind: FeatureKind::State,
    }];
    for c in cameras {
        f.push(Feature {
            name: format!("observation.images.{c}"),
            dtype: DType::Uint8,
            shape: vec![IMAGE, IMAGE, 3],
            kind: FeatureKind::Image,
        });
    }
    f.push(Feature {
        name: "action".into(),
        dtype: DType::Float32,
        shape: vec![7],
        kind: FeatureKind::Action,
    });
    f
}

fn rollout(env: &mut AlohaEnv, seed: u64, noise: f64, record: bool) -> Result<Rollout> {
    env.reset(seed)?;
    let mut pol = ScriptedPolicy::new(env, seed, noise);
    let ncam = if record { env.n_cameras() } else { 0 };
    let mut state = Vec::with_capacity(STEPS * 7);
    let mut images: Vec<Vec<u8>> = vec![Vec::with_capacity(STEPS * IMAGE * IMAGE * 3); ncam];
    let mut actions = Vec::with_capacity(STEPS * 7);
    let mut mid_state = Vec::new();
    for t in 0..STEPS {
        let obs = if record { Some(env.obs()?) } else { None };
        let a = pol.act(env, t);
        let s: Vec<f32> = match &obs {
            Some(o) => o.lowdim[0].1.clone(),
            None => env.state(),
        };
        if t == STEPS / 2 {
            mid_state = s.clone();
        }
        if let Some(o) = obs {
            for (k, (_, px)) in o.images.into_iter().enumerate() {
                images[k].extend_from_slice(&px);
            }
        }
        state.extend_from_slice(&s);
        actions.extend_from_slice(&a);
        env.step(&a)?;
    }
    let success = env.success();
    let mode = usize::from(env.target[1] > 0.5);
    let meta = serde_json::json!({
        "seed": seed,
        "success": success,
        "cube_start": env.start,
        "target": env.target,
        "cube_end": env.cube(),
    });
    let data = record.then(|| {
        let mut columns = vec![Values::Float32(state)];
        columns.extend(images.into_iter().map(Values::Uint8));
        columns.push(Values::Float32(actions));
        EpisodeData {
            len: STEPS,
            columns,
            timestamps: Some((0..STEPS).map(|t| t as f64 / FPS).collect()),
        }
    });
    Ok(Rollout {
        data,
        success,
        mid_state,
        mode,
        meta,
    })
}

/// Leave-one-out 1-NN accuracy of `labels` from `x`, and the majority-class rate.
pub fn memory_stat(x: &[Vec<f32>], labels: &[usize], at_step: usize) -> MemoryStat {
    let n = x.len();
    let mut correct = 0;
    for i in 0..n {
        let best = (0..n).filter(|&j| j != i).min_by(|&a, &b| {
            let d = |j: usize| {
                x[i].iter()
                    .zip(&x[j])
                    .map(|(p, q)| (p - q) * (p - q))
                    .sum::<f32>()
            };
            d(a).total_cmp(&d(b))
        });
        if let Some(j) = best {
            correct += usize::from(labels[j] == labels[i]);
        }
    }
    let ones = labels.iter().filter(|&&l| l == 1).count();
    MemoryStat {
        at_step,
        nn_accuracy: if n > 1 {
            correct as f64 / n as f64
        } else {
            f64::NAN
        },
        chance: if n > 0 {
            ones.max(n - ones) as f64 / n as f64
        } else {
            f64::NAN
        },
        episodes: n,
    }
}

/// Collects `opts.episodes` scripted aloha-return episodes into the store at `out`; `progress`
/// is called after each episode with (done, successes).
pub fn collect_aloha(
    out: &Path,
    opts: &CollectOptions,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<CollectReport> {
    let t0 = std::time::Instant::now();
    let workers = opts.workers.clamp(1, opts.episodes.max(1));
    let seeds: Vec<u64> = (0..opts.episodes as u64).map(|i| opts.seed + i).collect();
    // Blind pre-pass when failures are to be dropped.
    let keep: Vec<u64> = if opts.only_success {
        let ok = Mutex::new(vec![false; seeds.len()]);
        let next = AtomicUsize::new(0);
        let err: Mutex<Option<crate::Error>> = Mutex::new(None);
        std::thread::scope(|s| {
            for _ in 0..workers {
                s.spawn(|| {
                    let mut env = match AlohaEnv::new(&[]) {
                        Ok(e) => e,
                        Err(e) => {
                            *err.lock().expect("not poisoned") = Some(e);
                            return;
                        }
                    };
                    loop {
                        let i = next.fetch_add(1, Ordering::SeqCst);
                        if i >= seeds.len() {
                            return;
                        }
                        match rollout(&mut env, seeds[i], opts.noise, false) {
                            Ok(r) => ok.lock().expect("not poisoned")[i] = r.success,
                            Err(e) => {
                                *err.lock().expect("not poisoned") = Some(e);
                                return;
                            }
                        }
                    }
                });
            }
        });
        if let Some(e) = err.into_inner().expect("not poisoned") {
            return Err(e);
        }
        let ok = ok.into_inner().expect("not poisoned");
        seeds
            .iter()
            .zip(ok)
            .filter(|(_, k)| *k)
            .map(|(s, _)| *s)
            .collect()
    } else {
        seeds.clone()
    };

    let feats = features(&opts.cameras);
    let writer = StoreWriter::create(out, feats.clone(), opts.mode, WriterOptions::default())?;
    let first_part = writer.first_part_index();
    let first_episode = writer.first_episode_index();
    let blocks: Vec<Vec<usize>> = (0..workers)
        .map(|w| (w * keep.len() / workers..(w + 1) * keep.len() / workers).collect())
        .filter(|b: &Vec<usize>| !b.is_empty())
        .collect();
    let done = AtomicUsize::new(0);
    let succ = AtomicUsize::new(0);
    let results: Mutex<Vec<Kept>> = Mutex::new(Vec::new());
    let outputs = Mutex::new(Vec::new());
    let errors: Mutex<Vec<crate::Error>> = Mutex::new(Vec::new());
    let cams: Vec<&str> = opts.cameras.iter().map(|s| s.as_str()).collect();
    std::thread::scope(|s| {
        for (b, block) in blocks.iter().enumerate() {
            let (writer, feats, cams) = (&writer, &feats, &cams);
            let (keep, done, succ, results, outputs, errors) =
                (&keep, &done, &succ, &results, &outputs, &errors);
            s.spawn(move || {
                let run = || -> Result<()> {
                    let mut env = AlohaEnv::new(cams)?;
                    let mut pw = writer.part_writer(first_part + b)?;
                    let mut stats = StatsBuilder::new(feats);
                    for &i in block {
                        let r = rollout(&mut env, keep[i], opts.noise, true)?;
                        let data = r.data.expect("recorded");
                        let e = first_episode + i as u64;
                        stats.add_episode(e, &data);
                        pw.write_episode(
                            EpisodeInfo {
                                episode_index: e,
                                source_name: format!("seed_{}", keep[i]),
                                splits: vec![
                                    if r.success { "success" } else { "failed" }.to_string()
                                ],
                                metadata: r.meta.to_string(),
                            },
                            data,
                        )?;
                        results.lock().expect("not poisoned").push((
                            i,
                            r.mid_state,
                            r.mode,
                            r.success,
                        ));
                        let k = if r.success {
                            succ.fetch_add(1, Ordering::SeqCst) + 1
                        } else {
                            succ.load(Ordering::SeqCst)
                        };
                        progress(done.fetch_add(1, Ordering::SeqCst) + 1, k);
                    }
                    outputs
                        .lock()
                        .expect("not poisoned")
                        .push(pw.finish(stats)?);
                    Ok(())
                };
                if let Err(e) = run() {
                    errors.lock().expect("not poisoned").push(e);
                }
            });
        }
    });
    if let Some(e) = errors
        .into_inner()
        .expect("not poisoned")
        .into_iter()
        .next()
    {
        return Err(e);
    }
    let meta = DatasetMeta {
        dataset_name: "aloha-return".into(),
        fps: Some(FPS),
        env: serde_json::json!({
            "sim": {
                "task": "aloha-return",
                "mujoco": "3.17.0",
                "robot": "ViperX 300s (right arm of ALOHA), joint position control",
                "control_hz": FPS,
                "steps": STEPS,
                "seed": opts.seed,
                "noise": opts.noise,
                "cameras": opts.cameras,
                "spots": crate::aloha::SPOTS,
            }
        }),
        sources: vec![],
        allow_nonfinite: false,
    };
    writer.commit(outputs.into_inner().expect("not poisoned"), meta)?;
    let mut res = results.into_inner().expect("not poisoned");
    res.sort_by_key(|r| r.0);
    let x: Vec<Vec<f32>> = res.iter().map(|r| r.1.clone()).collect();
    let y: Vec<usize> = res.iter().map(|r| r.2).collect();
    let written = res.len();
    let successes_written = res.iter().filter(|r| r.3).count();
    let successes = if opts.only_success {
        keep.len()
    } else {
        successes_written
    };
    let secs = t0.elapsed().as_secs_f64();
    Ok(CollectReport {
        task: "aloha-return",
        episodes_run: opts.episodes,
        episodes_written: written,
        successes,
        success_rate: successes as f64 / opts.episodes.max(1) as f64,
        frames: (written * STEPS) as u64,
        seconds: secs,
        seconds_per_episode: secs * workers as f64 / written.max(1) as f64,
        memory: memory_stat(&x, &y, STEPS / 2),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_neighbour_statistic() {
        // Perfectly separable → 1.0; labels independent of x → about chance.
        let x: Vec<Vec<f32>> = (0..20).map(|i| vec![i as f32]).collect();
        let y: Vec<usize> = (0..20).map(|i| usize::from(i >= 10)).collect();
        let m = memory_stat(&x, &y, 0);
        assert!(
            m.nn_accuracy > 0.9 && (m.chance - 0.5).abs() < 1e-9,
            "{m:?}"
        );
        let y2: Vec<usize> = (0..20).map(|i| i % 2).collect();
        assert!(memory_stat(&x, &y2, 0).nn_accuracy < 0.2);
    }
}
