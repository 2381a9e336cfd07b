//! Scoring tracks against ground truth with identities (`frame,particle,…`).
//!
//! Definitions (all counts over the whole series):
//! - **Matching.** Per frame, detections (track points) are matched one-to-one to true particles,
//!   minimising the summed squared distance, only within `tolerance` mm (optimal assignment; species
//!   are not required to agree, mismatches are counted).
//! - **Reference links.** For each true particle, its matched detections in frame order; each
//!   consecutive pair (possibly across frames where it was missed) is one reference link: what a
//!   perfect linker could make from these detections.
//! - **Correct links** = reference links that the tracks make, over all reference links.
//!   **False links** = track links (consecutive points of one track) that are not reference links,
//!   over all track links.
//! - **Completeness** of a true trajectory with n frames = the most of its frames carried (through
//!   matched detections) by any one track, over n; averaged over true trajectories.
//!   **Covered first to last** = share of true trajectories whose matched detections all lie on one
//!   track and include its first and last frame.
//! - **ISBI measures** (Chenouard et al., Nat. Methods 2014), with gate ε = `gate` mm: the distance of
//!   a true track θ and a track ω is Σ_t min(|θ_t − ω_t|, ε) over frames where either exists, a
//!   missing point costing ε. True tracks are paired one-to-one with tracks or with dummies (cost
//!   ε|θ|) by an optimal assignment minimising the total, d(X, Y*). With d(X, ∅) = ε·(true points)
//!   and d(Ȳ, ∅) = ε·(points of unpaired tracks): α = 1 − d(X, Y*)/d(X, ∅),
//!   β = (d(X, ∅) − d(X, Y*))/(d(X, ∅) + d(Ȳ, ∅)). Jaccard of detections TP/(TP + FN + FP), TP =
//!   points of paired tracks within ε of their true track in the same frame, FN = true points − TP,
//!   FP = track points − TP. Jaccard of tracks TP/(TP + FN + FP) over tracks: TP = true tracks paired
//!   with a track, FN = paired with a dummy, FP = tracks left unpaired. Pairs that never come within
//!   ε are not considered (they would tie with a dummy).
//! - **Best possible** ([`best_possible`]): per species and pair of consecutive frames, the global
//!   optimal assignment (minimum summed squared displacement) of the TRUE positions, candidates
//!   within 1.5 × the largest true step of that species, ending/starting a track costing the gate²
//!   each; the share of true links it reproduces is the ceiling for any frame-to-frame linker.

use crate::link::assign::{self, Problem};
use crate::table::{Positions, Species};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use std::collections::{HashMap, HashSet};

#[derive(Debug, thiserror::Error)]
pub enum ScoreError {
    #[error("score tolerance `{name}` must be a finite number > 0 mm, got {value}")]
    BadTolerance { name: &'static str, value: f64 },
    #[error("{table}: row {row} has no `particle` id")]
    NoId { table: &'static str, row: usize },
    #[error("{table}: row {row}: `particle` {id} appears twice in frame {frame}")]
    Duplicate { table: &'static str, row: usize, id: u64, frame: u32 },
    #[error("{table}: row {row}: `{column}` is not a finite number")]
    NotFinite { table: &'static str, row: usize, column: &'static str },
    #[error("{0} table is empty")]
    Empty(&'static str),
}

/// Raw scoring parameters (mm); validate with [`ScoreParams::validate`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoreParams {
    /// Largest detection–truth distance that counts as the same particle.
    pub tolerance: f64,
    /// ISBI gate ε; `None`: the tolerance.
    pub gate: Option<f64>,
}

impl Default for ScoreParams {
    fn default() -> Self {
        Self { tolerance: 1.0, gate: None }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoreSettings {
    tolerance: f64,
    gate: f64,
}

impl ScoreParams {
    pub fn validate(self) -> Result<ScoreSettings, ScoreError> {
        let gate = self.gate.unwrap_or(self.tolerance);
        for (name, value) in [("tolerance", self.tolerance), ("gate", gate)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(ScoreError::BadTolerance { name, value });
            }
        }
        Ok(ScoreSettings { tolerance: self.tolerance, gate })
    }
}

/// Link scores (see the module doc for the exact definitions). Fractions in [0, 1].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LinkScore {
    pub reference_links: usize,
    pub track_links: usize,
    pub correct_links: usize,
    pub correct_fraction: f64,
    pub false_links: usize,
    pub false_fraction: f64,
    pub completeness: f64,
    pub covered_first_to_last: f64,
    pub true_trajectories: usize,
    pub matched_points: usize,
    pub unmatched_points: usize,
    pub missed_truth: usize,
    pub species_mismatches: usize,
    pub alpha: f64,
    pub beta: f64,
    pub jaccard_detections: f64,
    pub jaccard_tracks: f64,
}

/// The ceiling: share of true links a global optimal assignment of the true positions reproduces.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct BestPossible {
    pub true_links: usize,
    pub correct: usize,
    pub fraction: f64,
    /// Candidate gate used per species [small, large], mm.
    pub gate: [f64; 2],
}

fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 { 1.0 } else { a as f64 / b as f64 }
}

/// Rows' ids, checked: every row has one, no id twice in a frame, coordinates finite.
fn ids(table: &Positions, name: &'static str) -> Result<Vec<u64>, ScoreError> {
    if table.is_empty() {
        return Err(ScoreError::Empty(name));
    }
    let mut seen: HashSet<(u32, u64)> = HashSet::new();
    table
        .rows
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let row = k + 1;
            for (column, v) in [("x", p.x), ("y", p.y), ("z", p.z)] {
                if !v.is_finite() {
                    return Err(ScoreError::NotFinite { table: name, row, column });
                }
            }
            let id = p.particle.ok_or(ScoreError::NoId { table: name, row })?;
            if !seen.insert((p.frame, id)) {
                return Err(ScoreError::Duplicate { table: name, row, id, frame: p.frame });
            }
            Ok(id)
        })
        .collect()
}

fn tree(points: &[[f64; 3]]) -> Option<ImmutableKdTree<f64, 3>> {
    if points.is_empty() { None } else { ImmutableKdTree::new_from_slice(points).ok() }
}

/// Row ranges per frame, for frames present in either table.
fn frame_ranges(t: &Positions) -> HashMap<u32, (usize, usize)> {
    let mut out = HashMap::new();
    let mut start = 0;
    for (f, rows) in t.frames() {
        out.insert(f, (start, start + rows.len()));
        start += rows.len();
    }
    out
}

/// Score `tracks` against `truth`. Both need `particle` ids; rows sorted by frame.
pub fn score_links(
    tracks: &Positions,
    truth: &Positions,
    settings: &ScoreSettings,
) -> Result<LinkScore, ScoreError> {
    let track_id = ids(tracks, "tracks")?;
    let true_id = ids(truth, "truth")?;
    let tol2 = settings.tolerance.powi(2);
    let (tr_frames, gt_frames) = (frame_ranges(tracks), frame_ranges(truth));
    // 1. Per-frame optimal matching of track points to true points.
    let mut match_of: Vec<Option<usize>> = vec![None; tracks.len()]; // track row → truth row
    let mut species_mismatches = 0;
    for (&f, &(a, b)) in &tr_frames {
        let Some(&(ga, gb)) = gt_frames.get(&f) else { continue };
        let gt: Vec<[f64; 3]> = truth.rows[ga..gb].iter().map(|p| p.xyz()).collect();
        let Some(t) = tree(&gt) else { continue };
        let edges: Vec<(usize, usize, f64)> = (a..b)
            .flat_map(|r| {
                let hits =
                    t.query(&tracks.rows[r].xyz()).within::<SquaredEuclidean<f64>>(tol2).unsorted().execute();
                hits.into_iter().map(move |h| (r - a, h.item as usize, h.distance))
            })
            .collect();
        let (links, _) = assign::link_pairs(b - a, gb - ga, &edges, tol2, None);
        for (i, j, _) in links {
            match_of[a + i] = Some(ga + j);
            species_mismatches += (tracks.rows[a + i].species != truth.rows[ga + j].species) as usize;
        }
    }
    let matched_points = match_of.iter().filter(|m| m.is_some()).count();
    // 2. Reference links and track links, as pairs of track rows.
    let mut by_true: HashMap<u64, Vec<(u32, usize)>> = HashMap::new();
    for (r, m) in match_of.iter().enumerate() {
        if let Some(g) = m {
            by_true.entry(true_id[*g]).or_default().push((tracks.rows[r].frame, r));
        }
    }
    let mut reference: HashSet<(usize, usize)> = HashSet::new();
    for list in by_true.values_mut() {
        list.sort_unstable();
        reference.extend(list.windows(2).map(|w| (w[0].1, w[1].1)));
    }
    let mut by_track: HashMap<u64, Vec<(u32, usize)>> = HashMap::new();
    for (r, &id) in track_id.iter().enumerate() {
        by_track.entry(id).or_default().push((tracks.rows[r].frame, r));
    }
    let mut track_links = 0;
    let mut correct = 0;
    for list in by_track.values_mut() {
        list.sort_unstable();
        for w in list.windows(2) {
            track_links += 1;
            correct += reference.contains(&(w[0].1, w[1].1)) as usize;
        }
    }
    // 3. Completeness per true trajectory.
    let mut true_frames: HashMap<u64, (usize, u32, u32)> = HashMap::new();
    for (g, p) in truth.rows.iter().enumerate() {
        let e = true_frames.entry(true_id[g]).or_insert((0, p.frame, p.frame));
        e.0 += 1;
        e.1 = e.1.min(p.frame);
        e.2 = e.2.max(p.frame);
    }
    let (mut completeness, mut full) = (0.0, 0usize);
    for (id, &(n, first, last)) in &true_frames {
        let Some(list) = by_true.get(id) else { continue };
        let mut per_track: HashMap<u64, usize> = HashMap::new();
        for &(_, r) in list {
            *per_track.entry(track_id[r]).or_default() += 1;
        }
        let best = per_track.values().copied().max().unwrap_or(0);
        completeness += best as f64 / n as f64;
        let ends = list.first().is_some_and(|e| e.0 == first) && list.last().is_some_and(|e| e.0 == last);
        full += (per_track.len() == 1 && ends) as usize;
    }
    let n_true = true_frames.len();
    let isbi = isbi(tracks, &track_id, truth, &true_id, settings.gate, &tr_frames, &gt_frames);
    Ok(LinkScore {
        reference_links: reference.len(),
        track_links,
        correct_links: correct,
        correct_fraction: ratio(correct, reference.len()),
        false_links: track_links - correct,
        false_fraction: if track_links == 0 {
            0.0
        } else {
            (track_links - correct) as f64 / track_links as f64
        },
        completeness: if n_true == 0 { 0.0 } else { completeness / n_true as f64 },
        covered_first_to_last: ratio(full, n_true),
        true_trajectories: n_true,
        matched_points,
        unmatched_points: tracks.len() - matched_points,
        missed_truth: truth.len() - matched_points,
        species_mismatches,
        alpha: isbi[0],
        beta: isbi[1],
        jaccard_detections: isbi[2],
        jaccard_tracks: isbi[3],
    })
}

/// [α, β, JSC, JSC_θ] (module doc).
fn isbi(
    tracks: &Positions,
    track_id: &[u64],
    truth: &Positions,
    true_id: &[u64],
    eps: f64,
    tr_frames: &HashMap<u32, (usize, usize)>,
    gt_frames: &HashMap<u32, (usize, usize)>,
) -> [f64; 4] {
    let index = |ids: &[u64]| {
        let mut map: HashMap<u64, usize> = HashMap::new();
        let idx: Vec<usize> = ids
            .iter()
            .map(|id| {
                let n = map.len();
                *map.entry(*id).or_insert(n)
            })
            .collect();
        (idx, map.len())
    };
    let (k_of, nk) = index(true_id);
    let (l_of, nl) = index(track_id);
    let mut len_k = vec![0usize; nk];
    let mut len_l = vec![0usize; nl];
    k_of.iter().for_each(|&k| len_k[k] += 1);
    l_of.iter().for_each(|&l| len_l[l] += 1);
    // Per pair: frames within ε (count, summed distance) — and frames both present.
    let mut within: HashMap<(usize, usize), (usize, f64)> = HashMap::new();
    let mut frames_of_l: Vec<HashSet<u32>> = vec![HashSet::new(); nl];
    for (r, &l) in l_of.iter().enumerate() {
        frames_of_l[l].insert(tracks.rows[r].frame);
    }
    for (&f, &(ga, gb)) in gt_frames {
        let Some(&(a, b)) = tr_frames.get(&f) else { continue };
        let pts: Vec<[f64; 3]> = tracks.rows[a..b].iter().map(|p| p.xyz()).collect();
        let Some(t) = tree(&pts) else { continue };
        for (g, p) in truth.rows.iter().enumerate().take(gb).skip(ga) {
            for h in t.query(&p.xyz()).within::<SquaredEuclidean<f64>>(eps * eps).unsorted().execute() {
                let e = within.entry((k_of[g], l_of[a + h.item as usize])).or_insert((0, 0.0));
                e.0 += 1;
                e.1 += h.distance.sqrt().min(eps);
            }
        }
    }
    let mut frames_of_k: Vec<Vec<u32>> = vec![Vec::new(); nk];
    for (g, &k) in k_of.iter().enumerate() {
        frames_of_k[k].push(truth.rows[g].frame);
    }
    let mut edges: Vec<Vec<(usize, f64, usize)>> = vec![Vec::new(); nk];
    for (&(k, l), &(n_in, dist)) in &within {
        let shared = frames_of_k[k].iter().filter(|f| frames_of_l[l].contains(f)).count();
        let cost = eps * (len_k[k] + len_l[l]) as f64
            - (2.0 * eps * n_in as f64 - dist)
            - eps * (shared - n_in) as f64;
        if cost < eps * len_k[k] as f64 {
            edges[k].push((l, cost, n_in));
        }
    }
    let mut p = Problem::new(nl + nk);
    for (k, list) in edges.iter().enumerate() {
        p.push_row(
            list.iter().map(|&(l, c, _)| (l, c)).chain(std::iter::once((nl + k, eps * len_k[k] as f64))),
        );
    }
    let Some(sol) = assign::solve(&p) else { return [0.0; 4] };
    let d_x0 = eps * truth.len() as f64;
    let d_xy = sol.cost;
    let mut paired_l = vec![false; nl];
    let mut tp = 0usize;
    let mut tp_tracks = 0usize;
    for (k, &c) in sol.row_to_col.iter().enumerate() {
        if c < nl {
            paired_l[c] = true;
            tp_tracks += 1;
            tp += edges[k].iter().find(|e| e.0 == c).map_or(0, |e| e.2);
        }
    }
    let d_y0: f64 = (0..nl).filter(|&l| !paired_l[l]).map(|l| eps * len_l[l] as f64).sum();
    let alpha = 1.0 - d_xy / d_x0;
    let beta = (d_x0 - d_xy) / (d_x0 + d_y0);
    let (fn_, fp) = (truth.len() - tp, tracks.len() - tp);
    let jsc = tp as f64 / (tp + fn_ + fp) as f64;
    let fp_tracks = nl - tp_tracks;
    let fn_tracks = nk - tp_tracks;
    let jsc_t = tp_tracks as f64 / (tp_tracks + fn_tracks + fp_tracks) as f64;
    [alpha, beta, jsc, jsc_t]
}

/// The best possible frame-to-frame linking of the true positions (module doc).
pub fn best_possible(truth: &Positions) -> Result<BestPossible, ScoreError> {
    let true_id = ids(truth, "truth")?;
    let frames: Vec<(u32, usize, usize)> = {
        let mut start = 0;
        truth
            .frames()
            .map(|(f, rows)| {
                start += rows.len();
                (f, start - rows.len(), start)
            })
            .collect()
    };
    let mut pos: HashMap<(u32, u64), usize> = HashMap::new();
    for (g, p) in truth.rows.iter().enumerate() {
        pos.insert((p.frame, true_id[g]), g);
    }
    let mut max_step = [0.0f64; 2];
    for w in frames.windows(2) {
        for (g, p) in truth.rows.iter().enumerate().take(w[1].2).skip(w[1].1) {
            if let Some(&h) = pos.get(&(w[0].0, true_id[g])) {
                let s = p.species.index();
                let d = (0..3).map(|c| (p.xyz()[c] - truth.rows[h].xyz()[c]).powi(2)).sum::<f64>();
                max_step[s] = max_step[s].max(d.sqrt());
            }
        }
    }
    let gate = max_step.map(|m| (1.5 * m).max(1e-6));
    let mut out = BestPossible { gate, ..Default::default() };
    for w in frames.windows(2) {
        for sp in Species::BOTH {
            let a: Vec<usize> = (w[0].1..w[0].2).filter(|&g| truth.rows[g].species == sp).collect();
            let b: Vec<usize> = (w[1].1..w[1].2).filter(|&g| truth.rows[g].species == sp).collect();
            let bset: HashSet<u64> = b.iter().map(|&g| true_id[g]).collect();
            out.true_links += a.iter().filter(|&&g| bset.contains(&true_id[g])).count();
            let pts: Vec<[f64; 3]> = b.iter().map(|&g| truth.rows[g].xyz()).collect();
            let Some(t) = tree(&pts) else { continue };
            let g2 = gate[sp.index()].powi(2);
            let edges: Vec<(usize, usize, f64)> = a
                .iter()
                .enumerate()
                .flat_map(|(i, &g)| {
                    let hits = t
                        .query(&truth.rows[g].xyz())
                        .within::<SquaredEuclidean<f64>>(g2)
                        .unsorted()
                        .execute();
                    hits.into_iter().map(move |h| (i, h.item as usize, h.distance))
                })
                .collect();
            let (links, _) = assign::link_pairs(a.len(), b.len(), &edges, g2, None);
            out.correct += links.iter().filter(|&&(i, j, _)| true_id[a[i]] == true_id[b[j]]).count();
        }
    }
    out.fraction = ratio(out.correct, out.true_links);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::table::Particle;

    fn pt(frame: u32, x: f64, id: u64) -> Particle {
        let mut p = Particle::new(frame, [x, 0.0, 0.0], 4.0, Species::Small);
        p.particle = Some(id);
        p
    }

    fn settings() -> ScoreSettings {
        ScoreParams { tolerance: 0.5, gate: None }.validate().unwrap()
    }

    #[test]
    fn perfect_tracks_score_one() {
        let truth = Positions::new((0..5).flat_map(|f| [pt(f, 0.0, 1), pt(f, 10.0, 2)]).collect());
        let mut tracks = truth.clone();
        tracks.rows.iter_mut().for_each(|p| p.particle = Some(p.particle.unwrap() + 100));
        let s = score_links(&tracks, &truth, &settings()).unwrap();
        assert_eq!((s.reference_links, s.correct_links, s.false_links), (8, 8, 0));
        assert_eq!([s.correct_fraction, s.completeness, s.covered_first_to_last], [1.0; 3]);
        assert_eq!([s.alpha, s.beta, s.jaccard_detections, s.jaccard_tracks], [1.0; 4]);
    }

    #[test]
    fn a_swap_scores_as_derived_by_hand() {
        // Two particles at x = 0 and x = 10 over 4 frames; the tracks swap identities at frame 2.
        let truth = Positions::new((0..4).flat_map(|f| [pt(f, 0.0, 1), pt(f, 10.0, 2)]).collect());
        let tracks = Positions::new(
            (0..4)
                .flat_map(|f| [pt(f, 0.0, if f < 2 { 7 } else { 8 }), pt(f, 10.0, if f < 2 { 8 } else { 7 })])
                .collect(),
        );
        let s = score_links(&tracks, &truth, &settings()).unwrap();
        assert_eq!((s.reference_links, s.track_links, s.correct_links, s.false_links), (6, 6, 4, 2));
        assert!((s.completeness - 0.5).abs() < 1e-12 && s.covered_first_to_last == 0.0);
        // Each true track pairs with a track sharing 2 of 4 frames: d = 2ε each, d(X, ∅) = 8ε.
        assert!((s.alpha - 0.5).abs() < 1e-12 && (s.beta - 0.5).abs() < 1e-12, "{s:?}");
        assert!((s.jaccard_detections - 1.0 / 3.0).abs() < 1e-12 && s.jaccard_tracks == 1.0, "{s:?}");
    }

    #[test]
    fn a_spurious_track_lowers_beta_not_alpha() {
        let truth = Positions::new(vec![pt(0, 0.0, 1), pt(1, 0.1, 1)]);
        let tracks = Positions::new(vec![pt(0, 0.0, 5), pt(0, 30.0, 6), pt(1, 0.1, 5), pt(1, 30.0, 6)]);
        let s = score_links(&tracks, &truth, &settings()).unwrap();
        assert!((s.alpha - 1.0).abs() < 1e-12, "{s:?}");
        assert!((s.beta - 0.5).abs() < 1e-12 && (s.jaccard_detections - 0.5).abs() < 1e-12, "{s:?}");
        assert!((s.jaccard_tracks - 0.5).abs() < 1e-12 && s.false_links == 1, "{s:?}");
    }

    #[test]
    fn best_possible_takes_the_cheaper_crossing() {
        // Identity costs 2·2.1² = 8.82 mm², the swap 2·1.9² = 7.22 mm²: the optimum is wrong twice.
        let truth = Positions::new(vec![pt(0, 0.0, 1), pt(0, 4.0, 2), pt(1, 2.1, 1), pt(1, 1.9, 2)]);
        let b = best_possible(&truth).unwrap();
        assert_eq!((b.true_links, b.correct), (2, 0));
        let truth = Positions::new(vec![pt(0, 0.0, 1), pt(0, 4.0, 2), pt(1, 1.9, 1), pt(1, 2.1, 2)]);
        assert_eq!(best_possible(&truth).unwrap().fraction, 1.0);
    }

    #[test]
    fn bad_tables_are_named() {
        let truth = Positions::new(vec![pt(0, 0.0, 1)]);
        let mut no_id = truth.clone();
        no_id.rows[0].particle = None;
        let e = score_links(&no_id, &truth, &settings()).unwrap_err().to_string();
        assert!(e.contains("tracks") && e.contains("row 1") && e.contains("particle"), "{e}");
        let twice = Positions::new(vec![pt(0, 0.0, 1), pt(0, 5.0, 1)]);
        let e = score_links(&truth, &twice, &settings()).unwrap_err().to_string();
        assert!(e.contains("truth") && e.contains("row 2") && e.contains("twice"), "{e}");
        let e = ScoreParams { tolerance: 0.0, gate: None }.validate().unwrap_err().to_string();
        assert!(e.contains("tolerance"), "{e}");
    }
}
