//! Linking per-cycle positions into tracks.
//!
//! For each pair of consecutive cycles and each species separately (species never change along a
//! track): candidate pairs within a search radius from a kd-tree of the new cycle's detections;
//! connected components of the candidate graph; each component solved as a linear assignment problem
//! with an explicit no-link cost (TrackMate / Jaqaman et al. 2008 augmented matrix, stored sparsely,
//! see [`assign`]); components solved in parallel. Optional: a predictor from each track's previous
//! displacement, gap closing over `memory` cycles, and removal of a drift and height-linear shear
//! offset per species (fitted to the links, iterated; the species drift apart as they segregate).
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
//! Learning. By default the motion model is measured from the data first ([`learn`]): per-axis
//! step widths (costs become the Mahalanobis distance of the step, the negative log-likelihood of a
//! Gaussian step), a search radius covering the steps with probability `coverage`, drift removal
//! when there is drift, and gap closing only when detections go missing. Every learned value is in
//! [`LinkStats::learned`]; a value the user gives overrides it.
//!
//! Link quality: per pair of cycles, the chosen links with a near-equal alternative and the
//! expected number of wrong links, Σ 1 / (1 + exp(Δ)) over the chosen links, Δ the rise of the
//! negative log-likelihood when the link is forbidden and the component re-solved (in the learned
//! model's units: Gaussian, or for heavy-tailed steps a two-Gaussian scale mixture, under which a
//! gap among large steps is less telling than the same gap among small ones), scaled to the wrong
//! links of a simulation of the pilot cycles ([`learn`]'s `calibrate`; per row in
//! [`Linked::link_wrong`]). Calibrated where spheres move independently; on dense packings, which
//! refill the places their spheres leave, a lower bound (README, Linking).
//!
//! Frame numbers with no rows (a gap in `frame`) are not an error: they are cycles without
//! detections, bridged only when `memory` is large enough, and reported in a warning.

pub mod assign;
pub mod learn;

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
    /// Search radius R in mm, both species. `None`: learned (covering the measured steps with
    /// probability `coverage`), or 0.6 × each species' median diameter without learning.
    pub search_radius: Option<f64>,
    /// Cycles a track may go undetected and still be continued. `None`: learned (0 when no
    /// detection goes missing), or 2 without learning.
    pub memory: Option<u32>,
    /// Predict each track's position from its previous displacements (drift removed; exponential
    /// average with weight ½ on the latest).
    pub predict: bool,
    /// Fit and remove a global drift plus shear offset (affine in height) per pair of cycles.
    /// `None`: learned (on when the pilot links show drift or shear), off without learning.
    pub drift: Option<bool>,
    /// Measure the motion model from the data before linking ([`learn`]).
    pub learn: bool,
    /// Probability that the learned search radius covers a step.
    pub coverage: f64,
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
            memory: None,
            predict: false,
            drift: None,
            learn: true,
            coverage: 0.9999,
            method: Method::Assignment,
            max_component: 50_000,
            ambiguity: 0.1,
        }
    }
}

impl LinkParams {
    /// Gap-closing memory without learning, and when the data cannot tell.
    pub const DEFAULT_MEMORY: u32 = 2;

    pub fn validate(self) -> Result<LinkSettings, crate::settings::Invalid> {
        use crate::settings;
        if let Some(r) = self.search_radius {
            settings::positive("search_radius", r)?;
        }
        settings::fraction("ambiguity", self.ambiguity, false, false)?;
        settings::fraction("coverage", self.coverage, true, false)?;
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
    /// Drift model [small, large] fitted per pair of cycles (keyed by the later frame), when drift
    /// removal is on.
    pub drift: Vec<(u32, [Drift; 2])>,
    /// Gap-closing memory used (given or learned).
    pub memory: u32,
    /// Drift removal used (given or learned).
    pub drift_removed: bool,
    /// The motion model learned from the data (None with `learn = false`).
    pub learned: Option<learn::Learned>,
    /// Expected number of wrong links, from the cost gaps (NaN without a learned model).
    pub expected_wrong: f64,
    /// Per pair of cycles (keyed by the later frame): links, uncertain links, expected wrong links.
    pub pairs: Vec<PairQuality>,
}

/// Link quality of one pair of cycles.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PairQuality {
    pub frame: u32,
    pub links: usize,
    pub uncertain: usize,
    pub expected_wrong: f64,
}

impl PairQuality {
    /// The expected share of its links that are wrong.
    pub fn wrong_share(&self) -> f64 {
        self.expected_wrong / self.links.max(1) as f64
    }
}

/// Tracks (the input rows with `particle` set, same order), warnings for the user, and counters.
#[derive(Debug, Clone)]
pub struct Linked {
    pub tracks: Positions,
    /// Per row of `tracks`: the estimated probability that the link to the track's previous
    /// detection is wrong (NaN for a row that starts a track, or without a learned model; 0, or the
    /// simulated share of wrong links where the gaps priced too few, for a link with no competitor
    /// in its component).
    pub link_wrong: Vec<f64>,
    pub warnings: Vec<String>,
    pub stats: LinkStats,
}

/// What one linking run found, as written out: one record for the pipeline's run records and
/// report, and the Python package's `link` (`attrs["rims"]`).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LinkReport {
    /// (`default`: the keys added after the first records were written.)
    #[serde(default)]
    pub frames: usize,
    pub tracks: usize,
    pub links: usize,
    /// Links that bridge at least one cycle without a detection.
    pub gap_links: usize,
    pub components: usize,
    /// Components with near-equal alternatives (`ambiguous` in earlier records).
    #[serde(alias = "ambiguous")]
    pub ambiguous_components: usize,
    pub ambiguous_detections: usize,
    /// Links with a near-equal alternative.
    #[serde(default)]
    pub uncertain_links: usize,
    pub oversized: usize,
    /// Search radius per species [small, large] (`radius` in earlier records).
    #[serde(alias = "radius")]
    pub search_radius_mm: [f64; 2],
    /// Gap-closing memory used (given or learned), cycles.
    #[serde(default)]
    pub memory: u32,
    /// Drift removal used (given or learned).
    #[serde(default)]
    pub drift_removed: bool,
    /// The motion model learned from the data (absent without learning).
    #[serde(default)]
    pub learned: Option<learn::Learned>,
    /// Expected number of wrong links, from the cost gaps (absent without a learned model).
    #[serde(default)]
    pub expected_wrong: Option<f64>,
    /// Per pair of cycles: links, uncertain links, expected wrong links.
    #[serde(default)]
    pub pairs: Vec<PairQuality>,
    pub warnings: Vec<String>,
}

impl Linked {
    pub fn report(&self) -> LinkReport {
        let s = &self.stats;
        LinkReport {
            frames: s.frames,
            tracks: s.tracks,
            links: s.links,
            gap_links: s.gap_links,
            components: s.components,
            ambiguous_components: s.ambiguous,
            ambiguous_detections: s.ambiguous_detections,
            uncertain_links: s.uncertain_links,
            oversized: s.oversized,
            search_radius_mm: s.radius,
            memory: s.memory,
            drift_removed: s.drift_removed,
            learned: s.learned.clone(),
            expected_wrong: s.expected_wrong.is_finite().then_some(s.expected_wrong),
            pairs: s.pairs.clone(),
            warnings: self.warnings.clone(),
        }
    }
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
    /// Per-axis weights of the squared step (1, 1, 1: Euclidean).
    w: [f64; 3],
}

impl Step<'_> {
    fn cost(&self, a: [f64; 3], b: [f64; 3]) -> f64 {
        (0..3).map(|c| self.w[c] * (a[c] - b[c]).powi(2)).sum()
    }
}

/// Result of one species' step: `(track, detection, cost)` links and component counters.
#[derive(Default)]
struct StepOut {
    links: Vec<(usize, usize, f64)>,
    /// Per link (same order): the estimated probability that it is wrong (NaN without a model; see
    /// `Linked::link_wrong` for links without a competitor).
    wrong: Vec<f64>,
    expected_wrong: f64,
    components: usize,
    ambiguous: usize,
    ambiguous_dets: usize,
    uncertain: usize,
    dets: usize,
    capped: usize,
    oversized: usize,
    largest: usize,
}

/// One solved component: links, their wrong-link probabilities, uncertain links, expected wrong
/// links, oversized?, nodes, detections.
type Solved = (Vec<(usize, usize, f64)>, Vec<f64>, usize, f64, bool, usize, usize);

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
        // The tree holds coordinates scaled by √w, so its squared distance is the weighted cost
        // and the nearest candidates are the cheapest ones (with w = 1 the coordinates as they are).
        let sw = self.w.map(f64::sqrt);
        let scale = |p: &[f64; 3]| -> [f64; 3] { std::array::from_fn(|c| p[c] * sw[c]) };
        let scaled: Vec<[f64; 3]> = self.dets.iter().map(scale).collect();
        // ImmutableKdTree: built once per cycle; unlike `add` it accepts repeated coordinates.
        let tree: ImmutableKdTree<f64, 3> = match ImmutableKdTree::new_from_slice(&scaled) {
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
                    .query(&scale(p))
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
                    .map(|j| (j, self.cost(*p, self.dets[j]) / dt))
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

    /// Solve the step; `nll` (the learned model) converts a cost gap into the rise of the negative
    /// log-likelihood, for the expected wrong links; `quality: false` skips the
    /// ambiguity and wrong-link estimates (the pilot links of [`learn`]).
    fn run(&self, settings: &LinkParams, nll: Option<&learn::SpeciesModel>, quality: bool) -> StepOut {
        let cand = self.candidates();
        let capped = cand.iter().filter(|c| c.len() >= MAX_CANDIDATES.get()).count();
        let comps = self.components(&cand);
        let margin = settings.ambiguity * self.r2;
        // The learned model's calibration by simulation applies to the real pass (the simulation
        // itself prices its links uncalibrated).
        let calibrated = quality && nll.is_some_and(|m| m.step_scale > 0.0);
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
                // Per chosen link, how much dearer the best set of links without it is.
                let gaps = if quality && settings.method == Method::Assignment && !oversized && size > 2 {
                    if size > AMBIGUITY_CHECK_NODES {
                        locally_uncertain(c, self.r2, &local)
                    } else {
                        link_gaps(c, self.r2, best, &local)
                    }
                } else {
                    Vec::new()
                };
                let uncertain = gaps.iter().filter(|&&g| g <= margin).count();
                let p: Vec<f64> = match nll {
                    Some(m) => {
                        let gap = |k: usize| {
                            gaps.get(k).map_or(0.0, |&g| 1.0 / (1.0 + m.nll_rise(local[k].2, g).exp()))
                        };
                        match (calibrated, m.uncaught_share, m.wrong_factor) {
                            (true, Some(u), _) => (0..local.len()).map(|k| (gap(k) + u).min(1.0)).collect(),
                            (true, None, Some(f)) => {
                                (0..local.len()).map(|k| (f * gap(k)).min(1.0)).collect()
                            }
                            (true, None, None) => vec![m.sim_wrong_share; local.len()],
                            _ => (0..local.len()).map(gap).collect(),
                        }
                    }
                    None => vec![f64::NAN; local.len()],
                };
                let wrong = if nll.is_some() { p.iter().filter(|x| x.is_finite()).sum() } else { 0.0 };
                let links = local.into_iter().map(|(i, j, w)| (c.tracks[i], c.dets[j], w)).collect();
                (links, p, uncertain, wrong, oversized, size, c.dets.len())
            })
            .collect();
        let mut out = StepOut { components: solved.len(), capped, ..Default::default() };
        for (links, p, uncertain, wrong, over, size, dets) in solved {
            out.links.extend(links);
            out.wrong.extend(p);
            out.expected_wrong += wrong;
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

/// Per chosen link, the extra cost of the best assignment without it.
fn link_gaps(c: &Component, r2: f64, best: f64, links: &[(usize, usize, f64)]) -> Vec<f64> {
    links.iter().map(|&(i, j, _)| (optimal(c, r2, Some((i, j))).1 - best).max(0.0)).collect()
}

/// Alternatives to the chosen links that change one or two of them: a track or a detection taking
/// another free or linked partner, or a link broken; per chosen link, the extra cost of the
/// cheapest such alternative that changes it.
fn locally_uncertain(c: &Component, r2: f64, links: &[(usize, usize, f64)]) -> Vec<f64> {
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
    // Per track: the cheapest alternative that changes its link.
    let mut gap = vec![f64::INFINITY; n];
    for &(i, _, w) in links {
        gap[i] = gap[i].min(break_cost - w);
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
        let delta = delta.max(0.0);
        if j != usize::MAX {
            gap[i] = gap[i].min(delta);
        }
        if i2 != usize::MAX {
            gap[i2] = gap[i2].min(delta);
        }
    }
    links.iter().map(|&(i, _, _)| gap[i]).collect()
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
    fit_drifts([samples, &[]]).map(|d| d[0])
}

/// The same for two groups (the species) of `(z, displacement)` samples: an offset per group and
/// one shear for both (the flow that shears the packing carries both species; segregation moves
/// them apart). A group without samples gets the other's offset.
fn fit_drifts(groups: [&[(f64, [f64; 3])]; 2]) -> Option<[Drift; 2]> {
    if groups[0].len() + groups[1].len() < DRIFT_MIN_LINKS {
        return None;
    }
    let mut keep: [Vec<bool>; 2] = groups.map(|g| vec![true; g.len()]);
    let mut drift = [Drift::default(); 2];
    for _ in 0..4 {
        let sel: [Vec<&(f64, [f64; 3])>; 2] = std::array::from_fn(|g| {
            groups[g].iter().zip(&keep[g]).filter(|(_, k)| **k).map(|(s, _)| s).collect()
        });
        let n = sel[0].len() + sel[1].len();
        if n < DRIFT_MIN_LINKS {
            break;
        }
        let mean = |g: usize, f: &dyn Fn(&(f64, [f64; 3])) -> f64| {
            sel[g].iter().map(|s| f(s)).sum::<f64>() / sel[g].len().max(1) as f64
        };
        let zm = [mean(0, &|s| s.0), mean(1, &|s| s.0)];
        let szz: f64 = (0..2).map(|g| sel[g].iter().map(|s| (s.0 - zm[g]).powi(2)).sum::<f64>()).sum();
        for c in 0..3 {
            let dm = [mean(0, &|s| s.1[c]), mean(1, &|s| s.1[c])];
            let szd: f64 =
                (0..2).map(|g| sel[g].iter().map(|s| (s.0 - zm[g]) * (s.1[c] - dm[g])).sum::<f64>()).sum();
            // Too little height spread to see a shear: fit a translation only.
            let b = if szz > 1e-6 * n as f64 { szd / szz } else { 0.0 };
            for g in 0..2 {
                drift[g].shear[c] = b;
                drift[g].offset[c] = dm[g] - b * zm[g];
            }
        }
        // A group with too few links for an offset of its own (an intruder, a few wrong links)
        // moves with the other.
        let few = |g: usize| sel[g].len() < DRIFT_MIN_LINKS;
        if few(1) && !few(0) {
            drift[1] = drift[0];
        } else if few(0) && !few(1) {
            drift[0] = drift[1];
        }
        let res: [Vec<f64>; 2] =
            std::array::from_fn(|g| groups[g].iter().map(|s| d2(s.1, drift[g].at(s.0)).sqrt()).collect());
        let all: Vec<f64> = res.iter().flatten().copied().collect();
        let med = median(all.clone())?;
        let mad = median(all.iter().map(|r| (r - med).abs()).collect())?;
        let cut = med + 3.0 * 1.4826 * mad + 1e-9;
        keep = res.map(|r| r.iter().map(|&r| r <= cut).collect());
    }
    Some(drift)
}

/// Link `positions` into tracks. Rows keep their order; `particle` is overwritten.
pub fn link(positions: &Positions, settings: &LinkSettings, bar: &ProgressBar) -> Result<Linked, LinkError> {
    check_input(positions)?;
    let s = settings.params();
    let mut warnings = Vec::new();
    let frames: Vec<(u32, &[Particle])> = positions.frames().collect();
    let diameter: [f64; 2] = Species::BOTH.map(|sp| {
        let d = positions.rows.iter().filter(|p| p.species == sp).map(|p| p.diameter).collect();
        median(d).unwrap_or(1.0)
    });
    let learned = s.learn.then(|| learn::learn(&frames, diameter, s));
    let model = |sp: usize| learned.as_ref().and_then(|l| l.species[sp]);
    let learned_all = learned.as_ref();
    let use_drift = s.drift.unwrap_or(learned.as_ref().is_some_and(|l| l.drift));
    let radius: [f64; 2] = std::array::from_fn(|sp| {
        let learned = model(sp).map(|m| if use_drift { m.radius } else { m.radius_with_drift });
        let sparse = learned_all.and_then(|l| l.sparse_radius[sp]);
        s.search_radius.or(learned).or(sparse).unwrap_or(0.6 * diameter[sp])
    });
    let weights: [[f64; 3]; 2] = std::array::from_fn(|sp| model(sp).map_or([1.0; 3], |m| m.weights()));
    let nll: [Option<learn::SpeciesModel>; 2] = std::array::from_fn(model);
    let memory = s.memory.unwrap_or(learned.as_ref().map_or(LinkParams::DEFAULT_MEMORY, |l| l.memory));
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
            memory
        ));
    }
    bar.set_length(frames.len() as u64);
    let mut rows = positions.rows.clone();
    let mut link_wrong = vec![f64::NAN; rows.len()];
    let mut stats = LinkStats {
        frames: frames.len(),
        radius,
        memory,
        drift_removed: use_drift,
        // Unknown unless every species present has a learned model.
        expected_wrong: if learned.is_some()
            && (0..2).all(|sp| model(sp).is_some() || positions.rows.iter().all(|p| p.species.index() != sp))
        {
            0.0
        } else {
            f64::NAN
        },
        ..Default::default()
    };
    let mut active: [Vec<Track>; 2] = [Vec::new(), Vec::new()];
    let mut next_id: u64 = 0;
    // Converged when the drift moves less than a twentieth of the learned step width.
    let drift_tol: [f64; 2] =
        std::array::from_fn(|sp| model(sp).map_or(DRIFT_TOL_MM, |m| DRIFT_TOL_MM.max(0.05 * m.sigma_ref())));
    // Start from each species' pilot drift, so a learned radius narrower than the drift itself
    // still finds the first links.
    let seed = |sp: usize| model(sp).map(|m| m.drift_model).filter(|_| use_drift).unwrap_or_default();
    let mut drift: [Drift; 2] = [seed(0), seed(1)];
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
            tracks.retain(|t| frame - t.last_frame <= memory + 1);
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
        // Per species (they drift apart when they segregate): iterate links ↔ drift without the
        // quality estimates, then solve once more with them.
        let prev_frame = if f_idx > 0 { Some(frames[f_idx - 1].0) } else { None };
        let rounds = if use_drift && f_idx > 0 { DRIFT_ROUNDS } else { 0 };
        let step_of = |sp: usize, drift: &Drift| Step {
            pred: base[sp]
                .iter()
                .map(|b| {
                    let d = drift.at(b[2]);
                    std::array::from_fn(|c| b[c] + if use_drift { d[c] * cycles } else { 0.0 })
                })
                .collect(),
            dt: active[sp].iter().map(|t| frame - t.last_frame).collect(),
            dets: &dets[sp],
            r2: radius[sp] * radius[sp],
            w: weights[sp],
        };
        let mut fitted = false;
        for round in 0..rounds {
            // Fit to links of tracks seen in the previous cycle: their displacement is one step.
            let samples: [Vec<(f64, [f64; 3])>; 2] = std::array::from_fn(|sp| {
                let out = step_of(sp, &drift[sp]).run(s, None, false);
                let (b, act, d) = (&base[sp], &active[sp], &dets[sp]);
                out.links
                    .iter()
                    .filter(|l| Some(act[l.0].last_frame) == prev_frame)
                    .map(|&(i, j, _)| (b[i][2], std::array::from_fn(|c| (d[j][c] - b[i][c]) / cycles)))
                    .collect()
            });
            let Some(fit) = fit_drifts([&samples[0], &samples[1]]) else {
                no_fit += 1;
                break;
            };
            fitted = true;
            let change = (0..2)
                .filter(|&sp| !samples[sp].is_empty())
                .map(|sp| {
                    let (zlo, zhi) =
                        samples[sp].iter().fold((f64::MAX, f64::MIN), |(a, b), s| (a.min(s.0), b.max(s.0)));
                    let (new, old) = (fit[sp], drift[sp]);
                    (d2(new.at(zlo), old.at(zlo)).sqrt().max(d2(new.at(zhi), old.at(zhi)).sqrt()))
                        / drift_tol[sp]
                })
                .fold(0.0, f64::max);
            drift = fit;
            if change < 1.0 {
                break;
            }
            if round + 1 == rounds {
                not_converged += 1;
            }
        }
        if fitted {
            stats.drift.push((frame, drift));
        }
        let outs: [StepOut; 2] =
            std::array::from_fn(|sp| step_of(sp, &drift[sp]).run(s, nll[sp].as_ref(), true));
        if f_idx > 0 {
            stats.pairs.push(PairQuality {
                frame,
                links: outs.iter().map(|o| o.links.len()).sum(),
                uncertain: outs.iter().map(|o| o.uncertain).sum(),
                expected_wrong: outs.iter().map(|o| o.expected_wrong).sum(),
            });
        }
        for sp in 0..2 {
            let out = &outs[sp];
            stats.components += out.components;
            stats.ambiguous += out.ambiguous;
            stats.ambiguous_detections += out.ambiguous_dets;
            stats.uncertain_links += out.uncertain;
            stats.expected_wrong += out.expected_wrong;
            stats.candidate_detections += out.dets;
            stats.oversized += out.oversized;
            stats.capped_candidates += out.capped;
            stats.largest_component = stats.largest_component.max(out.largest);
            let mut det_track = vec![usize::MAX; dets[sp].len()];
            for (k, &(i, j, _)) in out.links.iter().enumerate() {
                det_track[j] = i;
                link_wrong[det_rows[sp][j]] = out.wrong.get(k).copied().unwrap_or(f64::NAN);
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
                    let d = drift[sp].at(t.pos[2]);
                    let drifted: [f64; 3] =
                        std::array::from_fn(|c| t.pos[c] + if use_drift { d[c] * cycles } else { 0.0 });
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
                } else if frame - t.last_frame <= memory {
                    if use_drift {
                        let d = drift[sp].at(t.pos[2]);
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
    if let Some(l) = &learned {
        for (sp, m) in l.species.iter().enumerate() {
            if let Some(m) = m.filter(|m| m.capped && s.search_radius.is_none()) {
                warnings.push(format!(
                    "{} spheres: the measured steps (RMS {:.3} mm per axis) call for a search radius beyond 2 \
                     diameters; capped at {:.2} mm: steps this large cannot be linked reliably (scan more often)",
                    Species::BOTH[sp].as_str(),
                    m.sigma_ref(),
                    m.radius
                ));
            }
        }
    }
    stats.learned = learned;
    if stats.links > 0 && stats.uncertain_links as f64 > UNCERTAIN_LINKS_WARN * stats.links as f64 {
        warnings.push(format!(
            "{:.2} % of links ({} of {}) are uncertain: another choice within {} R² of the best would \
             change them; steps per cycle are large for the spacing ({})",
            100.0 * stats.uncertain_links as f64 / stats.links as f64,
            stats.uncertain_links,
            stats.links,
            s.ambiguity,
            if use_drift {
                "--predict may help if each sphere's motion is steady; otherwise scan more often"
            } else {
                "--predict or --drift may help if the motion is steady; otherwise scan more often"
            }
        ));
    }
    if stats.oversized > 0 {
        warnings.push(format!(
            "{} component(s) had more than {} tracks + detections (largest {}) and were linked greedily \
             (nearest first) instead of optimally: reduce --search-radius",
            stats.oversized, s.max_component, stats.largest_component
        ));
    }
    // A learned radius is wide on purpose (heavy-tailed steps); the cut to the nearest candidates is
    // then a count in the report, not something the user can act on.
    if stats.capped_candidates > 0 && s.search_radius.is_some() {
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
    Ok(Linked { tracks: Positions { rows }, link_wrong, warnings, stats })
}
