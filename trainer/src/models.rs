//! Observation encoders (stage 1 of the paper; REFERENCE §2).
//!
//! robomimic's image encoder is a ResNet-18 whose BatchNorm layers are replaced by GroupNorm
//! (`C / 16` groups — batch statistics would couple the frames of a batch and break per-frame
//! caching), cut before the average pool, followed by spatial-softmax keypoints (a 1x1 conv to
//! `K` maps, the softmax-weighted mean `(x, y)` of each in `[-1, 1]`) and a linear layer to a
//! 64-d feature; one such network per camera, the features concatenated with the low-dim
//! observations. [`Backbone::SmallCnn`] keeps the head but uses three strided convolutions, for
//! runs that must finish in minutes on a CPU.
//!
//! [`ObsEncoder::trace`] turns an encoder into a TorchScript module whose `forward` takes the
//! camera tensors (and the low-dim tensor) exactly as the cache store's input spec describes, so
//! the same weights run in training and in `ptpdata cache`.

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module, ModuleT};
use tch::{CModule, Kind, Tensor};

/// Which convolutional trunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Backbone {
    /// ResNet-18 with GroupNorm (robomimic, the paper).
    Resnet18,
    /// Three strided 3x3 convolutions with GroupNorm.
    SmallCnn,
}

impl Backbone {
    /// The names [`FromStr`](std::str::FromStr) accepts, for help texts and shell
    /// completions.
    pub const NAMES: &'static [&'static str] = &["resnet18", "small-cnn"];
}

impl std::str::FromStr for Backbone {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "resnet18" => Ok(Backbone::Resnet18),
            "small-cnn" | "small" => Ok(Backbone::SmallCnn),
            _ => Err(format!(
                "unknown backbone {s:?}; expected resnet18 or small-cnn"
            )),
        }
    }
}

/// Shape of an observation encoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EncoderConfig {
    /// Trunk.
    pub backbone: Backbone,
    /// Cameras (one trunk each).
    pub cameras: usize,
    /// Input `[C, H, W]` of each camera (after the crop).
    pub image: [usize; 3],
    /// Spatial-softmax keypoints.
    pub keypoints: usize,
    /// Feature per camera.
    pub feature_dim: usize,
    /// Width of the low-dim observations concatenated after the camera features.
    pub lowdim_dim: usize,
    /// The low-dim observation normaliser, `x * scale + offset` per element (min-max to
    /// `[-1, 1]` from the store's statistics, as Diffusion Policy normalises observations);
    /// empty: used as they are. Part of the model, so the TorchScript export applies it too.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub lowdim_scale: Vec<f32>,
    /// See `lowdim_scale`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub lowdim_offset: Vec<f32>,
    /// Images enter in `[0, 1]` and the encoder maps them to `[-1, 1]` first (DP's image range
    /// normaliser); part of the model, so the TorchScript export does it too. False in
    /// checkpoints written before (they saw `[0, 1]`).
    #[serde(default)]
    pub signed_images: bool,
}

impl EncoderConfig {
    /// The paper's setting for `cameras` 76x76 crops and `lowdim_dim` low-dim values.
    pub fn paper(cameras: usize, lowdim_dim: usize) -> Self {
        EncoderConfig {
            backbone: Backbone::Resnet18,
            cameras,
            image: [3, 76, 76],
            keypoints: 32,
            feature_dim: 64,
            lowdim_dim,
            lowdim_scale: Vec::new(),
            lowdim_offset: Vec::new(),
            signed_images: true,
        }
    }

    /// Width of the encoder's output.
    pub fn output_dim(&self) -> usize {
        self.cameras * self.feature_dim + self.lowdim_dim
    }
}

fn gn(p: nn::Path, c: i64) -> nn::GroupNorm {
    nn::group_norm(p, (c / 16).max(1), c, Default::default())
}

fn conv(p: nn::Path, i: i64, o: i64, k: i64, stride: i64) -> nn::Conv2D {
    nn::conv2d(
        p,
        i,
        o,
        k,
        nn::ConvConfig {
            stride,
            padding: k / 2,
            bias: false,
            ..Default::default()
        },
    )
}

/// ResNet basic block with GroupNorm.
#[derive(Debug)]
struct Block {
    c1: nn::Conv2D,
    n1: nn::GroupNorm,
    c2: nn::Conv2D,
    n2: nn::GroupNorm,
    down: Option<(nn::Conv2D, nn::GroupNorm)>,
}

impl Block {
    fn new(p: nn::Path, i: i64, o: i64, stride: i64) -> Block {
        Block {
            c1: conv(&p / "conv1", i, o, 3, stride),
            n1: gn(&p / "gn1", o),
            c2: conv(&p / "conv2", o, o, 3, 1),
            n2: gn(&p / "gn2", o),
            down: (stride != 1 || i != o)
                .then(|| (conv(&p / "down", i, o, 1, stride), gn(&p / "down_gn", o))),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let y = x
            .apply(&self.c1)
            .apply(&self.n1)
            .relu()
            .apply(&self.c2)
            .apply(&self.n2);
        let skip = match &self.down {
            Some((c, n)) => x.apply(c).apply(n),
            None => x.shallow_clone(),
        };
        (y + skip).relu()
    }
}

/// One camera's network: trunk, spatial softmax, linear.
#[derive(Debug)]
struct CameraNet {
    stem: Vec<(nn::Conv2D, nn::GroupNorm)>,
    pool: bool,
    blocks: Vec<Block>,
    kp: nn::Conv2D,
    fc: nn::Linear,
}

impl CameraNet {
    fn new(p: nn::Path, cfg: &EncoderConfig) -> CameraNet {
        let c = cfg.image[0] as i64;
        let k = cfg.keypoints as i64;
        let (stem, pool, blocks, width) = match cfg.backbone {
            Backbone::Resnet18 => {
                let stem = vec![(conv(&p / "conv1", c, 64, 7, 2), gn(&p / "gn1", 64))];
                let mut blocks = Vec::new();
                let mut i = 64;
                for (l, (o, s)) in [(64, 1), (128, 2), (256, 2), (512, 2)]
                    .into_iter()
                    .enumerate()
                {
                    blocks.push(Block::new(&p / format!("layer{}_0", l + 1), i, o, s));
                    blocks.push(Block::new(&p / format!("layer{}_1", l + 1), o, o, 1));
                    i = o;
                }
                (stem, true, blocks, 512)
            }
            Backbone::SmallCnn => {
                let stem = [(c, 32), (32, 64), (64, 64)]
                    .into_iter()
                    .enumerate()
                    .map(|(j, (i, o))| {
                        (
                            conv(&p / format!("conv{j}"), i, o, 3, 2),
                            gn(&p / format!("gn{j}"), o),
                        )
                    })
                    .collect();
                (stem, false, Vec::new(), 64)
            }
        };
        CameraNet {
            stem,
            pool,
            blocks,
            kp: nn::conv2d(&p / "keypoints", width, k, 1, Default::default()),
            fc: nn::linear(&p / "fc", 2 * k, cfg.feature_dim as i64, Default::default()),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let mut h = x.shallow_clone();
        for (c, n) in &self.stem {
            h = h.apply(c).apply(n).relu();
        }
        if self.pool {
            h = h.max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        }
        for b in &self.blocks {
            h = b.forward(&h);
        }
        self.fc.forward(&spatial_softmax(&h.apply(&self.kp)))
    }
}

/// Expected `(x, y)` in `[-1, 1]` of each channel's softmax over positions: `[B, K, H, W]` →
/// `[B, 2K]` (x and y interleaved per keypoint, as robomimic).
pub fn spatial_softmax(maps: &Tensor) -> Tensor {
    // flatten rather than reshape: a traced module must not bake in the batch size
    let (_, _, h, w) = maps.size4().expect("[B, K, H, W]");
    let opts = (Kind::Float, maps.device());
    let att = maps.flatten(2, 3).softmax(-1, Kind::Float);
    let xs = Tensor::linspace(-1.0, 1.0, w, opts).repeat([h]);
    let ys = Tensor::linspace(-1.0, 1.0, h, opts).repeat_interleave_self_int(w, None::<i64>, None);
    let ex = (&att * xs).sum_dim_intlist(-1, false, Kind::Float);
    let ey = (&att * ys).sum_dim_intlist(-1, false, Kind::Float);
    Tensor::stack(&[ex, ey], -1).flatten(1, 2)
}

/// Per-camera networks + low-dim concatenation.
#[derive(Debug)]
pub struct ObsEncoder {
    cfg: EncoderConfig,
    cams: Vec<CameraNet>,
    /// The low-dim normaliser as non-trainable variables (so that tracing captures it the way it
    /// captures the weights, and checkpoints carry it).
    lowdim_norm: Option<(Tensor, Tensor)>,
}

impl ObsEncoder {
    /// A freshly initialised encoder under `p`.
    pub fn new(p: &nn::Path, cfg: EncoderConfig) -> ObsEncoder {
        let cams = (0..cfg.cameras)
            .map(|i| CameraNet::new(p / format!("cam{i}"), &cfg))
            .collect();
        let d = cfg.lowdim_dim;
        let lowdim_norm = (d > 0 && cfg.lowdim_scale.len() == d && cfg.lowdim_offset.len() == d)
            .then(|| {
                let var = |name: &str, v: &[f32]| {
                    let mut t = p.zeros_no_train(name, &[d as i64]);
                    tch::no_grad(|| t.copy_(&Tensor::from_slice(v)));
                    t
                };
                (
                    var("lowdim_scale", &cfg.lowdim_scale),
                    var("lowdim_offset", &cfg.lowdim_offset),
                )
            });
        ObsEncoder {
            cfg,
            cams,
            lowdim_norm,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &EncoderConfig {
        &self.cfg
    }

    /// `images[i]`: `[B, C, H, W]` float of camera `i`; `lowdim`: `[B, lowdim_dim]` →
    /// `[B, output_dim]`.
    pub fn forward(&self, images: &[Tensor], lowdim: Option<&Tensor>) -> Tensor {
        let mut feats: Vec<Tensor> = self
            .cams
            .iter()
            .zip(images)
            .map(|(c, x)| {
                if self.cfg.signed_images {
                    c.forward(&(x * 2.0 - 1.0))
                } else {
                    c.forward(x)
                }
            })
            .collect();
        if let Some(l) = lowdim.filter(|_| self.cfg.lowdim_dim > 0) {
            let mut l = l.to_kind(Kind::Float);
            if let Some((scale, offset)) = &self.lowdim_norm {
                l = l * scale + offset;
            }
            feats.push(l);
        }
        Tensor::cat(&feats, 1)
    }

    /// A TorchScript module computing [`ObsEncoder::forward`] with the current weights of `vs`
    /// (the store this encoder was made in); its arguments are the camera tensors, then the
    /// low-dim tensor if `lowdim_dim > 0`.
    ///
    /// Tracing bakes the weights in as constants — the very tensors, not copies — so it runs on
    /// a frozen copy of the weights: the module must not see `requires_grad` come back on when
    /// training resumes on `vs` (TorchScript then refuses to save it).
    pub fn trace(&self, vs: &nn::VarStore) -> Result<CModule, tch::TchError> {
        let mut copy = nn::VarStore::new(vs.device());
        let twin = ObsEncoder::new(&copy.root(), self.cfg.clone());
        copy.copy(vs)?;
        copy.freeze();
        twin.trace_frozen(vs.device())
    }

    fn trace_frozen(&self, device: tch::Device) -> Result<CModule, tch::TchError> {
        let [c, h, w] = self.cfg.image.map(|v| v as i64);
        let mut inputs: Vec<Tensor> = (0..self.cfg.cameras)
            .map(|_| Tensor::zeros([2, c, h, w], (Kind::Float, device)))
            .collect();
        if self.cfg.lowdim_dim > 0 {
            inputs.push(Tensor::zeros(
                [2, self.cfg.lowdim_dim as i64],
                (Kind::Float, device),
            ));
        }
        let n = self.cfg.cameras;
        tch::no_grad(|| {
            CModule::create_by_tracing("ObsEncoder", "forward", &inputs, &mut |xs| {
                vec![self.forward(&xs[..n], xs.get(n))]
            })
        })
    }
}

impl ModuleT for ObsEncoder {
    /// `xs`: the cameras stacked on a leading axis `[cameras, B, C, H, W]` (no low-dim).
    fn forward_t(&self, xs: &Tensor, _train: bool) -> Tensor {
        let imgs: Vec<Tensor> = (0..self.cfg.cameras as i64).map(|i| xs.get(i)).collect();
        self.forward(&imgs, None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_and_traced_module_agree() {
        // libtorch's generator is process-global: tests that draw from it take turns
        let _lock = crate::TEST_TORCH_RNG
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        tch::set_num_threads(1);
        tch::manual_seed(0);
        for backbone in [Backbone::SmallCnn, Backbone::Resnet18] {
            let vs = nn::VarStore::new(tch::Device::Cpu);
            let cfg = EncoderConfig {
                backbone,
                cameras: 2,
                image: [3, 40, 40],
                keypoints: 8,
                feature_dim: 16,
                lowdim_dim: 3,
                lowdim_scale: vec![2.0, 1.0, 0.5],
                lowdim_offset: vec![-1.0, 0.0, 0.25],
                signed_images: true,
            };
            let enc = ObsEncoder::new(&vs.root(), cfg.clone());
            let x = Tensor::rand([4, 3, 40, 40], (Kind::Float, tch::Device::Cpu));
            let y = Tensor::rand([4, 3, 40, 40], (Kind::Float, tch::Device::Cpu));
            let l = Tensor::rand([4, 3], (Kind::Float, tch::Device::Cpu));
            let out =
                tch::no_grad(|| enc.forward(&[x.shallow_clone(), y.shallow_clone()], Some(&l)));
            // traced at batch 2, run at batch 4
            assert_eq!(out.size(), vec![4, cfg.output_dim() as i64]);
            let traced = enc.trace(&vs).unwrap();
            // saved and loaded back, as `ptpdata cache --encoder` will
            let dir = std::env::temp_dir().join(format!("ptpdata-trace-{}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            let p = dir.join(format!("{backbone:?}.pt"));
            traced.save(&p).unwrap();
            let traced = CModule::load(&p).unwrap();
            let _ = std::fs::remove_dir_all(&dir);
            let t = traced.forward_ts(&[x, y, l]).unwrap();
            let diff = f64::try_from((&out - &t).abs().max()).unwrap();
            assert!(
                diff < 1e-4,
                "{backbone:?}: max diff {diff}, sizes {:?} {:?}",
                out.size(),
                t.size()
            );
        }
    }

    #[test]
    fn signed_images_are_the_unsigned_encoder_on_2x_minus_1() {
        // libtorch's generator is process-global: tests that draw from it take turns
        let _lock = crate::TEST_TORCH_RNG
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        tch::manual_seed(1);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let cfg = EncoderConfig {
            backbone: Backbone::SmallCnn,
            cameras: 1,
            image: [3, 16, 16],
            keypoints: 4,
            feature_dim: 8,
            lowdim_dim: 0,
            lowdim_scale: vec![],
            lowdim_offset: vec![],
            signed_images: true,
        };
        let signed = ObsEncoder::new(&vs.root(), cfg.clone());
        let mut vs2 = nn::VarStore::new(tch::Device::Cpu);
        let unsigned = ObsEncoder::new(
            &vs2.root(),
            EncoderConfig {
                signed_images: false,
                ..cfg
            },
        );
        vs2.copy(&vs).unwrap();
        let x = Tensor::rand([2, 3, 16, 16], (Kind::Float, tch::Device::Cpu));
        let a = tch::no_grad(|| signed.forward(&[x.shallow_clone()], None));
        let b = tch::no_grad(|| unsigned.forward(&[&x * 2.0 - 1.0], None));
        assert!(f64::try_from((a - b).abs().max()).unwrap() < 1e-6);
        // configurations written before the field read as [0, 1] inputs
        let old: EncoderConfig = serde_json::from_str(
            r#"{"backbone":"small-cnn","cameras":1,"image":[3,16,16],"keypoints":4,"feature_dim":8,"lowdim_dim":0}"#,
        )
        .unwrap();
        assert!(!old.signed_images);
        assert!(EncoderConfig::paper(2, 9).signed_images);
    }

    #[test]
    fn spatial_softmax_finds_the_peak() {
        let mut m = vec![0f32; 5 * 7];
        m[4 * 7 + 6] = 50.0; // bottom-right → (1, 1)
        let t = Tensor::from_slice(&m).view([1, 1, 5, 7]);
        let kp = Vec::<f32>::try_from(spatial_softmax(&t).flatten(0, -1)).unwrap();
        assert!(
            (kp[0] - 1.0).abs() < 1e-4 && (kp[1] - 1.0).abs() < 1e-4,
            "{kp:?}"
        );
    }
}
