//! Image augmentation of image models' training windows, as ldp's dataset applies it.
//!
//! ldp's `RobomimicReplayImageDataset.__getitem__` passes each camera's stack of history frames
//! through `torchvision.transforms.ColorJitter(brightness=0.2, contrast=[0.8, 1.2],
//! saturation=[0.8, 1.2], hue=0.05)`: one draw of the four factors and of their order per window
//! and camera, applied to every frame of the stack (the frames of one window stay consistent
//! with each other). The operations here are torchvision's tensor ones (`adjust_brightness`,
//! `adjust_contrast` against the mean grey level of each frame, `adjust_saturation` against the
//! frame's grey image, `adjust_hue` through HSV), on floats in `[0, 1]`; torchvision jitters the
//! `uint8` tensor and truncates to integers after each operation, which this skips. The random
//! draws come from libtorch's generator, so they follow the training step's seed and resume
//! exactly.

use tch::{Kind, Tensor};

/// ldp's ranges: brightness, contrast and saturation factors in `[0.8, 1.2]`, hue shift in
/// `[-0.05, 0.05]`.
pub const JITTER: (f64, f64, f64, f64) = (0.2, 0.2, 0.2, 0.05);

/// ITU-R 601 grey `[…, 1, H, W]` of RGB `[…, 3, H, W]` (torchvision's `rgb_to_grayscale`).
fn grey(x: &Tensor) -> Tensor {
    let c = x.unbind(-3);
    (&c[0] * 0.2989 + &c[1] * 0.587 + &c[2] * 0.114).unsqueeze(-3)
}

fn blend(x: &Tensor, other: &Tensor, f: f64) -> Tensor {
    (x * f + other * (1.0 - f)).clamp(0.0, 1.0)
}

fn rgb_to_hsv(x: &Tensor) -> Tensor {
    let c = x.unbind(-3);
    let (r, g, b) = (&c[0], &c[1], &c[2]);
    let maxc = r.maximum(g).maximum(b);
    let minc = r.minimum(g).minimum(b);
    let eqc = maxc.eq_tensor(&minc);
    let cr = &maxc - &minc;
    let ones = maxc.ones_like();
    let s = &cr / maxc.where_self(&eqc.logical_not(), &ones);
    let div = cr.where_self(&eqc.logical_not(), &ones);
    let rc = (&maxc - r) / &div;
    let gc = (&maxc - g) / &div;
    let bc = (&maxc - b) / &div;
    let is_r = maxc.eq_tensor(r);
    let is_g = maxc.eq_tensor(g).logical_and(&is_r.logical_not());
    let is_b = is_r
        .logical_not()
        .logical_and(&maxc.eq_tensor(g).logical_not());
    let hr = is_r.to_kind(Kind::Float) * (&bc - &gc);
    let hg = is_g.to_kind(Kind::Float) * (&rc - &bc + 2.0);
    let hb = is_b.to_kind(Kind::Float) * (&gc - &rc + 4.0);
    let h = ((hr + hg + hb) / 6.0 + 1.0).fmod(1.0);
    Tensor::stack(&[h, s, maxc], -3)
}

fn hsv_to_rgb(x: &Tensor) -> Tensor {
    let c = x.unbind(-3);
    let (h, s, v) = (&c[0], &c[1], &c[2]);
    let i = (h * 6.0).floor();
    let f = h * 6.0 - &i;
    let i = i.to_kind(Kind::Int64).remainder(6);
    let p = (v * (s.neg() + 1.0)).clamp(0.0, 1.0);
    let q = (v * ((s * &f).neg() + 1.0)).clamp(0.0, 1.0);
    let t = (v * ((s * (f.neg() + 1.0)).neg() + 1.0)).clamp(0.0, 1.0);
    // sector k of the hue circle: (r, g, b) from (v, p, q, t), torchvision's table
    let table: [[&Tensor; 3]; 6] = [
        [v, &t, &p],
        [&q, v, &p],
        [&p, v, &t],
        [&p, &q, v],
        [&t, &p, v],
        [v, &p, &q],
    ];
    let mut out = [v.zeros_like(), v.zeros_like(), v.zeros_like()];
    for (k, row) in table.iter().enumerate() {
        let m = i.eq(k as i64).to_kind(Kind::Float);
        for ch in 0..3 {
            out[ch] = &out[ch] + row[ch] * &m;
        }
    }
    Tensor::stack(&out, -3)
}

/// Shifts the hue of RGB `[…, 3, H, W]` in `[0, 1]` by `shift` turns.
pub fn adjust_hue(x: &Tensor, shift: f64) -> Tensor {
    let hsv = rgb_to_hsv(x);
    let c = hsv.unbind(-3);
    let h = (&c[0] + shift).remainder(1.0);
    hsv_to_rgb(&Tensor::stack(
        &[h, c[1].shallow_clone(), c[2].shallow_clone()],
        -3,
    ))
}

/// One jitter of a stack of frames `[T, 3, H, W]` with the factors `(brightness, contrast,
/// saturation, hue)` applied in `order` (indices into that tuple).
pub fn jitter_frames(x: &Tensor, f: [f64; 4], order: [usize; 4]) -> Tensor {
    let mut y = x.shallow_clone();
    for k in order {
        y = match k {
            0 => (&y * f[0]).clamp(0.0, 1.0),
            1 => {
                let m = grey(&y).mean_dim(&[-3i64, -2, -1][..], true, Kind::Float);
                blend(&y, &m, f[1])
            }
            2 => blend(&y, &grey(&y), f[2]),
            _ => adjust_hue(&y, f[3]),
        };
    }
    y
}

/// ldp's colour jitter on a batch of windows `[B, T, 3, H, W]` (floats in `[0, 1]`): one draw
/// of factors and order per window.
pub fn color_jitter(x: &Tensor) -> Tensor {
    let b = x.size()[0];
    let u =
        Vec::<f64>::try_from(Tensor::rand([b, 4], (Kind::Double, tch::Device::Cpu)).flatten(0, -1))
            .unwrap_or_default();
    let perm = Vec::<i64>::try_from(
        Tensor::rand([b, 4], (Kind::Float, tch::Device::Cpu))
            .argsort(1, false)
            .flatten(0, -1),
    )
    .unwrap_or_default();
    let (br, co, sa, hu) = JITTER;
    let frames: Vec<Tensor> = (0..b as usize)
        .map(|i| {
            let r = &u[4 * i..4 * i + 4];
            let f = [
                1.0 - br + 2.0 * br * r[0],
                1.0 - co + 2.0 * co * r[1],
                1.0 - sa + 2.0 * sa * r[2],
                -hu + 2.0 * hu * r[3],
            ];
            let o = &perm[4 * i..4 * i + 4];
            let order = [o[0] as usize, o[1] as usize, o[2] as usize, o[3] as usize];
            jitter_frames(&x.get(i as i64), f, order)
        })
        .collect();
    Tensor::stack(&frames, 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Tensor, b: &Tensor) -> f64 {
        f64::try_from((a - b).abs().max()).unwrap()
    }

    #[test]
    fn hsv_round_trip_and_hue_turns() {
        // libtorch's generator is process-global: tests that draw from it take turns
        let _lock = crate::TEST_TORCH_RNG
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        tch::manual_seed(3);
        let x = Tensor::rand([2, 3, 5, 7], (Kind::Float, tch::Device::Cpu));
        assert!(close(&hsv_to_rgb(&rgb_to_hsv(&x)), &x) < 1e-5);
        // a full turn is the identity; pure red shifted by a third is pure green
        assert!(close(&adjust_hue(&x, 1.0), &x) < 1e-5);
        let red = Tensor::from_slice(&[1f32, 0.0, 0.0]).view([3, 1, 1]);
        let green = Tensor::from_slice(&[0f32, 1.0, 0.0]).view([3, 1, 1]);
        assert!(close(&adjust_hue(&red, 1.0 / 3.0), &green) < 1e-5);
    }

    #[test]
    fn factors_of_one_are_the_identity_and_each_op_does_what_torchvision_does() {
        // libtorch's generator is process-global: tests that draw from it take turns
        let _lock = crate::TEST_TORCH_RNG
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        tch::manual_seed(4);
        let x = Tensor::rand([2, 3, 6, 6], (Kind::Float, tch::Device::Cpu));
        let id = jitter_frames(&x, [1.0, 1.0, 1.0, 0.0], [3, 2, 1, 0]);
        assert!(close(&id, &x) < 1e-5);
        // brightness scales, contrast 0 leaves each frame's mean grey, saturation 0 its grey
        assert!(
            close(
                &jitter_frames(&x, [0.5, 1.0, 1.0, 0.0], [0, 1, 2, 3]),
                &(&x * 0.5)
            ) < 1e-6
        );
        let flat = jitter_frames(&x, [1.0, 0.0, 1.0, 0.0], [1, 0, 2, 3]);
        let m = grey(&x).mean_dim(&[-3i64, -2, -1][..], true, Kind::Float);
        assert!(close(&flat, &m.expand_as(&x)) < 1e-6);
        let g = jitter_frames(&x, [1.0, 1.0, 0.0, 0.0], [2, 0, 1, 3]);
        assert!(close(&g, &grey(&x).expand_as(&x)) < 1e-6);
    }

    #[test]
    fn one_draw_per_window_shared_by_its_frames_and_reproducible() {
        let _lock = crate::TEST_TORCH_RNG
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        // two identical frames in a window stay identical; two windows get different draws
        let f = Tensor::rand([1, 1, 3, 8, 8], (Kind::Float, tch::Device::Cpu));
        let x = Tensor::cat(&[&f, &f], 1).repeat([2, 1, 1, 1, 1]);
        tch::manual_seed(7);
        let y = color_jitter(&x);
        assert!(close(&y.get(0).get(0), &y.get(0).get(1)) < 1e-7);
        assert!(
            close(&y.get(0), &y.get(1)) > 1e-4,
            "windows drew the same jitter"
        );
        assert!(f64::try_from(y.min()).unwrap() >= 0.0 && f64::try_from(y.max()).unwrap() <= 1.0);
        tch::manual_seed(7);
        assert_eq!(close(&color_jitter(&x), &y), 0.0, "same seed, same jitter");
    }
}
