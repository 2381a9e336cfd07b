//! The continuum model's particle-level dynamics: point particles of each species drifting at their
//! species' speed in a continuum solution φ(ẑ, t) and diffusing, walls reflecting. The synthetic
//! series' continuum drive (`synth::series`) moves its packed spheres by the same step; the fits'
//! parametric bootstrap ([`ParticleModel`], `fit.error_bars = "bootstrap"`) replicates a measured
//! experiment with it: the fitted model's dynamics on as many spheres as the experiment had, started
//! where its first frame puts them, coarse-grained into profiles as the measurement was.
//!
//! Why a bootstrap of the dynamics rather than of the residuals: over seeds of synthetic truth the
//! fitted S_r scattered 2.3× wider than the residual-based (sandwich) error bars said, while on the
//! continuum plus counting noise the same bars covered. What scatters S_r is the finite set of
//! spheres' own coherent departure from their continuum, which a fit absorbs as a change of S_r and
//! leaves out of its residuals; only a model of the finite-N dynamics sees it.

use crate::table::Species;
use crate::theory::flux::Flux;
use crate::theory::solve::{Initial, Limiter, Order, SolveError, SolveParams, Stepper};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

/// How the continuum drives a sphere at continuum height ζ ∈ [0, h] (mm) through one substep of
/// `dt` cycles: at A times its species' flux speed at the φ of its height (cells of `cell_h` mm),
/// plus its diffusive step, walls reflecting.
pub struct ContinuumDrive<'a> {
    pub flux: &'a Flux,
    pub sr: f64,
    /// A = h tan θ_max (mm).
    pub amplitude: f64,
    pub h: f64,
    pub cell_h: f64,
    pub dt: f64,
}

impl ContinuumDrive<'_> {
    /// Speed (mm per cycle) of species `sp` at height `zeta` in the continuum `phi`.
    pub fn speed(&self, phi: &[f64], sp: Species, zeta: f64) -> f64 {
        self.amplitude * self.flux.dz(sp, self.sr, phi_at(phi, self.cell_h, zeta))
    }

    /// ζ after one substep from the continuum `phi0` to `phi1`, with the diffusive step `noise`
    /// (mm): Heun's predictor-corrector on the drift (weak order 2 for additive noise).
    pub fn step(&self, phi0: &[f64], phi1: &[f64], sp: Species, zeta: f64, noise: f64) -> f64 {
        let v0 = self.speed(phi0, sp, zeta);
        let predicted = reflect(zeta + v0 * self.dt + noise, 0.0, self.h);
        let v1 = self.speed(phi1, sp, predicted);
        reflect(zeta + 0.5 * (v0 + v1) * self.dt + noise, 0.0, self.h)
    }
}

/// φ of a continuum `phi` (at least two cells of `cell_h` over [0, h]) at height ζ, linear between
/// the cells' centres and held beyond the outer ones, within [0, 1].
pub fn phi_at(phi: &[f64], cell_h: f64, zeta: f64) -> f64 {
    at_fraction(phi, zeta / cell_h - 0.5).clamp(0.0, 1.0)
}

/// `values` (at least two) at the fractional index `u`: linear between neighbours, held beyond the
/// ends.
pub fn at_fraction(values: &[f64], u: f64) -> f64 {
    let n = values.len();
    let u = u.clamp(0.0, (n - 1) as f64);
    let i = (u.floor() as usize).min(n - 2);
    let t = u - i as f64;
    values[i] * (1.0 - t) + values[i + 1] * t
}

/// Fold `v` back into [lo, hi] (reflecting walls); the midpoint when the range is empty.
pub fn reflect(mut v: f64, lo: f64, hi: f64) -> f64 {
    if hi <= lo {
        return 0.5 * (lo + hi);
    }
    for _ in 0..8 {
        if v < lo {
            v = 2.0 * lo - v;
        } else if v > hi {
            v = 2.0 * hi - v;
        } else {
            return v;
        }
    }
    v.clamp(lo, hi)
}

/// Take each species' mean out of its spheres' vertical steps, substep by substep, and rescale by
/// √(n/(n − 1)), which keeps each step's variance where the species' steps share one width (with
/// heavy tails the centring moves an O(1/n) share of it from the wide steps to the others). It runs
/// before the walls reflect the steps, so the species' realised mean step is near zero, not zero. Independent steps move each species' centre of
/// mass by a random walk of its own (the 430 large spheres of the tests' 40 mm box by ≈ 0.6 mm rms
/// over 60 cycles at S_r/D_r = 10), a coherent shift of every profile that a fit cannot tell from
/// a change of S_r and its residuals cannot see; the density each species follows in expectation
/// is the same (the mean is 1/n of each step).
pub fn centre_species_steps(kinds: &[Species], steps: &mut [Vec<f64>], substeps: usize) {
    for species in [Species::Small, Species::Large] {
        let members: Vec<usize> = (0..kinds.len()).filter(|&i| kinds[i] == species).collect();
        let n = members.len();
        if n < 2 {
            continue;
        }
        let gain = (n as f64 / (n - 1) as f64).sqrt();
        for k in 0..substeps {
            let mean = members.iter().map(|&i| steps[i][k]).sum::<f64>() / n as f64;
            for &i in &members {
                steps[i][k] = gain * (steps[i][k] - mean);
            }
        }
    }
}

/// Why a model cannot be replicated on particles.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReplicateError {
    #[error("the particles' continuum: {0}")]
    Solve(#[from] SolveError),
    #[error(
        "the particles' drive would keep {substeps} substeps × {cycles} cycles of {cells} cells: the fitted drift is \
         too fast for a bootstrap of the dynamics"
    )]
    TooLarge { substeps: usize, cycles: usize, cells: usize },
    #[error("the first frame holds no spheres over the cross-section: nothing to move")]
    NoParticles,
    #[error(
        "{particles} spheres × {substeps} substeps a cycle are too many for a bootstrap of the dynamics (check the \
         cross-section's unit: mm²)"
    )]
    TooMany { particles: usize, substeps: usize },
}

/// Most particles × substeps of one cycle a replicate holds (8 bytes each: 128 MiB).
const MAX_PARTICLE_STEPS: usize = 16 << 20;

/// Most substep snapshots × cells a replication keeps (8 bytes each: 256 MiB).
const MAX_SNAPSHOT_CELLS: usize = 32 << 20;

/// Longest substep of the particles' drive (cycles; the solver's CFL step is often shorter). The
/// synthetic series takes 1/20 of a cycle, but its fits showed no trend with the substep between
/// 1/200 and 1/5 of a cycle, and the bootstrap runs the drive dozens of times per fit.
const MAX_SUBSTEP: f64 = 0.1;

/// A measured experiment as the fitted model would run it on particles: the fitted flux and
/// coefficients, the experiment's spheres (counted from the first frame's solid fractions over its
/// cross-section) and the measurement's bins. Heights in the unit of the profiles' z, from the floor
/// of the bottom bin.
#[derive(Debug, Clone)]
pub struct ParticleModel<'a> {
    pub flux: Flux,
    pub sr: f64,
    pub dr: f64,
    /// A (unit of z).
    pub amplitude: f64,
    /// Bin height (unit of z); the bins span [0, bins · dz].
    pub dz: f64,
    /// Cells of the driving continuum per bin.
    pub refine: usize,
    /// Small and large radii (unit of z).
    pub radii: [f64; 2],
    /// Cross-section the profiles average over (unit of z²).
    pub area: f64,
    /// The kernel the measured profiles were coarse-grained with; the replicates' alike.
    pub kernel: crate::fields::Kernel,
    /// The first frame's solid fractions [ν_s, ν_l] per bin, bottom first.
    pub first: &'a [[f64; 2]],
    /// Cycles after the first frame at which profiles are taken, ascending.
    pub times: &'a [usize],
}

/// A model's replicates: the profiles of the particles' start (every replicate starts alike) and
/// of each replicate at each of [`ParticleModel::times`], φ per bin (`None`: no solids in the bin).
#[derive(Debug, Clone, PartialEq)]
pub struct Replicates {
    pub start: Vec<Option<f64>>,
    pub runs: Vec<Vec<Vec<Option<f64>>>>,
    /// Spheres per species [small, large] the replicates moved.
    pub spheres: [usize; 2],
}

impl ParticleModel<'_> {
    fn height(&self) -> f64 {
        self.first.len() as f64 * self.dz
    }

    /// Each species' centres at the quantiles of its first-frame solid fraction (piecewise uniform
    /// in each bin): as many spheres as the bins hold, ν · area · dz over a sphere's volume. Even
    /// quantiles, not random draws: the start is the measured one, not a sample of it.
    fn start(&self) -> Result<Vec<(Species, f64)>, ReplicateError> {
        let counts: Vec<Vec<f64>> = (0..2)
            .map(|k| {
                let v = crate::geometry::sphere_volume(self.radii[k]);
                self.first.iter().map(|nu| nu[k].max(0.0) * self.area * self.dz / v).collect()
            })
            .collect();
        let all: f64 = counts.iter().flatten().sum();
        if !(all >= 0.5) {
            return Err(ReplicateError::NoParticles);
        }
        if all > MAX_PARTICLE_STEPS as f64 {
            return Err(ReplicateError::TooMany { particles: all.round() as usize, substeps: 1 });
        }
        let mut out = Vec::new();
        for (k, sp) in [Species::Small, Species::Large].into_iter().enumerate() {
            let count = &counts[k];
            let total: f64 = count.iter().sum();
            let n = total.round() as usize;
            let (mut bin, mut below) = (0usize, 0.0);
            for i in 0..n {
                let q = (i as f64 + 0.5) / n as f64 * total;
                while bin + 1 < count.len() && below + count[bin] < q {
                    below += count[bin];
                    bin += 1;
                }
                let f = if count[bin] > 0.0 { ((q - below) / count[bin]).clamp(0.0, 1.0) } else { 0.5 };
                out.push((sp, (bin as f64 + f) * self.dz));
            }
        }
        Ok(out)
    }

    /// φ per bin of particles at heights `z`, coarse-grained as the measured profiles were
    /// (`kernel`, as `fields::frame_profile` does): with the slab kernel each sphere's volume spread
    /// over its height (the exact sphere–slab volumes), cut at the floor and the top; with a
    /// smoothing kernel its volume inside the box spread by the kernel about its centre, normalised
    /// over the height.
    fn profile(&self, kinds: &[Species], z: &[f64]) -> Vec<Option<f64>> {
        use crate::fields::{Kernel, slab_volume, spread_by_kernel};
        let bins = self.first.len();
        let h = self.height();
        let edges: Vec<f64> = (0..=bins).map(|b| b as f64 * self.dz).collect();
        let mut nu = [vec![0.0f64; bins], vec![0.0f64; bins]];
        for (sp, &c) in kinds.iter().zip(z) {
            let k = sp.index();
            let r = self.radii[k];
            match self.kernel {
                Kernel::Slab => {
                    let lo = ((c - r) / self.dz).floor().max(0.0) as usize;
                    let hi = (((c + r) / self.dz).ceil().max(0.0) as usize).min(bins);
                    for (b, v) in nu[k].iter_mut().enumerate().take(hi).skip(lo) {
                        *v += slab_volume(c, r, b as f64 * self.dz, (b + 1) as f64 * self.dz);
                    }
                }
                kernel => spread_by_kernel(kernel, c, slab_volume(c, r, 0.0, h), &edges, &mut nu[k]),
            }
        }
        nu[0].iter().zip(&nu[1]).map(|(&s, &l)| (s + l > 0.0).then(|| s / (s + l))).collect()
    }

    /// `replicates` runs of the model's particle dynamics from the measured start, each on its own
    /// random stream of `seed` (the same seed gives the same replicates on any number of threads).
    /// The continuum that drives them is solved once from the start's centre share (in cells of
    /// `refine` per bin); every particle steps in the solver's substeps (at most 1/10 cycle) by
    /// [`ContinuumDrive`], its diffusive steps centred per species as the synthetic series' are
    /// ([`centre_species_steps`]).
    pub fn replicate(&self, replicates: usize, seed: u64) -> Result<Replicates, ReplicateError> {
        let h = self.height();
        let bins = self.first.len();
        let cells = bins * self.refine.max(1);
        let cell_h = h / cells as f64;
        let start = self.start()?;
        let kinds: Vec<Species> = start.iter().map(|p| p.0).collect();
        let z0: Vec<f64> = start.iter().map(|p| p.1).collect();
        // The drive's start is where the centres are, as the synthetic series starts its continuum.
        let mut share = vec![[0.0f64; 2]; cells];
        for (&sp, &z) in kinds.iter().zip(&z0) {
            let c = ((z / cell_h) as usize).min(cells - 1);
            share[c][sp.index()] += self.radii[sp.index()].powi(3);
        }
        let defined: Vec<(usize, f64)> = share
            .iter()
            .enumerate()
            .filter(|(_, v)| v[0] + v[1] > 0.0)
            .map(|(i, v)| (i, v[0] / (v[0] + v[1])))
            .collect();
        let initial: Vec<f64> = (0..cells)
            .map(|i| defined.iter().min_by_key(|(j, _)| j.abs_diff(i)).map_or(0.5, |d| d.1))
            .collect();
        let last = self.times.last().copied().unwrap_or(0);
        let mut p = SolveParams::new(self.flux, self.sr, self.dr, h / self.amplitude, 0.5, last as u32);
        p.cells = cells;
        p.initial = Initial::Profile(initial);
        p.order = Order::Second(Limiter::VanLeer);
        p.max_dt = Some(MAX_SUBSTEP);
        let settings = p.validate()?;
        let mut stepper = Stepper::new(&settings);
        let dt = stepper.dt();
        let substeps = (1.0 / dt).round() as usize;
        if substeps.saturating_mul(last).saturating_mul(cells) > MAX_SNAPSHOT_CELLS {
            return Err(ReplicateError::TooLarge { substeps, cycles: last, cells });
        }
        if start.len().saturating_mul(substeps) > MAX_PARTICLE_STEPS {
            return Err(ReplicateError::TooMany { particles: start.len(), substeps });
        }
        // Every replicate is driven by the same continuum: keep it at every substep boundary.
        let mut snaps = Vec::with_capacity(last * substeps + 1);
        snaps.push(stepper.phi().to_vec());
        for _ in 0..last * substeps {
            stepper.step();
            snaps.push(stepper.phi().to_vec());
        }
        let sigma = (2.0 * self.dr * self.amplitude * self.amplitude * dt).sqrt();
        let drive =
            ContinuumDrive { flux: &self.flux, sr: self.sr, amplitude: self.amplitude, h, cell_h, dt };
        let key = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xB007_57A9_0000).get_seed();
        let runs = (0..replicates)
            .into_par_iter()
            .map(|rep| {
                let mut rng = rand_chacha::ChaCha8Rng::from_seed(key);
                rng.set_stream(rep as u64);
                let mut z = z0.clone();
                let mut steps = vec![vec![0.0; substeps]; z.len()];
                let mut out = Vec::with_capacity(self.times.len());
                let mut next = 0;
                for c in 1..=last {
                    for s in steps.iter_mut() {
                        for v in s.iter_mut() {
                            let xi: f64 = StandardNormal.sample(&mut rng);
                            *v = sigma * xi;
                        }
                    }
                    centre_species_steps(&kinds, &mut steps, substeps);
                    let base = (c - 1) * substeps;
                    for ((zi, sp), st) in z.iter_mut().zip(&kinds).zip(&steps) {
                        for (k, &noise) in st.iter().enumerate() {
                            *zi = drive.step(&snaps[base + k], &snaps[base + k + 1], *sp, *zi, noise);
                        }
                    }
                    while next < self.times.len() && self.times[next] == c {
                        out.push(self.profile(&kinds, &z));
                        next += 1;
                    }
                }
                out
            })
            .collect();
        let n_small = kinds.iter().filter(|k| **k == Species::Small).count();
        Ok(Replicates { start: self.profile(&kinds, &z0), runs, spheres: [n_small, kinds.len() - n_small] })
    }
}
