//! The memory decision, measured offline: at the point of a demonstration where the expert
//! commits to one of the two targets, which target does a sequence of actions head for?
//!
//! Both tasks end at one of two places (square-long's pegs, aloha-return's start spots). A
//! *signature* per target is the mean action, over training demonstrations with that target, at
//! 90 % of the episode — where the memory profile shows the state is fully determined by the
//! target (the gripper over its peg or spot) — restricted to the action dimensions that place the
//! gripper ([`DecisionSpec::dims`]). A sequence of actions *heads for* target `k` by how much it
//! closes the distance to signature `k` from its start to its end; it chooses the target it
//! closes in on more.
//!
//! The *decision step* of a demonstration is the first step from halfway on (where the memory
//! statistic puts the state alone at chance) at which the demonstration's own next
//! [`DecisionSpec::lookahead`] actions choose decisively — by more than 0.3 of the distance
//! between the two signatures. (A tenth is not enough on square-long: the hover circle's 3 cm
//! radius then counts as a choice, and the demonstrations' own "choices" at those steps were
//! right only 10 of 20 times on the quick run's held-out set; at 0.3 they are right 20 of 20, at
//! steps ~150–185 of episodes of 233–270, where the gripper has just left the hover.) A policy asked at that step, with the history it would have had,
//! is then scored on whether its predicted future chooses the demonstration's target. The
//! demonstrations' own choice at their decision steps is the ceiling of that score.

use serde::{Deserialize, Serialize};

/// What the decision is measured on for a task.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DecisionSpec {
    /// Action dimensions that place the gripper (square-long: the grip-site x, y; aloha-return:
    /// the six joint targets).
    pub dims: Vec<usize>,
    /// Actions after the current one whose last is compared with the current one.
    pub lookahead: usize,
    /// Fraction of the episode at which the signatures are taken.
    pub signature_at: f64,
    /// Fraction of the signatures' distance a choice must win by to be decisive.
    pub margin: f64,
}

impl DecisionSpec {
    /// The spec for `task` (`square-long` or `aloha-return`).
    pub fn for_task(task: &str) -> DecisionSpec {
        DecisionSpec {
            dims: if task == "square-long" {
                vec![0, 1]
            } else {
                (0..6).collect()
            },
            lookahead: 14,
            signature_at: 0.9,
            margin: 0.3,
        }
    }
}

/// The two targets' signatures, from training episodes' actions (`[steps][action_dim]`) and
/// their target modes (0 or 1). `None` if a mode has no episode.
pub fn signatures(
    spec: &DecisionSpec,
    episodes: &[Vec<Vec<f32>>],
    modes: &[usize],
) -> Option<[Vec<f64>; 2]> {
    let mut sum = [vec![0.0; spec.dims.len()], vec![0.0; spec.dims.len()]];
    let mut n = [0usize; 2];
    for (ep, &m) in episodes.iter().zip(modes) {
        if ep.is_empty() || m > 1 {
            continue;
        }
        let t = ((spec.signature_at * ep.len() as f64) as usize).min(ep.len() - 1);
        for (k, &d) in spec.dims.iter().enumerate() {
            sum[m][k] += f64::from(ep[t][d]);
        }
        n[m] += 1;
    }
    if n[0] == 0 || n[1] == 0 {
        return None;
    }
    for m in 0..2 {
        for v in &mut sum[m] {
            *v /= n[m] as f64;
        }
    }
    Some(sum)
}

fn dist(spec: &DecisionSpec, a: &[f32], sig: &[f64]) -> f64 {
    spec.dims
        .iter()
        .zip(sig)
        .map(|(&d, s)| (f64::from(a[d]) - s).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// How much moving from action `from` to action `to` closes in on each signature.
pub fn approach(spec: &DecisionSpec, sigs: &[Vec<f64>; 2], from: &[f32], to: &[f32]) -> [f64; 2] {
    [0, 1].map(|k| dist(spec, from, &sigs[k]) - dist(spec, to, &sigs[k]))
}

/// The target a move from `from` to `to` heads for, and whether decisively.
pub fn choose(
    spec: &DecisionSpec,
    sigs: &[Vec<f64>; 2],
    from: &[f32],
    to: &[f32],
) -> (usize, bool) {
    let a = approach(spec, sigs, from, to);
    let gap: f64 = sigs[0]
        .iter()
        .zip(&sigs[1])
        .map(|(p, q)| (p - q).powi(2))
        .sum::<f64>()
        .sqrt();
    let k = usize::from(a[1] > a[0]);
    (k, (a[1] - a[0]).abs() > spec.margin * gap)
}

/// The decision step of a demonstration (its actions), with the target its own future chooses
/// there; `None` if it never chooses decisively after halfway.
pub fn decision_step(
    spec: &DecisionSpec,
    sigs: &[Vec<f64>; 2],
    actions: &[Vec<f32>],
) -> Option<(usize, usize)> {
    let n = actions.len();
    (n / 2..n.saturating_sub(spec.lookahead)).find_map(|t| {
        let (k, decisive) = choose(spec, sigs, &actions[t], &actions[t + spec.lookahead]);
        decisive.then_some((t, k))
    })
}

/// 1-NN accuracy of guessing `labels` of the `query` vectors from the labelled `reference`
/// vectors (the memory statistic of held-out episodes against training ones).
pub fn nn_accuracy(
    query: &[Vec<f32>],
    labels: &[usize],
    reference: &[Vec<f32>],
    ref_labels: &[usize],
) -> f64 {
    if query.is_empty() || reference.is_empty() {
        return f64::NAN;
    }
    let mut ok = 0;
    for (q, &l) in query.iter().zip(labels) {
        let best = reference
            .iter()
            .enumerate()
            .min_by(|a, b| {
                let d = |r: &Vec<f32>| r.iter().zip(q).map(|(x, y)| (x - y) * (x - y)).sum::<f32>();
                d(a.1).total_cmp(&d(b.1))
            })
            .map(|(j, _)| ref_labels[j]);
        ok += usize::from(best == Some(l));
    }
    ok as f64 / query.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> DecisionSpec {
        DecisionSpec {
            dims: vec![0],
            lookahead: 2,
            signature_at: 0.9,
            margin: 0.1,
        }
    }

    #[test]
    fn signatures_choices_and_the_decision_step() {
        // mode 0 ends at x = -1, mode 1 at x = +1; both hover at 0 until step 6 of 10
        let ep = |end: f32| -> Vec<Vec<f32>> {
            (0..10)
                .map(|t| {
                    vec![if t < 6 {
                        0.0
                    } else {
                        end * (t - 5) as f32 / 4.0
                    }]
                })
                .collect()
        };
        let eps = vec![ep(-1.0), ep(1.0), ep(-1.0)];
        let sigs = signatures(&spec(), &eps, &[0, 1, 0]).unwrap();
        assert!((sigs[0][0] + 1.0).abs() < 1e-6 && (sigs[1][0] - 1.0).abs() < 1e-6);
        assert_eq!(choose(&spec(), &sigs, &[0.0], &[0.5]), (1, true));
        assert_eq!(choose(&spec(), &sigs, &[0.0], &[-0.5]), (0, true));
        assert!(
            !choose(&spec(), &sigs, &[0.0], &[0.01]).1,
            "a tiny move is not decisive"
        );
        // hovering until 5, then moving: the first decisive step looks 2 ahead into the move
        assert_eq!(decision_step(&spec(), &sigs, &eps[1]), Some((5, 1)));
        assert_eq!(decision_step(&spec(), &sigs, &eps[0]), Some((5, 0)));
        let still: Vec<Vec<f32>> = (0..10).map(|_| vec![0.0]).collect();
        assert_eq!(decision_step(&spec(), &sigs, &still), None);
        assert!(
            signatures(&spec(), &eps[..1], &[0]).is_none(),
            "one mode only"
        );
    }

    #[test]
    fn nearest_neighbour_against_a_reference_set() {
        let r = vec![vec![0.0], vec![10.0]];
        assert_eq!(
            nn_accuracy(&[vec![1.0], vec![9.0]], &[0, 1], &r, &[0, 1]),
            1.0
        );
        assert_eq!(
            nn_accuracy(&[vec![1.0], vec![9.0]], &[1, 0], &r, &[0, 1]),
            0.0
        );
    }
}
