//! The start pose the end-to-end tests and the demo use: the heading with the clearest corridor.

use nalgebra::Vector2;
use navheads_sim::{Obstacle, ObstacleKind, Polygon, Terrain, TerrainConfig};

#[test]
fn the_clearest_heading_leaves_through_the_gap() {
    // A ring of boxes 3 m around (30, 30), one every 10°, open between 60° and 120°.
    let centre = Vector2::new(30.0, 30.0);
    let ring = (0..36)
        .map(|k| f64::from(k * 10))
        .filter(|deg| !(60.0..=120.0).contains(deg))
        .map(|deg| Obstacle {
            shape: Polygon::rectangle(
                centre + 3.0 * Vector2::new(deg.to_radians().cos(), deg.to_radians().sin()),
                0.0,
                0.5,
                0.5,
            ),
            kind: ObstacleKind::Box,
            top: 1.0,
        })
        .collect();
    let terrain = Terrain::from_obstacles(TerrainConfig::evaluation(), ring, vec![centre]);
    let yaw = terrain.clearest_heading(centre, 0.8, 10.0, 72).to_degrees();
    assert!((65.0..=115.0).contains(&yaw), "yaw {yaw}°");
}
