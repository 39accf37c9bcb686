//! `ptpdata bench …`: benchmarks that print ptpdata next to a named reference, in one run.

use clap::Subcommand;
use ptpdata_bench as bench;

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Ingest of a ~1 GiB robomimic image file (two 84x84 cameras, gzip chunks): ptpdata (all
    /// cores and one core) vs h5py → pyarrow parquet zstd, frames/s, ratio and peak RSS.
    Ingest(bench::ingest::IngestBench),
    /// Window sampling at n_obs 16 / horizon 32 (137-d f32 embeddings, 7-d actions, batch 64,
    /// random order, 64k frames): ptpdata on one thread and all cores vs the numpy Diffusion
    /// Policy sampler port, a vectorized numpy gather, and memcpy of the same bytes.
    Sampler(bench::sampler::SamplerBench),
    /// Embedding-cache build (ResNet-18 x 2 cameras, 76x76 crops, 137-d): full build vs the bare
    /// encoder forward on the same batches, the ratio, bytes on disk, and sampler reads of the
    /// cache (mmap vs decoded shards).
    Cache(bench::cache::CacheBench),
    /// Training step at history 16: the PTP decoder on cached embeddings vs the same decoder
    /// with the ResNet-18 encoder in the loop, same windows; step time, peak RSS, ratios.
    Train(bench::train::TrainBench),
    /// LeRobot v3.0 ingest (two AV1 96x96 cameras): ptpdata vs the ffmpeg command line decoding
    /// the same videos into raw RGB frames (the decode floor), frames/s and the ratio.
    Lerobot(bench::lerobot::LerobotBench),
    /// Diffusion Policy zarr ingest on a PushT-shaped replay buffer (float32 96x96 images holding
    /// 0..255, stored as uint8) vs the same data as robomimic HDF5, same run: seconds, peak RSS
    /// and the ratio (target: within 2x of the HDF5 path).
    Zarr(bench::zarr::ZarrBench),
    /// MCAP recordings larger than memory: `mcap info` and `ingest --mapping` on a generated
    /// ROS 2-shaped recording (raw 640x480 camera) at two sizes, several GiB; wall time and peak
    /// RSS, which should not grow with the file.
    Mcap(bench::mcap::McapBench),
    /// Scripted MuJoCo collection (aloha-return, square-long; one 84x84 camera): seconds per episode on one
    /// worker (target <= 5 s per 400 steps) and the speed-up on all cores.
    Collect(bench::collect::CollectBench),
    /// libtorch threads and OpenMP wait policy on a shared machine: the experiment's decoder
    /// step at 1 and 2 threads, default (spinning) vs passive waiting, idle and beside one busy
    /// process.
    Threads(bench::threads::ThreadsBench),
    /// A store on S3-compatible object storage vs the same store on local disk, in one run:
    /// windows/s streamed (ranged Parquet reads, bounded shuffle buffer) and cache-build frames/s
    /// with 1 vs 2 shards. Starts moto's server on loopback unless --endpoint is given.
    S3(bench::s3::S3Bench),
}

impl BenchCommand {
    pub fn run(self) -> anyhow::Result<i32> {
        Ok(match self {
            BenchCommand::Ingest(b) => b.run(),
            BenchCommand::Sampler(b) => b.run(),
            BenchCommand::S3(b) => b.run(),
            BenchCommand::Cache(b) => b.run(),
            BenchCommand::Train(b) => b.run(),
            BenchCommand::Lerobot(b) => b.run(),
            BenchCommand::Collect(b) => b.run(),
            BenchCommand::Zarr(b) => b.run(),
            BenchCommand::Mcap(b) => b.run(),
            BenchCommand::Threads(b) => b.run(),
        }?)
    }
}
