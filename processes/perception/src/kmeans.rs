//! K-means (Lloyd's algorithm with Hamerly's bounds) seeded by greedy k-means++, as
//! scikit-learn does it (2 + ⌊ln k⌋ candidates per step, the one lowering the potential most is
//! kept), with a seeded RNG. Run to convergence: until no point changes its centre or the total
//! squared centre shift is within scikit-learn's tol (or `max_iter`). The polish on the points
//! over-relaxes its steps ([`OVER_RELAX`]). No allocation after construction.
//!
//! Input order matters to seeding, so callers pass points in a canonical order (perception uses
//! the DBSCAN grid order, which does not depend on the input order).

pub use rt_config::rng::SplitMix64 as SplitMix;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KMeansResult {
    /// Sum of squared distances of points to their centre.
    pub inertia: f64,
    pub iterations: usize,
    pub converged: bool,
}

/// A run of points, contiguous in the point slice (one DBSCAN cell's points of one cluster), with
/// its mean, the largest distance of any of its points from the mean, and Σ‖p − mean‖².
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Group {
    pub start: u32,
    pub len: u32,
    pub mean: [f64; 3],
    pub radius: f64,
    pub scatter: f64,
}

impl Group {
    pub fn of(pts: &[[f64; 3]], start: usize, len: usize) -> Group {
        let g = &pts[start..start + len];
        let mut m = [0.0; 3];
        for p in g {
            add(&mut m, p, 1.0);
        }
        let m = m.map(|v| v / len as f64);
        let (mut r2, mut scatter) = (0.0f64, 0.0);
        for p in g {
            let d = d2(p, &m);
            r2 = r2.max(d);
            scatter += d;
        }
        Group { start: start as u32, len: len as u32, mean: m, radius: r2.sqrt(), scatter }
    }
}

pub struct KMeans {
    /// Over-relaxation of the polish on the points, `refine` and `refine_grouped` ([`OVER_RELAX`];
    /// 1 = plain Lloyd).
    pub over_relax: f64,
    capacity: usize,
    // Per group (refine_grouped): whole-group assignment and bounds, or split into points.
    g_assign: Vec<u32>,
    g_upper: Vec<f64>,
    g_lower: Vec<f64>,
    g_mixed: Vec<bool>,
    max_k: usize,
    assign: Vec<u32>,
    upper: Vec<f64>,
    lower: Vec<f64>,
    closest_d2: Vec<f64>,
    prefix: Vec<f64>,
    sums: Vec<[f64; 3]>,
    counts: Vec<f64>,
    ones: Vec<f64>,
    moved: Vec<f64>,
    half_sep: Vec<f64>,
    new_centers: Vec<[f64; 3]>,
}

#[inline(always)]
fn d2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let (x, y, z) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    x * x + y * y + z * z
}

impl KMeans {
    pub fn new(capacity: usize, max_k: usize) -> KMeans {
        assert!(max_k <= MAX_K, "k-means handles k ≤ {MAX_K}");
        KMeans {
            over_relax: OVER_RELAX,
            capacity,
            max_k,
            g_assign: vec![0; capacity],
            g_upper: vec![0.0; capacity],
            g_lower: vec![0.0; capacity],
            g_mixed: vec![false; capacity],
            assign: vec![0; capacity],
            upper: vec![0.0; capacity],
            lower: vec![0.0; capacity],
            closest_d2: vec![0.0; capacity],
            prefix: vec![0.0; capacity],
            sums: vec![[0.0; 3]; max_k],
            counts: vec![0.0; max_k],
            ones: vec![1.0; capacity],
            moved: vec![0.0; max_k],
            half_sep: vec![0.0; max_k],
            new_centers: vec![[0.0; 3]; max_k],
        }
    }

    /// Greedy k-means++ seeding into `centers[..k]`; point i counts `w[i]` times.
    fn seed(&mut self, pts: &[[f64; 3]], w: &[f64], k: usize, rng: &mut SplitMix, centers: &mut [[f64; 3]]) {
        let n = pts.len();
        let trials = 2 + (k as f64).ln().floor() as usize;
        let total_w: f64 = w[..n].iter().sum();
        let first = sample(&w[..n], total_w, rng.uniform());
        centers[0] = pts[first];
        for i in 0..n {
            self.closest_d2[i] = d2(&pts[i], &centers[0]);
        }
        for c in 1..k {
            let mut best_pot = f64::INFINITY;
            let mut best_idx = 0;
            // Prefix sums of w·D² once per step; every trial then samples by binary search.
            let mut acc = 0.0;
            for i in 0..n {
                acc += self.closest_d2[i] * w[i];
                self.prefix[i] = acc;
            }
            let potential_now = acc;
            for _ in 0..trials {
                // Sample a candidate with probability ∝ w·D²(x).
                let target = rng.uniform() * potential_now;
                let idx = self.prefix[..n].partition_point(|&v| v <= target).min(n - 1);
                let cand = pts[idx];
                // Potential with this candidate added (nothing stored: only the winner's
                // distances are folded in below). Four partial sums break the add dependency
                // chain (the loop is latency-bound).
                let mut pot = [0.0f64; 4];
                let chunks = n / 4 * 4;
                let mut i = 0;
                while i < chunks {
                    for l in 0..4 {
                        let d = d2(&pts[i + l], &cand);
                        let c = self.closest_d2[i + l];
                        pot[l] += (if d < c { d } else { c }) * w[i + l];
                    }
                    i += 4;
                }
                for t in chunks..n {
                    let d = d2(&pts[t], &cand);
                    let c = self.closest_d2[t];
                    pot[t % 4] += (if d < c { d } else { c }) * w[t];
                }
                let pot = (pot[0] + pot[1]) + (pot[2] + pot[3]);
                if pot < best_pot {
                    best_pot = pot;
                    best_idx = idx;
                }
            }
            centers[c] = pts[best_idx];
            let best = pts[best_idx];
            for (cd, p) in self.closest_d2[..n].iter_mut().zip(pts) {
                let d = d2(p, &best);
                if d < *cd {
                    *cd = d;
                }
            }
        }
    }

    /// Clusters `pts` (unit weights) into `k` centres written to `centers[..k]`.
    pub fn run(&mut self, pts: &[[f64; 3]], k: usize, seed: u64, max_iter: usize, centers: &mut [[f64; 3]]) -> KMeansResult {
        let n = pts.len();
        assert!(n <= self.capacity, "k-means sized too small");
        self.ones[..n].fill(1.0);
        let w = core::mem::take(&mut self.ones);
        let r = self.run_weighted(pts, &w[..n], k, seed, max_iter, centers);
        self.ones = w;
        r
    }

    /// k-means++ then Lloyd on weighted points (a coreset: point i stands for `w[i]` points).
    pub fn run_weighted(
        &mut self,
        pts: &[[f64; 3]],
        w: &[f64],
        k: usize,
        seed: u64,
        max_iter: usize,
        centers: &mut [[f64; 3]],
    ) -> KMeansResult {
        let n = pts.len();
        assert!(
            n <= self.capacity && k <= self.max_k && k <= MAX_K && k <= centers.len() && w.len() >= n,
            "k-means sized too small"
        );
        assert!(k >= 1 && n >= k, "need at least k points");
        let mut rng = SplitMix::new(seed);
        self.seed(pts, w, k, &mut rng, centers);
        self.lloyd(pts, w, k, max_iter, centers)
    }

    /// Lloyd's iterations (Hamerly's bounds, over-relaxed by `over_relax`) from the given centres
    /// on unit-weight points.
    pub fn refine(&mut self, pts: &[[f64; 3]], k: usize, max_iter: usize, centers: &mut [[f64; 3]]) -> KMeansResult {
        let n = pts.len();
        assert!(n <= self.capacity && k <= self.max_k && n >= k, "k-means sized too small");
        self.ones[..n].fill(1.0);
        let w = core::mem::take(&mut self.ones);
        let beta = self.over_relax;
        let r = self.lloyd_tol(pts, &w[..n], k, max_iter, centers, TOL, beta);
        self.ones = w;
        r
    }

    /// Lloyd's iterations from the given centres on unit-weight points, the same iterations as
    /// [`refine`](Self::refine) (Hamerly's bounds), but kept per group while a group's points
    /// provably share their nearest centre: from its mean and radius r, a group is within d₁ + r
    /// of its centre and at least d₂ − r from every other, so while upper < lower it moves whole
    /// and its bounds are one pair; a group that can no longer be proven whole is split into its
    /// points for good. `groups` cover `pts` (disjoint ranges).
    pub fn refine_grouped(
        &mut self,
        pts: &[[f64; 3]],
        groups: &[Group],
        k: usize,
        max_iter: usize,
        centers: &mut [[f64; 3]],
    ) -> KMeansResult {
        let n = pts.len();
        let ng = groups.len();
        assert!(n <= self.capacity && ng <= self.capacity && k <= self.max_k && n >= k, "k-means sized too small");
        self.ones[..n].fill(1.0);
        let tol = TOL * mean_variance(pts, &self.ones[..n]);
        // Group bounds, loosened for rounding.
        let bounds = |g: &Group, d1: f64, d2nd: f64| {
            let r = g.radius * (1.0 + 1e-9) + 1e-12;
            (d1 + r, d2nd - r)
        };
        self.sums[..k].fill([0.0; 3]);
        self.counts[..k].fill(0.0);
        for (gi, g) in groups.iter().enumerate() {
            let range = g.start as usize..(g.start + g.len) as usize;
            let (a, d1, d2nd) = nearest_two(&g.mean, &centers[..k]);
            let (u, l) = bounds(g, d1, d2nd);
            if u < l {
                self.g_mixed[gi] = false;
                self.g_assign[gi] = a as u32;
                self.g_upper[gi] = u;
                self.g_lower[gi] = l;
                self.assign[range].fill(a as u32);
                add(&mut self.sums[a], &g.mean, g.len as f64);
                self.counts[a] += g.len as f64;
            } else {
                self.g_mixed[gi] = true;
                for i in range {
                    let p = &pts[i];
                    let (a, u, l) = nearest_two(p, &centers[..k]);
                    self.assign[i] = a as u32;
                    self.upper[i] = u;
                    self.lower[i] = l;
                    add(&mut self.sums[a], p, 1.0);
                    self.counts[a] += 1.0;
                }
            }
        }

        let mut iterations = 0;
        let mut converged = false;
        let mut relax = Relaxation::new(self.over_relax);
        while iterations < max_iter {
            iterations += 1;
            if self.counts[..k].iter().any(|&c| c <= 0.0) {
                // An emptied centre (rare): back to per-point bounds everywhere, so that the
                // relocation can pick the worst-served point as the plain path does.
                for (gi, g) in groups.iter().enumerate() {
                    if !self.g_mixed[gi] {
                        self.g_mixed[gi] = true;
                        let range = g.start as usize..(g.start + g.len) as usize;
                        self.upper[range.clone()].fill(self.g_upper[gi]);
                        self.lower[range].fill(self.g_lower[gi]);
                    }
                }
            }
            let ones = core::mem::take(&mut self.ones);
            let mv = self.step_centres(pts, &ones[..n], k, centers, relax.beta);
            self.ones = ones;
            if relax.after_step(&mv, tol) {
                converged = true;
                break;
            }
            self.update_half_sep(k, centers);
            let mut changed = 0;
            for (gi, g) in groups.iter().enumerate() {
                let range = g.start as usize..(g.start + g.len) as usize;
                if !self.g_mixed[gi] {
                    let a = self.g_assign[gi] as usize;
                    self.g_upper[gi] += self.moved[a];
                    self.g_lower[gi] -= if a == mv.arg_max { mv.second_move } else { mv.max_move };
                    let bound = self.half_sep[a].max(self.g_lower[gi]);
                    if self.g_upper[gi] <= bound {
                        continue;
                    }
                    let (tight, _) = bounds(g, d2(&g.mean, &centers[a]).sqrt(), 0.0);
                    self.g_upper[gi] = tight;
                    if tight <= bound {
                        continue;
                    }
                    let (b, d1, d2nd) = nearest_two(&g.mean, &centers[..k]);
                    let (u, l) = bounds(g, d1, d2nd);
                    if u < l {
                        if b != a {
                            let sum = g.mean.map(|m| m * g.len as f64);
                            add(&mut self.sums[a], &sum, -1.0);
                            self.counts[a] -= g.len as f64;
                            add(&mut self.sums[b], &sum, 1.0);
                            self.counts[b] += g.len as f64;
                            self.assign[range].fill(b as u32);
                            self.g_assign[gi] = b as u32;
                            changed += g.len as usize;
                        }
                        self.g_upper[gi] = u;
                        self.g_lower[gi] = l;
                        continue;
                    }
                    // No longer provably whole: its points from here on.
                    self.g_mixed[gi] = true;
                    for i in range {
                        let p = pts[i];
                        let (b, u, l) = nearest_two(&p, &centers[..k]);
                        self.upper[i] = u;
                        self.lower[i] = l;
                        if b != a {
                            self.move_point(a, b, &p, 1.0);
                            self.assign[i] = b as u32;
                            changed += 1;
                        }
                    }
                    continue;
                }
                for i in range {
                    changed += self.hamerly_point(i, pts, 1.0, k, centers, &mv) as usize;
                }
            }
            if relax.after_reassign(changed, &mv) {
                converged = true;
                break;
            }
        }
        // Final centres: the means of the final assignment, summed afresh (no drift from the
        // incremental group moves); inertia per group where it is whole.
        self.sums[..k].fill([0.0; 3]);
        self.counts[..k].fill(0.0);
        for (i, p) in pts.iter().enumerate() {
            let a = self.assign[i] as usize;
            add(&mut self.sums[a], p, 1.0);
            self.counts[a] += 1.0;
        }
        for j in 0..k {
            if self.counts[j] > 0.0 {
                let (s, c) = (self.sums[j], self.counts[j]);
                centers[j] = [s[0] / c, s[1] / c, s[2] / c];
            }
        }
        let mut inertia = 0.0;
        for (gi, g) in groups.iter().enumerate() {
            if !self.g_mixed[gi] {
                inertia += g.scatter + g.len as f64 * d2(&g.mean, &centers[self.g_assign[gi] as usize]);
            } else {
                for i in g.start as usize..(g.start + g.len) as usize {
                    inertia += d2(&pts[i], &centers[self.assign[i] as usize]);
                }
            }
        }
        KMeansResult { inertia, iterations, converged }
    }

    /// Lloyd's iterations from the given centres on weighted points, until no point changes
    /// its centre (no shift tolerance: a coreset solution handed on to the points should be a
    /// true fixed point, so that the polish on the points has little left to do).
    pub fn refine_weighted(
        &mut self,
        pts: &[[f64; 3]],
        w: &[f64],
        k: usize,
        max_iter: usize,
        centers: &mut [[f64; 3]],
    ) -> KMeansResult {
        assert!(pts.len() <= self.capacity && k <= self.max_k && pts.len() >= k && w.len() >= pts.len());
        self.lloyd_tol(pts, w, k, max_iter, centers, 0.0, 1.0)
    }

    fn lloyd(&mut self, pts: &[[f64; 3]], w: &[f64], k: usize, max_iter: usize, centers: &mut [[f64; 3]]) -> KMeansResult {
        self.lloyd_tol(pts, w, k, max_iter, centers, TOL, 1.0)
    }

    /// Lloyd with Hamerly's bounds; stops when no point changes its centre or the total squared
    /// centre shift is ≤ `tol_rel` × the mean per-axis variance (scikit-learn's rule with its
    /// default tol = TOL). `beta` > 1 over-relaxes the steps ([`OVER_RELAX`]); the coreset stages
    /// run plain (1): on their few hundred weighted points over-relaxation took more
    /// iterations, not fewer (36 → 67 on the frame's cluster).
    fn lloyd_tol(&mut self, pts: &[[f64; 3]], w: &[f64], k: usize, max_iter: usize, centers: &mut [[f64; 3]], tol_rel: f64, beta: f64) -> KMeansResult {
        let n = pts.len();
        let tol = tol_rel * mean_variance(pts, &w[..n]);
        // Initial assignment: nearest and second-nearest centre.
        self.sums[..k].fill([0.0; 3]);
        self.counts[..k].fill(0.0);
        for (i, p) in pts.iter().enumerate() {
            let (a, u, l) = nearest_two(p, &centers[..k]);
            self.assign[i] = a as u32;
            self.upper[i] = u;
            self.lower[i] = l;
            add(&mut self.sums[a], p, w[i]);
            self.counts[a] += w[i];
        }
        let mut iterations = 0;
        let mut converged = false;
        let mut relax = Relaxation::new(beta);
        while iterations < max_iter {
            iterations += 1;
            let mv = self.step_centres(pts, w, k, centers, relax.beta);
            if relax.after_step(&mv, tol) {
                converged = true;
                break;
            }
            self.update_half_sep(k, centers);
            // Reassign with Hamerly's test.
            let mut changed = 0;
            for i in 0..n {
                changed += self.hamerly_point(i, pts, w[i], k, centers, &mv) as usize;
            }
            if relax.after_reassign(changed, &mv) {
                converged = true;
                break;
            }
        }
        // Final centres are the means of the final assignment.
        let mut inertia = 0.0;
        for j in 0..k {
            if self.counts[j] > 0.0 {
                let s = self.sums[j];
                let c = self.counts[j];
                centers[j] = [s[0] / c, s[1] / c, s[2] / c];
            }
        }
        for (i, p) in pts.iter().enumerate() {
            inertia += w[i] * d2(p, &centers[self.assign[i] as usize]);
        }
        KMeansResult { inertia, iterations, converged }
    }

    /// Moves the centres to their means (an emptied centre takes the worst-served point, by
    /// the per-point upper bounds) and records how far each moved.
    fn step_centres(&mut self, pts: &[[f64; 3]], w: &[f64], k: usize, centers: &mut [[f64; 3]], mut beta: f64) -> Moves {
        let n = pts.len();
        for j in 0..k {
            let c = self.counts[j];
            self.new_centers[j] = if c > 0.0 {
                let s = self.sums[j];
                [s[0] / c, s[1] / c, s[2] / c]
            } else {
                centers[j]
            };
        }
        for j in 0..k {
            if self.counts[j] <= 0.0 {
                let (far, _) = self.upper[..n]
                    .iter()
                    .enumerate()
                    .fold((0, -1.0), |b, (i, &u)| if u > b.1 { (i, u) } else { b });
                let p = pts[far];
                let old = self.assign[far] as usize;
                self.move_point(old, j, &p, w[far]);
                self.assign[far] = j as u32;
                self.new_centers[j] = p;
                self.upper[far] = 0.0;
                self.lower[far] = 0.0;
                // A relocation step is a plain one.
                beta = 1.0;
            }
        }
        let mut mv = Moves { shift2: 0.0, relaxed: beta != 1.0, max_move: 0.0, arg_max: 0, second_move: 0.0 };
        for j in 0..k {
            let m2 = d2(&centers[j], &self.new_centers[j]);
            // The plain Lloyd shift decides convergence; the centre goes `beta` times as far
            // (a relocated centre exactly to its point).
            mv.shift2 += m2;
            if beta != 1.0 {
                let (c, t) = (centers[j], self.new_centers[j]);
                self.new_centers[j] = [c[0] + beta * (t[0] - c[0]), c[1] + beta * (t[1] - c[1]), c[2] + beta * (t[2] - c[2])];
            }
            let m = d2(&centers[j], &self.new_centers[j]).sqrt();
            self.moved[j] = m;
            if m > mv.max_move {
                mv.second_move = mv.max_move;
                mv.max_move = m;
                mv.arg_max = j;
            } else if m > mv.second_move {
                mv.second_move = m;
            }
            centers[j] = self.new_centers[j];
        }
        mv
    }

    /// Half the distance from each centre to its nearest other centre.
    fn update_half_sep(&mut self, k: usize, centers: &[[f64; 3]]) {
        // Each pair once (squared minima first, one root per centre).
        let mut m = [f64::INFINITY; MAX_K];
        for j in 0..k {
            for jj in j + 1..k {
                let d = d2(&centers[j], &centers[jj]);
                m[j] = m[j].min(d);
                m[jj] = m[jj].min(d);
            }
        }
        for j in 0..k {
            self.half_sep[j] = if k > 1 { 0.5 * m[j].sqrt() } else { f64::INFINITY };
        }
    }

    /// Hamerly's step for point i: loosen its bounds by the centre moves, and reassign it only
    /// when they no longer prove its centre. Whether it changed centre.
    #[inline(always)]
    fn hamerly_point(&mut self, i: usize, pts: &[[f64; 3]], w: f64, k: usize, centers: &[[f64; 3]], mv: &Moves) -> bool {
        let a = self.assign[i] as usize;
        self.upper[i] += self.moved[a];
        self.lower[i] -= if a == mv.arg_max { mv.second_move } else { mv.max_move };
        let bound = self.half_sep[a].max(self.lower[i]);
        if self.upper[i] <= bound {
            return false;
        }
        let p = pts[i];
        self.upper[i] = d2(&p, &centers[a]).sqrt();
        if self.upper[i] <= bound {
            return false;
        }
        let (b, u, l) = nearest_two(&p, &centers[..k]);
        self.upper[i] = u;
        self.lower[i] = l;
        if b != a {
            self.move_point(a, b, &p, w);
            self.assign[i] = b as u32;
            return true;
        }
        false
    }

    fn move_point(&mut self, from: usize, to: usize, p: &[f64; 3], w: f64) {
        add(&mut self.sums[from], p, -w);
        self.counts[from] -= w;
        add(&mut self.sums[to], p, w);
        self.counts[to] += w;
    }

    /// Centre index of each point after the last run.
    pub fn assignment(&self, n: usize) -> &[u32] {
        &self.assign[..n]
    }
}

/// The over-relaxation schedule of a Lloyd run: relaxed steps while the plain shift shrinks, then
/// plain for good; a run only ends (converged) on a plain step.
struct Relaxation {
    beta: f64,
    prev_shift2: f64,
}

impl Relaxation {
    fn new(beta: f64) -> Relaxation {
        Relaxation { beta, prev_shift2: f64::INFINITY }
    }

    /// After the centres moved: whether the run has converged (a plain step within `tol`).
    fn after_step(&mut self, mv: &Moves, tol: f64) -> bool {
        if mv.shift2 <= tol {
            if !mv.relaxed {
                return true;
            }
            // Within tolerance, but the centres overshot: end on a plain step.
            self.beta = 1.0;
        }
        // A shift that stops shrinking (growing, or level as in a 2-cycle; the margin keeps
        // rounding from deciding) ends the over-relaxation for good.
        if mv.shift2 >= self.prev_shift2 * (1.0 - 1e-9) {
            self.beta = 1.0;
        }
        self.prev_shift2 = mv.shift2;
        false
    }

    /// After reassigning: whether the run has converged (no point changed after a plain step).
    fn after_reassign(&mut self, changed: usize, mv: &Moves) -> bool {
        if changed > 0 {
            return false;
        }
        if mv.relaxed {
            // The centres overshot their means: one plain step lands them there.
            self.beta = 1.0;
            return false;
        }
        true
    }
}

/// How the centres moved in one Lloyd step (Hamerly's bound updates need the largest two).
#[derive(Debug, Clone, Copy)]
struct Moves {
    /// Σ of the plain steps' squared shifts (|mean − centre|²): what convergence is judged on.
    shift2: f64,
    /// The step was over-relaxed (a relocation step never is).
    relaxed: bool,
    max_move: f64,
    arg_max: usize,
    second_move: f64,
}

/// Relative tolerance of the centre-shift stopping rule (scikit-learn's default `tol`).
pub const TOL: f64 = 1e-4;
/// Over-relaxed Lloyd: each centre moves this many times its step to the mean. Lloyd creeps on
/// a rope (a chain of centres, each step passing a small shift on to the next); the fixed
/// points are the same (step zero), convergence is still judged on the plain step, and a step
/// whose shift does not shrink falls back to plain Lloyd for good (`Relaxation`).
pub const OVER_RELAX: f64 = 1.6;

/// Mean over x, y, z of the weighted variance.
fn mean_variance(pts: &[[f64; 3]], w: &[f64]) -> f64 {
    let tw: f64 = w.iter().sum();
    if tw <= 0.0 {
        return 0.0;
    }
    let mut mean = [0.0; 3];
    for (p, &wi) in pts.iter().zip(w) {
        add(&mut mean, p, wi);
    }
    let mean = mean.map(|m| m / tw);
    let mut var = 0.0;
    for (p, &wi) in pts.iter().zip(w) {
        var += wi * d2(p, &mean);
    }
    var / tw / 3.0
}

#[inline(always)]
fn add(s: &mut [f64; 3], p: &[f64; 3], w: f64) {
    s[0] += w * p[0];
    s[1] += w * p[1];
    s[2] += w * p[2];
}

/// Index drawn with probability ∝ w (u uniform in [0, 1)).
fn sample(w: &[f64], total: f64, u: f64) -> usize {
    let target = u * total;
    let mut acc = 0.0;
    for (i, &x) in w.iter().enumerate() {
        acc += x;
        if acc > target {
            return i;
        }
    }
    w.len().saturating_sub(1)
}

/// (index of nearest, distance to nearest, distance to second nearest).
#[inline]
fn nearest_two(p: &[f64; 3], centers: &[[f64; 3]]) -> (usize, f64, f64) {
    // Distances first (a branch-free loop the compiler vectorises), then the two smallest.
    let k = centers.len().min(MAX_K);
    let mut d = [f64::INFINITY; MAX_K];
    for j in 0..k {
        d[j] = d2(p, &centers[j]);
    }
    let (mut b1, mut d1, mut d2nd) = (0, f64::INFINITY, f64::INFINITY);
    for (j, &dj) in d[..k].iter().enumerate() {
        if dj < d1 {
            d2nd = d1;
            d1 = dj;
            b1 = j;
        } else if dj < d2nd {
            d2nd = dj;
        }
    }
    (b1, d1.sqrt(), d2nd.sqrt())
}

/// Largest k this module handles in one call (the keypoint capacity).
const MAX_K: usize = 32;

/// Lloyd's algorithm without bounds, same stopping rule and (for `beta` > 1) the same
/// over-relaxation schedule as `lloyd_tol`: the reference the fast paths are tested against.
/// An emptied centre stays where it is (the tests that compare exactly have none):
/// (inertia, iterations, assignment).
#[cfg(test)]
pub(crate) fn reference_lloyd(pts: &[[f64; 3]], c: &mut [[f64; 3]], max_iter: usize, beta0: f64) -> (f64, usize, Vec<usize>) {
    let k = c.len();
    let tol = TOL * mean_variance(pts, &vec![1.0; pts.len()]);
    let nearest = |c: &[[f64; 3]]| pts.iter().map(|p| nearest_two(p, c).0).collect::<Vec<_>>();
    // Means of an assignment; an empty centre keeps `c`'s.
    let means = |a: &[usize], c: &[[f64; 3]]| {
        let mut m = vec![[0.0; 3]; k];
        let mut n = vec![0usize; k];
        for (i, p) in pts.iter().enumerate() {
            for d in 0..3 {
                m[a[i]][d] += p[d];
            }
            n[a[i]] += 1;
        }
        (0..k).map(|j| if n[j] > 0 { m[j].map(|v| v / n[j] as f64) } else { c[j] }).collect::<Vec<_>>()
    };
    let (mut beta, mut prev, mut it) = (beta0, f64::INFINITY, 0);
    let mut a = nearest(c);
    while it < max_iter {
        it += 1;
        let relaxed = beta != 1.0;
        let m = means(&a, c);
        let shift2: f64 = (0..k).map(|j| d2(&m[j], &c[j])).sum();
        for j in 0..k {
            c[j] = [0, 1, 2].map(|d| c[j][d] + beta * (m[j][d] - c[j][d]));
        }
        if shift2 <= tol {
            if !relaxed {
                break;
            }
            beta = 1.0;
        }
        if shift2 >= prev * (1.0 - 1e-9) {
            beta = 1.0;
        }
        prev = shift2;
        let b = nearest(c);
        if b == a {
            if relaxed {
                beta = 1.0;
                continue;
            }
            break;
        }
        a = b;
    }
    let m = means(&a, c);
    c.copy_from_slice(&m);
    (pts.iter().enumerate().map(|(i, p)| d2(p, &c[a[i]])).sum(), it, a)
}

/// [`reference_lloyd`], plain: the inertia.
#[cfg(test)]
pub(crate) fn plain_lloyd(pts: &[[f64; 3]], centers: &mut [[f64; 3]], max_iter: usize) -> f64 {
    reference_lloyd(pts, centers, max_iter, 1.0).0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(n: usize, seed: u64) -> Vec<[f64; 3]> {
        let mut r = SplitMix::new(seed);
        (0..n)
            .map(|i| {
                let t = i as f64 / n as f64 * 6.0;
                [t.cos() * 0.2 + 0.005 * r.uniform(), t.sin() * 0.1 + 0.005 * r.uniform(), 0.005 * r.uniform()]
            })
            .collect()
    }

    #[test]
    fn hamerly_agrees_with_plain_lloyd_from_the_same_seeds() {
        let pts = cloud(3000, 1);
        let mut km = KMeans::new(3000, 32);
        // (`run` is plain Lloyd after seeding, whatever `over_relax` is: the same iterates.)
        for k in [1, 2, 7, 20] {
            let mut c = vec![[0.0; 3]; k];
            let r = km.run(&pts, k, 42, 300, &mut c);
            assert!(r.converged);
            // Re-seed identically, then run the plain reference.
            let mut seeds = vec![[0.0; 3]; k];
            let mut rng = SplitMix::new(42);
            let ones = vec![1.0; pts.len()];
            km.seed(&pts, &ones, k, &mut rng, &mut seeds);
            let ref_inertia = plain_lloyd(&pts, &mut seeds, 300);
            assert!((r.inertia - ref_inertia).abs() <= 1e-9 * ref_inertia.max(1e-12), "k {k}: {} vs {ref_inertia}", r.inertia);
        }
    }

    #[test]
    fn over_relaxed_lloyd_converges_as_plain_lloyd_does_and_no_worse() {
        let pts = cloud(3000, 1);
        let (mut fast, mut plain) = (KMeans::new(3000, 32), KMeans::new(3000, 32));
        plain.over_relax = 1.0;
        assert!(fast.over_relax > 1.0);
        // (Fewer iterations is the frame's gain, 16 → 10 polish steps: a benchmark matter; on
        // this small curve the counts come out about even.)
        for (k, seed) in [(2, 1), (7, 2), (20, 3), (20, 4), (20, 5)] {
            // The polish's start: converged on a summary of the points (every 4th here).
            let sub: Vec<[f64; 3]> = pts.iter().step_by(4).copied().collect();
            let mut c = vec![[0.0; 3]; k];
            plain.run(&sub, k, seed, 300, &mut c);
            let mut cp = c.clone();
            let r = fast.refine(&pts, k, 300, &mut c);
            let rp = plain.refine(&pts, k, 300, &mut cp);
            assert!(r.converged && rp.converged, "k {k}");
            // Both end on a plain step within the tolerance: further plain Lloyd from either
            // result gains little (scikit-learn's tol leaves up to ~1 % here).
            for (name, c, r) in [("over-relaxed", &c, &r), ("plain", &cp, &rp)] {
                let mut more = c.clone();
                let further = plain_lloyd(&pts, &mut more, 300);
                assert!(further >= r.inertia * 0.98, "k {k}, {name}: {} polishes on to {further}", r.inertia);
            }
            // Not a worse clustering than plain Lloyd's from the same start.
            assert!(r.inertia <= rp.inertia * 1.005, "k {k}: over-relaxed {} vs plain {}", r.inertia, rp.inertia);
        }
    }

    #[test]
    fn over_relaxed_refine_follows_the_bound_free_reference() {
        let pts = cloud(3000, 1);
        let mut km = KMeans::new(3000, 32);
        let mut relaxation_mattered = false;
        for k in [2, 7, 20] {
            let mut start = vec![[0.0; 3]; k];
            km.run(&pts[..400], k, 5, 2, &mut start); // a rough start: several relaxed steps
            let (mut c, mut reference, mut plain) = (start.clone(), start.clone(), start.clone());
            let r = km.refine(&pts, k, 300, &mut c);
            let assign = km.assignment(pts.len()).to_vec();
            let (inertia, iterations, a) = reference_lloyd(&pts, &mut reference, 300, OVER_RELAX);
            assert!(r.converged, "k {k}");
            assert_eq!(r.iterations, iterations, "k {k}: iterations");
            assert!(assign.iter().zip(&a).all(|(x, y)| *x as usize == *y), "k {k}: assignments differ");
            assert!((r.inertia - inertia).abs() <= 1e-9 * inertia, "k {k}: {} vs {inertia}", r.inertia);
            for (x, y) in c.iter().zip(&reference) {
                assert!(d2(x, y) < 1e-20, "k {k}: centres {x:?} vs {y:?}");
            }
            // Converged on "no change" or within tol: either way every point is at its nearest
            // centre of the previous step, and the reference agrees exactly; that relaxation took
            // another path than plain Lloyd shows in the iterations or centres.
            let (_, plain_it, _) = reference_lloyd(&pts, &mut plain, 300, 1.0);
            relaxation_mattered |= plain_it != iterations || c.iter().zip(&plain).any(|(x, y)| d2(x, y) > 1e-20);
        }
        assert!(relaxation_mattered, "over-relaxation changed nothing");
    }

    #[test]
    fn grouped_refine_equals_point_refine() {
        // Points ordered by 1 cm cells, groups = cells: the grouped Lloyd must follow exactly the
        // same assignments as the per-point one.
        let mut pts = cloud(4000, 3);
        let cell = |p: &[f64; 3]| [0, 1, 2].map(|k| (p[k] / 0.01).floor() as i64);
        pts.sort_by_key(|p| cell(p));
        let mut groups = Vec::new();
        let mut t = 0;
        while t < pts.len() {
            let mut e = t + 1;
            while e < pts.len() && cell(&pts[e]) == cell(&pts[t]) {
                e += 1;
            }
            groups.push(Group::of(&pts, t, e - t));
            t = e;
        }
        assert!(groups.len() > 100 && groups.len() < 2000);
        let mut km = KMeans::new(4000, 32);
        for k in [1, 3, 20] {
            let mut start = vec![[0.0; 3]; k];
            km.run(&pts[..400], k, 5, 2, &mut start); // a rough start
            let (mut a, mut b) = (start.clone(), start.clone());
            let ra = km.refine(&pts, k, 300, &mut a);
            let assign_a = km.assignment(pts.len()).to_vec();
            let rb = km.refine_grouped(&pts, &groups, k, 300, &mut b);
            assert!(ra.converged && rb.converged, "k {k}");
            let differ = assign_a.iter().zip(km.assignment(pts.len())).filter(|(x, y)| x != y).count();
            assert_eq!(differ, 0, "k {k}: assignments differ");
            for (x, y) in a.iter().zip(&b) {
                assert!(d2(x, y) < 1e-24, "k {k}: centres {x:?} vs {y:?}");
            }
            assert!((ra.inertia - rb.inertia).abs() <= 1e-9 * ra.inertia.max(1e-12), "k {k}: {} vs {}", ra.inertia, rb.inertia);
        }
    }

    #[test]
    fn deterministic_for_a_seed_and_k_equals_n() {
        let pts = cloud(500, 2);
        let mut km = KMeans::new(500, 32);
        let (mut a, mut b) = (vec![[0.0; 3]; 5], vec![[0.0; 3]; 5]);
        let ra = km.run(&pts, 5, 7, 100, &mut a);
        let rb = km.run(&pts, 5, 7, 100, &mut b);
        assert_eq!(ra, rb);
        assert_eq!(a, b);
        let few = &pts[..4];
        let mut c = vec![[0.0; 3]; 4];
        let r = km.run(few, 4, 1, 100, &mut c);
        assert!(r.inertia < 1e-20);
    }
}

