//! Past-token prediction: which action tokens enter the loss (REFERENCE §2), and the
//! self-verification score used at test time (§3).
//!
//! A window has `horizon` action tokens: `n_obs - 1` past ones, the current one (index
//! `n_obs - 1`) and the future. PTP does not change the model, only the loss: without it the
//! loss covers the current token and the future; with full PTP every token; with `K` the `K`
//! past tokens nearest to the present as well.

use serde::{Deserialize, Serialize};

/// The `--ptp` setting.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Ptp {
    /// Loss from token `n_obs - 1`: a_t and the future (plain Diffusion Policy).
    None,
    /// Loss on all `horizon` tokens.
    Full,
    /// Loss from token `n_obs - K - 1` (ldp's `past_steps_reg = K`).
    Past(usize),
}

impl Ptp {
    /// The names [`FromStr`](std::str::FromStr) accepts (besides a number K of past tokens), for help texts and shell
    /// completions.
    pub const NAMES: &'static [&'static str] = &["none", "full"];
}

impl std::str::FromStr for Ptp {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "none" => Ok(Ptp::None),
            "full" => Ok(Ptp::Full),
            k => k.parse().map(Ptp::Past).map_err(|_| {
                format!("--ptp must be none, full or a number of past tokens, not {s:?}")
            }),
        }
    }
}

impl std::fmt::Display for Ptp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Ptp::None => write!(f, "none"),
            Ptp::Full => write!(f, "full"),
            Ptp::Past(k) => write!(f, "{k}"),
        }
    }
}

impl Ptp {
    /// First action token in the loss, or an error when `K >= n_obs - 1` (there are only
    /// `n_obs - 1` past tokens; use `full` for all of them).
    pub fn first_token(self, n_obs: usize) -> Result<usize, String> {
        match self {
            Ptp::None => Ok(n_obs.saturating_sub(1)),
            Ptp::Full => Ok(0),
            Ptp::Past(k) => {
                if k >= n_obs.saturating_sub(1) {
                    Err(format!(
                        "--ptp {k} needs at least {k} + 1 past tokens besides the current one, but \
                         n_obs {n_obs} gives {} past tokens; use --ptp full, or K < {}",
                        n_obs.saturating_sub(1),
                        n_obs.saturating_sub(1)
                    ))
                } else {
                    Ok(n_obs - k - 1)
                }
            }
        }
    }

    /// The per-token loss mask, `horizon` entries.
    pub fn mask(self, n_obs: usize, horizon: usize) -> Result<Vec<bool>, String> {
        let first = self.first_token(n_obs)?;
        Ok((0..horizon).map(|i| i >= first).collect())
    }
}

/// Self-verification scores: for each of `n` samples (`[n, horizon, d]` row-major, normalised),
/// the MSE of its first `past.len() / d` tokens against the executed past actions (normalised,
/// `[n_past, d]`), mean over time and dims. Lower is better.
pub fn verification_scores(
    samples: &[f32],
    n: usize,
    horizon: usize,
    d: usize,
    past: &[f32],
) -> Vec<f32> {
    let np = past.len() / d.max(1);
    (0..n)
        .map(|i| {
            let s = &samples[i * horizon * d..][..np * d];
            if np == 0 {
                return 0.0;
            }
            s.iter()
                .zip(past)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f32>()
                / (np * d) as f32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_masks() {
        let m = |p: Ptp| p.mask(4, 8).unwrap();
        assert_eq!(
            m(Ptp::None),
            [false, false, false, true, true, true, true, true]
        );
        assert_eq!(m(Ptp::Full), [true; 8]);
        assert_eq!(
            m(Ptp::Past(1)),
            [false, false, true, true, true, true, true, true]
        );
        assert_eq!(
            m(Ptp::Past(2)),
            [false, true, true, true, true, true, true, true]
        );
        assert!(Ptp::Past(3).mask(4, 8).is_err(), "K = n_obs - 1 is refused");
        assert!(Ptp::Past(9).mask(4, 8).unwrap_err().contains("--ptp 9"));
        assert_eq!(Ptp::None.first_token(16).unwrap(), 15);
        assert_eq!("full".parse::<Ptp>().unwrap(), Ptp::Full);
        assert_eq!("3".parse::<Ptp>().unwrap(), Ptp::Past(3));
        assert!("x".parse::<Ptp>().is_err());
    }

    #[test]
    fn verification_picks_the_matching_past() {
        // three samples of 4 tokens x 2 dims; the executed past is 2 tokens
        let past = [0.5, -0.5, 0.25, 0.0];
        let mut samples = vec![0.9f32; 3 * 4 * 2];
        samples[8..12].copy_from_slice(&past); // sample 1 matches exactly
        samples[16..20].copy_from_slice(&[0.4, -0.4, 0.3, 0.1]); // sample 2 is close
        let s = verification_scores(&samples, 3, 4, 2, &past);
        assert_eq!(s[1], 0.0);
        assert!(s[2] < s[0]);
        let best = s
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))
            .unwrap()
            .0;
        assert_eq!(best, 1);
    }
}
