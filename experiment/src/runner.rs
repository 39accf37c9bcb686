//! The experiment's steps as child processes of `ptpdata`: each runs when the steps it is made
//! from have finished (not when its phase has), `--jobs` at a time, and leaves a marker
//! (`done/NAME.json`: command, input digests, seconds, peak RSS, report) so that a rerun of the
//! same command skips what finished — and redoes, keeping the old result under `stale/`, what
//! was made from a step that has been redone since.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use ptpdata_bench::process::timed;
use serde::Serialize;
use serde_json::{json, Value};

use crate::{io, Error, Result};

/// One step of the experiment.
pub struct Job {
    /// The step's name: its marker is `DIR/done/NAME.json`, its logs `DIR/logs/NAME.{out,err}`.
    pub name: String,
    /// `ptpdata` arguments.
    pub args: Vec<String>,
    /// The steps whose results this one is made from: when one of them has been redone since
    /// this one finished, this one is redone too (a retrained policy is evaluated again).
    pub after: Vec<String>,
    /// What the step writes and a rerun would build on (a training's run directory, which
    /// `--resume` continues; an evaluation's folder): moved aside to `DIR/stale/`, never
    /// deleted, when the step is redone.
    output: Option<PathBuf>,
    /// Asked once the steps it comes after have finished: whether it is to run at all (the
    /// best-validation checkpoint's evaluations, which exist only when that checkpoint is not
    /// the last one — known when its training has finished).
    when: Option<std::sync::Arc<dyn Fn() -> bool + Send + Sync>>,
}

/// Where a step of [`Runner::run_all`] stands.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum State {
    Waiting,
    Running,
    Finished,
    Failed,
}

impl Job {
    /// A step that runs `ptpdata ARGS`.
    pub fn new(name: impl Into<String>, args: Vec<String>) -> Job {
        Job {
            name: name.into(),
            args,
            after: Vec::new(),
            output: None,
            when: None,
        }
    }

    /// See the field of the same name.
    pub fn when(mut self, f: impl Fn() -> bool + Send + Sync + 'static) -> Job {
        self.when = Some(std::sync::Arc::new(f));
        self
    }

    /// See the field of the same name.
    pub fn after<S: AsRef<str>>(mut self, steps: &[S]) -> Job {
        self.after = steps.iter().map(|s| s.as_ref().to_string()).collect();
        self
    }

    /// See the field of the same name.
    pub fn output(mut self, p: PathBuf) -> Job {
        self.output = Some(p);
        self
    }
}

/// Writes `v` as pretty JSON to `p`, synced (the experiment's markers, plan and results).
pub fn write_json<T: Serialize>(p: &Path, v: &T) -> Result<()> {
    let b = serde_json::to_vec_pretty(v).map_err(|e| Error::Json {
        path: p.into(),
        what: e.to_string(),
    })?;
    ptpdata_schemas::fsutil::write_synced(p, &b).map_err(io(p, "cannot write"))
}

/// Runs the experiment's steps as child processes and remembers which finished.
pub struct Runner {
    /// The `ptpdata` binary each step runs.
    pub exe: PathBuf,
    /// The experiment directory (`done/`, `logs/`, `stale/`, `commands.txt`).
    pub dir: PathBuf,
    /// Steps at most side by side.
    pub jobs: usize,
}

impl Runner {
    /// Where step `name`'s record goes when it has finished.
    pub fn marker(&self, name: &str) -> PathBuf {
        self.dir.join("done").join(format!("{name}.json"))
    }

    /// The record of a finished step.
    pub fn done(&self, name: &str) -> Result<Value> {
        let p = self.marker(name);
        let b = std::fs::read(&p).map_err(|_| Error::NotFinished {
            step: name.into(),
            marker: p.clone(),
        })?;
        serde_json::from_slice(&b).map_err(|e| Error::Json {
            path: p,
            what: e.to_string(),
        })
    }

    /// The cache key that cache step `name` reported.
    pub fn key(&self, name: &str) -> Result<String> {
        let d = self.done(name)?;
        d["report"]["key"]
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| Error::NoKey { step: name.into() })
    }

    /// What `steps` are now, for a marker: each one's marker digest (null while it has none).
    pub fn inputs(&self, steps: &[String]) -> Result<Value> {
        let mut m = serde_json::Map::new();
        for s in steps {
            let p = self.marker(s);
            let v = match std::fs::read(&p) {
                Ok(b) => json!(blake3::hash(&b).to_hex().to_string()),
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => Value::Null,
                Err(e) => return Err(io(&p, "cannot read")(e)),
            };
            m.insert(s.clone(), v);
        }
        Ok(Value::Object(m))
    }

    /// Whether `j` has finished and nothing it was made from has been redone since. A step that
    /// is stale is made ready to run again: its marker and its output go to `DIR/stale/`
    /// (kept, not deleted). Markers written before steps recorded their inputs count as done.
    pub fn is_done(&self, j: &Job) -> Result<bool> {
        let p = self.marker(&j.name);
        if !p.is_file() {
            return Ok(false);
        }
        let rec = self.done(&j.name)?;
        let Some(then) = rec.get("inputs").and_then(Value::as_object) else {
            return Ok(true);
        };
        let now = self.inputs(&j.after)?;
        let changed: Vec<&String> = j
            .after
            .iter()
            .filter(|s| then.get(*s).is_some_and(|t| *t != now[s.as_str()]))
            .collect();
        if changed.is_empty() {
            return Ok(true);
        }
        let stale = self.dir.join("stale");
        std::fs::create_dir_all(&stale).map_err(io(&stale, "cannot create"))?;
        let stamp = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        let aside = |from: &Path, name: String| -> Result<()> {
            let to = stale.join(name);
            std::fs::rename(from, &to)
                .map_err(io(from, &format!("cannot move aside to {}", to.display())))
        };
        eprintln!(
            "experiment: {} is redone: {} {} redone since it finished (the old result is kept under {})",
            j.name,
            changed.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", "),
            if changed.len() == 1 { "was" } else { "were" },
            stale.display()
        );
        if let Some(out) = j.output.as_ref().filter(|o| o.exists()) {
            let base = out.file_name().map(|f| f.to_string_lossy().to_string());
            aside(
                out,
                format!("{}-{stamp}", base.unwrap_or_else(|| j.name.clone())),
            )?;
        }
        aside(&p, format!("{}-{stamp}.json", j.name))?;
        Ok(false)
    }

    /// Runs the unfinished ones of `jobs`, `n` at a time, each as soon as the steps it comes
    /// after (those of `jobs`; any others have finished before) have finished — so an
    /// evaluation starts while other trainings still run, and no slot waits for a whole phase.
    /// Whether a step is done (and not stale) is decided when it becomes ready, after what it is
    /// made from has run; a step whose input failed fails too, without running.
    pub fn run_all(&self, jobs: Vec<Job>, n: usize) -> Result<()> {
        use std::sync::{Condvar, Mutex};
        if jobs.is_empty() {
            return Ok(());
        }
        let names: Vec<&str> = jobs.iter().map(|j| j.name.as_str()).collect();
        // indices of each step's inputs within this call
        let deps: Vec<Vec<usize>> = jobs
            .iter()
            .map(|j| {
                j.after
                    .iter()
                    .filter_map(|a| names.iter().position(|n| n == a))
                    .collect()
            })
            .collect();
        let state = Mutex::new(vec![State::Waiting; jobs.len()]);
        let changed = Condvar::new();
        let errors = Mutex::new(Vec::new());
        let slots = n.clamp(1, self.jobs.max(1)).min(jobs.len());
        let next_ready = |st: &mut Vec<State>| -> Option<Result<usize, usize>> {
            for i in 0..jobs.len() {
                if st[i] != State::Waiting {
                    continue;
                }
                if deps[i].iter().any(|&d| st[d] == State::Failed) {
                    return Some(Err(i));
                }
                if deps[i].iter().all(|&d| st[d] == State::Finished) {
                    return Some(Ok(i));
                }
            }
            None
        };
        std::thread::scope(|s| {
            for _ in 0..slots {
                s.spawn(|| loop {
                    let i = {
                        let mut st = state.lock().expect("not poisoned");
                        loop {
                            match next_ready(&mut st) {
                                Some(Ok(i)) => {
                                    st[i] = State::Running;
                                    break i;
                                }
                                Some(Err(i)) => {
                                    st[i] = State::Failed;
                                    errors.lock().expect("not poisoned").push(format!(
                                        "{}: not run, a step it is made from failed",
                                        jobs[i].name
                                    ));
                                    changed.notify_all();
                                }
                                None if st.contains(&State::Running) => {
                                    st = changed.wait(st).expect("not poisoned");
                                }
                                None => return,
                            }
                        }
                    };
                    let j = &jobs[i];
                    let outcome = self.start(j);
                    let mut st = state.lock().expect("not poisoned");
                    st[i] = match outcome {
                        Ok(()) => State::Finished,
                        Err(e) => {
                            eprintln!("experiment: {} failed", j.name);
                            errors
                                .lock()
                                .expect("not poisoned")
                                .push(format!("{}: {e}", j.name));
                            State::Failed
                        }
                    };
                    changed.notify_all();
                });
            }
        });
        let errors = errors.into_inner().expect("not poisoned");
        if !errors.is_empty() {
            return Err(Error::StepsFailed {
                logs: self.dir.join("logs"),
                failed: errors,
            });
        }
        Ok(())
    }

    /// Runs `j` unless it is done (or its `when` says it is not to run), recording its command
    /// in `commands.txt` first.
    fn start(&self, j: &Job) -> Result<()> {
        if self.is_done(j)? || j.when.as_ref().is_some_and(|w| !w()) {
            return Ok(());
        }
        {
            let p = self.dir.join("commands.txt");
            let mut f = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&p)
                .map_err(io(&p, "cannot open"))?;
            writeln!(f, "ptpdata {}", shell_words(&j.args)).map_err(io(&p, "cannot write"))?;
        }
        eprintln!("experiment: {} …", j.name);
        self.run_one(j)
    }

    fn run_one(&self, j: &Job) -> Result<()> {
        let mut cmd = Command::new(&self.exe);
        cmd.args(&j.args).env("OMP_NUM_THREADS", "1");
        let res = timed(&mut cmd);
        let (run, out) = match res {
            Ok(r) => r,
            Err(e) => {
                let log = self.dir.join("logs").join(format!("{}.err", j.name));
                std::fs::write(&log, e.to_string()).map_err(io(&log, "cannot write"))?;
                return Err(e.into());
            }
        };
        let log = self.dir.join("logs").join(format!("{}.out", j.name));
        std::fs::write(&log, &out).map_err(io(&log, "cannot write"))?;
        let report: Value = serde_json::from_str(&out).unwrap_or(Value::String(out.clone()));
        eprintln!("experiment: {} done in {:.0} s", j.name, run.seconds);
        write_json(
            &self.marker(&j.name),
            &json!({
                "command": format!("ptpdata {}", shell_words(&j.args)),
                "inputs": self.inputs(&j.after)?,
                "seconds": run.seconds,
                "peak_rss_mib": run.peak_rss_bytes as f64 / (1024.0 * 1024.0),
                "report": report,
            }),
        )
    }
}

/// `args` as a shell would need them quoted (for `commands.txt` and the markers).
pub fn shell_words(args: &[String]) -> String {
    args.iter()
        .map(|a| {
            if a.is_empty() || a.contains(|c: char| c.is_whitespace() || "'\"$\\".contains(c)) {
                format!("'{}'", a.replace('\'', "'\\''"))
            } else {
                a.clone()
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_is_redone_when_what_it_was_made_from_was_redone_and_its_old_output_is_kept() {
        let d = tempfile::tempdir().unwrap();
        let runner = Runner {
            exe: PathBuf::from("ptpdata"),
            dir: d.path().to_path_buf(),
            jobs: 1,
        };
        std::fs::create_dir_all(d.path().join("done")).unwrap();
        std::fs::write(runner.marker("train"), r#"{"seconds": 1}"#).unwrap();
        let out = d.path().join("eval/x");
        std::fs::create_dir_all(&out).unwrap();
        std::fs::write(out.join("episodes.jsonl"), "{}\n").unwrap();
        let job = || {
            Job::new("eval", Vec::new())
                .after(&["train", "other"])
                .output(out.clone())
        };
        let rec = json!({ "inputs": runner.inputs(&job().after).unwrap() });
        assert_eq!(rec["inputs"]["other"], Value::Null, "not run: null");
        std::fs::write(runner.marker("eval"), rec.to_string()).unwrap();
        assert!(runner.is_done(&job()).unwrap());
        // the training is redone: the evaluation is stale, its marker and folder moved aside
        std::fs::write(runner.marker("train"), r#"{"seconds": 2}"#).unwrap();
        assert!(!runner.is_done(&job()).unwrap());
        assert!(!runner.marker("eval").exists() && !out.exists());
        let stale: Vec<String> = std::fs::read_dir(d.path().join("stale"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .collect();
        assert_eq!(stale.len(), 2, "{stale:?}");
        let kept = stale.iter().find(|n| n.starts_with("x-")).unwrap();
        assert!(d
            .path()
            .join("stale")
            .join(kept)
            .join("episodes.jsonl")
            .is_file());
        assert!(stale
            .iter()
            .any(|n| n.starts_with("eval-") && n.ends_with(".json")));
        assert!(!runner.is_done(&job()).unwrap(), "not run again yet");
        // a marker from before steps recorded their inputs: done as it was
        std::fs::write(runner.marker("eval"), r#"{"seconds": 3}"#).unwrap();
        assert!(runner.is_done(&job()).unwrap());
        // a dependency added to the code since: not a reason to redo
        std::fs::write(
            runner.marker("eval"),
            json!({ "inputs": runner.inputs(&["train".to_string()]).unwrap() }).to_string(),
        )
        .unwrap();
        assert!(runner.is_done(&job()).unwrap());
    }

    #[test]
    fn a_step_starts_when_its_inputs_have_finished_not_when_its_phase_has() {
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(d.path().join("done")).unwrap();
        std::fs::create_dir_all(d.path().join("logs")).unwrap();
        let runner = Runner {
            exe: PathBuf::from("/bin/sh"),
            dir: d.path().to_path_buf(),
            jobs: 2,
        };
        let sh = |script: &str| vec!["-c".to_string(), script.to_string()];
        let stamp =
            |name: &str| format!("date +%s.%N > {}/{name}.t; echo {{}}", d.path().display());
        let jobs = vec![
            Job::new("train-slow", sh(&format!("sleep 1.5; {}", stamp("slow")))),
            Job::new("train-fast", sh(&format!("sleep 0.1; {}", stamp("fast")))),
            Job::new("eval-fast", sh(&format!("sleep 0.1; {}", stamp("eval"))))
                .after(&["train-fast"]),
            Job::new("eval-skipped", sh("echo {}"))
                .after(&["train-fast"])
                .when(|| false),
            // waits for its own input, though a slot is free long before
            Job::new("eval-slow", sh(&stamp("eval-slow"))).after(&["train-slow"]),
        ];
        runner.run_all(jobs, 2).unwrap();
        let t = |n: &str| -> f64 {
            std::fs::read_to_string(d.path().join(format!("{n}.t")))
                .unwrap()
                .trim()
                .parse()
                .unwrap()
        };
        assert!(
            t("eval") < t("slow"),
            "the evaluation waited for the slow training"
        );
        assert!(
            t("eval-slow") >= t("slow"),
            "an evaluation started before its training had finished"
        );
        assert!(runner.marker("eval-fast").is_file());
        assert!(!runner.marker("eval-skipped").is_file());
        // a failed input: its dependants fail without running; the rest still run
        let jobs = vec![
            Job::new("train-bad", sh("exit 3")),
            Job::new("eval-bad", sh(&stamp("never"))).after(&["train-bad"]),
            Job::new("other", sh("echo {}")),
        ];
        let e = runner.run_all(jobs, 2).unwrap_err().to_string();
        assert!(
            e.contains("2 step(s) failed") && e.contains("eval-bad: not run"),
            "{e}"
        );
        assert!(!d.path().join("never.t").exists() && runner.marker("other").is_file());
        // a rerun runs nothing that is done
        let before = std::fs::read_to_string(d.path().join("commands.txt")).unwrap();
        runner
            .run_all(vec![Job::new("train-fast", sh("exit 1"))], 2)
            .unwrap();
        assert_eq!(
            std::fs::read_to_string(d.path().join("commands.txt")).unwrap(),
            before
        );
    }
}
