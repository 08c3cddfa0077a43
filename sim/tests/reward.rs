//! Each reward term on a hand-built state, against the formulas of `nav_task.py` (`docs/conventions.md#reward`),
//! and the LiDAR features on hand-placed points.

use nalgebra::Point3;
use navheads_sim::reward::{LidarFeatures, RewardTerms, StepState};

/// The reward runs on f32 LiDAR features, so terms built from them carry f32 rounding (~1e-7).
fn close(a: f64, b: f64) {
    assert!((a - b).abs() < 1e-6, "{a} vs {b}");
}

fn open_features() -> LidarFeatures {
    LidarFeatures {
        min_corridor: 100.0,
        blocked: false,
        left_tight: 0.0,
        right_tight: 0.0,
    }
}

fn base() -> StepState {
    StepState {
        d: 9.0,
        d_prev: 9.1,
        psi_err: 0.5,
        abs_psi_prev: 0.6,
        v_x: 0.4,
        omega_z: -0.3,
        step_disp: 0.02,
        colliding: false,
        stall_timer: 0.0,
        lidar: open_features(),
    }
}

#[test]
fn every_term_on_a_free_path() {
    let t = RewardTerms::compute(&base());
    close(
        t.goal,
        10.0 * 0.1 + 50.0 * ((-0.25f64 * 9.0).exp() - (-0.25f64 * 9.1).exp()),
    );
    close(t.success, 0.0);
    close(t.velocity, 0.4 * 0.5f64.cos() * 3.0);
    close(t.heading, 1.0 - 0.5 / std::f64::consts::PI);
    close(t.collision, 0.0);
    close(t.danger, 0.0);
    close(t.angular, -0.3);
    close(t.centering, 0.0);
    close(t.stall, 0.0);
    close(t.movement, 0.2 * (0.02f64 / 0.03).tanh());
    close(t.yaw, 2.0 * (0.6 - 0.5));
    close(t.time, -0.05);
    let sum = t.goal + t.velocity + t.heading + t.angular + t.movement + t.yaw + t.time;
    close(t.sum(), sum);
    close(t.total(1.0 / 15.0), sum / 15.0);
}

#[test]
fn blocked_corridor_tight_sides_stall_collision_and_success() {
    let s = StepState {
        d: 0.4,
        v_x: 0.05,
        colliding: true,
        stall_timer: 2.0,
        lidar: LidarFeatures {
            min_corridor: 0.6,
            blocked: true,
            left_tight: 0.2,
            right_tight: 0.7,
        },
        ..base()
    };
    let t = RewardTerms::compute(&s);
    close(t.success, 20.0);
    close(t.collision, -50.0);
    // Blocked: no velocity, heading or angular terms.
    close(t.velocity, 0.0);
    close(t.heading, 0.0);
    close(t.angular, 0.0);
    close(t.danger, -3.0 * (1.0 - 0.6f64 / 2.1819).powi(2));
    close(t.centering, (0.7f32 - 0.2f32) as f64 * -0.3 * 2.5);
    close(t.stall, -0.5);
    // The stall penalty saturates at −2.
    close(
        RewardTerms::compute(&StepState {
            stall_timer: 4.0,
            ..s
        })
        .stall,
        -2.0,
    );
    // Side tightness scales the free-path terms; slow driving earns no heading reward.
    let side = StepState {
        lidar: LidarFeatures {
            left_tight: 0.5,
            ..open_features()
        },
        ..base()
    };
    let t = RewardTerms::compute(&side);
    close(t.velocity, 0.4 * 0.5f64.cos() * 3.0 * (1.0 - 0.85 * 0.5));
    close(t.angular, -0.3 * 0.5);
    close(
        RewardTerms::compute(&StepState { v_x: 0.1, ..base() }).heading,
        0.0,
    );
}

#[test]
fn lidar_features_from_points() {
    let h = 0.63f32;
    let pts = [
        Point3::new(1.5, 0.2, 0.5),  // corridor, range √(2.25+0.04+0.0169)
        Point3::new(1.0, 0.0, 0.1),  // ground band (< 0.15): ignored
        Point3::new(0.3, 0.2, 0.5),  // self-mask: ignored
        Point3::new(0.5, 1.0, 0.63), // left zone, range √(0.25 + 1) = 1.118
        Point3::new(0.0, -1.4, 1.6), // above the ceiling: ignored
    ];
    let f = LidarFeatures::from_points(&pts, h);
    let corridor = (1.5f32 * 1.5 + 0.04 + 0.13f32 * 0.13).sqrt();
    assert!((f.min_corridor - corridor).abs() < 1e-5);
    assert!(!f.blocked);
    assert!((f.left_tight - (1.0 - 1.25f32.sqrt() / 1.3)).abs() < 1e-5);
    assert_eq!(f.right_tight, 0.0);
    let near = LidarFeatures::from_points(&[Point3::new(0.7, 0.0, 0.63)], h);
    assert!(near.blocked && (near.min_corridor - 0.7).abs() < 1e-6);
    let empty = LidarFeatures::from_points(&[], h);
    assert_eq!(empty.min_corridor, 100.0);
}
