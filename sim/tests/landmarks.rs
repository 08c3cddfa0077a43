//! Landmark worlds: reproducible for a seed, each (colour, shape) once, clear of each other and
//! of the arena walls, and each landmark seen in its own colour by the 64-pixel camera.

use nalgebra::Vector2;
use navheads_controller::geometry::Pose2;
use navheads_sim::landmarks::{ARENA_WALL_RGB, DEFAULT_IMAGE_SIZE};
use navheads_sim::{Camera, Colour, LandmarkConfig, LandmarkWorld};

fn world(seed: u64) -> LandmarkWorld {
    LandmarkWorld::generate(LandmarkConfig::seeded(seed)).unwrap()
}

#[test]
fn same_seed_same_world_and_each_landmark_once() {
    for seed in 0..20 {
        let (a, b) = (world(seed), world(seed));
        assert_eq!(a.landmarks(), b.landmarks());
        assert_eq!(a.terrain().obstacles(), b.terrain().obstacles());
        let n = a.landmarks().len();
        assert!((6..=9).contains(&n), "seed {seed}: {n} landmarks");
        let mut names: Vec<String> = a.landmarks().iter().map(|l| l.name()).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), n, "seed {seed}: a (colour, shape) pair twice");
        for (i, l) in a.landmarks().iter().enumerate() {
            assert_eq!(a.terrain().colour(l.obstacle), Some(l.colour.rgb()));
            for m in &a.landmarks()[i + 1..] {
                assert!((l.center() - m.center()).norm() >= 3.0);
            }
            let c = l.center();
            assert!(c.x >= 2.0 && c.y >= 2.0 && c.x <= 12.0 && c.y <= 12.0);
        }
        // Four arena walls after the landmarks.
        assert_eq!(a.terrain().obstacles().len(), n + 4);
        assert!(a.terrain().occupied(Vector2::new(0.05, 7.0)));
        assert!(a.terrain().occupied(Vector2::new(7.0, 13.95)));
    }
    assert_ne!(world(1).landmarks(), world(2).landmarks());
}

/// The nearest of the scene's colours: every landmark colour, the wall grey, the floor and sky.
fn classify(px: [u8; 3]) -> Option<Colour> {
    let d = |c: [f32; 3]| {
        (0..3)
            .map(|i| (f32::from(px[i]) - c[i]).powi(2))
            .sum::<f32>()
    };
    let background = [
        ARENA_WALL_RGB.map(f32::from),
        [150.0, 140.0, 120.0],
        [120.0, 112.0, 96.0],
        [200.0, 220.0, 240.0],
        [145.0, 180.0, 230.0],
        [90.0, 140.0, 220.0],
    ];
    let best_bg = background
        .iter()
        .map(|&c| d(c))
        .fold(f32::INFINITY, f32::min);
    let (colour, best) = Colour::ALL
        .iter()
        .map(|&c| (c, d(c.rgb().map(f32::from))))
        .min_by(|a, b| a.1.total_cmp(&b.1))?;
    (best < best_bg).then_some(colour)
}

/// A pose `distance` m from the landmark's centre, looking at it, with nothing in between.
fn looking_at(w: &LandmarkWorld, k: usize, distance: f64) -> Option<Pose2> {
    let l = &w.landmarks()[k];
    (0..24).find_map(|i| {
        let a = i as f64 * std::f64::consts::TAU / 24.0;
        let p = l.center() + distance * Vector2::new(a.cos(), a.sin());
        let inside = p.x > 0.8 && p.y > 0.8 && p.x < 13.2 && p.y < 13.2;
        let dir = (l.center() - p).normalize();
        let first = w.terrain().cast(p, dir, distance).map(|h| h.1);
        (inside && w.terrain().clearance(p, 1.0) >= 0.6 && first == Some(l.obstacle))
            .then(|| Pose2::new(p, dir.y.atan2(dir.x)))
    })
}

/// Pixels of each landmark colour in columns `cols` of the frame seen from `pose`.
fn counts(w: &LandmarkWorld, pose: &Pose2, cols: std::ops::Range<usize>) -> Vec<(Colour, usize)> {
    let cam = Camera::new(LandmarkWorld::camera_config(DEFAULT_IMAGE_SIZE)).unwrap();
    let frame = cam.render(w.terrain(), pose);
    assert_eq!((frame.width, frame.height), (64, 64));
    Colour::ALL
        .iter()
        .map(|&c| {
            let n = frame
                .rgb
                .chunks(3)
                .enumerate()
                .filter(|(i, _)| cols.contains(&(i % 64)))
                .filter(|(_, px)| classify([px[0], px[1], px[2]]) == Some(c))
                .count();
            (c, n)
        })
        .collect()
}

#[test]
fn a_landmark_seen_from_3_m_dominates_the_middle_of_the_frame_in_its_colour() {
    let mut checked = 0;
    for seed in 0..10 {
        let w = world(seed);
        for k in 0..w.landmarks().len() {
            let Some(pose) = looking_at(&w, k, 3.0) else {
                continue;
            };
            // The middle third of the image, where the landmark stands.
            let c = counts(&w, &pose, 21..43);
            let own = c.iter().find(|x| x.0 == w.landmarks()[k].colour).unwrap().1;
            // Another landmark can stand behind a low box: the next colour, not all of them.
            let next = c
                .iter()
                .filter(|x| x.0 != w.landmarks()[k].colour)
                .map(|x| x.1)
                .max()
                .unwrap_or(0);
            assert!(
                own >= 60 && 2 * own > 3 * next,
                "seed {seed}, {}: {own} own pixels, {next} of the next colour",
                w.landmarks()[k]
            );
            checked += 1;
        }
    }
    assert!(checked >= 40, "{checked} views checked");
}

#[test]
fn every_landmark_is_visible_from_8_m_at_64_px() {
    let mut checked = 0;
    for seed in 0..10 {
        let w = world(seed);
        for k in 0..w.landmarks().len() {
            let Some(pose) = looking_at(&w, k, 8.0) else {
                continue;
            };
            let c = counts(&w, &pose, 0..64);
            let own = c.iter().find(|x| x.0 == w.landmarks()[k].colour).unwrap().1;
            assert!(own >= 6, "seed {seed}, {}: {own} pixels", w.landmarks()[k]);
            checked += 1;
        }
    }
    assert!(checked >= 20, "{checked} views checked");
}

#[test]
fn shapes_stand_apart_by_height_from_8_m() {
    use navheads_sim::Shape;
    let cam = Camera::new(LandmarkWorld::camera_config(DEFAULT_IMAGE_SIZE)).unwrap();
    let mut heights: Vec<(Shape, usize)> = Vec::new();
    for seed in 0..10 {
        let w = world(seed);
        for (k, l) in w.landmarks().iter().enumerate() {
            let Some(pose) = looking_at(&w, k, 8.0) else {
                continue;
            };
            let frame = cam.render(w.terrain(), &pose);
            // Rows showing the landmark's colour in the middle columns, where it stands.
            let rows = (0..64)
                .filter(|v| {
                    (28..36).any(|u| {
                        let i = (v * 64 + u) * 3;
                        let px = [frame.rgb[i], frame.rgb[i + 1], frame.rgb[i + 2]];
                        classify(px) == Some(l.colour)
                    })
                })
                .count();
            heights.push((l.shape, rows));
        }
    }
    let range = |s: Shape| {
        let h: Vec<usize> = heights.iter().filter(|x| x.0 == s).map(|x| x.1).collect();
        (h.iter().min().copied(), h.iter().max().copied(), h.len())
    };
    let (pillar, wall, boxes) = (range(Shape::Pillar), range(Shape::Wall), range(Shape::Box));
    println!("rows at 8 m (min, max, views): pillar {pillar:?}, wall {wall:?}, box {boxes:?}");
    // A pillar stands taller than any wall, a wall taller than any box.
    assert!(pillar.0 > wall.1 && wall.0 > boxes.1, "{heights:?}");
}
