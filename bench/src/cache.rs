//! `ptpdata bench cache`: the full cache build against the bare encoder forward on the same
//! batches, bytes on disk, and how the sampler reads the result (mmap vs decoded shards).

use clap::builder::TypedValueParser as _;
use std::path::PathBuf;
use std::time::Instant;

use crate::Context;
use ptpdata_cache_store::tch::{self, nn};
use ptpdata_cache_store::{
    build, for_each_batch, Access, BuildOptions, CacheEntry, EncoderSpec, ImageInput,
};
use ptpdata_ingest::synth::{write_robomimic, SynthSpec};
use ptpdata_ingest::IngestOptions;
use ptpdata_sampler::{Order, WindowSpec};
use ptpdata_schemas::{Store, WriteMode};
use ptpdata_trainer::models::{Backbone, EncoderConfig, ObsEncoder};
use serde::Serialize;

use crate::output::{human_bytes, print_json};

/// Arguments of `ptpdata bench cache`.
#[derive(clap::Args, Debug)]
pub struct CacheBench {
    /// Frames of the generated store (two 84x84 cameras + low-dim, robomimic layout).
    #[arg(long, default_value_t = 2000)]
    pub frames: usize,
    /// Encoder trunk: resnet18 (the paper's) or small-cnn.
    #[arg(long, default_value = "resnet18", value_parser = clap::builder::PossibleValuesParser::new(Backbone::NAMES).try_map(|s| s.parse::<Backbone>()))]
    pub backbone: Backbone,
    /// Frames per forward pass.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    /// Threads (libtorch and preprocessing); default: all cores.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Seconds of sampling per sampler backend.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Working directory (store, encoder, cache).
    #[arg(long, default_value = ".cache/bench-cache")]
    pub dir: PathBuf,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct SamplerRead {
    access: String,
    open_seconds: f64,
    windows_per_s: f64,
}

#[derive(Serialize)]
struct Results {
    frames: u64,
    backbone: Backbone,
    batch: usize,
    threads: usize,
    embedding_dim: usize,
    build_seconds: f64,
    build_frames_per_s: f64,
    build_forward_seconds: f64,
    forward_seconds: f64,
    forward_frames_per_s: f64,
    ratio: f64,
    cache_bytes: u64,
    raw_image_bytes: u64,
    store_bytes: u64,
    sampler: Vec<SamplerRead>,
}

const CAMS: [&str; 2] = ["obs.agentview_image", "obs.robot0_eye_in_hand_image"];
const LOWDIM: [&str; 3] = [
    "obs.robot0_eef_pos",
    "obs.robot0_eef_quat",
    "obs.robot0_gripper_qpos",
];

/// Asks the kernel to drop the entry's files from the page cache, so that opening measures the
/// disk read a fresh process pays (best effort: `posix_fadvise(DONTNEED)`; platforms without it,
/// macOS among them, measure a warm page cache instead).
#[cfg(not(target_os = "linux"))]
fn drop_page_cache(_entry: &CacheEntry) {}

/// Asks the kernel to drop the entry's files from the page cache, so that opening measures the
/// disk read a fresh process pays (best effort: `posix_fadvise(DONTNEED)`).
#[cfg(target_os = "linux")]
fn drop_page_cache(entry: &CacheEntry) {
    use std::os::fd::AsRawFd;
    let files = entry
        .manifest
        .shards
        .iter()
        .map(|s| s.path.clone())
        .chain([entry.manifest.raw.path.clone()]);
    for f in files {
        if let Ok(f) = std::fs::File::open(entry.dir.join(f)) {
            // SAFETY: advisory call on a descriptor we own.
            unsafe { libc::posix_fadvise(f.as_raw_fd(), 0, 0, libc::POSIX_FADV_DONTNEED) };
        }
    }
}

/// The generated store of the cache and train benchmarks: `frames` frames of two 84x84 cameras
/// and low-dim observations (robomimic layout, 100-frame demos), in `dir/store` (reused).
pub(crate) fn bench_store(dir: &std::path::Path, frames: usize) -> crate::Result<Store> {
    let store_dir = dir.join("store");
    if let Ok(s) = Store::open(&store_dir) {
        if s.manifest().num_frames as usize == frames {
            return Ok(s);
        }
    }
    std::fs::create_dir_all(dir)?;
    let len = 100;
    let episodes = frames.div_ceil(len);
    let spec = SynthSpec {
        episodes,
        min_len: len,
        max_len: len,
        ..SynthSpec::default()
    };
    let src = dir.join("source.hdf5");
    eprintln!(
        "generating {} ({episodes} demos x {len} frames, two 84x84 cameras) …",
        src.display()
    );
    write_robomimic(&src, &spec).with_context(|| format!("cannot write {}", src.display()))?;
    let opts = IngestOptions {
        mode: WriteMode::Overwrite,
        ..IngestOptions::default()
    };
    ptpdata_ingest::ingest(&src, &store_dir, &opts, &ptpdata_ingest::NoProgress)?;
    let _ = std::fs::remove_file(&src);
    Ok(Store::open(&store_dir)?)
}

/// The paper's encoder inputs: both cameras centre-cropped to 76x76, and the 9 low-dim values
/// either passed to the module (`lowdim_input`) or appended after its output.
pub(crate) fn paper_spec(output_dim: Option<usize>, lowdim_input: bool) -> EncoderSpec {
    let low: Vec<String> = LOWDIM.iter().map(|s| s.to_string()).collect();
    EncoderSpec {
        images: CAMS
            .iter()
            .map(|c| ImageInput {
                feature: c.to_string(),
                resize: None,
                crop: Some([76, 76]),
                mean: None,
                std: None,
            })
            .collect(),
        lowdim: if lowdim_input { low.clone() } else { vec![] },
        append: if lowdim_input { vec![] } else { low },
        output_dim,
    }
}

impl CacheBench {
    fn sampler_reads(
        &self,
        store: &Store,
        entry: &CacheEntry,
        what: &str,
    ) -> crate::Result<Vec<SamplerRead>> {
        let order = Order {
            batch_size: 64,
            seed: Some(1),
            rank: 0,
            world_size: 1,
            drop_last: true,
        };
        let mut out = Vec::new();
        for (access, name) in [
            (Access::Mmap, "mmap embeddings.bin"),
            (Access::InMemory, "decode parquet shards"),
        ] {
            let t = Instant::now();
            let s = ptpdata_cache_store::cached_sampler(
                store,
                entry,
                WindowSpec::PTP_LONG,
                "actions",
                &ptpdata_sampler::Selection::All,
                access,
            )?;
            let open_seconds = t.elapsed().as_secs_f64();
            let (n, secs) = crate::sampler::one_thread(&s, order, self.seconds);
            out.push(SamplerRead {
                access: format!("{name}{what}"),
                open_seconds,
                windows_per_s: n as f64 / secs,
            });
        }
        Ok(out)
    }

    pub fn run(&self) -> crate::Result<i32> {
        let threads = self
            .threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        tch::set_num_threads(threads as i32);
        tch::set_num_interop_threads(1);
        let store = bench_store(&self.dir, self.frames)?;
        let frames = store.manifest().num_frames;

        // the paper's encoder: per camera a ResNet-18 (GroupNorm, spatial softmax) on 76x76
        // crops, 64-d each, + 9 low-dim values = 137-d embeddings
        tch::manual_seed(0);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let cfg = EncoderConfig {
            backbone: self.backbone,
            ..EncoderConfig::paper(2, 0)
        };
        let enc = ObsEncoder::new(&vs.root(), cfg);
        let ckpt = self
            .dir
            .join(format!("encoder-{:?}.pt", self.backbone).to_lowercase());
        enc.trace(&vs)?.save(&ckpt)?;
        let spec = paper_spec(Some(128), false);

        // 1. the full build, from an empty cache
        let _ = std::fs::remove_dir_all(store.root().join("cache"));
        let mut encoder = ptpdata_cache_store::open_encoder(
            ckpt.to_str().context("non-UTF-8 path")?,
            Some(spec.clone()),
            tch::Device::Cpu,
            &[],
        )?;
        // warm libtorch up (first-call allocations, kernel selection) so neither side pays it
        for_each_batch(&store, &spec, self.batch, threads, 1, &mut |b| {
            encoder.encode(b).map(|_| ())
        })?;
        eprintln!(
            "full cache build of {frames} frames ({:?}, batch {}, {threads} threads) …",
            self.backbone, self.batch
        );
        let opts = BuildOptions {
            batch: self.batch,
            threads,
            ..BuildOptions::default()
        };
        let report = build(&store, encoder.as_mut(), &opts, &mut |_| {})?;

        // 2. the bare forward on the same batches (preparing them is not timed)
        eprintln!("bare encoder forward on the same batches …");
        let mut forward = 0.0;
        for_each_batch(&store, &spec, self.batch, threads, u64::MAX, &mut |b| {
            let t = Instant::now();
            let out = encoder.encode(b)?;
            forward += t.elapsed().as_secs_f64();
            std::hint::black_box(out);
            Ok(())
        })?;

        // 3. reading caches back through the sampler: this one, and a 64k-frame 137-d one (an
        //    identity cache over the sampler benchmark's store), where loading starts to matter
        let entry = CacheEntry::open(&store, &report.key)?;
        let mut sampler = self.sampler_reads(&store, &entry, "")?;
        let big_dir = self.dir.join("sampler-store");
        let big_frames = (crate::sampler::EPISODES * crate::sampler::LEN) as u64;
        if Store::open(&big_dir)
            .map(|s| s.manifest().num_frames != big_frames)
            .unwrap_or(true)
        {
            eprintln!(
                "generating {} ({big_frames} frames of 137-d embeddings) …",
                big_dir.display()
            );
            crate::sampler::make_store(&big_dir)?;
        }
        let big = Store::open(&big_dir)?;
        let mut id = ptpdata_cache_store::open_encoder(
            "identity",
            Some(EncoderSpec {
                append: vec!["obs.embedding".into()],
                ..EncoderSpec::default()
            }),
            tch::Device::Cpu,
            &[],
        )?;
        let r = build(
            &big,
            id.as_mut(),
            &BuildOptions {
                batch: 4096,
                ..opts.clone()
            },
            &mut |_| {},
        )?;
        let big_entry = CacheEntry::open(&big, &r.key)?;
        drop_page_cache(&big_entry);
        sampler.extend(self.sampler_reads(&big, &big_entry, ", 64k frames")?);

        let image_bytes: u64 = store
            .manifest()
            .features
            .iter()
            .filter(|f| f.is_image())
            .map(|f| f.frame_bytes() as u64)
            .sum::<u64>()
            * frames;
        let r = Results {
            frames,
            backbone: self.backbone,
            batch: self.batch,
            threads,
            embedding_dim: report.embedding_dim,
            build_seconds: report.seconds,
            build_frames_per_s: frames as f64 / report.seconds,
            build_forward_seconds: report.forward_seconds,
            forward_seconds: forward,
            forward_frames_per_s: frames as f64 / forward,
            ratio: forward / report.seconds,
            cache_bytes: report.bytes,
            raw_image_bytes: image_bytes,
            store_bytes: store.size_on_disk(),
            sampler,
        };
        if self.json {
            print_json(&r)?;
        } else {
            println!("cache build, {} frames, {:?} encoder x 2 cameras, {}-d embeddings, batch {}, {} threads", r.frames, r.backbone, r.embedding_dim, r.batch, r.threads);
            println!("  full build (read + preprocess + forward + write)  {:>8.1} frames/s  ({:.1} s, {:.1} s of it in forward passes)", r.build_frames_per_s, r.build_seconds, r.build_forward_seconds);
            println!(
                "  bare encoder forward, same batches                {:>8.1} frames/s  ({:.1} s)",
                r.forward_frames_per_s, r.forward_seconds
            );
            println!(
                "  ratio build / bare forward                        {:>8.1} %   (target >= 90 %)",
                r.ratio * 100.0
            );
            println!("  on disk: cache {} (shards + raw) vs raw images {} ({:.2} %); the store itself {}", human_bytes(r.cache_bytes), human_bytes(r.raw_image_bytes), 100.0 * r.cache_bytes as f64 / r.raw_image_bytes as f64, human_bytes(r.store_bytes));
            println!(
                "sampler over the cache (n_obs 16, horizon 32, batch 64, random order, one thread)"
            );
            for s in &r.sampler {
                println!(
                    "  {:<36} open {:>7.3} s   {:>10.0} windows/s",
                    s.access, s.open_seconds, s.windows_per_s
                );
            }
        }
        Ok(0)
    }
}
