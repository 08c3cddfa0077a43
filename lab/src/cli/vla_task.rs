//! The episodes a VLA is trained and measured on: how many landmarks a world holds and a route
//! visits. `vla-data`, `vla-eval` and the demo's landmark mode take the same flags, so a model is
//! measured on the distribution it was trained on.

use navheads_lab::vla::EpisodeConfig;

#[derive(clap::Args, Debug, Clone, Copy)]
pub struct TaskArgs {
    /// Most landmarks a route visits, the goal included (each route draws 1 to N); 1 makes every
    /// instruction a single goal ("Stop at the green box.").
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u8).range(1..=3))]
    pub route_landmarks: u8,
    /// Landmarks in each world, MIN-MAX (each world draws its count in the range; at most 21,
    /// the colour × shape pairs). The ones a route does not visit are the distractors.
    #[arg(long, default_value = "6-9", value_name = "MIN-MAX", value_parser = parse_range)]
    pub world_landmarks: (usize, usize),
}

fn parse_range(text: &str) -> Result<(usize, usize), String> {
    let bad = || format!("`{text}`: expected MIN-MAX, e.g. 2-4 (or one number)");
    let (lo, hi) = text.split_once('-').unwrap_or((text, text));
    let lo: usize = lo.trim().parse().map_err(|_| bad())?;
    let hi: usize = hi.trim().parse().map_err(|_| bad())?;
    if lo == 0 || lo > hi || hi > 21 {
        return Err(format!("`{text}`: need 1 <= MIN <= MAX <= 21"));
    }
    Ok((lo, hi))
}

impl TaskArgs {
    pub fn apply(&self, mut cfg: EpisodeConfig) -> EpisodeConfig {
        (cfg.world.min_landmarks, cfg.world.max_landmarks) = self.world_landmarks;
        cfg.with_route_landmarks(usize::from(self.route_landmarks))
    }
}

#[cfg(test)]
mod tests {
    use super::parse_range;

    #[test]
    fn ranges_parse_and_bad_ones_say_why() {
        assert_eq!(parse_range("2-4"), Ok((2, 4)));
        assert_eq!(parse_range("3"), Ok((3, 3)));
        for bad in ["0-2", "4-2", "1-22", "a-b", "2-", ""] {
            assert!(parse_range(bad).is_err(), "{bad}");
        }
    }
}
