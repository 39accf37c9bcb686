//! `ptpdata experiment TASK --obs lowdim|image --out DIR [--quick]`: the paper's comparison
//! (Table 1's long-history rows) end to end on a dataset ptpdata collects itself.
//!
//! The steps are the CLI's own commands, run as child processes of this binary so that
//! independent ones run side by side (`--jobs`, one libtorch thread each — on a 2-core machine
//! two 1-thread trainings finish in the time of one, while a 2-thread one slows down several
//! times as soon as anything else runs) and so that each is exactly what a user would type
//! (`DIR/commands.txt` lists them). Every finished step leaves `DIR/done/NAME.json` (its report,
//! wall time and peak RSS); a rerun skips those, and a training that was interrupted continues
//! from its last checkpoint with the trainer's exact resume. Each step starts as soon as the
//! steps it is made from have finished and a slot is free — a policy's closed-loop evaluations
//! while the other variants still train — so no slot waits for a whole phase (the runner used to
//! evaluate only once every training had finished, leaving a core idle for the length of the
//! slowest one). The offline decision accuracy (under a minute) and the tables are computed in
//! this process from the runs' checkpoints.
//!
//! With `--obs image` the end-to-end baseline (`h16-e2e`: the h16 PTP policy with its encoder in
//! the loop, `train policy --end-to-end`) gets the wall time that the cached pipeline took for
//! the same policy — stage 1 + the training store's cache + h16 PTP's stage 2 — which is the
//! paper's comparison of the two at equal cost. A 10-step probe measures its speed so that its
//! step count (and so its learning-rate schedule) fits that budget, and `--time-limit` stops it
//! there regardless; it trains alone on every core, as the cached pipeline had the machine for
//! that time. It acts and is measured through its own encoder (the EMA export beside its
//! checkpoint), not through a cache.
//!
//! Seeds are disjoint by construction: the training demonstrations are collection seeds
//! `0..episodes`, the held-out demonstrations of the offline measure `100000..`, the closed-loop
//! episodes `200000..`; nothing is tuned on either of the latter.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use ptpdata_cache_store::{cached_sampler, Access, CacheEntry};
use ptpdata_experiment::runner::write_json;
use ptpdata_experiment::{paired_comparisons, results_md, Job, Runner};
use ptpdata_sampler::{Batch, Selection};
use ptpdata_schemas::Store;
use ptpdata_sim::decision::{self, DecisionSpec};
use ptpdata_sim::eval::wilson;
use ptpdata_trainer::diffusion::SamplerKind;
use ptpdata_trainer::policy::Policy;
use serde::Serialize;
use serde_json::{json, Value};

use crate::util::print_json;

/// Seed of the held-out demonstrations (offline decision accuracy).
const TEST_SEED: u64 = 100_000;
/// Seed of the closed-loop episodes.
const EVAL_SEED: u64 = 200_000;
/// The end-to-end baseline's variant name (`--obs image`).
const E2E: &str = "h16-e2e";
/// Steps of the probe run that measures the end-to-end policy's speed.
const E2E_PROBE_STEPS: u64 = 10;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The task: square-long or aloha-return.
    #[arg(value_parser = ["square-long", "aloha-return"])]
    pub task: String,
    /// What the policies observe: lowdim (the identity cache of the robot's own state — no object
    /// pose, so only history can tell the target), lowdim-object (the same plus the object's pose,
    /// `observation.object`: the policy can see where the nut or cube is, as a camera would, but
    /// not where it started once it has been carried — closed loop can then succeed), or image
    /// (stage-1 encoder + its cache).
    #[arg(long, default_value = "lowdim", value_parser = ["lowdim", "lowdim-object", "image"])]
    pub obs: String,
    /// square-long: also observe the action executed before each frame (`observation.past_act`,
    /// ldp's `past_act`) in the low-dim observation.
    #[arg(long)]
    pub past_act: bool,
    /// Experiment directory (stores, runs, evaluations, results.{json,md,png}).
    #[arg(long)]
    pub out: PathBuf,
    /// The same comparison sized to finish in under half an hour on a 2-core machine: 8000 steps
    /// at dropout 0.1 instead of 40000 at 0.3 (with --obs image 4000 at 0.3, which with stage 1,
    /// the caches and the end-to-end baseline takes ~40 min) and 10 closed-loop episodes per
    /// variant instead of 50, with the full run's 50 held-out demonstrations (the offline measure
    /// is cheap, and 20 left its intervals overlapping) — the smoke test of the pipeline and the
    /// decision signal; steps and dropout chosen on held-out seeds 300000.. (docs/results.md).
    /// Both use a 2 x 64 decoder at
    /// lr 1e-3 (chosen on held-out seeds, docs/results.md) and DDIM 10 with 4 actions per plan,
    /// so that the full run fits in a 3-hour session here (the machine's state does not outlive
    /// one); 4 x 128 at the paper's lr 1e-4 is `--layers 4 --width 128 --lr 1e-4`.
    #[arg(long)]
    pub quick: bool,
    /// Use this store instead of collecting one (its task must be TASK).
    #[arg(long)]
    pub store: Option<PathBuf>,
    /// Steps run side by side (each with one libtorch thread).
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// Training seed (initialisation, windows, noise, dropout) of every variant.
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Optimisation steps per variant (default: 8000 quick — 4000 with --obs image — and 40000
    /// full: ~23, ~11 and ~115 epochs of 100 square-long demonstrations).
    #[arg(long)]
    pub steps: Option<u64>,
    /// Closed-loop episodes per evaluation (default: 10 quick, 50 full).
    #[arg(long)]
    pub eval_episodes: Option<usize>,
    /// DDIM denoising steps per plan in the closed-loop evaluations (default 10).
    #[arg(long)]
    pub denoise_steps: Option<usize>,
    /// Actions executed per plan before the policy plans again (default 4).
    #[arg(long)]
    pub action_steps: Option<usize>,
    /// History stride of the h16 variants (default: 8 for square-long; for aloha-return the
    /// smallest stride whose 16-state history finds the target ≥ 90 % of the time in the
    /// collection's memory statistic, else 4).
    #[arg(long)]
    pub subsample: Option<usize>,
    /// Training demonstrations to collect (default 100, as the paper's datasets).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Held-out demonstrations for the offline measure (default 50; 20 for --obs image --quick,
    /// whose held-out demonstrations are rendered and embedded twice).
    #[arg(long)]
    pub test_episodes: Option<usize>,
    /// Decoder layers (default 2).
    #[arg(long)]
    pub layers: Option<usize>,
    /// Decoder width (default 64).
    #[arg(long)]
    pub width: Option<usize>,
    /// Stage-1 steps of `--obs image` (default: 500 quick, 5000 full).
    #[arg(long)]
    pub stage1_steps: Option<u64>,
    /// Attention / residual dropout of every variant (default 0.3, the paper's; 0.1 for a
    /// low-dim --quick run, whose 23 epochs it fits better: chosen on held-out seeds 300000..).
    #[arg(long)]
    pub dropout: Option<f64>,
    /// Peak learning rate of every variant (default 1e-3, chosen on held-out seeds 300000..,
    /// see docs/results.md; the paper's is 1e-4, for a larger decoder and more epochs).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Observation normalisation of every variant, passed to `train decoder --obs-norm` (auto:
    /// max-abs for the low-dim caches, as Diffusion Policy's low-dim workspaces; hybrid: range
    /// for positions, quaternions unchanged; minmax: every dimension by its own range; none).
    #[arg(long, default_value = "auto", value_parser = clap::builder::PossibleValuesParser::new(super::train::OBS_NORMS))]
    pub obs_norm: String,
    /// Leave out h16 PTP's verified closed-loop rows (8 samples per plan, keeping the one whose
    /// predicted past best matches the executed actions): a diagnostic run's closed loop in
    /// about half the time.
    #[arg(long)]
    pub no_verify: bool,
    /// Seed of the held-out demonstrations (default 100000). Choose settings on another range
    /// (say 300000) and report on the default one, so that nothing is tuned on what is reported.
    #[arg(long, default_value_t = TEST_SEED)]
    pub held_out_seed: u64,
    /// Only some variants (comma-separated: h2, h16-noptp, h16-ptp, and with --obs image
    /// h16-e2e — the end-to-end baseline, trained after the others for the wall time that stage
    /// 1, the cache and h16-ptp's stage 2 took; it is run by default with --obs image).
    #[arg(long, value_delimiter = ',')]
    pub variants: Option<Vec<String>>,
    /// Skip the closed-loop evaluations (the offline measure and the tables only).
    #[arg(long)]
    pub offline_only: bool,
    /// Print results.json on stdout.
    #[arg(long)]
    pub json: bool,
}

/// The experiment's size.
#[derive(Clone, Debug, Serialize)]
struct Plan {
    task: String,
    obs: String,
    quick: bool,
    episodes: usize,
    test_episodes: usize,
    steps: u64,
    batch: usize,
    layers: usize,
    width: usize,
    stage1_steps: u64,
    backbone: String,
    eval_episodes: usize,
    eval_sampler: String,
    denoise_steps: usize,
    action_steps: usize,
    offline_draws: usize,
    jobs: usize,
    seed: u64,
    lr: f64,
    dropout: f64,
    obs_norm: String,
    verified_rows: bool,
    past_act: bool,
    held_out_seed: u64,
}

/// One trained variant.
#[derive(Clone, Debug, Serialize)]
struct Variant {
    name: &'static str,
    label: &'static str,
    n_obs: usize,
    horizon: usize,
    subsample: usize,
    ptp: &'static str,
}

/// A policy to evaluate: a variant's final or kept checkpoint.
#[derive(Clone, Debug)]
struct Checkpoint {
    name: String,
    variant: &'static str,
    dir: PathBuf,
    steps: u64,
}

/// Each variant's final checkpoint and, when h16 PTP is trained, its checkpoint at a quarter of
/// the steps: what both the schedule and the results list, in that order.
fn final_and_quarter_checkpoints(variants: &[Variant], dir: &Path, steps: u64) -> Vec<Checkpoint> {
    let mut out: Vec<Checkpoint> = variants
        .iter()
        .map(|v| Checkpoint {
            name: v.name.to_string(),
            variant: v.name,
            dir: dir.join("runs").join(v.name).join("checkpoint"),
            steps,
        })
        .collect();
    if variants.iter().any(|v| v.name == "h16-ptp") {
        out.push(Checkpoint {
            name: format!("h16-ptp{QUARTER}"),
            variant: "h16-ptp",
            dir: dir.join(format!("runs/h16-ptp/checkpoint-{}", steps / 4)),
            steps: steps / 4,
        });
    }
    out
}

impl Plan {
    /// The optimiser and model options every trained variant shares.
    fn recipe_args(&self) -> Vec<String> {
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

impl Args {
    fn plan(&self) -> Plan {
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

    pub fn run(&self) -> anyhow::Result<i32> {
        let plan = self.plan();
        // refuse bad arguments before anything is collected or written
        for o in self.variants.iter().flatten() {
            if o == E2E {
                if self.obs != "image" {
                    bail!("--variants: {E2E} (the end-to-end baseline) needs --obs image");
                }
                if !self.variants.iter().flatten().any(|v| v == "h16-ptp") {
                    bail!("--variants: {E2E} gets the wall time of stage 1 + cache + h16-ptp's training, so it needs h16-ptp too");
                }
            } else if !variants(1).iter().any(|v| v.name == o) {
                bail!("--variants: unknown variant {o:?}; expected h2, h16-noptp, h16-ptp or (with --obs image) {E2E}");
            }
        }
        if self.past_act && (self.task != "square-long" || self.obs == "image") {
            bail!("--past-act: only square-long's low-dim observations (--obs lowdim or lowdim-object) have observation.past_act");
        }
        if let Some(st) = &self.store {
            let s = check_task(st, &self.task)?;
            if self.past_act && s.feature(ptpdata_sim::PAST_ACT_KEY).is_none() {
                bail!(
                    "--store {}: --past-act needs the feature {}, which this store lacks (collected before it was recorded); collect it again with `ptpdata collect {}`",
                    st.display(),
                    ptpdata_sim::PAST_ACT_KEY,
                    self.task
                );
            }
        }
        let dir = &self.out;
        std::fs::create_dir_all(dir.join("done"))
            .with_context(|| format!("cannot create {}", dir.display()))?;
        std::fs::create_dir_all(dir.join("logs"))?;
        let exe = std::env::current_exe().context("cannot find the ptpdata binary")?;
        let runner = Runner {
            exe,
            dir: dir.clone(),
            jobs: plan.jobs,
        };
        write_json(&dir.join("plan.json"), &plan)?;
        let t0 = std::time::Instant::now();

        // 1. the demonstrations: training (or --store) and held-out
        let store = match &self.store {
            Some(s) => s.clone(),
            None => dir.join("store"),
        };
        let test_store = dir.join("test-store");
        let mut collect = Vec::new();
        if self.store.is_none() {
            collect.push(self.collect_job("collect", &store, plan.episodes, 0));
        }
        collect.push(self.collect_job(
            "collect-test",
            &test_store,
            plan.test_episodes,
            plan.held_out_seed,
        ));
        // collection uses every core itself: one at a time
        runner.run_all(collect, 1)?;
        let s = check_task(&store, &self.task)?;
        let stride = self.stride(&runner)?;

        // 2. the embeddings
        let lowdim = self.lowdim_keys();
        if self.obs == "lowdim-object" {
            for st in [&store, &test_store] {
                if Store::open(st)?.feature(ptpdata_sim::OBJECT_KEY).is_none() {
                    bail!(
                        "{}: no {} column (the object's pose; stores collected before it was recorded lack it); collect the task again, or use --obs lowdim",
                        st.display(),
                        ptpdata_sim::OBJECT_KEY
                    );
                }
            }
        }
        let (key, test_key) = if self.obs != "image" {
            let enc = vec![
                "cache".into(),
                "--encoder".into(),
                "identity".into(),
                "--lowdim-keys".into(),
                lowdim.join(","),
                "--json".into(),
            ];
            let mut a = enc.clone();
            a.push(path(&store));
            let mut b = enc;
            b.push(path(&test_store));
            runner.run_all(
                vec![
                    Job::new("cache", a).after(&["collect"]),
                    Job::new("cache-test", b).after(&["collect-test"]),
                ],
                1,
            )?;
            (runner.key("cache")?, runner.key("cache-test")?)
        } else {
            let stage1 = dir.join("runs/stage1");
            runner.run_all(
                vec![Job::new(
                    "stage1",
                    strs(&[
                        "train",
                        "encoder",
                        &path(&store),
                        "--out",
                        &path(&stage1),
                        "--n-obs",
                        "2",
                        "--horizon",
                        "16",
                        "--steps",
                        &plan.stage1_steps.to_string(),
                        "--backbone",
                        &plan.backbone,
                        "--seed",
                        &plan.seed.to_string(),
                        "--threads",
                        &plan.jobs.to_string(),
                        "--resume",
                        "--json",
                        "--quiet",
                    ]),
                )
                .after(&["collect"])
                .output(stage1.clone())],
                1,
            )?;
            let enc =
                |st: &Path| strs(&["cache", "--encoder", &path(&stage1), &path(st), "--json"]);
            runner.run_all(
                vec![
                    Job::new("cache", enc(&store)).after(&["collect", "stage1"]),
                    Job::new("cache-test", enc(&test_store)).after(&["collect-test", "stage1"]),
                ],
                1,
            )?;
            (runner.key("cache")?, runner.key("cache-test")?)
        };

        // 3. the variants, on the same cache and seed
        let mut variants = variants(stride);
        if let Some(only) = &self.variants {
            variants.retain(|v| only.iter().any(|o| o == v.name));
        }
        let mut train = Vec::new();
        for v in &variants {
            let run = dir.join("runs").join(v.name);
            let a = decoder_train_args(&plan, v, &store, &key, &run);
            train.push(
                Job::new(format!("train-{}", v.name), a)
                    .after(&["cache"])
                    .output(run),
            );
        }
        // 3 + 4b. the trainings and the closed-loop evaluations of their checkpoints in one
        // schedule: each evaluation starts when its training has finished, while the others
        // still train (the offline measure, in this process and under a minute, follows)
        let run_ptp = dir.join("runs/h16-ptp");
        let mut planned = final_and_quarter_checkpoints(&variants, dir, plan.steps);
        if variants.iter().any(|v| v.name == "h16-ptp") {
            planned.push(Checkpoint {
                name: format!("h16-ptp{BEST}"),
                variant: "h16-ptp",
                dir: run_ptp.join(format!("{}-best", ptpdata_trainer::train::CHECKPOINT_DIR)),
                steps: 0,
            });
        }
        let mut schedule = train;
        if !self.offline_only {
            let best = format!("eval-h16-ptp{BEST}-");
            for j in self.eval_jobs(&plan, &planned, &store) {
                if j.name.starts_with(&best) {
                    // evaluated only when the lowest validation loss was not at the last step
                    let (run, steps) = (run_ptp.clone(), plan.steps);
                    schedule.push(j.when(move || {
                        best_checkpoint_of(&run, steps).is_ok_and(|(c, _)| c.is_some())
                    }));
                } else {
                    schedule.push(j);
                }
            }
        }
        runner.run_all(schedule, plan.jobs)?;
        let mut checkpoints = final_and_quarter_checkpoints(&variants, dir, plan.steps);
        let mut best_checkpoint = Value::Null;
        if variants.iter().any(|v| v.name == "h16-ptp") {
            let (c, note) = best_checkpoint_of(&dir.join("runs/h16-ptp"), plan.steps)?;
            best_checkpoint = note;
            checkpoints.extend(c);
        }

        // 4a. offline, on the held-out demonstrations (in this process, before the long evals)
        ptpdata_trainer::tch::set_num_threads(plan.jobs as i32);
        let off = Offline::new(&self.task, &store, &test_store, &lowdim)?;
        let mut offline = BTreeMap::new();
        for c in &checkpoints {
            let r = self.offline(&runner, &off, c, &test_key, Some(&key), &plan)?;
            offline.insert(c.name.clone(), r);
        }
        // 3b. the end-to-end baseline (--obs image): alone, on the cores the cached pipeline had,
        // for the wall time it took
        let e2e = self.obs == "image"
            && variants.iter().any(|v| v.name == "h16-ptp")
            && self
                .variants
                .as_ref()
                .is_none_or(|o| o.iter().any(|v| v == E2E));
        let mut end_to_end = Value::Null;
        if e2e {
            let (job, info) = self.end_to_end_job(&plan, &runner, &store, stride)?;
            end_to_end = info;
            runner.run_all(vec![job], 1)?;
            let run = dir.join("runs").join(E2E);
            let report = &runner.done(&format!("train-{E2E}"))?["report"];
            let c = Checkpoint {
                name: E2E.into(),
                variant: E2E,
                dir: run.join("checkpoint"),
                steps: report["step"].as_u64().unwrap_or(0),
            };
            end_to_end["steps"] = report["step"].clone();
            end_to_end["train_seconds"] = report["train_seconds"].clone();
            end_to_end["stopped_by_time_limit"] = report["stopped_by_time_limit"].clone();
            // its own embeddings of the held-out demonstrations, for the offline measure
            runner.run_all(
                vec![Job::new(
                    format!("cache-test-{E2E}"),
                    strs(&[
                        "cache",
                        "--encoder",
                        &path(&c.dir.join("encoder_ema.pt")),
                        &path(&test_store),
                        "--json",
                    ]),
                )
                .after(&["collect-test".to_string(), format!("train-{E2E}")])],
                1,
            )?;
            let k = runner.key(&format!("cache-test-{E2E}"))?;
            let r = self.offline(&runner, &off, &c, &k, None, &plan)?;
            offline.insert(c.name.clone(), r);
            variants.push(Variant {
                name: E2E,
                label: "h16, PTP, end to end (same wall time)",
                n_obs: 16,
                horizon: 32,
                subsample: stride,
                ptp: "full",
            });
            checkpoints.push(c);
        } else if self.obs == "image" {
            end_to_end =
                json!("not run: --variants left it (or h16-ptp, whose wall time it gets) out");
        }

        // 4b. closed loop, on seeds neither training nor the offline measure saw: the cached
        // variants' ran with their trainings above; the end-to-end baseline's now
        if !self.offline_only {
            let late: Vec<Checkpoint> = checkpoints
                .iter()
                .filter(|c| c.variant == E2E)
                .map(|c| Checkpoint {
                    name: c.name.clone(),
                    variant: c.variant,
                    dir: c.dir.clone(),
                    steps: c.steps,
                })
                .collect();
            runner.run_all(self.eval_jobs(&plan, &late, &store), plan.jobs)?;
        }

        // 5. results
        let results = self.results(
            &plan,
            &runner,
            &variants,
            &checkpoints,
            &offline,
            &off,
            &s,
            end_to_end,
            best_checkpoint,
        )?;
        write_json(&dir.join("results.json"), &results)?;
        std::fs::write(dir.join("results.md"), results_md(&results))?;
        crate::plot::results_plot(&results, &dir.join("results.png"))?;
        if self.json {
            print_json(&results)?;
        } else {
            println!(
                "experiment {} ({}{}) in {:.0} s: {}",
                self.task,
                self.obs,
                if self.quick { ", quick" } else { "" },
                t0.elapsed().as_secs_f64(),
                dir.join("results.md").display()
            );
            print!("{}", results_md(&results));
        }
        Ok(0)
    }

    /// The offline measure of `c` (kept in `done/offline-NAME.json`; a rerun reads it back
    /// unless the policy or the held-out embeddings were made again since).
    fn offline(
        &self,
        runner: &Runner,
        off: &Offline,
        c: &Checkpoint,
        test_key: &str,
        train_key: Option<&str>,
        plan: &Plan,
    ) -> anyhow::Result<Value> {
        let name = format!("offline-{}", c.name);
        let mut after = vec![format!("train-{}", c.variant)];
        after.push(if c.variant == E2E {
            format!("cache-test-{E2E}")
        } else {
            "cache-test".into()
        });
        if runner.is_done(&Job::new(name.as_str(), Vec::new()).after(&after))? {
            let mut r = runner.done(&name)?;
            if let Some(o) = r.as_object_mut() {
                o.remove("inputs");
            }
            return Ok(r);
        }
        eprintln!("experiment: offline decision accuracy of {} …", c.name);
        let r =
            serde_json::to_value(off.measure(&c.dir, test_key, train_key, plan.offline_draws)?)?;
        let mut rec = r.clone();
        rec["inputs"] = runner.inputs(&after)?;
        write_json(&runner.marker(&name), &rec)?;
        Ok(r)
    }

    /// The closed-loop evaluations of `checkpoints`: one sample per plan, and for the h16 PTP
    /// run's checkpoints also 8 (self-verification).
    fn eval_jobs(&self, plan: &Plan, checkpoints: &[Checkpoint], store: &Path) -> Vec<Job> {
        let mut evals = Vec::new();
        for c in checkpoints {
            let samples: &[usize] = if c.variant == "h16-ptp" && plan.verified_rows {
                &[1, 8]
            } else {
                &[1]
            };
            for &n in samples {
                let out = self.out.join("eval").join(format!("{}-s{n}", c.name));
                evals.push(
                    Job::new(
                        format!("eval-{}-s{n}", c.name),
                        strs(&[
                            "eval",
                            "--task",
                            &self.task,
                            "--policy",
                            &path(&c.dir),
                            "--store",
                            &path(store),
                            "--episodes",
                            &plan.eval_episodes.to_string(),
                            "--seed",
                            &EVAL_SEED.to_string(),
                            "--samples",
                            &n.to_string(),
                            "--sampler",
                            &plan.eval_sampler,
                            "--denoise-steps",
                            &plan.denoise_steps.to_string(),
                            "--action-steps",
                            &plan.action_steps.to_string(),
                            "--threads",
                            "1",
                            "--out",
                            &path(&out),
                            "--json",
                        ]),
                    )
                    .after(&[format!("train-{}", c.variant)])
                    .output(out),
                );
            }
        }
        evals
    }

    /// The end-to-end h16 PTP policy's training (the baseline caching replaces), given the wall
    /// time that stage 1, the cache of the training store and h16 PTP's stage 2 took. It runs
    /// alone with `--jobs` threads, as the cached pipeline had the whole machine for that time
    /// (stage 1 and the cache on every core, stage 2 one core per variant side by side). A short
    /// probe run measures its speed the same way, so that its step count — and with it the
    /// learning-rate schedule — fits that budget; `--time-limit` stops it there regardless.
    fn end_to_end_job(
        &self,
        plan: &Plan,
        runner: &Runner,
        store: &Path,
        stride: usize,
    ) -> anyhow::Result<(Job, Value)> {
        let secs = |name: &str| -> anyhow::Result<f64> {
            let d = runner.done(name)?;
            // a training resumed over several processes: its summed training time
            Ok(d["report"]["train_seconds"]
                .as_f64()
                .or_else(|| d["seconds"].as_f64())
                .unwrap_or(0.0))
        };
        let (s1, c1, s2) = (secs("stage1")?, secs("cache")?, secs("train-h16-ptp")?);
        let budget = s1 + c1 + s2;
        let runs = self.out.join("runs");
        let args = |out: &Path, steps: u64| {
            let mut a = strs(&[
                "train",
                "policy",
                &path(store),
                "--end-to-end",
                "--out",
                &path(out),
                "--n-obs",
                "16",
                "--horizon",
                "32",
                "--subsample",
                &stride.to_string(),
                "--ptp",
                "full",
                "--backbone",
                &plan.backbone,
                "--steps",
                &steps.to_string(),
                "--ckpt-every",
                &(steps / 10).max(10).to_string(),
                "--threads",
                &plan.jobs.to_string(),
                "--resume",
                "--json",
                "--quiet",
            ]);
            a.extend(plan.recipe_args());
            a
        };
        let probe = runs.join(format!("{E2E}-probe"));
        runner.run_all(
            vec![
                Job::new(format!("probe-{E2E}"), args(&probe, E2E_PROBE_STEPS))
                    .after(&["collect"])
                    .output(probe.clone()),
            ],
            1,
        )?;
        let metrics = probe.join(ptpdata_trainer::train::METRICS);
        let rate = std::fs::read_to_string(&metrics)
            .ok()
            .and_then(|t| {
                t.lines()
                    .last()
                    .and_then(|l| l.split(',').nth(5).and_then(|v| v.parse::<f64>().ok()))
            })
            .filter(|r| *r > 0.0)
            .with_context(|| format!("{}: no step rate in its last row", metrics.display()))?;
        let steps = ((budget * rate).floor() as u64).max(1);
        let mut a = args(&runs.join(E2E), steps);
        // its validation loss about 20 times over the run, for the loss-against-time plot
        a.extend(strs(&[
            "--time-limit",
            &format!("{budget:.1}"),
            "--val-every",
            &(steps / 20).max(1).to_string(),
        ]));
        let info = json!({
            "budget_seconds": budget,
            "stage1_seconds": s1,
            "cache_seconds": c1,
            "stage2_seconds": s2,
            "probe_steps_per_s": rate,
            "planned_steps": steps,
        });
        // redone (from scratch) when its budget's parts or its speed were measured again
        let job = Job::new(format!("train-{E2E}"), a)
            .after(&[
                "stage1".to_string(),
                "cache".into(),
                "train-h16-ptp".into(),
                format!("probe-{E2E}"),
            ])
            .output(runs.join(E2E));
        Ok((job, info))
    }

    fn collect_job(&self, name: &str, out: &Path, episodes: usize, seed: u64) -> Job {
        Job::new(
            name,
            strs(&[
                "collect",
                &self.task,
                "--episodes",
                &episodes.to_string(),
                "--out",
                &path(out),
                "--seed",
                &seed.to_string(),
                "--workers",
                &self.jobs.max(1).to_string(),
                "--overwrite",
                "--json",
                "--quiet",
            ]),
        )
    }

    /// The robot's own state, and with `--obs lowdim-object` the object's pose after it.
    fn lowdim_keys(&self) -> Vec<String> {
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

    fn stride(&self, runner: &Runner) -> anyhow::Result<usize> {
        if let Some(s) = self.subsample {
            return Ok(s.max(1));
        }
        if self.task == "square-long" {
            return Ok(8);
        }
        let Ok(rep) = runner.done("collect") else {
            return Ok(4);
        };
        let history = rep["report"]["memory"]["history"]
            .as_array()
            .cloned()
            .unwrap_or_default();
        Ok(history
            .iter()
            .filter(|h| h["nn_accuracy"].as_f64().unwrap_or(0.0) >= 0.9)
            .filter_map(|h| h["stride"].as_u64())
            .min()
            .unwrap_or(4) as usize)
    }

    #[allow(clippy::too_many_arguments)]
    fn results(
        &self,
        plan: &Plan,
        runner: &Runner,
        variants: &[Variant],
        checkpoints: &[Checkpoint],
        offline: &BTreeMap<String, Value>,
        off: &Offline,
        store: &Store,
        end_to_end: Value,
        best_checkpoint: Value,
    ) -> anyhow::Result<Value> {
        let train_frames = store.manifest().num_frames as f64 * 0.9;
        // the wall time before a cached image variant's first step: stage 1 and the cache
        let offset = if self.obs == "image" {
            ["stage1", "cache"]
                .iter()
                .filter_map(|n| runner.done(n).ok()?["seconds"].as_f64())
                .sum::<f64>()
        } else {
            0.0
        };
        let mut rows = Vec::new();
        for c in checkpoints {
            let v = variants
                .iter()
                .find(|v| v.name == c.variant)
                .expect("a variant");
            let train = runner.done(&format!("train-{}", v.name))?;
            let mut evals = serde_json::Map::new();
            for n in [1usize, 8] {
                if let Ok(e) = runner.done(&format!("eval-{}-s{n}", c.name)) {
                    let r = &e["report"];
                    evals.insert(
                        format!("samples_{n}"),
                        json!({
                            "success": r["success_rate"],
                            "ci95": r["ci95"],
                            "episodes": r["episodes"],
                            "successes": r["successes"],
                            "outcomes": r["outcomes"],
                            "seconds": e["seconds"],
                            "episodes_jsonl": path(&self.out.join("eval").join(format!("{}-s{n}", c.name)).join("episodes.jsonl")),
                        }),
                    );
                }
            }
            let cfg: Value = serde_json::from_slice(
                &std::fs::read(c.dir.join("config.json"))
                    .with_context(|| format!("{}: no config.json", c.dir.display()))?,
            )?;
            rows.push(json!({
                "name": c.name,
                "label": c.label(v),
                "n_obs": v.n_obs,
                "horizon": v.horizon,
                "subsample": v.subsample,
                "ptp": v.ptp,
                "steps": c.steps,
                "epochs": c.steps as f64 * plan.batch as f64 / train_frames,
                "train_seconds": train["seconds"],
                "time_offset_seconds": if v.name == E2E { 0.0 } else { offset },
                "train_resumed_from": train["report"]["resumed_from"],
                "peak_rss_mib": train["peak_rss_mib"],
                // the run's last validation loss: not a kept checkpoint's (its held-out losses
                // are in `offline`)
                "final_val_loss": if c.kept() { Value::Null } else { train["report"]["last_val_loss"].clone() },
                "checkpoint": path(&c.dir),
                "recipe": cfg["recipe"],
                "offline": offline.get(&c.name),
                "closed_loop": evals,
            }));
        }
        let paired = paired_comparisons(&rows)?;
        Ok(json!({
            "task": self.task,
            "obs": self.obs,
            "plan": plan,
            "seeds": {
                "training_demonstrations": format!("0..{}", plan.episodes),
                "held_out_demonstrations": format!("{}..{}", plan.held_out_seed, plan.held_out_seed + plan.test_episodes as u64),
                "closed_loop": format!("{EVAL_SEED}..{}", EVAL_SEED + plan.eval_episodes as u64),
                "training": plan.seed,
            },
            "decision": {
                "spec": off.spec,
                "demonstration_ceiling": off.ceiling,
                "memory_nn_at_decision": off.memory_nn,
                "memory_chance": off.chance,
                "held_out_episodes_with_a_decision": off.points.len(),
                "held_out_episodes": off.test_episodes,
            },
            "collection": runner.done("collect").ok().map(|d| d["report"].clone()),
            "end_to_end": end_to_end,
            "best_checkpoint": best_checkpoint,
            "variants": rows,
            "paired": paired,
        }))
    }
}

impl Checkpoint {
    /// A copy the run kept on the way (¼ of the steps, lowest validation loss), not its end.
    fn kept(&self) -> bool {
        self.name.ends_with(QUARTER) || self.name.ends_with(BEST)
    }

    fn label(&self, v: &Variant) -> String {
        if self.name.ends_with(QUARTER) {
            "h16 PTP, ¼ of the steps".into()
        } else if self.name.ends_with(BEST) {
            format!("h16 PTP, best validation (step {})", self.steps)
        } else {
            v.label.into()
        }
    }
}

/// Suffix of the checkpoint kept at ¼ of the steps.
const QUARTER: &str = "-quarter";
/// Suffix of the checkpoint kept at the lowest validation loss.
const BEST: &str = "-best";

/// The h16 PTP run's best-validation checkpoint (`train --keep-best`) as a policy to evaluate,
/// unless it is the final one (nothing new to measure) or the run was trained without it; the
/// second value says which, for `results.json`.
fn best_checkpoint_of(run: &Path, steps: u64) -> anyhow::Result<(Option<Checkpoint>, Value)> {
    let best = run.join(format!("{}-best", ptpdata_trainer::train::CHECKPOINT_DIR));
    let info = run
        .join(ptpdata_trainer::train::CHECKPOINT_DIR)
        .join("train.json");
    let j: Value = serde_json::from_slice(
        &std::fs::read(&info).with_context(|| format!("cannot read {}", info.display()))?,
    )
    .with_context(|| format!("{}: not JSON", info.display()))?;
    let (loss, step) = match (j["best_val"][0].as_f64(), j["best_val"][1].as_u64()) {
        (Some(l), Some(s)) if best.join("config.json").is_file() => (l, s),
        _ => {
            let why = format!(
                "not kept: {} was trained without --keep-best (or without validation); remove it and done/train-h16-ptp.json to train it again with it",
                run.display()
            );
            eprintln!("experiment: {why}");
            return Ok((None, json!({ "evaluated": false, "note": why })));
        }
    };
    let note =
        json!({ "step": step, "val_loss": loss, "evaluated": step != steps, "dir": path(&best) });
    if step == steps {
        return Ok((None, note));
    }
    Ok((
        Some(Checkpoint {
            name: format!("h16-ptp{BEST}"),
            variant: "h16-ptp",
            dir: best,
            steps: step,
        }),
        note,
    ))
}

/// Opens `store` and checks that it holds `task`'s episodes (its `env.sim.task`).
fn check_task(store: &Path, task: &str) -> anyhow::Result<Store> {
    let s = Store::open(store).with_context(|| format!("--store {}", store.display()))?;
    let sim_task = s.manifest().env["sim"]["task"].as_str().unwrap_or_default();
    if sim_task != task {
        bail!(
            "--store {}: it holds {:?} episodes (manifest env.sim.task), not {task}; collect them with `ptpdata collect {task}`",
            store.display(),
            if sim_task.is_empty() { "non-simulated" } else { sim_task },
        );
    }
    Ok(s)
}

/// The paper's comparison at history stride `stride`.
fn variants(stride: usize) -> Vec<Variant> {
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

/// `ptpdata train decoder` for variant `v` on cache `key` of `store`, writing `run`: the plan's
/// recipe and observation normaliser; h16 PTP also keeps its checkpoint at a quarter of the
/// steps and the one at its lowest validation loss.
fn decoder_train_args(
    plan: &Plan,
    v: &Variant,
    store: &Path,
    key: &str,
    run: &Path,
) -> Vec<String> {
    let mut a = strs(&[
        "train",
        "decoder",
        &path(store),
        "--cache",
        key,
        "--out",
        &path(run),
        "--n-obs",
        &v.n_obs.to_string(),
        "--horizon",
        &v.horizon.to_string(),
        "--subsample",
        &v.subsample.to_string(),
        "--ptp",
        v.ptp,
        "--steps",
        &plan.steps.to_string(),
        "--ckpt-every",
        &(plan.steps / 10).max(100).to_string(),
        "--threads",
        "1",
        "--resume",
        "--json",
        "--quiet",
    ]);
    a.extend(plan.recipe_args());
    a.extend(strs(&["--obs-norm", &plan.obs_norm]));
    if v.name == "h16-ptp" {
        a.push("--keep-checkpoint-at".into());
        a.push((plan.steps / 4).to_string());
        // the checkpoint at its lowest validation loss (the collection's --val-ratio
        // episodes, never the evaluation seeds): PTP's eval-mode loss can turn up long
        // before the last step (aloha-return with the cube's pose, docs/results.md), and
        // this is the row that shows what stopping there would give
        a.push("--keep-best".into());
    }
    a
}

fn strs(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

fn path(p: &Path) -> String {
    p.display().to_string()
}

/// A decision point of a held-out demonstration.
#[derive(Clone, Debug, Serialize)]
struct Point {
    episode: u64,
    t: usize,
    target: usize,
    demo_choice: usize,
}

/// What the offline measure needs, computed once.
struct Offline {
    spec: DecisionSpec,
    sigs: [Vec<f64>; 2],
    store: Store,
    test: Store,
    points: Vec<Point>,
    ceiling: f64,
    memory_nn: f64,
    chance: f64,
    test_episodes: usize,
}

/// The offline measure of one policy.
#[derive(Debug, Serialize)]
struct OfflineReport {
    /// Fraction of (episode, draw) whose predicted future heads for the demonstration's target.
    decision_accuracy: f64,
    /// Episodes whose draws mostly head for the target, and their Wilson 95 % interval.
    episodes_correct: usize,
    episodes: usize,
    episode_accuracy: f64,
    ci95: (f64, f64),
    draws: usize,
    /// Denoising loss of the past tokens (before the current action) and of the current +
    /// future ones, on held-out windows and on training-store windows.
    /// (The training-store losses are not measured for the end-to-end policy: they would need
    /// its encoder run over the whole training store.)
    val_loss_past: Option<f64>,
    val_loss_future: f64,
    train_loss_past: Option<f64>,
    train_loss_future: Option<f64>,
    per_episode: Vec<Value>,
}

/// Per episode its actions (`[steps][action_dim]`), and per episode its target mode.
type Demonstrations = (Vec<Vec<Vec<f32>>>, Vec<usize>);

fn actions_and_modes(task: &str, s: &Store) -> anyhow::Result<Demonstrations> {
    let (ai, f) = s
        .feature("action")
        .context("the store has no feature \"action\"")?;
    let dim = f.elements();
    let mut eps = Vec::new();
    let mut modes = Vec::new();
    for (k, e) in s.episodes().iter().enumerate() {
        let mut v = Vec::new();
        s.read_episode_values(k, &[ai])?[0].extend_f32(&mut v);
        eps.push(v.chunks(dim).map(|c| c.to_vec()).collect());
        let m: Value = serde_json::from_str(&e.metadata).unwrap_or(Value::Null);
        let mode = if task == "square-long" {
            m["target_peg"]
                .as_str()
                .and_then(|p| ptpdata_sim::square::PEG_NAMES.iter().position(|n| *n == p))
        } else {
            m["target"][1].as_f64().map(|y| usize::from(y > 0.5))
        };
        modes.push(mode.with_context(|| format!("episode {k}: its metadata names no target"))?);
    }
    Ok((eps, modes))
}

fn states_at(s: &Store, keys: &[String], at: &[(usize, usize)]) -> anyhow::Result<Vec<Vec<f32>>> {
    let idx: Vec<(usize, usize)> = keys
        .iter()
        .map(|k| {
            s.feature(k)
                .map(|(i, f)| (i, f.elements()))
                .with_context(|| format!("no feature {k:?}"))
        })
        .collect::<anyhow::Result<_>>()?;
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
    fn new(task: &str, store: &Path, test: &Path, lowdim: &[String]) -> anyhow::Result<Offline> {
        let spec = DecisionSpec::for_task(task);
        let store = Store::open(store)?;
        let test = Store::open(test)?;
        let (train_eps, train_modes) = actions_and_modes(task, &store)?;
        let sigs = decision::signatures(&spec, &train_eps, &train_modes)
            .context("the training demonstrations do not have both targets")?;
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
        Ok(Offline {
            spec,
            sigs,
            store,
            test,
            points,
            ceiling,
            memory_nn,
            chance,
            test_episodes: test_eps.len(),
        })
    }

    fn measure(
        &self,
        ckpt: &Path,
        test_key: &str,
        train_key: Option<&str>,
        draws: usize,
    ) -> anyhow::Result<OfflineReport> {
        let policy = Policy::load(ckpt, ptpdata_trainer::tch::Device::Cpu)
            .with_context(|| format!("cannot load {}", ckpt.display()))?;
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
            bail!(
                "the policy predicts {} actions ahead, the measure looks {la} ahead",
                d.horizon - now - 1
            );
        }
        let mut b = Batch::default();
        let (mut hits, mut n, mut ep_ok) = (0usize, 0usize, 0usize);
        let mut per_episode = Vec::new();
        for p in &self.points {
            let w = *at
                .get(&(p.episode, p.t as i64))
                .with_context(|| format!("no window at episode {} step {}", p.episode, p.t))?;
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
            per_episode.push(json!({"episode": p.episode, "t": p.t, "target": p.target, "draws_correct": k, "draws": draws}));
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
fn token_losses(
    policy: &Policy,
    s: &ptpdata_sampler::Sampler,
) -> anyhow::Result<(Option<f64>, f64)> {
    let d = &policy.config.decoder;
    let n = s.len().min(1024);
    if n == 0 {
        bail!("no windows to measure the loss on");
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

#[cfg(test)]
mod tests {
    use super::*;

    fn run_with(best_val: Value, best_dir: bool) -> tempfile::TempDir {
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(d.path().join("checkpoint")).unwrap();
        std::fs::write(
            d.path().join("checkpoint/train.json"),
            json!({ "step": 40, "best_val": best_val }).to_string(),
        )
        .unwrap();
        if best_dir {
            std::fs::create_dir_all(d.path().join("checkpoint-best")).unwrap();
            std::fs::write(d.path().join("checkpoint-best/config.json"), "{}").unwrap();
        }
        d
    }

    #[test]
    fn the_best_validation_checkpoint_is_evaluated_only_when_it_is_not_the_last() {
        // lowest validation loss at step 10 of 40: a row of its own
        let d = run_with(json!([0.25, 10]), true);
        let (c, note) = best_checkpoint_of(d.path(), 40).unwrap();
        let c = c.expect("a checkpoint to evaluate");
        assert_eq!(
            (c.name.as_str(), c.variant, c.steps),
            ("h16-ptp-best", "h16-ptp", 10)
        );
        assert_eq!(c.dir, d.path().join("checkpoint-best"));
        assert!(c.kept());
        assert_eq!(
            (note["step"].clone(), note["evaluated"].clone()),
            (json!(10), json!(true))
        );
        // at the last step it is the final checkpoint: nothing new to measure
        let d = run_with(json!([0.25, 40]), true);
        let (c, note) = best_checkpoint_of(d.path(), 40).unwrap();
        assert!(c.is_none());
        assert_eq!(note["evaluated"], false);
        assert_eq!(note["step"], 40);
        // a run trained without --keep-best: said, not guessed
        for (bv, dir) in [(Value::Null, false), (json!([0.25, 10]), false)] {
            let d = run_with(bv, dir);
            let (c, note) = best_checkpoint_of(d.path(), 40).unwrap();
            assert!(c.is_none());
            assert!(
                note["note"].as_str().unwrap().contains("--keep-best"),
                "{note}"
            );
        }
    }

    /// The runner starts a step as soon as its inputs have finished — not when every step of its
    /// phase has — and a step whose input failed does not run.
    /// The experiment's arguments as `ptpdata experiment ARGS…` would give them.
    fn try_parse(args: &[&str]) -> Result<Args, clap::Error> {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            a: Args,
        }
        let mut v = vec!["experiment"];
        v.extend(args);
        <Cli as clap::Parser>::try_parse_from(v).map(|c| c.a)
    }

    fn parse(args: &[&str]) -> Args {
        try_parse(args).unwrap()
    }

    #[test]
    fn the_observation_normaliser_reaches_every_training_and_no_verify_drops_the_verified_rows() {
        let (store, run) = (Path::new("/s"), Path::new("/r"));
        let ptp = variants(4).pop().unwrap();
        let after = |a: &[String], flag: &str| {
            a.iter()
                .position(|x| x == flag)
                .map(|i| a[i + 1].clone())
                .unwrap()
        };
        // the default: auto, which `train decoder` resolves per cache kind; verified rows kept
        let d = parse(&["aloha-return", "--out", "/x"]);
        let plan = d.plan();
        assert_eq!(
            after(
                &decoder_train_args(&plan, &ptp, store, "k", run),
                "--obs-norm"
            ),
            "auto"
        );
        let ck = |v: &'static str| Checkpoint {
            name: v.into(),
            variant: v,
            dir: run.into(),
            steps: 1,
        };
        let names = |a: &Args, plan: &Plan| -> Vec<String> {
            a.eval_jobs(plan, &[ck("h16-ptp"), ck("h16-noptp")], store)
                .into_iter()
                .map(|j| j.name)
                .collect()
        };
        assert_eq!(
            names(&d, &plan),
            ["eval-h16-ptp-s1", "eval-h16-ptp-s8", "eval-h16-noptp-s1"]
        );
        // chosen: every variant trains with it, and the plan (results.json) records it
        let h = parse(&[
            "aloha-return",
            "--out",
            "/x",
            "--obs-norm",
            "hybrid",
            "--no-verify",
        ]);
        let plan = h.plan();
        for v in variants(4) {
            let a = decoder_train_args(&plan, &v, store, "k", run);
            assert_eq!(after(&a, "--obs-norm"), "hybrid", "{}", v.name);
            assert_eq!(
                after(&a, "--subsample"),
                if v.name == "h2" { "1" } else { "4" }
            );
        }
        let j = serde_json::to_value(&plan).unwrap();
        assert_eq!(
            (j["obs_norm"].as_str(), j["verified_rows"].as_bool()),
            (Some("hybrid"), Some(false))
        );
        assert_eq!(names(&h, &plan), ["eval-h16-ptp-s1", "eval-h16-noptp-s1"]);
        // --past-act: square-long's low-dim observation gains the action executed before
        // each frame; refused where there is none, before anything is written
        let p = parse(&[
            "square-long",
            "--obs",
            "lowdim-object",
            "--past-act",
            "--out",
            "/x",
        ]);
        assert_eq!(
            p.lowdim_keys().last().map(String::as_str),
            Some(ptpdata_sim::PAST_ACT_KEY)
        );
        assert!(serde_json::to_value(p.plan()).unwrap()["past_act"] == true);
        assert!(!parse(&["square-long", "--out", "/x"])
            .lowdim_keys()
            .iter()
            .any(|k| k == ptpdata_sim::PAST_ACT_KEY));
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("x");
        let o = out.to_str().unwrap();
        let e = parse(&["aloha-return", "--past-act", "--out", o])
            .run()
            .unwrap_err();
        assert!(e.to_string().contains("--past-act"), "{e}");
        assert!(!out.exists());
        // a rule train decoder does not know is refused before anything runs
        assert!(try_parse(&["aloha-return", "--out", "/x", "--obs-norm", "gauss"]).is_err());
    }
}
