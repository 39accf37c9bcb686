//! Image preprocessing: `uint8 [H, W, C]` store frames → `float32 [C, h, w]` encoder inputs.
//!
//! One pass per frame: every output pixel is computed straight from the source (resize and crop
//! are folded into per-axis index/weight tables), so a frame is read once and written once. The
//! semantics match what the encoder was trained with in PyTorch: bilinear resize with half-pixel
//! centres (`align_corners=False`, no antialiasing), then a centre crop with offsets rounded down
//! (robomimic's eval crop), pixels scaled to `[0, 1]`, then `(x - mean) / std` per channel.

use crate::spec::ImageInput;

/// Source taps for one output coordinate along one axis.
#[derive(Clone, Copy, Debug)]
struct Tap {
    i0: usize,
    i1: usize,
    w1: f32,
}

/// Precomputed tables for one input image shape and one [`ImageInput`].
#[derive(Clone, Debug)]
pub struct ImagePrep {
    src: [usize; 3],
    out: [usize; 3],
    ys: Vec<Tap>,
    xs: Vec<Tap>,
    scale: Vec<f32>,
    bias: Vec<f32>,
}

fn taps(src: usize, resized: usize, crop: usize) -> Vec<Tap> {
    let off = (resized - crop) / 2;
    let ratio = src as f32 / resized as f32;
    (0..crop)
        .map(|o| {
            let r = o + off;
            if src == resized {
                return Tap {
                    i0: r,
                    i1: r,
                    w1: 0.0,
                };
            }
            let x = ((r as f32 + 0.5) * ratio - 0.5).max(0.0);
            let i0 = (x.floor() as usize).min(src - 1);
            let i1 = (i0 + 1).min(src - 1);
            Tap {
                i0,
                i1,
                w1: x - i0 as f32,
            }
        })
        .collect()
}

impl ImagePrep {
    /// Tables for frames of shape `src = [H, W, C]`.
    pub fn new(input: &ImageInput, src: [usize; 3]) -> ImagePrep {
        let [h, w, c] = src;
        let [rh, rw] = input.resize.unwrap_or([h, w]);
        let [ch, cw] = input.crop.unwrap_or([rh, rw]);
        let mean = input.mean.clone().unwrap_or_else(|| vec![0.0; c]);
        let std = input.std.clone().unwrap_or_else(|| vec![1.0; c]);
        ImagePrep {
            src,
            out: [c, ch, cw],
            ys: taps(h, rh, ch),
            xs: taps(w, rw, cw),
            scale: std.iter().map(|s| 1.0 / (255.0 * s)).collect(),
            bias: mean.iter().zip(&std).map(|(m, s)| -m / s).collect(),
        }
    }

    /// Output shape `[C, h, w]`.
    pub fn out_shape(&self) -> [usize; 3] {
        self.out
    }

    /// Bytes of one source frame.
    pub fn src_len(&self) -> usize {
        self.src.iter().product()
    }

    /// Values of one output frame.
    pub fn out_len(&self) -> usize {
        self.out.iter().product()
    }

    /// Preprocesses one frame (`src_len()` bytes) into `out` (`out_len()` values, CHW).
    pub fn apply(&self, frame: &[u8], out: &mut [f32]) {
        let [_, w, c] = self.src;
        let [_, oh, ow] = self.out;
        let plane = oh * ow;
        let px = |y: usize, x: usize, k: usize| frame[(y * w + x) * c + k] as f32;
        for (oy, ty) in self.ys.iter().enumerate() {
            for (ox, tx) in self.xs.iter().enumerate() {
                for k in 0..c {
                    let v = if ty.w1 == 0.0 && tx.w1 == 0.0 {
                        px(ty.i0, tx.i0, k)
                    } else {
                        let top = px(ty.i0, tx.i0, k) * (1.0 - tx.w1) + px(ty.i0, tx.i1, k) * tx.w1;
                        let bot = px(ty.i1, tx.i0, k) * (1.0 - tx.w1) + px(ty.i1, tx.i1, k) * tx.w1;
                        top * (1.0 - ty.w1) + bot * ty.w1
                    };
                    out[k * plane + oy * ow + ox] = v * self.scale[k] + self.bias[k];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input(resize: Option<[usize; 2]>, crop: Option<[usize; 2]>) -> ImageInput {
        ImageInput {
            feature: "x".into(),
            resize,
            crop,
            mean: None,
            std: None,
        }
    }

    #[test]
    fn crop_is_centred_and_chw() {
        // 4x4x2 image, value = 10*y + x (+100 in channel 1); crop 2x2 takes rows/cols 1..3
        let mut img = vec![0u8; 4 * 4 * 2];
        for y in 0..4 {
            for x in 0..4 {
                img[(y * 4 + x) * 2] = (10 * y + x) as u8;
                img[(y * 4 + x) * 2 + 1] = (100 + 10 * y + x) as u8;
            }
        }
        let p = ImagePrep::new(&input(None, Some([2, 2])), [4, 4, 2]);
        let mut out = vec![0.0; p.out_len()];
        p.apply(&img, &mut out);
        let px: Vec<u8> = out.iter().map(|v| (v * 255.0).round() as u8).collect();
        assert_eq!(px, vec![11, 12, 21, 22, 111, 112, 121, 122]);
    }

    #[test]
    fn bilinear_resize_matches_half_pixel_centres() {
        // 1x2 → 1x4 upsampling: torch.nn.functional.interpolate(mode="bilinear",
        // align_corners=False) gives [0, 0.25, 0.75, 1] * 255 for a [0, 255] row.
        let img = vec![0u8, 255];
        let p = ImagePrep::new(&input(Some([1, 4]), None), [1, 2, 1]);
        let mut out = vec![0.0; 4];
        p.apply(&img, &mut out);
        let want = [0.0, 0.25, 0.75, 1.0];
        for (a, b) in out.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{out:?}");
        }
    }

    #[test]
    fn normalisation_is_per_channel() {
        let img = vec![255u8, 0];
        let mut i = input(None, None);
        i.mean = Some(vec![0.5, 0.5]);
        i.std = Some(vec![0.25, 0.5]);
        let p = ImagePrep::new(&i, [1, 1, 2]);
        let mut out = vec![0.0; 2];
        p.apply(&img, &mut out);
        assert_eq!(out, vec![2.0, -1.0]);
    }
}
