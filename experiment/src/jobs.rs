//! The steps of an experiment as `ptpdata` command lines: the trainings, the closed-loop
//! evaluations, the collections and the end-to-end baseline's budgeted run, and the checkpoints
//! that are measured (each variant's final one, h16 PTP's at ¼ of the steps and at its lowest
//! validation loss).

use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use crate::plan::{
    path, strs, Plan, Request, Variant, BEST, E2E, E2E_PROBE_STEPS, EVAL_SEED, QUARTER,
};
use crate::{io, Error, Job, Result, Runner};

/// A policy to evaluate: a variant's final or kept checkpoint.
#[derive(Clone, Debug)]
pub(crate) struct Checkpoint {
    pub(crate) name: String,
    pub(crate) variant: &'static str,
    pub(crate) dir: PathBuf,
    pub(crate) steps: u64,
}

/// Each variant's final checkpoint and, when h16 PTP is trained, its checkpoint at a quarter of
/// the steps: what both the schedule and the results list, in that order.
pub(crate) fn final_and_quarter_checkpoints(
    variants: &[Variant],
    dir: &Path,
    steps: u64,
) -> Vec<Checkpoint> {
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

impl Checkpoint {
    /// A copy the run kept on the way (¼ of the steps, lowest validation loss), not its end.
    pub(crate) fn kept(&self) -> bool {
        self.name.ends_with(QUARTER) || self.name.ends_with(BEST)
    }

    pub(crate) fn label(&self, v: &Variant) -> String {
        if self.name.ends_with(QUARTER) {
            "h16 PTP, ¼ of the steps".into()
        } else if self.name.ends_with(BEST) {
            format!("h16 PTP, best validation (step {})", self.steps)
        } else {
            v.label.into()
        }
    }
}

/// The h16 PTP run's best-validation checkpoint (`train --keep-best`) as a policy to evaluate,
/// unless it is the final one (nothing new to measure) or the run was trained without it; the
/// second value says which, for `results.json`.
pub(crate) fn best_checkpoint_of(run: &Path, steps: u64) -> Result<(Option<Checkpoint>, Value)> {
    let best = run.join(format!("{}-best", ptpdata_trainer::train::CHECKPOINT_DIR));
    let info = run
        .join(ptpdata_trainer::train::CHECKPOINT_DIR)
        .join("train.json");
    let j: Value = serde_json::from_slice(&std::fs::read(&info).map_err(io(&info, "cannot read"))?)
        .map_err(|e| Error::Json {
            path: info.clone(),
            what: format!("not JSON: {e}"),
        })?;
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

/// `ptpdata train decoder` for variant `v` on cache `key` of `store`, writing `run`: the plan's
/// recipe and observation normaliser; h16 PTP also keeps its checkpoint at a quarter of the
/// steps and the one at its lowest validation loss.
pub(crate) fn decoder_train_args(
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

impl Request {
    /// The closed-loop evaluations of `checkpoints`: one sample per plan, and for the h16 PTP
    /// run's checkpoints also 8 (self-verification).
    pub(crate) fn eval_jobs(
        &self,
        plan: &Plan,
        checkpoints: &[Checkpoint],
        store: &Path,
    ) -> Vec<Job> {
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
    pub(crate) fn end_to_end_job(
        &self,
        plan: &Plan,
        runner: &Runner,
        store: &Path,
        stride: usize,
    ) -> Result<(Job, Value)> {
        let secs = |name: &str| -> Result<f64> {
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
            .ok_or_else(|| Error::Json {
                path: metrics.clone(),
                what: "no step rate in its last row".into(),
            })?;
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

    pub(crate) fn collect_job(&self, name: &str, out: &Path, episodes: usize, seed: u64) -> Job {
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

    pub(crate) fn stride(&self, runner: &Runner) -> Result<usize> {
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::variants;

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
        let d = Request::new("aloha-return", "/x");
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
        let names = |a: &Request, plan: &Plan| -> Vec<String> {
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
        let h = Request {
            obs_norm: "hybrid".into(),
            no_verify: true,
            ..Request::new("aloha-return", "/x")
        };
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
        let p = Request {
            obs: "lowdim-object".into(),
            past_act: true,
            ..Request::new("square-long", "/x")
        };
        assert_eq!(
            p.lowdim_keys().last().map(String::as_str),
            Some(ptpdata_sim::PAST_ACT_KEY)
        );
        assert!(serde_json::to_value(p.plan()).unwrap()["past_act"] == true);
        assert!(!Request::new("square-long", "/x")
            .lowdim_keys()
            .iter()
            .any(|k| k == ptpdata_sim::PAST_ACT_KEY));
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("x");
        let e = Request {
            past_act: true,
            ..Request::new("aloha-return", &out)
        }
        .run(Path::new("/nonexistent/ptpdata"))
        .unwrap_err();
        assert!(e.to_string().contains("--past-act"), "{e}");
        assert!(!out.exists());
    }
}
