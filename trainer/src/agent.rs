//! A trained stage-2 policy acting in closed loop (ldp's `robomimic_longhist_image_runner`,
//! REFERENCE §3).
//!
//! Each step the live frame is embedded by the encoder of the cache entry the policy was trained
//! on ([`LiveEncoder`]: same checkpoint, preprocessing and dtype), appended to the observation
//! history (`n_obs` frames; before there are that many, the first frame is repeated, as the
//! sampler pads windows at an episode's start), and [`Policy::predict`] draws the samples, scores
//! each by its predicted past against the actions really executed (the last `n_obs - 1`), and
//! returns the best one's next actions. The agent executes `action_steps` of them before it
//! plans again (ldp: 1, re-planning every step) and keeps what it executed as the next past.
//!
//! The agent knows nothing of simulators: it takes frames by store feature name and gives
//! actions in the store's units, so any closed loop (MuJoCo here, a robot elsewhere) can drive it.

use std::collections::VecDeque;
use std::path::Path;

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
    history: VecDeque<Vec<f32>>,
    past: VecDeque<Vec<f32>>,
    queue: VecDeque<Vec<f32>>,
    plans: u64,
    /// The last prediction (which sample won, the verification scores).
    pub last: Option<Prediction>,
}

impl Agent {
    /// Loads the policy in `run` (a run directory of `ptpdata train decoder` or its checkpoint)
    /// and the encoder of its cache entry in `store`.
    pub fn open(run: &Path, store: &Path, opts: SampleOptions, device: Device) -> Result<Agent> {
        let policy = Policy::load(run, device)?;
        let key = policy.config.cache_key.clone().ok_or_else(|| {
            Error::Input(format!(
                "{}: this policy was trained with its encoder in the loop; closed-loop inference runs stage-2 policies (ptpdata train decoder), whose cache entry names the encoder",
                run.display()
            ))
        })?;
        let store = Store::open(store)?;
        let entry = CacheEntry::open(&store, &key)?;
        let encoder = LiveEncoder::open(&entry, device, &[&Stage1Loader])?;
        let c = &policy.config.decoder;
        if encoder.dim() != c.obs_dim {
            return Err(Error::Input(format!(
                "cache entry {key} makes {}-d embeddings, the policy takes {}",
                encoder.dim(),
                c.obs_dim
            )));
        }
        Ok(Agent {
            policy,
            encoder,
            opts,
            history: VecDeque::new(),
            past: VecDeque::new(),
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
        self.past.clear();
        self.queue.clear();
        self.last = None;
    }

    /// The action for this frame (store units).
    pub fn act(&mut self, frame: &LiveFrame) -> Result<Vec<f32>> {
        let c = self.policy.config.decoder.clone();
        let e = self.encoder.encode(frame)?;
        if self.history.is_empty() {
            self.history.extend(std::iter::repeat_n(e, c.n_obs));
        } else {
            self.history.push_back(e);
            while self.history.len() > c.n_obs {
                self.history.pop_front();
            }
        }
        if self.queue.is_empty() {
            let obs: Vec<f32> = self.history.iter().flatten().copied().collect();
            let past: Vec<f32> = self.past.iter().flatten().copied().collect();
            let opts = SampleOptions {
                seed: self.opts.seed.wrapping_add(self.plans),
                ..self.opts
            };
            self.plans += 1;
            let p = self.policy.predict(&obs, &past, &opts)?;
            self.queue.extend(p.actions.iter().cloned());
            self.last = Some(p);
        }
        let a = self
            .queue
            .pop_front()
            .expect("a plan has at least one action");
        self.past.push_back(a.clone());
        while self.past.len() > c.n_obs.saturating_sub(1) {
            self.past.pop_front();
        }
        Ok(a)
    }
}
