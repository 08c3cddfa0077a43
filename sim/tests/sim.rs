//! The simulator against its specification: terrain determinism and clearance, ray ranges
//! against analytic distances, the collision, stall and timeout rules, the camera.

use std::sync::Arc;

use nalgebra::Vector2;
use navheads_controller::geometry::pose2;
use navheads_sim::{
    Camera, CameraConfig, EnvConfig, Lidar, LidarConfig, NavEnv, Obstacle, ObstacleKind, Outcome,
    Polygon, ScanMode, Terrain, TerrainConfig,
};

fn square_at(x: f64, y: f64, side: f64) -> Obstacle {
    Obstacle {
        shape: Polygon::rectangle(Vector2::new(x, y), 0.0, side, side),
        kind: ObstacleKind::Box,
        top: 1.0,
    }
}

fn scene(obstacles: Vec<Obstacle>) -> Arc<Terrain> {
    Arc::new(Terrain::from_obstacles(
        TerrainConfig::evaluation(),
        obstacles,
        vec![Vector2::new(30.0, 30.0)],
    ))
}

#[test]
fn terrain_is_deterministic_and_keeps_its_clearance() {
    let a = Terrain::generate(TerrainConfig::evaluation()).unwrap();
    let b = Terrain::generate(TerrainConfig::evaluation()).unwrap();
    assert_eq!(
        a.obstacles(),
        b.obstacles(),
        "same seed, same obstacles bit for bit"
    );
    let other = Terrain::generate(TerrainConfig {
        seed: 11,
        ..TerrainConfig::evaluation()
    })
    .unwrap();
    assert_ne!(a.obstacles(), other.obstacles());
    let cfg = a.config();
    let min_d = cfg.min_center_distance();
    assert!((min_d - 3.5).abs() < 1e-12);
    let centers: Vec<Vector2<f64>> = a.obstacles().iter().map(|o| o.shape.center()).collect();
    for (i, p) in centers.iter().enumerate() {
        for q in &centers[i + 1..] {
            assert!(
                (p - q).norm() >= min_d - 1e-9,
                "centres {p:?} and {q:?} too close"
            );
        }
        assert!(
            (p.x - 30.0).abs() > 2.0 || (p.y - 30.0).abs() > 2.0,
            "inside the free platform: {p:?}"
        );
        assert!((0.0..=60.0).contains(&p.x) && (0.0..=60.0).contains(&p.y));
    }
    let cylinders = a
        .obstacles()
        .iter()
        .filter(|o| o.kind == ObstacleKind::Cylinder)
        .count();
    assert!(
        cylinders > 40 && cylinders <= 80,
        "{cylinders} cylinders placed"
    );
    assert!(
        a.obstacles()
            .iter()
            .all(|o| matches!(o.shape.vertices().len(), 4 | 5))
    );
    // The training terrain: 20 tiles, tighter clearance (3.3 m centre spacing).
    let t = Terrain::generate(TerrainConfig::training()).unwrap();
    assert_eq!(t.origins().len(), 20);
    assert!((t.config().min_center_distance() - 3.3).abs() < 1e-12);
    assert!(t.obstacles().len() > 20 * 100);
}

#[test]
fn lidar_ranges_match_analytic_distances() {
    // A wall 3 m ahead spanning y ∈ [−5, 5]; nothing else.
    let t = scene(vec![Obstacle {
        shape: Polygon::rectangle(Vector2::new(33.5, 30.0), 0.0, 1.0, 10.0),
        kind: ObstacleKind::Box,
        top: 1.0,
    }]);
    let lidar = Lidar::new(LidarConfig::default()).unwrap();
    assert_eq!(lidar.config().rays(), 57_632);
    let mut pts = Vec::new();
    lidar.scan(&t, &pose2(30.0, 30.0, 0.0), &mut pts);
    let h = 0.63f64;
    let elevations: Vec<f64> = (0..32)
        .map(|k| (-55.0 + 70.0 * k as f64 / 31.0f64).to_radians())
        .collect();
    // Straight ahead (azimuth 0 is index 900): every channel that reaches 3 m below z = 1 hits
    // the wall at x = 3; steeper ones hit the ground at h / tan(−e).
    let ahead: Vec<_> = pts
        .iter()
        .filter(|p| p.y.abs() < 1e-6 && p.x > 0.0)
        .collect();
    for e in &elevations {
        let z_wall = h + 3.0 * e.tan();
        let expect = if z_wall < 0.0 {
            Some((h / (-e.tan()), 0.0))
        } else if z_wall <= 1.0 {
            Some((3.0, z_wall))
        } else {
            None
        };
        if let Some((x, z)) = expect {
            assert!(
                ahead.iter().any(|p| (f64::from(p.x) - x).abs() < 1e-4 && (f64::from(p.z) - z).abs() < 1e-4),
                "no return at x = {x}, z = {z} for elevation {}",
                e.to_degrees()
            );
        }
    }
    // At azimuth 45° the wall is 3·√2 away horizontally.
    let diag: Vec<_> = pts
        .iter()
        .filter(|p| (p.y - p.x).abs() < 1e-4 && p.x > 2.0 && p.z > 0.05)
        .collect();
    assert!(!diag.is_empty());
    assert!(diag.iter().all(|p| (f64::from(p.x) - 3.0).abs() < 1e-4));
    // Behind the robot only ground within 10 m 3-D range.
    let behind_max = pts
        .iter()
        .filter(|p| p.x < -0.1)
        .map(|p| (p.x * p.x + p.y * p.y).sqrt())
        .fold(0.0f32, f32::max);
    let e_lowest_reaching = elevations
        .iter()
        .filter(|e| e.tan() < 0.0)
        .map(|e| h / (-e.tan()))
        .filter(|s| s.hypot(h) <= 10.0)
        .fold(0.0, f64::max);
    assert!((f64::from(behind_max) - e_lowest_reaching).abs() < 1e-3);
}

#[test]
fn column_mode_equals_per_ray_casting_on_the_real_terrain() {
    let t = Terrain::generate(TerrainConfig::evaluation()).unwrap();
    let full = Lidar::new(LidarConfig {
        mode: ScanMode::Full,
        ..LidarConfig::default()
    })
    .unwrap();
    let cols = Lidar::new(LidarConfig::default()).unwrap();
    for (x, y, yaw) in [(30.0, 30.0, 0.3), (24.5, 36.2, -2.0), (41.0, 18.0, 1.2)] {
        let (mut a, mut b) = (Vec::new(), Vec::new());
        full.scan(&t, &pose2(x, y, yaw), &mut a);
        cols.scan(&t, &pose2(x, y, yaw), &mut b);
        assert_eq!(a, b);
        assert!(
            a.iter().any(|p| p.z > 0.1),
            "some obstacle returns at ({x}, {y})"
        );
    }
}

#[test]
fn collision_after_grace_stall_and_success() {
    let cfg = EnvConfig::default();
    assert_eq!(cfg.max_steps(), 2250);
    // An obstacle 1.0 m ahead: the 0.53 m half-length touches it after 0.22 m (7 steps at
    // 0.033 m), but overlaps only count from step 20.
    let t = scene(vec![square_at(31.25, 30.0, 0.5)]);
    let mut env = NavEnv::new(cfg.clone(), t.clone(), 0, 1, 0).unwrap();
    env.reset_to(pose2(30.0, 30.0, 0.0), Vector2::new(40.0, 30.0));
    let mut outcome = None;
    let mut step = 0;
    while outcome.is_none() && step < 100 {
        let r = env.step([1.0, 0.0]);
        step += 1;
        if step < 20 {
            assert_eq!(r.terms.collision, 0.0);
        }
        outcome = r.outcome;
        if outcome.is_some() {
            assert_eq!(r.terms.collision, -50.0);
        }
    }
    assert_eq!(outcome, Some(Outcome::Collision));
    assert_eq!(
        step, 20,
        "collision reported at the first step after the grace period"
    );

    // Turning in place: no movement, the timer grows by 1/15 s a step, and the episode ends
    // one step after it passes 3 s (the test sees the previous step's timer).
    let open = scene(vec![]);
    let mut env = NavEnv::new(cfg.clone(), open.clone(), 0, 1, 0).unwrap();
    env.reset_to(pose2(30.0, 30.0, 0.0), Vector2::new(40.0, 30.0));
    let mut n = 0;
    let end = loop {
        n += 1;
        if let Some(o) = env.step([0.0, 1.0]).outcome {
            break o;
        }
    };
    assert_eq!(end, Outcome::Stall);
    let (mut timer, mut passed) = (0.0f64, 0);
    while timer <= 3.0 {
        timer += 4.0 / 60.0;
        passed += 1;
    }
    assert_eq!(n, passed + 1);
    // Slow creeping also stalls: 0.2 m takes 0.2/(0.05·0.5/15) = 120 steps > 46.
    let mut env = NavEnv::new(cfg.clone(), open.clone(), 0, 1, 0).unwrap();
    env.reset_to(pose2(30.0, 30.0, 0.0), Vector2::new(40.0, 30.0));
    let end = (0..200).find_map(|_| env.step([0.05, 0.0]).outcome);
    assert_eq!(end, Some(Outcome::Stall));
    // Driving straight to a goal 2 m ahead succeeds once within 0.5 m: 1.5 m at 1/30 m/step.
    let mut env = NavEnv::new(cfg, open, 0, 1, 0).unwrap();
    env.reset_to(pose2(30.0, 30.0, 0.0), Vector2::new(32.0, 30.0));
    let mut k = 0;
    let end = loop {
        k += 1;
        let r = env.step([1.0, 0.0]);
        if let Some(o) = r.outcome {
            assert_eq!(r.terms.success, 20.0);
            break o;
        }
    };
    assert_eq!(end, Outcome::Success);
    assert_eq!(
        k, 46,
        "1.5 m / (0.5 m/s / 15 Hz) = 45 steps, strictly inside at 46"
    );
}

#[test]
fn timeout_and_reproducible_random_resets() {
    let cfg = EnvConfig {
        timeout_s: 2.0,
        ..EnvConfig::default()
    };
    let t = Arc::new(Terrain::generate(TerrainConfig::evaluation()).unwrap());
    let mut env = NavEnv::new(cfg.clone(), t.clone(), 0, 5, 3).unwrap();
    env.reset_random((10.0, 10.0));
    // Drive in a slow circle (moves enough to never stall within 2 s): timeout at step 30.
    let end = (0..40).find_map(|_| env.step([0.3, 0.5]).outcome);
    assert_eq!(end, Some(Outcome::Timeout));
    assert_eq!(env.steps(), 30);
    let mut a = NavEnv::new(cfg.clone(), t.clone(), 0, 5, 3).unwrap();
    let mut b = NavEnv::new(cfg, t.clone(), 0, 5, 3).unwrap();
    for _ in 0..5 {
        a.reset_random((5.0, 20.0));
        b.reset_random((5.0, 20.0));
        assert_eq!(a.goal(), b.goal());
        assert_eq!(a.pose(), b.pose());
        let d = (a.goal() - a.origin()).norm();
        assert!((5.0..=20.0).contains(&d));
        assert!(a.goal_valid(a.goal()));
    }
}

#[test]
fn camera_frames_show_obstacles_floor_and_sky() {
    let t = scene(vec![square_at(33.0, 30.0, 1.0)]);
    let cam = Camera::new(CameraConfig::default()).unwrap();
    let frame = cam.render(&t, &pose2(30.0, 30.0, 0.0));
    assert_eq!(
        (frame.width, frame.height, frame.rgb.len()),
        (384, 384, 384 * 384 * 3)
    );
    let px = |u: usize, v: usize| &frame.rgb[(v * 384 + u) * 3..(v * 384 + u) * 3 + 3];
    // Centre column, below the horizon: the box front face (a box colour, green-dominant).
    let centre = px(192, 260);
    assert!(
        centre[1] > centre[0],
        "obstacle colour at the image centre: {centre:?}"
    );
    // Top row: sky (blue dominant); bottom row: floor (red ≥ blue).
    let sky = px(10, 0);
    assert!(sky[2] > sky[0]);
    let floor = px(10, 383);
    assert!(floor[0] >= floor[2]);
    // Looking away, the centre pixel is floor or sky, not the box colour.
    let away = cam.render(&t, &pose2(30.0, 30.0, std::f64::consts::PI));
    assert_ne!(
        &away.rgb[(260 * 384 + 192) * 3..(260 * 384 + 192) * 3 + 3],
        centre
    );
}

#[test]
fn parallel_environments_are_deterministic() {
    use navheads_sim::VecEnv;
    use navheads_sim::curriculum::Curriculum;
    let t = Arc::new(Terrain::generate(TerrainConfig::training()).unwrap());
    let run = || {
        let mut envs =
            VecEnv::new(&EnvConfig::default(), t.clone(), 6, 42, Curriculum::at(0.5)).unwrap();
        let mut log = Vec::new();
        for k in 0..80 {
            let actions: Vec<[f32; 2]> = (0..6)
                .map(|e| [0.8, ((k + e) % 7) as f32 / 3.5 - 1.0])
                .collect();
            log.extend(envs.step(&actions).iter().map(|r| r.reward));
        }
        let poses: Vec<_> = envs.envs().iter().map(|e| (e.pose(), e.goal())).collect();
        (log, poses)
    };
    assert_eq!(run(), run());
}

#[test]
fn sim_robot_behind_the_robot_trait() {
    use navheads_controller::kinematics::Twist;
    use navheads_controller::robot::Robot;
    use navheads_sim::SimRobot;
    let t = scene(vec![square_at(33.0, 30.0, 1.0)]);
    let lidar = Lidar::new(LidarConfig::default()).unwrap();
    let cam = Camera::new(CameraConfig {
        width: 64,
        height: 48,
        ..CameraConfig::default()
    })
    .unwrap();
    let mut robot = SimRobot::new(t, lidar, cam, pose2(30.0, 30.0, 0.0));
    robot.apply(Twist::new(0.5, 0.0), 1.0).unwrap();
    let odom = robot.odometry().unwrap();
    assert!((odom.translation.x - 30.5).abs() < 1e-9);
    let mut pts = Vec::new();
    robot.lidar(&mut pts).unwrap();
    assert!(
        pts.iter().any(|p| (p.x - 2.0).abs() < 1e-3 && p.z > 0.1),
        "the box face 2 m ahead"
    );
    let frame = robot.camera().unwrap();
    assert_eq!(frame.rgb.len(), 64 * 48 * 3);
    assert!(!robot.collided());
    robot.apply(Twist::new(0.5, 0.0), 4.0).unwrap();
    assert!(robot.collided());
}
