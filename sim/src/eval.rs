//! Closed-loop evaluation: a policy drives an [`Env`] for whole episodes; the success rate comes
//! with a Wilson 95 % interval, every episode is recorded as JSON, and one rollout is saved as a
//! PNG strip of camera frames (people would rather look than read).

use std::io::Write;
use std::path::Path;

use serde::Serialize;

use crate::aloha::{AlohaEnv, ScriptedPolicy};
use crate::{Env, Error, Obs, Result};

/// A policy: the next action from the observation (and the step).
pub trait Policy {
    /// Called at the start of each episode, after `env.reset`.
    fn reset(&mut self, env: &AlohaEnv, seed: u64);
    /// The action at step `t`.
    fn act(&mut self, env: &mut AlohaEnv, obs: &Obs, t: usize) -> Vec<f32>;
}

/// The scripted collector's policy, closed loop.
pub struct Scripted {
    noise: f64,
    inner: Option<ScriptedPolicy>,
}

impl Scripted {
    /// With waypoint noise `noise` (m).
    pub fn new(noise: f64) -> Scripted {
        Scripted { noise, inner: None }
    }
}

impl Policy for Scripted {
    fn reset(&mut self, env: &AlohaEnv, seed: u64) {
        self.inner = Some(ScriptedPolicy::new(env, seed, self.noise));
    }
    fn act(&mut self, env: &mut AlohaEnv, _obs: &Obs, t: usize) -> Vec<f32> {
        self.inner.as_mut().expect("reset first").act(env, t)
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

impl Policy for Replay {
    fn reset(&mut self, _env: &AlohaEnv, _seed: u64) {
        self.current = self.next;
        self.next += 1;
    }
    fn act(&mut self, _env: &mut AlohaEnv, _obs: &Obs, t: usize) -> Vec<f32> {
        let ep = &self.episodes[self.current % self.episodes.len()];
        ep[t.min(ep.len() - 1)].clone()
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
    /// Steps run.
    pub steps: usize,
    /// Cube start.
    pub cube_start: [f64; 3],
    /// Target spot.
    pub target: [f64; 2],
    /// Cube at the end.
    pub cube_end: [f64; 3],
}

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

/// Runs `episodes` episodes (seeds `seed..`) of `policy` in `env`; writes `episodes.jsonl`,
/// `summary.json` and `rollout.png` (frames of the first episode every `strip_every` steps)
/// into `out`.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    env: &mut AlohaEnv,
    policy: &mut dyn Policy,
    name: &str,
    episodes: usize,
    seed: u64,
    out: &Path,
    strip_every: usize,
    progress: &dyn Fn(usize, usize),
) -> Result<EvalReport> {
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
        let mut steps = 0;
        for t in 0..env.max_steps() {
            let obs = env.obs()?;
            if e == 0 && t % strip_every.max(1) == 0 {
                if let Some((_, px)) = obs.images.first() {
                    strip.push(px.clone());
                }
            }
            let a = policy.act(env, &obs, t);
            env.step(&a)?;
            steps += 1;
        }
        let ok = env.success();
        successes += usize::from(ok);
        results.push(EpisodeResult {
            episode: e,
            seed: s,
            success: ok,
            steps,
            cube_start: env.start,
            target: env.target,
            cube_end: env.cube(),
        });
        progress(e + 1, successes);
    }
    let mut f = std::fs::File::create(out.join("episodes.jsonl")).map_err(io)?;
    for r in &results {
        writeln!(f, "{}", serde_json::to_string(r).expect("json")).map_err(io)?;
    }
    if !strip.is_empty() {
        write_strip(&out.join("rollout.png"), &strip, crate::aloha::IMAGE).map_err(io)?;
    }
    let rep = EvalReport {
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
