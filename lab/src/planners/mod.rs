//! The classical local planners of the paper's comparison (`docs/conventions.md#classical-planners`,
//! `evaluate_classical.py`): APF, DWA, MPPI and a simplified TEB. They read what the policy
//! reads: the inflated costmap in **raw orientation** (row = y, column = x, robot at cell
//! (64, 64)) and the goal in the robot frame in metres; they answer a normalised action in
//! [−1, 1]² that goes through the same action scaling as the policy's.

pub mod apf;
pub mod dwa;
pub mod mppi;
pub mod teb;

use nalgebra::Vector2;

pub use apf::Apf;
pub use dwa::Dwa;
pub use mppi::Mppi;
pub use teb::Teb;

use navheads_controller::costmap::GRID;

/// Half the map side (m).
pub const RANGE_M: f64 = 3.2;
/// Cell size (m).
pub const RES_M: f64 = 0.05;
/// The robot's cell.
pub const CENTER: usize = 64;
/// Linear speed of a normalised 1.0 in the planners' rollouts (m/s).
pub const MAX_V: f64 = 0.5;
/// Angular speed of a normalised 1.0 in the planners' rollouts (rad/s); the actuator applies
/// 1.0 rad/s (`docs/conventions.md#classical-planners`), kept as in the paper code.
pub const MAX_W: f64 = 1.5;

/// A local planner: one decision per control step.
pub trait Planner: Send {
    /// Forgets per-episode state (MPPI's nominal sequence).
    fn reset(&mut self);
    /// The normalised action for the raw-orientation costmap and the robot-frame goal (m).
    fn act(&mut self, costmap: &[f32], goal: Vector2<f64>) -> [f32; 2];
}

/// `local_to_grid`: (column, row) of a robot-frame point, truncating toward zero, or `None`
/// outside the map.
pub fn local_to_grid(x: f64, y: f64) -> Option<(usize, usize)> {
    let col = ((x + RANGE_M) / RES_M) as i64;
    let row = ((y + RANGE_M) / RES_M) as i64;
    let inside = |i: i64| (0..GRID as i64).contains(&i);
    (inside(col) && inside(row)).then_some((col as usize, row as usize))
}

/// `grid_to_local`: the corner of cell (column, row) in the robot frame (m).
pub fn grid_to_local(col: usize, row: usize) -> Vector2<f64> {
    Vector2::new(col as f64 * RES_M - RANGE_M, row as f64 * RES_M - RANGE_M)
}

/// The cost at a robot-frame point, `None` outside the map.
pub fn occupancy(costmap: &[f32], x: f64, y: f64) -> Option<f64> {
    local_to_grid(x, y).map(|(c, r)| f64::from(costmap[r * GRID + c]))
}

/// Wraps an angle to [−π, π).
fn wrap(a: f64) -> f64 {
    navheads_controller::geometry::wrap_angle(a)
}

/// A planner by its CLI name: `apf`, `dwa`, `mppi` or `teb` (`seed` feeds MPPI's sampler).
pub fn by_name(name: &str, seed: u64) -> Option<Box<dyn Planner>> {
    Some(match name {
        "apf" => Box::new(Apf),
        "dwa" => Box::new(Dwa),
        "mppi" => Box::new(Mppi::new(seed)),
        "teb" => Box::new(Teb::default()),
        _ => return None,
    })
}
