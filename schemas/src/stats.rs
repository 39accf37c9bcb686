//! `stats.json`: per-feature normalization statistics, global and per episode.
//!
//! Every feature gets `min, max, mean, std, count, q01, q10, q50, q90, q99`, one value per element
//! (per channel for images, scaled to `[0, 1]` as LeRobot does). `std` is the population standard
//! deviation (numpy's default, `ddof = 0`); quantiles use numpy's default linear interpolation.
//!
//! Why the numbers can be trusted:
//! - per-episode statistics are exact (the episode is in memory when it is written);
//! - global `count/mean/std/min/max` merge the per-episode ones with the parallel-variance formula
//!   (Chan et al.), which is exact up to floating-point rounding;
//! - image quantiles are exact: uint8 has 256 values, so a per-channel histogram is the data;
//! - other global quantiles are exact while a feature has at most [`QUANTILE_EXACT_CAP`] values
//!   per element; beyond that they come from a deterministic systematic sample (every k-th value)
//!   and `quantiles_exact` says `false`. The samples of one builder share a budget of
//!   [`BUILDER_BUDGET_BYTES`] (a feature 100,000 elements wide keeps fewer values per element
//!   than a 7-d action), so memory is bounded in total, whatever the features' widths;
//! - images (kind `image`, shape `[H, W, C]`) get statistics per channel whatever their dtype:
//!   uint8 from histograms as above, other dtypes (float images) from moments and a sample per
//!   channel, unscaled;
//! - per-episode statistics are kept for features of at most [`PER_EPISODE_MAX_DIMS`] values
//!   (elements, or channels for images); wider features have global statistics only, which keeps
//!   `stats.json` (and its memory) small for very wide features.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::feature::Feature;
use crate::values::{EpisodeData, Values};

/// Format version of `stats.json`.
pub const STATS_VERSION: u32 = 1;
/// Values per element kept for exact global quantiles of non-image features.
pub const QUANTILE_EXACT_CAP: usize = 1 << 20;
/// Bytes all quantile samples of one [`StatsBuilder`] may hold together (ingest keeps a few
/// builders alive at once: one per worker and the merged one).
pub const BUILDER_BUDGET_BYTES: usize = 32 << 20;
/// Values per element (or channel) kept at least, however wide the features.
pub const QUANTILE_MIN_CAP: usize = 32;
/// Features with more statistics dimensions than this get no per-episode statistics.
pub const PER_EPISODE_MAX_DIMS: usize = 4096;
/// The quantiles every feature gets.
pub const QUANTILES: [f64; 5] = [0.01, 0.10, 0.50, 0.90, 0.99];

/// Statistics of one feature over some frames; every vector has one entry per element/channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[allow(missing_docs)]
pub struct FeatureStats {
    /// Frames covered.
    pub count: u64,
    #[serde(deserialize_with = "nan_vec")]
    pub min: Vec<f64>,
    #[serde(deserialize_with = "nan_vec")]
    pub max: Vec<f64>,
    #[serde(deserialize_with = "nan_vec")]
    pub mean: Vec<f64>,
    #[serde(deserialize_with = "nan_vec")]
    pub std: Vec<f64>,
    #[serde(deserialize_with = "nan_vec")]
    pub q01: Vec<f64>,
    #[serde(deserialize_with = "nan_vec")]
    pub q10: Vec<f64>,
    #[serde(deserialize_with = "nan_vec")]
    pub q50: Vec<f64>,
    #[serde(deserialize_with = "nan_vec")]
    pub q90: Vec<f64>,
    #[serde(deserialize_with = "nan_vec")]
    pub q99: Vec<f64>,
}

/// JSON has no NaN: serde_json writes it as `null` (a feature holding NaN with
/// `--allow-nonfinite`), and this reads `null` back as NaN.
fn nan_vec<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    let v: Vec<Option<f64>> = Deserialize::deserialize(d)?;
    Ok(v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
}

/// Per-episode statistics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    /// The episode.
    pub episode_index: u64,
    /// Statistics per feature name.
    pub features: BTreeMap<String, FeatureStats>,
}

/// The whole `stats.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StoreStats {
    /// [`STATS_VERSION`].
    pub version: u32,
    /// False when some global quantile came from a sample (see module docs).
    pub quantiles_exact: bool,
    /// Global statistics per feature name.
    pub features: BTreeMap<String, FeatureStats>,
    /// Per-channel 256-bin histograms of each image feature (kept so that appends stay exact).
    pub image_histograms: BTreeMap<String, Vec<Vec<u64>>>,
    /// Per-episode statistics, in episode order.
    pub episodes: Vec<EpisodeStats>,
}

/// Linear-interpolated quantile of a sorted slice (numpy's default method).
fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    sorted[lo] + (pos - lo as f64) * (sorted[hi] - sorted[lo])
}

/// Linear-interpolated quantile of data given as a 256-bin histogram, values scaled by `scale`.
fn quantile_hist(hist: &[u64], q: f64, scale: f64) -> f64 {
    let n: u64 = hist.iter().sum();
    if n == 0 {
        return f64::NAN;
    }
    let nth = |k: u64| -> f64 {
        let mut acc = 0u64;
        for (b, &c) in hist.iter().enumerate() {
            acc += c;
            if acc > k {
                return b as f64 * scale;
            }
        }
        (hist.len() - 1) as f64 * scale
    };
    let pos = q * (n - 1) as f64;
    let lo = pos.floor() as u64;
    let hi = pos.ceil() as u64;
    let (a, b) = (nth(lo), nth(hi));
    a + (pos - lo as f64) * (b - a)
}

/// Running moments of one element: count, min, max, mean, M2.
#[derive(Clone, Copy, Debug)]
struct Moments {
    n: u64,
    min: f64,
    max: f64,
    mean: f64,
    m2: f64,
}

impl Moments {
    const EMPTY: Moments = Moments {
        n: 0,
        min: f64::INFINITY,
        max: f64::NEG_INFINITY,
        mean: 0.0,
        m2: 0.0,
    };

    /// Chan et al.'s parallel combination.
    fn merge(&mut self, o: &Moments) {
        if o.n == 0 {
            return;
        }
        if self.n == 0 {
            *self = *o;
            return;
        }
        let n = self.n + o.n;
        let delta = o.mean - self.mean;
        self.mean += delta * o.n as f64 / n as f64;
        self.m2 += o.m2 + delta * delta * self.n as f64 * o.n as f64 / n as f64;
        self.n = n;
        self.min = self.min.min(o.min);
        self.max = self.max.max(o.max);
    }

    fn std(&self) -> f64 {
        if self.n == 0 {
            f64::NAN
        } else {
            (self.m2 / self.n as f64).max(0.0).sqrt()
        }
    }

    fn from_stats(s: &FeatureStats, d: usize) -> Moments {
        Moments {
            n: s.count,
            min: s.min[d],
            max: s.max[d],
            mean: s.mean[d],
            m2: s.std[d] * s.std[d] * s.count as f64,
        }
    }
}

/// A bounded systematic sample of one element's values.
#[derive(Clone, Debug, Default)]
struct Sketch {
    stride: u64,
    seen: u64,
    values: Vec<f64>,
    cap: usize,
}

impl Sketch {
    fn new(cap: usize) -> Sketch {
        Sketch {
            cap,
            ..Sketch::default()
        }
    }

    fn push(&mut self, v: f64) {
        if self.stride == 0 {
            self.stride = 1;
        }
        if self.seen.is_multiple_of(self.stride) {
            if self.values.len() == self.values.capacity() {
                // grow by doubling, but never past the cap (+1 before halving)
                let extra = self
                    .values
                    .len()
                    .max(8)
                    .min(self.cap + 1 - self.values.len());
                self.values.reserve_exact(extra);
            }
            self.values.push(v);
            if self.values.len() > self.cap {
                self.halve();
            }
        }
        self.seen += 1;
    }

    /// Keeps every other value and doubles the stride.
    fn halve(&mut self) {
        let mut kept = Vec::with_capacity(self.cap + 1);
        kept.extend(self.values.iter().step_by(2).copied());
        self.values = kept;
        self.stride = self.stride.max(1) * 2;
    }

    fn exact(&self) -> bool {
        self.stride <= 1
    }
}

/// Accumulates one feature's global statistics.
#[derive(Clone, Debug)]
struct Accum {
    moments: Vec<Moments>,
    /// Per channel, for images.
    hist: Option<Vec<Vec<u64>>>,
    /// Per element, for everything else.
    sketch: Vec<Sketch>,
}

/// Builds [`StoreStats`] episode by episode. One builder per writer thread; merge them in order.
#[derive(Clone, Debug)]
pub struct StatsBuilder {
    features: Vec<Feature>,
    accums: Vec<Accum>,
    episodes: Vec<EpisodeStats>,
}

/// Whether statistics of `f` are per channel (an `[H, W, C]` image of any dtype).
fn per_channel(f: &Feature) -> bool {
    f.kind == crate::feature::FeatureKind::Image && f.shape.len() == 3
}

fn dims_of(f: &Feature) -> usize {
    if per_channel(f) {
        f.shape[2].max(1)
    } else {
        f.elements().max(1)
    }
}

impl StatsBuilder {
    /// An empty builder for these features.
    pub fn new(features: &[Feature]) -> Self {
        // One budget for every sample of the builder.
        let sketches: usize = features
            .iter()
            .filter(|f| !f.is_image())
            .map(dims_of)
            .sum::<usize>()
            .max(1);
        let cap = (BUILDER_BUDGET_BYTES / 8 / sketches).clamp(QUANTILE_MIN_CAP, QUANTILE_EXACT_CAP);
        let accums = features
            .iter()
            .map(|f| Accum {
                moments: vec![Moments::EMPTY; dims_of(f)],
                hist: f.is_image().then(|| vec![vec![0u64; 256]; f.shape[2]]),
                sketch: if f.is_image() {
                    Vec::new()
                } else {
                    vec![Sketch::new(cap); dims_of(f)]
                },
            })
            .collect();
        StatsBuilder {
            features: features.to_vec(),
            accums,
            episodes: Vec::new(),
        }
    }

    /// Computes the exact statistics of one episode and folds them into the global ones.
    pub fn add_episode(&mut self, episode_index: u64, data: &EpisodeData) {
        let mut per = BTreeMap::new();
        for ((f, acc), col) in self
            .features
            .iter()
            .zip(&mut self.accums)
            .zip(&data.columns)
        {
            let st = if f.is_image() {
                let Values::Uint8(px) = col else { continue };
                let c = f.shape[2];
                let mut hist = vec![vec![0u64; 256]; c];
                count_channels(px, c, &mut hist);
                for (g, h) in acc
                    .hist
                    .as_mut()
                    .expect("image accum")
                    .iter_mut()
                    .zip(&hist)
                {
                    for (a, b) in g.iter_mut().zip(h) {
                        *a += *b;
                    }
                }
                stats_from_hist(&hist, data.len as u64)
            } else {
                // Per element, or per channel of a float image (all its pixels).
                let d = dims_of(f);
                let per_value = col.len() / d.max(1);
                let mut st = FeatureStats::empty(d, data.len as u64);
                let mut column = vec![0f64; per_value];
                for j in 0..d {
                    for (t, x) in column.iter_mut().enumerate() {
                        *x = col.get_f64(t * d + j);
                    }
                    for &x in &column {
                        acc.sketch[j].push(x);
                    }
                    let m = moments_of(&column);
                    column.sort_by(f64::total_cmp);
                    st.set_moments(j, &m);
                    st.set_quantiles(j, |q| quantile_sorted(&column, q));
                }
                st
            };
            for (j, m) in acc.moments.iter_mut().enumerate() {
                let mut e = Moments::from_stats(&st, j);
                // moments count values: pixels for per-channel images
                if per_channel(f) && !f.is_image() {
                    e.n = (col.len() / dims_of(f).max(1)) as u64;
                    e.m2 = st.std[j] * st.std[j] * e.n as f64;
                }
                m.merge(&e);
            }
            if dims_of(f) <= PER_EPISODE_MAX_DIMS {
                per.insert(f.name.clone(), st);
            }
        }
        self.episodes.push(EpisodeStats {
            episode_index,
            features: per,
        });
    }

    /// Appends `other`'s episodes after this builder's and merges the global accumulators.
    pub fn merge(&mut self, other: StatsBuilder) {
        for (a, b) in self.accums.iter_mut().zip(other.accums) {
            for (m, o) in a.moments.iter_mut().zip(&b.moments) {
                m.merge(o);
            }
            if let (Some(h), Some(o)) = (a.hist.as_mut(), b.hist.as_ref()) {
                for (x, y) in h.iter_mut().zip(o) {
                    for (p, q) in x.iter_mut().zip(y) {
                        *p += *q;
                    }
                }
            }
            for (s, o) in a.sketch.iter_mut().zip(b.sketch) {
                if o.seen == 0 {
                    continue;
                }
                if s.stride <= 1 && o.stride <= 1 {
                    for v in o.values {
                        s.push(v);
                    }
                } else {
                    // Sampled on either side: keep a systematic sample at the coarser stride.
                    let step = (s.stride.max(o.stride) / o.stride.max(1)).max(1) as usize;
                    for v in o.values.into_iter().step_by(step) {
                        s.values.push(v);
                    }
                    s.stride = s.stride.max(o.stride).max(2);
                    s.seen += o.seen;
                    while s.values.len() > s.cap {
                        s.halve();
                    }
                }
            }
        }
        self.episodes.extend(other.episodes);
    }

    /// Seeds the builder with an existing store's per-episode statistics and image histograms
    /// (for `--append`). Non-image quantile samples are re-fed through
    /// [`StatsBuilder::feed_values`] by the caller, who re-reads those (small) columns.
    pub fn seed_from(&mut self, old: &StoreStats) {
        for (f, acc) in self.features.iter().zip(&mut self.accums) {
            if let (Some(h), Some(old_h)) = (acc.hist.as_mut(), old.image_histograms.get(&f.name)) {
                for (x, y) in h.iter_mut().zip(old_h) {
                    for (p, q) in x.iter_mut().zip(y) {
                        *p += *q;
                    }
                }
            }
            if dims_of(f) > PER_EPISODE_MAX_DIMS || per_channel(f) && !f.is_image() {
                // No per-episode statistics (too wide), or ones whose counts are frames, not
                // pixels: the global moments carry the old episodes.
                if let Some(st) = old.features.get(&f.name) {
                    for (j, m) in acc.moments.iter_mut().enumerate() {
                        let mut e = Moments::from_stats(st, j);
                        if per_channel(f) {
                            e.n = st.count * (f.shape[0] * f.shape[1]) as u64;
                            e.m2 = st.std[j] * st.std[j] * e.n as f64;
                        }
                        m.merge(&e);
                    }
                }
                continue;
            }
            for ep in &old.episodes {
                if let Some(st) = ep.features.get(&f.name) {
                    for (j, m) in acc.moments.iter_mut().enumerate() {
                        m.merge(&Moments::from_stats(st, j));
                    }
                }
            }
        }
        self.episodes.extend(old.episodes.iter().cloned());
    }

    /// Feeds values of a non-image feature into the quantile sample only (moments untouched).
    pub fn feed_values(&mut self, feature: usize, values: &Values) {
        let d = dims_of(&self.features[feature]);
        let acc = &mut self.accums[feature];
        if acc.hist.is_some() {
            return;
        }
        for i in 0..values.len() {
            acc.sketch[i % d].push(values.get_f64(i));
        }
    }

    /// The finished statistics; episodes sorted by index.
    pub fn finish(mut self) -> StoreStats {
        let mut exact = true;
        let mut features = BTreeMap::new();
        let mut image_histograms = BTreeMap::new();
        for (f, acc) in self.features.iter().zip(self.accums) {
            let n = acc.moments.first().map_or(0, |m| m.n);
            let st = if let Some(hist) = acc.hist {
                let mut st = stats_from_hist(&hist, n);
                // Moments from the histogram are exact; keep them rather than the merged ones.
                st.count = n;
                image_histograms.insert(f.name.clone(), hist);
                st
            } else {
                let mut st = FeatureStats::empty(acc.moments.len(), n);
                for (j, (m, mut sk)) in acc.moments.iter().zip(acc.sketch).enumerate() {
                    exact &= sk.exact();
                    st.set_moments(j, m);
                    sk.values.sort_by(f64::total_cmp);
                    st.set_quantiles(j, |q| quantile_sorted(&sk.values, q));
                }
                if per_channel(f) {
                    // the moments counted pixels; `count` is frames
                    st.count = n / (f.shape[0] * f.shape[1]).max(1) as u64;
                }
                st
            };
            features.insert(f.name.clone(), st);
        }
        self.episodes.sort_by_key(|e| e.episode_index);
        StoreStats {
            version: STATS_VERSION,
            quantiles_exact: exact,
            features,
            image_histograms,
            episodes: self.episodes,
        }
    }
}

/// Per-channel histograms of interleaved pixels. For 3 channels, two pixels per step into two
/// sets of `u32` bins, so consecutive increments rarely hit the same counter (the dependency
/// chain that makes a naive histogram slow); blocks keep the `u32` bins from overflowing.
fn count_channels(px: &[u8], c: usize, hist: &mut [Vec<u64>]) {
    if c == 3 {
        for block in px.chunks(3 << 30) {
            let mut h = [[0u32; 256]; 6];
            let mut pairs = block.chunks_exact(6);
            for p in &mut pairs {
                h[0][p[0] as usize] += 1;
                h[1][p[1] as usize] += 1;
                h[2][p[2] as usize] += 1;
                h[3][p[3] as usize] += 1;
                h[4][p[4] as usize] += 1;
                h[5][p[5] as usize] += 1;
            }
            for p in pairs.remainder().chunks_exact(3) {
                h[0][p[0] as usize] += 1;
                h[1][p[1] as usize] += 1;
                h[2][p[2] as usize] += 1;
            }
            for (ch, dst) in hist.iter_mut().enumerate() {
                for (b, d) in dst.iter_mut().enumerate() {
                    *d += u64::from(h[ch][b]) + u64::from(h[ch + 3][b]);
                }
            }
        }
    } else {
        for (i, &p) in px.iter().enumerate() {
            hist[i % c][p as usize] += 1;
        }
    }
}

fn moments_of(xs: &[f64]) -> Moments {
    let mut m = Moments::EMPTY;
    m.n = xs.len() as u64;
    if xs.is_empty() {
        return m;
    }
    m.mean = xs.iter().sum::<f64>() / xs.len() as f64;
    m.m2 = xs.iter().map(|x| (x - m.mean) * (x - m.mean)).sum();
    m.min = xs.iter().copied().fold(f64::INFINITY, f64::min);
    m.max = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    m
}

fn stats_from_hist(hist: &[Vec<u64>], frames: u64) -> FeatureStats {
    const SCALE: f64 = 1.0 / 255.0;
    let mut st = FeatureStats::empty(hist.len(), frames);
    for (j, h) in hist.iter().enumerate() {
        let n: u64 = h.iter().sum();
        let mut m = Moments::EMPTY;
        m.n = n;
        if n > 0 {
            let sum: f64 = h
                .iter()
                .enumerate()
                .map(|(b, &c)| b as f64 * SCALE * c as f64)
                .sum();
            m.mean = sum / n as f64;
            m.m2 = h
                .iter()
                .enumerate()
                .map(|(b, &c)| {
                    let d = b as f64 * SCALE - m.mean;
                    d * d * c as f64
                })
                .sum();
            m.min = h.iter().position(|&c| c > 0).unwrap_or(0) as f64 * SCALE;
            m.max = h.iter().rposition(|&c| c > 0).unwrap_or(0) as f64 * SCALE;
        }
        st.set_moments(j, &m);
        st.set_quantiles(j, |q| quantile_hist(h, q, SCALE));
    }
    st
}

impl FeatureStats {
    fn empty(d: usize, count: u64) -> Self {
        let z = vec![f64::NAN; d];
        FeatureStats {
            count,
            min: z.clone(),
            max: z.clone(),
            mean: z.clone(),
            std: z.clone(),
            q01: z.clone(),
            q10: z.clone(),
            q50: z.clone(),
            q90: z.clone(),
            q99: z,
        }
    }

    fn set_moments(&mut self, j: usize, m: &Moments) {
        self.min[j] = m.min;
        self.max[j] = m.max;
        self.mean[j] = m.mean;
        self.std[j] = m.std();
    }

    fn set_quantiles(&mut self, j: usize, q: impl Fn(f64) -> f64) {
        self.q01[j] = q(QUANTILES[0]);
        self.q10[j] = q(QUANTILES[1]);
        self.q50[j] = q(QUANTILES[2]);
        self.q90[j] = q(QUANTILES[3]);
        self.q99[j] = q(QUANTILES[4]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::feature::{DType, FeatureKind};

    fn feat(name: &str, dtype: DType, shape: Vec<usize>, kind: FeatureKind) -> Feature {
        Feature {
            name: name.into(),
            dtype,
            shape,
            kind,
        }
    }

    #[test]
    fn quantiles_match_numpy_linear() {
        // numpy.quantile([1, 2, 3, 4], [0.01, 0.1, 0.5, 0.9, 0.99]) = 1.03, 1.3, 2.5, 3.7, 3.97
        let s = [1.0, 2.0, 3.0, 4.0];
        let got: Vec<f64> = QUANTILES.iter().map(|&q| quantile_sorted(&s, q)).collect();
        for (g, e) in got.iter().zip([1.03, 1.3, 2.5, 3.7, 3.97]) {
            assert!((g - e).abs() < 1e-12, "{got:?}");
        }
        let mut h = vec![0u64; 256];
        for v in [1usize, 2, 3, 4] {
            h[v] += 1;
        }
        for (&q, e) in QUANTILES.iter().zip([1.03, 1.3, 2.5, 3.7, 3.97]) {
            assert!((quantile_hist(&h, q, 1.0) - e).abs() < 1e-12);
        }
    }

    #[test]
    fn merged_episodes_equal_one_pass() {
        let f = vec![
            feat("a", DType::Float64, vec![2], FeatureKind::Action),
            feat("img", DType::Uint8, vec![1, 2, 3], FeatureKind::Image),
        ];
        let ep = |vals: Vec<f64>, px: Vec<u8>| EpisodeData {
            len: vals.len() / 2,
            columns: vec![Values::Float64(vals), Values::Uint8(px)],
            timestamps: None,
        };
        let e0 = ep(vec![1.0, 10.0, 2.0, 20.0, 3.0, 30.0], (0..18).collect());
        let e1 = ep(vec![7.0, -1.0], (100..106).collect());
        let mut b = StatsBuilder::new(&f);
        b.add_episode(0, &e0);
        let mut b2 = StatsBuilder::new(&f);
        b2.add_episode(1, &e1);
        b.merge(b2);
        let st = b.finish();
        let a = &st.features["a"];
        assert_eq!(a.count, 4);
        let xs = [1.0, 2.0, 3.0, 7.0];
        let mean = xs.iter().sum::<f64>() / 4.0;
        let var = xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / 4.0;
        assert!((a.mean[0] - mean).abs() < 1e-12 && (a.std[0] - var.sqrt()).abs() < 1e-12);
        assert_eq!((a.min[1], a.max[1]), (-1.0, 30.0));
        assert!((a.q50[0] - 2.5).abs() < 1e-12);
        let img = &st.features["img"];
        assert_eq!(img.count, 4);
        // channel 0 holds pixels 0,3,6,..,15 and 100,103
        let ch0: Vec<f64> = [0, 3, 6, 9, 12, 15, 100, 103]
            .iter()
            .map(|&v| v as f64 / 255.0)
            .collect();
        let m0 = ch0.iter().sum::<f64>() / 8.0;
        assert!((img.mean[0] - m0).abs() < 1e-12);
        assert_eq!(img.max[0], 103.0 / 255.0);
        assert_eq!(st.episodes.len(), 2);
        assert_eq!(st.episodes[1].features["a"].mean, vec![7.0, -1.0]);
    }
}
