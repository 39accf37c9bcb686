//! One module per subcommand; each has an `Args` struct with `run(&self) -> anyhow::Result<i32>`.

mod bench;
mod cache;
mod collect;
mod commit;
mod completions;
mod demo;
mod eval;
mod experiment;
mod export;
mod gc;
mod info;
mod ingest;
mod mcap;
mod predict;
mod sample;
mod stats;
mod train;
mod validate;
mod view;

use clap::{CommandFactory, Parser, Subcommand};

/// ptpdata: robot demonstrations in, a columnar episode store out — ready for long-context
/// policy training.
#[derive(Parser, Debug)]
#[command(name = "ptpdata", version, about, long_about = None, after_help = "\
Input formats (ingest --format, detected by default): robomimic / robosuite HDF5, LeRobot v2.1 and
v3.0 directories, MCAP recordings (ROS 2 CDR, JSON, protobuf; with --mapping), Diffusion Policy
zarr replay buffers. Output: the episode store (parquet + manifest), LeRobot v3.0 or robomimic
HDF5 (export).

Logging: -v (info), -vv (debug: per-episode timings of ingest), -vvv (trace), or RUST_LOG.

Exit codes: 0 success; 1 a check ran and found problems (validate); 2 an error (bad input, I/O).

Examples:
  ptpdata demo
  ptpdata ingest lift_image.hdf5 --out stores/lift
  ptpdata info stores/lift --json
  ptpdata validate stores/lift
  ptpdata cache --encoder enc.pt stores/lift
  ptpdata bench ingest")]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Log what the libraries do to standard error: -v info (ingest's plan, per-part read vs
    /// encode balance, commit time), -vv debug (per-episode timings), -vvv trace. RUST_LOG,
    /// when set, takes precedence (e.g. RUST_LOG=ptpdata_ingest=debug).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Convert a dataset (robomimic / robosuite HDF5, LeRobot v2.1 / v3.0, MCAP, DP zarr) into an episode store.
    ///
    /// Example: ptpdata ingest image.hdf5 --out stores/square --filter-key train
    Ingest(ingest::Args),
    /// Merge the shards of a sharded ingest (`ingest --shard I/N`) into one new store version,
    /// in episode order; refuses a partial set, naming the missing shards.
    ///
    /// Example: ptpdata commit stores/droid (after `ptpdata ingest SRC --out stores/droid --shard 0/4` … `3/4`)
    Commit(commit::Args),
    /// Remove what killed or out-raced writers left in a store on object storage: version
    /// directories that no version record names, older than a grace period.
    ///
    /// Example: ptpdata gc s3://bucket/stores/droid --grace 3600 --dry-run
    Gc(gc::Args),
    /// Collect scripted demonstrations in MuJoCo into a store (aloha-return, square-long).
    ///
    /// Example: ptpdata collect aloha-return --episodes 100 --out stores/aloha
    #[command(subcommand)]
    Collect(collect::CollectCommand),
    /// Run a policy in closed loop in MuJoCo: success rate with a 95 % interval, per-episode
    /// JSON, a PNG strip of one rollout.
    ///
    /// Examples: ptpdata eval --task square-long --policy scripted --episodes 50;
    /// ptpdata eval --task square-long --policy runs/ptp --store stores/square-long (a trained
    /// stage-2 policy: live frames through its cache entry's encoder, self-verified samples)
    Eval(eval::Args),
    /// The paper's comparison end to end on a dataset ptpdata collects: h2 vs h16 without and
    /// with PTP (and an under-trained PTP checkpoint), offline decision accuracy on held-out
    /// demonstrations and closed-loop success with 1 and 8 samples; results.{json,md,png}.
    /// Resumable: rerunning skips finished steps.
    ///
    /// Example: ptpdata experiment square-long --obs lowdim --quick --out exp-quick
    Experiment(experiment::Args),
    /// Write a store back out as a LeRobot v3.0 dataset (videos encoded) or a robomimic HDF5 file.
    ///
    /// Example: ptpdata export stores/square --to lerobot-v3 exports/square
    Export(export::Args),
    /// Describe a store: features, episodes, frames, size, sources, splits.
    ///
    /// Example: ptpdata info stores/square --json
    Info(info::Args),
    /// Re-read every file of a store and check hashes, lengths, frame order and NaN/Inf.
    ///
    /// Example: ptpdata validate stores/square
    Validate(validate::Args),
    /// Show the training windows (anchor, rows, pad masks) the sampler makes from a store.
    ///
    /// Example: ptpdata sample stores/square --n-obs 16 --horizon 32 --show 3
    Sample(sample::Args),
    /// Print the per-feature statistics (min, max, mean, std, quantiles) of a store.
    ///
    /// Example: ptpdata stats stores/square --json
    Stats(stats::Args),
    /// Generate a small robomimic-format dataset (two 84x84 cameras + low-dim), ingest it, show it.
    ///
    /// Example: ptpdata demo --out ptpdata-demo
    Demo(demo::Args),
    /// Build, list, verify and garbage-collect frame-embedding caches keyed by encoder checkpoint.
    ///
    /// Example: ptpdata cache --encoder enc.pt stores/square
    Cache(cache::Args),
    /// Train policies: stage 1 (encoder), stage 2 (PTP decoder on a cache), end-to-end baseline.
    ///
    /// Example: ptpdata train decoder stores/square --cache 3fa4 --out runs/ptp
    #[command(subcommand)]
    Train(train::TrainCommand),
    /// Self-verified inference of a stage-2 policy at one step of a recorded episode.
    ///
    /// Example: ptpdata predict runs/ptp --store stores/square --episode 3 --t 40 --samples 8
    Predict(predict::Args),
    /// Inspect MCAP recordings: channels, schemas, counts, rates; the raw record stream.
    ///
    /// Example: ptpdata mcap info robot.mcap
    #[command(subcommand)]
    Mcap(mcap::McapCommand),
    /// Look at an episode (cameras, state, actions on one timeline), a cache entry (embedding
    /// norm, 2-D projection) or an eval run (outcomes per episode) in the rerun viewer (.rrd),
    /// or as a PNG summary (--png).
    ///
    /// Example: ptpdata view stores/square --episode 3 --spawn
    View(view::Args),
    /// Benchmarks that print ptpdata's numbers next to a reference, with the ratio.
    ///
    /// Example: ptpdata bench ingest
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell).
    ///
    /// Example: ptpdata completions bash > ~/.local/share/bash-completion/completions/ptpdata
    Completions(completions::Args),
    /// Write the manual pages (roff): `ptpdata.1` and one per subcommand, into a directory, or the
    /// top-level page to standard output.
    ///
    /// Example: ptpdata man --out man/ && man -l man/ptpdata.1
    Man(completions::ManArgs),
}

impl Cli {
    /// Whether the command ingests (and benefits from a heap that keeps freed episode buffers;
    /// training commands do not: libtorch's large tensors would then stay resident).
    #[cfg_attr(not(all(target_os = "linux", target_env = "gnu")), allow(dead_code))]
    pub fn ingests(&self) -> bool {
        matches!(
            self.command,
            Command::Ingest(_) | Command::Demo(_) | Command::Bench(bench::BenchCommand::Ingest(_))
        )
    }

    /// Runs the chosen subcommand and returns the exit code.
    /// How many `-v` were given.
    pub fn verbosity(&self) -> u8 {
        self.verbose
    }

    pub fn run(self) -> anyhow::Result<i32> {
        match self.command {
            Command::Ingest(a) => a.run(),
            Command::Commit(a) => a.run(),
            Command::Gc(a) => a.run(),
            Command::Export(a) => a.run(),
            Command::Collect(c) => c.run(),
            Command::Eval(a) => a.run(),
            Command::Experiment(a) => a.run(),
            Command::Info(a) => a.run(),
            Command::Validate(a) => a.run(),
            Command::Stats(a) => a.run(),
            Command::Sample(a) => a.run(),
            Command::Demo(a) => a.run(),
            Command::Cache(a) => a.run(&[&ptpdata_trainer::stage1::Stage1Loader]),
            Command::Train(t) => t.run(),
            Command::Predict(a) => a.run(),
            Command::Mcap(m) => m.run(),
            Command::View(a) => a.run(),
            Command::Bench(b) => b.run(),
            Command::Completions(a) => a.run(Self::command()),
            Command::Man(a) => a.run(Self::command()),
        }
    }
}
