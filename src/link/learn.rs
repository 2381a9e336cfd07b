//! The motion model learned from the data before linking: per species, the step widths per axis,
//! whether there is a drift or shear worth removing, a search radius that covers the measured steps
//! to a stated probability, and whether detections go missing (gap closing is only switched on
//! then: with nothing missing it can only add wrong links).
//!
//! Pilot links: a few triplets of consecutive cycles, spread over the experiment, each pair linked
//! on its own by the same optimal assignment as the real pass, starting from 0.8 d (d the species'
//! median diameter) and widened while the measured steps reach the pilot's radius. Widths are
//! robust (1.4826 × MAD of the displacements after the drift fit, which trims wrong links), so the
//! few wrong pilot links do not inflate them; the radius is the larger of the Gaussian radius at the
//! coverage probability and 1.2 × the pilot steps' empirical quantile at it (heavy tails).
//!
//! Heavy tails (more than [`HEAVY_TAIL_SHARE`] of the pilot steps beyond the Gaussian radius, where a
//! Gaussian puts 1 − coverage): the core's widths then say little about the large steps, which are
//! where links get confused, and a few thousand pilot steps cannot show a 10⁻⁴ quantile. The costs
//! are then weighted by the per-axis RMS steps (the tail dominates them), and the radius also covers
//! an exponential tail fitted to the longest tenth of the pilot steps, extrapolated to the coverage;
//! the expected wrong links are priced with a two-Gaussian scale mixture fitted to the pilot steps.
//! On the rendered end-to-end series (kurtosis 6–25 per axis) the core was widest in z and the tail
//! narrowest there; core weights lost 6 links of 1,325 at 0.3 d_s against the optimal assignment.

use super::{Drift, Step, fit_drift, median};
use crate::linalg::quantile;
use crate::table::{Particle, Species};

/// Triplets of consecutive cycles linked in the pilot.
const PILOT_TRIPLETS: usize = 8;
/// Widening rounds of the pilot radius.
const PILOT_ROUNDS: usize = 3;
/// Fewest pilot steps per species to learn from; below it the defaults stay.
const MIN_STEPS: usize = 30;
/// Largest search radius, in median diameters: beyond it linking is guesswork anyway.
const MAX_RADIUS_D: f64 = 2.0;
/// Share of detections found again two cycles later, beyond which gaps are closed (when the
/// detection counts differ between cycles).
const GAP_SHARE_ON: f64 = 1e-3;
/// Smallest search radius, in median diameters: the widths of near-deterministic motion (all
/// spheres stepping alike) are the localisation noise, and so small a radius would lose every
/// link the drift estimate is a little off for; at 0.3 d no neighbour is ever within reach.
const MIN_RADIUS_D: f64 = 0.3;
/// Share of pilot steps beyond the Gaussian radius above which the steps count as heavy-tailed (at
/// least ten times the 1 − coverage a Gaussian puts there). Gaussian steps give ≤ 0.04 % (the
/// position-level sweep up to 0.6 of the spacing, wrong pilot links included); the rendered series
/// and the demo 1.6–19 %.
pub const HEAVY_TAIL_SHARE: f64 = 0.01;
/// Share of the longest pilot steps the exponential tail is fitted to.
const TAIL_FIT_SHARE: f64 = 0.1;

/// What was learned for one species.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct SpeciesModel {
    /// Pilot steps the model was measured from.
    pub steps: usize,
    /// RMS step per axis (x, y, z), mm per cycle, drift removed.
    pub sigma: [f64; 3],
    /// Median displacement per cycle (x, y, z), mm.
    pub mean_step: [f64; 3],
    /// Search radius (mm, weighted by the per-axis widths: an ellipsoid of these semi-axes ×
    /// sigma / sigma_ref).
    pub radius: f64,
    /// Share of pilot steps beyond the Gaussian radius (expected: 1 − coverage).
    pub tail_share: f64,
    /// The radius hit the cap of 2 median diameters.
    pub capped: bool,
    /// A drift or shear worth removing was seen in this species' steps.
    #[serde(default)]
    pub drift_seen: bool,
    /// The search radius (mm) the steps call for when the drift is not removed.
    pub radius_with_drift: f64,
    /// The drift model fitted to the pilot steps.
    #[serde(skip)]
    pub drift_model: Drift,
    /// RMS of the pilot steps per axis (x, y, z), mm per cycle, drift removed: the tail included.
    #[serde(default)]
    pub rms: [f64; 3],
    /// More than [`HEAVY_TAIL_SHARE`] of the steps beyond the Gaussian radius: costs weighted by
    /// `rms` instead of `sigma`, and the radius covers an exponential tail.
    #[serde(default)]
    pub heavy_tail: bool,
    /// With heavy tails, a two-Gaussian scale mixture fitted to the pilot steps' weighted squared
    /// lengths, pricing the cost gaps for the expected wrong links: (share, RMS width per axis, mm)
    /// of the core and of the wide component.
    #[serde(default)]
    pub mixture: Option<[(f64, f64); 2]>,
    /// Calibration of the expected wrong links by simulation ([`calibrate`]): the factor by which
    /// the true steps are wider than the pilot links' (which pick near, and at large steps often
    /// wrong, partners), found by matching the simulated count of next-cycle detections within half
    /// a diameter of each sphere's last position to the measured one (0: not calibrated).
    #[serde(default)]
    pub step_scale: f64,
    /// Share of wrong links when the pilot's cycles, moved by steps of the model × `step_scale`,
    /// are linked with the learned settings.
    #[serde(default)]
    pub sim_wrong_share: f64,
    /// Simulated wrong links over the cost-gap estimate of them on the same simulated cycles: the
    /// factor applied to the cost-gap estimate (None: the gaps priced too few links to scale, and
    /// each link is priced at `sim_wrong_share`).
    #[serde(default)]
    pub wrong_factor: Option<f64>,
    /// In a packing of hard spheres ([`Learned::hard_spheres`]): the share of the simulated links
    /// that are wrong beyond what their cost gaps price, added to each link's cost-gap
    /// probability instead of `wrong_factor`. In a packing the cost gaps miss most wrong links
    /// (on the rendered series 7,255 of 8,220 had a cost-gap probability below 1 %), so scaling
    /// them cannot bring back those they price at 0.
    #[serde(default)]
    pub uncaught_share: Option<f64>,
}

/// The model learned from the data (reported in full; each value a user gives overrides it).
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Learned {
    pub species: [Option<SpeciesModel>; 2],
    /// Drift or shear large enough to remove (the median step beyond five standard errors and a
    /// tenth of the step width, or its change over the height beyond ten and a fifth).
    pub drift: bool,
    /// Detections found again two or three cycles after their track's pilot link broke, per
    /// detection: the miss rate, roughly.
    pub gap_share: f64,
    /// Cycles a track may go undetected: 0 when nothing goes missing.
    pub memory: u32,
    /// The probability the search radius covers a step (the coverage asked for).
    pub coverage: f64,
    /// Pilot pairs of cycles linked.
    pub pairs: usize,
    /// Per species too sparse to learn from (a lone intruder, a few strays): the search radius its
    /// spacing allows — half the smallest distance between two of its spheres in any cycle, at most
    /// 2 median diameters — since no two of them can then reach the same sphere.
    #[serde(default)]
    pub sparse_radius: [Option<f64>; 2],
    /// The pilot's next cycles look like a packing of hard spheres (their detections do not
    /// overlap), so the calibration's simulated cycles were relaxed to keep the packing.
    #[serde(default)]
    pub hard_spheres: bool,
}

/// Half the smallest distance between two detections of one cycle, over all cycles (infinite when
/// no cycle holds two).
fn half_spacing(frames: &[Vec<[f64; 3]>]) -> f64 {
    let mut least = f64::INFINITY;
    for f in frames {
        for (i, a) in f.iter().enumerate() {
            for b in &f[i + 1..] {
                least = least.min((0..3).map(|c| (a[c] - b[c]).powi(2)).sum::<f64>().sqrt());
            }
        }
    }
    0.5 * least
}

impl SpeciesModel {
    /// Per-axis weights of the squared step, normalised to the RMS width (so an isotropic model
    /// has weights 1 and costs in mm²).
    pub fn weights(&self) -> [f64; 3] {
        let w = self.widths();
        let s2 = w.iter().map(|s| s * s).sum::<f64>() / 3.0;
        w.map(|s| s2 / (s * s).max(1e-12 * s2.max(1e-30)))
    }

    /// The per-axis widths the costs are weighted by.
    pub fn widths(&self) -> [f64; 3] {
        if self.heavy_tail { self.rms } else { self.sigma }
    }

    /// The rise of the step model's negative log-likelihood when a link of cost `cost` (weighted
    /// squared step, mm²) is replaced by one `gap` dearer: `gap / 2σ²` for a Gaussian; with a
    /// mixture, the difference of its negative log-likelihoods, so a gap among the large steps (the
    /// wide component's) weighs as little as it does there.
    pub fn nll_rise(&self, cost: f64, gap: f64) -> f64 {
        self.nll(cost + gap) - self.nll(cost)
    }

    /// The step model's negative log-likelihood (up to a constant) of a step of weighted squared
    /// length `cost` (mm²).
    pub fn nll(&self, cost: f64) -> f64 {
        match self.mixture {
            Some(mix) => mixture_nll(&mix, cost),
            None => cost / (2.0 * self.pricing_width().powi(2)),
        }
    }

    /// The RMS width of the step model the cost gaps are priced in: the core's for Gaussian steps;
    /// with heavy tails the whole distribution's, since confusions happen among the large steps.
    pub fn pricing_width(&self) -> f64 {
        let w = self.widths();
        (w.iter().map(|s| s * s).sum::<f64>() / 3.0).sqrt()
    }

    /// The RMS of the per-axis widths.
    pub fn sigma_ref(&self) -> f64 {
        (self.sigma.iter().map(|s| s * s).sum::<f64>() / 3.0).sqrt()
    }
}

/// Quantile of χ² with 3 degrees of freedom at probability `p` (bisection on the closed-form CDF).
pub fn chi2_3_quantile(p: f64) -> f64 {
    let cdf = |x: f64| {
        let s = (x / 2.0).sqrt();
        libm::erf(s) - (2.0 * x / std::f64::consts::PI).sqrt() * (-x / 2.0).exp()
    };
    let (mut lo, mut hi) = (0.0, 200.0);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if cdf(mid) < p {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// The step length exceeded with probability 1 − `coverage` under an exponential tail fitted (mean
/// excess) to the longest [`TAIL_FIT_SHARE`] of `lengths`: the 10⁻⁴ quantile lies beyond the few
/// thousand pilot steps, and the demo's steps are exponential beyond ~3 σ.
fn exponential_tail(lengths: &[f64], coverage: f64) -> f64 {
    let u = quantile(lengths, 1.0 - TAIL_FIT_SHARE);
    let over: Vec<f64> = lengths.iter().filter(|&&l| l > u).map(|l| l - u).collect();
    if over.is_empty() {
        return u;
    }
    let scale = over.iter().sum::<f64>() / over.len() as f64;
    u + scale * (TAIL_FIT_SHARE / (1.0 - coverage)).max(1.0).ln()
}

/// Negative log-likelihood (up to a constant) of a 3D step with weighted squared length `q` under a
/// scale mixture of isotropic Gaussians (share, per-axis width).
fn mixture_nll(mix: &[(f64, f64); 2], q: f64) -> f64 {
    // Shifted by the core's exponent so that neither term underflows.
    let e: Vec<f64> = mix.iter().map(|&(_, s)| -q / (2.0 * s * s)).collect();
    let top = e.iter().copied().fold(f64::MIN, f64::max);
    let sum: f64 = mix.iter().zip(&e).map(|(&(p, s), &x)| p * s.powi(-3) * (x - top).exp()).sum();
    -(top + sum.max(1e-300).ln())
}

/// A two-component scale mixture of isotropic Gaussians fitted by EM to weighted squared step
/// lengths `q` (χ²₃ × σ² each), started from the core width `core`.
fn fit_mixture(q: &[f64], core: f64) -> Option<[(f64, f64); 2]> {
    if q.len() < MIN_STEPS || core <= 0.0 {
        return None;
    }
    let mut mix: [(f64, f64); 2] = [(0.8, core), (0.2, 3.0 * core)];
    for _ in 0..200 {
        let mut acc = [(0.0, 0.0); 2];
        for &x in q {
            let e: Vec<f64> = mix.iter().map(|&(p, s)| p.ln() - 3.0 * s.ln() - x / (2.0 * s * s)).collect();
            let top = e[0].max(e[1]);
            let w: Vec<f64> = e.iter().map(|v| (v - top).exp()).collect();
            let tot = w[0] + w[1];
            for k in 0..2 {
                acc[k].0 += w[k] / tot;
                acc[k].1 += w[k] / tot * x;
            }
        }
        let old = mix;
        for k in 0..2 {
            let share = acc[k].0 / q.len() as f64;
            if share < 1e-6 {
                return None;
            }
            mix[k] = (share, (acc[k].1 / (3.0 * acc[k].0)).sqrt().max(1e-9));
        }
        if (0..2).all(|k| (mix[k].1 - old[k].1).abs() < 1e-6 * old[k].1) {
            break;
        }
    }
    if mix[0].1 > mix[1].1 {
        mix.swap(0, 1);
    }
    Some(mix)
}

/// One species' detections per frame index (consecutive entries of `frames`).
type PerFrame = Vec<Vec<[f64; 3]>>;

/// The pilot triplets: start indices into `frames` of three frames numbered f, f+1, f+2 (or pairs,
/// when no triplet exists), spread evenly.
fn pilot_starts(numbers: &[u32]) -> (Vec<usize>, bool) {
    let triplets: Vec<usize> =
        (0..numbers.len().saturating_sub(2)).filter(|&i| numbers[i + 2] == numbers[i] + 2).collect();
    let (pool, triplet) = if triplets.is_empty() {
        ((0..numbers.len().saturating_sub(1)).filter(|&i| numbers[i + 1] == numbers[i] + 1).collect(), false)
    } else {
        (triplets, true)
    };
    if pool.len() <= PILOT_TRIPLETS {
        return (pool, triplet);
    }
    let picked = (0..PILOT_TRIPLETS).map(|k| pool[k * (pool.len() - 1) / (PILOT_TRIPLETS - 1)]).collect();
    (picked, triplet)
}

/// Mean number of points of `b` within weighted distance √`r2` of each of `pred`.
fn near_count(pred: &[[f64; 3]], b: &[[f64; 3]], r2: f64, w: [f64; 3]) -> f64 {
    let step = Step { pred: pred.to_vec(), dt: vec![1; pred.len()], dets: b, r2, w };
    step.candidates().iter().map(|c| c.len()).sum::<usize>() as f64 / pred.len().max(1) as f64
}

/// Share of a pilot pair's next-cycle detections overlapping another by more than this share of
/// their contact distance, below which the scene is taken to be a packing of hard spheres (located
/// positions are within a few hundredths of a diameter; points walking through each other overlap
/// by far more).
const OVERLAP_SHARE: f64 = 0.1;
/// Largest share of overlapping detections of a hard-sphere packing.
const HARD_SHARE: f64 = 0.01;
/// Least solid fraction of the detections' extent (their bounding box) for a packing: a dense
/// packing fills ~0.6 of its bulk, and the field of view's cut spheres and loose wall layers take
/// some of that; dilute tracers or walkers fill far less.
const PACKED_FRACTION: f64 = 0.3;
/// Sweeps of the overlap relaxation per simulated cycle: enough to take the moved packing's
/// overlaps to a few % of a diameter (the near counts and wrong links of the rendered series
/// changed by the counting noise between 30 and 3,000 sweeps).
const SIM_RELAX_SWEEPS: usize = 30;
/// Spheres relaxed per evaluation of the step scale's search (whole pilot cycles, at least one).
const SCALE_SPHERES: usize = 6_000;
/// Spheres relaxed and linked for the simulated wrong links (whole pilot cycles, at least one).
const LINK_SPHERES: usize = 12_000;

/// The pilot's first cycles, both species: positions and species indices.
struct SimCycle {
    pos: Vec<[f64; 3]>,
    species: Vec<usize>,
    /// Per sphere: the wide component? and three standard normal deviates (the same at every scale).
    draws: Vec<(bool, [f64; 3])>,
    /// In a packing, the relaxation's walls: the detections' extent (its lowest corner and size).
    walls: Option<([f64; 3], crate::BoxMm)>,
}

/// Spheres at `pos` of the species `species`, each of its species' diameter in `d`.
fn spheres_of(pos: &[[f64; 3]], species: &[usize], d: [f64; 2]) -> Vec<crate::synth::Sphere> {
    pos.iter()
        .zip(species)
        .map(|(&center, &sp)| crate::synth::Sphere {
            center,
            radius: 0.5 * d[sp],
            species: Species::BOTH[sp],
        })
        .collect()
}

impl SimCycle {
    /// Moved by steps of each species' model × its scale; with walls (a packing), the overlaps then
    /// relaxed as the packing's own spheres would (diameters `d`). Per species, the moved positions
    /// in the order of the cycle's detections of that species.
    fn moved(&self, models: &[Option<SpeciesModel>; 2], k: [f64; 2], d: [f64; 2]) -> [Vec<[f64; 3]>; 2] {
        let comps: [[[f64; 3]; 2]; 2] = std::array::from_fn(|sp| match models[sp] {
            Some(m) => {
                let wt = m.weights();
                match m.mixture {
                    Some(mix) => mix.map(|(_, s)| std::array::from_fn(|c| s / wt[c].sqrt())),
                    None => [m.widths(); 2],
                }
            }
            None => [[0.0; 3]; 2],
        });
        let moved: Vec<[f64; 3]> = self
            .pos
            .iter()
            .zip(&self.species)
            .zip(&self.draws)
            .map(|((p, &sp), &(wide, z))| {
                std::array::from_fn(|c| p[c] + k[sp] * comps[sp][wide as usize][c] * z[c])
            })
            .collect();
        let mut spheres = spheres_of(&moved, &self.species, d);
        if spheres.len() > 1 {
            if let Some((lo, bx)) = self.walls {
                spheres.iter_mut().for_each(|s| (0..3).for_each(|c| s.center[c] -= lo[c]));
                // The species present (one without detections has a placeholder diameter).
                let tol = 0.02
                    * (0..2)
                        .filter(|&sp| self.species.contains(&sp))
                        .map(|sp| d[sp])
                        .fold(f64::INFINITY, f64::min);
                crate::synth::relax(
                    &mut spheres,
                    bx,
                    &crate::synth::RelaxOptions::isotropic(tol, SIM_RELAX_SWEEPS),
                );
                spheres.iter_mut().for_each(|s| (0..3).for_each(|c| s.center[c] += lo[c]));
            }
        }
        let mut out: [Vec<[f64; 3]>; 2] = [Vec::new(), Vec::new()];
        for (s, &sp) in spheres.iter().zip(&self.species) {
            out[sp].push(s.center);
        }
        out
    }
}

/// Calibrates the expected wrong links by simulation. The pilot links are the linker's own: at
/// large steps many are wrong, and wrong links pick near partners, so the widths measured from
/// them are narrow (on the rendered series at 0.5 d_s, half the true RMS step) and a model that
/// believes them is sure of links that are wrong; their mean cost cannot tell narrow steps linked
/// right from wide steps linked wrong. What no linking decides is how many detections of the next
/// cycle lie near each sphere's last position (within half a diameter): one, its own, while steps
/// are short; fewer as its own moves away and others come close. The pilot's first cycles are
/// moved by steps of the learned shape scaled by a factor per species, and the factors chosen
/// where that count matches the measured one. In a packing of hard spheres (`hard`: the next
/// cycles' detections do not overlap) the moved spheres' overlaps are relaxed before counting,
/// since a dense packing refills the places its spheres leave: with independent steps alone the
/// rendered series' count was matched by the narrow learned steps and the simulation found ~2 %
/// wrong links where 37 % were. At those factors the simulated cycles are linked with the settings
/// the series will be linked with (`radius`, and `params`' method and component limit), their
/// wrong links counted, and the cost-gap estimate of them compared: scaled to them, or in a
/// packing the excess spread over every link. Returns `hard`.
fn calibrate(
    models: &mut [Option<SpeciesModel>; 2],
    per: &[PerFrame; 2],
    firsts: &[usize],
    d: [f64; 2],
    radius: [f64; 2],
    params: &super::LinkParams,
) -> bool {
    use rand::{RngExt, SeedableRng};
    use rand_distr::StandardNormal;
    use rayon::prelude::*;
    for m in models.iter_mut().flatten() {
        m.step_scale = 0.0;
        m.sim_wrong_share = 0.0;
        m.wrong_factor = None;
        m.uncaught_share = None;
    }
    if firsts.is_empty() || models.iter().all(Option::is_none) {
        return false;
    }
    let (w, r0): ([[f64; 3]; 2], [f64; 2]) = (
        std::array::from_fn(|sp| models[sp].map_or([1.0; 3], |m| m.weights())),
        d.map(|d| (0.5 * d).powi(2)),
    );
    // Hard spheres: the next cycles' detections, both species, fill their extent as a packing does
    // and do not overlap (points that never touch because they are few are no packing).
    let hard = firsts.iter().take(4).all(|&i| {
        let (pos, species): (Vec<[f64; 3]>, Vec<usize>) =
            (0..2).flat_map(|sp| per[sp][i + 1].iter().map(move |&p| (p, sp))).unzip();
        let next = spheres_of(&pos, &species, d);
        let solid: f64 = species.iter().map(|&sp| crate::synth::packing::ball(d[sp])).sum();
        let (lo, hi) = crate::synth::extent(&next);
        let extent: f64 = (0..3).map(|c| (hi[c] - lo[c]).max(0.0)).product();
        next.len() >= 2
            && solid >= PACKED_FRACTION * extent
            && crate::synth::overlapping_share(&next, OVERLAP_SHARE) <= HARD_SHARE
    });
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed);
    let wide_share: [f64; 2] =
        std::array::from_fn(|sp| models[sp].and_then(|m| m.mixture).map_or(0.0, |mix| mix[1].0));
    let cycles: Vec<SimCycle> = firsts
        .iter()
        .map(|&i| {
            let mut c = SimCycle { pos: Vec::new(), species: Vec::new(), draws: Vec::new(), walls: None };
            for sp in 0..2 {
                for &p in &per[sp][i] {
                    c.pos.push(p);
                    c.species.push(sp);
                    let wide = rng.random::<f64>() < wide_share[sp];
                    c.draws.push((wide, std::array::from_fn(|_| rng.sample::<f64, _>(StandardNormal))));
                }
            }
            // Walls at the detections' extent (the field of view's faces are not walls, but the
            // spheres there move little across them in one cycle).
            if hard {
                let (lo, hi) = crate::synth::extent(&spheres_of(&c.pos, &c.species, d));
                c.walls =
                    crate::BoxMm::new(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]).ok().map(|bx| (lo, bx));
            }
            c
        })
        .collect();
    // The scale's search on every pilot cycle; where each is relaxed, on whole cycles spread over
    // the experiment (its later cycles may differ from its first) up to about SCALE_SPHERES spheres.
    let total: usize = cycles.iter().map(|c| c.pos.len()).sum();
    let stride = if hard { total.div_ceil(SCALE_SPHERES).max(1) } else { 1 };
    let search: Vec<usize> = (0..cycles.len()).step_by(stride).collect();
    // The measured count of next-cycle detections near each sphere's drift-predicted position.
    let target: [f64; 2] = std::array::from_fn(|sp| {
        let Some(m) = models[sp] else { return 0.0 };
        let (mut sum, mut n) = (0.0, 0usize);
        for &c in &search {
            let i = firsts[c];
            let (a, b) = (&per[sp][i], &per[sp][i + 1]);
            let pred: Vec<[f64; 3]> = a
                .iter()
                .map(|p| {
                    let at = m.drift_model.at(p[2]);
                    std::array::from_fn(|c| p[c] + at[c])
                })
                .collect();
            sum += near_count(&pred, b, r0[sp], w[sp]) * a.len() as f64;
            n += a.len();
        }
        sum / n.max(1) as f64
    });
    let counts = |k: [f64; 2]| -> [f64; 2] {
        let per_cycle: Vec<[(f64, usize); 2]> = search
            .par_iter()
            .map(|&c| {
                let b = cycles[c].moved(models, k, d);
                std::array::from_fn(|sp| {
                    let a = &per[sp][firsts[c]];
                    (near_count(a, &b[sp], r0[sp], w[sp]) * a.len() as f64, a.len())
                })
            })
            .collect();
        std::array::from_fn(|sp| {
            let (s, n) = per_cycle.iter().fold((0.0, 0), |(s, n), x| (s + x[sp].0, n + x[sp].1));
            s / n.max(1) as f64
        })
    };
    let n: [usize; 2] = std::array::from_fn(|sp| search.iter().map(|&c| per[sp][firsts[c]].len()).sum());
    // The count falls as the steps widen: bisect on each scale's logarithm between a half and four,
    // both species in step (each searched on its own count; the other's scale moves with it).
    // Within the counting noise of the measured count at the learned scale (steps well inside half
    // a diameter, where the count is one at any scale): the learned scale.
    let one = counts([1.0; 2]);
    let mut bounds = [(0.0f64, 0.0f64); 2];
    let mut active = [false; 2];
    for sp in 0..2 {
        if models[sp].is_none() {
            continue;
        }
        let (t, o, nn) = (target[sp], one[sp], n[sp] as f64);
        bounds[sp] = if o > t { (0.0, 4f64.ln()) } else { (0.5f64.ln(), 0.0) };
        // Counting noise: the spheres that come near are few.
        active[sp] = (o - t).abs() * nn > 2.0 * ((t - 1.0).abs() * nn + 1.0).sqrt();
        if !active[sp] {
            bounds[sp] = (0.0, 0.0);
        }
    }
    if active.iter().any(|&a| a) {
        // The far ends: where the target is not bracketed, the scale stays at that end.
        let far: [f64; 2] = std::array::from_fn(|sp| {
            if !active[sp] {
                1.0
            } else if one[sp] > target[sp] {
                bounds[sp].1.exp()
            } else {
                bounds[sp].0.exp()
            }
        });
        let at_far = counts(far);
        for sp in 0..2 {
            if !active[sp] {
                continue;
            }
            if one[sp] > target[sp] && at_far[sp] > target[sp] {
                bounds[sp].0 = bounds[sp].1;
                active[sp] = false;
            } else if one[sp] < target[sp] && at_far[sp] < target[sp] {
                bounds[sp].1 = bounds[sp].0;
                active[sp] = false;
            }
        }
        for _ in 0..7 {
            if !active.iter().any(|&a| a) {
                break;
            }
            let mid: [f64; 2] = std::array::from_fn(|sp| 0.5 * (bounds[sp].0 + bounds[sp].1));
            let at = counts(mid.map(f64::exp));
            for sp in (0..2).filter(|&sp| active[sp]) {
                if at[sp] > target[sp] {
                    bounds[sp].0 = mid[sp];
                } else {
                    bounds[sp].1 = mid[sp];
                }
            }
        }
    }
    let k: [f64; 2] = bounds.map(|(lo, hi)| (0.5 * (lo + hi)).exp());
    // Linked on every pilot cycle; where each is relaxed, on up to about LINK_SPHERES spheres.
    let stride = if hard { total.div_ceil(LINK_SPHERES).max(1) } else { 1 };
    let linked: Vec<usize> = (0..cycles.len()).step_by(stride).collect();
    let sims: Vec<[Vec<[f64; 3]>; 2]> = linked.par_iter().map(|&c| cycles[c].moved(models, k, d)).collect();
    for sp in 0..2 {
        let Some(m) = models[sp].as_mut() else { continue };
        let (mut links, mut wrong, mut est) = (0usize, 0usize, 0.0);
        for (&c, b) in linked.iter().zip(&sims) {
            let a = &per[sp][firsts[c]];
            let step = Step {
                pred: a.to_vec(),
                dt: vec![1; a.len()],
                dets: &b[sp],
                r2: radius[sp] * radius[sp],
                w: w[sp],
            };
            let out = step.run(params, Some(m), true);
            links += out.links.len();
            wrong += out.links.iter().filter(|l| l.0 != l.1).count();
            est += out.expected_wrong;
        }
        m.step_scale = k[sp];
        m.sim_wrong_share = wrong as f64 / links.max(1) as f64;
        // Too few links priced by their gaps to scale: each link priced at the simulated share.
        // Half a link added to both: a simulation that found no wrong link bounds the factor, it
        // does not make every real link certain.
        // In a packing the wrong links the gaps miss are spread over every link; where the gaps
        // price more than the simulation found, they are scaled down as elsewhere.
        if hard && wrong as f64 >= est {
            m.uncaught_share = Some((wrong as f64 - est) / links.max(1) as f64);
        } else {
            m.wrong_factor =
                (est >= 1.0 && est >= 0.05 * wrong as f64).then(|| (wrong as f64 + 0.5) / (est + 0.5));
        }
    }
    hard
}

/// Links of one pair of cycles (index into `a`, index into `b`), isotropic-weighted by `w`.
fn pair_links(a: &[[f64; 3]], b: &[[f64; 3]], r2: f64, w: [f64; 3]) -> Vec<(usize, usize)> {
    let step = Step { pred: a.to_vec(), dt: vec![1; a.len()], dets: b, r2, w };
    let params = super::LinkParams::default();
    step.run(&params, None, false).links.into_iter().map(|(i, j, _)| (i, j)).collect()
}

/// Learn the motion model from `frames` (frame number, rows), for the species' median diameters
/// `diameter`, covering steps with probability `params.coverage`; the expected wrong links are
/// calibrated for linking with `params` (its method, component limit and any search radius given).
pub fn learn(frames: &[(u32, &[Particle])], diameter: [f64; 2], params: &super::LinkParams) -> Learned {
    let coverage = params.coverage;
    let numbers: Vec<u32> = frames.iter().map(|f| f.0).collect();
    let (starts, triplets) = pilot_starts(&numbers);
    // Whole cycles without detections (gaps in the frame numbers) are misses too.
    let numbering_gaps = numbers.windows(2).any(|w| w[1] > w[0] + 1);
    let mut learned = Learned { coverage, memory: super::LinkParams::DEFAULT_MEMORY, ..Default::default() };
    if starts.is_empty() {
        return learned;
    }
    let per: [PerFrame; 2] = Species::BOTH.map(|sp| {
        frames
            .iter()
            .map(|(_, rows)| rows.iter().filter(|p| p.species == sp).map(|p| p.xyz()).collect())
            .collect()
    });
    let gauss = chi2_3_quantile(coverage).sqrt();
    let mut gap_found = 0usize;
    let mut gap_dets = 0usize;
    for sp in 0..2 {
        let d = diameter[sp];
        let mut model: Option<SpeciesModel> = None;
        let mut radius = 0.8 * d;
        let mut w = [1.0; 3];
        let mut last_links: Vec<Vec<(usize, usize)>> = Vec::new();
        for _ in 0..PILOT_ROUNDS {
            let r2 = radius * radius;
            // Each start: the pair (i, i+1), and (i+1, i+2) for a triplet.
            let mut samples: Vec<(f64, [f64; 3])> = Vec::new();
            last_links.clear();
            for &i in &starts {
                for k in 0..(if triplets { 2 } else { 1 }) {
                    let (a, b) = (&per[sp][i + k], &per[sp][i + k + 1]);
                    let links = pair_links(a, b, r2, w);
                    samples.extend(
                        links.iter().map(|&(x, y)| (a[x][2], std::array::from_fn(|c| b[y][c] - a[x][c]))),
                    );
                    last_links.push(links);
                }
            }
            if samples.len() < MIN_STEPS {
                break;
            }
            let drift = fit_drift(&samples).unwrap_or_default();
            let res: Vec<[f64; 3]> = samples
                .iter()
                .map(|(z, dv)| {
                    let at = drift.at(*z);
                    std::array::from_fn(|c| dv[c] - at[c])
                })
                .collect();
            let sigma: [f64; 3] = std::array::from_fn(|c| {
                let v: Vec<f64> = res.iter().map(|r| r[c]).collect();
                let m = median(v.clone()).unwrap_or(0.0);
                (1.4826 * median(v.iter().map(|x| (x - m).abs()).collect()).unwrap_or(0.0)).max(1e-3 * d)
            });
            let mean_step: [f64; 3] =
                std::array::from_fn(|c| median(samples.iter().map(|s| s.1[c]).collect()).unwrap_or(0.0));
            let rms: [f64; 3] = std::array::from_fn(|c| {
                (res.iter().map(|r| r[c] * r[c]).sum::<f64>() / res.len() as f64).sqrt().max(1e-3 * d)
            });
            let mut m = SpeciesModel { steps: samples.len(), sigma, mean_step, rms, ..Default::default() };
            let lengths_of = |wt: [f64; 3]| -> Vec<f64> {
                res.iter().map(|r| (0..3).map(|c| wt[c] * r[c] * r[c]).sum::<f64>().sqrt()).collect()
            };
            let mut lengths = lengths_of(m.weights());
            let sref = m.sigma_ref();
            let g = gauss * sref;
            m.tail_share = lengths.iter().filter(|&&l| l > g).count() as f64 / lengths.len() as f64;
            m.heavy_tail = m.tail_share > HEAVY_TAIL_SHARE.max(10.0 * (1.0 - coverage));
            let mut empirical = 1.2 * quantile(&lengths, coverage);
            if m.heavy_tail {
                lengths = lengths_of(m.weights());
                empirical = (1.2 * quantile(&lengths, coverage)).max(exponential_tail(&lengths, coverage));
                let q: Vec<f64> = lengths.iter().map(|l| l * l).collect();
                m.mixture = fit_mixture(&q, sref);
            }
            let wt = m.weights();
            let mut want = g.max(empirical).max(MIN_RADIUS_D * d);
            if want > MAX_RADIUS_D * d {
                want = MAX_RADIUS_D * d;
                m.capped = true;
            }
            m.radius = want;
            m.drift_model = drift;
            let raw: Vec<f64> = samples
                .iter()
                .map(|(_, dv)| (0..3).map(|c| wt[c] * dv[c] * dv[c]).sum::<f64>().sqrt())
                .collect();
            m.radius_with_drift = (1.2 * quantile(&raw, coverage)).max(want).min(MAX_RADIUS_D * d);
            // Significant drift: the median step, or its change over the height, beyond five
            // standard errors and a tenth of the width.
            let n = samples.len() as f64;
            let (zlo, zhi) = samples.iter().fold((f64::MAX, f64::MIN), |(a, b), s| (a.min(s.0), b.max(s.0)));
            let moved = (0..3).any(|c| {
                let se = 1.2533 * sigma[c] / n.sqrt();
                let off = (drift.at(0.5 * (zlo + zhi))[c]).abs();
                let shear = (drift.shear[c] * (zhi - zlo)).abs();
                (off > 5.0 * se && off > 0.1 * sigma[c]) || (shear > 10.0 * se && shear > 0.2 * sigma[c])
            });
            m.drift_seen = moved;
            // The pilot links without drift removal: their radius must reach the drifted steps.
            let grow = m.radius_with_drift > 1.05 * radius;
            model = Some(m);
            w = m.weights();
            radius = m.radius_with_drift;
            if !grow {
                break;
            }
        }
        // Gaps: a detection whose pilot link to the next cycle broke, found again (unlinked) two
        // cycles on within the radius — a missed detection.
        if let (Some(m), true) = (model, triplets) {
            let r2 = 2.0 * m.radius * m.radius;
            let wt = m.weights();
            for (t, &i) in starts.iter().enumerate() {
                let (first, second) = (&last_links[2 * t], &last_links[2 * t + 1]);
                let (a, c) = (&per[sp][i], &per[sp][i + 2]);
                let mut linked_a = vec![false; a.len()];
                first.iter().for_each(|&(x, _)| linked_a[x] = true);
                let mut linked_c = vec![false; c.len()];
                second.iter().for_each(|&(_, y)| linked_c[y] = true);
                let free_c: Vec<usize> = (0..c.len()).filter(|&y| !linked_c[y]).collect();
                let mut used = vec![false; free_c.len()];
                for x in (0..a.len()).filter(|&x| !linked_a[x]) {
                    let near = free_c.iter().enumerate().find(|&(k, &y)| {
                        !used[k] && (0..3).map(|q| wt[q] * (c[y][q] - a[x][q]).powi(2)).sum::<f64>() <= r2
                    });
                    if let Some((k, _)) = near {
                        used[k] = true;
                        gap_found += 1;
                    }
                }
                gap_dets += a.len();
            }
        }
        // Too few steps to learn from: a species this sparse (its spheres far apart) can take a wide
        // radius without ambiguity. (Its detections are few, so the pairwise search is cheap.)
        let sparse =
            per[sp].iter().all(|f| f.len() <= 2 * MIN_STEPS) && per[sp].iter().any(|f| !f.is_empty());
        if model.is_none() && sparse {
            let r = half_spacing(&per[sp]).min(MAX_RADIUS_D * d);
            learned.sparse_radius[sp] = (r > 0.6 * d).then_some(r);
        }
        learned.species[sp] = model;
    }
    learned.pairs = starts.len() * if triplets { 2 } else { 1 };
    // Judged on each species' final pilot round (earlier rounds may have cut the steps short).
    learned.drift = learned.species.iter().flatten().any(|m| m.drift_seen);
    // Calibrated once drift is decided: without drift removal the series is linked with the radius
    // that reaches drifted steps.
    let use_drift = params.drift.unwrap_or(learned.drift);
    let firsts: Vec<usize> =
        starts.iter().flat_map(|&i| (0..(if triplets { 2 } else { 1 })).map(move |k| i + k)).collect();
    let radius: [f64; 2] = std::array::from_fn(|sp| {
        learned.species[sp].map_or(0.0, |m| {
            params.search_radius.unwrap_or(if use_drift { m.radius } else { m.radius_with_drift })
        })
    });
    learned.hard_spheres = calibrate(&mut learned.species, &per, &firsts, diameter, radius, params);
    learned.gap_share = if gap_dets == 0 { 0.0 } else { gap_found as f64 / gap_dets as f64 };
    // With the same number of detections of each species in every cycle nothing is missing: the
    // "re-found" detections are then steps beyond the radius, which gap closing cannot mend.
    let counts_vary = (0..2).any(|sp| per[sp].windows(2).any(|w| w[0].len() != w[1].len()));
    learned.memory = if !triplets || numbering_gaps {
        // No triplets to see gaps in, or whole cycles missing: keep the default.
        super::LinkParams::DEFAULT_MEMORY
    } else if counts_vary && learned.gap_share > GAP_SHARE_ON {
        super::LinkParams::DEFAULT_MEMORY
    } else {
        0
    };
    learned
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chi2_quantiles() {
        // Tables: χ²₃ at 0.95 = 7.815, 0.99 = 11.345, 0.9999 = 21.108.
        for (p, q) in [(0.95, 7.815), (0.99, 11.345), (0.9999, 21.108)] {
            assert!((chi2_3_quantile(p) - q).abs() < 2e-3, "{p}: {}", chi2_3_quantile(p));
        }
    }

    #[test]
    fn exponential_tail_extrapolates_beyond_the_sample() {
        // 2,000 exponential lengths of scale 0.5 (quantile grid): the 10⁻⁴ quantile, 0.5 ln 10⁴ =
        // 4.61, lies beyond the longest of them (3.8).
        let n = 2000;
        let l: Vec<f64> = (0..n).map(|i| -0.5 * (1.0 - (i as f64 + 0.5) / n as f64).ln()).collect();
        let x = exponential_tail(&l, 0.9999);
        assert!((x - 0.5 * 1e4f64.ln()).abs() < 0.1, "{x}");
    }

    #[test]
    fn mixture_recovers_a_core_and_a_tail() {
        // Weighted squared lengths of 3D steps: 85 % of width 0.3 mm, 15 % of 1.0 mm.
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let q: Vec<f64> = (0..20_000)
            .map(|i| {
                let s: f64 = if i % 20 < 17 { 0.3 } else { 1.0 };
                (0..3)
                    .map(|_| {
                        let z: f64 = StandardNormal.sample(&mut rng);
                        (s * z).powi(2)
                    })
                    .sum()
            })
            .collect();
        let [core, wide] = fit_mixture(&q, 0.3).unwrap();
        assert!((core.0 - 0.85).abs() < 0.02 && (core.1 - 0.3).abs() < 0.01, "{core:?}");
        assert!((wide.1 - 1.0).abs() < 0.05, "{wide:?}");
        // Far out, a step 1 mm² dearer costs what the wide component says, not the core.
        let m = SpeciesModel { mixture: Some([core, wide]), ..Default::default() };
        let rise = m.nll_rise(9.0, 1.0);
        assert!((rise - 0.5 / wide.1.powi(2)).abs() < 0.05, "{rise}");
    }
}
