//! A uniform grid over the world that lists the obstacles touching each cell, so a ray or a
//! footprint only tests the few obstacles along its way (DDA traversal, Amanatides & Woo).

use nalgebra::Vector2;

use super::shapes::Polygon;

/// Obstacle indices bucketed by square cells.
#[derive(Debug, Clone)]
pub struct SpatialGrid {
    origin: Vector2<f64>,
    cell: f64,
    cols: usize,
    rows: usize,
    cells: Vec<Vec<u32>>,
}

impl SpatialGrid {
    /// Buckets `polygons` (by their bounding circles) into `cell`-metre cells covering
    /// `[lo, hi]`.
    pub fn new(polygons: &[Polygon], lo: Vector2<f64>, hi: Vector2<f64>, cell: f64) -> Self {
        let cols = (((hi.x - lo.x) / cell).ceil() as usize).max(1);
        let rows = (((hi.y - lo.y) / cell).ceil() as usize).max(1);
        let mut grid = Self {
            origin: lo,
            cell,
            cols,
            rows,
            cells: vec![Vec::new(); cols * rows],
        };
        for (k, p) in polygons.iter().enumerate() {
            let r = Vector2::repeat(p.radius());
            let (c0, r0) = grid.clamped_cell(p.center() - r);
            let (c1, r1) = grid.clamped_cell(p.center() + r);
            for row in r0..=r1 {
                for col in c0..=c1 {
                    grid.cells[row * cols + col].push(k as u32);
                }
            }
        }
        grid
    }

    fn clamped_cell(&self, p: Vector2<f64>) -> (usize, usize) {
        let c = ((p.x - self.origin.x) / self.cell)
            .floor()
            .clamp(0.0, (self.cols - 1) as f64);
        let r = ((p.y - self.origin.y) / self.cell)
            .floor()
            .clamp(0.0, (self.rows - 1) as f64);
        (c as usize, r as usize)
    }

    /// Calls `visit` with the obstacle indices of every cell within `radius` of `p` (an index
    /// may come more than once).
    pub fn near(&self, p: Vector2<f64>, radius: f64, mut visit: impl FnMut(u32)) {
        let r = Vector2::repeat(radius);
        let hi = self.origin + Vector2::new(self.cols as f64, self.rows as f64) * self.cell;
        if p.x + radius < self.origin.x
            || p.y + radius < self.origin.y
            || p.x - radius > hi.x
            || p.y - radius > hi.y
        {
            return;
        }
        let (c0, r0) = self.clamped_cell(p - r);
        let (c1, r1) = self.clamped_cell(p + r);
        for row in r0..=r1 {
            for col in c0..=c1 {
                self.cells[row * self.cols + col]
                    .iter()
                    .for_each(|&k| visit(k));
            }
        }
    }

    /// Walks the cells along `origin + t·dir` (unit `dir`) for `t ∈ [0, max_t]` in order,
    /// calling `visit(indices, t_exit)` with each cell's obstacles and the ray parameter where
    /// it leaves that cell; `visit` returns true to stop.
    pub fn traverse(
        &self,
        origin: Vector2<f64>,
        dir: Vector2<f64>,
        max_t: f64,
        mut visit: impl FnMut(&[u32], f64) -> bool,
    ) {
        // Clip the ray to the grid's box first: the robot may stand outside it.
        let hi = self.origin + Vector2::new(self.cols as f64, self.rows as f64) * self.cell;
        let (mut t0, mut t1) = (0.0f64, max_t);
        for axis in 0..2 {
            if dir[axis].abs() < 1e-15 {
                if origin[axis] < self.origin[axis] || origin[axis] > hi[axis] {
                    return;
                }
            } else {
                let a = (self.origin[axis] - origin[axis]) / dir[axis];
                let b = (hi[axis] - origin[axis]) / dir[axis];
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
        }
        if t0 > t1 {
            return;
        }
        let start = origin + dir * t0;
        let (mut col, mut row) = self.clamped_cell(start);
        let step = |d: f64| if d > 0.0 { 1i64 } else { -1i64 };
        let (sx, sy) = (step(dir.x), step(dir.y));
        let boundary = |idx: usize, s: i64, o: f64| {
            o + (idx as f64 + if s > 0 { 1.0 } else { 0.0 }) * self.cell
        };
        let next_t = |axis: usize, idx: usize, s: i64| {
            if dir[axis].abs() < 1e-15 {
                f64::INFINITY
            } else {
                (boundary(idx, s, self.origin[axis]) - origin[axis]) / dir[axis]
            }
        };
        let (mut tx, mut ty) = (next_t(0, col, sx), next_t(1, row, sy));
        let (dtx, dty) = (self.cell / dir.x.abs(), self.cell / dir.y.abs());
        loop {
            let t_exit = tx.min(ty).min(t1);
            if visit(&self.cells[row * self.cols + col], t_exit) || t_exit >= t1 {
                return;
            }
            if tx < ty {
                let c = col as i64 + sx;
                if c < 0 || c >= self.cols as i64 {
                    return;
                }
                col = c as usize;
                tx += dtx;
            } else {
                let r = row as i64 + sy;
                if r < 0 || r >= self.rows as i64 {
                    return;
                }
                row = r as usize;
                ty += dty;
            }
        }
    }
}
