//! Closed-loop evaluation: a policy drives an [`Env`](crate::Env) for whole episodes; the success rate comes
//! with a Wilson 95 % interval, every episode is recorded as JSON, and one rollout is saved as a
//! PNG strip of camera frames (people would rather look than read).

use std::io::Write;
use std::path::Path;

use serde::Serialize;

use crate::collect::Task;
use crate::{Error, Obs, Result};

/// A policy for environment `E`: the next action from the observation (and the step).
pub trait Policy<E> {
    /// Called at the start of each episode, after `env.reset`.
    fn reset(&mut self, env: &E, seed: u64);
    /// The action at step `t`.
    fn act(&mut self, env: &mut E, obs: &Obs, t: usize) -> Result<Vec<f32>>;
    /// What the policy has to say about the episode just run (a JSON object merged into its
    /// line of `episodes.jsonl`; `null` for nothing).
    fn episode_info(&mut self) -> serde_json::Value {
        serde_json::Value::Null
    }
}

/// The scripted collector's policy, closed loop.
pub struct Scripted<E: Task> {
    noise: f64,
    inner: Option<E::Script>,
}

impl<E: Task> Scripted<E> {
    /// With waypoint noise `noise` (m).
    pub fn new(noise: f64) -> Scripted<E> {
        Scripted { noise, inner: None }
    }
}

impl<E: Task> Policy<E> for Scripted<E> {
    fn reset(&mut self, env: &E, seed: u64) {
        self.inner = Some(env.script(seed, self.noise));
    }
    fn act(&mut self, env: &mut E, _obs: &Obs, t: usize) -> Result<Vec<f32>> {
        Ok(env.script_act(self.inner.as_mut().expect("reset first"), t))
    }
}

/// Replays recorded actions (one action sequence per episode, in episode order), open loop.
pub struct Replay {
    episodes: Vec<Vec<Vec<f32>>>,
    current: usize,
    next: usize,
}

impl Replay {
    /// From action sequences.
    pub fn new(episodes: Vec<Vec<Vec<f32>>>) -> Replay {
        Replay {
            episodes,
            current: 0,
            next: 0,
        }
    }
}

impl<E> Policy<E> for Replay {
    fn reset(&mut self, _env: &E, _seed: u64) {
        self.current = self.next;
        self.next += 1;
    }
    fn act(&mut self, _env: &mut E, _obs: &Obs, t: usize) -> Result<Vec<f32>> {
        let ep = &self.episodes[self.current % self.episodes.len()];
        Ok(ep[t.min(ep.len() - 1)].clone())
    }
}

/// One evaluated episode.
#[derive(Clone, Debug, Serialize)]
pub struct EpisodeResult {
    /// Episode number in this evaluation.
    pub episode: usize,
    /// Its seed.
    pub seed: u64,
    /// Success.
    pub success: bool,
    /// Steps run (an episode ends at its first success or after the task's step limit).
    pub steps: usize,
    /// The task's facts (where the object started, the target, where it ended) and the
    /// policy's (a trained one: its plans and verification scores).
    #[serde(flatten)]
    pub facts: serde_json::Value,
}

/// What the object did during an episode, to say how a failed one failed.
struct Track {
    start: [f64; 3],
    max_lift: f64,
    /// Closest xy approach to each target while lifted.
    closest: [f64; 2],
}

impl Track {
    fn new(start: [f64; 3]) -> Track {
        Track {
            start,
            max_lift: 0.0,
            closest: [f64::INFINITY; 2],
        }
    }

    fn update<E: Task>(&mut self, p: [f64; 3]) {
        let lift = p[2] - self.start[2];
        self.max_lift = self.max_lift.max(lift);
        if lift > 0.01 || self.max_lift > LIFTED {
            for (c, t) in self.closest.iter_mut().zip(E::TARGETS) {
                *c = c.min((p[0] - t[0]).hypot(p[1] - t[1]));
            }
        }
    }

    /// (`success`, `not_grasped`, `wrong_target`, `missed_placement`, `dropped`, `stalled`) and
    /// which target the object was carried to (`None`: neither).
    fn outcome<E: Task>(
        &self,
        ok: bool,
        target: usize,
        end: [f64; 3],
    ) -> (&'static str, Option<usize>) {
        let near = 2.0 * E::PLACE_RADIUS;
        let went_to = (0..2)
            .filter(|&k| self.closest[k] < near)
            .min_by(|&a, &b| self.closest[a].total_cmp(&self.closest[b]));
        let outcome = if ok {
            "success"
        } else if self.max_lift < LIFTED {
            "not_grasped"
        } else if went_to == Some(1 - target) {
            "wrong_target"
        } else if went_to == Some(target) {
            "missed_placement"
        } else if end[2] - self.start[2] < 0.01 {
            "dropped"
        } else {
            "stalled"
        };
        (outcome, went_to)
    }
}

/// Lift (m) above its start that counts as the object having been picked up.
const LIFTED: f64 = 0.02;

/// The evaluation summary.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    /// Task.
    pub task: &'static str,
    /// Policy description.
    pub policy: String,
    /// Episodes.
    pub episodes: usize,
    /// Successes.
    pub successes: usize,
    /// Success rate.
    pub success_rate: f64,
    /// Wilson 95 % interval (low, high).
    pub ci95: (f64, f64),
    /// Episodes per outcome (`success`, `not_grasped`, `wrong_target`, `missed_placement`,
    /// `dropped`, `stalled`).
    pub outcomes: std::collections::BTreeMap<String, usize>,
    /// Per episode.
    pub results: Vec<EpisodeResult>,
    /// Seconds.
    pub seconds: f64,
}

/// Wilson score interval at 95 %.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959964f64;
    let (n, p) = (n as f64, k as f64 / n as f64);
    let d = 1.0 + z * z / n;
    let c = (p + z * z / (2.0 * n)) / d;
    let h = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / d;
    ((c - h).max(0.0), (c + h).min(1.0))
}

/// What [`evaluate`] runs and where it writes.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// Episodes.
    pub episodes: usize,
    /// Seed of episode 0 (episode i uses seed + i).
    pub seed: u64,
    /// Steps per episode at most (None: the task's limit).
    pub max_steps: Option<usize>,
    /// Where `episodes.jsonl`, `summary.json` and `rollout.png` go.
    pub out: std::path::PathBuf,
    /// Every how many steps the first episode's first camera goes into `rollout.png`.
    pub strip_every: usize,
}

/// Runs `opts.episodes` episodes of `policy` (described as `name`) in `env`, each until its
/// first success or the step limit (as robomimic's runners stop on success); writes
/// `episodes.jsonl`, `summary.json` and `rollout.png` into `opts.out`. `progress` is called after
/// each episode with (done, successes).
pub fn evaluate<E: Task>(
    env: &mut E,
    policy: &mut dyn Policy<E>,
    name: &str,
    opts: &EvalOptions,
    progress: &dyn Fn(usize, usize),
) -> Result<EvalReport> {
    let (episodes, seed, out, strip_every) = (
        opts.episodes,
        opts.seed,
        opts.out.as_path(),
        opts.strip_every,
    );
    let max_steps = opts.max_steps.unwrap_or(env.max_steps());
    let io = |e: std::io::Error| Error::Render(format!("{}: {e}", out.display()));
    std::fs::create_dir_all(out).map_err(io)?;
    let t0 = std::time::Instant::now();
    let mut results = Vec::new();
    let mut strip: Vec<Vec<u8>> = Vec::new();
    let mut successes = 0;
    for e in 0..episodes {
        let s = seed + e as u64;
        env.reset(s)?;
        policy.reset(env, s);
        let mut track = Track::new(env.object());
        let mut steps = 0;
        for t in 0..max_steps {
            let obs = env.obs()?;
            if e == 0 && t % strip_every.max(1) == 0 {
                if let Some((_, px)) = obs.images.first() {
                    strip.push(px.clone());
                }
            }
            let a = policy.act(env, &obs, t)?;
            env.step(&a)?;
            steps += 1;
            track.update::<E>(env.object());
            if env.success() {
                break;
            }
        }
        let ok = env.success();
        successes += usize::from(ok);
        let mut facts = env.facts();
        if let Some(f) = facts.as_object_mut() {
            let target = env.target_mode();
            let (outcome, went_to) = track.outcome::<E>(ok, target, env.object());
            f.insert("target_mode".into(), target.into());
            f.insert("outcome".into(), outcome.into());
            f.insert("went_to".into(), went_to.into());
            f.insert("max_lift".into(), track.max_lift.into());
            if let serde_json::Value::Object(info) = policy.episode_info() {
                f.extend(info);
            }
        }
        results.push(EpisodeResult {
            episode: e,
            seed: s,
            success: ok,
            steps,
            facts,
        });
        progress(e + 1, successes);
    }
    let mut f = std::fs::File::create(out.join("episodes.jsonl")).map_err(io)?;
    for r in &results {
        writeln!(f, "{}", serde_json::to_string(r).expect("json")).map_err(io)?;
    }
    if !strip.is_empty() {
        let side = ((strip[0].len() / 3) as f64).sqrt() as usize;
        write_strip(&out.join("rollout.png"), &strip, side).map_err(io)?;
    }
    let mut outcomes = std::collections::BTreeMap::new();
    for r in &results {
        if let Some(o) = r.facts.get("outcome").and_then(|o| o.as_str()) {
            *outcomes.entry(o.to_string()).or_insert(0) += 1;
        }
    }
    let rep = EvalReport {
        outcomes,
        task: env.task(),
        policy: name.to_string(),
        episodes,
        successes,
        success_rate: successes as f64 / episodes.max(1) as f64,
        ci95: wilson(successes, episodes),
        results,
        seconds: t0.elapsed().as_secs_f64(),
    };
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&rep).expect("json"),
    )
    .map_err(io)?;
    Ok(rep)
}

/// Frames (square RGB, side `s`) side by side in one PNG.
pub fn write_strip(path: &Path, frames: &[Vec<u8>], s: usize) -> std::io::Result<()> {
    use mujoco_rs::renderer::png;
    let w = s * frames.len();
    let mut rows = vec![0u8; w * s * 3];
    for (k, f) in frames.iter().enumerate() {
        for y in 0..s {
            let src = &f[y * s * 3..(y + 1) * s * 3];
            rows[(y * w + k * s) * 3..(y * w + (k + 1) * s) * 3].copy_from_slice(src);
        }
    }
    let file = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut enc = png::Encoder::new(file, w as u32, s as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut wr = enc.write_header().map_err(std::io::Error::other)?;
    wr.write_image_data(&rows).map_err(std::io::Error::other)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_interval() {
        let (lo, hi) = wilson(45, 50);
        assert!(
            (lo - 0.786).abs() < 0.01 && (hi - 0.957).abs() < 0.01,
            "{lo} {hi}"
        );
        assert_eq!(wilson(0, 0), (0.0, 1.0));
    }
}
