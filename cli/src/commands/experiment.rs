//! `ptpdata experiment TASK --obs lowdim|image --out DIR [--quick]`: the paper's comparison
//! (Table 1's long-history rows) end to end on a dataset ptpdata collects itself.
//!
//! The experiment itself is the `ptpdata-experiment` crate ([`Request::run`]); this module parses
//! the arguments into its [`Request`] and prints what it returns.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use ptpdata_experiment::{results_md, Request};

use crate::util::print_json;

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
    #[arg(long, default_value_t = ptpdata_experiment::plan::TEST_SEED)]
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

impl Args {
    /// These arguments as the library's request.
    fn request(&self) -> Request {
        Request {
            task: self.task.clone(),
            obs: self.obs.clone(),
            past_act: self.past_act,
            out: self.out.clone(),
            quick: self.quick,
            store: self.store.clone(),
            jobs: self.jobs,
            seed: self.seed,
            steps: self.steps,
            eval_episodes: self.eval_episodes,
            denoise_steps: self.denoise_steps,
            action_steps: self.action_steps,
            subsample: self.subsample,
            episodes: self.episodes,
            test_episodes: self.test_episodes,
            layers: self.layers,
            width: self.width,
            stage1_steps: self.stage1_steps,
            dropout: self.dropout,
            lr: self.lr,
            obs_norm: self.obs_norm.clone(),
            no_verify: self.no_verify,
            held_out_seed: self.held_out_seed,
            variants: self.variants.clone(),
            offline_only: self.offline_only,
        }
    }

    pub fn run(&self) -> anyhow::Result<i32> {
        let t0 = Instant::now();
        let exe = std::env::current_exe().context("cannot find the ptpdata binary")?;
        let results = self.request().run(&exe)?;
        if self.json {
            print_json(&results)?;
        } else {
            println!(
                "experiment {} ({}{}) in {:.0} s: {}",
                self.task,
                self.obs,
                if self.quick { ", quick" } else { "" },
                t0.elapsed().as_secs_f64(),
                self.out.join("results.md").display()
            );
            print!("{}", results_md(&results));
        }
        Ok(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn the_arguments_reach_the_request_and_bad_ones_are_refused_before_anything_is_written() {
        let r = try_parse(&["aloha-return", "--out", "/x"])
            .unwrap()
            .request();
        assert_eq!(
            (r.obs.as_str(), r.obs_norm.as_str(), r.jobs, r.seed),
            ("lowdim", "auto", 2, 42)
        );
        assert_eq!(r.held_out_seed, ptpdata_experiment::plan::TEST_SEED);
        let r = try_parse(&[
            "square-long",
            "--out",
            "/x",
            "--obs",
            "lowdim-object",
            "--obs-norm",
            "hybrid",
            "--no-verify",
            "--past-act",
            "--variants",
            "h2,h16-ptp",
            "--steps",
            "7",
        ])
        .unwrap()
        .request();
        assert_eq!(
            (r.obs_norm.as_str(), r.no_verify, r.past_act),
            ("hybrid", true, true)
        );
        assert_eq!(r.variants, Some(vec!["h2".to_string(), "h16-ptp".into()]));
        assert_eq!(r.plan().steps, 7);
        // a rule train decoder does not know is refused by the parser
        assert!(try_parse(&["aloha-return", "--out", "/x", "--obs-norm", "gauss"]).is_err());
        // and one the request cannot serve by the library, before anything is written
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("x");
        let e = try_parse(&["aloha-return", "--past-act", "--out", out.to_str().unwrap()])
            .unwrap()
            .run()
            .unwrap_err();
        assert!(e.to_string().contains("--past-act"), "{e}");
        assert!(!out.exists());
    }
}
