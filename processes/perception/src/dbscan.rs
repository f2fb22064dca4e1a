//! Exact DBSCAN on a uniform grid (the Gunawan / Wang–Gu–Shun cell idea), one thread, no
//! allocation after construction.
//!
//! Semantics are scikit-learn's: a point is *core* when at least `min_samples` points (itself
//! included) lie within distance ≤ eps (computed in f64 from the f32 input, as scikit-learn's
//! trees do); clusters are the connected components of core points under "within eps"; a
//! non-core point within eps of a core point is a *border* point, every other point is noise.
//! Border points join the cluster of their nearest core point (scikit-learn lets them join any
//! adjacent cluster; nearest makes the result independent of input order).
//!
//! Grid: cells of side eps/√3, so any two points of one cell are within eps: a cell holding
//! ≥ min_samples points makes all of them core without a distance test. Neighbour cells are those
//! within two cells in x, y and z. Cells are found through a dense 2-D table of (x, y) columns
//! over the cloud's bounding box, each column listing its cells sorted by z.

use thiserror::Error;

pub const NOISE: i32 = -1;

#[derive(Debug, Error, PartialEq)]
pub enum DbscanError {
    #[error("eps must be a finite number > 0 (got {0})")]
    BadEps(f64),
    #[error("min_samples must be ≥ 1")]
    BadMinSamples,
    #[error("{n} points exceed the capacity of {capacity}")]
    OverCapacity { n: usize, capacity: usize },
    #[error("point {index} is not finite")]
    NonFinite { index: usize },
    #[error("the cloud spans {cells} grid columns, more than the {max} this instance holds (eps too small for the extent)")]
    TooManyColumns { cells: usize, max: usize },
}

#[derive(Debug, Clone, Copy, Default)]
struct Cell {
    key_z: i32,
    /// Cell coordinates in x and y (the column).
    key_x: i32,
    key_y: i32,
    /// Lower corner of the cell's cube in space.
    corner: [f64; 3],
    /// Range in `sorted` (points of this cell).
    start: u32,
    len: u32,
    /// Number of core points in this cell.
    core_count: u32,
}

/// Reusable DBSCAN state sized for `capacity` points.
pub struct Dbscan {
    capacity: usize,
    max_columns: usize,
    // Per point (input order).
    col_of: Vec<u32>,
    cz: Vec<i32>,
    // Per point (grouped by cell).
    sorted: Vec<u32>,
    scratch: Vec<u32>,
    sorted_z: Vec<i32>,
    scratch_z: Vec<i32>,
    scratch_i: Vec<u32>,
    sorted_xyz: Vec<[f64; 3]>,
    sorted_core: Vec<bool>,
    // Cells and columns.
    cells: Vec<Cell>,
    col_start: Vec<u32>,
    col_len: Vec<u32>,
    col_touched: Vec<u32>,
    parent: Vec<u32>,
    cell_label: Vec<i32>,
    nx: usize,
    ny: usize,
    /// Per cell, its neighbour cells (±2 in x, y, z; itself first, then nearest cubes first).
    nbr: Vec<u32>,
    nbr_start: Vec<u32>,
    buckets: Vec<u32>,
    lo: [f64; 3],
    inv_side: f64,
    side: f64,
    n_last: usize,
}

/// Result of one run, in input order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DbscanSummary {
    pub clusters: usize,
    pub core: usize,
    pub noise: usize,
}

impl Dbscan {
    /// `capacity` points; up to `max_columns` grid columns (x·y cells of side eps/√3 over the
    /// cloud's bounding box; 1<<22 columns = 16 MiB of tables).
    pub fn new(capacity: usize, max_columns: usize) -> Dbscan {
        Dbscan {
            capacity,
            max_columns,
            col_of: vec![0; capacity],
            cz: vec![0; capacity],
            sorted: vec![0; capacity],
            scratch: vec![0; capacity],
            sorted_z: vec![0; capacity],
            scratch_z: vec![0; capacity],
            scratch_i: vec![0; capacity],
            sorted_xyz: vec![[0.0; 3]; capacity],
            sorted_core: vec![false; capacity],
            cells: Vec::with_capacity(capacity),
            col_start: vec![0; max_columns],
            col_len: vec![0; max_columns],
            col_touched: Vec::with_capacity(capacity),
            parent: Vec::with_capacity(capacity),
            cell_label: Vec::with_capacity(capacity),
            nx: 0,
            ny: 0,
            nbr: Vec::with_capacity(capacity * 8),
            nbr_start: Vec::with_capacity(capacity + 1),
            buckets: vec![0; 4 * 125],
            lo: [0.0; 3],
            inv_side: 0.0,
            side: 0.0,
            n_last: 0,
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Clusters `points`; writes a label per point (cluster 0.., or `NOISE`) and the core flag.
    /// Cluster ids are numbered in order of each cluster's first core point in the grid order.
    pub fn run(
        &mut self,
        points: &[[f32; 3]],
        eps: f64,
        min_samples: usize,
        labels: &mut [i32],
        core: &mut [bool],
    ) -> Result<DbscanSummary, DbscanError> {
        let n = points.len();
        if !(eps.is_finite() && eps > 0.0) {
            return Err(DbscanError::BadEps(eps));
        }
        if min_samples == 0 {
            return Err(DbscanError::BadMinSamples);
        }
        if n > self.capacity {
            return Err(DbscanError::OverCapacity { n, capacity: self.capacity });
        }
        assert!(labels.len() >= n && core.len() >= n, "output slices shorter than the cloud");
        // The grid of the previous run stayed queryable until now: clear what it touched.
        for &c in &self.col_touched {
            self.col_start[c as usize] = 0;
            self.col_len[c as usize] = 0;
        }
        self.col_touched.clear();
        self.cells.clear();
        self.n_last = 0;
        if n == 0 {
            return Ok(DbscanSummary { clusters: 0, core: 0, noise: 0 });
        }
        let eps2 = eps * eps;
        // Cell-level shortcuts only decide clear cases; anything within rounding distance of eps
        // is tested point by point.
        let (eps2_lo, eps2_hi) = (eps2 * (1.0 - 1e-9), eps2 * (1.0 + 1e-9));
        // Slightly under eps/√3 so rounding never makes a cell's diagonal exceed eps.
        let side = eps / 3f64.sqrt() * (1.0 - 1e-9);
        let inv = 1.0 / side;

        // Bounding box (and the finiteness check every later pass relies on).
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for (i, p) in points.iter().enumerate() {
            let v = [p[0] as f64, p[1] as f64, p[2] as f64];
            if !(v[0].is_finite() && v[1].is_finite() && v[2].is_finite()) {
                return Err(DbscanError::NonFinite { index: i });
            }
            for k in 0..3 {
                lo[k] = lo[k].min(v[k]);
                hi[k] = hi[k].max(v[k]);
            }
        }
        // Cell coordinates are monotonic in the coordinates, so the box's corner has the largest.
        let nx = ((hi[0] - lo[0]) * inv) as i64 + 1;
        let ny = ((hi[1] - lo[1]) * inv) as i64 + 1;
        let columns = (nx * ny) as usize;
        if columns > self.max_columns {
            return Err(DbscanError::TooManyColumns { cells: columns, max: self.max_columns });
        }
        let ny_u = ny as usize;
        self.nx = nx as usize;
        self.ny = ny_u;
        self.lo = lo;
        self.inv_side = inv;
        self.side = side;

        // Cell coordinates (non-negative by construction, so truncation is floor) and column
        // counts, in one pass.
        for (i, p) in points.iter().enumerate() {
            let x = ((p[0] as f64 - lo[0]) * inv) as usize;
            let y = ((p[1] as f64 - lo[1]) * inv) as usize;
            let z = ((p[2] as f64 - lo[2]) * inv) as i32;
            let c = x * ny_u + y;
            self.col_of[i] = c as u32;
            self.cz[i] = z;
            if self.col_len[c] == 0 {
                self.col_touched.push(c as u32);
            }
            self.col_len[c] += 1;
        }
        // Columns in (x, y) order make the cell order canonical (independent of input order).
        self.col_touched.sort_unstable();
        let mut acc = 0u32;
        for &c in &self.col_touched {
            let c = c as usize;
            self.col_start[c] = acc;
            acc += self.col_len[c];
            self.col_len[c] = 0; // reused as a fill cursor
        }
        for i in 0..n {
            let c = self.col_of[i] as usize;
            let slot = (self.col_start[c] + self.col_len[c]) as usize;
            self.sorted[slot] = i as u32;
            self.sorted_z[slot] = self.cz[i];
            self.col_len[c] += 1;
        }
        // Within each column: order by z (counting sort; columns are short in z), cut into cells.
        // Order inside a cell does not matter to anyone (k-means seeds from per-cell sums).
        self.cells.clear();
        for ci in 0..self.col_touched.len() {
            let c = self.col_touched[ci] as usize;
            let (s, l) = (self.col_start[c] as usize, self.col_len[c] as usize);
            let (mut zmin, mut zmax) = (i32::MAX, i32::MIN);
            for &z in &self.sorted_z[s..s + l] {
                zmin = zmin.min(z);
                zmax = zmax.max(z);
            }
            let span = (zmax - zmin) as usize + 1;
            if l > 1 && span > 1 {
                if span <= 64 {
                    let mut count = [0u32; 65];
                    for &z in &self.sorted_z[s..s + l] {
                        count[(z - zmin) as usize + 1] += 1;
                    }
                    for b in 1..=span {
                        count[b] += count[b - 1];
                    }
                    self.scratch[..l].copy_from_slice(&self.sorted[s..s + l]);
                    self.scratch_z[..l].copy_from_slice(&self.sorted_z[s..s + l]);
                    for t in 0..l {
                        let z = self.scratch_z[t];
                        let b = (z - zmin) as usize;
                        let at = s + count[b] as usize;
                        self.sorted[at] = self.scratch[t];
                        self.sorted_z[at] = z;
                        count[b] += 1;
                    }
                } else {
                    // A column spanning many cells in z: sort positions by z (no allocation).
                    for t in 0..l {
                        self.scratch[t] = (s + t) as u32;
                    }
                    let sz = &self.sorted_z;
                    self.scratch[..l].sort_unstable_by_key(|&t| sz[t as usize]);
                    for t in 0..l {
                        let from = self.scratch[t] as usize;
                        self.scratch_z[t] = self.sorted_z[from];
                        self.scratch_i[t] = self.sorted[from];
                    }
                    self.sorted[s..s + l].copy_from_slice(&self.scratch_i[..l]);
                    self.sorted_z[s..s + l].copy_from_slice(&self.scratch_z[..l]);
                }
            }
            let first_cell = self.cells.len() as u32;
            let mut j = s;
            while j < s + l {
                let z = self.sorted_z[j];
                let mut e = j + 1;
                while e < s + l && self.sorted_z[e] == z {
                    e += 1;
                }
                let (kx, ky) = ((c / ny_u) as i32, (c % ny_u) as i32);
                let corner = [lo[0] + kx as f64 * side, lo[1] + ky as f64 * side, lo[2] + z as f64 * side];
                self.cells.push(Cell {
                    key_z: z,
                    key_x: kx,
                    key_y: ky,
                    corner,
                    start: j as u32,
                    len: (e - j) as u32,
                    core_count: 0,
                });
                j = e;
            }
            // From here on a column's start/len index cells, not points.
            self.col_start[c] = first_cell;
            self.col_len[c] = self.cells.len() as u32 - first_cell;
        }
        for j in 0..n {
            let p = points[self.sorted[j] as usize];
            self.sorted_xyz[j] = [p[0] as f64, p[1] as f64, p[2] as f64];
        }

        // Neighbour lists, once per cell, nearest cubes first so that counting stops early.
        let ncells = self.cells.len();
        self.nbr.clear();
        self.nbr_start.clear();
        for ci in 0..ncells {
            self.nbr_start.push(self.nbr.len() as u32);
            let me = self.cells[ci];
            let mut fill = [0usize; 4];
            self.for_each_neighbor_cell(ci, ny_u, |this, nc| {
                let o = this.cells[nc];
                let far = ((o.key_x - me.key_x).abs() == 2) as usize
                    + ((o.key_y - me.key_y).abs() == 2) as usize
                    + ((o.key_z - me.key_z).abs() == 2) as usize;
                this.buckets[far * 125 + fill[far]] = nc as u32;
                fill[far] += 1;
                false
            });
            for b in 0..4 {
                let (s0, s1) = (b * 125, b * 125 + fill[b]);
                for t in s0..s1 {
                    let v = self.buckets[t];
                    self.nbr.push(v);
                }
            }
        }
        self.nbr_start.push(self.nbr.len() as u32);

        // Core points.
        for ci in 0..ncells {
            let cell = self.cells[ci];
            let range = cell.start as usize..(cell.start + cell.len) as usize;
            if cell.len as usize >= min_samples {
                self.sorted_core[range].fill(true);
                self.cells[ci].core_count = cell.len;
                continue;
            }
            let mut core_count = 0;
            for j in range {
                let p = self.sorted_xyz[j];
                let mut count = cell.len as usize; // own cell: all within eps
                let done = self.for_each_nbr(ci, |this, nc| {
                    if nc == ci {
                        return false;
                    }
                    let other = this.cells[nc];
                    // Whole cells out of reach or entirely within reach need no point tests.
                    let (dmin, dmax) = this.point_box_d2(&p, &other);
                    if dmin > eps2_hi {
                        return false;
                    }
                    if dmax <= eps2_lo {
                        count += other.len as usize;
                        return count >= min_samples;
                    }
                    for k in other.start..other.start + other.len {
                        if dist2(&p, &this.sorted_xyz[k as usize]) <= eps2 {
                            count += 1;
                            if count >= min_samples {
                                return true;
                            }
                        }
                    }
                    false
                });
                let is_core = done || count >= min_samples;
                self.sorted_core[j] = is_core;
                core_count += is_core as u32;
            }
            self.cells[ci].core_count = core_count;
        }

        // Union cells that hold core points within eps of each other.
        self.parent.clear();
        self.parent.extend(0..ncells as u32);
        for ci in 0..ncells {
            if self.cells[ci].core_count == 0 {
                continue;
            }
            // Root of ci's set, refreshed only after a union.
            let mut ra = find(&mut self.parent, ci as u32);
            self.for_each_nbr(ci, |this, nc| {
                if nc <= ci || this.cells[nc].core_count == 0 {
                    return false;
                }
                let rb = find(&mut this.parent, nc as u32);
                if ra == rb {
                    return false;
                }
                if this.cells_touch(ci, nc, eps2) {
                    let (lo_r, hi_r) = if ra < rb { (ra, rb) } else { (rb, ra) };
                    this.parent[hi_r as usize] = lo_r;
                    ra = lo_r;
                }
                false
            });
        }

        // Cluster ids by first core cell in grid order.
        self.cell_label.clear();
        self.cell_label.resize(ncells, NOISE);
        let mut clusters = 0i32;
        for ci in 0..ncells {
            if self.cells[ci].core_count == 0 {
                continue;
            }
            let r = find(&mut self.parent, ci as u32) as usize;
            if self.cell_label[r] == NOISE {
                self.cell_label[r] = clusters;
                clusters += 1;
            }
            self.cell_label[ci] = self.cell_label[r];
        }

        // Labels: core points take their cell's cluster; others the nearest core point's, if any
        // lies within eps.
        let (mut n_core, mut n_noise) = (0, 0);
        for ci in 0..ncells {
            let cell = self.cells[ci];
            for j in cell.start as usize..(cell.start + cell.len) as usize {
                let i = self.sorted[j] as usize;
                if self.sorted_core[j] {
                    labels[i] = self.cell_label[ci];
                    core[i] = true;
                    n_core += 1;
                    continue;
                }
                core[i] = false;
                let p = self.sorted_xyz[j];
                let mut best = (f64::INFINITY, NOISE);
                self.for_each_nbr(ci, |this, nc| {
                    if this.cells[nc].core_count == 0 {
                        return false;
                    }
                    let other = this.cells[nc];
                    if this.point_box_d2(&p, &other).0 > eps2_hi {
                        return false;
                    }
                    for k in other.start..other.start + other.len {
                        let k = k as usize;
                        if !this.sorted_core[k] {
                            continue;
                        }
                        let d = dist2(&p, &this.sorted_xyz[k]);
                        if d <= eps2 && d < best.0 {
                            best = (d, this.cell_label[nc]);
                        }
                    }
                    false
                });
                labels[i] = best.1;
                if best.1 == NOISE {
                    n_noise += 1;
                }
            }
        }

        self.n_last = n;
        Ok(DbscanSummary { clusters: clusters as usize, core: n_core, noise: n_noise })
    }

    /// Input indices of the last run's points in grid order: cells in (x, y, z) order, which is
    /// the same for any permutation of the input (the order inside a cell is not).
    pub fn grid_order(&self) -> &[u32] {
        &self.sorted[..self.n_last]
    }

    /// Cells of the last run in grid order, as ranges of [`grid_order`](Self::grid_order).
    pub fn cell_ranges(&self) -> impl Iterator<Item = (core::ops::Range<usize>, [i32; 3])> + '_ {
        self.cells.iter().map(|c| (c.start as usize..(c.start + c.len) as usize, [c.key_x, c.key_y, c.key_z]))
    }

    fn cell_coords(&self, q: &[f64; 3]) -> [i64; 3] {
        [0, 1, 2].map(|k| ((q[k] - self.lo[k]) * self.inv_side).floor() as i64)
    }

    /// Visits the cells whose (x, y, z) cell coordinates lie in `[lo, hi]` (inclusive) and that
    /// satisfy `keep`, calling `f(cell)`.
    fn visit_box(&self, lo: [i64; 3], hi: [i64; 3], keep: impl Fn(i64, i64, i64) -> bool, mut f: impl FnMut(&Cell)) {
        let (nx, ny) = (self.nx as i64, self.ny as i64);
        for x in lo[0].max(0)..=hi[0].min(nx - 1) {
            for y in lo[1].max(0)..=hi[1].min(ny - 1) {
                let c = (x * ny + y) as usize;
                let (s, l) = (self.col_start[c] as usize, self.col_len[c] as usize);
                for cell in &self.cells[s..s + l] {
                    let z = cell.key_z as i64;
                    if z < lo[2] {
                        continue;
                    }
                    if z > hi[2] {
                        break;
                    }
                    if keep(x, y, z) {
                        f(cell);
                    }
                }
            }
        }
    }

    /// Nearest point of the last run to `q` among those `accept` admits (by input index):
    /// (input index, squared distance). Searches rings of cells outwards, up to `max_rings`.
    pub fn nearest(&self, q: &[f64; 3], accept: impl Fn(u32) -> bool, max_rings: i64) -> Option<(u32, f64)> {
        if self.n_last == 0 {
            return None;
        }
        let c = self.cell_coords(q);
        let mut best: Option<(u32, f64)> = None;
        for ring in 0..=max_rings {
            let lo = [c[0] - ring, c[1] - ring, c[2] - ring];
            let hi = [c[0] + ring, c[1] + ring, c[2] + ring];
            let shell = |x: i64, y: i64, z: i64| (x - c[0]).abs().max((y - c[1]).abs()).max((z - c[2]).abs()) == ring;
            self.visit_box(lo, hi, shell, |cell| {
                for j in cell.start as usize..(cell.start + cell.len) as usize {
                    let i = self.sorted[j];
                    if !accept(i) {
                        continue;
                    }
                    let d = dist2(q, &self.sorted_xyz[j]);
                    if best.is_none_or(|b| d < b.1) {
                        best = Some((i, d));
                    }
                }
            });
            // Points beyond this ring are at least ring·side away from q.
            if let Some(b) = best {
                let reach = ring as f64 * self.side;
                if b.1 <= reach * reach {
                    break;
                }
            }
        }
        best
    }

    /// Calls `f(input index, point)` for every point of the last run with ‖p − c‖ < r.
    pub fn for_each_within(&self, c: &[f64; 3], r: f64, mut f: impl FnMut(u32, &[f64; 3])) {
        if self.n_last == 0 {
            return;
        }
        let cc = self.cell_coords(c);
        let reach = (r * self.inv_side).ceil() as i64;
        let r2 = r * r;
        let lo = [cc[0] - reach, cc[1] - reach, cc[2] - reach];
        let hi = [cc[0] + reach, cc[1] + reach, cc[2] + reach];
        self.visit_box(lo, hi, |_, _, _| true, |cell| {
            for j in cell.start as usize..(cell.start + cell.len) as usize {
                let p = &self.sorted_xyz[j];
                if dist2(c, p) < r2 {
                    f(self.sorted[j], p);
                }
            }
        });
    }

    /// Calls `f(self, neighbour_cell)` over the precomputed neighbour list of `ci` until `f`
    /// returns true; returns whether it did.
    #[inline]
    fn for_each_nbr(&mut self, ci: usize, mut f: impl FnMut(&mut Self, usize) -> bool) -> bool {
        let (s, e) = (self.nbr_start[ci] as usize, self.nbr_start[ci + 1] as usize);
        for t in s..e {
            let nc = self.nbr[t] as usize;
            if f(self, nc) {
                return true;
            }
        }
        false
    }

    /// Calls `f(self, neighbour_cell)` for every non-empty cell within ±2 in x, y, z of `ci`
    /// (itself included) until `f` returns true; returns whether it did.
    #[inline]
    fn for_each_neighbor_cell(&mut self, ci: usize, ny: usize, mut f: impl FnMut(&mut Self, usize) -> bool) -> bool {
        let cell = self.cells[ci];
        let (x, y) = (cell.key_x as i64, cell.key_y as i64);
        let nx_max = self.nx as i64;
        for dx in -2..=2i64 {
            let xx = x + dx;
            if xx < 0 || xx >= nx_max {
                continue;
            }
            for dy in -2..=2i64 {
                let yy = y + dy;
                if yy < 0 || yy >= ny as i64 {
                    continue;
                }
                let c = xx as usize * ny + yy as usize;
                let (s, l) = (self.col_start[c] as usize, self.col_len[c] as usize);
                for nc in s..s + l {
                    let dz = self.cells[nc].key_z as i64 - cell.key_z as i64;
                    if dz < -2 {
                        continue;
                    }
                    if dz > 2 {
                        break;
                    }
                    if f(self, nc) {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// Bounds of a cell's cube in space.
    #[inline]
    fn cell_box(&self, c: &Cell) -> ([f64; 3], [f64; 3]) {
        let lo = c.corner;
        (lo, [lo[0] + self.side, lo[1] + self.side, lo[2] + self.side])
    }

    /// (min, max) squared distance from `p` to the cube of cell `c`.
    #[inline]
    fn point_box_d2(&self, p: &[f64; 3], c: &Cell) -> (f64, f64) {
        let (lo, hi) = self.cell_box(c);
        let (mut dmin, mut dmax) = (0.0, 0.0);
        for k in 0..3 {
            let below = lo[k] - p[k];
            let above = p[k] - hi[k];
            let out = below.max(above).max(0.0);
            dmin += out * out;
            let far = (p[k] - lo[k]).abs().max((hi[k] - p[k]).abs());
            dmax += far * far;
        }
        (dmin, dmax)
    }

    /// Whether some core point of cell `a` is within eps of some core point of cell `b`.
    fn cells_touch(&self, a: usize, b: usize, eps2: f64) -> bool {
        let (ca, cb) = (self.cells[a], self.cells[b]);
        let ((alo, ahi), (blo, bhi)) = (self.cell_box(&ca), self.cell_box(&cb));
        let (mut dmin, mut dmax) = (0.0, 0.0);
        for k in 0..3 {
            let gap = (blo[k] - ahi[k]).max(alo[k] - bhi[k]).max(0.0);
            dmin += gap * gap;
            let far = (bhi[k] - alo[k]).abs().max((ahi[k] - blo[k]).abs());
            dmax += far * far;
        }
        if dmin > eps2 * (1.0 + 1e-9) {
            return false;
        }
        if dmax <= eps2 * (1.0 - 1e-9) {
            // Every pair is within eps, and both cells hold core points.
            return true;
        }
        for i in ca.start as usize..(ca.start + ca.len) as usize {
            if !self.sorted_core[i] {
                continue;
            }
            let p = &self.sorted_xyz[i];
            // Points of `a` out of reach of the whole of `b` need no pair tests.
            if self.point_box_d2(p, &cb).0 > eps2 * (1.0 + 1e-9) {
                continue;
            }
            for j in cb.start as usize..(cb.start + cb.len) as usize {
                if self.sorted_core[j] && dist2(p, &self.sorted_xyz[j]) <= eps2 {
                    return true;
                }
            }
        }
        false
    }

}

#[inline(always)]
fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    dx * dx + dy * dy + dz * dz
}

fn find(parent: &mut [u32], mut i: u32) -> u32 {
    while parent[i as usize] != i {
        let g = parent[parent[i as usize] as usize];
        parent[i as usize] = g;
        i = g;
    }
    i
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute-force reference with scikit-learn's definitions.
    pub(crate) fn reference(points: &[[f32; 3]], eps: f64, min_samples: usize) -> (Vec<bool>, Vec<i32>) {
        let n = points.len();
        let p: Vec<[f64; 3]> = points.iter().map(|p| [p[0] as f64, p[1] as f64, p[2] as f64]).collect();
        let nb: Vec<Vec<usize>> =
            (0..n).map(|i| (0..n).filter(|&j| dist2(&p[i], &p[j]) <= eps * eps).collect()).collect();
        let core: Vec<bool> = nb.iter().map(|v| v.len() >= min_samples).collect();
        let mut label = vec![NOISE; n];
        let mut c = 0;
        for i in 0..n {
            if !core[i] || label[i] != NOISE {
                continue;
            }
            let mut stack = vec![i];
            label[i] = c;
            while let Some(q) = stack.pop() {
                for &r in &nb[q] {
                    if core[r] && label[r] == NOISE {
                        label[r] = c;
                        stack.push(r);
                    }
                }
            }
            c += 1;
        }
        // Border: nearest core.
        for i in 0..n {
            if core[i] {
                continue;
            }
            let best = nb[i]
                .iter()
                .filter(|&&j| core[j])
                .min_by(|&&a, &&b| dist2(&p[i], &p[a]).partial_cmp(&dist2(&p[i], &p[b])).unwrap());
            if let Some(&j) = best {
                label[i] = label[j];
            }
        }
        (core, label)
    }

    /// Same partition up to relabelling.
    pub(crate) fn same_partition(a: &[i32], b: &[i32]) -> bool {
        use std::collections::HashMap;
        let mut ab = HashMap::new();
        let mut ba = HashMap::new();
        for (&x, &y) in a.iter().zip(b) {
            if (x == NOISE) != (y == NOISE) {
                return false;
            }
            if x == NOISE {
                continue;
            }
            if *ab.entry(x).or_insert(y) != y || *ba.entry(y).or_insert(x) != x {
                return false;
            }
        }
        true
    }

    fn lcg_cloud(n: usize, seed: u64, spread: f32) -> Vec<[f32; 3]> {
        let mut s = seed;
        let mut r = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 33) as f32) / (1u64 << 31) as f32
        };
        (0..n)
            .map(|i| {
                // A few dense blobs plus uniform noise.
                if i % 5 == 0 {
                    [r() * spread, r() * spread, r() * spread]
                } else {
                    let b = (i % 3) as f32 * 0.1;
                    [b + r() * 0.03, b + r() * 0.03, r() * 0.03]
                }
            })
            .collect()
    }

    #[test]
    fn matches_brute_force_reference_on_random_clouds() {
        let mut db = Dbscan::new(4000, 1 << 20);
        for seed in 0..6 {
            let pts = lcg_cloud(1500, seed, 0.4);
            for (eps, ms) in [(0.01, 5), (0.015, 10), (0.03, 4), (0.005, 2)] {
                let mut labels = vec![0; pts.len()];
                let mut core = vec![false; pts.len()];
                let s = db.run(&pts, eps, ms, &mut labels, &mut core).unwrap();
                let (rc, rl) = reference(&pts, eps, ms);
                assert_eq!(core, rc, "core mismatch seed {seed} eps {eps}");
                assert!(same_partition(&labels, &rl), "partition mismatch seed {seed} eps {eps}");
                assert_eq!(s.core, rc.iter().filter(|&&c| c).count());
            }
        }
    }

    #[test]
    fn edge_cases() {
        let mut db = Dbscan::new(100, 1 << 16);
        let (mut l, mut c) = (vec![0; 100], vec![false; 100]);
        assert_eq!(db.run(&[], 0.1, 3, &mut l, &mut c).unwrap().clusters, 0);
        assert_eq!(db.run(&[[0.0; 3]], 0.0, 3, &mut l, &mut c), Err(DbscanError::BadEps(0.0)));
        assert_eq!(db.run(&[[0.0; 3]], 0.1, 0, &mut l, &mut c), Err(DbscanError::BadMinSamples));
        assert_eq!(
            db.run(&[[0.0, f32::NAN, 0.0]], 0.1, 1, &mut l, &mut c),
            Err(DbscanError::NonFinite { index: 0 })
        );
        let many = vec![[0.0f32; 3]; 101];
        assert!(matches!(db.run(&many, 0.1, 1, &mut l, &mut c), Err(DbscanError::OverCapacity { .. })));
        // Identical points: one cluster, all core.
        let same = vec![[1.0f32, 2.0, 3.0]; 10];
        let s = db.run(&same, 0.01, 10, &mut l, &mut c).unwrap();
        assert_eq!((s.clusters, s.core, s.noise), (1, 10, 0));
        // min_samples 1: every point is core.
        let two = [[0.0f32; 3], [1.0, 0.0, 0.0]];
        let s = db.run(&two, 0.5, 1, &mut l, &mut c).unwrap();
        assert_eq!((s.clusters, s.core), (2, 2));
        // Too fine a grid over too large an extent is refused, not allocated.
        let far = [[0.0f32; 3], [1000.0, 1000.0, 0.0]];
        assert!(matches!(db.run(&far, 0.01, 2, &mut l, &mut c), Err(DbscanError::TooManyColumns { .. })));
    }

    #[test]
    fn tall_columns_sort_correctly() {
        // A vertical line of points: one (x, y) column spanning hundreds of cells in z.
        let pts: Vec<[f32; 3]> = (0..600).map(|i| [0.0, 0.0, ((i * 7919) % 600) as f32 * 0.002]).collect();
        let mut db = Dbscan::new(1000, 1 << 16);
        let (mut l, mut c) = (vec![0; 600], vec![false; 600]);
        db.run(&pts, 0.005, 3, &mut l, &mut c).unwrap();
        let (rc, rl) = reference(&pts, 0.005, 3);
        assert_eq!(c, rc);
        assert!(same_partition(&l, &rl));
    }

    #[test]
    fn exactly_eps_apart_is_a_neighbour() {
        // 0.5 and 0.25 are exact in binary: the distance equals eps exactly.
        let pts = [[0.0f32, 0.0, 0.0], [0.5, 0.0, 0.0], [0.25, 0.0, 0.0]];
        let mut db = Dbscan::new(10, 1 << 10);
        let (mut l, mut c) = (vec![0; 3], vec![false; 3]);
        db.run(&pts, 0.25, 2, &mut l, &mut c).unwrap();
        assert_eq!(c, vec![true, true, true]);
        assert_eq!(l[0], l[1]);
    }
}
