//! Detection scoring: per frame and species, an optimal one-to-one matching of located to true
//! centres within a tolerance (half a small diameter by default); precision, recall and F1 per size;
//! RMSE and mean bias per axis in mm and voxels; and the histogram of fractional voxel positions that
//! reveals pixel locking.

use crate::geometry::VoxelSize;
use crate::link::assign::{Problem, solve};
use crate::table::{Particle, Positions, Species};
use serde::Serialize;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ScoreError {
    #[error("tolerance {0} mm must be a finite number > 0")]
    BadTolerance(f64),
    #[error("the truth table is empty")]
    EmptyTruth,
}

/// Scores of one species.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SpeciesScore {
    pub species: Species,
    pub truth: usize,
    pub found: usize,
    pub matched: usize,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    /// Located minus true, per axis (x, y, z), in mm.
    pub rmse_mm: [f64; 3],
    pub bias_mm: [f64; 3],
    /// The same in voxels of each axis (when the voxel size is known).
    pub rmse_voxels: Option<[f64; 3]>,
    pub bias_voxels: Option<[f64; 3]>,
    /// 3D RMS error in mm.
    pub rmse_3d_mm: f64,
    /// Unmatched detections whose centre lies inside the hull of the true centres (not at a wall).
    pub interior_ghosts: usize,
    /// True spheres found, but as the other species.
    pub wrong_size: usize,
}

/// Pixel-locking check: histograms of the fractional voxel positions of matched centres, per axis
/// (x, y, z), 10 bins centred on 0, 0.1, …, 0.9, located and true. True centres need not be uniform (spheres resting
/// on a wall share one fractional position), so located histograms are compared with the true ones,
/// not with a flat line: a locator that pulls centres towards voxel centres piles counts into the outer
/// bins whatever the truth.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Locking {
    pub found: [[usize; 10]; 3],
    pub truth: [[usize; 10]; 3],
    /// Two-sample χ² of located against true histogram per axis: near 0 when located fractions follow
    /// the true ones (the samples are paired, so far below the 9 of independent samples); well above 9
    /// when a locator moves centres between bins systematically.
    pub chi2: [f64; 3],
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DetectionScore {
    pub tolerance_mm: f64,
    pub species: Vec<SpeciesScore>,
    pub locking: Option<Locking>,
}

/// Match `found` to `truth` frame by frame and species by species.
pub fn score_detections(
    truth: &Positions,
    found: &Positions,
    tolerance: Option<f64>,
    voxel: Option<VoxelSize>,
) -> Result<DetectionScore, ScoreError> {
    if truth.is_empty() {
        return Err(ScoreError::EmptyTruth);
    }
    let small_d = truth
        .rows
        .iter()
        .filter(|p| p.species == Species::Small)
        .map(|p| p.diameter)
        .fold(f64::INFINITY, f64::min);
    let small_d = if small_d.is_finite() {
        small_d
    } else {
        truth.rows.iter().map(|p| p.diameter).fold(f64::INFINITY, f64::min)
    };
    let tol = tolerance.unwrap_or(0.5 * small_d);
    if !(tol.is_finite() && tol > 0.0) {
        return Err(ScoreError::BadTolerance(tol));
    }
    // Hull of true centres, for telling interior ghosts from wall effects.
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in &truth.rows {
        for a in 0..3 {
            lo[a] = lo[a].min(p.xyz()[a]);
            hi[a] = hi[a].max(p.xyz()[a]);
        }
    }
    let mut species_scores = Vec::new();
    let mut pairs_all: Vec<([f64; 3], [f64; 3])> = Vec::new();
    for sp in Species::BOTH {
        let mut n_truth = 0;
        let mut n_found = 0;
        let mut errors: Vec<[f64; 3]> = Vec::new();
        let mut ghosts = 0;
        let mut wrong = 0;
        for (frame, t_rows) in truth.frames() {
            let t: Vec<&Particle> = t_rows.iter().filter(|p| p.species == sp).collect();
            let f_rows = found.frame(frame);
            let f: Vec<&Particle> = f_rows.iter().filter(|p| p.species == sp).collect();
            n_truth += t.len();
            n_found += f.len();
            let pairs = match_within(&t, &f, tol);
            let mut f_used = vec![false; f.len()];
            let mut t_used = vec![false; t.len()];
            for &(ti, fi) in &pairs {
                f_used[fi] = true;
                t_used[ti] = true;
                let (a, b) = (t[ti].xyz(), f[fi].xyz());
                errors.push([b[0] - a[0], b[1] - a[1], b[2] - a[2]]);
                pairs_all.push((a, b));
            }
            for (fi, p) in f.iter().enumerate() {
                if !f_used[fi] && (0..3).all(|a| p.xyz()[a] > lo[a] && p.xyz()[a] < hi[a]) {
                    ghosts += 1;
                }
            }
            // Missed true spheres that were found as the other size.
            let other: Vec<&Particle> = f_rows.iter().filter(|p| p.species != sp).collect();
            let missed: Vec<&Particle> =
                t.iter().zip(&t_used).filter(|(_, u)| !**u).map(|(p, _)| *p).collect();
            wrong += match_within(&missed, &other, tol).len();
        }
        if n_truth == 0 && n_found == 0 {
            continue;
        }
        let matched = errors.len();
        let precision = if n_found > 0 { matched as f64 / n_found as f64 } else { 1.0 };
        let recall = if n_truth > 0 { matched as f64 / n_truth as f64 } else { 1.0 };
        let f1 = if precision + recall > 0.0 { 2.0 * precision * recall / (precision + recall) } else { 0.0 };
        let mut rmse = [0.0; 3];
        let mut bias = [0.0; 3];
        if matched > 0 {
            for e in &errors {
                for a in 0..3 {
                    rmse[a] += e[a] * e[a];
                    bias[a] += e[a];
                }
            }
            for a in 0..3 {
                rmse[a] = (rmse[a] / matched as f64).sqrt();
                bias[a] /= matched as f64;
            }
        }
        let rmse_3d = (rmse[0].powi(2) + rmse[1].powi(2) + rmse[2].powi(2)).sqrt();
        let per_voxel = |v: [f64; 3]| voxel.map(|vx| [v[0] / vx.dx(), v[1] / vx.dy(), v[2] / vx.dz()]);
        species_scores.push(SpeciesScore {
            species: sp,
            truth: n_truth,
            found: n_found,
            matched,
            precision,
            recall,
            f1,
            rmse_mm: rmse,
            bias_mm: bias,
            rmse_voxels: per_voxel(rmse),
            bias_voxels: per_voxel(bias),
            rmse_3d_mm: rmse_3d,
            interior_ghosts: ghosts,
            wrong_size: wrong,
        });
    }
    let locking = voxel.filter(|_| !pairs_all.is_empty()).map(|v| locking(&pairs_all, v));
    Ok(DetectionScore { tolerance_mm: tol, species: species_scores, locking })
}

/// Optimal one-to-one pairs `(truth index, found index)` within `tol`: each connected group of
/// candidates is solved as an assignment problem where leaving a sphere unmatched costs `tol`.
pub fn match_within(truth: &[&Particle], found: &[&Particle], tol: f64) -> Vec<(usize, usize)> {
    if truth.is_empty() || found.is_empty() {
        return Vec::new();
    }
    let points: Vec<[f64; 3]> = found.iter().map(|p| p.xyz()).collect();
    let tree = kiddo::ImmutableKdTree::<f64, 3>::new_from_slice(&points).expect("finite positions");
    let cand: Vec<Vec<(usize, f64)>> = truth
        .iter()
        .map(|t| {
            tree.query(&t.xyz())
                .within::<kiddo::SquaredEuclidean<f64>>(tol * tol)
                .unsorted()
                .execute()
                .into_iter()
                .map(|q| (q.item as usize, q.distance.sqrt()))
                .collect()
        })
        .collect();
    // Group truth rows that share a candidate (union–find over found indices).
    let mut owner: Vec<Option<usize>> = vec![None; found.len()];
    let mut parent: Vec<usize> = (0..truth.len()).collect();
    fn root(p: &mut [usize], mut i: usize) -> usize {
        while p[i] != i {
            p[i] = p[p[i]];
            i = p[i];
        }
        i
    }
    for (ti, c) in cand.iter().enumerate() {
        for &(fi, _) in c {
            match owner[fi] {
                None => owner[fi] = Some(ti),
                Some(o) => {
                    let (a, b) = (root(&mut parent, o), root(&mut parent, ti));
                    parent[a] = b;
                }
            }
        }
    }
    let mut groups: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
    for (ti, c) in cand.iter().enumerate() {
        if !c.is_empty() {
            let r = root(&mut parent, ti);
            groups.entry(r).or_default().push(ti);
        }
    }
    let mut pairs = Vec::new();
    for rows in groups.values() {
        let mut cols: Vec<usize> = rows.iter().flat_map(|&t| cand[t].iter().map(|c| c.0)).collect();
        cols.sort_unstable();
        cols.dedup();
        if rows.len() == 1 && cols.len() == 1 {
            pairs.push((rows[0], cols[0]));
            continue;
        }
        // The sparse assignment of `link::assign`: each truth row may take one of its candidates or
        // its own "unmatched" column, which costs the tolerance.
        let mut problem = Problem::new(cols.len() + rows.len());
        for (r, &t) in rows.iter().enumerate() {
            let edges = cand[t].iter().map(|&(fi, d)| (cols.binary_search(&fi).expect("collected above"), d));
            problem.push_row(edges.chain(std::iter::once((cols.len() + r, tol))));
        }
        let solution = solve(&problem).expect("every row has its unmatched column");
        for (r, &c) in solution.row_to_col.iter().enumerate() {
            if c < cols.len() {
                pairs.push((rows[r], cols[c]));
            }
        }
    }
    pairs
}

fn locking(pairs: &[([f64; 3], [f64; 3])], voxel: VoxelSize) -> Locking {
    let d = voxel.xyz();
    // Voxel centres sit at (n + 0.5)·d, so the fractional index is frac(v/d − 0.5). Bins are centred on
    // 0, 0.1, …, 0.9: bin 0 holds centres near a voxel centre, where locking piles them, and spheres
    // resting on a wall (often at exactly 0 or 0.5) sit mid-bin, not on an edge.
    let bin = |v: f64, a: usize| (((v / d[a] - 0.5).rem_euclid(1.0) * 10.0 + 0.5) as usize) % 10;
    let mut found = [[0usize; 10]; 3];
    let mut truth = [[0usize; 10]; 3];
    for (t, f) in pairs {
        for a in 0..3 {
            truth[a][bin(t[a], a)] += 1;
            found[a][bin(f[a], a)] += 1;
        }
    }
    let mut chi2 = [0.0; 3];
    for a in 0..3 {
        for b in 0..10 {
            let (x, y) = (found[a][b] as f64, truth[a][b] as f64);
            if x + y > 0.0 {
                chi2[a] += (x - y).powi(2) / (x + y);
            }
        }
    }
    Locking { found, truth, chi2 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(frame: u32, xyz: [f64; 3], sp: Species) -> Particle {
        Particle::new(frame, xyz, if sp == Species::Small { 4.0 } else { 8.0 }, sp)
    }

    #[test]
    fn counts_matches_misses_ghosts_and_bias() {
        let truth = Positions::new(vec![
            p(0, [10.0, 10.0, 10.0], Species::Small),
            p(0, [20.0, 10.0, 10.0], Species::Small),
            p(0, [30.0, 30.0, 30.0], Species::Large),
            p(0, [40.0, 40.0, 40.0], Species::Small),
        ]);
        let found = Positions::new(vec![
            p(0, [10.1, 10.0, 10.0], Species::Small),
            p(0, [20.1, 10.0, 10.0], Species::Small),
            p(0, [25.0, 25.0, 25.0], Species::Small), // interior ghost
            p(0, [30.0, 30.0, 30.0], Species::Small), // large found as small: a ghost and a wrong size
        ]);
        let s = score_detections(&truth, &found, None, VoxelSize::isotropic(0.2).ok()).unwrap();
        let small = &s.species[0];
        assert_eq!((small.truth, small.found, small.matched), (3, 4, 2));
        assert!((small.precision - 0.5).abs() < 1e-12 && (small.recall - 2.0 / 3.0).abs() < 1e-12);
        assert!((small.bias_mm[0] - 0.1).abs() < 1e-9 && (small.rmse_voxels.unwrap()[0] - 0.5).abs() < 1e-9);
        assert_eq!(small.interior_ghosts, 2);
        let large = &s.species[1];
        assert_eq!((large.matched, large.wrong_size), (0, 1));
    }

    #[test]
    fn matching_is_optimal_not_greedy() {
        // Greedy nearest would pair t0–f0 (0.9) and leave t1 unmatched; the optimum pairs both.
        let t = [p(0, [0.0, 0.0, 0.0], Species::Small), p(0, [1.8, 0.0, 0.0], Species::Small)];
        let f = [p(0, [0.9, 0.0, 0.0], Species::Small), p(0, [-1.0, 0.0, 0.0], Species::Small)];
        let tr: Vec<&Particle> = t.iter().collect();
        let fr: Vec<&Particle> = f.iter().collect();
        let mut pairs = match_within(&tr, &fr, 1.5);
        pairs.sort();
        assert_eq!(pairs, vec![(0, 1), (1, 0)]);
    }

    #[test]
    fn locking_compares_with_the_true_fractions() {
        let v = VoxelSize::isotropic(0.2).unwrap();
        // True centres spread over the voxel; a good locator follows them, a locking one rounds them.
        let truth: Vec<[f64; 3]> = (0..2000).map(|n| [0.2 * (n as f64 * 0.6180339), 1.0, 1.0]).collect();
        let good: Vec<_> = truth.iter().map(|t| (*t, [t[0] + 0.001, t[1], t[2]])).collect();
        let locked: Vec<_> =
            truth.iter().map(|t| (*t, [0.2 * ((t[0] / 0.2 - 0.5).round() + 0.5), t[1], t[2]])).collect();
        assert!(locking(&good, v).chi2[0] < 30.0);
        assert!(locking(&locked, v).chi2[0] > 1000.0);
    }
}
