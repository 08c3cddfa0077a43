//! The goal-distance curriculum (`docs/conventions.md#curriculum`, `nav_task.py:456-560`): the level starts at 0,
//! goals are drawn at U[5, 5 + 15·level] m, and every 200 finished episodes the level moves by
//! +0.05 (success rate > 0.6) or −0.02 (< 0.3).

use serde::{Deserialize, Serialize};

/// Finished episodes per curriculum decision.
pub const WINDOW: usize = 200;

/// The curriculum level and its running counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Curriculum {
    /// Level in [0, 1].
    pub level: f64,
    episodes: usize,
    successes: usize,
}

impl Curriculum {
    /// Starts at `level` (clamped to [0, 1]).
    pub fn at(level: f64) -> Self {
        Self {
            level: level.clamp(0.0, 1.0),
            ..Self::default()
        }
    }

    /// The goal-distance range (m) for the current level.
    pub fn goal_range(&self) -> (f64, f64) {
        (5.0, 5.0 + 15.0 * self.level)
    }

    /// Counts one finished episode and updates the level once a window is full.
    pub fn record(&mut self, success: bool) {
        self.episodes += 1;
        self.successes += usize::from(success);
        if self.episodes >= WINDOW {
            let rate = self.successes as f64 / self.episodes as f64;
            if rate > 0.6 {
                self.level = (self.level + 0.05).min(1.0);
            } else if rate < 0.3 {
                self.level = (self.level - 0.02).max(0.0);
            }
            self.episodes = 0;
            self.successes = 0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn level_moves_per_window() {
        let mut c = Curriculum::default();
        for k in 0..WINDOW {
            c.record(k % 10 < 7);
        }
        assert!((c.level - 0.05).abs() < 1e-12);
        assert_eq!(c.goal_range(), (5.0, 5.75));
        for _ in 0..WINDOW - 1 {
            c.record(false);
        }
        assert!(
            (c.level - 0.05).abs() < 1e-12,
            "no decision before the window is full"
        );
        c.record(false);
        assert!((c.level - 0.03).abs() < 1e-12);
        let mut low = Curriculum::default();
        (0..WINDOW).for_each(|_| low.record(false));
        assert_eq!(low.level, 0.0);
        let mut mid = Curriculum::at(0.5);
        (0..WINDOW).for_each(|k| mid.record(k % 2 == 0));
        assert_eq!(mid.level, 0.5);
    }
}
