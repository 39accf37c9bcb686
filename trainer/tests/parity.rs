//! A training *step* of the Rust trainer against the references (issue 28): from the same
//! weights, batch, noise and timesteps (dropout off), the loss of every step and every parameter
//! and its EMA after 1 and after 20 steps equal a PyTorch loop built from `torch.optim.AdamW`
//! with Diffusion Policy's weight-decay groups, diffusers' `DDPMScheduler.add_noise` and
//! `get_cosine_schedule_with_warmup`, and Diffusion Policy's `EMAModel` formula, on the Python
//! package's PyTorch decoder (`trainer/tests/py/train_parity.py`), for full PTP and no PTP.
//!
//! float32 throughout; every step's loss and every tensor after 1 and after 20 steps agree to
//! 1e-5 relative (measured: loss 1.3e-7, weights and EMA 8.4e-7 after 20 steps). The attention
//! key biases are the exception, compared on a bound instead: their true gradient is zero
//! (softmax ignores a constant added to a row of logits), so only rounding reaches them, and
//! Adam's division by `sqrt(v)` turns that into updates of up to `lr` whose sign depends on the
//! order of floating-point sums (the Rust decoder's separate q / kv projections vs PyTorch's
//! fused `in_proj`).
//!
//! The test found two off-by-ones, now fixed: the warm-up ran one step ahead of diffusers'
//! `LambdaLR` (whose first step is at `lr_lambda(0) = 0`), and the EMA decayed one update earlier
//! than `EMAModel`.

use std::path::{Path, PathBuf};
use std::process::Command;

use ptpdata_sampler::Batch;
use ptpdata_trainer::policy::Normalizer;
use ptpdata_trainer::ptp::Ptp;
use ptpdata_trainer::tch::{self, Device, Kind, Tensor};
use ptpdata_trainer::train::{DecoderTrainer, TrainOptions};
use ptpdata_trainer::transformer::DecoderConfig;

const STEPS: u64 = 20;

fn python() -> PathBuf {
    let p = std::env::var_os("PTPDATA_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("..")
                .join(".venv/bin/python")
        });
    assert!(
        p.exists(),
        "{} not found: run scripts/test.sh, or scripts/setup.sh --dev first (the test venv has torch and diffusers)",
        p.display()
    );
    p
}

fn save(path: &Path, named: &[(String, Tensor)]) {
    let v: Vec<(&str, &Tensor)> = named.iter().map(|(n, t)| (n.as_str(), t)).collect();
    Tensor::write_safetensors(&v, path).unwrap();
}

fn weights(tr: &DecoderTrainer) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = tr
        .vs
        .variables()
        .into_iter()
        .map(|(n, t)| (n, t.detach().copy()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Trains `STEPS` steps with `ptp` on a fixed batch, writes what the PyTorch loop needs into
/// `dir`, and runs it.
fn run(dir: &Path, ptp: Ptp) -> String {
    let (action_dim, obs_dim, n_obs, horizon, b) = (3usize, 5usize, 4usize, 8usize, 6usize);
    let cfg = DecoderConfig {
        layers: 2,
        heads: 2,
        width: 32,
        dropout: 0.0,
        ..DecoderConfig::paper(action_dim, obs_dim, n_obs, horizon)
    };
    let opts = TrainOptions {
        ptp,
        batch: b,
        steps: STEPS,
        lr: 1e-3,
        warmup: 5,
        weight_decay: 1e-3,
        betas: (0.9, 0.95),
        seed: 7,
        ..TrainOptions::default()
    };
    let mut tr = DecoderTrainer::new(cfg, opts.clone(), Device::Cpu).unwrap();
    tch::manual_seed(1234);
    let obs = Tensor::randn(
        [b as i64, n_obs as i64, obs_dim as i64],
        (Kind::Float, Device::Cpu),
    );
    let actions = Tensor::rand(
        [b as i64, horizon as i64, action_dim as i64],
        (Kind::Float, Device::Cpu),
    ) * 4.0
        - 1.0;
    let to_vec = |t: &Tensor| -> Vec<f32> { Vec::<f32>::try_from(t.flatten(0, -1)).unwrap() };
    let normalizer = Normalizer::from_min_max(&[-1.0, -1.0, -1.0], &[3.0, 2.0, 3.0]);
    let mut batch = Batch::default();
    batch.size = b;
    batch.obs = vec![to_vec(&obs)];
    batch.actions = to_vec(&actions);
    batch.obs_is_pad = vec![0; b * n_obs];
    batch.action_is_pad = vec![0; b * horizon];
    let mut normalized = batch.actions.clone();
    normalizer.normalize(&mut normalized);
    let mut tensors: Vec<(String, Tensor)> = vec![
        ("obs".into(), obs.shallow_clone()),
        (
            "actions_normalized".into(),
            Tensor::from_slice(&normalized).view([b as i64, horizon as i64, action_dim as i64]),
        ),
    ];
    save(&dir.join("weights-0.safetensors"), &weights(&tr));
    let (mut losses, mut lrs) = (Vec::new(), Vec::new());
    for k in 0..STEPS {
        let noise = Tensor::randn(
            [b as i64, horizon as i64, action_dim as i64],
            (Kind::Float, Device::Cpu),
        );
        let t = Tensor::randint(100, [b as i64], (Kind::Int64, Device::Cpu));
        let (loss, _, lr) = tr.train_step_given(&batch, &normalizer, &noise, &t);
        losses.push(loss);
        lrs.push(lr);
        tensors.push((format!("noise-{k}"), noise));
        tensors.push((format!("t-{k}"), t));
        if k + 1 == 1 || k + 1 == STEPS {
            save(
                &dir.join(format!("weights-{}.safetensors", k + 1)),
                &weights(&tr),
            );
            save(
                &dir.join(format!("ema-{}.safetensors", k + 1)),
                tr.ema_weights(),
            );
        }
    }
    save(&dir.join("batch.safetensors"), &tensors);
    let meta = serde_json::json!({
        "action_dim": action_dim, "obs_dim": obs_dim, "n_obs": n_obs, "horizon": horizon,
        "layers": 2, "heads": 2, "width": 32,
        "steps": STEPS, "total_steps": STEPS, "saved": [1, STEPS],
        "first_token": ptp.first_token(n_obs).unwrap(),
        "lr": opts.lr, "warmup": opts.warmup, "weight_decay": opts.weight_decay,
        "betas": [opts.betas.0, opts.betas.1], "diffusion_steps": opts.diffusion_steps,
        "ema_power": opts.ema_power, "ema_max": opts.ema_max,
        "rust_loss": losses, "rust_lr": lrs, "tol_last": 1e-5,
    });
    std::fs::write(dir.join("parity.json"), meta.to_string()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/py/train_parity.py");
    let o = Command::new(python())
        .arg(&script)
        .arg(dir)
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success() && out.starts_with("OK"),
        "{ptp:?}: the PyTorch loop disagrees:\n{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

#[test]
fn a_training_step_equals_the_pytorch_reference_loop() {
    tch::set_num_threads(1);
    for ptp in [Ptp::Full, Ptp::None] {
        let d = tempfile::tempdir().unwrap();
        let keep = std::env::var_os("PARITY_DIR").map(PathBuf::from);
        if let Some(k) = &keep {
            std::fs::create_dir_all(k).unwrap();
        }
        let out = run(keep.as_deref().unwrap_or(d.path()), ptp);
        eprintln!("{ptp:?}: {out}");
    }
}
