//! The window spec and the exact Diffusion Policy / ldp window semantics (REFERENCE §1).
//!
//! A window covers `sequence_length = (horizon - n_obs) + n_obs * subsample` consecutive steps of
//! one episode, starting at an episode-local index `start` that runs over
//! `[-pad_before, len - sequence_length + pad_after]` (DP's `create_indices`, both pads clamped to
//! `[0, sequence_length - 1]`). Steps outside the episode replicate its first / last frame (DP's
//! `sample_sequence`) and are marked as padding (LeRobot's `*_is_pad`).
//!
//! Inside the window, the history is subsampled as ldp does (`past[subsample-1::subsample]`): the
//! `n_obs` history positions are `subsample-1, 2*subsample-1, …, n_obs*subsample-1`, the last one
//! being the current step `t`. Observations are taken at the history positions; actions at the
//! history positions followed by the `horizon - n_obs` dense future positions, so action slot
//! `n_obs - 1` is `a_t`, aligned index for index with the last observation.

use serde::Serialize;

use crate::{Error, Result};

/// The shape of a training window.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct WindowSpec {
    /// History length (observations per window).
    pub n_obs: usize,
    /// Action tokens per window: past (`n_obs - 1`), current, future (`horizon - n_obs`).
    pub horizon: usize,
    /// History stride (ldp's `subsample`); the future stays dense.
    pub subsample: usize,
    /// Steps a window may start before the episode (clamped to `sequence_length - 1`).
    pub pad_before: usize,
    /// Steps a window may run past the episode's end (clamped to `sequence_length - 1`).
    pub pad_after: usize,
}

impl WindowSpec {
    /// The long-history PTP setting: 16 observations, 32 action tokens, DP's end-to-end pads.
    pub const PTP_LONG: WindowSpec = WindowSpec {
        n_obs: 16,
        horizon: 32,
        subsample: 1,
        pad_before: 1,
        pad_after: 16,
    };

    /// The windows `ptpdata train` samples (and `ptpdata sample` and the Python `Windows` show
    /// by default): anchored at every step from the episode's first on (`pad_before = n_obs ·
    /// subsample − 1`, the missing history padded with the first frame) and up to `horizon −
    /// n_obs` steps past its end (the future padded with the last action).
    pub fn training(n_obs: usize, horizon: usize, subsample: usize) -> WindowSpec {
        WindowSpec {
            n_obs,
            horizon,
            subsample,
            pad_before: (n_obs * subsample).saturating_sub(1),
            pad_after: horizon.saturating_sub(n_obs),
        }
    }

    /// Checks the spec.
    pub fn validate(&self) -> Result<()> {
        if self.n_obs == 0 || self.subsample == 0 {
            return Err(Error::Spec(format!(
                "n_obs ({}) and subsample ({}) must be at least 1",
                self.n_obs, self.subsample
            )));
        }
        if self.horizon < self.n_obs {
            return Err(Error::Spec(format!(
                "horizon ({}) must be at least n_obs ({}): action tokens cover the history and the future",
                self.horizon, self.n_obs
            )));
        }
        Ok(())
    }

    /// Steps covered by one window.
    pub fn sequence_length(&self) -> usize {
        (self.horizon - self.n_obs) + self.n_obs * self.subsample
    }

    /// `pad_before` clamped as DP clamps it.
    pub fn pad_before_clamped(&self) -> usize {
        self.pad_before.min(self.sequence_length() - 1)
    }

    /// `pad_after` clamped as DP clamps it.
    pub fn pad_after_clamped(&self) -> usize {
        self.pad_after.min(self.sequence_length() - 1)
    }

    /// Window-relative positions of the observations.
    pub fn obs_positions(&self) -> Vec<usize> {
        (1..=self.n_obs).map(|k| k * self.subsample - 1).collect()
    }

    /// Window-relative positions of the action tokens.
    pub fn action_positions(&self) -> Vec<usize> {
        let mut p = self.obs_positions();
        let h = self.n_obs * self.subsample;
        p.extend(h..h + (self.horizon - self.n_obs));
        p
    }

    /// Window-relative position of the current step `t`.
    pub fn current_position(&self) -> usize {
        self.n_obs * self.subsample - 1
    }

    /// The range of window starts for an episode of `len` steps, empty when the episode is too
    /// short.
    pub fn starts(&self, len: usize) -> std::ops::RangeInclusive<i64> {
        let min = -(self.pad_before_clamped() as i64);
        let max = len as i64 - self.sequence_length() as i64 + self.pad_after_clamped() as i64;
        min..=max
    }
}

/// One window: an episode and a start step (episode-local, may be negative).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Window {
    /// Position of the episode in the sampler's episode list.
    pub episode: u32,
    /// Episode-local index of the window's first step.
    pub start: i64,
}

/// Where window position `p` reads from in an episode of `len` steps: (local frame, is padding).
pub fn frame_at(start: i64, p: usize, len: usize) -> (usize, bool) {
    let s = start + p as i64;
    let clamped = s.clamp(0, len as i64 - 1);
    (clamped as usize, s != clamped)
}

/// Diffusion Policy's index row for a window: `[buffer_start, buffer_end, sample_start,
/// sample_end]`, with buffer indices global (`episode_from` = the episode's first global row).
pub fn dp_index(spec: &WindowSpec, start: i64, len: usize, episode_from: u64) -> [i64; 4] {
    let l = spec.sequence_length() as i64;
    let e = episode_from as i64;
    let buffer_start = start.max(0) + e;
    let buffer_end = (start + l).min(len as i64) + e;
    let start_offset = buffer_start - (start + e);
    let end_offset = (start + l + e) - buffer_end;
    [buffer_start, buffer_end, start_offset, l - end_offset]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ptp_long_positions() {
        let s = WindowSpec::PTP_LONG;
        assert_eq!(s.sequence_length(), 32);
        assert_eq!(s.obs_positions(), (0..16).collect::<Vec<_>>());
        assert_eq!(s.action_positions(), (0..32).collect::<Vec<_>>());
        assert_eq!(s.current_position(), 15);
    }

    #[test]
    fn subsampled_history_ends_at_the_current_step() {
        let s = WindowSpec {
            n_obs: 3,
            horizon: 5,
            subsample: 4,
            pad_before: 100,
            pad_after: 100,
        };
        assert_eq!(s.sequence_length(), 2 + 12);
        assert_eq!(s.obs_positions(), [3, 7, 11]);
        assert_eq!(s.action_positions(), [3, 7, 11, 12, 13]);
        assert_eq!(s.current_position(), 11);
        assert_eq!(s.pad_before_clamped(), 13);
        assert_eq!(s.starts(10), -13..=9);
    }

    #[test]
    fn edges_replicate_and_are_marked() {
        assert_eq!(frame_at(-2, 0, 5), (0, true));
        assert_eq!(frame_at(-2, 2, 5), (0, false));
        assert_eq!(frame_at(3, 3, 5), (4, true));
        // DP: window starting 2 before an episode at global row 10, length 4 of 5
        let s = WindowSpec {
            n_obs: 2,
            horizon: 4,
            subsample: 1,
            pad_before: 3,
            pad_after: 0,
        };
        assert_eq!(dp_index(&s, -2, 5, 10), [10, 12, 2, 4]);
        assert_eq!(dp_index(&s, 1, 5, 10), [11, 15, 0, 4]);
    }
}
