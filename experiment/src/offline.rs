//! The offline decision measure: on held-out demonstrations, where a demonstration commits to
//! one of two targets that only its past tells apart, how often a policy's sampled future heads
//! for the demonstration's own target — the paper's question ("does the policy use its history?")
//! asked without a simulator, in under a minute per policy.
//!
//! [`Offline::new`] finds the decision points once (the training demonstrations give each
//! target's signature, [`ptpdata_sim::decision`]); [`Offline::measure`] loads one checkpoint and
//! draws from it at every point, and adds its held-out (and training) denoising losses of the
//! past and of the future tokens. What it reports is [`OfflineReport`], one row's `offline` in
//! `results.json`; [`Offline::summary`] is the `decision` block beside the rows.

use std::collections::HashMap;
use std::path::Path;

use ptpdata_cache_store::{cached_sampler, Access, CacheEntry};
use ptpdata_sampler::{Batch, Sampler, Selection};
use ptpdata_schemas::Store;
use ptpdata_sim::decision::{self, DecisionSpec};
use ptpdata_sim::eval::wilson;
use ptpdata_trainer::diffusion::SamplerKind;
use ptpdata_trainer::policy::Policy;
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// A decision point of a held-out demonstration.
#[derive(Clone, Debug, Serialize)]
pub struct Point {
    /// The held-out episode.
    pub episode: u64,
    /// The step at which it commits.
    pub t: usize,
    /// The target its metadata names.
    pub target: usize,
    /// The target its own actions head for after `t` (the demonstration ceiling counts these).
    pub demo_choice: usize,
}

/// What the measure needs, computed once for every policy of an experiment.
pub struct Offline {
    spec: DecisionSpec,
    sigs: [Vec<f64>; 2],
    store: Store,
    test: Store,
    points: Vec<Point>,
    summary: DecisionSummary,
}

/// The `decision` block of `results.json`: the measure's set-up and the bounds a policy's
/// accuracy is read against.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DecisionSummary {
    /// The action dimensions and look-ahead the decision is read from.
    pub spec: DecisionSpec,
    /// How often the held-out demonstrations themselves head for their target.
    pub demonstration_ceiling: f64,
    /// A nearest-neighbour guess from the observed state alone at the decision step (what a
    /// policy without memory can reach).
    pub memory_nn_at_decision: f64,
    /// Always guessing the more common target.
    pub memory_chance: f64,
    /// Held-out episodes with a decision point.
    pub held_out_episodes_with_a_decision: usize,
    /// Held-out episodes.
    pub held_out_episodes: usize,
}

/// One held-out episode's draws.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeDraws {
    /// Draws made.
    pub draws: usize,
    /// Draws heading for the target.
    pub draws_correct: usize,
    /// The held-out episode.
    pub episode: u64,
    /// Its decision step.
    pub t: usize,
    /// Its target.
    pub target: usize,
}

/// The offline measure of one policy.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct OfflineReport {
    /// Fraction of (episode, draw) whose predicted future heads for the demonstration's target.
    pub decision_accuracy: f64,
    /// Episodes whose draws mostly head for the target, and their Wilson 95 % interval.
    pub episodes_correct: usize,
    /// Held-out episodes with a decision point.
    pub episodes: usize,
    /// `episodes_correct / episodes`.
    pub episode_accuracy: f64,
    /// Wilson 95 % interval of `episode_accuracy`.
    pub ci95: (f64, f64),
    /// Draws per episode.
    pub draws: usize,
    /// Denoising loss of the past tokens (before the current action) and of the current +
    /// future ones, on held-out windows and on training-store windows.
    /// (The training-store losses are not measured for the end-to-end policy: they would need
    /// its encoder run over the whole training store.)
    pub val_loss_past: Option<f64>,
    /// See `val_loss_past`.
    pub val_loss_future: f64,
    /// See `val_loss_past`.
    pub train_loss_past: Option<f64>,
    /// See `val_loss_past`.
    pub train_loss_future: Option<f64>,
    /// Per held-out episode.
    pub per_episode: Vec<EpisodeDraws>,
}

fn problem(what: impl Into<String>) -> Error {
    Error::Offline(what.into())
}

/// Per episode its actions (`[steps][action_dim]`), and per episode its target mode.
type Demonstrations = (Vec<Vec<Vec<f32>>>, Vec<usize>);

fn actions_and_modes(task: &str, s: &Store) -> Result<Demonstrations> {
    let (ai, f) = s
        .feature("action")
        .ok_or_else(|| problem("the store has no feature \"action\""))?;
    let dim = f.elements();
    let mut eps = Vec::new();
    let mut modes = Vec::new();
    for (k, e) in s.episodes().iter().enumerate() {
        let mut v = Vec::new();
        s.read_episode_values(k, &[ai])?[0].extend_f32(&mut v);
        eps.push(v.chunks(dim).map(|c| c.to_vec()).collect());
        let m: serde_json::Value =
            serde_json::from_str(&e.metadata).unwrap_or(serde_json::Value::Null);
        let mode = if task == "square-long" {
            m["target_peg"]
                .as_str()
                .and_then(|p| ptpdata_sim::square::PEG_NAMES.iter().position(|n| *n == p))
        } else {
            m["target"][1].as_f64().map(|y| usize::from(y > 0.5))
        };
        modes.push(
            mode.ok_or_else(|| problem(format!("episode {k}: its metadata names no target")))?,
        );
    }
    Ok((eps, modes))
}

fn states_at(s: &Store, keys: &[String], at: &[(usize, usize)]) -> Result<Vec<Vec<f32>>> {
    let idx: Vec<(usize, usize)> = keys
        .iter()
        .map(|k| {
            s.feature(k)
                .map(|(i, f)| (i, f.elements()))
                .ok_or_else(|| problem(format!("no feature {k:?}")))
        })
        .collect::<Result<_>>()?;
    let cols: Vec<usize> = idx.iter().map(|c| c.0).collect();
    let mut out = Vec::new();
    for &(e, t) in at {
        let vals = s.read_episode_values(e, &cols)?;
        let mut row = Vec::new();
        for (v, &(_, d)) in vals.iter().zip(&idx) {
            let mut x = Vec::new();
            v.extend_f32(&mut x);
            row.extend_from_slice(&x[t * d..(t + 1) * d]);
        }
        out.push(row);
    }
    Ok(out)
}

impl Offline {
    /// Finds the decision points of `test`'s demonstrations against the signatures of `store`'s,
    /// and what a memoryless guess from the `lowdim` features reaches at them.
    pub fn new(task: &str, store: &Path, test: &Path, lowdim: &[String]) -> Result<Offline> {
        let spec = DecisionSpec::for_task(task);
        let store = Store::open(store)?;
        let test = Store::open(test)?;
        let (train_eps, train_modes) = actions_and_modes(task, &store)?;
        let sigs = decision::signatures(&spec, &train_eps, &train_modes)
            .ok_or_else(|| problem("the training demonstrations do not have both targets"))?;
        let (test_eps, test_modes) = actions_and_modes(task, &test)?;
        let mut points = Vec::new();
        for (k, (ep, &m)) in test_eps.iter().zip(&test_modes).enumerate() {
            if let Some((t, c)) = decision::decision_step(&spec, &sigs, ep) {
                points.push(Point {
                    episode: k as u64,
                    t,
                    target: m,
                    demo_choice: c,
                });
            }
        }
        let ceiling = points.iter().filter(|p| p.demo_choice == p.target).count() as f64
            / points.len().max(1) as f64;
        // the memory statistic at the same steps: held-out states against training states at
        // the training demonstrations' own decision steps
        let ref_at: Vec<(usize, usize, usize)> = train_eps
            .iter()
            .zip(&train_modes)
            .enumerate()
            .filter_map(|(k, (ep, &m))| {
                decision::decision_step(&spec, &sigs, ep).map(|(t, _)| (k, t, m))
            })
            .collect();
        let reference = states_at(
            &store,
            lowdim,
            &ref_at.iter().map(|r| (r.0, r.1)).collect::<Vec<_>>(),
        )?;
        let ref_labels: Vec<usize> = ref_at.iter().map(|r| r.2).collect();
        let query = states_at(
            &test,
            lowdim,
            &points
                .iter()
                .map(|p| (p.episode as usize, p.t))
                .collect::<Vec<_>>(),
        )?;
        let labels: Vec<usize> = points.iter().map(|p| p.target).collect();
        let memory_nn = decision::nn_accuracy(&query, &labels, &reference, &ref_labels);
        let ones = labels.iter().filter(|&&l| l == 1).count();
        let chance = ones.max(labels.len() - ones) as f64 / labels.len().max(1) as f64;
        let summary = DecisionSummary {
            spec: spec.clone(),
            demonstration_ceiling: ceiling,
            memory_nn_at_decision: memory_nn,
            memory_chance: chance,
            held_out_episodes_with_a_decision: points.len(),
            held_out_episodes: test_eps.len(),
        };
        Ok(Offline {
            spec,
            sigs,
            store,
            test,
            points,
            summary,
        })
    }

    /// The decision points found.
    pub fn points(&self) -> &[Point] {
        &self.points
    }

    /// The `decision` block of `results.json`.
    pub fn summary(&self) -> &DecisionSummary {
        &self.summary
    }

    /// Measures the checkpoint in `ckpt`: `draws` samples at each decision point, read through
    /// the held-out store's cache `test_key`; the training-store losses through `train_key`
    /// when given.
    pub fn measure(
        &self,
        ckpt: &Path,
        test_key: &str,
        train_key: Option<&str>,
        draws: usize,
    ) -> Result<OfflineReport> {
        let policy = Policy::load(ckpt, ptpdata_trainer::tch::Device::Cpu).map_err(|source| {
            Error::Policy {
                path: ckpt.to_path_buf(),
                source,
            }
        })?;
        let c = &policy.config;
        let d = &c.decoder;
        let spec = c.window_spec();
        let entry = CacheEntry::open(&self.test, test_key)?;
        let sampler = cached_sampler(
            &self.test,
            &entry,
            spec,
            &c.action_key,
            &Selection::All,
            Access::Mmap,
        )?;
        let mut at: HashMap<(u64, i64), usize> = HashMap::new();
        for i in 0..sampler.len() {
            let w = sampler.window_info(i);
            at.insert((w.episode_index, w.t), i);
        }
        let ad = d.action_dim;
        let now = d.n_obs - 1;
        let la = self.spec.lookahead;
        if now + la >= d.horizon {
            return Err(problem(format!(
                "the policy predicts {} actions ahead, the measure looks {la} ahead",
                d.horizon - now - 1
            )));
        }
        let mut b = Batch::default();
        let (mut hits, mut n, mut ep_ok) = (0usize, 0usize, 0usize);
        let mut per_episode = Vec::new();
        for p in &self.points {
            let w = *at.get(&(p.episode, p.t as i64)).ok_or_else(|| {
                problem(format!("no window at episode {} step {}", p.episode, p.t))
            })?;
            sampler.fill_batch(&[w], &mut b);
            let from = &b.actions[now * ad..(now + 1) * ad];
            let mut samples = policy.sample(&b.obs[0], draws, 100, SamplerKind::Ddpm, p.episode)?;
            c.normalizer.unnormalize(&mut samples);
            let mut k = 0;
            for s in samples.chunks(d.horizon * ad) {
                let to = &s[(now + la) * ad..(now + la + 1) * ad];
                let (choice, _) = decision::choose(&self.spec, &self.sigs, from, to);
                k += usize::from(choice == p.target);
            }
            hits += k;
            n += draws;
            ep_ok += usize::from(2 * k > draws);
            per_episode.push(EpisodeDraws {
                draws,
                draws_correct: k,
                episode: p.episode,
                t: p.t,
                target: p.target,
            });
        }
        let (vp, vf) = token_losses(&policy, &sampler)?;
        let (tp, tf) = match train_key {
            Some(k) => {
                let train_entry = CacheEntry::open(&self.store, k)?;
                let train_sampler = cached_sampler(
                    &self.store,
                    &train_entry,
                    spec,
                    &c.action_key,
                    &Selection::All,
                    Access::Mmap,
                )?;
                let (p, f) = token_losses(&policy, &train_sampler)?;
                (p, Some(f))
            }
            None => (None, None),
        };
        Ok(OfflineReport {
            decision_accuracy: hits as f64 / n.max(1) as f64,
            episodes_correct: ep_ok,
            episodes: self.points.len(),
            episode_accuracy: ep_ok as f64 / self.points.len().max(1) as f64,
            ci95: wilson(ep_ok, self.points.len()),
            draws,
            val_loss_past: vp,
            val_loss_future: vf,
            train_loss_past: tp,
            train_loss_future: tf,
            per_episode,
        })
    }
}

/// Mean denoising loss of the past tokens and of the current + future ones over up to 1024
/// windows spread evenly over the sampler (fixed noise seed).
fn token_losses(policy: &Policy, s: &Sampler) -> Result<(Option<f64>, f64)> {
    let d = &policy.config.decoder;
    let n = s.len().min(1024);
    if n == 0 {
        return Err(problem("no windows to measure the loss on"));
    }
    let ids: Vec<usize> = (0..n).map(|i| i * s.len() / n).collect();
    let mut sum = vec![0.0; d.horizon];
    let mut b = Batch::default();
    for (k, chunk) in ids.chunks(64).enumerate() {
        s.fill_batch(chunk, &mut b);
        let l = policy.token_losses(&b.obs[0], &b.actions, chunk.len(), 0xD1CE + k as u64)?;
        for (acc, v) in sum.iter_mut().zip(l) {
            *acc += v * chunk.len() as f64;
        }
    }
    let now = d.n_obs - 1;
    let past = (now > 0).then(|| sum[..now].iter().sum::<f64>() / (now * n) as f64);
    let future = sum[now..].iter().sum::<f64>() / ((d.horizon - now) * n) as f64;
    Ok((past, future))
}
