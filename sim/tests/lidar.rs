//! How far the reduced training scan's costmaps are from the full 57,632-ray scan's, on the
//! training terrain. Prints the measured differences (run with `--nocapture`). At the full 0.2°
//! step the training scan (4.6 m range, no ground returns) gives the same costmaps exactly;
//! coarser steps miss cells (0.5°: about 8 %), which is why training keeps 0.2°.

use std::time::Instant;

use nalgebra::Vector2;
use navheads_controller::costmap::{Costmap, CostmapConfig};
use navheads_controller::geometry::pose2;
use navheads_sim::{Lidar, LidarConfig, Polygon, Terrain, TerrainConfig};

#[test]
fn reduced_scan_costmaps_match_the_full_scan() {
    let terrain = Terrain::generate(TerrainConfig::training()).unwrap();
    let full = Lidar::new(LidarConfig::default()).unwrap();
    let mut poses = Vec::new();
    for (k, o) in terrain.origins().iter().enumerate() {
        for j in 0..3 {
            let a = 2.1 * (k * 3 + j) as f64;
            let p = o + (4.0 + 3.0 * j as f64) * Vector2::new(a.cos(), a.sin());
            if !terrain.overlaps(&Polygon::rectangle(p, a, 1.06, 0.90)) {
                poses.push(pose2(p.x, p.y, a * 0.7));
            }
        }
    }
    assert!(poses.len() > 40);
    let occupied = |lidar: &Lidar, pose| {
        let mut pts = Vec::new();
        lidar.scan(&terrain, pose, &mut pts);
        let mut m = Costmap::new(CostmapConfig::default()).unwrap();
        m.update(pose, &pts);
        m.inflated().iter().map(|&v| v > 0.0).collect::<Vec<bool>>()
    };
    let t0 = Instant::now();
    let reference: Vec<Vec<bool>> = poses.iter().map(|p| occupied(&full, p)).collect();
    let full_ms = t0.elapsed().as_secs_f64() * 1e3 / poses.len() as f64;
    let total: usize = reference
        .iter()
        .map(|m| m.iter().filter(|&&o| o).count())
        .sum();
    for step in [0.2, 0.5, 1.0] {
        let reduced = Lidar::new(LidarConfig::reduced(step)).unwrap();
        let t0 = Instant::now();
        let maps: Vec<Vec<bool>> = poses.iter().map(|p| occupied(&reduced, p)).collect();
        let ms = t0.elapsed().as_secs_f64() * 1e3 / poses.len() as f64;
        let (mut missed, mut extra) = (0usize, 0usize);
        for (a, b) in reference.iter().zip(&maps) {
            missed += a.iter().zip(b).filter(|(a, b)| **a && !**b).count();
            extra += a.iter().zip(b).filter(|(a, b)| !**a && **b).count();
        }
        let frac = missed as f64 / total as f64;
        println!(
            "azimuth step {step}°: {} rays, {missed} of {total} occupied cells missed ({:.2} %), {extra} extra; scan+map {ms:.2} ms vs full {full_ms:.2} ms",
            reduced.config().rays(),
            100.0 * frac
        );
        if step == 0.2 {
            assert_eq!(
                (missed, extra),
                (0, 0),
                "the training scan must give the full scan's costmaps"
            );
        } else {
            assert!(frac < 0.5, "{step}° misses {:.2} %", 100.0 * frac);
        }
    }
}
