//! What `ptpdata eval` puts in the simulator's loop besides the scripted expert: a trained
//! stage-2 policy (through the trainer's [`Agent`], which keeps the observation history and the
//! executed past and self-verifies its plans), a store's recorded actions, and the scene a store
//! was collected in — so that a policy is scored in the scene its demonstrations came from.

use std::path::Path;

use ptpdata_schemas::Store;
use ptpdata_sim::collect::Task;
use ptpdata_sim::eval::{Policy, Replay, Scripted};
use ptpdata_sim::{NoiseMode, NutYaw, Obs, SceneOptions};
use ptpdata_trainer::agent::{Agent, LiveFrame};
use ptpdata_trainer::policy::SampleOptions;

use crate::{Error, Result};

/// A trained policy through the trainer's agent, and what its plans scored this episode.
pub struct Trained {
    agent: Agent,
    seen: u64,
    /// Per verified plan: (the chosen sample's score, the mean score of all samples).
    scores: Vec<(f32, f32)>,
}

impl Trained {
    /// Acts through `agent`.
    pub fn new(agent: Agent) -> Trained {
        Trained {
            agent,
            seen: 0,
            scores: Vec::new(),
        }
    }
}

impl<E> Policy<E> for Trained {
    fn reset(&mut self, _env: &E, _seed: u64) {
        self.agent.reset();
        self.scores.clear();
    }

    fn episode_info(&mut self) -> serde_json::Value {
        let n = self.scores.len().max(1) as f64;
        let chosen = self.scores.iter().map(|s| s.0 as f64).sum::<f64>() / n;
        let mean = self.scores.iter().map(|s| s.1 as f64).sum::<f64>() / n;
        serde_json::json!({
            "verified_plans": self.scores.len(),
            "mean_chosen_score": chosen,
            "mean_sample_score": mean,
        })
    }

    fn act(&mut self, _env: &mut E, obs: &Obs, _t: usize) -> ptpdata_sim::Result<Vec<f32>> {
        let images: Vec<(&str, &[u8], [usize; 3])> = obs
            .images
            .iter()
            .map(|(n, px)| {
                let side = ((px.len() / 3) as f64).sqrt() as usize;
                (n.as_str(), px.as_slice(), [side, side, 3])
            })
            .collect();
        let lowdim: Vec<(&str, &[f32])> = obs
            .lowdim
            .iter()
            .map(|(n, v)| (n.as_str(), v.as_slice()))
            .collect();
        let frame = LiveFrame {
            images: &images,
            lowdim: &lowdim,
        };
        let a = self
            .agent
            .act(&frame)
            .map_err(|e| ptpdata_sim::Error::Policy(e.to_string()))?;
        if self.agent.plans() != self.seen {
            self.seen = self.agent.plans();
            if let Some(p) = self.agent.last.as_ref().filter(|p| p.samples > 1) {
                let mean = p.scores.iter().sum::<f32>() / p.scores.len() as f32;
                self.scores.push((p.scores[p.chosen], mean));
            }
        }
        Ok(a)
    }
}

fn open(store: &Path) -> Result<Store> {
    Store::open(store).map_err(|source| Error::OpenStore {
        path: store.to_path_buf(),
        source,
    })
}

/// The recorded actions of every episode of `store`.
pub fn replay(store: &Path) -> Result<Replay> {
    let s = open(store)?;
    let (ai, f) = s.feature("action").ok_or_else(|| {
        Error::Invalid(format!(
            "{}: no feature \"action\" to replay",
            store.display()
        ))
    })?;
    let dim = f.elements();
    let mut eps = Vec::new();
    for k in 0..s.episodes().len() {
        let mut v = Vec::new();
        s.read_episode_values(k, &[ai])?[0].extend_f32(&mut v);
        eps.push(v.chunks(dim).map(|c| c.to_vec()).collect::<Vec<_>>());
    }
    if eps.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: no episodes to replay",
            store.display()
        )));
    }
    Ok(Replay::new(eps))
}

/// The scene `store` was collected in (`env.sim.scene`; a store collected before it was
/// recorded: the first collector's random yaw and per-waypoint noise; a store from elsewhere:
/// ldp's defaults).
pub fn scene_of(store: &Path) -> Result<SceneOptions> {
    let s = open(store)?;
    let sim = &s.manifest().env["sim"];
    Ok(match sim.get("scene") {
        Some(v) => serde_json::from_value(v.clone()).map_err(|e| Error::Json {
            path: store.to_path_buf(),
            what: format!("env.sim.scene is not a scene description: {e}"),
        })?,
        None if sim.is_object() => SceneOptions {
            nut_yaw: NutYaw::Random,
            noise: NoiseMode::PerWaypoint,
        },
        None => SceneOptions::default(),
    })
}

/// The policy `ptpdata eval --policy` names: `scripted` (the collector's, with its `noise`),
/// `replay:STORE` (a store's recorded actions), or a run directory of `ptpdata train decoder`,
/// which acts through `store`'s cache entry (its encoder) with `opts` on `threads` libtorch
/// threads.
pub fn policy<E: Task + 'static>(
    spec: &str,
    store: Option<&Path>,
    noise: f64,
    opts: SampleOptions,
    threads: usize,
) -> Result<Box<dyn Policy<E>>> {
    if spec == "scripted" {
        return Ok(Box::new(Scripted::<E>::new(noise)));
    }
    if let Some(store) = spec.strip_prefix("replay:") {
        return Ok(Box::new(replay(Path::new(store))?));
    }
    let run = Path::new(spec);
    if !run.exists() {
        return Err(Error::Invalid(format!(
            "--policy {spec:?}: expected `scripted`, `replay:STORE` or a run directory of `ptpdata train decoder` (no such directory)"
        )));
    }
    let store = store.ok_or_else(|| {
        Error::Invalid(format!(
            "--policy {spec}: a trained policy needs --store STORE, the store its cache entry (and so its encoder) belongs to"
        ))
    })?;
    ptpdata_trainer::tch::set_num_threads(threads as i32);
    let agent =
        Agent::open(run, store, opts, ptpdata_trainer::tch::Device::Cpu).map_err(|source| {
            Error::Policy {
                path: run.to_path_buf(),
                source,
            }
        })?;
    Ok(Box::new(Trained::new(agent)))
}
