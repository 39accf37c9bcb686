//! The PNG charts ptpdata writes — `loss.png` of a training run, the episode summary of `ptpdata
//! view --png`, and (in [`crate::report`]) `results.png` of an experiment — drawn straight into
//! an RGB buffer: a plotting library would be most of the binary's dependencies for three charts.

use std::path::Path;

use ptpdata_schemas::{FeatureKind, Store, Values};

use crate::{io, Error, Result};

const W: usize = 720;
const H: usize = 400;
const L: usize = 70; // left margin
const R: usize = 20;
const T: usize = 30;
const B: usize = 40;

/// 3x5 glyphs, rows top to bottom, 3 bits each (MSB left).
fn glyph(c: char) -> [u8; 5] {
    match c.to_ascii_lowercase() {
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
        'a' => [0, 7, 1, 7, 7],
        'b' => [4, 4, 7, 5, 7],
        'c' => [0, 7, 4, 4, 7],
        'd' => [1, 1, 7, 5, 7],
        'e' => [7, 5, 7, 4, 7],
        'f' => [3, 4, 7, 4, 4],
        'g' => [7, 5, 7, 1, 7],
        'h' => [4, 4, 7, 5, 5],
        'i' => [2, 0, 2, 2, 2],
        'j' => [1, 0, 1, 5, 7],
        'k' => [4, 5, 6, 5, 5],
        'l' => [4, 4, 4, 4, 7],
        'm' => [0, 7, 7, 5, 5],
        'n' => [0, 6, 5, 5, 5],
        'o' => [0, 7, 5, 5, 7],
        'p' => [7, 5, 7, 4, 4],
        'q' => [7, 5, 7, 1, 1],
        'r' => [0, 7, 4, 4, 4],
        's' => [7, 4, 7, 1, 7],
        't' => [4, 7, 4, 4, 7],
        'u' => [0, 5, 5, 5, 7],
        'v' => [0, 5, 5, 5, 2],
        'w' => [0, 5, 5, 7, 7],
        'x' => [0, 5, 2, 2, 5],
        'y' => [5, 5, 7, 1, 7],
        'z' => [7, 1, 2, 4, 7],
        '%' => [5, 1, 2, 4, 5],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        ',' => [0, 0, 0, 2, 4],
        '/' => [1, 1, 2, 4, 4],
        ':' => [0, 2, 0, 2, 0],
        '=' => [0, 7, 0, 7, 0],
        '+' => [0, 2, 7, 2, 0],
        '_' => [0, 0, 0, 0, 7],
        '[' => [3, 2, 2, 2, 3],
        ']' => [6, 2, 2, 2, 6],
        _ => [0; 5],
    }
}

pub(crate) struct Canvas {
    px: Vec<u8>,
    w: usize,
    h: usize,
}

impl Canvas {
    pub(crate) fn new(w: usize, h: usize) -> Canvas {
        Canvas {
            px: vec![255; w * h * 3],
            w,
            h,
        }
    }

    pub(crate) fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let i = (y as usize * self.w + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    pub(crate) fn line(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [u8; 3]) {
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

    pub(crate) fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3]) {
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
pub fn loss_plot(metrics: &Path, out: &Path) -> Result<()> {
    let text = std::fs::read_to_string(metrics).map_err(io(metrics, "cannot read"))?;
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
    let mut c = Canvas::new(W, H);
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
    write_png(out, &c)
}

pub(crate) fn write_png(path: &Path, c: &Canvas) -> Result<()> {
    let rgb = &c.px;
    let f = std::fs::File::create(path).map_err(io(path, "cannot create"))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(f), c.w as u32, c.h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let png_error = |source| Error::Png {
        path: path.to_path_buf(),
        source,
    };
    let mut w = enc.write_header().map_err(png_error)?;
    w.write_image_data(rgb).map_err(png_error)?;
    Ok(())
}

pub(crate) const PALETTE: [[u8; 3]; 6] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
];

impl Canvas {
    pub(crate) fn rect(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, c: [u8; 3]) {
        for y in y0.min(y1).round() as i64..=y0.max(y1).round() as i64 {
            for x in x0.min(x1).round() as i64..=x0.max(x1).round() as i64 {
                self.set(x, y, c);
            }
        }
    }
}

/// One series of [`episode_plot`]: a name and a value per frame.
pub struct Series {
    pub name: String,
    pub values: Vec<f64>,
}

/// A camera row of [`episode_plot`]: its name, frame shape and every frame's HWC bytes.
pub struct CameraFrames<'a> {
    pub name: String,
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub px: &'a [u8],
}

/// The static summary of `ptpdata view --png`: for each camera a row of frames every `k` steps
/// (the frame index under each), then one panel per group of curves (actions, state) against the
/// frame index, with the group's value range and each series' name in its colour.
pub fn episode_plot(
    title: &str,
    frames: usize,
    cameras: &[CameraFrames<'_>],
    panels: &[(&str, Vec<Series>)],
    out: &Path,
) -> Result<()> {
    const PW: usize = 1000;
    const THUMB: usize = 96;
    const PANEL: usize = 220;
    const SHOWN: usize = 14; // series drawn per panel (the rest named as "+N more")
    let per_row = 8usize.min(frames.max(1));
    let k = frames.div_ceil(per_row).max(1);
    let cam_h = cameras.len() * (THUMB + 34);
    let legend_rows: usize = panels
        .iter()
        .map(|(_, s)| s.len().min(SHOWN).div_ceil(4) + usize::from(s.len() > SHOWN))
        .sum();
    let height = 40 + cam_h + panels.len() * (PANEL + 50) + legend_rows * 16 + 20;
    let mut c = Canvas::new(PW, height);
    let ink = [40, 40, 40];
    let grey = [225, 225, 225];
    c.text(10, 10, title, ink);
    let mut y0 = 40usize;
    for cam in cameras {
        c.text(10, y0 as i64, &cam.name, ink);
        let scale = THUMB as f64 / cam.h.max(1) as f64;
        let tw = ((cam.w as f64 * scale) as usize).max(1);
        let frame_bytes = cam.h * cam.w * cam.c;
        for (slot, t) in (0..frames).step_by(k).enumerate() {
            let x0 = 10 + slot * (tw + 8);
            if x0 + tw > PW {
                break;
            }
            let img = &cam.px[t * frame_bytes..(t + 1) * frame_bytes];
            for yy in 0..THUMB {
                let sy = ((yy as f64 / scale) as usize).min(cam.h - 1);
                for xx in 0..tw {
                    let sx = ((xx as f64 / scale) as usize).min(cam.w - 1);
                    let p = (sy * cam.w + sx) * cam.c;
                    let rgb = if cam.c >= 3 {
                        [img[p], img[p + 1], img[p + 2]]
                    } else {
                        [img[p]; 3]
                    };
                    c.set((x0 + xx) as i64, (y0 + 14 + yy) as i64, rgb);
                }
            }
            c.text(x0 as i64, (y0 + 16 + THUMB) as i64, &format!("t={t}"), ink);
        }
        y0 += THUMB + 34;
    }
    for (title, series) in panels {
        let (top, bottom) = (y0 + 20, y0 + 20 + PANEL);
        let (left, right) = (L, PW - R);
        let all = series.iter().flat_map(|s| s.values.iter().copied());
        let (lo, hi) = all
            .filter(|v| v.is_finite())
            .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
        let (lo, hi) = if lo > hi {
            (0.0, 1.0)
        } else if hi - lo < 1e-12 {
            (lo - 0.5, hi + 0.5)
        } else {
            (lo, hi)
        };
        c.text(10, y0 as i64, title, ink);
        for k in 0..=4 {
            let y = top as f64 + k as f64 / 4.0 * PANEL as f64;
            c.line((left as f64, y), (right as f64, y), grey);
            let v = hi - (hi - lo) * k as f64 / 4.0;
            c.text(4, y as i64 - 5, &format!("{v:.3}"), ink);
        }
        c.line((left as f64, top as f64), (left as f64, bottom as f64), ink);
        c.line(
            (left as f64, bottom as f64),
            (right as f64, bottom as f64),
            ink,
        );
        let span = (frames.max(2) - 1) as f64;
        let x_of = |t: usize| left as f64 + t as f64 / span * (right - left) as f64;
        for k in 0..=5 {
            let t = (span * k as f64 / 5.0).round() as usize;
            c.text(x_of(t) as i64 - 6, bottom as i64 + 6, &format!("{t}"), ink);
        }
        c.text((PW / 2) as i64 - 20, bottom as i64 + 20, "frame", ink);
        let y_of = |v: f64| top as f64 + (hi - v) / (hi - lo) * PANEL as f64;
        for (i, s) in series.iter().take(SHOWN).enumerate() {
            let col = PALETTE[i % PALETTE.len()];
            for t in 1..s.values.len() {
                let (a, b) = (s.values[t - 1], s.values[t]);
                if a.is_finite() && b.is_finite() {
                    c.line((x_of(t - 1), y_of(a)), (x_of(t), y_of(b)), col);
                }
            }
        }
        let mut ly = bottom + 36;
        for (i, s) in series.iter().take(SHOWN).enumerate() {
            let col = PALETTE[i % PALETTE.len()];
            c.text((10 + (i % 4) * 245) as i64, ly as i64, &s.name, col);
            if i % 4 == 3 {
                ly += 16;
            }
        }
        if series.len() > SHOWN {
            ly += 16;
            c.text(
                10,
                ly as i64,
                &format!("+{} more", series.len() - SHOWN),
                ink,
            );
        }
        let rows = series.len().min(SHOWN).div_ceil(4) + usize::from(series.len() > SHOWN);
        y0 = bottom + 30 + rows * 16 + 20;
    }
    write_png(out, &c)
}

/// `ptpdata view --png`'s chart of episode `episode` of the store in `store`: its cameras and its
/// action and state curves, written to `png`; what was drawn, as JSON.
pub fn store_episode_plot(store: &Path, episode: usize, png: &Path) -> Result<serde_json::Value> {
    let path = store;
    let store = Store::open(path)?;
    let n_eps = store.episodes().len();
    if episode >= n_eps {
        return Err(Error::Json {
            path: path.to_path_buf(),
            what: format!("episode {episode} does not exist (the store has {n_eps})"),
        });
    }
    let feats = store.manifest().features.clone();
    let all: Vec<usize> = (0..feats.len()).collect();
    let vals = store.read_episode_values(episode, &all)?;
    let n = store.episodes()[episode].length as usize;
    let mut cameras = Vec::new();
    let (mut actions, mut state) = (Vec::new(), Vec::new());
    for (f, v) in feats.iter().zip(&vals) {
        if f.is_image() {
            if let Values::Uint8(px) = v {
                cameras.push(CameraFrames {
                    name: f.name.clone(),
                    h: f.shape[0],
                    w: f.shape[1],
                    c: f.shape[2],
                    px,
                });
            }
            continue;
        }
        let d = f.elements().max(1);
        let target = match f.kind {
            FeatureKind::Action => &mut actions,
            FeatureKind::State => &mut state,
            _ => continue,
        };
        for j in 0..d {
            target.push(Series {
                name: if d == 1 {
                    f.name.clone()
                } else {
                    format!("{}[{j}]", f.name)
                },
                values: (0..n).map(|t| v.get_f64(t * d + j)).collect(),
            });
        }
    }
    let title = format!(
        "{} episode {episode} ({})  {n} frames",
        store.manifest().dataset_name,
        store.episodes()[episode].source_name
    );
    let panels = [("actions", actions), ("state", state)];
    let panels: Vec<(&str, Vec<Series>)> =
        panels.into_iter().filter(|(_, s)| !s.is_empty()).collect();
    episode_plot(&title, n, &cameras, &panels, png)?;
    Ok(serde_json::json!({
        "png": png.display().to_string(),
        "episode": episode,
        "frames": n,
        "cameras": cameras.iter().map(|c| c.name.clone()).collect::<Vec<_>>(),
        "series": panels.iter().map(|(k, s)| (k.to_string(), s.len())).collect::<std::collections::BTreeMap<_, _>>(),
    }))
}
