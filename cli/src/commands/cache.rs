//! `ptpdata cache`: build, list, verify and garbage-collect embedding caches of a store.

use crate::choices::choices;
use std::path::PathBuf;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use ptpdata_cache_store::encoder::parse_device;
use ptpdata_cache_store::{
    BuildOptions, BuildOutcome, CacheEntry, EmbeddingDtype, EncoderLoader, EncoderSpec, ImageInput,
};
use ptpdata_schemas::Store;

use crate::util::{human_bytes, print_json, ByteBar};

/// Arguments of `ptpdata cache`.
#[derive(clap::Args, Debug)]
#[command(
    args_conflicts_with_subcommands = true,
    subcommand_negates_reqs = true,
    after_help = "\
The key is blake3 of the checkpoint bytes + the canonical preprocessing JSON + the store's content
hash: the same encoder on the same store is a cache hit; a store that gained episodes gets a new
entry that re-uses the old one's shards and encodes only the new episodes; another checkpoint gets
an entry beside the old one. A killed build resumes where it stopped on the next run.

The encoder's input spec comes from --spec, from the flags below, or from the JSON beside the
checkpoint (enc.pt -> enc.json). See `docs/cache-format.md`.

Examples:
  ptpdata cache --encoder enc.pt stores/square
  ptpdata cache --encoder enc.pt stores/square --image-keys obs.agentview_image,obs.robot0_eye_in_hand_image \\
      --crop 76x76 --append-keys obs.robot0_eef_pos,obs.robot0_eef_quat,obs.robot0_gripper_qpos
  ptpdata cache --encoder identity stores/lift --lowdim-keys obs.object,obs.robot0_eef_pos
  ptpdata cache list stores/square
  ptpdata cache verify stores/square 3fa4
  ptpdata cache gc stores/square --keep 3fa4"
)]
pub struct Args {
    #[command(subcommand)]
    command: Option<CacheCommand>,
    #[command(flatten)]
    build: BuildArgs,
}

#[derive(clap::Subcommand, Debug)]
enum CacheCommand {
    /// List the cache entries of a store (complete, stale, or building/interrupted).
    List {
        /// The store directory.
        store: PathBuf,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
    /// Recompute every hash of an entry and check that it covers the store's frames (exit 1 on
    /// problems).
    Verify {
        /// The store directory.
        store: PathBuf,
        /// Key or key prefix (default: every entry).
        key: Option<String>,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
    /// Remove stale entries (built for older store contents) and interrupted builds; with --keep,
    /// remove every entry but the kept ones.
    Gc {
        /// The store directory.
        store: PathBuf,
        /// Keys (or prefixes) to keep.
        #[arg(long, num_args = 1..)]
        keep: Vec<String>,
        /// Only report what would be removed.
        #[arg(long)]
        dry_run: bool,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
}

/// Building an entry.
#[derive(clap::Args, Debug)]
struct BuildArgs {
    /// The encoder: a TorchScript checkpoint (.pt), a ptpdata stage-1 checkpoint, or `identity`
    /// (the embedding is the --lowdim-keys concatenated).
    #[arg(long, required = true)]
    encoder: Option<String>,
    /// The store directory.
    #[arg(required = true)]
    store: Option<PathBuf>,
    /// Input spec JSON (overrides the one beside the checkpoint).
    #[arg(long, conflicts_with_all = ["image_keys", "lowdim_keys"])]
    spec: Option<PathBuf>,
    /// Image features passed to the encoder, in argument order.
    #[arg(long, value_delimiter = ',')]
    image_keys: Vec<String>,
    /// Low-dim features passed to the encoder as one concatenated tensor after the images (for
    /// `identity`: the features that make the embedding).
    #[arg(long, value_delimiter = ',')]
    lowdim_keys: Vec<String>,
    /// Low-dim features concatenated after the encoder's output.
    #[arg(long, value_delimiter = ',')]
    append_keys: Vec<String>,
    /// Resize images to HxW (bilinear) before cropping.
    #[arg(long, value_parser = crate::choices::parse_hw)]
    resize: Option<[usize; 2]>,
    /// Centre-crop images to HxW.
    #[arg(long, value_parser = crate::choices::parse_hw)]
    crop: Option<[usize; 2]>,
    /// Pixel normalisation after scaling to [0, 1]: none or imagenet.
    #[arg(long, default_value = "none", value_parser = ["none", "imagenet"])]
    normalize: String,
    /// Width of the encoder output (checked against the module; default: read off a probe).
    #[arg(long)]
    output_dim: Option<usize>,
    /// Frames per forward pass.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Storage dtype of the embeddings: f32 or f16.
    #[arg(long, default_value = "f32", value_parser = choices::<EmbeddingDtype>(EmbeddingDtype::NAMES))]
    dtype: EmbeddingDtype,
    /// cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Threads (libtorch intra-op and preprocessing); default: all cores.
    #[arg(long)]
    threads: Option<usize>,
    /// Encode only shard I of N (from 0) of the store's row groups into the entry's shared
    /// staging; the shard that finds every row group staged finalises the entry (the same entry
    /// one process builds). For N processes or machines sharing the store's file system.
    #[arg(long, value_name = "I/N")]
    shard: Option<ptpdata_schemas::shard::ShardSpec>,
    /// Print the build report as JSON.
    #[arg(long)]
    json: bool,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

impl BuildArgs {
    /// The spec from the flags, if any was given.
    fn flag_spec(&self) -> anyhow::Result<Option<EncoderSpec>> {
        if let Some(p) = &self.spec {
            return Ok(Some(EncoderSpec::read(p)?));
        }
        if self.image_keys.is_empty() && self.lowdim_keys.is_empty() && self.append_keys.is_empty()
        {
            anyhow::ensure!(
                self.resize.is_none() && self.crop.is_none() && self.output_dim.is_none(),
                "--resize/--crop/--output-dim need --image-keys"
            );
            return Ok(None);
        }
        let mut like = ImageInput {
            feature: String::new(),
            resize: self.resize,
            crop: self.crop,
            mean: None,
            std: None,
        };
        if self.normalize == "imagenet" {
            like = like.imagenet();
        }
        Ok(Some(EncoderSpec {
            images: self
                .image_keys
                .iter()
                .map(|f| ImageInput::like(f, &like))
                .collect(),
            lowdim: self.lowdim_keys.clone(),
            append: self.append_keys.clone(),
            output_dim: self.output_dim,
        }))
    }

    fn run(&self, loaders: &[&dyn EncoderLoader]) -> anyhow::Result<i32> {
        let (Some(encoder), Some(store_dir)) = (&self.encoder, &self.store) else {
            anyhow::bail!("give --encoder CKPT and the store");
        };
        let store = Store::open(store_dir)?;
        let threads = crate::util::threads(self.threads);
        ptpdata_cache_store::tch::set_num_threads(threads as i32);
        ptpdata_cache_store::tch::set_num_interop_threads(1);
        let device = parse_device(&self.device)?;
        let mut enc =
            ptpdata_cache_store::open_encoder(encoder, self.flag_spec()?, device, loaders)?;
        let bar = if self.quiet || self.json {
            ProgressBar::hidden()
        } else {
            let b = ProgressBar::new(0);
            b.set_style(
                ProgressStyle::with_template(
                    "encode [{bar:30}] {pos}/{len} frames {per_sec} {elapsed_precise} ETA {eta}",
                )
                .expect("valid template")
                .progress_chars("=> "),
            );
            b
        };
        let opts = BuildOptions {
            batch: self.batch.max(1),
            dtype: self.dtype,
            threads,
            device: self.device.clone(),
            shard: self.shard,
        };
        let report = ptpdata_cache_store::build(&store, enc.as_mut(), &opts, &mut |p| {
            bar.set_length(p.total);
            bar.set_position(p.done);
        });
        bar.finish_and_clear();
        let report = report.with_context(|| format!("cache build on {}", store_dir.display()))?;
        if self.json {
            print_json(&report)?;
        } else {
            println!("{}", report.key);
            match report.outcome {
                BuildOutcome::Hit => eprintln!(
                    "cache hit: {} frames x {} already encoded ({})",
                    report.frames,
                    report.embedding_dim,
                    report.dir.display()
                ),
                BuildOutcome::Staged => eprintln!(
                    "staged shard {}: {} frames ({} encoded, {} reused, {} resumed) in {:.1} s; the shard that completes the set finalises the entry",
                    self.shard.map(|s| s.to_string()).unwrap_or_default(),
                    report.frames,
                    report.encoded_frames,
                    report.reused_frames,
                    report.resumed_frames,
                    report.seconds
                ),
                BuildOutcome::Built => eprintln!(
                    "built {}: {} frames x {} ({} encoded at {:.0} frames/s, {} reused from older entries, {} resumed), {} on disk, {:.1} s",
                    report.dir.display(),
                    report.frames,
                    report.embedding_dim,
                    report.encoded_frames,
                    report.encoded_frames as f64 / report.seconds.max(1e-9),
                    report.reused_frames,
                    report.resumed_frames,
                    human_bytes(report.bytes),
                    report.seconds
                ),
            }
        }
        Ok(0)
    }
}

impl Args {
    /// Runs the command; `loaders` are the checkpoint formats besides TorchScript.
    pub fn run(&self, loaders: &[&dyn EncoderLoader]) -> anyhow::Result<i32> {
        match &self.command {
            None => self.build.run(loaders),
            Some(CacheCommand::List { store, json }) => {
                let store = Store::open(store)?;
                let l = ptpdata_cache_store::list(&store)?;
                if *json {
                    print_json(&l)?;
                } else if l.is_empty() {
                    eprintln!("no cache entries in {}", store.root().display());
                } else {
                    println!(
                        "{:<32}  {:<8}  {:<11}  {:>5}  {:<7}  {:>8}  {:>10}  encoder",
                        "key", "status", "kind", "dim", "dtype", "frames", "size"
                    );
                    for e in l {
                        println!(
                            "{:<32}  {:<8}  {:<11}  {:>5}  {:<7}  {:>8}  {:>10}  {}",
                            e.key,
                            e.status,
                            e.encoder_kind,
                            e.embedding_dim,
                            e.dtype.map(|d| d.name()).unwrap_or("-"),
                            e.frames,
                            human_bytes(e.bytes),
                            if e.encoder.is_empty() {
                                "-"
                            } else {
                                &e.encoder
                            }
                        );
                    }
                }
                Ok(0)
            }
            Some(CacheCommand::Verify { store, key, json }) => {
                let store = Store::open(store)?;
                let entries = match key {
                    Some(k) => vec![CacheEntry::open(&store, k)?],
                    None => ptpdata_cache_store::entry::complete_entries(
                        &ptpdata_cache_store::cache_root(&store)?,
                    )?,
                };
                let reports: Vec<_> = entries
                    .iter()
                    .map(|e| {
                        let bar = ByteBar::new(false, &format!("verify {}", e.manifest.key));
                        ptpdata_cache_store::verify_with_progress(&store, e, &bar)
                    })
                    .collect();
                let ok = reports.iter().all(|r| r.ok());
                if *json {
                    print_json(&reports)?;
                } else {
                    if reports.is_empty() {
                        eprintln!("no cache entries in {}", store.root().display());
                    }
                    for r in &reports {
                        if r.ok() {
                            println!(
                                "{}: OK ({} files, {} frames, current)",
                                r.key, r.files_checked, r.frames
                            );
                        } else {
                            println!("{}: {} problem(s)", r.key, r.problems.len());
                            for p in &r.problems {
                                println!("  {p}");
                            }
                        }
                    }
                }
                Ok(if ok { 0 } else { 1 })
            }
            Some(CacheCommand::Gc {
                store,
                keep,
                dry_run,
                json,
            }) => {
                let store = Store::open(store)?;
                let r = ptpdata_cache_store::gc(&store, keep, *dry_run)?;
                if *json {
                    print_json(&r)?;
                } else {
                    let verb = if *dry_run { "would remove" } else { "removed" };
                    for k in &r.removed {
                        println!("{verb} {k}");
                    }
                    for k in &r.removed_staging {
                        println!("{verb} interrupted build {k}");
                    }
                    eprintln!(
                        "{verb} {} entr{} and {} interrupted build(s), {} freed; kept {}",
                        r.removed.len(),
                        if r.removed.len() == 1 { "y" } else { "ies" },
                        r.removed_staging.len(),
                        human_bytes(r.bytes_freed),
                        r.kept.len()
                    );
                }
                Ok(0)
            }
        }
    }
}
