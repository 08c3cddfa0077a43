//! Convex polygons: obstacle footprints (4- or 5-sided "cylinders", boxes) and the robot's
//! rectangle. Ray entry by Cyrus–Beck clipping, overlap by the separating-axis test.

use nalgebra::Vector2;

/// A convex polygon in the world plane, vertices counter-clockwise.
#[derive(Debug, Clone, PartialEq)]
pub struct Polygon {
    vertices: Vec<Vector2<f64>>,
    /// Outward unit normal of edge `i` (from vertex `i` to `i + 1`).
    normals: Vec<Vector2<f64>>,
    center: Vector2<f64>,
    radius: f64,
}

impl Polygon {
    /// A polygon from counter-clockwise vertices (at least 3, convex).
    pub fn new(vertices: Vec<Vector2<f64>>) -> Self {
        let n = vertices.len();
        let center = vertices.iter().sum::<Vector2<f64>>() / n as f64;
        let radius = vertices
            .iter()
            .map(|v| (v - center).norm())
            .fold(0.0, f64::max);
        let normals = (0..n)
            .map(|i| {
                let e = vertices[(i + 1) % n] - vertices[i];
                Vector2::new(e.y, -e.x).normalize()
            })
            .collect();
        Self {
            vertices,
            normals,
            center,
            radius,
        }
    }

    /// A `length × width` rectangle centred at `center`, its length along heading `yaw`.
    pub fn rectangle(center: Vector2<f64>, yaw: f64, length: f64, width: f64) -> Self {
        let (s, c) = yaw.sin_cos();
        let (hl, hw) = (length / 2.0, width / 2.0);
        let corners = [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)];
        // (hl, hw) → (−hl, hw) → … runs counter-clockwise.
        Self::new(
            corners
                .iter()
                .map(|&(x, y)| center + Vector2::new(c * x - s * y, s * x + c * y))
                .collect(),
        )
    }

    /// A regular `sides`-gon with circumradius `radius`, first vertex at angle `yaw`.
    pub fn regular(center: Vector2<f64>, yaw: f64, radius: f64, sides: usize) -> Self {
        Self::new(
            (0..sides)
                .map(|k| {
                    let a = yaw + std::f64::consts::TAU * k as f64 / sides as f64;
                    center + radius * Vector2::new(a.cos(), a.sin())
                })
                .collect(),
        )
    }

    /// The vertices, counter-clockwise.
    pub fn vertices(&self) -> &[Vector2<f64>] {
        &self.vertices
    }

    /// The vertex centroid.
    pub fn center(&self) -> Vector2<f64> {
        self.center
    }

    /// Radius of the bounding circle about [`Self::center`].
    pub fn radius(&self) -> f64 {
        self.radius
    }

    /// The parameter interval `[t_in, t_out]` where the ray `origin + t·dir` lies inside, if
    /// any part of it with `t ≥ 0` does (`t_in` may be negative when the origin is inside).
    pub fn ray_interval(&self, origin: Vector2<f64>, dir: Vector2<f64>) -> Option<(f64, f64)> {
        let (mut t_in, mut t_out) = (f64::NEG_INFINITY, f64::INFINITY);
        for (v, n) in self.vertices.iter().zip(&self.normals) {
            let num = n.dot(&(v - origin));
            let den = n.dot(&dir);
            if den.abs() < 1e-15 {
                if num < 0.0 {
                    return None;
                }
            } else if den < 0.0 {
                t_in = t_in.max(num / den);
            } else {
                t_out = t_out.min(num / den);
            }
            if t_in > t_out {
                return None;
            }
        }
        (t_out >= 0.0).then_some((t_in, t_out))
    }

    /// True when `p` lies inside or on the boundary.
    pub fn contains(&self, p: Vector2<f64>) -> bool {
        self.vertices
            .iter()
            .zip(&self.normals)
            .all(|(v, n)| n.dot(&(p - v)) <= 0.0)
    }

    /// Distance from `p` to the polygon (0 inside).
    pub fn distance(&self, p: Vector2<f64>) -> f64 {
        if self.contains(p) {
            return 0.0;
        }
        let n = self.vertices.len();
        (0..n)
            .map(|i| {
                let (a, b) = (self.vertices[i], self.vertices[(i + 1) % n]);
                let ab = b - a;
                let t = ((p - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
                (a + t * ab - p).norm()
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// True when the two polygons share any point (separating-axis test).
    pub fn overlaps(&self, other: &Polygon) -> bool {
        if (self.center - other.center).norm() > self.radius + other.radius {
            return false;
        }
        let separated = |axes: &[Vector2<f64>]| {
            axes.iter().any(|axis| {
                let (a0, a1) = project(&self.vertices, axis);
                let (b0, b1) = project(&other.vertices, axis);
                a1 < b0 || b1 < a0
            })
        };
        !(separated(&self.normals) || separated(&other.normals))
    }
}

fn project(vertices: &[Vector2<f64>], axis: &Vector2<f64>) -> (f64, f64) {
    vertices
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            let d = v.dot(axis);
            (lo.min(d), hi.max(d))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ray_enters_a_square_at_its_face() {
        let sq = Polygon::rectangle(Vector2::new(5.0, 0.0), 0.0, 2.0, 2.0);
        let (t_in, t_out) = sq
            .ray_interval(Vector2::zeros(), Vector2::new(1.0, 0.0))
            .unwrap();
        assert!((t_in - 4.0).abs() < 1e-12 && (t_out - 6.0).abs() < 1e-12);
        assert!(
            sq.ray_interval(Vector2::zeros(), Vector2::new(-1.0, 0.0))
                .is_none()
        );
        assert!(
            sq.ray_interval(Vector2::zeros(), Vector2::new(0.0, 1.0))
                .is_none()
        );
        // A 45° ray grazes past the corner (4,1)…(6,−1) box only if it enters: y = x hits y ≤ 1 at x ≤ 1.
        assert!(
            sq.ray_interval(Vector2::zeros(), Vector2::new(1.0, 1.0).normalize())
                .is_none()
        );
    }

    #[test]
    fn overlap_distance_and_containment() {
        let a = Polygon::rectangle(Vector2::zeros(), 0.3, 1.06, 0.90);
        // The pentagon's vertex at 204.5° in the box frame reaches 0.44 m < 0.53 m (the half length).
        let b = Polygon::regular(Vector2::new(0.7, 0.0), 0.1, 0.25, 5);
        assert!(a.overlaps(&b) && b.overlaps(&a));
        let c = Polygon::regular(Vector2::new(2.0, 0.0), 0.1, 0.25, 4);
        assert!(!a.overlaps(&c));
        let sq = Polygon::rectangle(Vector2::zeros(), 0.0, 2.0, 2.0);
        assert!(sq.contains(Vector2::new(0.5, -0.9)));
        assert!((sq.distance(Vector2::new(3.0, 0.0)) - 2.0).abs() < 1e-12);
        assert!((sq.distance(Vector2::new(2.0, 2.0)) - 2f64.sqrt()).abs() < 1e-12);
        assert!((sq.radius() - 2f64.sqrt()).abs() < 1e-12);
    }
}
