//! The classical planners on hand-built costmaps (raw orientation: row = y, column = x).

use nalgebra::Vector2;
use navheads_controller::costmap::{CELLS, GRID};
use navheads_lab::planners::{Apf, Dwa, Mppi, Planner, Teb, local_to_grid};

fn with_block(x0: f64, x1: f64, y0: f64, y1: f64) -> Vec<f32> {
    let mut m = vec![0.0f32; CELLS];
    for row in 0..GRID {
        for col in 0..GRID {
            let (x, y) = (col as f64 * 0.05 - 3.2, row as f64 * 0.05 - 3.2);
            if (x0..=x1).contains(&x) && (y0..=y1).contains(&y) {
                m[row * GRID + col] = 1.0;
            }
        }
    }
    m
}

#[test]
fn free_map_heads_for_the_goal() {
    let free = vec![0.0f32; CELLS];
    let left = Vector2::new(0.0, 3.0);
    for (name, mut p) in [
        ("apf", Box::new(Apf) as Box<dyn Planner>),
        ("dwa", Box::new(Dwa)),
        ("teb", Box::new(Teb::default())),
        ("mppi", Box::new(Mppi::new(1))),
    ] {
        let ahead = p.act(&free, Vector2::new(5.0, 0.0));
        assert!(
            ahead[0] > 0.3 && ahead[1].abs() < 0.2,
            "{name} ahead: {ahead:?}"
        );
        p.reset();
        // MPPI's weights are nearly uniform at λ = 10, so its nominal sequence needs a few
        // control steps to lean; the others answer at once.
        let mut turn = p.act(&free, left);
        for _ in 0..10 {
            turn = p.act(&free, left);
        }
        assert!(
            turn[1] > 0.2,
            "{name} turns left toward a goal on the left: {turn:?}"
        );
    }
    assert_eq!(
        local_to_grid(-3.24, 0.0),
        Some((0, 64)),
        "truncation toward zero"
    );
    assert_eq!(local_to_grid(3.2, 0.0), None);
}

#[test]
fn obstacle_ahead_deflects_apf_and_dwa() {
    // A wall 0.5–0.8 m ahead from y = −0.4 to +1.5: the way round is to the right.
    let m = with_block(0.5, 0.8, -0.4, 1.5);
    let goal = Vector2::new(3.0, 0.0);
    let apf = Apf.act(&m, goal);
    assert!(apf[1] < 0.0, "APF pushed right: {apf:?}");
    // DWA looks 1.5 s ahead: with the wall 0.3 m away no fast straight rollout survives.
    let near = with_block(0.3, 0.6, -0.4, 1.5);
    let dwa = Dwa.act(&near, goal);
    assert!(
        dwa[1] < 0.0 || dwa[0] * 0.75 < 0.3,
        "DWA avoids the wall: {dwa:?}"
    );
    // Surrounded: every DWA rollout dies and it creeps at 0.1.
    let boxed = with_block(-3.2, 3.2, -3.2, 3.2);
    assert_eq!(Dwa.act(&boxed, goal), [0.1, 0.0]);
}

#[test]
fn teb_sign_fix_smooths_the_band() {
    // An obstacle straddling the straight line bends the band; the fixed sign keeps it smooth,
    // the paper's sign makes it zig-zag.
    let mut m = vec![0.0f32; CELLS];
    for row in 0..GRID {
        for col in 0..GRID {
            let (x, y) = (col as f64 * 0.05 - 3.2, row as f64 * 0.05 - 3.2);
            let d = (x - 1.15).hypot(y - 0.1);
            m[row * GRID + col] = (1.0 - d / 0.4).max(0.0) as f32;
        }
    }
    let goal = Vector2::new(2.5, 0.0);
    let roughness = |band: &[Vector2<f64>]| {
        band.windows(3)
            .map(|w| (w[0] - 2.0 * w[1] + w[2]).norm())
            .sum::<f64>()
    };
    let fixed = Teb::default().band(&m, goal);
    let paper = Teb { paper_sign: true }.band(&m, goal);
    assert!(
        roughness(&fixed) < roughness(&paper),
        "fixed {} vs paper {}",
        roughness(&fixed),
        roughness(&paper)
    );
    assert!(fixed.iter().all(|p| p.norm().is_finite()));
}
