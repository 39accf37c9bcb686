//! Running an experiment: its steps in dependency order through the [`Runner`], the offline
//! measure of every checkpoint in this process, and `results.json` from what the steps left.
//!
//! The steps are `ptpdata`'s own commands, run as child processes of the binary so that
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

use std::collections::BTreeMap;
use std::path::Path;

use ptpdata_schemas::Store;
use serde_json::{json, Value};

use crate::jobs::{
    best_checkpoint_of, decoder_train_args, final_and_quarter_checkpoints, Checkpoint,
};
use crate::plan::{
    check_task, invalid, path, strs, variants, Plan, Request, Variant, BEST, E2E, EVAL_SEED,
};
use crate::runner::write_json;
use crate::{
    io, paired_comparisons, results_md, results_plot, Error, Job, Offline, Result, Runner,
};

impl Request {
    /// Runs the experiment (or what of it a previous run left undone) and writes
    /// `results.{json,md,png}` into `out`; `exe` is the `ptpdata` binary its steps run.
    pub fn run(&self, exe: &Path) -> Result<Value> {
        let plan = self.plan();
        // refuse bad arguments before anything is collected or written
        self.check()?;
        let dir = &self.out;
        for sub in ["done", "logs"] {
            std::fs::create_dir_all(dir.join(sub)).map_err(io(&dir.join(sub), "cannot create"))?;
        }
        let runner = Runner {
            exe: exe.to_path_buf(),
            dir: dir.clone(),
            jobs: plan.jobs,
        };
        write_json(&dir.join("plan.json"), &plan)?;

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
                    return Err(invalid(format!(
                        "{}: no {} column (the object's pose; stores collected before it was recorded lack it); collect the task again, or use --obs lowdim",
                        st.display(),
                        ptpdata_sim::OBJECT_KEY
                    )));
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
        let md = dir.join("results.md");
        std::fs::write(&md, results_md(&results)).map_err(io(&md, "cannot write"))?;
        results_plot(&results, &dir.join("results.png"))?;
        Ok(results)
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
    ) -> Result<Value> {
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
            serde_json::to_value(off.measure(&c.dir, test_key, train_key, plan.offline_draws)?)
                .expect("an offline report is plain data");
        let mut rec = r.clone();
        rec["inputs"] = runner.inputs(&after)?;
        write_json(&runner.marker(&name), &rec)?;
        Ok(r)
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
    ) -> Result<Value> {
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
            let cfg_path = c.dir.join("config.json");
            let cfg: Value = serde_json::from_slice(
                &std::fs::read(&cfg_path).map_err(io(&cfg_path, "cannot read"))?,
            )
            .map_err(|e| Error::Json {
                path: cfg_path.clone(),
                what: format!("not JSON: {e}"),
            })?;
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
            "decision": off.summary(),
            "collection": runner.done("collect").ok().map(|d| d["report"].clone()),
            "end_to_end": end_to_end,
            "best_checkpoint": best_checkpoint,
            "variants": rows,
            "paired": paired,
        }))
    }
}
