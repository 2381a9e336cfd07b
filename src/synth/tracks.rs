//! Position-level synthetic series with known identities, for testing and sweeping the linker
//! without rendering images.
//!
//! Spheres of two sizes start on jittered FCC lattices (large at the bottom, small above, as in the
//! experiment's layered start), spaced so the solid fraction is `solid_fraction`. Each cycle every
//! sphere takes a random step (Gaussian, optionally a mixture with a wider tail), optionally caged
//! (pulled back toward its starting position, so the packing keeps its spacing over many cycles),
//! plus a bulk drift and a shear offset growing with height. [`evolve`] does the same from given
//! starting positions (a real packing). Detections are the true positions with
//! optional noise, minus random misses, restricted to a field of view (spheres leave and enter).
//! Spheres may overlap as they wander: this tests linking, not packing physics.
//!
//! Optionally ([`SegregationDrift`]) every sphere also drifts vertically by the segregation
//! theory's per-cycle displacement at its local φ, with diffusive noise, so the statistics stage
//! can be checked against the kinematics a series was made with.

use crate::fields::{ProfileSettings, frame_profile};
use crate::table::{Particle, Positions, Species};
use crate::theory::Flux;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SeriesError {
    #[error("series parameter `{name}`: {problem} (got {value})")]
    Bad { name: &'static str, value: f64, problem: &'static str },
}

/// Parameters of a synthetic series. Lengths in mm, steps per cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct SeriesSpec {
    /// Box LX, LY, LZ; lattices fill it from the bottom (LZ only guides the field of view).
    pub box_mm: [f64; 3],
    /// Small and large diameters.
    pub diameters: [f64; 2],
    /// Small spheres' share of the solid volume.
    pub phi: f64,
    pub n_particles: usize,
    /// Solid volume fraction of the starting lattices (≤ 0.74).
    pub solid_fraction: f64,
    /// Number of cycles (frames 0..frames).
    pub frames: u32,
    /// RMS length of the random 3D step per cycle, mm.
    pub rms_step: f64,
    /// Share of steps drawn `tail_scale` times wider (heavy tails).
    pub tail_fraction: f64,
    pub tail_scale: f64,
    /// Relaxation toward the lattice site per cycle, 0 (free random walk) to 1.
    pub cage: f64,
    /// Bulk drift per cycle.
    pub drift: [f64; 3],
    /// RMS length of a steady velocity per cycle, drawn once per sphere (tests the predictor).
    pub steady_rms: f64,
    /// Shear offset per cycle: Δx = shear · z.
    pub shear: f64,
    /// Share of detections missed at random.
    pub miss_rate: f64,
    /// Gaussian noise on detected positions, per axis.
    pub noise: f64,
    /// Detections only inside [m, LX − m] × [m, LY − m] (all z), so spheres leave and enter.
    pub fov_margin: Option<f64>,
    /// Segregation kinematics on top of the steps above; None: no segregation.
    pub segregation: Option<SegregationDrift>,
    pub seed: u64,
}

/// Per-cycle vertical drift of the segregation theory (SCIENCE.md §4): a small sphere moves by
/// A·Δẑ_s(φ) = −A S_r F/φ, a large one by A·Δẑ_l(φ) = +A S_r F/(1 − φ), where φ is the local small
/// fraction at its height at the start of the cycle, measured from the current positions with
/// `profile` exactly as the statistics stage measures it (laterally averaged, interpolated between
/// bin centres). A sphere in a height without solids does not drift. On top, an uncaged Gaussian
/// step of `diffusion` mm RMS in z (diffusive remixing). `walls` optionally reflect sphere
/// surfaces at a floor and a lid; a reflected step no longer follows the drift law, so checks of
/// the kinematics should leave them off (and keep the bed clear of the box floor instead).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegregationDrift {
    pub flux: Flux,
    /// S_r, per cycle in ẑ = z/A units.
    pub sr: f64,
    /// Grain displacement amplitude A (mm).
    pub amplitude: f64,
    /// RMS of the per-cycle diffusive z step (mm).
    pub diffusion: f64,
    pub profile: ProfileSettings,
    /// Floor and lid heights (mm) that reflect sphere surfaces; None: no walls.
    pub walls: Option<[f64; 2]>,
}

impl Default for SeriesSpec {
    /// Paper-like: 51 × 37 × 87 mm, d = 4 and 8 mm, Φ = 0.5, 1,500 spheres, ~0.55 solid fraction.
    fn default() -> Self {
        Self {
            box_mm: [51.0, 37.0, 87.0],
            diameters: [4.0, 8.0],
            phi: 0.5,
            n_particles: 1500,
            solid_fraction: 0.55,
            frames: 10,
            rms_step: 0.2,
            tail_fraction: 0.0,
            tail_scale: 3.0,
            cage: 0.0,
            drift: [0.0; 3],
            steady_rms: 0.0,
            shear: 0.0,
            miss_rate: 0.0,
            noise: 0.0,
            fov_margin: None,
            segregation: None,
            seed: 1,
        }
    }
}

/// Ground truth (with `particle` ids, every sphere in the field of view) and detections (no ids).
#[derive(Debug, Clone)]
pub struct Series {
    pub truth: Positions,
    pub detections: Positions,
    /// Median nearest-neighbour distance at the start, per species [small, large], mm.
    pub spacing: [f64; 2],
}

impl SeriesSpec {
    fn check(&self) -> Result<(), SeriesError> {
        let bad = |name, value, problem| Err(SeriesError::Bad { name, value, problem });
        for (name, v) in [("box x", self.box_mm[0]), ("box y", self.box_mm[1]), ("box z", self.box_mm[2])] {
            if !(v.is_finite() && v > 0.0) {
                return bad(name, v, "must be > 0");
            }
        }
        for (name, v) in [("small diameter", self.diameters[0]), ("large diameter", self.diameters[1])] {
            if !(v.is_finite() && v > 0.0) {
                return bad(name, v, "must be > 0");
            }
        }
        if !(0.0..=1.0).contains(&self.phi) {
            return bad("phi", self.phi, "must be in [0, 1]");
        }
        if !(self.solid_fraction > 0.0 && self.solid_fraction <= 0.74) {
            return bad("solid_fraction", self.solid_fraction, "must be in (0, 0.74]");
        }
        for (name, v) in [
            ("rms_step", self.rms_step),
            ("steady_rms", self.steady_rms),
            ("noise", self.noise),
            ("tail_scale", self.tail_scale),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(name, v, "must be ≥ 0");
            }
        }
        for (name, v) in
            [("tail_fraction", self.tail_fraction), ("cage", self.cage), ("miss_rate", self.miss_rate)]
        {
            if !(0.0..=1.0).contains(&v) {
                return bad(name, v, "must be in [0, 1]");
            }
        }
        if !(self.shear.is_finite() && self.drift.iter().all(|d| d.is_finite())) {
            return bad("drift/shear", self.shear, "must be finite");
        }
        if let Some(m) = self.fov_margin
            && !(m >= 0.0 && 2.0 * m < self.box_mm[0].min(self.box_mm[1]))
        {
            return bad("fov_margin", m, "must be ≥ 0 and leave a field of view");
        }
        if let Some(g) = &self.segregation {
            if !(g.sr.is_finite() && g.sr >= 0.0) {
                return bad("segregation sr", g.sr, "must be finite and ≥ 0");
            }
            if !(g.amplitude.is_finite() && g.amplitude > 0.0) {
                return bad("segregation amplitude", g.amplitude, "must be > 0 mm");
            }
            if !(g.diffusion.is_finite() && g.diffusion >= 0.0) {
                return bad("segregation diffusion", g.diffusion, "must be ≥ 0 mm");
            }
            if let Some([lo, hi]) = g.walls
                && !(lo.is_finite() && hi.is_finite() && hi - lo > self.diameters[1])
            {
                return bad(
                    "segregation walls",
                    hi - lo,
                    "lid must be above the floor by more than a large diameter",
                );
            }
        }
        Ok(())
    }
}

/// FCC sites with nearest-neighbour distance `nn` in x∈[lo, hi], y∈[lo', hi'], z ≥ z0, lowest first.
fn fcc_sites(nn: f64, box_mm: [f64; 3], r: f64, z0: f64, count: usize) -> Vec<[f64; 3]> {
    let a = nn * std::f64::consts::SQRT_2;
    let basis = [[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.5, 0.0, 0.5], [0.0, 0.5, 0.5]];
    let (nx, ny) =
        (((box_mm[0] - 2.0 * r) / a).floor() as i64 + 1, ((box_mm[1] - 2.0 * r) / a).floor() as i64 + 1);
    let mut out = Vec::with_capacity(count);
    let mut kz = 0i64;
    while out.len() < count {
        let mut layer = Vec::new();
        for b in basis {
            for ix in 0..=nx {
                for iy in 0..=ny {
                    let p = [
                        r + (ix as f64 + b[0]) * a,
                        r + (iy as f64 + b[1]) * a,
                        z0 + r + (kz as f64 + b[2]) * a,
                    ];
                    if p[0] <= box_mm[0] - r + 1e-9 && p[1] <= box_mm[1] - r + 1e-9 {
                        layer.push(p);
                    }
                }
            }
        }
        layer.sort_by(|p, q| p[2].total_cmp(&q[2]));
        for p in layer {
            if out.len() < count {
                out.push(p);
            }
        }
        kz += 1;
        if nx <= 0 && ny <= 0 && kz > 1_000_000 {
            break;
        }
    }
    out
}

/// Generate a series (deterministic for a given seed).
pub fn generate(spec: &SeriesSpec) -> Result<Series, SeriesError> {
    spec.check()?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(spec.seed);
    let [ds, dl] = spec.diameters;
    let ratio = (dl / ds).powi(3);
    let n_small = if spec.phi >= 1.0 {
        spec.n_particles
    } else {
        (spec.n_particles as f64 * spec.phi / (spec.phi + (1.0 - spec.phi) / ratio)).round() as usize
    };
    let n_large = spec.n_particles - n_small.min(spec.n_particles);
    // FCC packs 0.7405 at contact; widen the spacing to the requested solid fraction.
    let widen = (0.7405 / spec.solid_fraction).cbrt();
    let spacing = [ds * widen, dl * widen];
    let mut sites: Vec<([f64; 3], Species, f64)> = Vec::new();
    let large = fcc_sites(spacing[1], spec.box_mm, 0.5 * dl, 0.0, n_large);
    let top = large.iter().map(|p| p[2] + 0.5 * dl).fold(0.0, f64::max);
    sites.extend(large.into_iter().map(|p| (p, Species::Large, dl)));
    let small = fcc_sites(spacing[0], spec.box_mm, 0.5 * ds, top + 0.5 * (spacing[0] - ds), n_small);
    sites.extend(small.into_iter().map(|p| (p, Species::Small, ds)));
    // Jitter within the free gap so starting spheres do not overlap.
    let start: Vec<Particle> = sites
        .iter()
        .map(|&(site, sp, d)| {
            let gap = spacing[sp.index()] - d;
            let p = std::array::from_fn(|c| site[c] + (rng.random::<f64>() - 0.5) * gap / 3f64.sqrt());
            Particle::new(0, p, d, sp)
        })
        .collect();
    evolve_with(&start, spec, &mut rng)
}

/// A series starting from given positions (e.g. a relaxed packing): frame 0 is `start`, each sphere
/// caged toward its starting position. `n_particles`, `phi`, `solid_fraction` and `diameters` of the
/// spec are not used.
pub fn evolve(start: &[Particle], spec: &SeriesSpec) -> Result<Series, SeriesError> {
    spec.check()?;
    for (k, p) in start.iter().enumerate() {
        if !(p.xyz().iter().all(|v| v.is_finite()) && p.diameter > 0.0) {
            return Err(SeriesError::Bad {
                name: "start position",
                value: k as f64,
                problem: "row is not finite",
            });
        }
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(spec.seed);
    evolve_with(start, spec, &mut rng)
}

/// Median nearest-neighbour distance among the spheres of one species (0 if fewer than two).
fn spacing_of(start: &[Particle], sp: Species) -> f64 {
    let pts: Vec<[f64; 3]> = start.iter().filter(|p| p.species == sp).map(|p| p.xyz()).collect();
    if pts.len() < 2 {
        return 0.0;
    }
    let Ok(tree) = ImmutableKdTree::<f64, 3>::new_from_slice(&pts) else { return 0.0 };
    let two = std::num::NonZeroUsize::new(2).expect("2 > 0");
    let mut nn: Vec<f64> = pts
        .iter()
        .filter_map(|p| {
            let hits = tree.query(p).nearest_n::<SquaredEuclidean<f64>>(two).execute();
            hits.iter().map(|h| h.distance).fold(None, |a: Option<f64>, d| Some(a.map_or(d, |a| a.max(d))))
        })
        .map(f64::sqrt)
        .collect();
    nn.sort_by(f64::total_cmp);
    nn[nn.len() / 2]
}

fn evolve_with(
    start: &[Particle],
    spec: &SeriesSpec,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Result<Series, SeriesError> {
    let spacing = Species::BOTH.map(|sp| spacing_of(start, sp));
    let sites: Vec<([f64; 3], Species, f64)> =
        start.iter().map(|p| (p.xyz(), p.species, p.diameter)).collect();
    let mut u = vec![[0.0f64; 3]; sites.len()];
    let sigma = spec.rms_step / 3f64.sqrt();
    let steady: Vec<[f64; 3]> = (0..sites.len())
        .map(|_| {
            std::array::from_fn(|_| {
                let e: f64 = StandardNormal.sample(rng);
                e * spec.steady_rms / 3f64.sqrt()
            })
        })
        .collect();
    let mut offset = vec![[0.0f64; 3]; sites.len()];
    let mut truth = Vec::new();
    let mut dets = Vec::new();
    let inside = |p: [f64; 3]| match spec.fov_margin {
        None => true,
        Some(m) => p[0] >= m && p[0] <= spec.box_mm[0] - m && p[1] >= m && p[1] <= spec.box_mm[1] - m,
    };
    let position = |k: usize, u: &[[f64; 3]], offset: &[[f64; 3]]| -> [f64; 3] {
        std::array::from_fn(|c| sites[k].0[c] + u[k][c] + offset[k][c])
    };
    for frame in 0..spec.frames {
        if frame > 0 {
            if let Some(g) = &spec.segregation {
                // The drift is set by the field at the start of the cycle, before anyone moves.
                let now: Vec<Particle> = (0..sites.len())
                    .map(|k| Particle::new(frame - 1, position(k, &u, &offset), sites[k].2, sites[k].1))
                    .collect();
                let field = frame_profile(frame - 1, &now, &g.profile);
                let sigma_d = g.diffusion;
                for (k, p) in now.iter().enumerate() {
                    let drift = field.phi_at(p.z).map_or(0.0, |phi| g.flux.dz(p.species, g.sr, phi));
                    let xi: f64 = StandardNormal.sample(rng);
                    offset[k][2] += g.amplitude * drift + sigma_d * xi;
                }
            }
            for (k, &(site, _, _)) in sites.iter().enumerate() {
                let scale = if rng.random::<f64>() < spec.tail_fraction { spec.tail_scale } else { 1.0 };
                for uc in u[k].iter_mut() {
                    let xi: f64 = StandardNormal.sample(rng);
                    *uc += -spec.cage * *uc + sigma * scale * xi;
                }
                let z = site[2] + u[k][2] + offset[k][2];
                offset[k][0] += spec.shear * z;
                for c in 0..3 {
                    offset[k][c] += spec.drift[c] + steady[k][c];
                }
            }
            if let Some([floor, lid]) = spec.segregation.and_then(|g| g.walls) {
                for k in 0..sites.len() {
                    let r = 0.5 * sites[k].2;
                    let (lo, hi) = (floor + r, lid - r);
                    let z = position(k, &u, &offset)[2];
                    // Mirror at the wall; once is enough for steps shorter than the gap.
                    let z_new = if z < lo {
                        (2.0 * lo - z).min(hi)
                    } else if z > hi {
                        (2.0 * hi - z).max(lo)
                    } else {
                        z
                    };
                    offset[k][2] += z_new - z;
                }
            }
        }
        for (k, &(_, species, d)) in sites.iter().enumerate() {
            let p = position(k, &u, &offset);
            if !inside(p) {
                continue;
            }
            let mut t = Particle::new(frame, p, d, species);
            t.particle = Some(k as u64);
            truth.push(t);
            if rng.random::<f64>() < spec.miss_rate {
                continue;
            }
            let q: [f64; 3] = std::array::from_fn(|c| {
                let e: f64 = StandardNormal.sample(rng);
                p[c] + spec.noise * e
            });
            dets.push(Particle::new(frame, q, d, species));
        }
    }
    Ok(Series { truth: Positions::new(truth), detections: Positions::new(dets), spacing })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lattice_has_requested_counts_and_no_overlaps() {
        let spec = SeriesSpec { n_particles: 600, frames: 1, ..Default::default() };
        let s = generate(&spec).unwrap();
        let rows = &s.truth.rows;
        assert_eq!(rows.len(), 600);
        let n_large = rows.iter().filter(|p| p.species == Species::Large).count();
        // Φ = 0.5 by volume with d_l = 2 d_s: one large per 8 small.
        assert!((n_large as f64 - 600.0 / 9.0).abs() <= 1.0, "{n_large}");
        for (i, a) in rows.iter().enumerate() {
            for b in &rows[i + 1..] {
                let d = (0..3).map(|c| (a.xyz()[c] - b.xyz()[c]).powi(2)).sum::<f64>().sqrt();
                assert!(d >= a.radius() + b.radius() - 1e-9, "overlap {d} between {a:?} and {b:?}");
            }
        }
    }

    #[test]
    fn steps_have_the_requested_rms() {
        let spec = SeriesSpec { n_particles: 900, frames: 3, rms_step: 0.4, ..Default::default() };
        let s = generate(&spec).unwrap();
        let (a, b) = (s.truth.frame(1), s.truth.frame(2));
        let ms: f64 = a
            .iter()
            .zip(b)
            .map(|(p, q)| (0..3).map(|c| (p.xyz()[c] - q.xyz()[c]).powi(2)).sum::<f64>())
            .sum::<f64>()
            / a.len() as f64;
        assert!((ms.sqrt() - 0.4).abs() < 0.02, "rms {}", ms.sqrt());
    }

    #[test]
    fn evolve_starts_from_the_given_packing() {
        let start: Vec<Particle> =
            (0..20).map(|k| Particle::new(0, [5.0 * k as f64, 1.0, 2.0], 4.0, Species::Small)).collect();
        let spec = SeriesSpec { frames: 3, rms_step: 0.1, drift: [1.0, 0.0, 0.0], ..Default::default() };
        let s = evolve(&start, &spec).unwrap();
        assert_eq!(
            s.truth.frame(0).iter().map(|p| p.xyz()).collect::<Vec<_>>(),
            start.iter().map(|p| p.xyz()).collect::<Vec<_>>()
        );
        assert!((s.spacing[0] - 5.0).abs() < 1e-12 && s.spacing[1] == 0.0);
        let mean_dx: f64 = s.truth.frame(2).iter().zip(&start).map(|(p, q)| p.x - q.x).sum::<f64>() / 20.0;
        assert!((mean_dx - 2.0).abs() < 0.1, "{mean_dx}");
        let bad = SeriesSpec { miss_rate: 1.5, ..Default::default() };
        assert!(evolve(&start, &bad).unwrap_err().to_string().contains("miss_rate"));
    }
}
