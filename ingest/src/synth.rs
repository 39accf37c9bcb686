//! Synthetic robomimic files: the embedded default dataset of `ptpdata demo`, the input of
//! `ptpdata bench ingest`, and fixtures for tests.
//!
//! The files follow robomimic's layout exactly (`data/demo_N/{actions, rewards, dones, states,
//! obs/*}`, `data.attrs.env_args`, `mask/{train,valid}`), with two cameras of smooth, moving
//! content (so gzip compresses them about as well as real renders, unlike noise), and low-dim
//! observations that are deterministic functions of the seed. Image chunks are compressed in
//! parallel with libdeflate and written with `H5Dwrite_chunk`; any HDF5 reader sees ordinary
//! gzip-chunked datasets.

use std::path::Path;

use hdf5::File;
use hdf5_sys::h5d::H5Dwrite_chunk;
use hdf5_sys::h5p::H5P_DEFAULT;
use ndarray::{Array1, Array2};
use rayon::prelude::*;

/// What to generate.
#[derive(Clone, Debug)]
pub struct SynthSpec {
    /// Number of demos.
    pub episodes: usize,
    /// Shortest demo.
    pub min_len: usize,
    /// Longest demo.
    pub max_len: usize,
    /// Square image side (84 in robomimic's image datasets).
    pub image_size: usize,
    /// Camera observation keys.
    pub cameras: Vec<String>,
    /// gzip level of the image datasets (`None`: uncompressed, contiguous).
    pub gzip: Option<u8>,
    /// Frames per image chunk.
    pub chunk_frames: usize,
    /// Demo numbers (`demo_{n}`); `None` = `0..episodes`.
    pub numbers: Option<Vec<u64>>,
    /// Write `mask/train` and `mask/valid` (every 10th demo is valid).
    pub masks: bool,
    /// Seed of all content.
    pub seed: u64,
    /// Stop adding demos once the file reaches this size (then `episodes` is an upper bound).
    pub target_file_bytes: Option<u64>,
}

impl Default for SynthSpec {
    fn default() -> Self {
        SynthSpec {
            episodes: 8,
            min_len: 40,
            max_len: 60,
            image_size: 84,
            cameras: vec!["agentview_image".into(), "robot0_eye_in_hand_image".into()],
            gzip: Some(4),
            chunk_frames: 16,
            numbers: None,
            masks: true,
            seed: 0,
            target_file_bytes: None,
        }
    }
}

/// splitmix64: a tiny, good-enough deterministic generator.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Length of demo `i` under `spec` (deterministic).
pub fn demo_len(spec: &SynthSpec, i: usize) -> usize {
    let span = spec.max_len.saturating_sub(spec.min_len) + 1;
    let mut r = Rng(spec.seed ^ (i as u64).wrapping_mul(0x51_7CC1_B727_220A));
    spec.min_len + (r.next() as usize % span)
}

/// Renders frame `t` of camera `cam` of demo `ep` (HWC, RGB).
///
/// Like a small MuJoCo render, not like noise: a wood-grain table and a backdrop under smooth
/// lighting, a moving "gripper" bar and a cube with shaded faces. gzip-4 stores it at roughly
/// the ratio of real robomimic 84×84 renders (about a third to a half of the raw bytes), so
/// inflate and zstd costs are representative.
pub fn render(spec: &SynthSpec, ep: usize, cam: usize, t: usize, out: &mut [u8]) {
    let s = spec.image_size as f64;
    let phase =
        (spec.seed as f64 * 0.37 + ep as f64 * 1.3 + cam as f64 * 2.1) % std::f64::consts::TAU;
    let tt = t as f64 * 0.05;
    let (cx, cy) = (
        s * (0.5 + 0.3 * (tt + phase).sin()),
        s * (0.55 + 0.25 * (0.7 * tt + phase).cos()),
    );
    let (bx, by) = (
        s * (0.3 + 0.1 * (ep % 5) as f64),
        s * (0.7 - 0.05 * (ep % 3) as f64),
    );
    let half = s * 0.08;
    let horizon = s * (0.35 + 0.1 * cam as f64);
    let (lx, ly) = (s * (0.5 + 0.2 * (0.3 * tt).cos()), s * 0.2);
    let n = spec.image_size;
    let shade = |c: f64, k: f64| -> u8 { (c * k).clamp(0.0, 255.0) as u8 };
    for y in 0..n {
        for x in 0..n {
            let i = (y * n + x) * 3;
            let (fx, fy) = (x as f64, y as f64);
            let d2 = ((fx - lx).powi(2) + (fy - ly).powi(2)) / (s * s);
            let light = 1.1 - 0.6 * d2.sqrt();
            let px: [u8; 3] = if (fx - cx).abs() < half * 0.5 && (fy - cy).abs() < half * 1.6 {
                let k = light * (0.8 + 0.2 * ((fx - cx) / half));
                [shade(70.0, k), shade(70.0, k), shade(80.0, k)] // gripper
            } else if (fx - bx).abs() < half && (fy - by).abs() < half {
                let k = light
                    * if fy < by - half * 0.4 {
                        1.2
                    } else {
                        0.9 + 0.1 * ((fx - bx) / half)
                    };
                [
                    shade(190.0, k),
                    shade(40.0 + cam as f64 * 20.0, k),
                    shade(35.0, k),
                ] // cube
            } else if fy < horizon {
                let g = fy / horizon;
                [
                    shade(100.0 + 40.0 * g, light),
                    shade(115.0 + 30.0 * g, light),
                    shade(150.0 + 20.0 * g, light),
                ]
            } else {
                let grain = 0.92 + 0.08 * ((fx * 0.9 + 3.0 * (fy * 0.21).sin()).sin());
                let k = light * grain;
                [shade(160.0, k), shade(125.0, k), shade(92.0, k)] // table
            };
            out[i..i + 3].copy_from_slice(&px);
        }
    }
}

/// Low-dim content of demo `ep`: (actions N×7, eef_pos N×3, eef_quat N×4, gripper N×2,
/// states N×20, rewards N, dones N). Public so tests can check ingested values.
#[allow(clippy::type_complexity)]
pub fn lowdim(
    spec: &SynthSpec,
    ep: usize,
    n: usize,
) -> (
    Array2<f64>,
    Array2<f64>,
    Array2<f64>,
    Array2<f64>,
    Array2<f64>,
    Array1<f64>,
    Array1<i64>,
) {
    let mut r = Rng(spec.seed.wrapping_mul(31).wrapping_add(ep as u64 + 7));
    let mut actions = Array2::zeros((n, 7));
    let mut pos = Array2::zeros((n, 3));
    let mut quat = Array2::zeros((n, 4));
    let mut grip = Array2::zeros((n, 2));
    let mut states = Array2::zeros((n, 20));
    let mut p = [r.unit() * 0.2 - 0.1, r.unit() * 0.2 - 0.1, 0.9];
    for t in 0..n {
        for j in 0..7 {
            actions[[t, j]] = (r.unit() * 2.0 - 1.0) * 0.5;
        }
        for j in 0..3 {
            p[j] += actions[[t, j]] * 0.01;
            pos[[t, j]] = p[j];
        }
        let a = t as f64 * 0.01;
        quat[[t, 0]] = a.cos();
        quat[[t, 3]] = a.sin();
        let g = if actions[[t, 6]] > 0.0 { 0.04 } else { 0.0 };
        grip[[t, 0]] = g;
        grip[[t, 1]] = -g;
        for j in 0..20 {
            states[[t, j]] = (t as f64 * 0.1 + j as f64).sin() + ep as f64;
        }
    }
    let rewards = Array1::from_iter((0..n).map(|t| if t + 1 == n { 1.0 } else { 0.0 }));
    let dones = Array1::from_iter((0..n).map(|t| i64::from(t + 1 == n)));
    (actions, pos, quat, grip, states, rewards, dones)
}

/// Writes a robomimic-layout HDF5 file; returns (demos, total frames).
pub fn write_robomimic(path: &Path, spec: &SynthSpec) -> hdf5::Result<(usize, u64)> {
    hdf5::silence_errors(true);
    let f = File::create(path)?;
    let data = f.create_group("data")?;
    let env_args = serde_json::json!({
        "env_name": "SynthLift",
        "type": 1,
        "env_kwargs": {"control_freq": 20, "camera_names": spec.cameras, "camera_height": spec.image_size, "camera_width": spec.image_size},
    });
    let vs = |s: &str| s.parse::<hdf5::types::VarLenUnicode>().expect("no NUL");
    data.new_attr::<hdf5::types::VarLenUnicode>()
        .create("env_args")?
        .write_scalar(&vs(&env_args.to_string()))?;
    let count = spec.numbers.as_ref().map_or(spec.episodes, |v| v.len());
    let mut numbers: Vec<u64> = Vec::new();
    let mut total = 0u64;
    let s = spec.image_size;
    for i in 0..count {
        if spec.target_file_bytes.is_some_and(|b| f.size() >= b) {
            break;
        }
        let num = spec.numbers.as_ref().map_or(i as u64, |v| v[i]);
        numbers.push(num);
        let n = demo_len(spec, i);
        total += n as u64;
        let g = data.create_group(&format!("demo_{num}"))?;
        g.new_attr::<i64>()
            .create("num_samples")?
            .write_scalar(&(n as i64))?;
        g.new_attr::<hdf5::types::VarLenUnicode>()
            .create("model_file")?
            .write_scalar(&vs(&format!("<mujoco model=\"synth_{num}\"/>")))?;
        let (actions, pos, quat, grip, states, rewards, dones) = lowdim(spec, i, n);
        g.new_dataset_builder()
            .with_data(&actions)
            .create("actions")?;
        g.new_dataset_builder()
            .with_data(&rewards)
            .create("rewards")?;
        g.new_dataset_builder().with_data(&dones).create("dones")?;
        g.new_dataset_builder()
            .with_data(&states)
            .create("states")?;
        let obs = g.create_group("obs")?;
        obs.new_dataset_builder()
            .with_data(&pos)
            .create("robot0_eef_pos")?;
        obs.new_dataset_builder()
            .with_data(&quat)
            .create("robot0_eef_quat")?;
        obs.new_dataset_builder()
            .with_data(&grip)
            .create("robot0_gripper_qpos")?;
        for (c, cam) in spec.cameras.iter().enumerate() {
            let frame = s * s * 3;
            let mut px = vec![0u8; n * frame];
            px.par_chunks_mut(frame)
                .enumerate()
                .for_each(|(t, out)| render(spec, i, c, t, out));
            match spec.gzip {
                None => {
                    let arr = ndarray::Array4::from_shape_vec((n, s, s, 3), px).expect("sized");
                    obs.new_dataset_builder()
                        .with_data(&arr)
                        .create(cam.as_str())?;
                }
                Some(level) => {
                    write_gzip_chunked(&obs, cam, &px, n, s, spec.chunk_frames.max(1), level)?
                }
            }
        }
    }
    if spec.masks {
        let m = f.create_group("mask")?;
        let names = |keep: &dyn Fn(usize) -> bool| -> Vec<hdf5::types::FixedAscii<32>> {
            numbers
                .iter()
                .enumerate()
                .filter(|(i, _)| keep(*i))
                .map(|(_, n)| {
                    hdf5::types::FixedAscii::from_ascii(format!("demo_{n}").as_bytes())
                        .expect("ascii")
                })
                .collect()
        };
        let train = names(&|i| i % 10 != 9);
        let valid = names(&|i| i % 10 == 9);
        m.new_dataset_builder()
            .with_data(&Array1::from(train))
            .create("train")?;
        if !valid.is_empty() {
            m.new_dataset_builder()
                .with_data(&Array1::from(valid))
                .create("valid")?;
        }
    }
    data.new_attr::<i64>()
        .create("total")?
        .write_scalar(&(total as i64))?;
    Ok((numbers.len(), total))
}

fn write_gzip_chunked(
    g: &hdf5::Group,
    name: &str,
    px: &[u8],
    n: usize,
    s: usize,
    cf: usize,
    level: u8,
) -> hdf5::Result<()> {
    let ds = g
        .new_dataset::<u8>()
        .shape((n, s, s, 3))
        .chunk((cf.min(n), s, s, 3))
        .deflate(level)
        .create(name)?;
    let frame = s * s * 3;
    let chunk_bytes = cf.min(n) * frame;
    let chunks: Vec<Vec<u8>> = (0..n.div_ceil(cf))
        .into_par_iter()
        .map(|k| {
            let mut buf = vec![0u8; chunk_bytes];
            let src = &px[k * cf * frame..((k + 1) * cf).min(n) * frame];
            buf[..src.len()].copy_from_slice(src);
            let mut c = libdeflater::Compressor::new(
                libdeflater::CompressionLvl::new(level as i32).unwrap_or_default(),
            );
            let mut out = vec![0u8; c.zlib_compress_bound(buf.len())];
            let m = c.zlib_compress(&buf, &mut out).expect("bound is enough");
            out.truncate(m);
            out
        })
        .collect();
    for (k, c) in chunks.iter().enumerate() {
        let offset: [u64; 4] = [(k * cf) as u64, 0, 0, 0];
        let rc = hdf5::sync::sync(|| unsafe {
            // SAFETY: offset has the dataset's rank; c holds c.len() bytes.
            H5Dwrite_chunk(
                ds.id(),
                H5P_DEFAULT,
                0,
                offset.as_ptr(),
                c.len(),
                c.as_ptr().cast(),
            )
        });
        if rc < 0 {
            return Err(hdf5::Error::from(format!(
                "H5Dwrite_chunk failed for {name} chunk {k}"
            )));
        }
    }
    Ok(())
}
