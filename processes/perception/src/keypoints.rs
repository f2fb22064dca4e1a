//! Rope cloud → disordered keypoint set with grasp axes (paper section IV).
//!
//! DBSCAN splits the cloud into clusters; clusters smaller than `min_cluster_points` are dropped;
//! the N_k keypoints are shared out over the kept clusters in proportion to their size (at least
//! one each, largest remainder, never more than a cluster's points); K-means (k-means++, seeded)
//! per cluster gives the centroids. The union is the keypoint set — no order along the rope is
//! computed or implied. For every keypoint, the nearest cloud point p_c, its neighbourhood of
//! radius r, and the SVD of the centred neighbourhood give the grasp axis v1 (principal
//! direction) and σ2/σ1 as confidence; gripper yaw puts the jaws across the rope.

use crate::dbscan::{Dbscan, DbscanError, DbscanSummary, NOISE};
use crate::kmeans::{Group, KMeans};
use nalgebra::{Matrix3, SymmetricEigen};
use shared_types::KEYPOINT_CAPACITY;
use thiserror::Error;

/// Lloyd iterations a k-means++ restart gets on the coarse coreset before restarts are compared.
pub const RESTART_ITER: usize = 8;
/// Restarts that go on to full convergence on the fine coreset.
pub const FINALISTS: usize = 3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClusterParams {
    pub eps_m: f64,
    pub min_samples: usize,
    pub min_cluster_points: usize,
    pub n_keypoints: usize,
    pub kmeans_seed: u64,
    /// K-means runs from different k-means++ seeds per cluster; the lowest inertia wins.
    pub kmeans_n_init: usize,
    pub kmeans_max_iter: usize,
    pub svd_radius_m: f64,
}

impl ClusterParams {
    pub fn from_config(c: &rt_config::PerceptionConfig) -> ClusterParams {
        ClusterParams {
            eps_m: c.dbscan_eps_m,
            min_samples: c.dbscan_min_samples,
            min_cluster_points: c.min_cluster_points,
            n_keypoints: c.n_keypoints,
            kmeans_seed: c.kmeans_seed,
            kmeans_n_init: c.kmeans_n_init,
            kmeans_max_iter: c.kmeans_max_iter,
            svd_radius_m: c.svd_radius_m,
        }
    }

    /// The point counts (`min_samples`, `min_cluster_points`) are configured per full-resolution
    /// pixel, i.e. as densities; a cloud decimated by `pixel_stride` holds 1/stride² of the
    /// points, so they are scaled down with it (rounded up) and a cluster means the same amount
    /// of rope at any stride.
    pub fn decimated(self, pixel_stride: usize) -> ClusterParams {
        let s = crate::segment::effective_stride(pixel_stride);
        let a = s * s;
        ClusterParams {
            min_samples: self.min_samples.div_ceil(a).max(1),
            min_cluster_points: self.min_cluster_points.div_ceil(a).max(1),
            ..self
        }
    }
}

/// The defaults of `[perception]` (one place for them: rt_config), at full resolution: what a
/// cloud given as is (`hitch cluster`, the shared clouds) is clustered with. Perception itself
/// uses them [`decimated`](ClusterParams::decimated) by its `pixel_stride`.
impl Default for ClusterParams {
    fn default() -> Self {
        ClusterParams::from_config(&rt_config::PerceptionConfig::default())
    }
}

#[derive(Debug, Error, PartialEq)]
pub enum KeypointError {
    #[error("empty cloud")]
    Empty,
    #[error("{0} points, fewer than the {1} keypoints asked for")]
    TooFewPoints(usize, usize),
    #[error("every point is noise or in a cluster below min_cluster_points")]
    AllNoise,
    #[error(transparent)]
    Dbscan(#[from] DbscanError),
    #[error("n_keypoints must be 1..={KEYPOINT_CAPACITY}")]
    BadKeypointCount,
}

/// The keypoint set of one cloud (f64, same frame as the input cloud).
#[derive(Debug, Clone)]
pub struct Keypoints {
    pub count: usize,
    pub position: [[f64; 3]; KEYPOINT_CAPACITY],
    /// DBSCAN cluster of each keypoint.
    pub cluster: [i32; KEYPOINT_CAPACITY],
    /// Unit principal axis of the local neighbourhood (sign: largest component positive).
    pub axis: [[f64; 3]; KEYPOINT_CAPACITY],
    /// Singular values σ1 ≥ σ2 ≥ σ3 of the centred neighbourhood.
    pub singular: [[f64; 3]; KEYPOINT_CAPACITY],
    /// Points in the SVD neighbourhood.
    pub neighbourhood: [u32; KEYPOINT_CAPACITY],
}

impl Default for Keypoints {
    fn default() -> Self {
        Keypoints {
            count: 0,
            position: [[0.0; 3]; KEYPOINT_CAPACITY],
            cluster: [NOISE; KEYPOINT_CAPACITY],
            axis: [[0.0; 3]; KEYPOINT_CAPACITY],
            singular: [[0.0; 3]; KEYPOINT_CAPACITY],
            neighbourhood: [0; KEYPOINT_CAPACITY],
        }
    }
}

impl Keypoints {
    /// σ2/σ1 (0 = a clean line, 1 = no preferred direction).
    pub fn singular_ratio(&self, i: usize) -> f64 {
        let s = self.singular[i];
        if s[0] > 0.0 {
            s[1] / s[0]
        } else {
            1.0
        }
    }
}

/// How well keypoints cover a cloud: Σ over the points of the squared distance to the nearest
/// keypoint (the k-means inertia of the cloud about them, whatever their clusters), and the
/// largest such distance, m. A diagnostic (benchmarks, tests), not on the hot path.
pub fn cover(cloud: &[[f32; 3]], keypoints: &[[f32; 3]]) -> (f64, f64) {
    let (mut inertia, mut far2) = (0.0f64, 0.0f64);
    for p in cloud {
        let d2 = keypoints
            .iter()
            .map(|q| (0..3).map(|k| (p[k] as f64 - q[k] as f64).powi(2)).sum::<f64>())
            .fold(f64::INFINITY, f64::min);
        inertia += d2;
        far2 = far2.max(d2);
    }
    (inertia, far2.sqrt())
}

/// Gripper yaw about +z that closes the jaws across a rope running along `axis` (x-y plane of
/// the frame the axis is in), wrapped to [−π/2, π/2].
pub fn grasp_yaw(axis: &[f64; 3]) -> f64 {
    let along = axis[1].atan2(axis[0]);
    wrap_half_pi(along + core::f64::consts::FRAC_PI_2)
}

pub fn wrap_half_pi(a: f64) -> f64 {
    use core::f64::consts::PI;
    let mut a = a % PI;
    if a > PI / 2.0 {
        a -= PI;
    } else if a < -PI / 2.0 {
        a += PI;
    }
    a
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClusterSummary {
    pub dbscan: DbscanSummary,
    pub kept_clusters: usize,
    pub kmeans_iterations: usize,
}

/// Per-stage timings of one run, ns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StageTimes {
    pub dbscan_ns: u64,
    pub kmeans_ns: u64,
    pub svd_ns: u64,
}

/// Reusable clustering state for clouds of up to `capacity` points.
pub struct RopeClusterer {
    dbscan: Dbscan,
    kmeans: KMeans,
    labels: Vec<i32>,
    core: Vec<bool>,
    sizes: Vec<u32>,
    order: Vec<(u32, i32)>,
    cluster_pts: Vec<[f64; 3]>,
    cluster_starts: Vec<(i32, u32, u32)>,
    /// Per cluster point, its DBSCAN cell (grid order), and the per-cell groups they form.
    cluster_cell: Vec<u32>,
    groups: Vec<Group>,
    slot_of: Vec<i32>,
    cell_acc: Vec<(i32, [f64; 3], f64, u64)>,
    coreset: Vec<[f64; 3]>,
    coreset_w: Vec<f64>,
    coreset_key: Vec<u64>,
    coarse: Vec<[f64; 3]>,
    coarse_w: Vec<f64>,
    scratch_idx: Vec<u32>,
    centers: [[f64; 3]; KEYPOINT_CAPACITY],
    trial: [[f64; 3]; KEYPOINT_CAPACITY],
    times: StageTimes,
}

impl RopeClusterer {
    pub fn new(capacity: usize) -> RopeClusterer {
        RopeClusterer {
            dbscan: Dbscan::new(capacity),
            kmeans: KMeans::new(capacity, KEYPOINT_CAPACITY),
            labels: vec![NOISE; capacity],
            core: vec![false; capacity],
            sizes: Vec::with_capacity(capacity),
            order: Vec::with_capacity(capacity),
            cluster_pts: Vec::with_capacity(capacity),
            cluster_starts: Vec::with_capacity(capacity),
            cluster_cell: Vec::with_capacity(capacity),
            groups: Vec::with_capacity(capacity),
            slot_of: Vec::with_capacity(capacity),
            cell_acc: Vec::with_capacity(capacity),
            coreset: Vec::with_capacity(capacity),
            coreset_w: Vec::with_capacity(capacity),
            coreset_key: Vec::with_capacity(capacity),
            coarse: Vec::with_capacity(capacity),
            coarse_w: Vec::with_capacity(capacity),
            scratch_idx: Vec::with_capacity(capacity),
            centers: [[0.0; 3]; KEYPOINT_CAPACITY],
            trial: [[0.0; 3]; KEYPOINT_CAPACITY],
            times: StageTimes::default(),
        }
    }

    pub fn capacity(&self) -> usize {
        self.dbscan.capacity()
    }

    /// DBSCAN labels of the last run (input order).
    pub fn labels(&self, n: usize) -> &[i32] {
        &self.labels[..n]
    }

    pub fn core(&self, n: usize) -> &[bool] {
        &self.core[..n]
    }

    pub fn times(&self) -> StageTimes {
        self.times
    }

    /// K_m per kept cluster: ≥ 1 each, ≤ its size, Σ = n_k, each further keypoint going to the
    /// cluster furthest below its exact proportional share n_k·size/total.
    pub fn allocate(sizes: &[u32], n_k: usize, out: &mut [usize]) {
        let m = sizes.len();
        let total: u64 = sizes.iter().map(|&s| s as u64).sum();
        let mut given = 0;
        for j in 0..m {
            out[j] = 1;
            given += 1;
        }
        // Largest remainder on what is left, repeated while caps bite.
        while given < n_k {
            let rest = n_k - given;
            let mut best = (f64::NEG_INFINITY, usize::MAX);
            let mut any = false;
            for j in 0..m {
                if out[j] as u32 >= sizes[j] {
                    continue;
                }
                any = true;
                // Deficit of cluster j against its exact proportional share.
                let share = n_k as f64 * sizes[j] as f64 / total as f64;
                let deficit = share - out[j] as f64;
                if deficit > best.0 {
                    best = (deficit, j);
                }
            }
            if !any || rest == 0 {
                break;
            }
            out[best.1] += 1;
            given += 1;
        }
    }

    /// Clusters `cloud` and fills `out`. Errors say why there is no keypoint set.
    pub fn run(&mut self, cloud: &[[f32; 3]], p: &ClusterParams, out: &mut Keypoints) -> Result<ClusterSummary, KeypointError> {
        let n = cloud.len();
        out.count = 0;
        if p.n_keypoints == 0 || p.n_keypoints > KEYPOINT_CAPACITY {
            return Err(KeypointError::BadKeypointCount);
        }
        if n == 0 {
            return Err(KeypointError::Empty);
        }
        if n < p.n_keypoints {
            return Err(KeypointError::TooFewPoints(n, p.n_keypoints));
        }
        if n > self.capacity() {
            return Err(DbscanError::OverCapacity { n, capacity: self.capacity() }.into());
        }
        let t0 = rt_config::clock::monotonic_ns();
        let summary = self.dbscan.run(cloud, p.eps_m, p.min_samples, &mut self.labels[..n], &mut self.core[..n])?;
        let t1 = rt_config::clock::monotonic_ns();

        // Cluster sizes; keep the big ones, largest first (ties: lower id = earlier in grid order).
        self.sizes.clear();
        self.sizes.resize(summary.clusters, 0);
        for &l in &self.labels[..n] {
            if l != NOISE {
                self.sizes[l as usize] += 1;
            }
        }
        self.order.clear();
        for (id, &s) in self.sizes.iter().enumerate() {
            if s as usize >= p.min_cluster_points.max(1) {
                self.order.push((s, id as i32));
            }
        }
        self.order.sort_unstable_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
        self.order.truncate(p.n_keypoints);
        if self.order.is_empty() {
            return Err(KeypointError::AllNoise);
        }
        let kept = self.order.len();
        let mut kept_sizes = [0u32; KEYPOINT_CAPACITY];
        for (j, &(s, _)) in self.order.iter().enumerate() {
            kept_sizes[j] = s;
        }
        let mut k_of = [0usize; KEYPOINT_CAPACITY];
        Self::allocate(&kept_sizes[..kept], p.n_keypoints, &mut k_of);
        let total_k: usize = k_of[..kept].iter().sum();
        if total_k < p.n_keypoints {
            return Err(KeypointError::TooFewPoints(kept_sizes[..kept].iter().sum::<u32>() as usize, p.n_keypoints));
        }

        // Slot (position in `order`) of each kept DBSCAN cluster.
        self.slot_of.clear();
        self.slot_of.resize(summary.clusters, -1);
        for (j, &(_, id)) in self.order.iter().enumerate() {
            self.slot_of[id as usize] = j as i32;
        }
        // One pass over the grid: the points of each kept cluster (contiguous per slot) and a
        // coreset of per-cell centroids weighted by their point counts. Cells are in canonical
        // grid order, so seeding from the coreset does not depend on the input order.
        let mut counts = [0u32; KEYPOINT_CAPACITY + 1];
        let mut ccounts = [0u32; KEYPOINT_CAPACITY + 1];
        self.cell_acc.clear();
        {
            let grid = self.dbscan.grid_order();
            for (range, key) in self.dbscan.cell_ranges() {
                // Key of the 2×2×2 block of cells this cell belongs to (the coarse coreset).
                let coarse = ((key[0] as u64 >> 1) << 42) | ((key[1] as u64 >> 1) << 21) | (key[2] as u64 >> 1);
                let mut acc: [(i32, [f64; 3], f64, u64); 4] = [(-1, [0.0; 3], 0.0, 0); 4];
                let mut m = 0usize;
                for j in range {
                    let i = grid[j] as usize;
                    let l = self.labels[i];
                    if l == NOISE {
                        continue;
                    }
                    let slot = self.slot_of[l as usize];
                    if slot < 0 {
                        continue;
                    }
                    counts[slot as usize] += 1;
                    let q = cloud[i];
                    let q = [q[0] as f64, q[1] as f64, q[2] as f64];
                    let e = match acc[..m].iter().position(|e| e.0 == slot) {
                        Some(e) => e,
                        None => {
                            if m == acc.len() {
                                // More clusters in one cell than expected: flush and go on.
                                self.cell_acc.extend_from_slice(&acc[..m]);
                                m = 0;
                            }
                            acc[m] = (slot, [0.0; 3], 0.0, coarse);
                            m += 1;
                            m - 1
                        }
                    };
                    acc[e].1[0] += q[0];
                    acc[e].1[1] += q[1];
                    acc[e].1[2] += q[2];
                    acc[e].2 += 1.0;
                }
                self.cell_acc.extend_from_slice(&acc[..m]);
            }
        }
        for e in &self.cell_acc {
            ccounts[e.0 as usize] += 1;
        }
        // Prefix sums → contiguous ranges per slot.
        let mut start = [0u32; KEYPOINT_CAPACITY + 1];
        let mut cstart = [0u32; KEYPOINT_CAPACITY + 1];
        for j in 0..kept {
            start[j + 1] = start[j] + counts[j];
            cstart[j + 1] = cstart[j] + ccounts[j];
        }
        let total = start[kept] as usize;
        let ctotal = cstart[kept] as usize;
        self.cluster_pts.clear();
        self.cluster_pts.resize(total, [0.0; 3]);
        self.coreset.clear();
        self.coreset.resize(ctotal, [0.0; 3]);
        self.coreset_w.clear();
        self.coreset_w.resize(ctotal, 0.0);
        self.coreset_key.clear();
        self.coreset_key.resize(ctotal, 0);
        self.cluster_cell.clear();
        self.cluster_cell.resize(total, 0);
        let mut fill = start;
        {
            let grid = self.dbscan.grid_order();
            for (cell, (range, _)) in self.dbscan.cell_ranges().enumerate() {
                for &i in &grid[range] {
                    let l = self.labels[i as usize];
                    if l == NOISE {
                        continue;
                    }
                    let slot = self.slot_of[l as usize];
                    if slot < 0 {
                        continue;
                    }
                    let q = cloud[i as usize];
                    let at = fill[slot as usize] as usize;
                    self.cluster_pts[at] = [q[0] as f64, q[1] as f64, q[2] as f64];
                    self.cluster_cell[at] = cell as u32;
                    fill[slot as usize] += 1;
                }
            }
        }
        // Groups for the final Lloyd on the points: each cell's points of a cluster (contiguous).
        self.groups.clear();
        let mut gstart = [0u32; KEYPOINT_CAPACITY + 1];
        for j in 0..kept {
            gstart[j] = self.groups.len() as u32;
            let (s0, s1) = (start[j] as usize, start[j + 1] as usize);
            let mut t = s0;
            while t < s1 {
                let c = self.cluster_cell[t];
                let mut e = t + 1;
                while e < s1 && self.cluster_cell[e] == c {
                    e += 1;
                }
                self.groups.push(Group::of(&self.cluster_pts[s0..s1], t - s0, e - t));
                t = e;
            }
        }
        gstart[kept] = self.groups.len() as u32;
        let mut cfill = cstart;
        for e in &self.cell_acc {
            let at = cfill[e.0 as usize] as usize;
            self.coreset[at] = [e.1[0] / e.2, e.1[1] / e.2, e.1[2] / e.2];
            self.coreset_w[at] = e.2;
            self.coreset_key[at] = e.3;
            cfill[e.0 as usize] += 1;
        }
        self.cluster_starts.clear();
        for (j, &(_, id)) in self.order.iter().enumerate() {
            self.cluster_starts.push((id, start[j], counts[j]));
        }

        // K-means per cluster: best of n_init k-means++ runs on the coreset, then Lloyd on the
        // cluster's points from there (over-relaxed, ending on plain steps: `kmeans::OVER_RELAX`).
        let mut iterations = 0;
        let mut kp = 0;
        for j in 0..kept {
            let (id, s0, len) = self.cluster_starts[j];
            let pts = &self.cluster_pts[s0 as usize..(s0 + len) as usize];
            let cs = &self.coreset[cstart[j] as usize..cstart[j + 1] as usize];
            let cw = &self.coreset_w[cstart[j] as usize..cstart[j + 1] as usize];
            let k = k_of[j];
            // Coarse coreset: the fine one merged over 2×2×2 blocks of cells (weighted means).
            self.scratch_idx.clear();
            self.scratch_idx.extend(cstart[j]..cstart[j + 1]);
            let keys = &self.coreset_key;
            self.scratch_idx.sort_unstable_by_key(|&i| (keys[i as usize], i));
            self.coarse.clear();
            self.coarse_w.clear();
            let mut t = 0;
            while t < self.scratch_idx.len() {
                let key = keys[self.scratch_idx[t] as usize];
                let (mut sum, mut wsum) = ([0.0f64; 3], 0.0);
                while t < self.scratch_idx.len() && keys[self.scratch_idx[t] as usize] == key {
                    let i = self.scratch_idx[t] as usize;
                    let (c, w) = (self.coreset[i], self.coreset_w[i]);
                    sum = [sum[0] + w * c[0], sum[1] + w * c[1], sum[2] + w * c[2]];
                    wsum += w;
                    t += 1;
                }
                self.coarse.push([sum[0] / wsum, sum[1] / wsum, sum[2] / wsum]);
                self.coarse_w.push(wsum);
            }
            let (rs, rw): (&[[f64; 3]], &[f64]) =
                if self.coarse.len() >= k { (&self.coarse, &self.coarse_w) } else { (cs, cw) };
            // The FINALISTS best restarts (by coarse inertia) are each run to convergence on the
            // fine coreset; the best of those is polished on the points.
            let mut finalists = [(f64::INFINITY, [[0.0f64; 3]; KEYPOINT_CAPACITY]); FINALISTS];
            for init in 0..p.kmeans_n_init.max(1) {
                let seed = p.kmeans_seed ^ ((j * 1009 + init) as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
                let r = if cs.len() >= k {
                    self.kmeans.run_weighted(rs, rw, k, seed, RESTART_ITER.min(p.kmeans_max_iter), &mut self.trial[..k])
                } else {
                    self.kmeans.run(pts, k, seed, p.kmeans_max_iter, &mut self.trial[..k])
                };
                iterations += r.iterations;
                // Insert into the sorted finalist list (ties keep the earlier restart).
                if r.inertia < finalists[FINALISTS - 1].0 {
                    let mut at = FINALISTS - 1;
                    while at > 0 && r.inertia < finalists[at - 1].0 {
                        finalists[at] = finalists[at - 1];
                        at -= 1;
                    }
                    finalists[at].0 = r.inertia;
                    finalists[at].1[..k].copy_from_slice(&self.trial[..k]);
                }
            }
            let mut best = f64::INFINITY;
            for f in finalists.iter().filter(|f| f.0.is_finite()) {
                self.trial[..k].copy_from_slice(&f.1[..k]);
                let inertia = if cs.len() >= k {
                    let r = self.kmeans.refine_weighted(cs, cw, k, p.kmeans_max_iter, &mut self.trial[..k]);
                    iterations += r.iterations;
                    r.inertia
                } else {
                    f.0
                };
                if inertia < best {
                    best = inertia;
                    self.centers[..k].copy_from_slice(&self.trial[..k]);
                }
            }
            let groups = &self.groups[gstart[j] as usize..gstart[j + 1] as usize];
            let r = self.kmeans.refine_grouped(pts, groups, k, p.kmeans_max_iter, &mut self.centers[..k]);
            iterations += r.iterations;
            for c in 0..k {
                out.position[kp] = self.centers[c];
                out.cluster[kp] = id;
                kp += 1;
            }
        }
        out.count = kp;
        let t2 = rt_config::clock::monotonic_ns();

        // Grasp axes: nearest point of the keypoint's cluster, its r-neighbourhood (same
        // cluster), SVD — all through the DBSCAN grid.
        for i in 0..out.count {
            let id = out.cluster[i];
            let labels = &self.labels;
            let q = out.position[i];
            let pc = match self.dbscan.nearest(&q, |idx| labels[idx as usize] == id, 8) {
                Some((idx, _)) => {
                    let c = cloud[idx as usize];
                    [c[0] as f64, c[1] as f64, c[2] as f64]
                }
                None => {
                    // Farther than 8 cells from its own cluster (cannot happen for a centroid
                    // of that cluster's points, but never guess): search the cluster itself.
                    let (_, s0, len) = self.cluster_starts.iter().copied().find(|c| c.0 == id).unwrap_or((0, 0, 0));
                    nearest_brute(&self.cluster_pts[s0 as usize..(s0 + len) as usize], &q)
                }
            };
            let (axis, sing, m) = self.local_axis_grid(&pc, id, p.svd_radius_m);
            out.axis[i] = axis;
            out.singular[i] = sing;
            out.neighbourhood[i] = m;
        }
        let t3 = rt_config::clock::monotonic_ns();
        self.times = StageTimes { dbscan_ns: t1 - t0, kmeans_ns: t2 - t1, svd_ns: t3 - t2 };
        Ok(ClusterSummary { dbscan: summary, kept_clusters: kept, kmeans_iterations: iterations })
    }
}

impl RopeClusterer {
    /// SVD of the points of cluster `id` within r of `pc`.
    fn local_axis_grid(&self, pc: &[f64; 3], id: i32, r: f64) -> ([f64; 3], [f64; 3], u32) {
        let labels = &self.labels;
        neighbourhood_axis(|f: &mut dyn FnMut(&[f64; 3])| {
            self.dbscan.for_each_within(pc, r, |idx, p| {
                if labels[idx as usize] == id {
                    f(p)
                }
            })
        })
    }
}

/// SVD of a neighbourhood that `visit` enumerates (called twice: mean, then scatter of the
/// centred points, as numpy would compute it): (v1, [σ1, σ2, σ3], size).
fn neighbourhood_axis(visit: impl Fn(&mut dyn FnMut(&[f64; 3]))) -> ([f64; 3], [f64; 3], u32) {
    let (mut sum, mut m) = ([0.0f64; 3], 0u32);
    visit(&mut |p| {
        sum[0] += p[0];
        sum[1] += p[1];
        sum[2] += p[2];
        m += 1;
    });
    if m < 2 {
        return ([1.0, 0.0, 0.0], [0.0; 3], m);
    }
    let mean = [sum[0] / m as f64, sum[1] / m as f64, sum[2] / m as f64];
    let mut c = [[0.0f64; 3]; 3];
    visit(&mut |p| {
        let x = [p[0] - mean[0], p[1] - mean[1], p[2] - mean[2]];
        for a in 0..3 {
            for b in a..3 {
                c[a][b] += x[a] * x[b];
            }
        }
    });
    let (axis, sing) = principal_axis(&c);
    (axis, sing, m)
}

fn nearest_brute(pts: &[[f64; 3]], q: &[f64; 3]) -> [f64; 3] {
    let mut best = (f64::INFINITY, [0.0; 3]);
    for p in pts {
        let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2);
        if d < best.0 {
            best = (d, *p);
        }
    }
    best.1
}

/// v1 and singular values from the upper triangle of XᵀX of a centred neighbourhood.
fn principal_axis(c: &[[f64; 3]; 3]) -> ([f64; 3], [f64; 3]) {
    let mat = Matrix3::new(c[0][0], c[0][1], c[0][2], c[0][1], c[1][1], c[1][2], c[0][2], c[1][2], c[2][2]);
    let eig = SymmetricEigen::new(mat);
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| eig.eigenvalues[b].partial_cmp(&eig.eigenvalues[a]).unwrap_or(core::cmp::Ordering::Equal));
    let v = eig.eigenvectors.column(idx[0]);
    let mut axis = [v[0], v[1], v[2]];
    let norm = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    if norm > 0.0 {
        axis = [axis[0] / norm, axis[1] / norm, axis[2] / norm];
    }
    // Canonical sign: the largest-magnitude component positive.
    let big = (0..3)
        .max_by(|&a, &b| axis[a].abs().partial_cmp(&axis[b].abs()).unwrap_or(core::cmp::Ordering::Equal))
        .unwrap_or(0);
    if axis[big] < 0.0 {
        axis = [-axis[0], -axis[1], -axis[2]];
    }
    let s = |k: usize| eig.eigenvalues[idx[k]].max(0.0).sqrt();
    (axis, [s(0), s(1), s(2)])
}

/// SVD of the neighbourhood (radius √r2) of the point of `pts` nearest to `q`:
/// (v1, [σ1, σ2, σ3], neighbourhood size). Computed as the eigen-decomposition of XᵀX in f64.
pub fn local_axis(pts: &[[f64; 3]], q: &[f64; 3], r2: f64) -> ([f64; 3], [f64; 3], u32) {
    if pts.is_empty() {
        return ([1.0, 0.0, 0.0], [0.0; 3], 0);
    }
    let pc = nearest_brute(pts, q);
    let d2 = |a: &[f64; 3], b: &[f64; 3]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2);
    neighbourhood_axis(|f: &mut dyn FnMut(&[f64; 3])| {
        for p in pts {
            if d2(p, &pc) < r2 {
                f(p)
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rope(n: usize) -> Vec<[f32; 3]> {
        // Two separate arcs of a 10 mm rope.
        let mut v = Vec::with_capacity(n);
        let mut s = 12345u64;
        let mut r = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        for i in 0..n {
            let t = i as f32 / n as f32;
            let (x, y) = if i % 3 == 0 { (0.5 + 0.3 * t, 0.2 * (t * 6.0).sin()) } else { (0.2 * (t * 3.0).cos(), -0.3 + 0.4 * t) };
            v.push([x + 0.01 * r(), y + 0.01 * r(), 0.005 + 0.01 * r()]);
        }
        v
    }

    #[test]
    fn allocation_is_proportional_at_least_one_and_capped() {
        let mut k = [0usize; 8];
        RopeClusterer::allocate(&[900, 90, 10], 20, &mut k);
        // Exact shares are 18, 1.8, 0.2: everyone gets one, the rest goes to the largest deficit.
        assert_eq!(&k[..3], &[18, 1, 1]);
        assert_eq!(k[..3].iter().sum::<usize>(), 20);
        RopeClusterer::allocate(&[5, 5, 100], 20, &mut k);
        assert_eq!(k[..3].iter().sum::<usize>(), 20);
        assert!(k[0] >= 1 && k[1] >= 1 && k[0] <= 5);
        RopeClusterer::allocate(&[2, 3], 20, &mut k);
        assert_eq!(&k[..2], &[2, 3], "never more centres than points");
        RopeClusterer::allocate(&[50, 50], 20, &mut k);
        assert_eq!(&k[..2], &[10, 10]);
    }

    #[test]
    fn shuffled_cloud_gives_the_same_keypoint_set() {
        let cloud = rope(6000);
        let mut shuffled = cloud.clone();
        let mut s = 99u64;
        for i in (1..shuffled.len()).rev() {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
            shuffled.swap(i, (s >> 33) as usize % (i + 1));
        }
        let p = ClusterParams::default();
        let mut c = RopeClusterer::new(10_000);
        let (mut a, mut b) = (Keypoints::default(), Keypoints::default());
        c.run(&cloud, &p, &mut a).unwrap();
        c.run(&shuffled, &p, &mut b).unwrap();
        assert_eq!(a.count, 20);
        assert_eq!(b.count, 20);
        let key = |k: &Keypoints| {
            let mut v: Vec<[f64; 3]> = k.position[..k.count].to_vec();
            v.sort_by(|x, y| x.partial_cmp(y).unwrap());
            v
        };
        for (x, y) in key(&a).iter().zip(key(&b).iter()) {
            for d in 0..3 {
                assert!((x[d] - y[d]).abs() < 1e-9, "{x:?} vs {y:?}");
            }
        }
    }

    #[test]
    fn shuffled_native_fixture_cloud_gives_the_same_keypoint_set() {
        // A real-looking cloud with flying pixels, colour bleed, table blobs and speckle.
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/clouds/rope_native640.npy");
        let a = hitch_npy::read::<f32>(&path).unwrap();
        let cloud: Vec<[f32; 3]> = a.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        let mut rev = cloud.clone();
        rev.reverse();
        let mut rot = cloud.clone();
        rot.rotate_left(cloud.len() / 3);
        let p = ClusterParams::default();
        let mut c = RopeClusterer::new(cloud.len());
        let mut sets = Vec::new();
        for input in [&cloud, &rev, &rot] {
            let mut k = Keypoints::default();
            c.run(input, &p, &mut k).unwrap();
            let mut v: Vec<[f64; 3]> = k.position[..k.count].to_vec();
            v.sort_by(|x, y| x.partial_cmp(y).unwrap());
            sets.push(v);
        }
        for s in &sets[1..] {
            assert_eq!(s.len(), 20);
            for (x, y) in sets[0].iter().zip(s) {
                assert!((0..3).all(|d| (x[d] - y[d]).abs() < 1e-9), "{x:?} vs {y:?}");
            }
        }
    }

    #[test]
    fn axis_follows_a_straight_rope_and_yaw_is_across_it() {
        // A rope along +x with some thickness.
        let pts: Vec<[f64; 3]> = (0..400)
            .map(|i| [i as f64 * 0.0005, ((i * 7) % 11) as f64 * 0.0008 - 0.004, ((i * 3) % 5) as f64 * 0.001])
            .collect();
        let (axis, s, m) = local_axis(&pts, &[0.1, 0.0, 0.0], 0.02 * 0.02);
        assert!(m > 50);
        assert!(axis[0] > 0.99, "{axis:?}");
        assert!(s[1] / s[0] < 0.3);
        let yaw = grasp_yaw(&axis);
        assert!((yaw.abs() - core::f64::consts::FRAC_PI_2).abs() < 0.1, "{yaw}");
        assert!((grasp_yaw(&[0.0, 1.0, 0.0])).abs() < 1e-12);
        assert!(wrap_half_pi(3.0).abs() <= core::f64::consts::FRAC_PI_2);
    }

    #[test]
    fn bad_clouds_are_errors_not_keypoints() {
        let p = ClusterParams::default();
        let mut c = RopeClusterer::new(1000);
        let mut k = Keypoints::default();
        assert_eq!(c.run(&[], &p, &mut k), Err(KeypointError::Empty));
        assert_eq!(c.run(&[[0.0; 3]; 5], &p, &mut k), Err(KeypointError::TooFewPoints(5, 20)));
        // Sparse noise only.
        let noise: Vec<[f32; 3]> = (0..100).map(|i| [i as f32 * 0.1, 0.0, 0.0]).collect();
        assert_eq!(c.run(&noise, &p, &mut k), Err(KeypointError::AllNoise));
        let mut nan = noise.clone();
        nan[3][1] = f32::NAN;
        assert!(matches!(c.run(&nan, &p, &mut k), Err(KeypointError::Dbscan(DbscanError::NonFinite { index: 3 }))));
        assert_eq!(k.count, 0);
        let big = vec![[0.0f32; 3]; 1001];
        assert!(matches!(c.run(&big, &p, &mut k), Err(KeypointError::Dbscan(DbscanError::OverCapacity { .. }))));
    }
}
