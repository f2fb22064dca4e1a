//! Exact DBSCAN on a hashed uniform grid (the Gunawan / Wang–Gu–Shun cell idea), one thread, no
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
//! within two cells in x, y and z. Only non-empty cells exist: an open-addressing hash from the
//! cell's (x, y, z) to its index, and the cells sorted by (x, y, z) so that the order (and every
//! result) is the same for any order of the input. Each cell keeps the tight bounding box of its
//! points and of its core points: whole cells are accepted or rejected by box distances, point
//! pairs are only tested where a box straddles eps.

use thiserror::Error;

pub const NOISE: i32 = -1;


/// Cell coordinates are stored biased by this, in 21 bits each.
const BIAS: i64 = 1 << 20;
/// Largest |coordinate| / side accepted (the biased coordinate stays in 21 bits, with room for
/// the ±2 stencil). Exactness never rests on which cell rounding put a point in: every distance
/// decision is made in f64 on the points themselves or on tight boxes of them; cells only have to
/// keep points within eps inside the ±2-cell stencil (1.73 cells + rounding < 2).
const COORD_LIMIT: f64 = (BIAS - 3) as f64;
/// Cells of slack when bounding distances by ring counts (covers rounding in cell coordinates).
const CELL_SLACK: f64 = 0.01;
const EMPTY: u64 = u64::MAX;
/// `ins_label` of a cell not all of whose points are core.
const MIXED: i32 = i32::MIN;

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
    #[error("point {index} lies more than 2^20 grid cells (of eps/√3) from the origin: eps too small for the coordinates")]
    OutOfRange { index: usize },
    #[error("the cloud has more neighbouring cell pairs than the {capacity} this instance holds (a volumetric cloud about one point per eps/√3 cell: eps too small or not a rope)")]
    TooDense { capacity: usize },
}

/// Neighbour-list entries held per point of capacity: a rope cloud needs ~5, a volumetric cloud
/// at one point per cell up to 125 (refused rather than grown on the hot path).
const NBR_PER_POINT: usize = 32;

#[derive(Debug, Clone, Copy)]
struct Cell {
    key: u64,
    /// Range in `sorted` (points of this cell).
    start: u32,
    len: u32,
    /// Tight bounding box of the cell's points.
    lo: [f64; 3],
    hi: [f64; 3],
}

/// Tight bounding box of a cell's core points, and one of them (any: the union's quick test).
#[derive(Debug, Clone, Copy)]
struct CoreBox {
    lo: [f64; 3],
    hi: [f64; 3],
    rep: [f64; 3],
}

/// Reusable DBSCAN state sized for `capacity` points.
pub struct Dbscan {
    capacity: usize,
    // Per point (input order): the cell's index in insertion order.
    cell_of: Vec<u32>,
    // Per point (grouped by cell).
    sorted: Vec<u32>,
    sorted_xyz: Vec<[f64; 3]>,
    sorted_core: Vec<bool>,
    // Cells in insertion order, then sorted.
    ins_key: Vec<u64>,
    ins_count: Vec<u32>,
    ins_slot: Vec<u32>,
    order: Vec<u32>,
    cursor: Vec<u32>,
    cells: Vec<Cell>,
    core_box: Vec<CoreBox>,
    /// Per cell, its number of core points.
    core_count: Vec<u32>,
    parent: Vec<u32>,
    /// Cell pairs whose core boxes straddle eps, decided after the other unions.
    pending: Vec<(u32, u32)>,
    cell_label: Vec<i32>,
    /// Per cell in insertion order: its cluster when all its points are core, else `MIXED`.
    ins_label: Vec<i32>,
    // Open-addressing hash: key → cell index (sorted order once `run` returns).
    table_key: Vec<u64>,
    table_val: Vec<u32>,
    table_bits: u32,
    /// Per cell, its neighbour cells (±2 in x, y, z; itself first, then ascending).
    nbr: Vec<u32>,
    nbr_start: Vec<u32>,
    /// Per cell, where the neighbours after it (in grid order) start in `nbr`.
    nbr_fwd: Vec<u32>,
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

#[inline(always)]
fn pack(x: i64, y: i64, z: i64) -> u64 {
    ((x as u64) << 42) | ((y as u64) << 21) | z as u64
}

#[inline(always)]
fn unpack(key: u64) -> [i64; 3] {
    [(key >> 42) as i64, ((key >> 21) & 0x1F_FFFF) as i64, (key & 0x1F_FFFF) as i64]
}

/// Biased cell coordinate of a coordinate already divided by the side (|x| ≤ COORD_LIMIT):
/// the biased value is positive, so truncation is floor (no libm call: baseline x86-64 has no
/// SSE4.1 `roundsd`).
#[inline(always)]
fn cell_coord(x: f64) -> i64 {
    (x + BIAS as f64) as i64
}

#[inline(always)]
fn hash(key: u64, bits: u32) -> usize {
    (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> (64 - bits)) as usize
}

const MIN_TABLE_BITS: u32 = 12;

impl Dbscan {
    /// Sized for `capacity` points (at most that many cells). The hash table grows as a run
    /// needs it, kept at load ≤ 1/8 up to 2^20 slots (12 MiB) and never above 1/2: at least
    /// two slots per point.
    pub fn new(capacity: usize) -> Dbscan {
        let cap = capacity.max(1);
        let table = (2 * cap)
            .next_power_of_two()
            .max((16 * cap).next_power_of_two().min(1 << 20))
            .max(1 << MIN_TABLE_BITS);
        Dbscan {
            capacity,
            cell_of: vec![0; capacity],
            sorted: vec![0; capacity],
            sorted_xyz: vec![[0.0; 3]; capacity],
            sorted_core: vec![false; capacity],
            ins_key: Vec::with_capacity(capacity),
            ins_count: Vec::with_capacity(capacity),
            ins_slot: Vec::with_capacity(capacity),
            order: Vec::with_capacity(capacity),
            cursor: Vec::with_capacity(capacity),
            cells: Vec::with_capacity(capacity),
            core_box: Vec::with_capacity(capacity),
            core_count: Vec::with_capacity(capacity),
            parent: Vec::with_capacity(capacity),
            pending: Vec::with_capacity(capacity.max(64)),
            cell_label: Vec::with_capacity(capacity),
            ins_label: Vec::with_capacity(capacity),
            table_key: vec![EMPTY; table],
            table_val: vec![0; table],
            table_bits: MIN_TABLE_BITS,
            nbr: Vec::with_capacity(capacity.max(1) * NBR_PER_POINT),
            nbr_start: Vec::with_capacity(capacity + 1),
            nbr_fwd: Vec::with_capacity(capacity),
            inv_side: 0.0,
            side: 0.0,
            n_last: 0,
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Test aid: room for only `pairs` deferred cell pairs (the rest are decided at once).
    #[cfg(test)]
    fn limit_pending(&mut self, pairs: usize) {
        self.pending = Vec::with_capacity(pairs);
    }

    /// Cell index of `key` (inserting it with a zero count if new).
    #[inline(never)]
    fn lookup_or_insert(&mut self, key: u64) -> u32 {
        let mask = (1usize << self.table_bits) - 1;
        let mut s = hash(key, self.table_bits);
        loop {
            let k = self.table_key[s];
            if k == key {
                return self.table_val[s];
            }
            if k == EMPTY {
                break;
            }
            s = (s + 1) & mask;
        }
        let id = self.ins_key.len() as u32;
        self.table_key[s] = key;
        self.table_val[s] = id;
        self.ins_key.push(key);
        self.ins_count.push(0);
        self.ins_slot.push(s as u32);
        // Keep the load under 1/8: double and re-insert every cell (cells are few).
        if 8 * self.ins_key.len() > (1 << self.table_bits) && (2usize << self.table_bits) <= self.table_key.len() {
            self.table_key[..1 << self.table_bits].fill(EMPTY);
            self.table_bits += 1;
            let mask = (1usize << self.table_bits) - 1;
            for (c, &k) in self.ins_key.iter().enumerate() {
                let mut s = hash(k, self.table_bits);
                while self.table_key[s] != EMPTY {
                    s = (s + 1) & mask;
                }
                self.table_key[s] = k;
                self.table_val[s] = c as u32;
                self.ins_slot[c] = s as u32;
            }
        }
        id
    }

    /// Cell index (sorted order) of `key`, after a run.
    #[inline]
    fn lookup(&self, key: u64) -> Option<usize> {
        let mask = (1usize << self.table_bits) - 1;
        let mut s = hash(key, self.table_bits);
        loop {
            let k = self.table_key[s];
            if k == key {
                return Some(self.table_val[s] as usize);
            }
            if k == EMPTY {
                return None;
            }
            s = (s + 1) & mask;
        }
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
        // Forget the previous run (its grid stayed queryable until now).
        self.table_key[..1 << self.table_bits].fill(EMPTY);
        self.table_bits = MIN_TABLE_BITS;
        self.ins_key.clear();
        self.ins_count.clear();
        self.ins_slot.clear();
        self.cells.clear();
        self.n_last = 0;
        let eps2 = eps * eps;
        // Box shortcuts only decide clear cases; anything within rounding distance of eps is
        // tested point by point.
        let (eps2_lo, eps2_hi) = (eps2 * (1.0 - 1e-9), eps2 * (1.0 + 1e-9));
        // Slightly under eps/√3 so rounding never makes a cell's diagonal exceed eps.
        let side = eps / 3f64.sqrt() * (1.0 - 1e-9);
        let inv = 1.0 / side;
        self.inv_side = inv;
        self.side = side;

        // Pass 1: finiteness, cell of each point, counts. The table is kept sparse (load ≤ 1/8)
        // so that the first slot probed almost always holds the key: one predictable branch per
        // point even when the input is shuffled.
        for (i, p) in points.iter().enumerate() {
            let v = [p[0] as f64 * inv, p[1] as f64 * inv, p[2] as f64 * inv];
            // One test catches NaN, ±inf and out of range (NaN fails every comparison).
            if !(v[0].abs() <= COORD_LIMIT && v[1].abs() <= COORD_LIMIT && v[2].abs() <= COORD_LIMIT) {
                return Err(if p.iter().all(|x| x.is_finite()) {
                    DbscanError::OutOfRange { index: i }
                } else {
                    DbscanError::NonFinite { index: i }
                });
            }
            let key = pack(cell_coord(v[0]), cell_coord(v[1]), cell_coord(v[2]));
            let s = hash(key, self.table_bits);
            let id = if self.table_key[s] == key { self.table_val[s] } else { self.lookup_or_insert(key) };
            self.cell_of[i] = id;
            self.ins_count[id as usize] += 1;
        }
        if n == 0 {
            return Ok(DbscanSummary { clusters: 0, core: 0, noise: 0 });
        }

        // Cells in (x, y, z) order: canonical, and what the neighbour scan below needs.
        let ncells = self.ins_key.len();
        self.order.clear();
        self.order.extend(0..ncells as u32);
        let keys = &self.ins_key;
        self.order.sort_unstable_by_key(|&c| keys[c as usize]);
        // Per cell in insertion order (as `cell_of`): its next slot in grid order.
        self.cursor.clear();
        self.cursor.resize(ncells, 0);
        let mut acc = 0u32;
        for (new, &old) in self.order.iter().enumerate() {
            let old = old as usize;
            self.table_val[self.ins_slot[old] as usize] = new as u32;
            let len = self.ins_count[old];
            self.cells.push(Cell {
                key: self.ins_key[old],
                start: acc,
                len,
                lo: [f64::INFINITY; 3],
                hi: [f64::NEG_INFINITY; 3],
            });
            self.cursor[old] = acc;
            acc += len;
        }
        // Pass 2: points grouped by cell, in f64.
        for i in 0..n {
            let c = self.cell_of[i] as usize;
            let slot = self.cursor[c] as usize;
            self.cursor[c] += 1;
            self.sorted[slot] = i as u32;
        }
        // Gathered (random reads overlap; random 24-byte writes would not).
        for (q, &i) in self.sorted_xyz[..n].iter_mut().zip(&self.sorted[..n]) {
            let p = points[i as usize];
            *q = [p[0] as f64, p[1] as f64, p[2] as f64];
        }
        for cell in self.cells.iter_mut() {
            let (mut lo, mut hi) = (cell.lo, cell.hi);
            for q in &self.sorted_xyz[cell.start as usize..(cell.start + cell.len) as usize] {
                // Plain compares (finite input): no NaN handling in the inner loop.
                for k in 0..3 {
                    lo[k] = if q[k] < lo[k] { q[k] } else { lo[k] };
                    hi[k] = if q[k] > hi[k] { q[k] } else { hi[k] };
                }
            }
            cell.lo = lo;
            cell.hi = hi;
        }

        self.build_neighbours()?;

        // Core points (and the tight box of each cell's core points). Per cell first: neighbour
        // cells wholly within eps of the whole cell count for every point at once, those wholly
        // out of reach are dropped; only the rest ("straddling") are tested per point.
        self.core_box.clear();
        self.core_count.clear();
        let mut straddle = [0u32; 128];
        for ci in 0..ncells {
            let cell = self.cells[ci];
            let range = cell.start as usize..(cell.start + cell.len) as usize;
            let (s, e) = (self.nbr_start[ci] as usize + 1, self.nbr_start[ci + 1] as usize);
            let mut n_straddle = 0;
            // Upper bound on any point's count: base plus every straddling cell.
            let mut reach = 0usize;
            // Own cell: all within eps of each other when its box's diagonal is (the cube's is
            // under eps; the box is the proof, whatever rounding placed the points).
            let own_whole = box_box_d2(&cell.lo, &cell.hi, &cell.lo, &cell.hi).1 <= eps2_lo;
            let mut base = if own_whole { cell.len as usize } else { 0 };
            if !own_whole {
                straddle[0] = ci as u32;
                n_straddle = 1;
                reach = cell.len as usize;
            }
            if base < min_samples {
                // Outwards from the cell's own place in its (grid-ordered) list: the cells next
                // to it there share its x column, so the nearest come first and an all-core
                // cell usually reaches min_samples after a few box tests. The order changes no
                // decision (counts are sums).
                let f = self.nbr_fwd[ci] as usize;
                let (mut back, mut fwd, mut take_fwd) = (f, f, true);
                while back > s || fwd < e {
                    let t = if (take_fwd && fwd < e) || back == s {
                        fwd += 1;
                        fwd - 1
                    } else {
                        back -= 1;
                        back
                    };
                    take_fwd = !take_fwd;
                    let nc = self.nbr[t];
                    let other = &self.cells[nc as usize];
                    let (dmin, dmax) = box_box_d2(&cell.lo, &cell.hi, &other.lo, &other.hi);
                    if dmin > eps2_hi {
                        continue;
                    }
                    if dmax <= eps2_lo {
                        base += other.len as usize;
                        // Enough for every point: the straddling cells are not needed.
                        if base >= min_samples {
                            break;
                        }
                    } else {
                        straddle[n_straddle] = nc;
                        n_straddle += 1;
                        reach += other.len as usize;
                    }
                }
            }
            if base >= min_samples {
                self.sorted_core[range].fill(true);
                self.core_count.push(cell.len);
                self.core_box.push(CoreBox { lo: cell.lo, hi: cell.hi, rep: self.sorted_xyz[cell.start as usize] });
                continue;
            }
            let mut core_count = 0;
            let mut bx = CoreBox { lo: [f64::INFINITY; 3], hi: [f64::NEG_INFINITY; 3], rep: [0.0; 3] };
            if base + reach < min_samples {
                // Sparse: no point of this cell can reach min_samples.
                self.sorted_core[range].fill(false);
                self.core_count.push(0);
                self.core_box.push(bx);
                continue;
            }
            for j in range {
                let p = self.sorted_xyz[j];
                let mut count = base;
                let mut left = reach;
                for &nc in &straddle[..n_straddle] {
                    let other = &self.cells[nc as usize];
                    left -= other.len as usize;
                    let (dmin, dmax) = box_d2(&p, &other.lo, &other.hi);
                    if dmin <= eps2_hi {
                        if dmax <= eps2_lo {
                            count += other.len as usize;
                        } else {
                            for q in &self.sorted_xyz[other.start as usize..(other.start + other.len) as usize] {
                                count += (dist2(&p, q) <= eps2) as usize;
                            }
                        }
                    }
                    // Decided either way: enough, or too few left to get there.
                    if count >= min_samples || count + left < min_samples {
                        break;
                    }
                }
                let is_core = count >= min_samples;
                self.sorted_core[j] = is_core;
                if is_core {
                    if core_count == 0 {
                        bx.rep = p;
                    }
                    core_count += 1;
                    for k in 0..3 {
                        bx.lo[k] = bx.lo[k].min(p[k]);
                        bx.hi[k] = bx.hi[k].max(p[k]);
                    }
                }
            }
            self.core_count.push(core_count);
            self.core_box.push(bx);
        }

        // Union cells that hold core points within eps of each other: each pair once, from the
        // lower cell (its list's forward part).
        self.parent.clear();
        self.parent.extend(0..ncells as u32);
        self.pending.clear();
        for ci in 0..ncells {
            if self.core_count[ci] == 0 {
                continue;
            }
            // Root of ci's set, refreshed only after a union.
            let mut ra = find(&mut self.parent, ci as u32);
            let (s, e) = (self.nbr_fwd[ci] as usize, self.nbr_start[ci + 1] as usize);
            for t in s..e {
                let nc = self.nbr[t] as usize;
                if self.core_count[nc] == 0 {
                    continue;
                }
                // Most entries are already in ci's set, usually one hop away: a parent load
                // decides them; the rest are pointed straight at the root once found.
                if self.parent[nc] == ra {
                    continue;
                }
                let rb = find(&mut self.parent, nc as u32);
                if ra == rb {
                    self.parent[nc] = ra;
                    continue;
                }
                let touch = match self.boxes_touch(ci, nc, eps2) {
                    Some(t) => t,
                    // Boxes straddling eps need point tests, but by the end most such pairs are
                    // joined through other cells: decided after the box-decided unions.
                    None if self.pending.len() < self.pending.capacity() => {
                        self.pending.push((ci as u32, nc as u32));
                        false
                    }
                    None => self.cells_touch(ci, nc, eps2),
                };
                if touch {
                    let (lo_r, hi_r) = if ra < rb { (ra, rb) } else { (rb, ra) };
                    self.parent[hi_r as usize] = lo_r;
                    ra = lo_r;
                }
            }
        }
        // Components do not depend on the order of unions.
        for k in 0..self.pending.len() {
            let (a, b) = self.pending[k];
            let (ra, rb) = (find(&mut self.parent, a), find(&mut self.parent, b));
            if ra != rb && self.cells_touch(a as usize, b as usize, eps2) {
                let (lo_r, hi_r) = if ra < rb { (ra, rb) } else { (rb, ra) };
                self.parent[hi_r as usize] = lo_r;
            }
        }

        // Cluster ids by first core cell in grid order.
        self.cell_label.clear();
        self.cell_label.resize(ncells, NOISE);
        let mut clusters = 0i32;
        for ci in 0..ncells {
            if self.core_count[ci] == 0 {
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
        // Cells whose points are all core, in input order: sequential writes whatever the
        // cloud's order, the label read from a per-cell table (insertion order, as `cell_of`).
        self.ins_label.clear();
        self.ins_label.resize(ncells, MIXED);
        for (new, &old) in self.order.iter().enumerate() {
            if self.core_count[new] == self.cells[new].len {
                self.ins_label[old as usize] = self.cell_label[new];
            }
        }
        for (i, &c) in self.cell_of[..n].iter().enumerate() {
            let l = self.ins_label[c as usize];
            if l != MIXED {
                labels[i] = l;
                core[i] = true;
                n_core += 1;
            }
        }
        for ci in 0..ncells {
            let cell = self.cells[ci];
            let range = cell.start as usize..(cell.start + cell.len) as usize;
            if self.core_count[ci] == cell.len {
                continue;
            }
            for j in range {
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
                let (s, e) = (self.nbr_start[ci] as usize, self.nbr_start[ci + 1] as usize);
                for t in s..e {
                    let nc = self.nbr[t] as usize;
                    let other = self.cells[nc];
                    if self.core_count[nc] == 0 {
                        continue;
                    }
                    let b = self.core_box[nc];
                    if box_d2(&p, &b.lo, &b.hi).0 > eps2_hi.min(best.0) {
                        continue;
                    }
                    for k in other.start as usize..(other.start + other.len) as usize {
                        if !self.sorted_core[k] {
                            continue;
                        }
                        let d = dist2(&p, &self.sorted_xyz[k]);
                        if d <= eps2 && d < best.0 {
                            best = (d, self.cell_label[nc]);
                        }
                    }
                }
                labels[i] = best.1;
                if best.1 == NOISE {
                    n_noise += 1;
                }
            }
        }

        self.n_last = n;
        Ok(DbscanSummary { clusters: clusters as usize, core: n_core, noise: n_noise })
    }

    /// Neighbour lists (cells within ±2 in x, y, z; itself first), one merge pass. Cells are
    /// sorted by (x, y, z), so for each dx the five columns (x+dx, y−2..y+2) are one contiguous
    /// run of the sorted cells, and its start only moves forward as the cell does: five cursors,
    /// and a branch-free |dz| ≤ 2 filter over each run.
    fn build_neighbours(&mut self) -> Result<(), DbscanError> {
        let ncells = self.cells.len();
        self.nbr.clear();
        self.nbr_start.clear();
        self.nbr_fwd.clear();
        // The sorted keys, contiguous (the first pass's insertion-order keys are not needed).
        for (k, c) in self.ins_key.iter_mut().zip(&self.cells) {
            *k = c.key;
        }
        let keys = &self.ins_key[..ncells];
        let mut cur = [0usize; 5];
        // At most 125 cells in a 5×5×5 block.
        let mut list = [0u32; 128];
        for ci in 0..ncells {
            self.nbr_start.push(self.nbr.len() as u32);
            let me = unpack(keys[ci]);
            list[0] = ci as u32;
            let mut len = 1usize;
            for (d, c) in cur.iter_mut().enumerate() {
                let dx = d as i64 - 2;
                let lo_key = pack(me[0] + dx, me[1] - 2, 0);
                let hi_key = pack(me[0] + dx, me[1] + 2, 0x1F_FFFF);
                while *c < ncells && keys[*c] < lo_key {
                    *c += 1;
                }
                let mut t = *c;
                while t < ncells && keys[t] <= hi_key {
                    let dz = (keys[t] & 0x1F_FFFF) as i64 - me[2];
                    // Always written, kept only when taken (no branch on the filter).
                    list[len] = t as u32;
                    len += ((dz.abs() <= 2) & (t != ci)) as usize;
                    t += 1;
                }
            }
            // After itself the list ascends (runs in dx order, each ascending).
            let fwd = list[1..len].partition_point(|&t| (t as usize) < ci) + 1;
            self.nbr_fwd.push(self.nbr.len() as u32 + fwd as u32);
            if self.nbr.len() + len > self.nbr.capacity() {
                return Err(DbscanError::TooDense { capacity: self.nbr.capacity() });
            }
            self.nbr.extend_from_slice(&list[..len]);
        }
        self.nbr_start.push(self.nbr.len() as u32);
        Ok(())
    }

    /// Input indices of the last run's points in grid order: cells in (x, y, z) order, which is
    /// the same for any permutation of the input (the order inside a cell is not).
    pub fn grid_order(&self) -> &[u32] {
        &self.sorted[..self.n_last]
    }

    /// Cells of the last run in grid order, as ranges of [`grid_order`](Self::grid_order), with
    /// their (biased, non-negative) integer cell coordinates.
    pub fn cell_ranges(&self) -> impl Iterator<Item = (core::ops::Range<usize>, [i32; 3])> + '_ {
        self.cells.iter().map(|c| {
            let k = unpack(c.key);
            (c.start as usize..(c.start + c.len) as usize, [k[0] as i32, k[1] as i32, k[2] as i32])
        })
    }

    /// Biased cell coordinates of `q` (as the run computes them), or None when out of range.
    fn cell_coords(&self, q: &[f64; 3]) -> Option<[i64; 3]> {
        let v = [q[0] * self.inv_side, q[1] * self.inv_side, q[2] * self.inv_side];
        if !v.iter().all(|x| x.abs() <= COORD_LIMIT) {
            return None;
        }
        Some(v.map(cell_coord))
    }

    /// Calls `f(cell)` for the cells whose biased coordinates lie in `[lo, hi]` (inclusive) and
    /// satisfy `keep`.
    fn visit_box(&self, lo: [i64; 3], hi: [i64; 3], keep: impl Fn(i64, i64, i64) -> bool, mut f: impl FnMut(&Cell)) {
        let (lim_lo, lim_hi) = (1, 2 * BIAS - 2);
        for x in lo[0].max(lim_lo)..=hi[0].min(lim_hi) {
            for y in lo[1].max(lim_lo)..=hi[1].min(lim_hi) {
                for z in lo[2].max(lim_lo)..=hi[2].min(lim_hi) {
                    if !keep(x, y, z) {
                        continue;
                    }
                    if let Some(c) = self.lookup(pack(x, y, z)) {
                        f(&self.cells[c]);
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
        let c = self.cell_coords(q)?;
        let mut best: Option<(u32, f64)> = None;
        for ring in 0..=max_rings {
            let lo = [c[0] - ring, c[1] - ring, c[2] - ring];
            let hi = [c[0] + ring, c[1] + ring, c[2] + ring];
            let shell = |x: i64, y: i64, z: i64| (x - c[0]).abs().max((y - c[1]).abs()).max((z - c[2]).abs()) == ring;
            self.visit_box(lo, hi, shell, |cell| {
                if let Some(b) = best {
                    if box_d2(q, &cell.lo, &cell.hi).0 >= b.1 {
                        return;
                    }
                }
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
            // Points beyond this ring are at least ring·side away from q (less the slack).
            if let Some(b) = best {
                let reach = (ring as f64 - CELL_SLACK).max(0.0) * self.side;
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
        let Some(cc) = self.cell_coords(c) else { return };
        let reach = (r * self.inv_side + CELL_SLACK).ceil() as i64;
        let r2 = r * r;
        let lo = [cc[0] - reach, cc[1] - reach, cc[2] - reach];
        let hi = [cc[0] + reach, cc[1] + reach, cc[2] + reach];
        self.visit_box(lo, hi, |_, _, _| true, |cell| {
            if box_d2(c, &cell.lo, &cell.hi).0 >= r2 {
                return;
            }
            for j in cell.start as usize..(cell.start + cell.len) as usize {
                let p = &self.sorted_xyz[j];
                if dist2(c, p) < r2 {
                    f(self.sorted[j], p);
                }
            }
        });
    }

    /// Whether the core boxes of cells `a` and `b` (both holding core points) decide if some
    /// core point of one is within eps of one of the other's: None when they straddle eps.
    #[inline(always)]
    fn boxes_touch(&self, a: usize, b: usize, eps2: f64) -> Option<bool> {
        let (ba, bb) = (&self.core_box[a], &self.core_box[b]);
        let (dmin, dmax) = box_box_d2(&ba.lo, &ba.hi, &bb.lo, &bb.hi);
        if dmin > eps2 * (1.0 + 1e-9) {
            Some(false)
        } else if dmax <= eps2 * (1.0 - 1e-9) || dist2(&ba.rep, &bb.rep) <= eps2 {
            // Every pair of core points is within eps (and both cells hold some), or one is.
            Some(true)
        } else {
            None
        }
    }

    /// Whether some core point of cell `a` is within eps of some core point of cell `b`, for
    /// core boxes that straddle eps ([`Dbscan::boxes_touch`] gave None): point by point.
    fn cells_touch(&self, a: usize, b: usize, eps2: f64) -> bool {
        let bb = self.core_box[b];
        let (ca, cb) = (self.cells[a], self.cells[b]);
        let (a_all, b_all) = (self.core_count[a] == ca.len, self.core_count[b] == cb.len);
        for i in ca.start as usize..(ca.start + ca.len) as usize {
            if !a_all && !self.sorted_core[i] {
                continue;
            }
            let p = &self.sorted_xyz[i];
            // Points of `a` out of reach of all of `b`'s core points need no pair tests.
            let (pmin, pmax) = box_d2(p, &bb.lo, &bb.hi);
            if pmin > eps2 * (1.0 + 1e-9) {
                continue;
            }
            if pmax <= eps2 * (1.0 - 1e-9) {
                return true;
            }
            for j in cb.start as usize..(cb.start + cb.len) as usize {
                if (b_all || self.sorted_core[j]) && dist2(p, &self.sorted_xyz[j]) <= eps2 {
                    return true;
                }
            }
        }
        false
    }
}

/// max for finite operands: one `maxsd` (`f64::max`'s NaN rule costs a compare and a blend
/// per call in these box tests, the DBSCAN's hottest lines).
#[inline(always)]
fn fmax(a: f64, b: f64) -> f64 {
    if a > b {
        a
    } else {
        b
    }
}

/// (min, max) squared distance between points of box a and box b.
#[inline(always)]
fn box_box_d2(alo: &[f64; 3], ahi: &[f64; 3], blo: &[f64; 3], bhi: &[f64; 3]) -> (f64, f64) {
    let (mut dmin, mut dmax) = (0.0, 0.0);
    for k in 0..3 {
        let gap = fmax(fmax(blo[k] - ahi[k], alo[k] - bhi[k]), 0.0);
        dmin += gap * gap;
        let far = fmax((bhi[k] - alo[k]).abs(), (ahi[k] - blo[k]).abs());
        dmax += far * far;
    }
    (dmin, dmax)
}

/// (min, max) squared distance from `p` to the box [lo, hi].
#[inline(always)]
fn box_d2(p: &[f64; 3], lo: &[f64; 3], hi: &[f64; 3]) -> (f64, f64) {
    let (mut dmin, mut dmax) = (0.0, 0.0);
    for k in 0..3 {
        let out = fmax(fmax(lo[k] - p[k], p[k] - hi[k]), 0.0);
        dmin += out * out;
        let far = fmax((p[k] - lo[k]).abs(), (hi[k] - p[k]).abs());
        dmax += far * far;
    }
    (dmin, dmax)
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
        let mut db = Dbscan::new(4000);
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

    /// Uniform clouds at about the core density: many small clusters with border points
    /// between them, in cells that mix core and border points (where a union shortcut through
    /// a border point would wrongly join two clusters).
    #[test]
    fn clouds_at_the_core_density_match_brute_force() {
        let mut db = Dbscan::new(4000);
        let eps = 0.01;
        let mut multi = 0;
        for seed in 0..200u64 {
            let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
            let mut r = || {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 33) as f32) / (1u64 << 31) as f32
            };
            let side = 0.09 + 0.04 * r();
            let pts: Vec<[f32; 3]> = (0..400).map(|_| [r() * side, r() * side, r() * side * 0.3]).collect();
            let ms = 4 + (seed % 4) as usize;
            let mut labels = vec![0; pts.len()];
            let mut core = vec![false; pts.len()];
            db.run(&pts, eps, ms, &mut labels, &mut core).unwrap();
            let (rc, rl) = reference(&pts, eps, ms);
            assert_eq!(core, rc, "core mismatch seed {seed}");
            assert!(same_partition(&labels, &rl), "partition mismatch seed {seed}");
            multi += usize::from(rl.iter().max() > Some(&1));
        }
        // The case is exercised: most clouds split into several clusters.
        assert!(multi >= 50, "only {multi} clouds had three or more clusters");
    }

    /// Straddling pairs decided at once (the deferral list full) or late give one partition.
    #[test]
    fn deferred_and_immediate_straddling_pairs_give_the_same_clusters() {
        for seed in 0..40u64 {
            let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
            let mut r = || {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 33) as f32) / (1u64 << 31) as f32
            };
            let pts: Vec<[f32; 3]> = (0..500).map(|_| [r() * 0.1, r() * 0.1, r() * 0.03]).collect();
            let (rc, rl) = reference(&pts, 0.01, 5);
            for limit in [0, 3, 1000] {
                let mut db = Dbscan::new(1000);
                db.limit_pending(limit);
                let (mut l, mut c) = (vec![0; pts.len()], vec![false; pts.len()]);
                db.run(&pts, 0.01, 5, &mut l, &mut c).unwrap();
                assert_eq!(c, rc, "core mismatch seed {seed} limit {limit}");
                assert!(same_partition(&l, &rl), "partition mismatch seed {seed} limit {limit}");
                if limit == 3 {
                    // The list filled: both paths ran in this cloud.
                    assert_eq!(db.pending.len(), 3, "seed {seed}: fewer than 3 straddling pairs");
                }
            }
        }
    }

    #[test]
    fn edge_cases() {
        let mut db = Dbscan::new(100);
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
        // A wide extent costs nothing (only occupied cells exist)...
        let wide = [[0.0f32; 3], [1000.0, -1000.0, 0.0], [1000.0, -1000.0, 0.001]];
        let s = db.run(&wide, 0.01, 2, &mut l, &mut c).unwrap();
        assert_eq!((s.clusters, s.core, s.noise), (1, 2, 1));
        // ... but coordinates beyond the grid's range at this eps are refused, not wrapped.
        let far = [[0.0f32; 3], [1.0e5, 0.0, 0.0]];
        assert_eq!(db.run(&far, 0.01, 2, &mut l, &mut c), Err(DbscanError::OutOfRange { index: 1 }));
    }

    #[test]
    fn every_point_in_its_own_cell_grows_the_table_and_stays_exact() {
        // 70 000 points 2 eps apart on a lattice: as many cells as points (the table doubles
        // from 4096 slots to 2^20), all noise; then a pair within eps among them is found.
        let n = 70_000;
        let mut pts: Vec<[f32; 3]> = (0..n).map(|i| [(i % 50) as f32 * 0.02, ((i / 50) % 50) as f32 * 0.02, (i / 2500) as f32 * 0.02]).collect();
        let mut db = Dbscan::new(n);
        let (mut l, mut c) = (vec![0; n], vec![false; n]);
        let s = db.run(&pts, 0.01, 2, &mut l, &mut c).unwrap();
        assert_eq!((s.clusters, s.core, s.noise), (0, 0, n));
        assert_eq!(db.cell_ranges().count(), n);
        pts[1] = [0.005, 0.0, 0.0]; // now within eps of point 0
        let s = db.run(&pts, 0.01, 2, &mut l, &mut c).unwrap();
        assert_eq!((s.clusters, s.core, s.noise), (1, 2, n - 2));
        assert_eq!(l[0], l[1]);
        // Queries after the run see the new grid (and a small run after a large one).
        assert_eq!(db.nearest(&[0.02, 0.02, 0.0], |_| true, 4).map(|h| h.0), Some(51));
        let small = [[1.0f32, 1.0, 1.0], [1.001, 1.0, 1.0]];
        let s = db.run(&small, 0.01, 2, &mut l, &mut c).unwrap();
        assert_eq!((s.clusters, s.core), (1, 2));
        let mut seen = Vec::new();
        db.for_each_within(&[1.0, 1.0, 1.0], 0.005, |i, _| seen.push(i));
        seen.sort();
        assert_eq!(seen, vec![0, 1]);
    }

    #[test]
    fn a_volumetric_cloud_too_dense_for_the_lists_is_refused_not_grown() {
        // One point per cell in a solid 30³ block: 125 neighbours per cell, over the budget.
        let side = 0.01 / 3f32.sqrt();
        let pts: Vec<[f32; 3]> = (0..27_000)
            .map(|i| [(i % 30) as f32 * side + side / 2.0, ((i / 30) % 30) as f32 * side + side / 2.0, (i / 900) as f32 * side + side / 2.0])
            .collect();
        let mut db = Dbscan::new(pts.len());
        let (mut l, mut c) = (vec![0; pts.len()], vec![false; pts.len()]);
        assert!(matches!(db.run(&pts, 0.01, 3, &mut l, &mut c), Err(DbscanError::TooDense { .. })));
        // The instance is still usable for the next (ordinary) cloud.
        let s = db.run(&[[0.0f32; 3], [0.001, 0.0, 0.0]], 0.01, 2, &mut l, &mut c).unwrap();
        assert_eq!((s.clusters, s.core), (1, 2));
    }

    #[test]
    fn tall_columns_sort_correctly() {
        // A vertical line of points: one (x, y) column spanning hundreds of cells in z.
        let pts: Vec<[f32; 3]> = (0..600).map(|i| [0.0, 0.0, ((i * 7919) % 600) as f32 * 0.002]).collect();
        let mut db = Dbscan::new(1000);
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
        let mut db = Dbscan::new(10);
        let (mut l, mut c) = (vec![0; 3], vec![false; 3]);
        db.run(&pts, 0.25, 2, &mut l, &mut c).unwrap();
        assert_eq!(c, vec![true, true, true]);
        assert_eq!(l[0], l[1]);
    }
}

