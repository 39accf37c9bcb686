//! A trained stage-2 policy acting in closed loop (ldp's `robomimic_longhist_image_runner`,
//! REFERENCE §3).
//!
//! Each step the live frame is embedded by the encoder of the cache entry the policy was trained
//! on ([`LiveEncoder`]: same checkpoint, preprocessing and dtype) — or, for the end-to-end
//! baseline, by the policy's own encoder (its EMA export) — and kept in a [`History`], which
//! hands the policy exactly what a training window held at this step: `n_obs` embeddings
//! `subsample` steps apart ending now (the first frame repeated before the episode began, as the
//! sampler pads windows at an episode's start) and the executed actions at the past positions.
//! [`Policy::predict`] draws the samples, scores each by its predicted past against those
//! executed actions, and returns the best one's next actions. The agent executes `action_steps`
//! of them before it plans again (ldp: 1, re-planning every step).
//!
//! The agent knows nothing of simulators: it takes frames by store feature name and gives
//! actions in the store's units, so any closed loop (MuJoCo here, a robot elsewhere) can drive it.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use ptpdata_cache_store::{CacheEntry, LiveEncoder};
use ptpdata_schemas::Store;
use tch::Device;

pub use ptpdata_cache_store::LiveFrame;

use crate::policy::{Policy, Prediction, SampleOptions};
use crate::stage1::Stage1Loader;
use crate::{Error, Result};

/// A policy, its encoder and its memory of the episode so far.
pub struct Agent {
    policy: Policy,
    encoder: LiveEncoder,
    opts: SampleOptions,
    history: History,
    queue: VecDeque<Vec<f32>>,
    plans: u64,
    /// The last prediction (which sample won, the verification scores).
    pub last: Option<Prediction>,
}

impl Agent {
    /// Loads the policy in `run` (a run directory of `ptpdata train decoder` or its checkpoint)
    /// and the encoder of its cache entry in `store` — or, for a policy trained with its encoder
    /// in the loop (`ptpdata train policy --end-to-end`), that encoder's EMA export beside it
    /// (see [`policy_encoder`]; `store` is then not read).
    pub fn open(run: &Path, store: &Path, opts: SampleOptions, device: Device) -> Result<Agent> {
        let policy = Policy::load(run, device)?;
        let (encoder, what) = match policy.config.cache_key.clone() {
            Some(key) => {
                let store = Store::open(store)?;
                let entry = CacheEntry::open(&store, &key)?;
                let e = LiveEncoder::open(&entry, device, &[&Stage1Loader])?;
                (e, format!("cache entry {key}"))
            }
            None => policy_encoder(run, &policy, device)?,
        };
        let c = &policy.config.decoder;
        if encoder.dim() != c.obs_dim {
            return Err(Error::Input(format!(
                "{what} makes {}-d embeddings, the policy takes {}",
                encoder.dim(),
                c.obs_dim
            )));
        }
        let history = History::new(c.n_obs, policy.config.subsample)?;
        Ok(Agent {
            policy,
            encoder,
            opts,
            history,
            queue: VecDeque::new(),
            plans: 0,
            last: None,
        })
    }

    /// Plans made since the agent was opened.
    pub fn plans(&self) -> u64 {
        self.plans
    }

    /// The policy.
    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// Forgets the episode (call at every reset).
    pub fn reset(&mut self) {
        self.history.clear();
        self.queue.clear();
        self.last = None;
    }

    /// The action for this frame (store units).
    pub fn act(&mut self, frame: &LiveFrame) -> Result<Vec<f32>> {
        self.history.push_frame(self.encoder.encode(frame)?);
        if self.queue.is_empty() {
            let opts = SampleOptions {
                seed: self.opts.seed.wrapping_add(self.plans),
                ..self.opts
            };
            self.plans += 1;
            let p = self
                .policy
                .predict(&self.history.obs(), &self.history.past(), &opts)?;
            self.queue.extend(p.actions.iter().cloned());
            self.last = Some(p);
        }
        let a = self
            .queue
            .pop_front()
            .expect("a plan has at least one action");
        self.history.push_action(a.clone());
        Ok(a)
    }
}

/// The encoder of a policy trained with it in the loop: the EMA export
/// (`checkpoint/encoder_ema.pt` + `encoder_ema.json`) that the trainer writes beside the EMA
/// decoder weights, so that inference runs the averaged model as a whole, as Diffusion Policy
/// evaluates its EMA model. Returns it with a description for error messages.
pub fn policy_encoder(
    run: &Path,
    policy: &Policy,
    device: Device,
) -> Result<(LiveEncoder, String)> {
    if policy.config.image.is_none() {
        return Err(Error::Input(format!(
            "{}: the policy names neither a cache entry nor an encoder of its own",
            run.display()
        )));
    }
    let pt = encoder_export(run);
    if !pt.is_file() {
        return Err(Error::Input(format!(
            "{}: this policy was trained with its encoder in the loop, but its checkpoint has no {} (written by every checkpoint of ptpdata train policy --end-to-end)",
            run.display(),
            pt.display()
        )));
    }
    let e = LiveEncoder::from_export(&pt, device)?;
    Ok((e, format!("the policy's encoder {}", pt.display())))
}

/// Where a run trained with its encoder in the loop keeps that encoder's EMA export:
/// `RUN/checkpoint/encoder_ema.pt` (`RUN/encoder_ema.pt` when `run` is the checkpoint itself).
pub fn encoder_export(run: &Path) -> PathBuf {
    let inner = run.join(crate::train::CHECKPOINT_DIR);
    if inner.is_dir() {
        inner
    } else {
        run.to_path_buf()
    }
    .join("encoder_ema.pt")
}

/// The episode so far as a policy trained on windows of `n_obs` observations `stride` steps apart
/// sees it (the sampler's `WindowSpec { n_obs, subsample: stride, .. }` at the current step):
/// the last `(n_obs - 1) * stride + 1` embeddings and the last `(n_obs - 1) * stride` executed
/// actions, of which [`obs`](History::obs) and [`past`](History::past) pick the window's
/// positions.
#[derive(Clone, Debug)]
pub struct History {
    n_obs: usize,
    stride: usize,
    frames: VecDeque<Vec<f32>>,
    actions: VecDeque<Vec<f32>>,
}

impl History {
    /// An empty history; `n_obs` and `stride` must be at least 1.
    pub fn new(n_obs: usize, stride: usize) -> Result<History> {
        if n_obs == 0 || stride == 0 {
            return Err(Error::Input(format!(
                "a history needs n_obs and subsample of at least 1 (got {n_obs} and {stride})"
            )));
        }
        Ok(History {
            n_obs,
            stride,
            frames: VecDeque::new(),
            actions: VecDeque::new(),
        })
    }

    /// Forgets the episode.
    pub fn clear(&mut self) {
        self.frames.clear();
        self.actions.clear();
    }

    /// The current step's observation embedding (call once per step, before [`obs`](Self::obs)).
    pub fn push_frame(&mut self, embedding: Vec<f32>) {
        self.frames.push_back(embedding);
        while self.frames.len() > (self.n_obs - 1) * self.stride + 1 {
            self.frames.pop_front();
        }
    }

    /// The action executed at the current step (call after planning, before the next frame).
    pub fn push_action(&mut self, action: Vec<f32>) {
        self.actions.push_back(action);
        while self.actions.len() > (self.n_obs - 1) * self.stride {
            self.actions.pop_front();
        }
    }

    /// `n_obs` embeddings, oldest first, `stride` steps apart and ending at the current step;
    /// positions before the episode's first frame repeat it. Empty before the first frame.
    pub fn obs(&self) -> Vec<f32> {
        let Some(last) = self.frames.len().checked_sub(1) else {
            return Vec::new();
        };
        (0..self.n_obs)
            .rev()
            .flat_map(|j| {
                self.frames[last - (j * self.stride).min(last)]
                    .iter()
                    .copied()
            })
            .collect()
    }

    /// The executed actions at the window's past positions (`stride`, `2 * stride`, … steps
    /// back, up to `n_obs - 1` of them) that lie inside the episode, oldest first.
    pub fn past(&self) -> Vec<f32> {
        let n = self.actions.len();
        (1..self.n_obs)
            .rev()
            .map(|j| j * self.stride)
            .filter(|&back| back <= n)
            .flat_map(|back| self.actions[n - back].iter().copied())
            .collect()
    }
}
