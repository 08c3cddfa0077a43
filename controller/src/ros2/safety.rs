//! What holds a real robot at zero besides the server's pulse (`crate::heartbeat`): an input that
//! went stale. Each watched entry of the input list (`super::inputs`) has its own limit; the limits
//! are short (0.2–0.3 s) so that, with one control period on top, the robot is commanded zero
//! within 0.5 s of the fault, the same bound as `diff_drive_controller`'s `cmd_vel_timeout`
//! (`docs/conventions.md`, "Sources").

use std::time::Duration;

use super::waiting::Silence;

/// When each input last arrived, against its limit; inputs are named by their index in the list.
#[derive(Debug, Clone)]
pub struct Freshness {
    /// `None`: the input is not watched (it never holds the robot).
    limits: Vec<Option<Duration>>,
    last: Vec<Option<Duration>>,
}

impl Freshness {
    /// One limit per input, in the list's order; nothing has arrived yet.
    pub fn new(limits: Vec<Option<Duration>>) -> Self {
        Self {
            last: vec![None; limits.len()],
            limits,
        }
    }

    /// Input `input` delivered a usable message at `at`.
    pub fn saw(&mut self, input: usize, at: Duration) {
        if let Some(last) = self.last.get_mut(input) {
            *last = Some(at);
        }
    }

    /// The first watched input that is stale at `now` (one that never arrived is stale).
    pub fn stale(&self, now: Duration) -> Option<usize> {
        self.limits
            .iter()
            .zip(&self.last)
            .position(|(limit, last)| {
                limit.is_some_and(|limit| last.is_none_or(|t| now.saturating_sub(t) > limit))
            })
    }

    /// Why watched input `input` holds the robot at `now`, if it does.
    pub fn silence(&self, input: usize, now: Duration) -> Option<Silence> {
        let limit = (*self.limits.get(input)?)?;
        match self.last.get(input).copied().flatten() {
            None => Some(Silence::NoMessage),
            Some(t) if now.saturating_sub(t) > limit => Some(Silence::Stale {
                age_s: now.saturating_sub(t).as_secs_f64(),
                limit_s: limit.as_secs_f64(),
            }),
            Some(_) => None,
        }
    }

    /// Seconds since input `input` last arrived, if it has.
    pub fn age_s(&self, input: usize, now: Duration) -> Option<f64> {
        self.last
            .get(input)
            .copied()
            .flatten()
            .map(|t| now.saturating_sub(t).as_secs_f64())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_input_is_stale_past_its_limit_or_before_it_arrives() {
        let ms = Duration::from_millis;
        // Odometry, points, camera, and a scan merged into the points that is not watched.
        let (odometry, points, camera, scan) = (0, 1, 2, 3);
        let mut f = Freshness::new(vec![Some(ms(200)), Some(ms(300)), Some(ms(300)), None]);
        assert_eq!(f.stale(ms(0)), Some(odometry));
        f.saw(odometry, ms(0));
        f.saw(points, ms(0));
        assert_eq!(f.stale(ms(10)), Some(camera));
        f.saw(camera, ms(10));
        assert_eq!(
            f.stale(ms(200)),
            None,
            "exactly at the limit is still fresh, and the unwatched scan never arrived"
        );
        assert_eq!(f.stale(ms(201)), Some(odometry));
        f.saw(odometry, ms(201));
        assert_eq!(f.stale(ms(301)), Some(points));
        assert_eq!(f.age_s(camera, ms(310)), Some(0.3));
        assert_eq!(f.age_s(scan, ms(310)), None);
        assert_eq!(f.silence(scan, ms(310)), None, "not watched");
        assert_eq!(f.silence(camera, ms(300)), None);
        assert_eq!(
            f.silence(points, ms(301)),
            Some(Silence::Stale {
                age_s: 0.301,
                limit_s: 0.3
            })
        );
        assert_eq!(
            Freshness::new(vec![Some(ms(1))]).silence(0, ms(5)),
            Some(Silence::NoMessage)
        );
    }
}
