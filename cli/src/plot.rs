//! `loss.png`: training and validation loss against step, log-scale, drawn straight into an RGB
//! buffer (a plotting library would be most of this binary's dependencies for one chart).

use std::path::Path;

use anyhow::Context;

const W: usize = 720;
const H: usize = 400;
const L: usize = 70; // left margin
const R: usize = 20;
const T: usize = 30;
const B: usize = 40;

/// 3x5 glyphs, rows top to bottom, 3 bits each (MSB left).
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        'e' => [7, 5, 7, 4, 7],
        'a' => [0, 7, 1, 7, 7],
        'i' => [2, 0, 2, 2, 2],
        'l' => [4, 4, 4, 4, 7],
        'n' => [0, 6, 5, 5, 5],
        'o' => [0, 7, 5, 5, 7],
        'p' => [7, 5, 7, 4, 4],
        'r' => [0, 7, 4, 4, 4],
        's' => [7, 4, 7, 1, 7],
        't' => [4, 7, 4, 4, 7],
        'v' => [0, 5, 5, 5, 2],
        _ => [0; 5],
    }
}

struct Canvas {
    px: Vec<u8>,
}

impl Canvas {
    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < W && (y as usize) < H {
            let i = (y as usize * W + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [u8; 3]) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()) as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            self.set(
                (x0 + (x1 - x0) * t).round() as i64,
                (y0 + (y1 - y0) * t).round() as i64,
                c,
            );
        }
    }

    fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3]) {
        for (k, ch) in s.chars().enumerate() {
            for (r, bits) in glyph(ch).iter().enumerate() {
                for b in 0..3 {
                    if bits >> (2 - b) & 1 == 1 {
                        for dy in 0..2 {
                            for dx in 0..2 {
                                self.set(x + (k as i64 * 4 + b) * 2 + dx, y + r as i64 * 2 + dy, c);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Reads `metrics.csv` (step, lr, loss, grad_norm, val_loss, …) and writes the plot.
pub fn loss_plot(metrics: &Path, out: &Path) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(metrics)
        .with_context(|| format!("cannot read {}", metrics.display()))?;
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let (Some(step), Some(loss)) = (
            f.first().and_then(|s| s.parse::<f64>().ok()),
            f.get(2).and_then(|s| s.parse::<f64>().ok()),
        ) else {
            continue;
        };
        if loss > 0.0 && loss.is_finite() {
            train.push((step, loss));
        }
        if let Some(v) = f.get(4).and_then(|s| s.parse::<f64>().ok()) {
            if v > 0.0 && v.is_finite() {
                val.push((step, v));
            }
        }
    }
    let mut c = Canvas {
        px: vec![255; W * H * 3],
    };
    let all: Vec<f64> = train.iter().chain(&val).map(|p| p.1.log10()).collect();
    let (lo, hi) = all
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let (lo, hi) = if all.is_empty() {
        (-1.0, 0.0)
    } else {
        (lo.floor(), hi.ceil().max(lo.floor() + 1.0))
    };
    let smax = train.iter().chain(&val).map(|p| p.0).fold(1.0, f64::max);
    let (pw, ph) = ((W - L - R) as f64, (H - T - B) as f64);
    let xy = |s: f64, v: f64| {
        (
            L as f64 + s / smax * pw,
            T as f64 + (hi - v.log10()) / (hi - lo) * ph,
        )
    };
    let grey = [225, 225, 225];
    let ink = [40, 40, 40];
    // grid: each power of ten, and 5 step ticks
    let mut e = lo;
    while e <= hi + 1e-9 {
        let y = T as f64 + (hi - e) / (hi - lo) * ph;
        c.line((L as f64, y), ((W - R) as f64, y), grey);
        c.text(8, y as i64 - 5, &format!("1e{}", e as i64), ink);
        e += 1.0;
    }
    for k in 0..=5 {
        let s = smax * k as f64 / 5.0;
        let x = L as f64 + s / smax * pw;
        c.line((x, T as f64), (x, (H - B) as f64), grey);
        c.text(
            x as i64 - 8,
            (H - B + 8) as i64,
            &format!("{}", s.round() as u64),
            ink,
        );
    }
    c.line((L as f64, T as f64), (L as f64, (H - B) as f64), ink);
    c.line(
        (L as f64, (H - B) as f64),
        ((W - R) as f64, (H - B) as f64),
        ink,
    );
    c.text((W / 2 - 16) as i64, (H - 14) as i64, "step", ink);
    let blue = [31, 119, 180];
    let red = [214, 39, 40];
    for w in train.windows(2) {
        c.line(xy(w[0].0, w[0].1), xy(w[1].0, w[1].1), blue);
    }
    for &(s, v) in &val {
        let (x, y) = xy(s, v);
        for d in -3i64..=3 {
            c.set(x as i64 + d, y as i64, red);
            c.set(x as i64, y as i64 + d, red);
        }
    }
    for w in val.windows(2) {
        c.line(xy(w[0].0, w[0].1), xy(w[1].0, w[1].1), red);
    }
    c.text((W - 200) as i64, 8, "train loss", blue);
    c.text((W - 100) as i64, 8, "val loss", red);
    write_png(out, &c.px)
}

fn write_png(path: &Path, rgb: &[u8]) -> anyhow::Result<()> {
    let f =
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(f), W as u32, H as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header()?;
    w.write_image_data(rgb)?;
    Ok(())
}
