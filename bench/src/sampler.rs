//! `ptpdata bench sampler`.

use std::path::PathBuf;
use std::process::Command;
use std::sync::Arc;
use std::time::Instant;

use crate::{bail, Context};
use ptpdata_sampler::{
    Batch, Order, Precision, Prefetch, Sampler, Selection, StreamingSampler, WindowSpec,
};
use ptpdata_schemas::{
    DType, DatasetMeta, EpisodeData, EpisodeInfo, Feature, FeatureKind, StatsBuilder, Store,
    StoreWriter, Values, WriteMode, WriterOptions,
};
use serde::Serialize;

use crate::output::print_json;

/// The Python references of the sampler bench, embedded so that it works from any directory.
const SAMPLER_REFERENCE_PY: &str = include_str!("../sampler_reference.py");

#[derive(clap::Args, Debug)]
pub struct SamplerBench {
    /// Seconds each contender runs.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    /// Where the generated store goes (reused between runs).
    #[arg(long, default_value = ".cache/bench")]
    pub dir: PathBuf,
    /// Python with numpy + pyarrow (default: .venv/bin/python, made by scripts/setup.sh).
    #[arg(long, env = "PTPDATA_PYTHON", default_value = ".venv/bin/python")]
    pub python: PathBuf,
    /// Prefetch workers of the all-cores run (default: one per core).
    #[arg(long)]
    pub workers: Option<usize>,
    /// Print the results as JSON.
    #[arg(long)]
    pub json: bool,
}

pub(crate) const EPISODES: usize = 320;
pub(crate) const LEN: usize = 200;
const EMB: usize = 137;
const ACT: usize = 7;

/// splitmix64 for the synthetic embeddings.
fn noise(state: &mut u64) -> f32 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32 - 0.5
}

pub(crate) fn make_store(path: &std::path::Path) -> crate::Result<()> {
    let features = vec![
        Feature {
            name: "obs.embedding".into(),
            dtype: DType::Float32,
            shape: vec![EMB],
            kind: FeatureKind::State,
        },
        Feature {
            name: "actions".into(),
            dtype: DType::Float32,
            shape: vec![ACT],
            kind: FeatureKind::Action,
        },
    ];
    let w = StoreWriter::create(
        path,
        features.clone(),
        WriteMode::Overwrite,
        WriterOptions::default(),
    )?;
    let mut pw = w.part_writer(0)?;
    let mut stats = StatsBuilder::new(&features);
    let mut st = 7u64;
    for e in 0..EPISODES {
        let data = EpisodeData {
            len: LEN,
            columns: vec![
                Values::Float32((0..LEN * EMB).map(|_| noise(&mut st)).collect()),
                Values::Float32((0..LEN * ACT).map(|_| noise(&mut st)).collect()),
            ],
            timestamps: None,
        };
        stats.add_episode(e as u64, &data);
        pw.write_episode(
            EpisodeInfo {
                episode_index: e as u64,
                source_name: format!("episode_{e}"),
                splits: vec![],
                metadata: "{}".into(),
            },
            data,
        )?;
    }
    w.commit(
        vec![pw.finish(stats)?],
        DatasetMeta {
            dataset_name: "bench-sampler".into(),
            ..DatasetMeta::default()
        },
    )?;
    Ok(())
}

#[derive(Clone, Copy, Serialize)]
struct Rate {
    windows_per_second: f64,
    gb_per_second: f64,
}

#[derive(Serialize)]
struct SamplerResult {
    frames: usize,
    windows: usize,
    bytes_per_window: usize,
    cores: usize,
    ptpdata_one_thread: Rate,
    ptpdata_all_cores: Rate,
    ptpdata_one_thread_f16: Rate,
    dp_port_python: Rate,
    numpy_gather_python: Rate,
    ptpdata_streaming_one_thread: Rate,
    pyarrow_read_same_shards: Rate,
    memcpy_one_thread: Rate,
    memcpy_all_cores: Rate,
    ratio_one_thread_vs_numpy_gather: f64,
    ratio_one_thread_vs_dp_port: f64,
    scaling_all_cores: f64,
    fraction_of_memcpy_all_cores: f64,
    ratio_streaming_vs_pyarrow_read: f64,
}

fn rate(windows: f64, secs: f64, bytes: usize) -> Rate {
    Rate {
        windows_per_second: windows / secs,
        gb_per_second: windows * bytes as f64 / secs / 1e9,
    }
}

/// memcpy of `batch` random `block`-byte runs from a table larger than the caches.
fn memcpy_rate(threads: usize, seconds: f64, block: usize) -> Rate {
    let table = vec![1u8; 512 << 20];
    let n_blocks = table.len() / block;
    let total: u64 = std::thread::scope(|s| {
        let hs: Vec<_> = (0..threads)
            .map(|t| {
                let table = &table;
                s.spawn(move || {
                    let mut dst = vec![0u8; 64 * block];
                    let mut st = t as u64 + 1;
                    let t0 = Instant::now();
                    let mut n = 0u64;
                    while t0.elapsed().as_secs_f64() < seconds {
                        for k in 0..64 {
                            let b = ((noise(&mut st) + 0.5) * n_blocks as f32) as usize % n_blocks;
                            dst[k * block..(k + 1) * block]
                                .copy_from_slice(&table[b * block..(b + 1) * block]);
                        }
                        std::hint::black_box(&dst);
                        n += 64;
                    }
                    n
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap_or(0)).sum()
    });
    rate(total as f64, seconds, block)
}

/// Fills batches of `order` on this thread for `seconds`: (windows, elapsed seconds).
pub(crate) fn one_thread(sampler: &Sampler, order: Order, seconds: f64) -> (usize, f64) {
    let mut batch = Batch::default();
    let (t0, mut n) = (Instant::now(), 0usize);
    for epoch in 0.. {
        for ids in order
            .epoch(sampler.len(), epoch)
            .chunks(order.batch_size.max(1))
        {
            sampler.fill_batch(ids, &mut batch);
            std::hint::black_box(&batch);
            n += ids.len();
            if t0.elapsed().as_secs_f64() > seconds {
                return (n, t0.elapsed().as_secs_f64());
            }
        }
    }
    unreachable!("the epoch loop only ends by returning")
}

impl SamplerBench {
    pub fn run(&self) -> crate::Result<i32> {
        if !self.python.exists() {
            bail!(
                "{} not found: run scripts/setup.sh --dev (it makes the project venv with the references) or pass --python",
                self.python.display()
            );
        }
        std::fs::create_dir_all(&self.dir)?;
        let store_dir = self.dir.join("sampler-store");
        if Store::open(&store_dir)
            .map(|s| s.manifest().num_frames as usize != EPISODES * LEN)
            .unwrap_or(true)
        {
            eprintln!("generating {} ({EPISODES} episodes x {LEN} frames, {EMB}-d f32 embeddings, {ACT}-d actions) …", store_dir.display());
            make_store(&store_dir)?;
        }
        let store = Store::open(&store_dir)?;
        let spec = WindowSpec::PTP_LONG;
        let sampler = Arc::new(Sampler::from_store(
            &store,
            spec,
            &["obs.embedding".into()],
            "actions",
            &Selection::All,
        )?);
        let bytes = (spec.n_obs * EMB + spec.horizon * ACT) * 4;
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let order = Order {
            batch_size: 64,
            seed: Some(1),
            rank: 0,
            world_size: 1,
            drop_last: true,
        };

        eprintln!("ptpdata, one thread …");
        let (n, secs) = one_thread(&sampler, order, self.seconds);
        let one = rate(n as f64, secs, bytes);

        eprintln!("ptpdata, one thread, f16 columns …");
        let half = Sampler::from_store_as(
            &store,
            spec,
            &["obs.embedding".into()],
            "actions",
            &Selection::All,
            Precision::F16,
        )?;
        let (n, secs) = one_thread(&half, order, self.seconds);
        // the observation rows are read as f16: half their bytes
        let one_f16 = rate(n as f64, secs, bytes - spec.n_obs * EMB * 2);

        eprintln!(
            "ptpdata, {} prefetch workers …",
            self.workers.unwrap_or(cores)
        );
        let workers = self.workers.unwrap_or(cores);
        let mut pf = Prefetch::start(sampler.clone(), order, None, workers, 2);
        let _ = pf.next();
        let (t0, mut n) = (Instant::now(), 0usize);
        while let Some((_, b)) = pf.next() {
            n += b.size;
            pf.recycle(b);
            if t0.elapsed().as_secs_f64() > self.seconds {
                break;
            }
        }
        let all = rate(n as f64, t0.elapsed().as_secs_f64(), bytes);
        drop(pf);

        eprintln!("ptpdata streaming from the parquet parts (64 MiB shuffle buffer) …");
        let streaming = StreamingSampler::new(
            &store,
            spec,
            &["obs.embedding".into()],
            "actions",
            &Selection::All,
            64 << 20,
            1,
        )?;
        let (t0, mut n, mut epochs) = (Instant::now(), 0u64, 0u64);
        while epochs < 2 || t0.elapsed().as_secs_f64() < self.seconds {
            n += streaming
                .epoch(epochs, 64, |b| {
                    std::hint::black_box(b);
                })?
                .windows;
            epochs += 1;
        }
        let stream = rate(n as f64, t0.elapsed().as_secs_f64(), bytes);

        eprintln!("memcpy …");
        let m1 = memcpy_rate(1, self.seconds.min(2.0), bytes);
        let mn = memcpy_rate(cores, self.seconds.min(2.0), bytes);

        eprintln!("python references …");
        let script = self.dir.join("sampler_reference.py");
        std::fs::write(&script, SAMPLER_REFERENCE_PY)?;
        let mut cmd = Command::new(&self.python);
        cmd.arg(&script)
            .arg(&store_dir)
            .args(["obs.embedding", "actions"])
            .args([
                spec.n_obs.to_string(),
                spec.horizon.to_string(),
                spec.pad_before.to_string(),
                spec.pad_after.to_string(),
                self.seconds.to_string(),
            ]);
        let (_, out) = crate::process::timed(&mut cmd)?;
        let v: serde_json::Value = serde_json::from_str(out.trim())
            .with_context(|| format!("reference printed {out:?}"))?;
        crate::ensure!(
            v["windows"].as_u64() == Some(sampler.len() as u64),
            "reference made {} windows, ptpdata {}",
            v["windows"],
            sampler.len()
        );
        let dp = rate(
            v["dp_port_windows_per_second"].as_f64().unwrap_or(0.0),
            1.0,
            bytes,
        );
        let np = rate(
            v["numpy_gather_windows_per_second"].as_f64().unwrap_or(0.0),
            1.0,
            bytes,
        );
        let pa_read = rate(
            sampler.len() as f64,
            v["pyarrow_read_seconds"].as_f64().unwrap_or(f64::INFINITY),
            bytes,
        );

        let res = SamplerResult {
            frames: EPISODES * LEN,
            windows: sampler.len(),
            bytes_per_window: bytes,
            cores,
            ptpdata_one_thread: one,
            ptpdata_all_cores: all,
            ptpdata_one_thread_f16: one_f16,
            dp_port_python: dp,
            numpy_gather_python: np,
            ptpdata_streaming_one_thread: stream,
            pyarrow_read_same_shards: pa_read,
            memcpy_one_thread: m1,
            memcpy_all_cores: mn,
            ratio_one_thread_vs_numpy_gather: one.windows_per_second / np.windows_per_second,
            ratio_one_thread_vs_dp_port: one.windows_per_second / dp.windows_per_second,
            scaling_all_cores: all.windows_per_second / one.windows_per_second,
            fraction_of_memcpy_all_cores: all.gb_per_second / mn.gb_per_second,
            ratio_streaming_vs_pyarrow_read: stream.windows_per_second / pa_read.windows_per_second,
        };
        if self.json {
            print_json(&res)?;
            return Ok(0);
        }
        println!(
            "bench sampler: n_obs 16, horizon 32, {EMB}-d f32 obs + {ACT}-d actions ({bytes} B a window), batch 64, random order, {} frames, {} windows, {cores} cores",
            res.frames, res.windows
        );
        println!("  {:34} {:>14} {:>10}", "", "windows/s", "GB/s");
        for (name, r) in [
            ("ptpdata (1 thread)".to_string(), &one),
            (
                format!(
                    "ptpdata ({} workers, prefetch)",
                    self.workers.unwrap_or(cores)
                ),
                &all,
            ),
            ("ptpdata (1 thread, f16 obs table)".to_string(), &one_f16),
            ("python DP SequenceSampler port".to_string(), &dp),
            ("python vectorized numpy gather".to_string(), &np),
            ("ptpdata streaming (1 thread)".to_string(), &stream),
            ("pyarrow read of the same shards".to_string(), &pa_read),
            ("memcpy (1 thread)".to_string(), &m1),
            (format!("memcpy ({cores} threads)"), &mn),
        ] {
            println!(
                "  {name:34} {:>14.0} {:>10.2}",
                r.windows_per_second, r.gb_per_second
            );
        }
        println!(
            "  ratios: 1 thread vs numpy gather {:.2}x (target >= 1), vs DP port {:.1}x; {cores} workers scale {:.2}x and reach {:.0} % of memcpy",
            res.ratio_one_thread_vs_numpy_gather,
            res.ratio_one_thread_vs_dp_port,
            res.scaling_all_cores,
            100.0 * res.fraction_of_memcpy_all_cores
        );
        println!(
            "  streaming from zstd parquet: {:.2}x a pyarrow read of the same shards (pyarrow's figure is windows per second of reading alone)",
            res.ratio_streaming_vs_pyarrow_read
        );
        Ok(0)
    }
}
