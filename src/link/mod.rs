//! Linking per-cycle positions into tracks.
//!
//! For each pair of consecutive cycles and each species separately (species never change along a
//! track): candidate pairs within a search radius from a kd-tree of the new cycle's detections;
//! connected components of the candidate graph; each component solved as a linear assignment problem
//! with an explicit no-link cost (TrackMate / Jaqaman et al. 2008 augmented matrix, stored sparsely,
//! see [`assign`]); components solved in parallel. Optional: a predictor from each track's previous
//! displacement, gap closing over `memory` cycles, and removal of a global drift and height-linear
//! shear offset (fitted to the links, iterated).
//!
//! Costs. A track last seen `Δt` cycles ago with predicted position p and a detection y cost
//! |y − p|²/Δt (the diffusive log-likelihood); they are candidates when that cost is ≤ R². Ending a
//! track or starting one costs 0.6 R² each, so any lone candidate pair is linked, and breaking a pair
//! at the rim of the search radius costs 0.2 R² more than keeping it.
//!
//! Ambiguity. A component is ambiguous when a different set of links costs at most
//! `ambiguity · R²` more than the optimum (checked by forbidding each chosen link in turn and
//! re-solving, for components up to [`AMBIGUITY_CHECK_NODES`] nodes; in larger ones only the
//! alternatives that change one or two links are priced, which can miss longer exchange cycles).
//!
//! Frame numbers with no rows (a gap in `frame`) are not an error: they are cycles without
//! detections, bridged only when `memory` is large enough, and reported in a warning.

pub mod assign;

use crate::table::{Particle, Positions, Species};
use indicatif::ProgressBar;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use std::num::NonZeroUsize;

/// Share of uncertain links above which linking warns: below it, the few near-ties change the
/// statistics less than the detection noise does, and they are a count in the report.
const UNCERTAIN_LINKS_WARN: f64 = 0.01;

/// Components up to this many nodes (tracks + detections) get the ambiguity check.
pub const AMBIGUITY_CHECK_NODES: usize = 64;
/// Candidates kept per track (the nearest), so a search radius far beyond the spacing cannot make
/// the candidate lists, and memory, grow with the square of the particle count.
pub const MAX_CANDIDATES: NonZeroUsize = NonZeroUsize::new(24).unwrap();
/// Cost of ending or starting a track, in units of R².
const NO_LINK: f64 = 0.6;
/// Drift re-estimation rounds per pair of cycles, and the change (mm) that counts as converged.
const DRIFT_ROUNDS: usize = 8;
const DRIFT_TOL_MM: f64 = 1e-3;
/// Fewest links to fit a drift model to.
const DRIFT_MIN_LINKS: usize = 8;

/// Errors from settings or input positions. Rows are counted from 1 (data rows, after the header).
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("the positions table is empty: nothing to link")]
    Empty,
    #[error("row {row}: `{column}` is not a finite number ({value})")]
    NotFinite { row: usize, column: &'static str, value: f64 },
    #[error("row {row}: diameter must be > 0 mm, got {value}")]
    BadDiameter { row: usize, value: f64 },
    #[error("row {row}: frame {frame} comes after frame {previous}: rows must be sorted by frame")]
    FramesOutOfOrder { row: usize, frame: u32, previous: u32 },
}

/// How each component is solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Optimal linear assignment (the default).
    #[default]
    Assignment,
    /// Greedy nearest neighbour: cheapest pair first, one-to-one (the naive baseline, and the
    /// fallback for oversized components).
    Greedy,
}

/// Linking parameters (the pipeline's `[link]` table); turn them into [`LinkSettings`] with
/// [`LinkParams::validate`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinkParams {
    /// Search radius R in mm, both species. `None`: 0.6 × each species' median diameter.
    pub search_radius: Option<f64>,
    /// Cycles a track may go undetected and still be continued.
    pub memory: u32,
    /// Predict each track's position from its previous displacements (drift removed; exponential
    /// average with weight ½ on the latest).
    pub predict: bool,
    /// Fit and remove a global drift plus shear offset (affine in height) per pair of cycles.
    pub drift: bool,
    pub method: Method,
    /// Components with more nodes than this are linked greedily (and reported). In a dense 3D
    /// packing a search radius near the spacing joins a whole species into one component (4,975
    /// nodes in the demo): the sparse solver takes it in milliseconds, greedy linking lost 6 points.
    pub max_component: usize,
    /// Near-equal margin for the ambiguity warning, in units of R².
    pub ambiguity: f64,
}

impl Default for LinkParams {
    fn default() -> Self {
        Self {
            search_radius: None,
            memory: 2,
            predict: false,
            drift: false,
            method: Method::Assignment,
            max_component: 50_000,
            ambiguity: 0.1,
        }
    }
}

impl LinkParams {
    pub fn validate(self) -> Result<LinkSettings, crate::settings::Invalid> {
        use crate::settings;
        if let Some(r) = self.search_radius {
            settings::positive("search_radius", r)?;
        }
        settings::fraction("ambiguity", self.ambiguity, false, false)?;
        settings::at_least("max_component", self.max_component, 2)?;
        Ok(LinkSettings(self))
    }
}

/// Validated linking settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LinkSettings(LinkParams);

impl LinkSettings {
    pub fn params(&self) -> &LinkParams {
        &self.0
    }
}

/// The drift model of one pair of cycles: per-cycle displacement `offset + shear · z` (mm).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Drift {
    /// Displacement per cycle at z = 0, mm.
    pub offset: [f64; 3],
    /// Change of the displacement per cycle with height, mm per mm.
    pub shear: [f64; 3],
}

impl Drift {
    pub fn at(&self, z: f64) -> [f64; 3] {
        std::array::from_fn(|c| self.offset[c] + self.shear[c] * z)
    }
}

/// Counters of one linking run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LinkStats {
    pub frames: usize,
    pub tracks: usize,
    pub links: usize,
    /// Links that bridge at least one cycle without a detection.
    pub gap_links: usize,
    /// Components with at least one candidate pair.
    pub components: usize,
    pub ambiguous: usize,
    /// Detections in ambiguous components.
    pub ambiguous_detections: usize,
    /// Chosen links with a near-equal alternative (another set of links without them costs at most
    /// `ambiguity · R²` more): the links that are uncertain.
    pub uncertain_links: usize,
    /// Detections with at least one candidate track.
    pub candidate_detections: usize,
    /// Track predictions whose candidate list was cut to the [`MAX_CANDIDATES`] nearest.
    pub capped_candidates: usize,
    /// Components over `max_component`, linked greedily.
    pub oversized: usize,
    pub largest_component: usize,
    /// Search radius used for [small, large], mm.
    pub radius: [f64; 2],
    /// Drift model fitted per pair of cycles (keyed by the later frame), when drift removal is on.
    pub drift: Vec<(u32, Drift)>,
}

/// Tracks (the input rows with `particle` set, same order), warnings for the user, and counters.
#[derive(Debug, Clone)]
pub struct Linked {
    pub tracks: Positions,
    pub warnings: Vec<String>,
    pub stats: LinkStats,
}

#[derive(Debug, Clone)]
struct Track {
    id: u64,
    /// Last position, advanced by the drift model through cycles it was not seen.
    pos: [f64; 3],
    /// Own displacement per cycle (drift removed), averaged, for the predictor.
    vel: [f64; 3],
    has_vel: bool,
    last_frame: u32,
}

fn d2(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|c| (a[c] - b[c]).powi(2)).sum()
}

fn check_input(positions: &Positions) -> Result<(), LinkError> {
    if positions.is_empty() {
        return Err(LinkError::Empty);
    }
    let mut previous = 0;
    for (k, p) in positions.rows.iter().enumerate() {
        let row = k + 1;
        for (column, value) in [("x", p.x), ("y", p.y), ("z", p.z), ("diameter", p.diameter)] {
            if !value.is_finite() {
                return Err(LinkError::NotFinite { row, column, value });
            }
        }
        if p.diameter <= 0.0 {
            return Err(LinkError::BadDiameter { row, value: p.diameter });
        }
        if p.frame < previous {
            return Err(LinkError::FramesOutOfOrder { row, frame: p.frame, previous });
        }
        previous = p.frame;
    }
    Ok(())
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) })
}

/// One species' problem for one pair of cycles: tracks with predictions, detections, candidates.
struct Step<'a> {
    pred: Vec<[f64; 3]>,
    /// Cycles since each track was last seen.
    dt: Vec<u32>,
    dets: &'a [[f64; 3]],
    r2: f64,
}

/// Result of one species' step: `(track, detection, cost)` links and component counters.
#[derive(Default)]
struct StepOut {
    links: Vec<(usize, usize, f64)>,
    components: usize,
    ambiguous: usize,
    ambiguous_dets: usize,
    uncertain: usize,
    dets: usize,
    capped: usize,
    oversized: usize,
    largest: usize,
}

/// One solved component: links, uncertain links, oversized?, nodes, detections.
type Solved = (Vec<(usize, usize, f64)>, usize, bool, usize, usize);

struct Component {
    tracks: Vec<usize>,
    dets: Vec<usize>,
    /// (local track, local det, cost)
    edges: Vec<(usize, usize, f64)>,
}

fn find(parent: &mut [usize], mut x: usize) -> usize {
    while parent[x] != x {
        parent[x] = parent[parent[x]];
        x = parent[x];
    }
    x
}

impl Step<'_> {
    fn candidates(&self) -> Vec<Vec<(usize, f64)>> {
        if self.dets.is_empty() {
            return vec![Vec::new(); self.pred.len()];
        }
        // ImmutableKdTree: built once per cycle; unlike `add` it accepts repeated coordinates.
        let tree: ImmutableKdTree<f64, 3> = match ImmutableKdTree::new_from_slice(self.dets) {
            Ok(t) => t,
            Err(_) => return self.candidates_brute(),
        };
        self.pred
            .par_iter()
            .zip(&self.dt)
            .with_min_len(256)
            .map(|(p, &dt)| {
                let dt = dt as f64;
                let found = tree
                    .query(p)
                    .nearest_n::<SquaredEuclidean<f64>>(MAX_CANDIDATES)
                    .within(self.r2 * dt)
                    .unsorted()
                    .execute();
                found.into_iter().map(|hit| (hit.item as usize, hit.distance / dt)).collect()
            })
            .collect()
    }

    /// Only when the tree cannot be built (more than 2³² detections in a cycle).
    fn candidates_brute(&self) -> Vec<Vec<(usize, f64)>> {
        self.pred
            .iter()
            .zip(&self.dt)
            .map(|(p, &dt)| {
                let dt = dt as f64;
                (0..self.dets.len())
                    .map(|j| (j, d2(*p, self.dets[j]) / dt))
                    .filter(|&(_, c)| c <= self.r2)
                    .take(MAX_CANDIDATES.get())
                    .collect()
            })
            .collect()
    }

    fn components(&self, cand: &[Vec<(usize, f64)>]) -> Vec<Component> {
        let (n, m) = (self.pred.len(), self.dets.len());
        let mut parent: Vec<usize> = (0..n + m).collect();
        for (i, list) in cand.iter().enumerate() {
            for &(j, _) in list {
                let (a, b) = (find(&mut parent, i), find(&mut parent, n + j));
                if a != b {
                    parent[a.max(b)] = a.min(b);
                }
            }
        }
        let mut index = vec![usize::MAX; n + m];
        let mut local = vec![0usize; n + m];
        let mut comps: Vec<Component> = Vec::new();
        for (i, list) in cand.iter().enumerate() {
            if list.is_empty() {
                continue;
            }
            let root = find(&mut parent, i);
            if index[root] == usize::MAX {
                index[root] = comps.len();
                comps.push(Component { tracks: Vec::new(), dets: Vec::new(), edges: Vec::new() });
            }
            let c = &mut comps[index[root]];
            local[i] = c.tracks.len();
            c.tracks.push(i);
        }
        for j in 0..m {
            let root = find(&mut parent, n + j);
            if index[root] != usize::MAX {
                let c = &mut comps[index[root]];
                local[n + j] = c.dets.len();
                c.dets.push(j);
            }
        }
        for (i, list) in cand.iter().enumerate() {
            for &(j, cost) in list {
                let root = find(&mut parent, i);
                comps[index[root]].edges.push((local[i], local[n + j], cost));
            }
        }
        comps
    }

    fn run(&self, settings: &LinkParams) -> StepOut {
        let cand = self.candidates();
        let capped = cand.iter().filter(|c| c.len() >= MAX_CANDIDATES.get()).count();
        let comps = self.components(&cand);
        let margin = settings.ambiguity * self.r2;
        let solved: Vec<Solved> = comps
            .par_iter()
            .with_min_len(16)
            .map(|c| {
                let size = c.tracks.len() + c.dets.len();
                let oversized = size > settings.max_component;
                let (local, best) = if settings.method == Method::Greedy || oversized {
                    (greedy(c.tracks.len(), c.dets.len(), &c.edges), 0.0)
                } else {
                    optimal(c, self.r2, None)
                };
                let uncertain = if settings.method == Method::Assignment && !oversized && size > 2 {
                    if size > AMBIGUITY_CHECK_NODES {
                        locally_uncertain(c, self.r2, margin, &local)
                    } else {
                        uncertain_links(c, self.r2, best + margin, &local)
                    }
                } else {
                    0
                };
                let links = local.into_iter().map(|(i, j, w)| (c.tracks[i], c.dets[j], w)).collect();
                (links, uncertain, oversized, size, c.dets.len())
            })
            .collect();
        let mut out = StepOut { components: solved.len(), capped, ..Default::default() };
        for (links, uncertain, over, size, dets) in solved {
            out.links.extend(links);
            let amb = uncertain > 0;
            out.ambiguous += amb as usize;
            out.ambiguous_dets += if amb { dets } else { 0 };
            out.uncertain += uncertain;
            out.dets += dets;
            out.oversized += over as usize;
            out.largest = out.largest.max(size);
        }
        out
    }
}

/// Optimal links of a component (see [`assign::link_pairs`]).
fn optimal(c: &Component, r2: f64, forbid: Option<(usize, usize)>) -> (Vec<(usize, usize, f64)>, f64) {
    assign::link_pairs(c.tracks.len(), c.dets.len(), &c.edges, NO_LINK * r2, forbid)
}

/// Chosen links whose forbidding leaves an assignment costing at most `limit`.
fn uncertain_links(c: &Component, r2: f64, limit: f64, links: &[(usize, usize, f64)]) -> usize {
    links.iter().filter(|&&(i, j, _)| optimal(c, r2, Some((i, j))).1 <= limit).count()
}

/// Alternatives to the chosen links that change one or two of them: a track or a detection taking
/// another free or linked partner, or a link broken; the chosen links that an alternative costing
/// at most `margin` more would change are uncertain.
fn locally_uncertain(c: &Component, r2: f64, margin: f64, links: &[(usize, usize, f64)]) -> usize {
    let (n, m) = (c.tracks.len(), c.dets.len());
    let mut det_of = vec![usize::MAX; n];
    let mut track_of = vec![usize::MAX; m];
    let mut cost_of = vec![0.0; n];
    for &(i, j, w) in links {
        det_of[i] = j;
        track_of[j] = i;
        cost_of[i] = w;
    }
    let edge: std::collections::HashMap<(usize, usize), f64> =
        c.edges.iter().map(|&(i, j, w)| ((i, j), w)).collect();
    let break_cost = 2.0 * NO_LINK * r2;
    // Per track: its link has a near-equal alternative.
    let mut unsure = vec![false; n];
    for &(i, _, w) in links {
        if break_cost - w <= margin {
            unsure[i] = true;
        }
    }
    for &(i, j2, w2) in &c.edges {
        let (j, i2) = (det_of[i], track_of[j2]);
        if j == j2 {
            continue;
        }
        // Track i takes detection j2 instead of its own (or instead of starting nothing).
        let base = if j == usize::MAX { 0.0 } else { cost_of[i] };
        let delta = match i2 {
            // j2 was free: i moves and its old detection starts a track, or i had none.
            usize::MAX => w2 - base - if j == usize::MAX { break_cost } else { 0.0 },
            // j2 belonged to i2: swap partners if i2 can take j, else i2 ends.
            _ => {
                let lost = cost_of[i2];
                match (j != usize::MAX).then(|| edge.get(&(i2, j))).flatten() {
                    Some(&w) => w2 + w - base - lost,
                    None if j == usize::MAX => w2 - lost,
                    None => w2 - base - lost + break_cost,
                }
            }
        };
        if delta <= margin {
            if j != usize::MAX {
                unsure[i] = true;
            }
            if i2 != usize::MAX {
                unsure[i2] = true;
            }
        }
    }
    unsure.iter().filter(|&&u| u).count()
}

fn greedy(n: usize, m: usize, edges: &[(usize, usize, f64)]) -> Vec<(usize, usize, f64)> {
    let mut order: Vec<&(usize, usize, f64)> = edges.iter().collect();
    order.sort_by(|a, b| a.2.total_cmp(&b.2));
    let (mut used_t, mut used_d) = (vec![false; n], vec![false; m]);
    let mut out = Vec::new();
    for &&(i, j, w) in &order {
        if !used_t[i] && !used_d[j] {
            used_t[i] = true;
            used_d[j] = true;
            out.push((i, j, w));
        }
    }
    out
}

/// Least-squares fit of per-cycle displacement = offset + shear·z, trimmed of outliers (wrong
/// links) by a median/MAD cut over three rounds.
fn fit_drift(samples: &[(f64, [f64; 3])]) -> Option<Drift> {
    if samples.len() < DRIFT_MIN_LINKS {
        return None;
    }
    let mut keep: Vec<bool> = vec![true; samples.len()];
    let mut drift = Drift::default();
    for _ in 0..4 {
        let sel: Vec<&(f64, [f64; 3])> =
            samples.iter().zip(&keep).filter(|(_, k)| **k).map(|(s, _)| s).collect();
        if sel.len() < DRIFT_MIN_LINKS {
            break;
        }
        let nf = sel.len() as f64;
        let zm = sel.iter().map(|s| s.0).sum::<f64>() / nf;
        let szz: f64 = sel.iter().map(|s| (s.0 - zm).powi(2)).sum();
        for c in 0..3 {
            let dm = sel.iter().map(|s| s.1[c]).sum::<f64>() / nf;
            let szd: f64 = sel.iter().map(|s| (s.0 - zm) * (s.1[c] - dm)).sum();
            // Too little height spread to see a shear: fit a translation only.
            let b = if szz > 1e-6 * nf { szd / szz } else { 0.0 };
            drift.shear[c] = b;
            drift.offset[c] = dm - b * zm;
        }
        let res: Vec<f64> = samples.iter().map(|s| d2(s.1, drift.at(s.0)).sqrt()).collect();
        let med = median(res.clone())?;
        let mad = median(res.iter().map(|r| (r - med).abs()).collect())?;
        let cut = med + 3.0 * 1.4826 * mad + 1e-9;
        keep = res.iter().map(|&r| r <= cut).collect();
    }
    Some(drift)
}

/// Link `positions` into tracks. Rows keep their order; `particle` is overwritten.
pub fn link(positions: &Positions, settings: &LinkSettings, bar: &ProgressBar) -> Result<Linked, LinkError> {
    check_input(positions)?;
    let s = settings.params();
    let mut warnings = Vec::new();
    let radius: [f64; 2] = Species::BOTH.map(|sp| {
        s.search_radius.unwrap_or_else(|| {
            let d = positions.rows.iter().filter(|p| p.species == sp).map(|p| p.diameter).collect();
            0.6 * median(d).unwrap_or(1.0)
        })
    });
    let frames: Vec<(u32, &[Particle])> = positions.frames().collect();
    let missing: u64 = frames.windows(2).map(|w| (w[1].0 - w[0].0 - 1) as u64).sum();
    if missing > 0 {
        let gaps: Vec<String> = frames
            .windows(2)
            .filter(|w| w[1].0 > w[0].0 + 1)
            .take(5)
            .map(|w| {
                if w[1].0 == w[0].0 + 2 {
                    format!("{}", w[0].0 + 1)
                } else {
                    format!("{}–{}", w[0].0 + 1, w[1].0 - 1)
                }
            })
            .collect();
        warnings.push(format!(
            "{missing} frame number(s) have no rows (e.g. {}): treated as cycles without detections; tracks \
             continue across them only within --memory {} cycle(s)",
            gaps.join(", "),
            s.memory
        ));
    }
    bar.set_length(frames.len() as u64);
    let mut rows = positions.rows.clone();
    let mut stats = LinkStats { frames: frames.len(), radius, ..Default::default() };
    let mut active: [Vec<Track>; 2] = [Vec::new(), Vec::new()];
    let mut next_id: u64 = 0;
    let mut drift = Drift::default();
    let mut not_converged = 0usize;
    let mut no_fit = 0usize;
    let mut row0 = 0usize;
    for (f_idx, &(frame, chunk)) in frames.iter().enumerate() {
        // Per species: detection coordinates and their row numbers.
        let mut dets: [Vec<[f64; 3]>; 2] = [Vec::new(), Vec::new()];
        let mut det_rows: [Vec<usize>; 2] = [Vec::new(), Vec::new()];
        for (k, p) in chunk.iter().enumerate() {
            dets[p.species.index()].push(p.xyz());
            det_rows[p.species.index()].push(row0 + k);
        }
        row0 += chunk.len();
        // Tracks unseen for more than `memory` cycles (e.g. across missing frame numbers) end here.
        for tracks in active.iter_mut() {
            tracks.retain(|t| frame - t.last_frame <= s.memory + 1);
        }
        let cycles = if f_idx == 0 { 1.0 } else { (frame - frames[f_idx - 1].0) as f64 };
        let base: [Vec<[f64; 3]>; 2] = std::array::from_fn(|sp| {
            active[sp]
                .iter()
                .map(|t| {
                    let age = (frame - t.last_frame) as f64;
                    std::array::from_fn(|c| t.pos[c] + if s.predict { t.vel[c] * age } else { 0.0 })
                })
                .collect()
        });
        let mut outs: [StepOut; 2] = [StepOut::default(), StepOut::default()];
        let rounds = if s.drift && f_idx > 0 { DRIFT_ROUNDS } else { 1 };
        let mut fitted = false;
        for round in 0..rounds {
            for sp in 0..2 {
                let step = Step {
                    pred: base[sp]
                        .iter()
                        .map(|b| {
                            let d = drift.at(b[2]);
                            std::array::from_fn(|c| b[c] + if s.drift { d[c] * cycles } else { 0.0 })
                        })
                        .collect(),
                    dt: active[sp].iter().map(|t| frame - t.last_frame).collect(),
                    dets: &dets[sp],
                    r2: radius[sp] * radius[sp],
                };
                outs[sp] = step.run(s);
            }
            if !s.drift || f_idx == 0 {
                break;
            }
            // Fit to links of tracks seen in the previous cycle: their displacement is one step.
            let prev_frame = frames[f_idx - 1].0;
            let samples: Vec<(f64, [f64; 3])> = (0..2)
                .flat_map(|sp| {
                    let (base, act, d) = (&base[sp], &active[sp], &dets[sp]);
                    outs[sp].links.iter().filter(move |l| act[l.0].last_frame == prev_frame).map(
                        move |&(i, j, _)| {
                            (base[i][2], std::array::from_fn(|c| (d[j][c] - base[i][c]) / cycles))
                        },
                    )
                })
                .collect();
            let Some(fit) = fit_drift(&samples) else {
                no_fit += 1;
                break;
            };
            fitted = true;
            let (zlo, zhi) = samples.iter().fold((f64::MAX, f64::MIN), |(a, b), s| (a.min(s.0), b.max(s.0)));
            let change = d2(fit.at(zlo), drift.at(zlo)).sqrt().max(d2(fit.at(zhi), drift.at(zhi)).sqrt());
            drift = fit;
            if change < DRIFT_TOL_MM {
                break;
            }
            if round + 1 == rounds {
                not_converged += 1;
            }
        }
        if fitted {
            stats.drift.push((frame, drift));
        }
        for sp in 0..2 {
            let out = &outs[sp];
            stats.components += out.components;
            stats.ambiguous += out.ambiguous;
            stats.ambiguous_detections += out.ambiguous_dets;
            stats.uncertain_links += out.uncertain;
            stats.candidate_detections += out.dets;
            stats.oversized += out.oversized;
            stats.capped_candidates += out.capped;
            stats.largest_component = stats.largest_component.max(out.largest);
            let mut det_track = vec![usize::MAX; dets[sp].len()];
            for &(i, j, _) in &out.links {
                det_track[j] = i;
            }
            let mut linked = vec![false; active[sp].len()];
            let mut new_tracks = Vec::new();
            for (j, &row) in det_rows[sp].iter().enumerate() {
                let y = dets[sp][j];
                let id = if det_track[j] != usize::MAX {
                    let i = det_track[j];
                    linked[i] = true;
                    let t = &mut active[sp][i];
                    let age = (frame - t.last_frame) as f64;
                    stats.links += 1;
                    stats.gap_links += (age > 1.0) as usize;
                    let d = drift.at(t.pos[2]);
                    let drifted: [f64; 3] =
                        std::array::from_fn(|c| t.pos[c] + if s.drift { d[c] * cycles } else { 0.0 });
                    // Average with the previous estimate: a single noisy step would double the
                    // prediction error of a random walk.
                    let w = if t.has_vel { 0.5 } else { 1.0 };
                    t.vel = std::array::from_fn(|c| w * (y[c] - drifted[c]) / age + (1.0 - w) * t.vel[c]);
                    t.has_vel = true;
                    t.pos = y;
                    t.last_frame = frame;
                    t.id
                } else {
                    let id = next_id;
                    next_id += 1;
                    new_tracks.push(Track { id, pos: y, vel: [0.0; 3], has_vel: false, last_frame: frame });
                    id
                };
                rows[row].particle = Some(id);
            }
            let mut kept = Vec::with_capacity(active[sp].len() + new_tracks.len());
            for (i, mut t) in active[sp].drain(..).enumerate() {
                if linked[i] {
                    kept.push(t);
                } else if frame - t.last_frame <= s.memory {
                    if s.drift {
                        let d = drift.at(t.pos[2]);
                        t.pos = std::array::from_fn(|c| t.pos[c] + d[c] * cycles);
                    }
                    kept.push(t);
                }
            }
            kept.extend(new_tracks);
            active[sp] = kept;
        }
        bar.inc(1);
    }
    stats.tracks = next_id as usize;
    if stats.links > 0 && stats.uncertain_links as f64 > UNCERTAIN_LINKS_WARN * stats.links as f64 {
        warnings.push(format!(
            "{:.2} % of links ({} of {}) are uncertain: another choice within {} R² of the best would \
             change them; steps per cycle are large for the spacing (--predict or --drift may help if the \
             motion is steady; otherwise scan more often)",
            100.0 * stats.uncertain_links as f64 / stats.links as f64,
            stats.uncertain_links,
            stats.links,
            s.ambiguity
        ));
    }
    if stats.oversized > 0 {
        warnings.push(format!(
            "{} component(s) had more than {} tracks + detections (largest {}) and were linked greedily \
             (nearest first) instead of optimally: reduce --search-radius",
            stats.oversized, s.max_component, stats.largest_component
        ));
    }
    if stats.capped_candidates > 0 {
        warnings.push(format!(
            "{} track prediction(s) had more than {MAX_CANDIDATES} detections within the search radius; only \
             the nearest {MAX_CANDIDATES} were considered: the radius is far beyond the spacing",
            stats.capped_candidates
        ));
    }
    if not_converged > 0 {
        warnings.push(format!(
            "drift estimate did not settle within {DRIFT_ROUNDS} rounds for {not_converged} pair(s) of cycles"
        ));
    }
    if no_fit > 0 {
        warnings.push(format!(
            "too few links (< {DRIFT_MIN_LINKS}) to fit the drift for {no_fit} pair(s) of cycles: previous estimate kept"
        ));
    }
    bar.finish_and_clear();
    Ok(Linked { tracks: Positions { rows }, warnings, stats })
}
