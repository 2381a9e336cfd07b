//! Dense bidisperse sphere packings in a walled box.
//!
//! Spheres are inserted at random (large in the bottom part and small on top when layered, the
//! interface at the height their volumes say; everywhere when mixed), with radii shrunk, and then
//! relaxed by projected overlap pushing (Gauss–Seidel over a Verlet pair list built from a cell list)
//! while the radii grow back to full size. Walls are hard: every centre is clamped to keep its sphere
//! fully inside `0 ≤ x ≤ LX, 0 ≤ y ≤ LY, 0 ≤ z ≤ LZ`. [`relax`] works on any existing positions, so a
//! later stage can move spheres and relax them again.

use crate::geometry::BoxMm;
use crate::synth::{Sphere, SynthError};
use crate::table::Species;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Default solid fraction the packing is filled to (solid volume / box volume).
pub const DEFAULT_FRACTION: f64 = 0.58;
/// Most spheres a packing may hold (memory and time stay modest below this).
pub const MAX_SPHERES: usize = 2_000_000;
/// Default tolerance on the worst overlap, as a fraction of the small diameter.
pub const DEFAULT_OVERLAP_TOL: f64 = 0.02;

/// What to pack. Validate with [`PackSettings::validate`] (done by [`pack`]).
///
/// The composition is either the small spheres' share of the solid volume (`phi`), or explicit counts:
/// with one count given, the other species fills the box up to `fraction` (so `n_small = 1` gives the
/// single-small-sphere limit); with both given, `fraction` is not used.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PackSettings {
    /// Box `[LX, LY, LZ]` in mm.
    #[serde(rename = "box")]
    pub box_mm: BoxMm,
    /// Small sphere diameter d_s in mm.
    pub d_small: f64,
    /// Large sphere diameter d_l in mm (≥ d_s).
    pub d_large: f64,
    /// Small spheres' share Φ of the solid volume, in [0, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phi: Option<f64>,
    /// Exact number of small spheres (overrides `phi`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_small: Option<usize>,
    /// Exact number of large spheres (overrides `phi`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_large: Option<usize>,
    /// Mixed instead of layered (large at the bottom, small on top).
    #[serde(default)]
    pub mixed: bool,
    /// Target solid fraction (solid volume / box volume).
    #[serde(default = "default_fraction")]
    pub fraction: f64,
    /// Worst allowed pair overlap, as a fraction of d_s.
    #[serde(default = "default_tol")]
    pub overlap_tol: f64,
}

fn default_fraction() -> f64 {
    DEFAULT_FRACTION
}
fn default_tol() -> f64 {
    DEFAULT_OVERLAP_TOL
}

impl PackSettings {
    /// Layered packing of share `phi` with default fraction and tolerance.
    pub fn new(box_mm: BoxMm, d_small: f64, d_large: f64, phi: f64) -> Self {
        Self {
            box_mm,
            d_small,
            d_large,
            phi: Some(phi),
            n_small: None,
            n_large: None,
            mixed: false,
            fraction: DEFAULT_FRACTION,
            overlap_tol: DEFAULT_OVERLAP_TOL,
        }
    }

    /// Check every parameter; the error names the one at fault.
    pub fn validate(&self) -> Result<(), SynthError> {
        let bad = |name: &'static str, value: f64, why: &str| SynthError::Invalid {
            name,
            value: value.to_string(),
            why: why.to_string(),
        };
        for (name, d) in [("small diameter d_s", self.d_small), ("large diameter d_l", self.d_large)] {
            if !(d.is_finite() && d > 0.0) {
                return Err(bad(name, d, "must be a finite number > 0 (mm)"));
            }
        }
        if self.d_small > self.d_large {
            return Err(bad(
                "small diameter d_s",
                self.d_small,
                &format!("must be ≤ d_l = {}", self.d_large),
            ));
        }
        let min_side = self.box_mm.xyz().into_iter().fold(f64::INFINITY, f64::min);
        let needs_large = self.n_large != Some(0) && !(self.phi == Some(1.0) && self.n_large.is_none());
        let needs_small = self.n_small != Some(0) && !(self.phi == Some(0.0) && self.n_small.is_none());
        if needs_large && self.d_large > min_side {
            return Err(bad(
                "large diameter d_l",
                self.d_large,
                &format!("does not fit the box (smallest side {min_side} mm)"),
            ));
        }
        if needs_small && self.d_small > min_side {
            return Err(bad(
                "small diameter d_s",
                self.d_small,
                &format!("does not fit the box (smallest side {min_side} mm)"),
            ));
        }
        match (self.phi, self.n_small, self.n_large) {
            (Some(phi), None, None) => {
                if !(phi.is_finite() && (0.0..=1.0).contains(&phi)) {
                    return Err(bad("phi", phi, "the small spheres' volume share must lie in [0, 1]"));
                }
            }
            (None, Some(_), _) | (None, _, Some(_)) => {}
            (Some(phi), _, _) => {
                return Err(bad("phi", phi, "give either phi or the counts n_small/n_large, not both"));
            }
            (None, None, None) => {
                return Err(SynthError::Invalid {
                    name: "phi",
                    value: "none".into(),
                    why: "give phi or at least one of n_small, n_large".into(),
                });
            }
        }
        if self.n_small == Some(0) && self.n_large == Some(0) {
            return Err(SynthError::Invalid {
                name: "n_small, n_large",
                value: "0, 0".into(),
                why: "a packing needs at least one sphere".into(),
            });
        }
        if !(self.fraction.is_finite() && self.fraction > 0.0 && self.fraction <= 0.64) {
            return Err(bad("fraction", self.fraction, "target solid fraction must lie in (0, 0.64]"));
        }
        if !(self.overlap_tol.is_finite() && self.overlap_tol > 0.0 && self.overlap_tol <= 0.5) {
            return Err(bad("overlap_tol", self.overlap_tol, "must lie in (0, 0.5] (fraction of d_s)"));
        }
        let (ns, nl) = self.counts();
        if ns + nl > MAX_SPHERES {
            return Err(SynthError::Invalid {
                name: "n_small, n_large",
                value: format!("{ns}, {nl}"),
                why: format!("more than {MAX_SPHERES} spheres; use a smaller box or larger diameters"),
            });
        }
        let solid = ns as f64 * ball(self.d_small) + nl as f64 * ball(self.d_large);
        let fill = solid / self.box_mm.volume();
        if fill > 0.64 + 1e-9 {
            return Err(SynthError::Invalid {
                name: "n_small, n_large",
                value: format!("{ns}, {nl}"),
                why: format!("the spheres would fill {fill:.3} of the box; more than 0.64 cannot be packed"),
            });
        }
        Ok(())
    }

    /// Numbers of small and large spheres this composition asks for.
    pub fn counts(&self) -> (usize, usize) {
        let target = self.fraction * self.box_mm.volume();
        let (vs, vl) = (ball(self.d_small), ball(self.d_large));
        let fill = |v_other_total: f64, v: f64| ((target - v_other_total).max(0.0) / v).round() as usize;
        match (self.n_small, self.n_large) {
            (Some(ns), Some(nl)) => (ns, nl),
            (Some(ns), None) => (ns, fill(ns as f64 * vs, vl)),
            (None, Some(nl)) => (fill(nl as f64 * vl, vs), nl),
            (None, None) => {
                let phi = self.phi.unwrap_or(0.5);
                let mut ns = (phi * target / vs).round() as usize;
                let mut nl = ((1.0 - phi) * target / vl).round() as usize;
                // Φ strictly inside (0, 1) always keeps at least one sphere of each kind.
                if phi > 0.0 && ns == 0 {
                    ns = 1;
                }
                if phi < 1.0 && nl == 0 {
                    nl = 1;
                }
                (ns, nl)
            }
        }
    }
}

/// Volume of a sphere of diameter `d`.
pub fn ball(d: f64) -> f64 {
    PI / 6.0 * d * d * d
}

/// What a packing achieved, measured after the fact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PackReport {
    pub n_small: usize,
    pub n_large: usize,
    /// Solid volume of the spheres / box volume (spheres are all fully inside).
    pub fraction: f64,
    /// The fraction asked for (the packing steps down from it when a geometry cannot reach it).
    pub target_fraction: f64,
    /// Packings made until one had no overlaps beyond the tolerance.
    pub attempts: usize,
    /// Solid fraction of the interior, the box shrunk by d_l on every side (free of wall layers);
    /// `None` when the box is too small to have one.
    pub interior_fraction: Option<f64>,
    /// Worst pair overlap (r_i + r_j − distance) as a fraction of d_s.
    pub worst_overlap: f64,
    /// Small spheres' share of the solid volume.
    pub phi: f64,
    /// Height (mm) of the layered interface the volumes ask for: LZ·(1 − Φ).
    pub interface_z: f64,
    /// Relaxation sweeps used.
    pub sweeps: usize,
}

/// A packing: the spheres and what was achieved.
#[derive(Debug, Clone, PartialEq)]
pub struct Packing {
    pub spheres: Vec<Sphere>,
    pub report: PackReport,
}

/// Options of the overlap relaxation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelaxOptions {
    /// Stop once the worst overlap is below this (mm).
    pub tol: f64,
    /// Give up after this many sweeps.
    pub max_sweeps: usize,
    /// Weight of the vertical component of each push (1: along the centre line). Below 1 an overlap
    /// is resolved mostly by sliding sideways, so the vertical motion a series imposes survives the
    /// relaxation (a pair one above the other still separates vertically).
    pub vertical: f64,
}

impl RelaxOptions {
    /// Pushes along the centre lines.
    pub fn isotropic(tol: f64, max_sweeps: usize) -> Self {
        Self { tol, max_sweeps, vertical: 1.0 }
    }
}

/// Outcome of [`relax`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelaxStats {
    pub sweeps: usize,
    /// Worst pair overlap at the end (mm).
    pub worst_overlap: f64,
    pub converged: bool,
}

/// Lowest solid fraction [`pack`] steps down to before it gives up.
pub const MIN_FRACTION: f64 = 0.40;
/// Step by which [`pack`] lowers the fraction when a geometry cannot be packed that densely.
pub const FRACTION_STEP: f64 = 0.005;
/// Random starts tried at each fraction before stepping down (jamming is a matter of luck near the limit).
pub const TRIES_PER_FRACTION: u64 = 2;

/// Pack spheres as `settings` asks, reproducibly from `seed`.
///
/// When the target fraction cannot be reached without overlaps (narrow boxes of large spheres: the
/// wall layers are loose) in [`TRIES_PER_FRACTION`] random starts, the fraction is lowered by
/// [`FRACTION_STEP`] and the packing made again, down to [`MIN_FRACTION`]; the report says what was
/// reached. With both counts given there is
/// nothing to lower, so that case fails at once with [`SynthError::Overlap`].
pub fn pack(settings: &PackSettings, seed: u64) -> Result<Packing, SynthError> {
    settings.validate()?;
    let fixed = settings.n_small.is_some() && settings.n_large.is_some();
    let mut trial = settings.clone();
    let mut attempts = 0;
    loop {
        let mut last = None;
        for stream in 0..TRIES_PER_FRACTION {
            attempts += 1;
            match attempt(&trial, seed, stream) {
                Ok(mut p) => {
                    p.report.target_fraction = settings.fraction;
                    p.report.attempts = attempts;
                    return Ok(p);
                }
                Err(e) => last = Some(e),
            }
        }
        let err = last.expect("at least one try per fraction");
        if fixed || trial.fraction - FRACTION_STEP < MIN_FRACTION - 1e-9 {
            return Err(err);
        }
        trial.fraction -= FRACTION_STEP;
    }
}

/// One packing at `settings.fraction`: random insertion, then relaxation with growing radii.
fn attempt(settings: &PackSettings, seed: u64, stream: u64) -> Result<Packing, SynthError> {
    let (ns, nl) = settings.counts();
    let bx = settings.box_mm;
    let (rs, rl) = (0.5 * settings.d_small, 0.5 * settings.d_large);
    let (vs, vl) = (ns as f64 * ball(settings.d_small), nl as f64 * ball(settings.d_large));
    let phi = if vs + vl > 0.0 { vs / (vs + vl) } else { 0.0 };
    let interface_z = bx.lz() * (1.0 - phi);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);

    let mut spheres = Vec::with_capacity(ns + nl);
    // Layered: each species starts in its own band, both at the same density, so the interface
    // starts where the volumes put it (small spheres cannot pass through the large ones' throats).
    let (zl, zs) = if settings.mixed {
        ((0.0, bx.lz()), (0.0, bx.lz()))
    } else {
        ((0.0, interface_z), (interface_z, bx.lz()))
    };
    let mut place = |n: usize, r: f64, species: Species, band: (f64, f64), rng: &mut ChaCha8Rng| {
        for _ in 0..n {
            let mut c = [0.0; 3];
            for (a, l) in [bx.lx(), bx.ly()].into_iter().enumerate() {
                c[a] = uniform_in(rng, r, l - r);
            }
            let (lo, hi) = (band.0.max(r), band.1.min(bx.lz() - r));
            c[2] = if hi > lo {
                uniform_in(rng, lo, hi)
            } else {
                (0.5 * (lo + hi)).clamp(r, (bx.lz() - r).max(r))
            };
            spheres.push(Sphere { center: c, radius: r, species });
        }
    };
    place(nl, rl, Species::Large, zl, &mut rng);
    place(ns, rs, Species::Small, zs, &mut rng);

    // Grow the radii from 80 % to full size while relaxing: gentler than relaxing full-size random
    // insertions in one go. (Slower growth from 60 % in 30 steps, or shrink-and-regrow shaking at
    // the end, reached no higher fractions: the loose wall layers set the limit, not the protocol.)
    let tol_mm = settings.overlap_tol * settings.d_small;
    let full: Vec<f64> = spheres.iter().map(|s| s.radius).collect();
    let steps = 12;
    let mut sweeps = 0;
    for step in 0..=steps {
        let scale = 0.8 + 0.2 * step as f64 / steps as f64;
        for (s, &r) in spheres.iter_mut().zip(&full) {
            s.radius = r * scale;
        }
        let last = step == steps;
        // Aim at half the tolerance, so the measured worst overlap has margin.
        let opts = RelaxOptions::isotropic(0.5 * tol_mm, if last { 20_000 } else { 400 });
        sweeps += relax(&mut spheres, bx, &opts).sweeps;
    }
    let worst = worst_overlap(&spheres);
    let fraction = (vs + vl) / bx.volume();
    if worst > tol_mm {
        return Err(SynthError::Overlap {
            worst: worst / settings.d_small,
            tol: settings.overlap_tol,
            fraction,
        });
    }
    let interior = interior_fraction(&spheres, bx, settings.d_large);
    Ok(Packing {
        spheres,
        report: PackReport {
            n_small: ns,
            n_large: nl,
            fraction,
            target_fraction: settings.fraction,
            attempts: 1,
            interior_fraction: interior,
            worst_overlap: worst / settings.d_small,
            phi,
            interface_z,
            sweeps,
        },
    })
}

fn uniform_in(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    if hi > lo { rng.random_range(lo..hi) } else { 0.5 * (lo + hi) }
}

/// Keep a sphere fully inside the box (a sphere larger than a side sits in the middle of it).
fn clamp_inside(c: &mut [f64; 3], r: f64, bx: BoxMm) {
    for (a, l) in bx.xyz().into_iter().enumerate() {
        c[a] = if l >= 2.0 * r { c[a].clamp(r, l - r) } else { 0.5 * l };
    }
}

/// A uniform cell list over the box, for neighbour searches.
struct Cells {
    size: f64,
    n: [usize; 3],
    start: Vec<usize>,
    items: Vec<usize>,
}

impl Cells {
    fn new(spheres: &[Sphere], size: f64, bx: BoxMm) -> Self {
        // At most ~4 cells per sphere, however sparse the spheres are for their size (a stray far
        // away, or tiny spheres in a large volume: the linker asks this of any positions table).
        let size = size.max((bx.volume() / (4.0 * spheres.len().max(1) as f64)).cbrt());
        let n = bx.xyz().map(|l| ((l / size).floor() as usize).max(1));
        let cell_of = |c: &[f64; 3]| -> usize {
            let idx = |a: usize| ((c[a] / size).floor().max(0.0) as usize).min(n[a] - 1);
            (idx(2) * n[1] + idx(1)) * n[0] + idx(0)
        };
        let total = n[0] * n[1] * n[2];
        let mut count = vec![0usize; total + 1];
        let ids: Vec<usize> = spheres.iter().map(|s| cell_of(&s.center)).collect();
        for &c in &ids {
            count[c + 1] += 1;
        }
        for c in 0..total {
            count[c + 1] += count[c];
        }
        let start = count.clone();
        let mut fill = count;
        let mut items = vec![0; spheres.len()];
        for (i, &c) in ids.iter().enumerate() {
            items[fill[c]] = i;
            fill[c] += 1;
        }
        Self { size, n, start, items }
    }

    fn coord(&self, x: f64, a: usize) -> usize {
        ((x / self.size).floor().max(0.0) as usize).min(self.n[a] - 1)
    }

    /// Every sphere index in the cells touching the cube of half-width `reach` around `p`.
    fn around(&self, p: [f64; 3], reach: f64, mut f: impl FnMut(usize)) {
        let lo: [usize; 3] = std::array::from_fn(|a| self.coord(p[a] - reach, a));
        let hi: [usize; 3] = std::array::from_fn(|a| self.coord(p[a] + reach, a));
        for cz in lo[2]..=hi[2] {
            for cy in lo[1]..=hi[1] {
                for cx in lo[0]..=hi[0] {
                    let c = (cz * self.n[1] + cy) * self.n[0] + cx;
                    for &i in &self.items[self.start[c]..self.start[c + 1]] {
                        f(i);
                    }
                }
            }
        }
    }
}

fn max_radius(spheres: &[Sphere]) -> f64 {
    spheres.iter().map(|s| s.radius).fold(0.0, f64::max)
}

/// Pairs closer than their contact distance plus `skin`.
fn pair_list(spheres: &[Sphere], bx: BoxMm, skin: f64) -> Vec<(u32, u32)> {
    let rmax = max_radius(spheres);
    let cells = Cells::new(spheres, 2.0 * rmax + skin, bx);
    let mut pairs = Vec::new();
    for (i, s) in spheres.iter().enumerate() {
        cells.around(s.center, s.radius + rmax + skin, |j| {
            if j > i {
                let o = &spheres[j];
                let reach = s.radius + o.radius + skin;
                if dist2(s.center, o.center) < reach * reach {
                    pairs.push((i as u32, j as u32));
                }
            }
        });
    }
    pairs
}

fn dist2(a: [f64; 3], b: [f64; 3]) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

/// Over-relaxation of each pair's separation: 1.3× the overlap converged fastest at the paper scale
/// (1.0: > 20,000 sweeps; 1.3: ~2,000; 1.5 and 1.7 no better).
const OVER_RELAX: f64 = 1.3;
/// Sweeps over which the worst overlap must fall by 5 %, or the relaxation counts as jammed.
const STALL_WINDOW: usize = 1000;

/// Push overlapping spheres apart until the worst overlap is below `opts.tol` (mm), the sweep
/// budget runs out, or it stalls (jammed: [`STALL_WINDOW`] sweeps gain < 5 %). Works from any
/// positions (e.g. a previous packing moved by a shear cycle); walls are hard. Each sweep resolves
/// every overlapping pair in turn (Gauss–Seidel), the smaller sphere moving more, over-resolved
/// ([`OVER_RELAX`]) so the packing settles instead of creeping.
pub fn relax(spheres: &mut [Sphere], bx: BoxMm, opts: &RelaxOptions) -> RelaxStats {
    for s in spheres.iter_mut() {
        clamp_inside(&mut s.center, s.radius, bx);
    }
    if spheres.len() < 2 {
        return RelaxStats { sweeps: 0, worst_overlap: 0.0, converged: true };
    }
    let rmin = spheres.iter().map(|s| s.radius).fold(f64::INFINITY, f64::min);
    let skin = 0.4 * rmin;
    let mut pairs = pair_list(spheres, bx, skin);
    let mut anchor: Vec<[f64; 3]> = spheres.iter().map(|s| s.center).collect();
    let mut sweeps = 0;
    let mut worst = f64::INFINITY;
    let (mut window_best, mut previous_best) = (f64::INFINITY, f64::INFINITY);
    while sweeps < opts.max_sweeps {
        sweeps += 1;
        worst = 0.0;
        for &(i, j) in &pairs {
            let (i, j) = (i as usize, j as usize);
            let (a, b) = (spheres[i], spheres[j]);
            let d = [b.center[0] - a.center[0], b.center[1] - a.center[1], b.center[2] - a.center[2]];
            let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            let overlap = a.radius + b.radius - dist;
            if overlap <= 0.0 {
                continue;
            }
            worst = f64::max(worst, overlap);
            let n = if dist > 1e-12 { d.map(|v| v / dist) } else { [0.0, 0.0, 1.0] };
            // Move along (nx, ny, ε nz), scaled so the overlap closes to first order as along n.
            let g = n[0] * n[0] + n[1] * n[1] + opts.vertical * n[2] * n[2];
            let n = [n[0] / g, n[1] / g, opts.vertical * n[2] / g];
            let push = OVER_RELAX * overlap;
            let wa = b.radius / (a.radius + b.radius);
            let ca = &mut spheres[i].center;
            for k in 0..3 {
                ca[k] -= push * wa * n[k];
            }
            clamp_inside(ca, a.radius, bx);
            let cb = &mut spheres[j].center;
            for k in 0..3 {
                cb[k] += push * (1.0 - wa) * n[k];
            }
            clamp_inside(cb, b.radius, bx);
        }
        if worst <= opts.tol {
            break;
        }
        window_best = window_best.min(worst);
        if sweeps % STALL_WINDOW == 0 {
            if window_best > 0.95 * previous_best {
                break;
            }
            previous_best = window_best;
            window_best = f64::INFINITY;
        }
        let moved = spheres.iter().zip(&anchor).map(|(s, a)| dist2(s.center, *a)).fold(0.0, f64::max);
        if moved.sqrt() > 0.5 * skin {
            pairs = pair_list(spheres, bx, skin);
            anchor = spheres.iter().map(|s| s.center).collect();
        }
    }
    // The sweep measured overlaps while it moved spheres; measure once more at rest.
    let worst_now = worst_overlap(spheres);
    RelaxStats { sweeps, worst_overlap: worst_now, converged: worst_now <= opts.tol && worst.is_finite() }
}

/// The spheres' bounding box (lowest and highest corner, mm): infinite corners for no spheres.
pub fn extent(spheres: &[Sphere]) -> ([f64; 3], [f64; 3]) {
    spheres.iter().fold(([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]), |(lo, hi), s| {
        (
            std::array::from_fn(|a| lo[a].min(s.center[a] - s.radius)),
            std::array::from_fn(|a| hi[a].max(s.center[a] + s.radius)),
        )
    })
}

/// Calls `f(i, j, overlap)` for each pair i < j within contact distance of each other, overlap =
/// r_i + r_j − |c_i − c_j| in mm, in any positions (no box needed). False when the spheres' extent
/// is not finite.
fn touching_pairs(spheres: &[Sphere], mut f: impl FnMut(usize, usize, f64)) -> bool {
    let (lo, hi) = extent(spheres);
    let shifted: Vec<Sphere> = spheres
        .iter()
        .map(|s| Sphere { center: std::array::from_fn(|a| s.center[a] - lo[a]), ..*s })
        .collect();
    let size: [f64; 3] = std::array::from_fn(|a| (hi[a] - lo[a]).max(1e-9));
    let Ok(bx) = BoxMm::new(size[0], size[1], size[2]) else {
        return false;
    };
    let rmax = max_radius(&shifted);
    let cells = Cells::new(&shifted, 2.0 * rmax, bx);
    for (i, s) in shifted.iter().enumerate() {
        cells.around(s.center, s.radius + rmax, |j| {
            if j > i {
                let o = &shifted[j];
                let overlap = s.radius + o.radius - dist2(s.center, o.center).sqrt();
                if overlap > 0.0 {
                    f(i, j, overlap);
                }
            }
        });
    }
    true
}

/// Worst pair overlap r_i + r_j − |c_i − c_j| in mm (0 when no pair touches), over all pairs.
pub fn worst_overlap(spheres: &[Sphere]) -> f64 {
    if spheres.len() < 2 {
        return 0.0;
    }
    let mut worst = 0.0f64;
    if !touching_pairs(spheres, |_, _, o| worst = worst.max(o)) {
        return f64::NAN;
    }
    worst
}

/// Share of the spheres that overlap some other by more than `share` of their contact distance
/// r_i + r_j: 0 for a packing of hard spheres (located ones within their position errors), large
/// for points that move through each other.
pub fn overlapping_share(spheres: &[Sphere], share: f64) -> f64 {
    if spheres.len() < 2 {
        return 0.0;
    }
    let mut hit = vec![false; spheres.len()];
    if !touching_pairs(spheres, |i, j, o| {
        if o > share * (spheres[i].radius + spheres[j].radius) {
            hit[i] = true;
            hit[j] = true;
        }
    }) {
        return f64::NAN;
    }
    hit.iter().filter(|&&h| h).count() as f64 / spheres.len() as f64
}

/// Solid fraction of the box shrunk by `margin` on every side. `None` when nothing is left.
pub fn interior_fraction(spheres: &[Sphere], bx: BoxMm, margin: f64) -> Option<f64> {
    region_fraction(spheres, [margin; 3], bx.xyz().map(|l| l - margin))
}

/// Solid fraction of the region `lo ≤ p ≤ hi` (mm). Spheres wholly inside count in full; a sphere cut
/// by the region's faces counts its full volume times the share of its 32³ sample points (a grid
/// over its bounding cube) that fall inside both it and the region, which cancels the grid's error
/// in the sphere's own volume (≪ 1 % per sphere). `None` for an empty region.
pub fn region_fraction(spheres: &[Sphere], lo: [f64; 3], hi: [f64; 3]) -> Option<f64> {
    if (0..3).any(|a| hi[a] <= lo[a]) {
        return None;
    }
    let n = 32;
    let mut solid = 0.0;
    for s in spheres {
        let (c, r) = (s.center, s.radius);
        if (0..3).any(|a| c[a] + r <= lo[a] || c[a] - r >= hi[a]) {
            continue;
        }
        let full = ball(2.0 * r);
        if (0..3).all(|a| c[a] - r >= lo[a] && c[a] + r <= hi[a]) {
            solid += full;
            continue;
        }
        let (mut in_sphere, mut in_both) = (0usize, 0usize);
        for a in 0..n {
            for b in 0..n {
                for q in 0..n {
                    let p: [f64; 3] = std::array::from_fn(|k| {
                        c[k] + r * (2.0 * ([a, b, q][k] as f64 + 0.5) / n as f64 - 1.0)
                    });
                    if dist2(p, c) < r * r {
                        in_sphere += 1;
                        in_both += (0..3).all(|k| p[k] >= lo[k] && p[k] <= hi[k]) as usize;
                    }
                }
            }
        }
        solid += full * in_both as f64 / in_sphere as f64;
    }
    let volume: f64 = (0..3).map(|a| hi[a] - lo[a]).product();
    Some(solid / volume)
}
