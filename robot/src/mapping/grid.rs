//! The log-odds occupancy grid, the three-state map it yields (the map_server's view) and the
//! likelihood field (distance to the nearest occupied cell) that scan matching and AMCL use.

use crate::perception::PlanarPose;
use crate::scan::Scan;

/// Placement and size of a grid: cell `(i, j)` covers
/// `[origin + i * resolution, origin + (i + 1) * resolution)` in x (and j in y).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GridGeometry {
    /// Cell size (m).
    pub resolution: f64,
    /// World position of the lower-left corner of cell `(0, 0)`.
    pub origin: [f64; 2],
    /// Cells along x.
    pub width: usize,
    /// Cells along y.
    pub height: usize,
}

impl GridGeometry {
    /// A grid covering `[lo, hi]` with `resolution`.
    #[must_use]
    pub fn covering(lo: [f64; 2], hi: [f64; 2], resolution: f64) -> Self {
        let width = (((hi[0] - lo[0]) / resolution).ceil().max(1.0)) as usize;
        let height = (((hi[1] - lo[1]) / resolution).ceil().max(1.0)) as usize;
        Self {
            resolution,
            origin: lo,
            width,
            height,
        }
    }

    /// The cell containing `(x, y)`, if inside.
    #[must_use]
    pub fn cell(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        let i = ((x - self.origin[0]) / self.resolution).floor();
        let j = ((y - self.origin[1]) / self.resolution).floor();
        (i >= 0.0 && j >= 0.0 && i < self.width as f64 && j < self.height as f64)
            .then_some((i as usize, j as usize))
    }

    /// The cell containing `(x, y)` as signed indices (may be outside).
    #[must_use]
    pub fn cell_signed(&self, x: f64, y: f64) -> (i64, i64) {
        (
            ((x - self.origin[0]) / self.resolution).floor() as i64,
            ((y - self.origin[1]) / self.resolution).floor() as i64,
        )
    }

    /// The flat index of `(i, j)`.
    #[must_use]
    pub fn index(&self, i: usize, j: usize) -> usize {
        j * self.width + i
    }

    /// The centre of cell `(i, j)`.
    #[must_use]
    pub fn centre(&self, i: usize, j: usize) -> [f64; 2] {
        [
            self.origin[0] + (i as f64 + 0.5) * self.resolution,
            self.origin[1] + (j as f64 + 0.5) * self.resolution,
        ]
    }

    /// Number of cells.
    #[must_use]
    pub fn len(&self) -> usize {
        self.width * self.height
    }

    /// Whether the grid has no cells.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A cell of a three-state map.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cell {
    /// Not observed.
    Unknown,
    /// Free.
    Free,
    /// Occupied.
    Occupied,
}

/// A three-state occupancy map (what map_server loads).
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancyMap {
    /// Placement and size.
    pub geometry: GridGeometry,
    /// Cells, row-major from the lower-left corner.
    pub cells: Vec<Cell>,
}

impl OccupancyMap {
    /// The cell at `(x, y)` (`Unknown` outside).
    #[must_use]
    pub fn at(&self, x: f64, y: f64) -> Cell {
        self.geometry.cell(x, y).map_or(Cell::Unknown, |(i, j)| {
            self.cells[self.geometry.index(i, j)]
        })
    }

    /// Number of occupied cells.
    #[must_use]
    pub fn occupied_count(&self) -> usize {
        self.cells.iter().filter(|c| **c == Cell::Occupied).count()
    }

    /// IoU of the occupied cells of two maps of the same geometry (`None` if the geometries
    /// differ or neither has an occupied cell).
    #[must_use]
    pub fn occupied_iou(&self, other: &OccupancyMap) -> Option<f64> {
        if self.geometry != other.geometry {
            return None;
        }
        let (mut both, mut either) = (0usize, 0usize);
        for (a, b) in self.cells.iter().zip(&other.cells) {
            let (a, b) = (*a == Cell::Occupied, *b == Cell::Occupied);
            both += usize::from(a && b);
            either += usize::from(a || b);
        }
        (either > 0).then(|| both as f64 / either as f64)
    }
}

/// Settings of the log-odds update.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LogOddsParams {
    /// Added to the cell of a beam's end point.
    pub hit: f32,
    /// Added to the cells a beam passes through.
    pub miss: f32,
    /// Clamp of the log odds.
    pub clamp: f32,
    /// Occupied above this probability (map_server's `occupied_thresh`).
    pub occupied_thresh: f64,
    /// Free below this probability (map_server's `free_thresh`).
    pub free_thresh: f64,
}

impl Default for LogOddsParams {
    fn default() -> Self {
        Self {
            hit: 0.85,
            miss: -0.85,
            clamp: 6.0,
            occupied_thresh: 0.65,
            free_thresh: 0.196,
        }
    }
}

/// A log-odds occupancy grid.
#[derive(Clone, Debug)]
pub struct OccupancyGrid {
    /// Placement and size.
    pub geometry: GridGeometry,
    /// Update settings.
    pub params: LogOddsParams,
    log_odds: Vec<f32>,
    /// Sum of the end points in each cell and their count (sub-cell surface position).
    hits: Vec<[f64; 3]>,
    /// Sums of the end points' second moments `x x, x y, y y` in each cell (the surface's
    /// direction).
    moments: Vec<[f64; 3]>,
    /// Number of beams that passed through each cell (ended beyond it).
    misses: Vec<u32>,
}

impl OccupancyGrid {
    /// An unknown grid.
    #[must_use]
    pub fn new(geometry: GridGeometry, params: LogOddsParams) -> Self {
        Self {
            geometry,
            params,
            log_odds: vec![0.0; geometry.len()],
            hits: vec![[0.0; 3]; geometry.len()],
            moments: vec![[0.0; 3]; geometry.len()],
            misses: vec![0; geometry.len()],
        }
    }

    /// The log odds of cell `(i, j)`.
    #[must_use]
    pub fn log_odds(&self, i: usize, j: usize) -> f32 {
        self.log_odds[self.geometry.index(i, j)]
    }

    fn add(&mut self, i: i64, j: i64, l: f32, miss: bool) {
        let g = &self.geometry;
        if i >= 0 && j >= 0 && (i as usize) < g.width && (j as usize) < g.height {
            let k = g.index(i as usize, j as usize);
            let c = self.params.clamp;
            self.log_odds[k] = (self.log_odds[k] + l).clamp(-c, c);
            if miss {
                self.misses[k] = self.misses[k].saturating_add(1);
            }
        }
    }

    /// Integrates `scan` taken at `pose` (every `step`-th beam): the cells along each valid
    /// beam become freer, the end point's cell more occupied. Invalid beams change nothing.
    /// Returns the number of beams used.
    pub fn integrate(&mut self, pose: &PlanarPose, scan: &Scan, step: usize) -> usize {
        let (i0, j0) = self.geometry.cell_signed(pose.x, pose.y);
        let mut used = 0;
        let (hit, miss) = (self.params.hit, self.params.miss);
        for (_, a, r) in scan.valid_beams(step) {
            let (x, y) = pose.transform_point(r * a.cos(), r * a.sin());
            let (i1, j1) = self.geometry.cell_signed(x, y);
            for (i, j) in Line::new(i0, j0, i1, j1) {
                if (i, j) != (i1, j1) {
                    self.add(i, j, miss, true);
                }
            }
            self.add(i1, j1, hit, false);
            if let Some((i, j)) = self.geometry.cell(x, y) {
                let k = self.geometry.index(i, j);
                let h = &mut self.hits[k];
                *h = [h[0] + x, h[1] + y, h[2] + 1.0];
                let m = &mut self.moments[k];
                *m = [m[0] + x * x, m[1] + x * y, m[2] + y * y];
            }
            used += 1;
        }
        used
    }

    /// Number of beam end points that fell into cell `(i, j)`.
    #[must_use]
    pub fn hit_count(&self, i: usize, j: usize) -> usize {
        self.hits[self.geometry.index(i, j)][2] as usize
    }

    /// Number of beams that passed through cell `(i, j)` (ended beyond it).
    #[must_use]
    pub fn miss_count(&self, i: usize, j: usize) -> usize {
        self.misses[self.geometry.index(i, j)] as usize
    }

    /// The three-state map of the counting model (the reflection probability of Gmapping's
    /// counts and of Hähnel's maps): a cell is occupied when at least `min_hits` beams ended in
    /// it and they are more than `ratio` of the beams that reached it (ended in it or passed
    /// through it), free when beams reached it otherwise, unknown when none did. Unlike the
    /// clamped log odds this does not depend on the order of the updates, and a cell on the
    /// free side of a surface that lies on a cell edge (hit by about half of the beams, passed
    /// through by the other half) comes out free.
    #[must_use]
    pub fn counting_map(&self, ratio: f64, min_hits: usize) -> OccupancyMap {
        let cells = self
            .hits
            .iter()
            .zip(&self.misses)
            .map(|(h, m)| {
                let (h, m) = (h[2], f64::from(*m));
                if h + m == 0.0 {
                    Cell::Unknown
                } else if h >= min_hits as f64 && h / (h + m) > ratio {
                    Cell::Occupied
                } else {
                    Cell::Free
                }
            })
            .collect();
        OccupancyMap {
            geometry: self.geometry,
            cells,
        }
    }

    /// Whether cell `(i, j)` is occupied by the threshold.
    #[must_use]
    pub fn is_occupied(&self, i: usize, j: usize) -> bool {
        let l = f64::from(self.log_odds(i, j));
        1.0 - 1.0 / (1.0 + l.exp()) > self.params.occupied_thresh
    }

    /// The nearest mean end point (the sub-cell surface position) of an occupied cell within
    /// `reach` cells of the cell containing `q`, with its distance.
    #[must_use]
    pub fn nearest_surface(&self, q: [f64; 2], reach: i64) -> Option<([f64; 2], f64)> {
        let g = &self.geometry;
        let (ci, cj) = g.cell_signed(q[0], q[1]);
        let mut best: Option<([f64; 2], f64)> = None;
        for j in (cj - reach).max(0)..=(cj + reach).min(g.height as i64 - 1) {
            for i in (ci - reach).max(0)..=(ci + reach).min(g.width as i64 - 1) {
                let (i, j) = (i as usize, j as usize);
                let h = self.hits[g.index(i, j)];
                if h[2] > 0.0 && self.is_occupied(i, j) {
                    let m = [h[0] / h[2], h[1] / h[2]];
                    let d = (m[0] - q[0]).hypot(m[1] - q[1]);
                    if best.is_none_or(|b| d < b.1) {
                        best = Some((m, d));
                    }
                }
            }
        }
        best
    }

    /// The surface of the cell with flat index `k` by its end points: their mean and the unit
    /// normal of their principal direction (`None` for fewer than three end points or no
    /// clear direction).
    #[must_use]
    pub fn surface_line(&self, k: usize) -> Option<([f64; 2], [f64; 2])> {
        let h = self.hits[k];
        if h[2] < 3.0 {
            return None;
        }
        let m = [h[0] / h[2], h[1] / h[2]];
        let s = self.moments[k];
        let cxx = s[0] / h[2] - m[0] * m[0];
        let cxy = s[1] / h[2] - m[0] * m[1];
        let cyy = s[2] / h[2] - m[1] * m[1];
        // the principal direction; the normal is perpendicular to it
        let half = 0.5 * (cxx - cyy);
        let root = half.hypot(cxy);
        let (major, minor) = (0.5 * (cxx + cyy) + root, 0.5 * (cxx + cyy) - root);
        if major.is_nan() || major <= 4.0 * minor.max(0.0) {
            return None;
        }
        let angle = 0.5 * (2.0 * cxy).atan2(cxx - cyy);
        Some((m, [-angle.sin(), angle.cos()]))
    }

    /// Like [`Self::nearest_surface`], among the cells `occupied` accepts (by flat index),
    /// with the surface's normal where [`Self::surface_line`] finds one.
    #[must_use]
    pub fn nearest_surface_line(
        &self,
        q: [f64; 2],
        reach: i64,
        occupied: impl Fn(usize) -> bool,
    ) -> Option<([f64; 2], Option<[f64; 2]>)> {
        let g = &self.geometry;
        let (ci, cj) = g.cell_signed(q[0], q[1]);
        let mut best: Option<(usize, [f64; 2], f64)> = None;
        for j in (cj - reach).max(0)..=(cj + reach).min(g.height as i64 - 1) {
            for i in (ci - reach).max(0)..=(ci + reach).min(g.width as i64 - 1) {
                let k = g.index(i as usize, j as usize);
                let h = self.hits[k];
                if h[2] > 0.0 && occupied(k) {
                    let m = [h[0] / h[2], h[1] / h[2]];
                    let d = (m[0] - q[0]).hypot(m[1] - q[1]);
                    if best.is_none_or(|b| d < b.2) {
                        best = Some((k, m, d));
                    }
                }
            }
        }
        best.map(|(k, m, _)| (m, self.surface_line(k).map(|(_, n)| n)))
    }

    /// Whether cell `k` (flat index) is occupied by the counting model (see
    /// [`Self::counting_map`]).
    #[must_use]
    pub fn counts_occupied(&self, k: usize, ratio: f64, min_hits: usize) -> bool {
        let (h, m) = (self.hits[k][2], f64::from(self.misses[k]));
        h >= (min_hits.max(1)) as f64 && h / (h + m) > ratio
    }

    /// The three-state map by the thresholds.
    #[must_use]
    pub fn to_map(&self) -> OccupancyMap {
        let p = self.params;
        let cells = self
            .log_odds
            .iter()
            .map(|l| {
                let prob = 1.0 - 1.0 / (1.0 + f64::from(*l).exp());
                if *l == 0.0 {
                    Cell::Unknown
                } else if prob > p.occupied_thresh {
                    Cell::Occupied
                } else if prob < p.free_thresh {
                    Cell::Free
                } else {
                    Cell::Unknown
                }
            })
            .collect();
        OccupancyMap {
            geometry: self.geometry,
            cells,
        }
    }
}

/// The cells of a grid line (Bresenham), both ends included.
struct Line {
    x: i64,
    y: i64,
    x1: i64,
    y1: i64,
    dx: i64,
    dy: i64,
    sx: i64,
    sy: i64,
    err: i64,
    done: bool,
}

impl Line {
    fn new(x0: i64, y0: i64, x1: i64, y1: i64) -> Self {
        let dx = (x1 - x0).abs();
        let dy = -(y1 - y0).abs();
        Self {
            x: x0,
            y: y0,
            x1,
            y1,
            dx,
            dy,
            sx: if x0 < x1 { 1 } else { -1 },
            sy: if y0 < y1 { 1 } else { -1 },
            err: dx + dy,
            done: false,
        }
    }
}

impl Iterator for Line {
    type Item = (i64, i64);
    fn next(&mut self) -> Option<(i64, i64)> {
        if self.done {
            return None;
        }
        let out = (self.x, self.y);
        if self.x == self.x1 && self.y == self.y1 {
            self.done = true;
        } else {
            let e2 = 2 * self.err;
            if e2 >= self.dy {
                self.err += self.dy;
                self.x += self.sx;
            }
            if e2 <= self.dx {
                self.err += self.dx;
                self.y += self.sy;
            }
        }
        Some(out)
    }
}

/// Distance (m) from every cell centre to the nearest occupied cell centre, capped at
/// `max_distance` (the likelihood field of Thrun, Burgard and Fox).
#[derive(Clone, Debug)]
pub struct LikelihoodField {
    /// Placement and size (the map's).
    pub geometry: GridGeometry,
    /// The cap (m); also the distance reported outside the grid.
    pub max_distance: f64,
    distance: Vec<f32>,
}

/// One-dimensional squared distance transform (Felzenszwalb and Huttenlocher) of `f` into `d`.
fn edt_1d(f: &[f64], d: &mut [f64], v: &mut [usize], z: &mut [f64]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    let mut k = 0usize;
    v[0] = 0;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    for q in 1..n {
        let mut s;
        loop {
            let p = v[k];
            s = ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * (q - p) as f64);
            // z[0] is -inf, so k never goes below 0
            if s <= z[k] && k > 0 {
                k -= 1;
            } else {
                break;
            }
        }
        k += 1;
        v[k] = q;
        z[k] = s;
        z[k + 1] = f64::INFINITY;
    }
    k = 0;
    for (q, dq) in d.iter_mut().enumerate() {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let p = v[k];
        let dp = q as f64 - p as f64;
        *dq = dp * dp + f[p];
    }
}

impl LikelihoodField {
    /// The field of the cells for which `occupied(index)` holds.
    #[must_use]
    pub fn new(
        geometry: GridGeometry,
        max_distance: f64,
        occupied: impl Fn(usize) -> bool,
    ) -> Self {
        let (w, h) = (geometry.width, geometry.height);
        let big = 1e12;
        let mut g: Vec<f64> = (0..w * h)
            .map(|k| if occupied(k) { 0.0 } else { big })
            .collect();
        let n = w.max(h);
        let (mut f, mut d) = (vec![0.0; n], vec![0.0; n]);
        let (mut v, mut z) = (vec![0usize; n], vec![0.0; n + 1]);
        for i in 0..w {
            for j in 0..h {
                f[j] = g[j * w + i];
            }
            edt_1d(&f[..h], &mut d[..h], &mut v, &mut z);
            for j in 0..h {
                g[j * w + i] = d[j];
            }
        }
        for j in 0..h {
            f[..w].copy_from_slice(&g[j * w..(j + 1) * w]);
            edt_1d(&f[..w], &mut d[..w], &mut v, &mut z);
            g[j * w..(j + 1) * w].copy_from_slice(&d[..w]);
        }
        let res = geometry.resolution;
        let distance = g
            .iter()
            .map(|s| (s.sqrt() * res).min(max_distance) as f32)
            .collect();
        Self {
            geometry,
            max_distance,
            distance,
        }
    }

    /// The field of a three-state map's occupied cells.
    #[must_use]
    pub fn from_map(map: &OccupancyMap, max_distance: f64) -> Self {
        Self::new(map.geometry, max_distance, |k| {
            map.cells[k] == Cell::Occupied
        })
    }

    /// The distance at `(x, y)`, bilinear between cell centres, with its gradient.
    #[must_use]
    pub fn distance_gradient(&self, x: f64, y: f64) -> (f64, [f64; 2]) {
        let g = &self.geometry;
        let u = (x - g.origin[0]) / g.resolution - 0.5;
        let v = (y - g.origin[1]) / g.resolution - 0.5;
        let (i, j) = (u.floor(), v.floor());
        if !(i >= 0.0 && j >= 0.0 && i + 1.0 < g.width as f64 && j + 1.0 < g.height as f64) {
            return (self.max_distance, [0.0, 0.0]);
        }
        let (i, j) = (i as usize, j as usize);
        let (a, b) = (u - i as f64, v - j as f64);
        let at = |ii: usize, jj: usize| f64::from(self.distance[g.index(ii, jj)]);
        let (d00, d10, d01, d11) = (at(i, j), at(i + 1, j), at(i, j + 1), at(i + 1, j + 1));
        let d =
            d00 * (1.0 - a) * (1.0 - b) + d10 * a * (1.0 - b) + d01 * (1.0 - a) * b + d11 * a * b;
        let gx = ((d10 - d00) * (1.0 - b) + (d11 - d01) * b) / g.resolution;
        let gy = ((d01 - d00) * (1.0 - a) + (d11 - d10) * a) / g.resolution;
        (d, [gx, gy])
    }

    /// The distance of the cell containing `(x, y)` (`max_distance` outside): the cheap
    /// look-up of AMCL.
    #[must_use]
    pub fn distance(&self, x: f64, y: f64) -> f64 {
        self.geometry
            .cell(x, y)
            .map_or(self.max_distance, |(i, j)| {
                f64::from(self.distance[self.geometry.index(i, j)])
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distance_transform_is_exact_euclidean() {
        let geo = GridGeometry::covering([0.0, 0.0], [1.0, 1.0], 0.05);
        let occupied = [geo.index(3, 4), geo.index(15, 12)];
        let f = LikelihoodField::new(geo, 10.0, |k| occupied.contains(&k));
        for j in 0..geo.height {
            for i in 0..geo.width {
                let c = geo.centre(i, j);
                let want = occupied
                    .iter()
                    .map(|k| {
                        let o = geo.centre(k % geo.width, k / geo.width);
                        (c[0] - o[0]).hypot(c[1] - o[1])
                    })
                    .fold(f64::INFINITY, f64::min);
                assert!((f.distance(c[0], c[1]) - want).abs() < 1e-5, "{i} {j}");
            }
        }
    }

    #[test]
    fn a_beam_frees_its_path_and_marks_its_end() {
        let geo = GridGeometry::covering([-1.0, -1.0], [3.0, 1.0], 0.05);
        let mut g = OccupancyGrid::new(geo, LogOddsParams::default());
        let scan = Scan {
            angle_min: 0.0,
            angle_increment: 0.1,
            range_max: 20.0,
            ranges: vec![2.02, f64::NAN],
        };
        for _ in 0..3 {
            assert_eq!(g.integrate(&PlanarPose::new(0.0, 0.0, 0.0), &scan, 1), 1);
        }
        let m = g.to_map();
        assert_eq!(m.at(2.02, 0.01), Cell::Occupied);
        assert_eq!(m.at(1.0, 0.01), Cell::Free);
        assert_eq!(m.at(0.0, 0.5), Cell::Unknown);
        assert_eq!(m.occupied_count(), 1);
    }

    #[test]
    fn counting_keeps_a_surface_on_a_cell_edge_one_cell_thick() {
        // a surface at x = 2.0, the edge between cells 59 and 60 (origin -1, 5 cm cells)
        let geo = GridGeometry::covering([-1.0, -1.0], [3.0, 1.0], 0.05);
        let mut g = OccupancyGrid::new(geo, LogOddsParams::default());
        // head-on beams ending 5 mm short of it and 5 mm beyond it, alternately
        for k in 0..20 {
            let scan = Scan {
                angle_min: 0.0,
                angle_increment: 0.1,
                range_max: 20.0,
                ranges: vec![if k % 2 == 0 { 1.995 } else { 2.005 }],
            };
            g.integrate(&PlanarPose::new(0.0, 0.01, 0.0), &scan, 1);
        }
        let m = g.counting_map(0.55, 1);
        assert_eq!(m.at(2.02, 0.01), Cell::Occupied, "the material's side");
        assert_eq!(
            m.at(1.98, 0.01),
            Cell::Free,
            "hit by half of the beams, passed through by the others"
        );
        assert_eq!(m.at(1.0, 0.01), Cell::Free);
        assert_eq!(m.at(0.0, 0.5), Cell::Unknown);
        assert_eq!(m.occupied_count(), 1);
        assert_eq!(g.hit_count(60, 20), 10);
        assert_eq!(g.miss_count(59, 20), 10);
    }

    #[test]
    fn surface_line_gives_the_mean_and_normal_of_the_end_points() {
        use std::f64::consts::{FRAC_1_SQRT_2, FRAC_PI_4};
        let geo = GridGeometry::covering([-1.0, -1.0], [3.0, 3.0], 0.05);
        let mut g = OccupancyGrid::new(geo, LogOddsParams::default());
        // nine beams from the origin onto the line x + y = 2.05 around (1.025, 1.025)
        let d = 2.05 * FRAC_1_SQRT_2;
        let inc = 0.002;
        let scan = Scan {
            angle_min: FRAC_PI_4 - 4.0 * inc,
            angle_increment: inc,
            range_max: 20.0,
            ranges: (0..9)
                .map(|k| d / ((f64::from(k) - 4.0) * inc).cos())
                .collect(),
        };
        g.integrate(&PlanarPose::new(0.0, 0.0, 0.0), &scan, 1);
        let (i, j) = geo.cell(1.025, 1.025).unwrap();
        assert_eq!(g.hit_count(i, j), 9);
        let (m, n) = g.surface_line(geo.index(i, j)).unwrap();
        assert!((m[0] + m[1] - 2.05).abs() < 1e-9, "{m:?}");
        assert!(
            ((n[0] + n[1]) * FRAC_1_SQRT_2).abs() > 1.0 - 1e-9,
            "normal {n:?}"
        );
        // too few end points for a direction
        let (i, j) = geo.cell(0.5, 0.5).unwrap();
        assert!(g.surface_line(geo.index(i, j)).is_none());
    }
}
