//! `ptpdata stats STORE`.

use std::path::PathBuf;

use anyhow::Context;
use ptpdata_schemas::Store;

use crate::util::print_json;

/// Arguments of `ptpdata stats`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The store directory.
    pub store: PathBuf,
    /// Only this feature.
    #[arg(long)]
    pub feature: Option<String>,
    /// Include per-episode statistics (JSON output only prints them).
    #[arg(long)]
    pub episodes: bool,
    /// Print stats.json content (global, and per episode with --episodes) as JSON.
    #[arg(long)]
    pub json: bool,
}

fn fmt_vec(v: &[f64]) -> String {
    const SHOW: usize = 6;
    let mut s: Vec<String> = v.iter().take(SHOW).map(|x| format!("{x:.4}")).collect();
    if v.len() > SHOW {
        s.push(format!("… ({} more)", v.len() - SHOW));
    }
    format!("[{}]", s.join(", "))
}

impl Args {
    pub fn run(&self) -> anyhow::Result<i32> {
        let store = Store::open(&self.store)
            .with_context(|| format!("cannot open store {}", self.store.display()))?;
        let mut stats = store.stats().context("cannot read stats.json")?;
        if let Some(f) = &self.feature {
            if !stats.features.contains_key(f) {
                let names: Vec<&String> = stats.features.keys().collect();
                anyhow::bail!(
                    "no feature {f:?} in {}; features: {names:?}",
                    self.store.display()
                );
            }
            stats.features.retain(|k, _| k == f);
            stats.image_histograms.retain(|k, _| k == f);
            for e in &mut stats.episodes {
                e.features.retain(|k, _| k == f);
            }
        }
        if !self.episodes {
            stats.episodes.clear();
        }
        if self.json {
            print_json(&stats)?;
            return Ok(0);
        }
        use std::io::Write;
        let mut o = std::io::stdout().lock();
        for feat in &store.manifest().features {
            let Some(s) = stats.features.get(&feat.name) else {
                continue;
            };
            let unit = if feat.is_image() {
                "  (per channel, scaled to [0, 1])"
            } else {
                ""
            };
            writeln!(
                o,
                "{}  {} {:?}  count {}{unit}",
                feat.name, feat.dtype, feat.shape, s.count
            )?;
            for (name, v) in [
                ("mean", &s.mean),
                ("std", &s.std),
                ("min", &s.min),
                ("max", &s.max),
                ("q01", &s.q01),
                ("q50", &s.q50),
                ("q99", &s.q99),
            ] {
                writeln!(o, "  {name:5} {}", fmt_vec(v))?;
            }
        }
        if !stats.quantiles_exact {
            writeln!(o, "note: some quantiles come from a systematic sample (store too large for exact ones)")?;
        }
        Ok(0)
    }
}
