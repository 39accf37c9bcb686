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

struct Canvas {
    px: Vec<u8>,
    w: usize,
    h: usize,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Canvas {
        Canvas {
            px: vec![255; w * h * 3],
            w,
            h,
        }
    }

    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let i = (y as usize * self.w + x as usize) * 3;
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

fn write_png(path: &Path, c: &Canvas) -> anyhow::Result<()> {
    let rgb = &c.px;
    let f =
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(f), c.w as u32, c.h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header()?;
    w.write_image_data(rgb)?;
    Ok(())
}

const PALETTE: [[u8; 3]; 6] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
];

impl Canvas {
    fn rect(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, c: [u8; 3]) {
        for y in y0.min(y1).round() as i64..=y0.max(y1).round() as i64 {
            for x in x0.min(x1).round() as i64..=x0.max(x1).round() as i64 {
                self.set(x, y, c);
            }
        }
    }
}

/// `results.png` of `ptpdata experiment`: left, decision accuracy and closed-loop success (1 and
/// 8 samples) per policy with their 95 % intervals; right, the held-out validation loss of each
/// run against its training wall time (from the runs' `metrics.csv`).
pub fn results_plot(r: &serde_json::Value, out: &Path) -> anyhow::Result<()> {
    let (w, h) = (1000usize, 440usize);
    let mut c = Canvas::new(w, h);
    let ink = [40, 40, 40];
    let grey = [225, 225, 225];
    let rows: Vec<&serde_json::Value> = r["variants"].as_array().into_iter().flatten().collect();
    // left panel
    let (x0, x1, y0, y1) = (50.0, 560.0, 40.0, 380.0);
    let y = |v: f64| y1 - v.clamp(0.0, 1.0) * (y1 - y0);
    for k in 0..=4 {
        let v = k as f64 / 4.0;
        c.line((x0, y(v)), (x1, y(v)), grey);
        c.text(8, y(v) as i64 - 5, &format!("{:.0}%", 100.0 * v), ink);
    }
    c.line((x0, y0), (x0, y1), ink);
    c.line((x0, y1), (x1, y1), ink);
    let measures: [(&str, [u8; 3]); 3] = [
        ("decision acc", PALETTE[1]),
        ("success 1 sample", PALETTE[0]),
        ("success 8 samples", PALETTE[2]),
    ];
    let group = (x1 - x0) / rows.len().max(1) as f64;
    let bw = group / 4.5;
    for (i, row) in rows.iter().enumerate() {
        let gx = x0 + i as f64 * group + group * 0.12;
        let vals = [
            (
                &row["offline"]["decision_accuracy"],
                &row["offline"]["ci95"],
            ),
            (
                &row["closed_loop"]["samples_1"]["success"],
                &row["closed_loop"]["samples_1"]["ci95"],
            ),
            (
                &row["closed_loop"]["samples_8"]["success"],
                &row["closed_loop"]["samples_8"]["ci95"],
            ),
        ];
        for (m, (v, ci)) in vals.iter().enumerate() {
            let Some(v) = v.as_f64() else { continue };
            let bx = gx + m as f64 * bw;
            c.rect(bx, y(v), bx + bw - 3.0, y1, measures[m].1);
            if let (Some(lo), Some(hi)) = (ci[0].as_f64(), ci[1].as_f64()) {
                let cx = bx + bw / 2.0 - 1.5;
                c.line((cx, y(lo)), (cx, y(hi)), ink);
                c.line((cx - 4.0, y(lo)), (cx + 4.0, y(lo)), ink);
                c.line((cx - 4.0, y(hi)), (cx + 4.0, y(hi)), ink);
            }
        }
        let name = row["name"].as_str().unwrap_or("");
        // every other name a line lower, so that long neighbours do not overlap
        c.text(
            gx as i64,
            (y1 + 10.0) as i64 + (i % 2) as i64 * 14,
            name,
            ink,
        );
    }
    for (m, (label, col)) in measures.iter().enumerate() {
        let lx = 60 + m as i64 * 170;
        c.rect(lx as f64, 12.0, lx as f64 + 10.0, 22.0, *col);
        c.text(lx + 14, 12, label, ink);
    }
    // right panel: validation loss against wall time
    let (px0, px1) = (640.0, 980.0);
    let mut curves = Vec::new();
    for row in &rows {
        if row["name"]
            .as_str()
            .is_some_and(|n| n.ends_with("quarter") || n.ends_with("-best"))
        {
            // kept copies of h16-ptp's run: the same curve
            continue;
        }
        let Some(ck) = row["checkpoint"].as_str() else {
            continue;
        };
        let metrics = Path::new(ck).parent().map(|p| p.join("metrics.csv"));
        let Some(text) = metrics.and_then(|m| std::fs::read_to_string(m).ok()) else {
            continue;
        };
        // cached image variants start after stage 1 and the cache
        let t0 = row["time_offset_seconds"].as_f64().unwrap_or(0.0);
        let mut pts = Vec::new();
        for line in text.lines().skip(1) {
            let f: Vec<&str> = line.split(',').collect();
            let step = f.first().and_then(|s| s.parse::<f64>().ok());
            let val = f.get(4).and_then(|s| s.parse::<f64>().ok());
            let sps = f.get(5).and_then(|s| s.parse::<f64>().ok());
            if let (Some(st), Some(v), Some(sps)) = (step, val, sps) {
                if v > 0.0 && sps > 0.0 {
                    pts.push((t0 + st / sps, v.log10()));
                }
            }
        }
        curves.push((row["name"].as_str().unwrap_or("").to_string(), pts));
    }
    let tmax = curves
        .iter()
        .flat_map(|c| c.1.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    let ls: Vec<f64> = curves
        .iter()
        .flat_map(|c| c.1.iter().map(|p| p.1))
        .collect();
    let (lo, hi) = ls
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let (lo, hi) = if ls.is_empty() {
        (-2.0, 0.0)
    } else {
        (lo.floor(), hi.ceil().max(lo.floor() + 1.0))
    };
    let xy = |t: f64, v: f64| {
        (
            px0 + t / tmax * (px1 - px0),
            y0 + (hi - v) / (hi - lo) * (y1 - y0),
        )
    };
    let mut e = lo;
    while e <= hi + 1e-9 {
        let yy = y0 + (hi - e) / (hi - lo) * (y1 - y0);
        c.line((px0, yy), (px1, yy), grey);
        c.text(
            px0 as i64 - 40,
            yy as i64 - 5,
            &format!("1e{}", e as i64),
            ink,
        );
        e += 1.0;
    }
    c.line((px0, y0), (px0, y1), ink);
    c.line((px0, y1), (px1, y1), ink);
    for k in 0..=4 {
        let t = tmax * k as f64 / 4.0;
        c.text(
            xy(t, lo).0 as i64 - 8,
            (y1 + 10.0) as i64,
            &format!("{}", t.round() as u64),
            ink,
        );
    }
    c.text(
        px0 as i64 + 60,
        (y1 + 30.0) as i64,
        "train wall time (s)",
        ink,
    );
    c.text(px0 as i64, 12, "val loss", ink);
    for (i, (name, pts)) in curves.iter().enumerate() {
        let col = PALETTE[(i + 3) % PALETTE.len()];
        for p in pts.windows(2) {
            c.line(xy(p[0].0, p[0].1), xy(p[1].0, p[1].1), col);
        }
        if let [p] = pts.as_slice() {
            // a run validated once (the end-to-end baseline stopped by its time limit early)
            let (x, y) = xy(p.0, p.1);
            c.rect(x - 3.0, y - 3.0, x + 3.0, y + 3.0, col);
        }
        // three names a row, so that four or more runs stay on the canvas
        let (lx, ly) = (
            px0 as i64 + 90 + (i % 3) as i64 * 90,
            12 + (i / 3) as i64 * 14,
        );
        c.text(lx, ly, name, col);
    }
    write_png(out, &c)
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
) -> anyhow::Result<()> {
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
