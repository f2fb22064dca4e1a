//! K-means (Lloyd's algorithm with Hamerly's bounds) seeded by greedy k-means++, as
//! scikit-learn does it (2 + ⌊ln k⌋ candidates per step, the one lowering the potential most is
//! kept), with a seeded RNG. Run to convergence: until no point changes its centre (or
//! `max_iter`). No allocation after construction.
//!
//! Input order matters to seeding, so callers pass points in a canonical order (perception uses
//! the DBSCAN grid order, which does not depend on the input order).

/// SplitMix64: small, seedable, reproducible.
#[derive(Debug, Clone)]
pub struct SplitMix(u64);

impl SplitMix {
    pub fn new(seed: u64) -> SplitMix {
        SplitMix(seed ^ 0x9E37_79B9_7F4A_7C15)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KMeansResult {
    /// Sum of squared distances of points to their centre.
    pub inertia: f64,
    pub iterations: usize,
    pub converged: bool,
}

pub struct KMeans {
    capacity: usize,
    max_k: usize,
    assign: Vec<u32>,
    upper: Vec<f64>,
    lower: Vec<f64>,
    closest_d2: Vec<f64>,
    cand_d2: Vec<f64>,
    best_d2: Vec<f64>,
    sums: Vec<[f64; 3]>,
    counts: Vec<u32>,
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
        KMeans {
            capacity,
            max_k,
            assign: vec![0; capacity],
            upper: vec![0.0; capacity],
            lower: vec![0.0; capacity],
            closest_d2: vec![0.0; capacity],
            cand_d2: vec![0.0; capacity],
            best_d2: vec![0.0; capacity],
            sums: vec![[0.0; 3]; max_k],
            counts: vec![0; max_k],
            moved: vec![0.0; max_k],
            half_sep: vec![0.0; max_k],
            new_centers: vec![[0.0; 3]; max_k],
        }
    }

    /// Greedy k-means++ seeding into `centers[..k]`.
    fn seed(&mut self, pts: &[[f64; 3]], k: usize, rng: &mut SplitMix, centers: &mut [[f64; 3]]) {
        let n = pts.len();
        let trials = 2 + (k as f64).ln().floor() as usize;
        let first = ((rng.uniform() * n as f64) as usize).min(n - 1);
        centers[0] = pts[first];
        let mut potential = 0.0;
        for i in 0..n {
            self.closest_d2[i] = d2(&pts[i], &centers[0]);
            potential += self.closest_d2[i];
        }
        for c in 1..k {
            let mut best_pot = f64::INFINITY;
            let mut best_idx = 0;
            for _ in 0..trials {
                // Sample a candidate with probability ∝ D²(x).
                let target = rng.uniform() * potential;
                let mut acc = 0.0;
                let mut idx = n - 1;
                for (i, &w) in self.closest_d2[..n].iter().enumerate() {
                    acc += w;
                    if acc > target {
                        idx = i;
                        break;
                    }
                }
                let cand = pts[idx];
                let mut pot = 0.0;
                for i in 0..n {
                    let d = d2(&pts[i], &cand).min(self.closest_d2[i]);
                    self.cand_d2[i] = d;
                    pot += d;
                }
                if pot < best_pot {
                    best_pot = pot;
                    best_idx = idx;
                    self.best_d2[..n].copy_from_slice(&self.cand_d2[..n]);
                }
            }
            centers[c] = pts[best_idx];
            potential = best_pot;
            self.closest_d2[..n].copy_from_slice(&self.best_d2[..n]);
        }
    }

    /// Clusters `pts` into `k` centres written to `centers[..k]`.
    pub fn run(
        &mut self,
        pts: &[[f64; 3]],
        k: usize,
        seed: u64,
        max_iter: usize,
        centers: &mut [[f64; 3]],
    ) -> KMeansResult {
        let n = pts.len();
        assert!(n <= self.capacity && k <= self.max_k && k <= centers.len(), "k-means sized too small");
        assert!(k >= 1 && n >= k, "need at least k points");
        let mut rng = SplitMix::new(seed);
        self.seed(pts, k, &mut rng, centers);

        // Initial assignment: nearest and second-nearest centre.
        self.sums[..k].fill([0.0; 3]);
        self.counts[..k].fill(0);
        for (i, p) in pts.iter().enumerate() {
            let (a, u, l) = nearest_two(p, &centers[..k]);
            self.assign[i] = a as u32;
            self.upper[i] = u;
            self.lower[i] = l;
            let s = &mut self.sums[a];
            s[0] += p[0];
            s[1] += p[1];
            s[2] += p[2];
            self.counts[a] += 1;
        }

        let mut iterations = 0;
        let mut converged = false;
        while iterations < max_iter {
            iterations += 1;
            // Move centres to their means; an emptied centre takes the worst-served point.
            for j in 0..k {
                let c = self.counts[j];
                self.new_centers[j] = if c > 0 {
                    let s = self.sums[j];
                    [s[0] / c as f64, s[1] / c as f64, s[2] / c as f64]
                } else {
                    centers[j]
                };
            }
            for j in 0..k {
                if self.counts[j] == 0 {
                    let (far, _) = self.upper[..n]
                        .iter()
                        .enumerate()
                        .fold((0, -1.0), |b, (i, &u)| if u > b.1 { (i, u) } else { b });
                    let p = pts[far];
                    let old = self.assign[far] as usize;
                    self.move_point(old, j, &p);
                    self.assign[far] = j as u32;
                    self.new_centers[j] = p;
                    self.upper[far] = 0.0;
                    self.lower[far] = 0.0;
                }
            }
            let mut max_move = 0.0f64;
            let (mut arg_max, mut second_move) = (0, 0.0f64);
            for j in 0..k {
                let m = d2(&centers[j], &self.new_centers[j]).sqrt();
                self.moved[j] = m;
                if m > max_move {
                    second_move = max_move;
                    max_move = m;
                    arg_max = j;
                } else if m > second_move {
                    second_move = m;
                }
                centers[j] = self.new_centers[j];
            }
            for i in 0..n {
                let a = self.assign[i] as usize;
                self.upper[i] += self.moved[a];
                self.lower[i] -= if a == arg_max { second_move } else { max_move };
            }
            // Half the distance from each centre to its nearest other centre.
            for j in 0..k {
                let mut m = f64::INFINITY;
                for jj in 0..k {
                    if jj != j {
                        m = m.min(d2(&centers[j], &centers[jj]));
                    }
                }
                self.half_sep[j] = if k > 1 { 0.5 * m.sqrt() } else { f64::INFINITY };
            }
            // Reassign with Hamerly's test.
            let mut changed = 0;
            for i in 0..n {
                let a = self.assign[i] as usize;
                let bound = self.half_sep[a].max(self.lower[i]);
                if self.upper[i] <= bound {
                    continue;
                }
                let p = pts[i];
                self.upper[i] = d2(&p, &centers[a]).sqrt();
                if self.upper[i] <= bound {
                    continue;
                }
                let (b, u, l) = nearest_two(&p, &centers[..k]);
                self.upper[i] = u;
                self.lower[i] = l;
                if b != a {
                    self.move_point(a, b, &p);
                    self.assign[i] = b as u32;
                    changed += 1;
                }
            }
            if changed == 0 {
                converged = true;
                break;
            }
        }
        // Final centres are the means of the final assignment.
        let mut inertia = 0.0;
        for j in 0..k {
            if self.counts[j] > 0 {
                let s = self.sums[j];
                let c = self.counts[j] as f64;
                centers[j] = [s[0] / c, s[1] / c, s[2] / c];
            }
        }
        for (i, p) in pts.iter().enumerate() {
            inertia += d2(p, &centers[self.assign[i] as usize]);
        }
        KMeansResult { inertia, iterations, converged }
    }

    fn move_point(&mut self, from: usize, to: usize, p: &[f64; 3]) {
        let s = &mut self.sums[from];
        s[0] -= p[0];
        s[1] -= p[1];
        s[2] -= p[2];
        self.counts[from] -= 1;
        let s = &mut self.sums[to];
        s[0] += p[0];
        s[1] += p[1];
        s[2] += p[2];
        self.counts[to] += 1;
    }

    /// Centre index of each point after the last run.
    pub fn assignment(&self, n: usize) -> &[u32] {
        &self.assign[..n]
    }
}

/// (index of nearest, distance to nearest, distance to second nearest).
#[inline]
fn nearest_two(p: &[f64; 3], centers: &[[f64; 3]]) -> (usize, f64, f64) {
    let (mut b1, mut d1, mut d2nd) = (0, f64::INFINITY, f64::INFINITY);
    for (j, c) in centers.iter().enumerate() {
        let d = d2(p, c);
        if d < d1 {
            d2nd = d1;
            d1 = d;
            b1 = j;
        } else if d < d2nd {
            d2nd = d;
        }
    }
    (b1, d1.sqrt(), d2nd.sqrt())
}

/// Lloyd's algorithm without bounds: the reference the fast path is tested against.
#[cfg(test)]
pub(crate) fn plain_lloyd(pts: &[[f64; 3]], centers: &mut [[f64; 3]], max_iter: usize) -> f64 {
    let k = centers.len();
    let mut assign = vec![usize::MAX; pts.len()];
    for _ in 0..max_iter {
        let mut changed = false;
        for (i, p) in pts.iter().enumerate() {
            let (a, _, _) = nearest_two(p, centers);
            if a != assign[i] {
                assign[i] = a;
                changed = true;
            }
        }
        let mut s = vec![[0.0; 3]; k];
        let mut c = vec![0usize; k];
        for (i, p) in pts.iter().enumerate() {
            for d in 0..3 {
                s[assign[i]][d] += p[d];
            }
            c[assign[i]] += 1;
        }
        for j in 0..k {
            if c[j] > 0 {
                centers[j] = [s[j][0] / c[j] as f64, s[j][1] / c[j] as f64, s[j][2] / c[j] as f64];
            }
        }
        if !changed {
            break;
        }
    }
    pts.iter().map(|p| d2(p, &centers[nearest_two(p, centers).0])).sum()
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
        for k in [1, 2, 7, 20] {
            let mut c = vec![[0.0; 3]; k];
            let r = km.run(&pts, k, 42, 300, &mut c);
            assert!(r.converged);
            // Re-seed identically, then run the plain reference.
            let mut seeds = vec![[0.0; 3]; k];
            let mut rng = SplitMix::new(42);
            km.seed(&pts, k, &mut rng, &mut seeds);
            let ref_inertia = plain_lloyd(&pts, &mut seeds, 300);
            assert!((r.inertia - ref_inertia).abs() <= 1e-9 * ref_inertia.max(1e-12), "k {k}: {} vs {ref_inertia}", r.inertia);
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
