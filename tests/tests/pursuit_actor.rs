//! The hand-set pursuit actor the end-to-end tests drive with: through the real network it is
//! a = tanh(gain · s) on the encoded goal, whatever the costmap holds.

use navheads_controller::costmap::GRID;
use navheads_controller::{CpuActor, NetworkWeights, PURSUIT_GAIN, Policy, PolicyConfig};

#[test]
fn pursuit_actor_is_tanh_of_the_scaled_goal_and_ignores_the_costmap() {
    let weights = NetworkWeights::pursuit(PURSUIT_GAIN);
    let mut actor = CpuActor::new(&weights).unwrap();
    let goals = [[0.05f32, 0.0], [-0.03, 0.01], [0.0, -0.02], [1.0, 1.0]];
    let (empty, full) = (vec![0f32; GRID * GRID], vec![1f32; GRID * GRID]);
    // The second and fourth maps are full of obstacles; the answer must not change.
    let maps = [&empty, &full, &empty, &full];
    let out: Vec<[f32; 2]> = goals
        .iter()
        .zip(maps)
        .map(|(g, m)| actor.forward(m, *g).unwrap())
        .collect();
    for (g, a) in goals.iter().zip(&out) {
        for axis in 0..2 {
            let want = (PURSUIT_GAIN * g[axis]).tanh();
            assert!((a[axis] - want).abs() < 1e-6, "goal {g:?}: {a:?}");
        }
    }

    // In the policy: forward toward a goal ahead, reversing toward one behind, turning left
    // toward one on the left.
    let mut policy = Policy::new(&weights, PolicyConfig::simulation()).unwrap();
    let mut act = |x: f64, y: f64| policy.act(&empty, nalgebra::Vector2::new(x, y)).unwrap();
    assert!(act(1.0, 0.0).v > 0.4 && act(1.0, 0.0).omega.abs() < 1e-6);
    assert!(act(-0.75, 0.0).v < -0.3);
    assert!(act(0.0, 0.5).omega > 0.3 && act(0.0, 0.5).v.abs() < 1e-6);
}
