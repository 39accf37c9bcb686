//! What an experiment is asked to do ([`Request`]) and what it will do ([`Plan`]): the sizes,
//! recipe and seeds every step is made from, with the defaults of the full and `quick` runs, and
//! the three variants of the paper's comparison.
//!
//! Seeds are disjoint by construction: the training demonstrations are collection seeds
//! `0..episodes`, the held-out demonstrations of the offline measure `100000..`, the closed-loop
//! episodes `200000..`; nothing is tuned on either of the latter.

use std::path::{Path, PathBuf};

use ptpdata_schemas::Store;
use serde::Serialize;

use crate::{Error, Result};

/// Seed of the held-out demonstrations (offline decision accuracy).
pub const TEST_SEED: u64 = 100_000;
/// Seed of the closed-loop episodes.
pub const EVAL_SEED: u64 = 200_000;
/// The end-to-end baseline's variant name (`--obs image`).
pub const E2E: &str = "h16-e2e";
/// Steps of the probe run that measures the end-to-end policy's speed.
pub(crate) const E2E_PROBE_STEPS: u64 = 10;
/// Suffix of the checkpoint kept at ¼ of the steps.
pub(crate) const QUARTER: &str = "-quarter";
/// Suffix of the checkpoint kept at the lowest validation loss.
pub(crate) const BEST: &str = "-best";

/// What was asked for (`ptpdata experiment`'s arguments): each size left `None` takes the
/// plan's default for the task, the observation and `quick` ([`Request::plan`]).
#[derive(Clone, Debug)]
pub struct Request {
    /// `square-long` or `aloha-return`.
    pub task: String,
    /// `lowdim`, `lowdim-object` or `image`.
    pub obs: String,
    /// square-long: also observe `observation.past_act`.
    pub past_act: bool,
    /// The experiment directory.
    pub out: PathBuf,
    /// The comparison sized for under half an hour on a 2-core machine.
    pub quick: bool,
    /// A store to use instead of collecting one.
    pub store: Option<PathBuf>,
    /// Steps run side by side.
    pub jobs: usize,
    /// Training seed of every variant.
    pub seed: u64,
    /// Optimisation steps per variant.
    pub steps: Option<u64>,
    /// Closed-loop episodes per evaluation.
    pub eval_episodes: Option<usize>,
    /// DDIM denoising steps per plan in closed loop.
    pub denoise_steps: Option<usize>,
    /// Actions executed per plan.
    pub action_steps: Option<usize>,
    /// History stride of the h16 variants.
    pub subsample: Option<usize>,
    /// Training demonstrations to collect.
    pub episodes: Option<usize>,
    /// Held-out demonstrations.
    pub test_episodes: Option<usize>,
    /// Decoder layers.
    pub layers: Option<usize>,
    /// Decoder width.
    pub width: Option<usize>,
    /// Stage-1 steps of `--obs image`.
    pub stage1_steps: Option<u64>,
    /// Dropout of every variant.
    pub dropout: Option<f64>,
    /// Peak learning rate of every variant.
    pub lr: Option<f64>,
    /// `train decoder --obs-norm` of every variant.
    pub obs_norm: String,
    /// Leave out h16 PTP's verified closed-loop rows.
    pub no_verify: bool,
    /// Seed of the held-out demonstrations.
    pub held_out_seed: u64,
    /// Only these variants.
    pub variants: Option<Vec<String>>,
    /// Skip the closed-loop evaluations.
    pub offline_only: bool,
}

impl Request {
    /// The full-size comparison on `task`'s low-dim observations into `out`, with the command
    /// line's defaults.
    pub fn new(task: &str, out: impl Into<PathBuf>) -> Request {
        Request {
            task: task.into(),
            obs: "lowdim".into(),
            past_act: false,
            out: out.into(),
            quick: false,
            store: None,
            jobs: 2,
            seed: 42,
            steps: None,
            eval_episodes: None,
            denoise_steps: None,
            action_steps: None,
            subsample: None,
            episodes: None,
            test_episodes: None,
            layers: None,
            width: None,
            stage1_steps: None,
            dropout: None,
            lr: None,
            obs_norm: "auto".into(),
            no_verify: false,
            held_out_seed: TEST_SEED,
            variants: None,
            offline_only: false,
        }
    }
}

/// The experiment's size (`plan.json`, and `plan` in `results.json`).
#[derive(Clone, Debug, Serialize)]
pub struct Plan {
    pub task: String,
    pub obs: String,
    pub quick: bool,
    pub episodes: usize,
    pub test_episodes: usize,
    pub steps: u64,
    pub batch: usize,
    pub layers: usize,
    pub width: usize,
    pub stage1_steps: u64,
    pub backbone: String,
    pub eval_episodes: usize,
    pub eval_sampler: String,
    pub denoise_steps: usize,
    pub action_steps: usize,
    pub offline_draws: usize,
    pub jobs: usize,
    pub seed: u64,
    pub lr: f64,
    pub dropout: f64,
    pub obs_norm: String,
    pub verified_rows: bool,
    pub past_act: bool,
    pub held_out_seed: u64,
}

/// One trained variant.
#[derive(Clone, Debug, Serialize)]
pub struct Variant {
    pub name: &'static str,
    pub label: &'static str,
    pub n_obs: usize,
    pub horizon: usize,
    pub subsample: usize,
    pub ptp: &'static str,
}

impl Plan {
    /// The optimiser and model options every trained variant shares.
    pub(crate) fn recipe_args(&self) -> Vec<String> {
        strs(&[
            "--lr",
            &self.lr.to_string(),
            "--dropout",
            &self.dropout.to_string(),
            "--batch",
            &self.batch.to_string(),
            "--layers",
            &self.layers.to_string(),
            "--width",
            &self.width.to_string(),
            "--seed",
            &self.seed.to_string(),
        ])
    }
}

impl Request {
    /// The plan: what was asked, with the defaults filled in.
    pub fn plan(&self) -> Plan {
        let q = self.quick;
        // --quick at low dim: 8000 steps at dropout 0.1 (chosen on held-out seeds 300000..,
        // docs/results.md); with images 4000 at 0.3, as measured, so that stage 1, the caches
        // and the end-to-end baseline stay at ~40 min
        let lowdim_quick = q && self.obs != "image";
        Plan {
            task: self.task.clone(),
            obs: self.obs.clone(),
            quick: q,
            episodes: self.episodes.unwrap_or(100),
            test_episodes: self.test_episodes.unwrap_or(if q && self.obs == "image" {
                20
            } else {
                50
            }),
            steps: self.steps.unwrap_or(if lowdim_quick {
                8000
            } else if q {
                4000
            } else {
                40_000
            }),
            batch: 64,
            layers: self.layers.unwrap_or(2),
            width: self.width.unwrap_or(64),
            stage1_steps: self.stage1_steps.unwrap_or(if q { 500 } else { 5000 }),
            // the paper's ResNet-18 for the full run; a small CNN keeps --quick in minutes
            backbone: if q { "small-cnn" } else { "resnet18" }.into(),
            eval_episodes: self.eval_episodes.unwrap_or(if q { 10 } else { 50 }),
            eval_sampler: "ddim".into(),
            denoise_steps: self.denoise_steps.unwrap_or(10).max(1),
            action_steps: self.action_steps.unwrap_or(4).max(1),
            offline_draws: 8,
            jobs: self.jobs.max(1),
            seed: self.seed,
            lr: self.lr.unwrap_or(1e-3),
            dropout: self.dropout.unwrap_or(if lowdim_quick { 0.1 } else { 0.3 }),
            obs_norm: self.obs_norm.clone(),
            verified_rows: !self.no_verify,
            past_act: self.past_act,
            held_out_seed: self.held_out_seed,
        }
    }

    /// Refuses a request that cannot run, before anything is collected or written.
    pub fn check(&self) -> Result<()> {
        for o in self.variants.iter().flatten() {
            if o == E2E {
                if self.obs != "image" {
                    return Err(invalid(format!(
                        "--variants: {E2E} (the end-to-end baseline) needs --obs image"
                    )));
                }
                if !self.variants.iter().flatten().any(|v| v == "h16-ptp") {
                    return Err(invalid(format!("--variants: {E2E} gets the wall time of stage 1 + cache + h16-ptp's training, so it needs h16-ptp too")));
                }
            } else if !variants(1).iter().any(|v| v.name == o) {
                return Err(invalid(format!("--variants: unknown variant {o:?}; expected h2, h16-noptp, h16-ptp or (with --obs image) {E2E}")));
            }
        }
        if self.past_act && (self.task != "square-long" || self.obs == "image") {
            return Err(invalid("--past-act: only square-long's low-dim observations (--obs lowdim or lowdim-object) have observation.past_act"));
        }
        if let Some(st) = &self.store {
            let s = check_task(st, &self.task)?;
            if self.past_act && s.feature(ptpdata_sim::PAST_ACT_KEY).is_none() {
                return Err(invalid(format!(
                    "--store {}: --past-act needs the feature {}, which this store lacks (collected before it was recorded); collect it again with `ptpdata collect {}`",
                    st.display(),
                    ptpdata_sim::PAST_ACT_KEY,
                    self.task
                )));
            }
        }
        Ok(())
    }

    /// The robot's own state, and with `--obs lowdim-object` the object's pose after it.
    pub fn lowdim_keys(&self) -> Vec<String> {
        let mut keys: Vec<String> = if self.task == "square-long" {
            vec![
                "observation.eef_pos".into(),
                "observation.eef_quat".into(),
                "observation.gripper_qpos".into(),
            ]
        } else {
            vec!["observation.state".into()]
        };
        if self.obs == "lowdim-object" {
            keys.push(ptpdata_sim::OBJECT_KEY.into());
        }
        if self.past_act {
            keys.push(ptpdata_sim::PAST_ACT_KEY.into());
        }
        keys
    }
}

pub(crate) fn invalid(what: impl Into<String>) -> Error {
    Error::Invalid(what.into())
}

/// Opens `store` and checks that it holds `task`'s episodes (its `env.sim.task`).
pub(crate) fn check_task(store: &Path, task: &str) -> Result<Store> {
    let s = Store::open(store).map_err(|source| Error::OpenStore {
        path: store.to_path_buf(),
        source,
    })?;
    let sim_task = s.manifest().env["sim"]["task"].as_str().unwrap_or_default();
    if sim_task != task {
        return Err(invalid(format!(
            "--store {}: it holds {:?} episodes (manifest env.sim.task), not {task}; collect them with `ptpdata collect {task}`",
            store.display(),
            if sim_task.is_empty() { "non-simulated" } else { sim_task },
        )));
    }
    Ok(s)
}

/// The paper's comparison at history stride `stride`.
pub fn variants(stride: usize) -> Vec<Variant> {
    vec![
        Variant {
            name: "h2",
            label: "h2 (2 obs, dense)",
            n_obs: 2,
            horizon: 16,
            subsample: 1,
            ptp: "none",
        },
        Variant {
            name: "h16-noptp",
            label: "h16, no PTP",
            n_obs: 16,
            horizon: 32,
            subsample: stride,
            ptp: "none",
        },
        Variant {
            name: "h16-ptp",
            label: "h16, PTP",
            n_obs: 16,
            horizon: 32,
            subsample: stride,
            ptp: "full",
        },
    ]
}

pub(crate) fn strs(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

pub(crate) fn path(p: &Path) -> String {
    p.display().to_string()
}
