//! The three rule-based detectors of Table 2 (`docs/conventions.md#baseline-rules`) and the step-count
//! control (`docs/method.md#baselines`), as per-step scores for [`crate::evaluate`].
//! Each runs over the labelled steps of an episode only, in order; the three rules alarm on a score
//! above 0.5 with patience 1 ([`BASELINE_RULE`]), the control under the detector's own rule.
//! Positions are 3-D, after each step's action.

use crate::labels::distance;
use navheads_heads::AlarmRule;
use navheads_heads::{ActionKind, Direction};

/// Steps in the stagnation window (`compare_from_gt.py`: W = 5).
pub const STAGNATION_WINDOW: usize = 5;
/// The agent is stagnating when it stayed within this radius of the window's first position, metres.
pub const STAGNATION_RADIUS_M: f64 = 0.5;
/// A forward action that moves less than this failed, metres.
pub const ACTION_FAILURE_MIN_MOVE_M: f64 = 0.01;
/// Alarm rule shared by the baselines: score > 0.5, P = 1 (so uncertainty fires when action_prob < 0.5).
pub const BASELINE_RULE: AlarmRule = AlarmRule {
    threshold: 0.5,
    direction: Direction::Above,
    patience: 1,
};

/// Position stagnation (Marder-Eppstein et al.): 1 when every one of the last 5 positions lies within
/// 0.5 m of the position 5 steps back; 0 until 6 positions are buffered.
pub fn stagnation_scores(positions: &[[f64; 3]]) -> Vec<f64> {
    (0..positions.len())
        .map(|t| {
            if t < STAGNATION_WINDOW {
                return 0.0;
            }
            let base = &positions[t - STAGNATION_WINDOW];
            let max_disp = positions[t + 1 - STAGNATION_WINDOW..=t]
                .iter()
                .map(|p| distance(p, base))
                .fold(0.0, f64::max);
            if max_disp < STAGNATION_RADIUS_M {
                1.0
            } else {
                0.0
            }
        })
        .collect()
}

/// Action failure (ETPNav): 1 when the step's action is a forward move and the position moved less
/// than 0.01 m since the previous labelled step; 0 otherwise and on the first step.
pub fn action_failure_scores(actions: &[ActionKind], positions: &[[f64; 3]]) -> Vec<f64> {
    actions
        .iter()
        .zip(positions)
        .enumerate()
        .map(|(t, (a, p))| {
            let failed = *a == ActionKind::Forward
                && t > 0
                && distance(p, &positions[t - 1]) < ACTION_FAILURE_MIN_MOVE_M;
            if failed { 1.0 } else { 0.0 }
        })
        .collect()
}

/// Action-probability uncertainty: 1 − action_prob, 0 where the probability is unknown.
pub fn uncertainty_scores(action_probs: &[Option<f64>]) -> Vec<f64> {
    action_probs
        .iter()
        .map(|p| p.map_or(0.0, |p| 1.0 - p))
        .collect()
}

/// The control for ours: its rule on a signal that passes τ at every step where R_t exists, so it
/// fires at the first step ours could (W + P − 1 scored steps in) in every episode that lasts that
/// long. What ours detects beyond it, the heads detect; what it matches, the episode's length does.
pub fn step_count_scores(ours: &[Vec<f64>], rule: &AlarmRule) -> Vec<Vec<f64>> {
    let pass = match rule.direction {
        Direction::Above => rule.threshold + 1.0,
        Direction::Below => rule.threshold - 1.0,
    };
    ours.iter()
        .map(|r| {
            r.iter()
                .map(|v| if v.is_nan() { f64::NAN } else { pass })
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stagnation_needs_six_positions_and_half_a_metre() {
        // x = 0, 0.1, …, 0.7 along one axis.
        let pos: Vec<[f64; 3]> = (0..8).map(|i| [i as f64 * 0.1, 0.0, 0.0]).collect();
        let s = stagnation_scores(&pos);
        // t = 5: window 0..=5, max displacement 0.5 m, not < 0.5 -> 0. Before t = 5: warm-up 0.
        assert_eq!(s, vec![0.0; 8]);
        let still: Vec<[f64; 3]> = (0..7).map(|i| [i as f64 * 0.05, 0.0, 0.0]).collect();
        // t = 5: max |p - p0| = 0.25 < 0.5 -> 1; t = 6: 0.30 - 0.05 = 0.25 -> 1.
        assert_eq!(
            stagnation_scores(&still),
            vec![0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0]
        );
    }

    #[test]
    fn action_failure_only_on_forward() {
        let pos = [
            [0.0, 0.0, 0.0],
            [0.0, 0.0, 0.005],
            [0.0, 0.0, 0.005],
            [0.0, 0.0, 0.3],
        ];
        let acts = [
            ActionKind::Forward,
            ActionKind::Forward,
            ActionKind::TurnLeft,
            ActionKind::Forward,
        ];
        assert_eq!(action_failure_scores(&acts, &pos), vec![0.0, 1.0, 0.0, 0.0]);
    }

    #[test]
    fn uncertainty_is_one_minus_prob() {
        assert_eq!(
            uncertainty_scores(&[Some(0.25), None, Some(1.0)]),
            vec![0.75, 0.0, 0.0]
        );
    }

    #[test]
    fn step_count_passes_wherever_r_t_exists() {
        let r_t = vec![vec![f64::NAN, f64::NAN, 0.97, 1.02], vec![]];
        for (direction, threshold) in [(Direction::Above, 0.9), (Direction::Below, 1.1)] {
            let rule = AlarmRule {
                threshold,
                direction,
                patience: 2,
            };
            let s = step_count_scores(&r_t, &rule);
            assert!(s[0][0].is_nan() && s[0][1].is_nan() && s[1].is_empty());
            for v in &s[0][2..] {
                assert!(match direction {
                    Direction::Above => *v > threshold,
                    Direction::Below => *v < threshold,
                });
            }
        }
    }
}
