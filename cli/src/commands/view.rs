//! `ptpdata view`: look at an episode, a cache entry or an eval run — as a rerun recording for
//! the rerun viewer, or as a static PNG summary for people without it.
//!
//! The `.rrd` is written by the Python package's `ptpdata.view` module through the `rerun-sdk`
//! package (the viewer users install anyway), not by the `rerun` crate: measured here, the
//! crate's SDK alone (`rerun = { default-features = false, features = ["sdk", "rrd"] }`, 0.36.3)
//! is 523 crates against this whole workspace's 277 and brings arrow 58 beside the workspace's
//! arrow 60 — a second arrow build in every cold build.
//! The PNG is drawn here, in Rust.

use std::path::PathBuf;
use std::process::Command;

use anyhow::{bail, Context};

use crate::util::print_json;
use ptpdata_experiment::plot::store_episode_plot;

/// Arguments of `ptpdata view`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// A store (with --episode, and --cache for a cache entry) or a `ptpdata eval --out`
    /// directory (episodes.jsonl).
    pub target: PathBuf,
    /// The episode to show.
    #[arg(long, short)]
    pub episode: Option<usize>,
    /// Show this embedding-cache entry (key or prefix) of the episode instead: the embedding's
    /// norm and its first two principal components over time.
    #[arg(long)]
    pub cache: Option<String>,
    /// The rerun recording to write (default: <store name>-<episode>.rrd, eval.rrd for a run).
    #[arg(long, short)]
    pub out: Option<PathBuf>,
    /// Also open the rerun viewer on it (needs the viewer from the rerun-sdk package).
    #[arg(long)]
    pub spawn: bool,
    /// Write a static PNG summary here instead of a recording: camera frames every few steps
    /// above the action and state curves, with their names (episodes only).
    #[arg(long)]
    pub png: Option<PathBuf>,
    /// Python with the ptpdata package and rerun-sdk (the recording is written by
    /// `python -m ptpdata.view`). Default: the first of the active virtual environment's, the
    /// `.venv` of the repository this binary was built in (what scripts/setup.sh makes), a
    /// `.venv` in the current directory, and `python3` that imports the package.
    #[arg(long, env = "PTPDATA_PYTHON")]
    pub python: Option<PathBuf>,
    /// Print what was written as JSON.
    #[arg(long)]
    pub json: bool,
}

impl Args {
    pub fn run(&self) -> anyhow::Result<i32> {
        let is_run = self.target.join("episodes.jsonl").is_file();
        if let Some(png) = &self.png {
            if is_run || self.cache.is_some() {
                bail!("--png draws a store's episode; for a cache entry or an eval run write a recording (leave out --png)");
            }
            let episode = self.episode.context("--episode N: which episode to draw")?;
            let r = store_episode_plot(&self.target, episode, png)?;
            return self.report(r);
        }
        let mut args: Vec<std::ffi::OsString> = vec!["-m".into(), "ptpdata.view".into()];
        let out = if is_run {
            let out = self.out.clone().unwrap_or_else(|| "eval.rrd".into());
            args.extend([
                "eval".into(),
                self.target.clone().into(),
                out.clone().into(),
            ]);
            out
        } else {
            let episode = self
                .episode
                .context("--episode N: which episode of the store to show")?;
            let stem = self
                .target
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "store".into());
            match &self.cache {
                Some(key) => {
                    let out = self
                        .out
                        .clone()
                        .unwrap_or_else(|| format!("{stem}-{episode}-cache-{key}.rrd").into());
                    args.extend([
                        "cache".into(),
                        self.target.clone().into(),
                        key.into(),
                        episode.to_string().into(),
                        out.clone().into(),
                    ]);
                    out
                }
                None => {
                    let out = self
                        .out
                        .clone()
                        .unwrap_or_else(|| format!("{stem}-{episode}.rrd").into());
                    args.extend([
                        "episode".into(),
                        self.target.clone().into(),
                        episode.to_string().into(),
                        out.clone().into(),
                    ]);
                    out
                }
            }
        };
        if self.spawn {
            args.push("--spawn".into());
        }
        let hint = "the recording is written by the ptpdata Python package with rerun-sdk \
                    (scripts/setup.sh makes .venv with both: pass --python .venv/bin/python, \
                    set PTPDATA_PYTHON or activate .venv); --png draws a summary without Python";
        let python = self.python.clone().unwrap_or_else(find_python);
        let o = Command::new(&python)
            .args(&args)
            .output()
            .with_context(|| format!("cannot run {}: {hint}", python.display()))?;
        let err = String::from_utf8_lossy(&o.stderr);
        if err.contains("No module named ptpdata")
            || err.contains("No module named 'ptpdata'")
            || err.contains("needs the rerun-sdk")
        {
            bail!("{} cannot write the recording: {hint}", python.display());
        }
        if !o.status.success() {
            bail!(
                "writing {} failed: {}",
                out.display(),
                String::from_utf8_lossy(&o.stderr).trim()
            );
        }
        let r: serde_json::Value = serde_json::from_slice(&o.stdout)
            .with_context(|| format!("{} -m ptpdata.view printed no report", python.display()))?;
        self.report(r)
    }

    fn report(&self, r: serde_json::Value) -> anyhow::Result<i32> {
        if self.json {
            print_json(&r)?;
        } else {
            let path = r
                .get("recording")
                .or_else(|| r.get("png"))
                .and_then(|v| v.as_str())
                .unwrap_or("?");
            eprintln!("wrote {path}");
            if r.get("recording").is_some() && !self.spawn {
                eprintln!("open it with: rerun {path}");
            }
        }
        Ok(0)
    }
}

/// The Python that `ptpdata view` runs when none is named: the first candidate that imports
/// `ptpdata.view` — the active virtual environment's, the `.venv` of the repository this binary
/// sits in (`target/<profile>/ptpdata`, as `cargo build` leaves it), a `.venv` in the current
/// directory — else `python3` (whose failure then carries the hint).
fn find_python() -> PathBuf {
    let mut candidates: Vec<PathBuf> = Vec::new();
    if let Some(v) = std::env::var_os("VIRTUAL_ENV") {
        candidates.push(PathBuf::from(v).join("bin/python"));
    }
    if let Ok(exe) = std::env::current_exe() {
        if let Some(repo) = exe.ancestors().nth(3) {
            candidates.push(repo.join(".venv/bin/python"));
        }
    }
    candidates.push(PathBuf::from(".venv/bin/python"));
    for c in candidates {
        let imports = c.is_file()
            && Command::new(&c)
                .args(["-c", "import ptpdata.view"])
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::null())
                .status()
                .is_ok_and(|s| s.success());
        if imports {
            return c;
        }
    }
    PathBuf::from("python3")
}
