//! Sparse rectangular linear assignment: every row gets one column, every column at most one row,
//! minimising the summed cost over the edges given (absent edges are forbidden).
//!
//! Shortest augmenting paths with row/column potentials (Jonker–Volgenant / Crouse 2016, as in
//! SciPy's `linear_sum_assignment`), with a binary heap over only the edges that exist. Forbidden
//! pairs are never stored, so there are no "large" or infinite costs to overflow. On linking
//! problems most rows find their cheapest column free and cost one heap pop; memory is O(edges).

use std::cmp::{Ordering, Reverse};
use std::collections::BinaryHeap;

const NONE: u32 = u32::MAX;

/// An assignment problem in compressed sparse rows. Costs must be finite (the builders here only
/// produce finite, non-negative costs).
#[derive(Debug, Clone, Default)]
pub struct Problem {
    n_cols: usize,
    offsets: Vec<usize>,
    cols: Vec<u32>,
    costs: Vec<f64>,
}

impl Problem {
    pub fn new(n_cols: usize) -> Self {
        Self { n_cols, offsets: vec![0], cols: Vec::new(), costs: Vec::new() }
    }
    /// Append the next row with its allowed `(column, cost)` edges.
    pub fn push_row(&mut self, edges: impl IntoIterator<Item = (usize, f64)>) {
        for (c, w) in edges {
            debug_assert!(c < self.n_cols && w.is_finite());
            self.cols.push(c as u32);
            self.costs.push(w);
        }
        self.offsets.push(self.cols.len());
    }
    pub fn n_rows(&self) -> usize {
        self.offsets.len() - 1
    }
    pub fn n_cols(&self) -> usize {
        self.n_cols
    }
    fn row(&self, i: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let (a, b) = (self.offsets[i], self.offsets[i + 1]);
        self.cols[a..b].iter().zip(&self.costs[a..b]).map(|(&c, &w)| (c as usize, w))
    }
    /// Cost of edge `(row, col)`, if allowed.
    pub fn cost(&self, row: usize, col: usize) -> Option<f64> {
        self.row(row).find(|&(c, _)| c == col).map(|(_, w)| w)
    }
}

/// An optimal assignment: `row_to_col[i]` is row i's column; `cost` the summed cost.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    pub row_to_col: Vec<usize>,
    pub cost: f64,
}

#[derive(Clone, Copy, PartialEq)]
struct Key(f64, u32);
impl Eq for Key {}
impl PartialOrd for Key {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Key {
    fn cmp(&self, other: &Self) -> Ordering {
        self.0.total_cmp(&other.0).then(self.1.cmp(&other.1))
    }
}

/// Solve `problem`. Returns `None` when no assignment covers every row (the callers in rims always
/// add a no-link column per row, so this only happens for malformed problems).
pub fn solve(problem: &Problem) -> Option<Solution> {
    let (nr, nc) = (problem.n_rows(), problem.n_cols);
    if nr > nc {
        return None;
    }
    let mut u = vec![0.0f64; nr];
    let mut v = vec![0.0f64; nc];
    let mut col4row = vec![NONE; nr];
    let mut row4col = vec![NONE; nc];
    let mut shortest = vec![f64::INFINITY; nc];
    let mut path = vec![NONE; nc];
    let mut in_sc = vec![false; nc];
    let mut touched: Vec<u32> = Vec::new();
    let mut sr: Vec<u32> = Vec::new();
    let mut sc: Vec<u32> = Vec::new();
    let mut heap: BinaryHeap<Reverse<Key>> = BinaryHeap::new();
    for cur in 0..nr {
        for &j in &touched {
            shortest[j as usize] = f64::INFINITY;
            path[j as usize] = NONE;
            in_sc[j as usize] = false;
        }
        touched.clear();
        sr.clear();
        sc.clear();
        heap.clear();
        let mut min_val = 0.0;
        let mut i = cur;
        let sink = loop {
            sr.push(i as u32);
            for (j, c) in problem.row(i) {
                if in_sc[j] {
                    continue;
                }
                let r = min_val + c - u[i] - v[j];
                if r < shortest[j] {
                    if shortest[j] == f64::INFINITY {
                        touched.push(j as u32);
                    }
                    shortest[j] = r;
                    path[j] = i as u32;
                    heap.push(Reverse(Key(r, j as u32)));
                }
            }
            let j = loop {
                let Reverse(Key(d, j)) = heap.pop()?;
                let j = j as usize;
                if !in_sc[j] && d <= shortest[j] {
                    break j;
                }
            };
            min_val = shortest[j];
            in_sc[j] = true;
            sc.push(j as u32);
            if row4col[j] == NONE {
                break j;
            }
            i = row4col[j] as usize;
        };
        u[cur] += min_val;
        for &r in &sr[1..] {
            let r = r as usize;
            u[r] += min_val - shortest[col4row[r] as usize];
        }
        for &c in &sc {
            let c = c as usize;
            v[c] -= min_val - shortest[c];
        }
        let mut j = sink;
        loop {
            let r = path[j] as usize;
            row4col[j] = r as u32;
            let prev = col4row[r];
            col4row[r] = j as u32;
            if r == cur {
                break;
            }
            j = prev as usize;
        }
    }
    let row_to_col: Vec<usize> = col4row.iter().map(|&c| c as usize).collect();
    let cost = row_to_col.iter().enumerate().map(|(r, &c)| problem.cost(r, c).unwrap_or(0.0)).sum();
    Some(Solution { row_to_col, cost })
}

/// Optimal links between `n` tracks and `m` detections given candidate `(track, det, cost)` edges,
/// with ending a track and starting one each costing `no_link` (Jaqaman et al. 2008 / TrackMate).
/// Their augmented matrix (tracks and one "start" row per detection against detections and one
/// "end" column per track, the start × end block at cost 0) is solved here in an equivalent,
/// smaller form: rows are the tracks only, each with its candidates and a private "end" column
/// at 2 · `no_link`. A set of L links costs Σ c + 2 no_link (n − L) here and Σ c + no_link (n + m −
/// 2L) there, the same up to the constant no_link (m − n), which is added back to the total. The
/// augmented form's zero-cost block is degenerate: its searches wandered through whole dense
/// components (~250 ms for 3,500 nodes), this form's take a few. `forbid` drops one edge (used to
/// price the second-best alternative). Returns the links with their costs, and the total cost.
pub fn link_pairs(
    n: usize,
    m: usize,
    edges: &[(usize, usize, f64)],
    no_link: f64,
    forbid: Option<(usize, usize)>,
) -> (Vec<(usize, usize, f64)>, f64) {
    let mut by_track: Vec<Vec<(usize, f64)>> = vec![Vec::new(); n];
    for &(i, j, w) in edges {
        if forbid != Some((i, j)) {
            by_track[i].push((j, w));
        }
    }
    let mut p = Problem::new(m + n);
    for (i, list) in by_track.iter().enumerate() {
        p.push_row(list.iter().copied().chain(std::iter::once((m + i, 2.0 * no_link))));
    }
    // Every track's own end column alone is a full assignment, so this cannot fail.
    let Some(sol) = solve(&p) else { return (Vec::new(), f64::INFINITY) };
    let links = (0..n)
        .filter(|&i| sol.row_to_col[i] < m)
        .map(|i| {
            let j = sol.row_to_col[i];
            (i, j, by_track[i].iter().find(|e| e.0 == j).map_or(0.0, |e| e.1))
        })
        .collect();
    (links, sol.cost + no_link * (m as f64 - n as f64))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn brute(p: &Problem) -> Option<f64> {
        fn rec(p: &Problem, row: usize, used: &mut Vec<bool>, acc: f64, best: &mut Option<f64>) {
            if row == p.n_rows() {
                if best.is_none_or(|b| acc < b) {
                    *best = Some(acc);
                }
                return;
            }
            for (c, w) in p.row(row).collect::<Vec<_>>() {
                if !used[c] {
                    used[c] = true;
                    rec(p, row + 1, used, acc + w, best);
                    used[c] = false;
                }
            }
        }
        let mut best = None;
        rec(p, 0, &mut vec![false; p.n_cols()], 0.0, &mut best);
        best
    }

    #[test]
    fn matches_brute_force_on_random_sparse_problems() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut feasible = 0;
        for _ in 0..400 {
            let nr = rng.random_range(1..7usize);
            let nc = rng.random_range(nr..8usize);
            let mut p = Problem::new(nc);
            for _ in 0..nr {
                let mut edges = Vec::new();
                for c in 0..nc {
                    if rng.random::<f64>() < 0.5 {
                        // Few distinct costs, so ties (several optima) are common.
                        edges.push((c, rng.random_range(0..5u32) as f64 * 0.5));
                    }
                }
                p.push_row(edges);
            }
            match (brute(&p), solve(&p)) {
                (None, None) => {}
                (Some(b), Some(s)) => {
                    feasible += 1;
                    assert!((b - s.cost).abs() < 1e-9, "brute {b} vs {}", s.cost);
                    let mut seen = vec![false; nc];
                    for (r, &c) in s.row_to_col.iter().enumerate() {
                        assert!(p.cost(r, c).is_some() && !seen[c]);
                        seen[c] = true;
                    }
                }
                (b, s) => panic!("feasibility differs: brute {b:?}, solver {s:?}"),
            }
        }
        assert!(feasible > 100, "{feasible}");
    }

    #[test]
    fn link_pairs_matches_brute_force_over_partial_matchings() {
        // Every track links to a free candidate or ends; each end and each detection left over
        // costs `no_link` (the augmented matrix's objective, which the smaller form must reproduce,
        // total included, also with more detections than tracks and the reverse).
        fn rec(
            i: usize,
            n: usize,
            m: usize,
            e: &[(usize, usize, f64)],
            used: &mut [bool],
            acc: f64,
            l: usize,
            nl: f64,
        ) -> f64 {
            if i == n {
                return acc + nl * ((n - l) + (m - l)) as f64;
            }
            let mut best = rec(i + 1, n, m, e, used, acc, l, nl);
            for &(t, j, w) in e.iter().filter(|x| x.0 == i) {
                if !used[j] {
                    used[j] = true;
                    best = best.min(rec(t + 1, n, m, e, used, acc + w, l + 1, nl));
                    used[j] = false;
                }
            }
            best
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..300 {
            let (n, m) = (rng.random_range(1..6usize), rng.random_range(1..6usize));
            let no_link = rng.random_range(1..6u32) as f64 * 0.5;
            let mut edges = Vec::new();
            for i in 0..n {
                for j in 0..m {
                    if rng.random::<f64>() < 0.5 {
                        edges.push((i, j, rng.random_range(0..8u32) as f64 * 0.5));
                    }
                }
            }
            let want = rec(0, n, m, &edges, &mut vec![false; m], 0.0, 0, no_link);
            let (links, cost) = link_pairs(n, m, &edges, no_link, None);
            let linked: f64 = links.iter().map(|l| l.2).sum();
            let got = linked + no_link * ((n - links.len()) + (m - links.len())) as f64;
            assert!((cost - want).abs() < 1e-9 && (got - want).abs() < 1e-9, "{cost} {got} vs {want}");
        }
    }

    #[test]
    fn link_pairs_prefers_the_cheaper_total_and_breaks_only_when_cheaper() {
        // Tracks 0, 1 and detections 0, 1: crossing (0→1, 1→0) costs 1 + 1, straight 0→0, 1→1
        // costs 0.5 + 3: the crossing wins.
        let edges = [(0, 0, 0.5), (0, 1, 1.0), (1, 0, 1.0), (1, 1, 3.0)];
        let (mut links, cost) = link_pairs(2, 2, &edges, 10.0, None);
        links.sort_by_key(|l| l.0);
        assert_eq!(links, vec![(0, 1, 1.0), (1, 0, 1.0)]);
        assert_eq!(cost, 2.0);
        // With no-link at 1.2 per end/start, linking 1→1 (3.0) loses to ending + starting (2.4).
        let (mut links, cost) = link_pairs(2, 2, &edges, 1.2, Some((0, 1)));
        links.sort_by_key(|l| l.0);
        assert_eq!(links, vec![(0, 0, 0.5)]);
        assert!((cost - (0.5 + 2.4)).abs() < 1e-12);
    }
}
