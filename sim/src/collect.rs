//! Scripted collection into an episode store, and the statistic that says a task needs memory.
//!
//! Episode `i` is a pure function of `seed + i` (scene draw and policy noise), so collection
//! parallelises over episodes: `workers` threads each own an environment (and its EGL context)
//! and write a contiguous block of episodes as one store part; the writer commits the parts
//! atomically, like ingest. With `only_success`, a blind pre-pass (physics only, no cameras)
//! finds the seeds whose scripted episode fails, so the kept episodes can be numbered before any
//! frame is written.
//!
//! Memory statistic: for every episode the robot state halfway through (at aloha-return's meeting
//! point, in square-long's hover circle; also at a few other points, for the profile) and the
//! episode's target are kept; a leave-one-out nearest-neighbour classifier then guesses
//! each episode's target from that state alone. Near the majority-class rate means the state
//! does not tell the target — the policy has to remember where the cube (the nut) came from.
//!
//! The driver is generic over [`Task`]: an [`Env`] that also knows its store features and its
//! scripted policy.

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use ptpdata_schemas::{
    DType, DatasetMeta, EpisodeData, EpisodeInfo, Feature, FeatureKind, StatsBuilder, StoreWriter,
    Values, WriteMode, WriterOptions,
};
use serde::Serialize;

use crate::aloha::AlohaEnv;
use crate::square::SquareEnv;
pub use crate::SceneOptions;
use crate::{Env, Result};

/// A task with a scripted collector: the environment, its store features and its scripted
/// policy.
pub trait Task: Env + Sized {
    /// Task (and dataset) name.
    const NAME: &'static str;
    /// Control rate.
    const FPS: f64;
    /// The cameras it can render, the first one the view of `rollout.png`.
    const CAMERAS: &'static [&'static str];
    /// The scripted policy of one episode.
    type Script;
    /// Opens the environment rendering `cameras` (none: blind, physics only).
    fn open(cameras: &[&str]) -> Result<Self>;
    /// Store features for `cameras`: the low-dim observations in [`Env::obs`] order, the
    /// cameras, then `action`.
    fn features(cameras: &[String]) -> Vec<Feature>;
    /// The scripted policy for the episode the environment was just reset to.
    fn script(&self, seed: u64, noise: f64) -> Self::Script;
    /// Control steps the script runs.
    fn script_steps(script: &Self::Script) -> usize;
    /// The script's action at step `t`.
    fn script_act(&mut self, script: &mut Self::Script, t: usize) -> Vec<f32>;
    /// Which of the two targets this episode has (0 or 1).
    fn target_mode(&self) -> usize;
    /// Facts about the episode so far (start, target, where the object is), for its metadata.
    fn facts(&self) -> serde_json::Value;
    /// The store's `env.sim` description.
    fn describe(opts: &CollectOptions) -> serde_json::Value;
    /// Where the object to move is now (xyz).
    fn object(&self) -> [f64; 3];
    /// The xy of the two targets, in [`Task::target_mode`] order.
    const TARGETS: [[f64; 2]; 2];
    /// How near (xy, metres) the object must end to a target to count as placed there.
    const PLACE_RADIUS: f64;
}

/// Options of [`collect`].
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
    /// How episodes are drawn (nut orientation, noise mode).
    pub scene: crate::SceneOptions,
}

/// The memory statistic.
#[derive(Clone, Debug, Serialize)]
pub struct MemoryStat {
    /// When in each episode the state was taken.
    pub at: &'static str,
    /// Leave-one-out 1-NN accuracy of guessing the target from the state.
    pub nn_accuracy: f64,
    /// The majority-class rate (what always guessing the commoner target gets).
    pub chance: f64,
    /// Episodes used.
    pub episodes: usize,
    /// (fraction of the episode, 1-NN accuracy there) at each of [`PROBES`]: early and late the
    /// state does tell the target (the robot is at the object's start, or at the target) —
    /// which shows the classifier can find it when it is there to be found.
    pub profile: Vec<(f64, f64)>,
    /// The same guess halfway from a policy's history instead of the one state: at each of
    /// [`HISTORY_STRIDES`], [`HISTORY_N_OBS`] states that far apart ending halfway (the windows
    /// of `train --subsample`; before the episode's start its first state repeats). Shows how far
    /// back a policy must see for the task.
    pub history: Vec<HistoryStat>,
    /// The halfway 1-NN accuracy from the robot's state and the object's pose
    /// ([`crate::OBJECT_KEY`]) together: what a policy observing the object (`--obs
    /// lowdim-object`, or a camera) could read off one frame. The numbers above are from the
    /// robot's own state only. `None` when the task records no object pose.
    pub with_object: Option<f64>,
}

/// The memory statistic from an observation history.
#[derive(Clone, Debug, Serialize)]
pub struct HistoryStat {
    /// States in the history.
    pub n_obs: usize,
    /// Steps between them.
    pub stride: usize,
    /// Steps the history spans, `(n_obs - 1) * stride + 1`.
    pub span: usize,
    /// Leave-one-out 1-NN accuracy of guessing the target from the concatenated states.
    pub nn_accuracy: f64,
}

/// History length of [`MemoryStat::history`] (the paper's long context).
pub const HISTORY_N_OBS: usize = 16;
/// Strides of [`MemoryStat::history`]: dense, and what `--subsample` might be (ldp's ALOHA: 20).
pub const HISTORY_STRIDES: [usize; 4] = [1, 4, 8, 20];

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

/// What collection keeps of each written episode: (index, the robot's low-dim state at every
/// step, target mode, success, steps, the object's pose at every step).
type Kept = (usize, Vec<Vec<f32>>, usize, bool, usize, Vec<Vec<f32>>);

/// Where in each episode (fraction of its steps) the memory statistic looks at the state; the
/// headline number is the one halfway.
pub const PROBES: [f64; 5] = [0.1, 0.25, 0.5, 0.75, 0.9];

/// One scripted episode: frames and the low-dim state at every step (if `record`), success,
/// target mode.
struct Rollout {
    data: Option<EpisodeData>,
    success: bool,
    states: Vec<Vec<f32>>,
    objects: Vec<Vec<f32>>,
    mode: usize,
    meta: serde_json::Value,
    steps: usize,
}

fn feature(name: &str, dtype: DType, shape: Vec<usize>, kind: FeatureKind) -> Feature {
    Feature {
        name: name.into(),
        dtype,
        shape,
        kind,
    }
}

fn image_features(cameras: &[String], side: usize) -> impl Iterator<Item = Feature> + '_ {
    cameras.iter().map(move |c| {
        feature(
            &format!("observation.images.{c}"),
            DType::Uint8,
            vec![side, side, 3],
            FeatureKind::Image,
        )
    })
}

fn rollout<E: Task>(env: &mut E, seed: u64, noise: f64, record: bool) -> Result<Rollout> {
    env.reset(seed)?;
    let mut script = env.script(seed, noise);
    let steps = E::script_steps(&script);
    let mut lowdim: Vec<Vec<f32>> = Vec::new();
    let mut images: Vec<Vec<u8>> = Vec::new();
    let mut actions = Vec::new();
    let mut states = Vec::new();
    let mut objects = Vec::new();
    for t in 0..steps {
        let obs = if record { Some(env.obs()?) } else { None };
        let a = env.script_act(&mut script, t);
        if let Some(o) = obs {
            states.push(
                o.lowdim
                    .iter()
                    .filter(|(n, _)| n != crate::OBJECT_KEY && n != crate::PAST_ACT_KEY)
                    .flat_map(|(_, v)| v.iter().copied())
                    .collect(),
            );
            objects.push(
                o.lowdim
                    .iter()
                    .filter(|(n, _)| n == crate::OBJECT_KEY)
                    .flat_map(|(_, v)| v.iter().copied())
                    .collect(),
            );
            lowdim.resize_with(o.lowdim.len(), Vec::new);
            for (k, (_, v)) in o.lowdim.into_iter().enumerate() {
                lowdim[k].extend_from_slice(&v);
            }
            images.resize_with(o.images.len(), Vec::new);
            for (k, (_, px)) in o.images.into_iter().enumerate() {
                images[k].extend_from_slice(&px);
            }
        }
        actions.extend_from_slice(&a);
        env.step(&a)?;
    }
    let success = env.success();
    let mut meta = serde_json::json!({ "seed": seed, "success": success });
    if let (Some(m), serde_json::Value::Object(f)) = (meta.as_object_mut(), env.facts()) {
        m.extend(f);
    }
    let data = record.then(|| {
        let mut columns: Vec<Values> = lowdim.into_iter().map(Values::Float32).collect();
        columns.extend(images.into_iter().map(Values::Uint8));
        columns.push(Values::Float32(actions));
        EpisodeData {
            len: steps,
            columns,
            timestamps: Some((0..steps).map(|t| t as f64 / E::FPS).collect()),
        }
    });
    Ok(Rollout {
        data,
        success,
        states,
        objects,
        mode: env.target_mode(),
        meta,
        steps,
    })
}

impl Task for AlohaEnv {
    const NAME: &'static str = "aloha-return";
    const FPS: f64 = crate::aloha::FPS;
    const CAMERAS: &'static [&'static str] = &["top", "right_wrist"];
    type Script = crate::aloha::ScriptedPolicy;
    fn open(cameras: &[&str]) -> Result<Self> {
        AlohaEnv::new(cameras)
    }
    fn features(cameras: &[String]) -> Vec<Feature> {
        let mut f = vec![
            feature(
                "observation.state",
                DType::Float32,
                vec![7],
                FeatureKind::State,
            ),
            feature(
                crate::OBJECT_KEY,
                DType::Float32,
                vec![7],
                FeatureKind::State,
            ),
        ];
        f.extend(image_features(cameras, crate::aloha::IMAGE));
        f.push(feature(
            "action",
            DType::Float32,
            vec![7],
            FeatureKind::Action,
        ));
        f
    }
    fn script(&self, seed: u64, noise: f64) -> Self::Script {
        crate::aloha::ScriptedPolicy::new(self, seed, noise)
    }
    fn script_steps(_: &Self::Script) -> usize {
        crate::aloha::STEPS
    }
    fn script_act(&mut self, script: &mut Self::Script, t: usize) -> Vec<f32> {
        script.act(self, t)
    }
    fn target_mode(&self) -> usize {
        usize::from(self.target[1] > 0.5)
    }
    fn facts(&self) -> serde_json::Value {
        serde_json::json!({
            "cube_start": self.start,
            "target": self.target,
            "cube_end": self.cube(),
        })
    }
    fn describe(opts: &CollectOptions) -> serde_json::Value {
        serde_json::json!({
            "task": Self::NAME,
            "mujoco": "3.17.0",
            "robot": "ViperX 300s (right arm of ALOHA), joint position control",
            "control_hz": Self::FPS,
            "steps": crate::aloha::STEPS,
            "seed": opts.seed,
            "noise": opts.noise,
            "cameras": opts.cameras,
            "spots": crate::aloha::SPOTS,
            "scene": opts.scene,
        })
    }
    fn object(&self) -> [f64; 3] {
        self.cube()
    }
    const TARGETS: [[f64; 2]; 2] = crate::aloha::SPOTS;
    const PLACE_RADIUS: f64 = 0.05;
}

impl Task for SquareEnv {
    const NAME: &'static str = "square-long";
    const FPS: f64 = crate::square::FPS;
    const CAMERAS: &'static [&'static str] = &crate::square::CAMERAS;
    type Script = crate::square::ScriptedPolicy;
    fn open(cameras: &[&str]) -> Result<Self> {
        SquareEnv::new(cameras)
    }
    fn features(cameras: &[String]) -> Vec<Feature> {
        let mut f = vec![
            feature(
                "observation.eef_pos",
                DType::Float32,
                vec![3],
                FeatureKind::State,
            ),
            feature(
                "observation.eef_quat",
                DType::Float32,
                vec![4],
                FeatureKind::State,
            ),
            feature(
                "observation.gripper_qpos",
                DType::Float32,
                vec![2],
                FeatureKind::State,
            ),
            feature(
                crate::OBJECT_KEY,
                DType::Float32,
                vec![7],
                FeatureKind::State,
            ),
            // kind `other`, not `state`: no default observation (`sample`, the Python
            // `Windows`, stage 1's low-dim inputs) takes past actions unasked
            feature(
                crate::PAST_ACT_KEY,
                DType::Float32,
                vec![crate::square::ACTION_DIM],
                FeatureKind::Other,
            ),
        ];
        f.extend(image_features(cameras, crate::square::IMAGE));
        f.push(feature(
            "action",
            DType::Float32,
            vec![crate::square::ACTION_DIM],
            FeatureKind::Action,
        ));
        f
    }
    fn script(&self, seed: u64, noise: f64) -> Self::Script {
        crate::square::ScriptedPolicy::new(self, seed, noise)
    }
    fn script_steps(script: &Self::Script) -> usize {
        script.steps
    }
    fn script_act(&mut self, script: &mut Self::Script, _t: usize) -> Vec<f32> {
        script.act(self)
    }
    fn target_mode(&self) -> usize {
        self.target
    }
    fn facts(&self) -> serde_json::Value {
        serde_json::json!({
            "nut_start": self.start,
            "nut_start_yaw": self.start_yaw,
            "target_peg": crate::square::PEG_NAMES[self.target],
            "nut_end": self.nut(),
        })
    }
    fn describe(opts: &CollectOptions) -> serde_json::Value {
        serde_json::json!({
            "task": Self::NAME,
            "mujoco": "3.17.0",
            "assets": "robosuite 1.5.1 (Panda, panda gripper, square nut, pegs arena)",
            "robot": "Franka Panda, grip-site pose targets -> DLS IK -> computed-torque PD",
            "action": "grip-site position (3), rotation 6D (first two columns, 6), gripper (-1 open .. 1 closed)",
            "gripper": crate::square::GRIPPER_MODEL,
            "control_hz": Self::FPS,
            "max_steps": crate::square::MAX_STEPS,
            "seed": opts.seed,
            "noise": opts.noise,
            "cameras": opts.cameras,
            "pegs": crate::square::PEGS,
            "target": "the peg farther from the nut's start",
            "scene": opts.scene,
        })
    }
    fn object(&self) -> [f64; 3] {
        self.nut()
    }
    const TARGETS: [[f64; 2]; 2] = crate::square::PEGS;
    const PLACE_RADIUS: f64 = 0.03;
}

/// Leave-one-out 1-NN accuracy of `labels` from `x`, and the majority-class rate.
pub fn memory_stat(x: &[Vec<f32>], labels: &[usize], at: &'static str) -> MemoryStat {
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
        at,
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
        profile: Vec::new(),
        history: Vec::new(),
        with_object: None,
    }
}

/// `n_obs` states `stride` steps apart ending at step `t`, concatenated oldest first; positions
/// before the episode's start take its first state (as the sampler pads windows).
pub fn history_features(states: &[Vec<f32>], t: usize, n_obs: usize, stride: usize) -> Vec<f32> {
    (0..n_obs)
        .rev()
        .flat_map(|j| states[t.saturating_sub(j * stride)].iter().copied())
        .collect()
}

/// Collects `opts.episodes` scripted episodes of task `E` into the store at `out`; `progress` is
/// called after each episode with (done, successes).
pub fn collect<E: Task>(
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
                    let mut env = match E::open(&[]) {
                        Ok(mut e) => {
                            e.set_scene(opts.scene);
                            e
                        }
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
                        match rollout::<E>(&mut env, seeds[i], opts.noise, false) {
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

    let feats = E::features(&opts.cameras);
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
                    let mut env = E::open(cams)?;
                    env.set_scene(opts.scene);
                    let mut pw = writer.part_writer(first_part + b)?;
                    let mut stats = StatsBuilder::new(feats);
                    for &i in block {
                        let r = rollout::<E>(&mut env, keep[i], opts.noise, true)?;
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
                        results
                            .lock()
                            .expect("not poisoned")
                            .push((i, r.states, r.mode, r.success, r.steps, r.objects));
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
        dataset_name: E::NAME.into(),
        fps: Some(E::FPS),
        env: serde_json::json!({ "sim": E::describe(opts) }),
        sources: vec![],
        allow_nonfinite: false,
    };
    writer.commit(outputs.into_inner().expect("not poisoned"), meta)?;
    let mut res = results.into_inner().expect("not poisoned");
    res.sort_by_key(|r| r.0);
    let y: Vec<usize> = res.iter().map(|r| r.2).collect();
    let at = |f: f64, r: &Kept| ((f * r.4 as f64) as usize).min(r.4.saturating_sub(1));
    let profile: Vec<(f64, f64)> = PROBES
        .iter()
        .map(|&f| {
            let x: Vec<Vec<f32>> = res.iter().map(|r| r.1[at(f, r)].clone()).collect();
            (f, memory_stat(&x, &y, "").nn_accuracy)
        })
        .collect();
    let history = HISTORY_STRIDES
        .iter()
        .map(|&stride| {
            let x: Vec<Vec<f32>> = res
                .iter()
                .map(|r| history_features(&r.1, at(0.5, r), HISTORY_N_OBS, stride))
                .collect();
            HistoryStat {
                n_obs: HISTORY_N_OBS,
                stride,
                span: (HISTORY_N_OBS - 1) * stride + 1,
                nn_accuracy: memory_stat(&x, &y, "").nn_accuracy,
            }
        })
        .collect();
    let x: Vec<Vec<f32>> = res.iter().map(|r| r.1[at(0.5, r)].clone()).collect();
    let with_object: Vec<Vec<f32>> = res
        .iter()
        .map(|r| {
            let t = at(0.5, r);
            let mut v = r.1[t].clone();
            v.extend_from_slice(&r.5[t]);
            v
        })
        .collect();
    let with_object = (res
        .iter()
        .any(|r| r.5.first().is_some_and(|o| !o.is_empty())))
    .then(|| memory_stat(&with_object, &y, "").nn_accuracy);
    let written = res.len();
    let successes_written = res.iter().filter(|r| r.3).count();
    let successes = if opts.only_success {
        keep.len()
    } else {
        successes_written
    };
    let secs = t0.elapsed().as_secs_f64();
    let frames: usize = res.iter().map(|r| r.4).sum();
    Ok(CollectReport {
        task: E::NAME,
        episodes_run: opts.episodes,
        episodes_written: written,
        successes,
        success_rate: successes as f64 / opts.episodes.max(1) as f64,
        frames: frames as u64,
        seconds: secs,
        seconds_per_episode: secs * workers as f64 / written.max(1) as f64,
        memory: MemoryStat {
            profile,
            history,
            with_object,
            ..memory_stat(&x, &y, "halfway")
        },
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
        let m = memory_stat(&x, &y, "t");
        assert!(
            m.nn_accuracy > 0.9 && (m.chance - 0.5).abs() < 1e-9,
            "{m:?}"
        );
        let y2: Vec<usize> = (0..20).map(|i| i % 2).collect();
        assert!(memory_stat(&x, &y2, "t").nn_accuracy < 0.2);
    }

    #[test]
    fn history_features_stride_back_and_pad_with_the_first_state() {
        let states: Vec<Vec<f32>> = (0..10).map(|t| vec![t as f32, -(t as f32)]).collect();
        assert_eq!(
            history_features(&states, 7, 3, 3),
            [1.0, -1.0, 4.0, -4.0, 7.0, -7.0]
        );
        assert_eq!(
            history_features(&states, 2, 3, 2),
            [0.0, 0.0, 0.0, 0.0, 2.0, -2.0]
        );
    }
}
