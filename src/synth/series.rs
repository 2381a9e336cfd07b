//! Synthetic segregation experiments: a packed scene moved cycle by cycle by the segregation
//! kinematics of SCIENCE.md §4, then rendered one stack per cycle, with every sphere's identity kept
//! as ground truth.
//!
//! Each cycle every sphere (1) drifts vertically by the per-size displacement of the chosen flux
//! function at its LOCAL small fraction φ (a Gaussian-kernel profile of the current positions),
//! Δz_s = −A S_r F/φ, Δz_l = +A S_r F/(1 − φ), A = h tan θ_max with h the box height; (2) takes a
//! diffusive random step drawn by [`crate::synth::tracks::evolve`] (the position-level generator;
//! this module adds the physics it lacks: drift from φ and overlap relaxation); (3) is pushed out of
//! overlaps by [`super::relax`], which also keeps it inside the walls (under the continuum drive
//! the relaxation's own mixing of the sizes is measured each cycle and the vertical steps narrowed to
//! make up for it, so φ(z, t) spreads at the continuum's D). A bulk shear offset between
//! cycles is an offset of the recorded positions, x + c · shear · z in cycle c (each scan catching the
//! bed further along a steady shear): hard walls would otherwise squeeze it into a non-uniform
//! compression. Spheres it carries out of the box leave the image. A field of view narrower than the box
//! (spheres leave and enter) is rendered as a sub-box; detection misses are rows dropped from
//! located positions ([`drop_detections`]), the truth keeps them.

use super::{RelaxOptions, RelaxStats, SceneSettings, Sphere, SynthError, pack, relax, render, scene_grid};
use crate::fields::{Kernel, ProfileSettings, frame_profile};
use crate::geometry::{BoxMm, Grid};
use crate::synth::tracks::{SeriesSpec, evolve};
use crate::table::{Particle, Positions, Species};
use crate::theory::flux::{Flux, FluxKind, Normalisation};
pub use crate::theory::particles::ContinuumDrive;
use crate::theory::particles::{at_fraction, centre_species_steps, phi_at, reflect};
use crate::theory::solve::{Initial, SolveParams, Stepper};
use crate::volume::Volume;
use indicatif::ProgressBar;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Parameters of the motion between cycles (written to `series.toml`). Lengths in mm, per cycle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SeriesSettings {
    /// Number of cycles (stacks): frames 0..cycles, frame 0 the packing as made.
    pub cycles: u32,
    /// Flux function: `quadratic` or `cubic`.
    #[serde(with = "flux_kind")]
    pub flux: FluxKind,
    /// κ of the cubic flux, in [0, 1) (ignored by the quadratic).
    pub kappa: f64,
    /// Normalisation of A_κ: `amplitude` or `integral`.
    #[serde(with = "normalisation")]
    pub normalisation: Normalisation,
    /// Segregation rate S_r per cycle (in ẑ = z/A units); 0 switches the drift off.
    pub sr: f64,
    /// Shear angle θ_max in degrees: A = LZ · tan θ_max.
    pub theta_max_deg: f64,
    /// RMS length of the diffusive 3D step per cycle (D = rms² / 6 per cycle).
    pub rms_step: f64,
    /// Share of steps drawn `tail_scale` times wider (heavy tails, steps beyond the spacing).
    #[serde(default)]
    pub tail_fraction: f64,
    #[serde(default = "default_tail_scale")]
    pub tail_scale: f64,
    /// Bulk shear offset of the recorded positions per cycle, Δx = shear · z (dimensionless).
    pub shear: f64,
    /// Width σ (mm) of the Gaussian kernel of the local-φ profile.
    pub phi_width: f64,
    /// Field of view: render only x ∈ [m, LX − m], y ∈ [m, LY − m] (all z); `None`: the whole box.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fov_margin: Option<f64>,
    /// Sweep budget of the overlap relaxation after each cycle's moves.
    pub relax_sweeps: usize,
    /// Where the drift comes from (files without the key were made by the local drive).
    #[serde(default = "Drive::legacy")]
    pub drive: Drive,
}

/// The small spheres' mean height change over a series against the continuum solution's
/// ([`Experiment::followed`]), mm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Followed {
    pub spheres_mm: f64,
    pub solution_mm: f64,
}

impl Followed {
    /// The share of the solution's descent the spheres realised (1 when they follow it).
    pub fn ratio(&self) -> f64 {
        if self.solution_mm.abs() > 1e-12 { self.spheres_mm / self.solution_mm } else { 1.0 }
    }

    /// More than 10 % off: a series whose spheres did not follow the kinematics it was given (before
    /// the relaxation kept the drift, the demo's realised 84 %) is not ground truth for a fit.
    pub fn departs(&self) -> bool {
        (self.ratio() - 1.0).abs() > 0.1
    }
}

/// How each cycle's drift is found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Drive {
    /// From the continuum solution φ(z, t) of the segregation equation (S_r, κ, D_r = D/A² with the
    /// series' own diffusivity D), solved alongside from the spheres' initial centre share. Every sphere
    /// drifts at the φ of its height and diffuses with D, in substeps of the solver's time step;
    /// overlaps are then relaxed mostly sideways. The drift does not depend on the spheres' own noisy
    /// φ, so their density follows the solution in expectation (the Fokker–Planck equation of each
    /// species is the segregation equation): the series is ground truth for the theory fits.
    Continuum,
    /// From the local φ of the current positions (a Gaussian-kernel profile), one step per cycle,
    /// overlaps relaxed along the centre lines. In a dense packing the relaxation pushes back much of
    /// the drift, so the series does not follow the kinematics it was given (kept to show that).
    Local,
}

impl Drive {
    fn legacy() -> Self {
        Drive::Local
    }
    pub fn as_str(&self) -> &'static str {
        match self {
            Drive::Continuum => "continuum",
            Drive::Local => "local",
        }
    }
}

impl std::fmt::Display for Drive {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

impl std::str::FromStr for Drive {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "continuum" => Ok(Drive::Continuum),
            "local" => Ok(Drive::Local),
            _ => Err(format!("unknown drive '{s}' (expected continuum or local)")),
        }
    }
}

/// What moves the spheres, in the demo's render key: a rendered demo from an older generator is
/// rendered again rather than reused.
pub const GENERATOR: &str =
    "continuum drive, wall layers, independent seeds, sharp start, the relaxation's mixing made up for";

/// Largest substeps × cells of one cycle's continuum snapshots under [`Drive::Continuum`]
/// (8 bytes each: 256 MiB).
const MAX_SUBSTEP_CELLS: usize = 32 << 20;

/// Weight of the vertical component of the relaxation pushes under [`Drive::Continuum`].
const CONTINUUM_VERTICAL_PUSH: f64 = 0.1;

/// Height bands (mm) and rounds of [`relax_keeping_drift`]: three rounds took the lag from 1.7 to
/// 0.25 mm on the demo, ten no further.
const RELAX_BAND: f64 = 2.0;
const RELAX_ROUNDS: usize = 3;

/// Width of the Gaussian that spreads each centre over the continuum's start ([`centre_share`]), in
/// small diameters: half a cell of the base grid (cells of ¼ d_s). The start was spread by ½ d_s
/// before 2026-12-20; a smoother start than the spheres' own is a fan started earlier, and the
/// spheres it drove segregated ahead of a fit started from their own first frame: truth-level
/// S_r +7.8 % at S_r/D_r = 100 (point particles under the same drive, 20 copies of one start,
/// no relaxation), +3.9 % at ¼ d_s, +2.2 % at ⅛ d_s.
const START_SPREAD_DS: f64 = 0.125;

fn default_tail_scale() -> f64 {
    3.0
}

mod flux_kind {
    use crate::theory::flux::FluxKind;
    use serde::{Deserialize, Deserializer, Serializer};
    pub fn serialize<S: Serializer>(k: &FluxKind, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(k.as_str())
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<FluxKind, D::Error> {
        String::deserialize(d)?.parse().map_err(serde::de::Error::custom)
    }
}

mod normalisation {
    use crate::theory::flux::Normalisation;
    use serde::{Deserialize, Deserializer, Serializer};
    pub fn serialize<S: Serializer>(k: &Normalisation, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(k.as_str())
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Normalisation, D::Error> {
        String::deserialize(d)?.parse().map_err(serde::de::Error::custom)
    }
}

impl SeriesSettings {
    /// `cycles` cycles of quadratic-flux kinematics at the paper's per-cycle displacement fit,
    /// S_r = 0.008, with θ_max the one default of every command that takes it (the paper's ±30°,
    /// CONVENTIONS.md), RMS step 0.2 mm (0.05 d_s for d_s = 4 mm), no shear offset, the whole box in
    /// view.
    pub fn new(cycles: u32) -> Self {
        Self {
            cycles,
            flux: FluxKind::Quadratic,
            kappa: 0.0,
            normalisation: Normalisation::Amplitude,
            sr: 0.008,
            theta_max_deg: crate::theory::fit::PAPER_THETA_MAX_DEG,
            rms_step: 0.2,
            tail_fraction: 0.0,
            tail_scale: default_tail_scale(),
            shear: 0.0,
            // One small diameter of the paper's 4 mm spheres; [`Self::for_diameter`] for others.
            phi_width: 4.0,
            fov_margin: None,
            relax_sweeps: 2000,
            drive: Drive::Continuum,
        }
    }

    /// The defaults for small spheres `d_small` mm across: the local-φ kernel one small diameter
    /// wide (what `rims render --cycles` and the demo use).
    pub fn for_diameter(cycles: u32, d_small: f64) -> Self {
        Self { phi_width: d_small, ..Self::new(cycles) }
    }

    /// The flux function these settings ask for.
    pub fn flux_function(&self) -> Result<Flux, SynthError> {
        Flux::new(self.flux, self.kappa, self.normalisation)
            .map_err(|source| SynthError::Flux { kappa: self.kappa, source })
    }

    /// Displacement amplitude A = LZ · tan θ_max (mm) in the box `bx`.
    pub fn amplitude(&self, bx: BoxMm) -> f64 {
        bx.lz() * self.theta_max_deg.to_radians().tan()
    }

    /// The field of view: offset of its corner in the box and its extent.
    pub fn view(&self, bx: BoxMm) -> Result<([f64; 3], BoxMm), SynthError> {
        let Some(m) = self.fov_margin else { return Ok(([0.0; 3], bx)) };
        let sub =
            BoxMm::new(bx.lx() - 2.0 * m, bx.ly() - 2.0 * m, bx.lz()).map_err(|_| SynthError::Invalid {
                name: "fov_margin",
                value: m.to_string(),
                why: format!("leaves no field of view in the {} × {} mm box", bx.lx(), bx.ly()),
            })?;
        Ok(([m, m, 0.0], sub))
    }

    /// Check every parameter against the scene; the error names the one at fault.
    pub fn validate(&self, scene: &SceneSettings) -> Result<(), SynthError> {
        let bad = |name: &'static str, value: f64, why: &str| {
            Err(SynthError::Invalid { name, value: value.to_string(), why: why.to_string() })
        };
        if self.cycles == 0 {
            return bad("cycles", 0.0, "a series needs at least one cycle");
        }
        self.flux_function()?;
        if !(self.sr.is_finite() && self.sr >= 0.0) {
            return bad("S_r", self.sr, "segregation rate must be a finite number ≥ 0");
        }
        if !(self.theta_max_deg.is_finite() && (0.0..90.0).contains(&self.theta_max_deg)) {
            return bad("theta_max", self.theta_max_deg, "shear angle must lie in [0, 90) degrees");
        }
        if !(self.rms_step.is_finite() && self.rms_step >= 0.0) {
            return bad("rms_step", self.rms_step, "must be a finite number ≥ 0 (mm)");
        }
        if !(0.0..=1.0).contains(&self.tail_fraction) {
            return bad("tail_fraction", self.tail_fraction, "share of wide steps must lie in [0, 1]");
        }
        if !(self.tail_scale.is_finite() && self.tail_scale >= 1.0) {
            return bad("tail_scale", self.tail_scale, "must be a finite number ≥ 1");
        }
        if !self.shear.is_finite() {
            return bad("shear", self.shear, "must be a finite number");
        }
        let bx = scene.packing.box_mm;
        // A series whose spheres would cross the box within a cycle has no packing that can follow
        // it (and its continuum would need millions of substeps per cycle): say so, not render
        // other kinematics (or run out of memory).
        let drift = self.sr * self.amplitude(bx);
        if drift > bx.lz() {
            return bad(
                "S_r",
                self.sr,
                &format!(
                    "moves the spheres up to S_r · A = {drift:.4} mm per cycle (A = LZ tan θ_max = {:.3} mm), more \
                     than the box height {} mm: no packing can follow; lower S_r or θ_max",
                    self.amplitude(bx),
                    bx.lz()
                ),
            );
        }
        if self.rms_step > bx.lz() {
            return bad(
                "rms_step",
                self.rms_step,
                &format!(
                    "a diffusive step larger than the box height {} mm cannot be followed by a packing",
                    bx.lz()
                ),
            );
        }
        if !(self.phi_width.is_finite() && self.phi_width > 0.0 && self.phi_width < bx.lz()) {
            return bad(
                "phi_width",
                self.phi_width,
                "kernel width must be > 0 and below the box height (mm)",
            );
        }
        if let Some(m) = self.fov_margin {
            if !(m.is_finite() && m >= 0.0) {
                return bad("fov_margin", m, "must be a finite number ≥ 0 (mm)");
            }
            let (_, sub) = self.view(bx)?;
            let dmax = scene.voxel.xyz().into_iter().fold(0.0, f64::max);
            if sub.lx().min(sub.ly()) < scene.packing.d_large.max(dmax) {
                return bad("fov_margin", m, "leaves a field of view narrower than one large sphere");
            }
        }
        if self.relax_sweeps == 0 {
            return bad("relax_sweeps", 0.0, "the relaxation needs at least one sweep");
        }
        Ok(())
    }
}

/// A synthetic experiment: the spheres of every cycle (full box coordinates) and what it took.
#[derive(Debug, Clone)]
pub struct Experiment {
    /// Spheres per cycle, same order (index = particle id) in every cycle, before the shear offset.
    pub cycles: Vec<Vec<Sphere>>,
    /// Shear offset per cycle of the recorded positions (Δx = shear · z).
    pub shear: f64,
    /// Box the spheres live in.
    pub box_mm: BoxMm,
    /// Corner of the field of view in the box, and its extent.
    pub view: ([f64; 3], BoxMm),
    /// Displacement amplitude A (mm).
    pub amplitude: f64,
    /// Packing report of cycle 0.
    pub pack: super::PackReport,
    /// Relaxation after each cycle's moves (cycles 1..).
    pub relax: Vec<RelaxStats>,
    /// Under [`Drive::Continuum`]: the solution that drove the series, φ per cell (equal cells over
    /// [0, LZ], bottom first) at every cycle.
    pub continuum: Option<Vec<Vec<f64>>>,
    /// Under [`Drive::Continuum`]: the vertical mixing the overlap relaxations added, as a share of
    /// the random steps' diffusivity (pooled over the series and by bins of φ), which the steps
    /// were narrowed to make up for: each cycle's vertical steps at φ have the continuum's
    /// D/(1 + share(φ)), share(φ) measured over the cycles before it and shrunk by its noise.
    /// φ(z, t) spreads at the continuum's D; the spheres' own vertical self-diffusion is not the
    /// imposed D. `None` under the local drive or when no cycle had a gradient to measure against.
    pub relax_mixing: Option<RelaxShare>,
    /// Width (mm) of the wall layers into which the continuum's wall strips are squeezed
    /// ([`WallMap`]); outside them the spheres sit at their continuum heights.
    pub wall_layer: f64,
    /// Where the spheres cannot follow the kinematics they were given (say it with the series).
    pub warnings: Vec<String>,
}

impl Experiment {
    /// Sphere `s` of cycle `frame` as recorded: shifted by the accumulated shear offset.
    pub fn recorded(&self, frame: usize, s: &Sphere) -> Sphere {
        let dx = frame as f64 * self.shear * s.center[2];
        Sphere { center: [s.center[0] + dx, s.center[1], s.center[2]], ..*s }
    }

    /// Every sphere of every cycle as recorded, with its `particle` id, in box coordinates.
    pub fn truth(&self) -> Positions {
        let rows = self.cycles.iter().enumerate().flat_map(|(f, spheres)| {
            spheres.iter().enumerate().map(move |(k, s)| {
                let mut p = self.recorded(f, s).particle(f as u32);
                p.particle = Some(k as u64);
                p
            })
        });
        Positions::new(rows.collect())
    }

    /// How far the spheres followed the continuum that drove them: the small spheres' mean height
    /// change from the first to the last cycle, and the solution's (both in continuum heights ζ).
    /// `None` without a continuum or with fewer than two cycles. The drift is the truth of a series
    /// only where the two agree.
    pub fn followed(&self) -> Option<Followed> {
        let sol = self.continuum.as_ref()?;
        let (first, last) = (sol.first()?, sol.last()?);
        if sol.len() < 2 || self.cycles.len() != sol.len() {
            return None;
        }
        let h = self.box_mm.lz();
        let cell = h / first.len() as f64;
        let com = |phi: &[f64]| {
            let m: f64 = phi.iter().sum();
            phi.iter().enumerate().map(|(i, p)| (i as f64 + 0.5) * cell * p).sum::<f64>() / m.max(1e-300)
        };
        let mean_zeta = |sp: &[Sphere]| {
            let (sum, n) = sp
                .iter()
                .filter(|s| s.species == Species::Small)
                .fold((0.0, 0usize), |(a, n), s| (a + self.continuum_height(s), n + 1));
            (n > 0).then(|| sum / n as f64)
        };
        let spheres = mean_zeta(self.cycles.last()?)? - mean_zeta(&self.cycles[0])?;
        Some(Followed { spheres_mm: spheres, solution_mm: com(last) - com(first) })
    }

    /// A sphere's height in the continuum that drove the series ([`WallMap`]): its centre height
    /// outside the wall layers, mm.
    pub fn continuum_height(&self, s: &Sphere) -> f64 {
        WallMap::new(self.box_mm.lz(), s.radius, self.wall_layer).to_zeta(s.center[2])
    }

    /// The driving solution as a profiles table (frame, z = the cell's centre, φ): what a fit of
    /// the truth should recover.
    pub fn continuum_profiles(&self) -> Option<crate::table::Profiles> {
        let sol = self.continuum.as_ref()?;
        let cell = self.box_mm.lz() / sol.first()?.len() as f64;
        let rows = sol.iter().enumerate().flat_map(|(f, phi)| {
            phi.iter().enumerate().map(move |(i, &p)| crate::table::ProfileRow {
                frame: f as u32,
                z: (i as f64 + 0.5) * cell,
                phi: Some(p),
                nu_small: None,
                nu_large: None,
            })
        });
        Some(crate::table::Profiles::new(rows.collect()))
    }

    /// The truth as the images see it: coordinates of the field of view, centres inside it only.
    pub fn truth_in_view(&self) -> Positions {
        let (o, sub) = self.view;
        let ext = sub.xyz();
        let rows = self.truth().rows.into_iter().filter_map(|mut p| {
            p.x -= o[0];
            p.y -= o[1];
            let inside = (0..3).all(|c| (0.0..=ext[c]).contains(&p.xyz()[c]));
            inside.then_some(p)
        });
        Positions::new(rows.collect())
    }

    /// Voxel grid of the field of view.
    pub fn grid(&self, scene: &SceneSettings) -> Grid {
        scene_grid(self.view.1, scene.voxel)
    }

    /// Render cycle `frame` in the field of view (noise seeded by the scene seed and the cycle).
    pub fn render_cycle(
        &self,
        frame: usize,
        scene: &SceneSettings,
        bar: &ProgressBar,
    ) -> Result<Volume, SynthError> {
        let o = self.view.0;
        let shifted: Vec<Sphere> = self.cycles[frame]
            .iter()
            .map(|s| {
                let s = self.recorded(frame, s);
                Sphere { center: [s.center[0] - o[0], s.center[1] - o[1], s.center[2]], ..s }
            })
            .collect();
        let seed = scene.seed.wrapping_add(0x9E37_79B9_7F4A_7C15u64.wrapping_mul(frame as u64 + 1));
        render(&shifted, &self.grid(scene), &scene.effects, seed, bar)
    }
}

/// Read the `[series]` table of a `series.toml` back.
pub fn parse_series_toml(text: &str) -> Result<SeriesSettings, SynthError> {
    let mut table: toml::Table = toml::from_str(text)?;
    let series = table
        .remove("series")
        .ok_or_else(|| SynthError::SceneFile("series file has no [series] table".into()))?;
    Ok(series.try_into()?)
}

/// Detections with a share `rate` of rows dropped at random (reproducible from `seed`): detection
/// misses, for the linker to bridge with its memory.
pub fn drop_detections(positions: &Positions, rate: f64, seed: u64) -> Result<Positions, SynthError> {
    if !(0.0..=1.0).contains(&rate) {
        return Err(SynthError::Invalid {
            name: "miss rate",
            value: rate.to_string(),
            why: "must lie in [0, 1]".into(),
        });
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let rows = positions.rows.iter().filter(|_| rng.random::<f64>() >= rate).cloned().collect();
    Ok(Positions::new(rows))
}

/// Pack the scene, then move it through `series.cycles − 1` cycles of kinematics. `bar` advances
/// once per cycle.
pub fn make_series(
    scene: &SceneSettings,
    series: &SeriesSettings,
    bar: &ProgressBar,
) -> Result<Experiment, SynthError> {
    scene.validate()?;
    series.validate(scene)?;
    let packing = pack(&scene.packing, scene.seed)?;
    let bx = scene.packing.box_mm;
    let flux = series.flux_function()?;
    let amplitude = series.amplitude(bx);
    let mut warnings = Vec::new();
    let driven = match series.drive {
        Drive::Continuum => {
            continuum_cycles(scene, series, packing.spheres, &flux, amplitude, &mut warnings, bar)?
        }
        Drive::Local => local_cycles(scene, series, packing.spheres, &flux, amplitude, bar)?,
    };
    Ok(Experiment {
        cycles: driven.cycles,
        shear: series.shear,
        box_mm: bx,
        view: series.view(bx)?,
        amplitude,
        pack: packing.report,
        relax: driven.relax,
        continuum: driven.continuum,
        relax_mixing: driven.relax_mixing,
        wall_layer: wall_layer(scene),
        warnings,
    })
}

/// What a drive made: the spheres per cycle, each cycle's relaxation, and under
/// [`Drive::Continuum`] the solution and the relaxation's mixing ([`Experiment::relax_mixing`]).
struct Driven {
    cycles: Vec<Vec<Sphere>>,
    relax: Vec<RelaxStats>,
    continuum: Option<Vec<Vec<f64>>>,
    relax_mixing: Option<RelaxShare>,
}

/// [`Drive::Local`]: drift from the local φ of the current positions, one step per cycle.
fn local_cycles(
    scene: &SceneSettings,
    series: &SeriesSettings,
    start: Vec<Sphere>,
    flux: &Flux,
    amplitude: f64,
    bar: &ProgressBar,
) -> Result<Driven, SynthError> {
    let bx = scene.packing.box_mm;
    let profile_settings =
        ProfileSettings::new(bx, 0.25 * series.phi_width, Kernel::Gaussian { width: series.phi_width })
            .map_err(|source| SynthError::Profile { name: "phi_width", value: series.phi_width, source })?;
    let opts =
        RelaxOptions::isotropic(scene.packing.overlap_tol * scene.packing.d_small, series.relax_sweeps);
    let step = SeriesSpec {
        box_mm: bx.xyz(),
        frames: 2,
        rms_step: series.rms_step,
        tail_fraction: series.tail_fraction,
        tail_scale: series.tail_scale,
        ..SeriesSpec::default()
    };
    bar.set_length(u64::from(series.cycles));
    bar.inc(1);
    let mut cycles = vec![start];
    let mut relax_stats = Vec::new();
    for c in 1..series.cycles {
        let mut spheres = cycles[cycles.len() - 1].clone();
        let particles: Vec<Particle> = spheres.iter().map(|s| s.particle(c - 1)).collect();
        let profile = frame_profile(c - 1, &particles, &profile_settings);
        // Random step from the position-level generator: its frame 1.
        let spec = SeriesSpec { seed: scene.seed ^ (0xA5A5_0000_0000 + u64::from(c)), ..step.clone() };
        let moved = evolve(&particles, &spec).map_err(|source| SynthError::Step { source })?;
        // Drift from the local φ of the positions before the step; no solids there: no drift.
        let mut dz: Vec<f64> = spheres
            .iter()
            .map(|s| {
                profile.phi_at(s.center[2]).map_or(0.0, |phi| {
                    let phi = phi.clamp(0.0, 1.0);
                    amplitude * flux.dz(s.species, series.sr, phi)
                })
            })
            .collect();
        // The relaxation keeps the radius-weighted mean of each overlapping pair, not the volume
        // weighted one the kinematics conserve: shift the frame so Σ r Δz = 0, or the bed would be
        // pushed into the floor (relative motion of the sizes unchanged).
        let r_sum: f64 = spheres.iter().map(|s| s.radius).sum();
        let shift = spheres.iter().zip(&dz).map(|(s, d)| s.radius * d).sum::<f64>() / r_sum.max(1e-300);
        dz.iter_mut().for_each(|d| *d -= shift);
        for p in moved.truth.frame(1) {
            let Some(k) = p.particle.map(|k| k as usize).filter(|&k| k < spheres.len()) else { continue };
            spheres[k].center = [p.x, p.y, p.z + dz[k]];
        }
        relax_stats.push(relax(&mut spheres, bx, &opts));
        cycles.push(spheres);
        bar.inc(1);
    }
    Ok(Driven { cycles, relax: relax_stats, continuum: None, relax_mixing: None })
}

/// [`Drive::Continuum`]: drift from the continuum solution, advanced in the solver's time steps.
fn continuum_cycles(
    scene: &SceneSettings,
    series: &SeriesSettings,
    start: Vec<Sphere>,
    flux: &Flux,
    amplitude: f64,
    warnings: &mut Vec<String>,
    bar: &ProgressBar,
) -> Result<Driven, SynthError> {
    let bx = scene.packing.box_mm;
    let h = bx.lz();
    let layer = wall_layer(scene);
    // Cells a quarter of a small diameter high resolve the packing's initial interface; refined
    // (by a whole factor, so bins of whole base cells stay whole) until two cells span the steady
    // interface D/(S_r A) the diffusion sets, which at S_r/D_r ≥ 50 is thinner than a base cell.
    let cells = continuum_cells(scene, series, amplitude);
    let mean_phi = scene.packing.phi.unwrap_or(0.5);
    let opts = RelaxOptions {
        vertical: CONTINUUM_VERTICAL_PUSH,
        ..RelaxOptions::isotropic(scene.packing.overlap_tol * scene.packing.d_small, series.relax_sweeps)
    };
    // The packing's centres are uniform on [r, h − r] and the continuum's density on [0, h]: read
    // each centre's continuum height from the whole range (uniform stays uniform) and place it by
    // the wall map, so the bulk holds the continuum's density of each size and the wall layers its
    // strips. Left at their packed heights, the wall layers held too few spheres for their
    // continuum content and S_r came out 1–2.5 % high (2 seeds, S_r/D_r = 10).
    let mut start = start;
    for s in start.iter_mut() {
        let whole = WallMap::new(h, s.radius, 0.5 * h);
        s.center[2] = WallMap::new(h, s.radius, layer).to_z(whole.to_zeta(s.center[2]));
    }
    let placed = relax(&mut start, bx, &opts);
    if !placed.converged {
        warnings.push(format!(
            "the start could not be placed on the continuum's heights without overlaps (worst {:.3} mm): \
             loosen the packing (--fraction)",
            placed.worst_overlap
        ));
    }
    if 2.0 * layer > h {
        let speed = |d: f64| 100.0 * (h - d) / h;
        warnings.push(format!(
            "the box ({h} mm high) is lower than its two wall layers (2 × 1.5 d_l = {:.1} mm): the spheres' \
             heights are squeezed over the whole box, so each size moves at (h − d)/h of the continuum's speed \
             (small {:.0} %, large {:.0} %) and the φ(z, t) of its centres is not the continuum's",
            2.0 * layer,
            speed(scene.packing.d_small),
            speed(scene.packing.d_large)
        ));
    }
    if let Some(w) = thin_interface_warning(scene, series, amplitude) {
        warnings.push(w);
    }
    let initial = centre_share(&start, h, cells, START_SPREAD_DS * scene.packing.d_small, mean_phi, layer);
    let (f, scale) = (series.tail_fraction, series.tail_scale);
    let d = continuum_diffusivity(series);
    // Without a drift (S_r = 0 or θ_max = 0) the solver still needs a height scale; φ then only
    // diffuses, which the particles do by themselves.
    let a = if amplitude > 0.0 { amplitude } else { h };
    let sr = if amplitude > 0.0 { series.sr } else { 0.0 };
    let mut p = SolveParams::new(*flux, sr, d / (a * a), h / a, mean_phi, series.cycles);
    p.cells = initial.len();
    p.initial = Initial::Profile(initial);
    // At least 20 substeps per cycle, so the drift follows φ through the cycle (fits of the
    // spheres' profiles showed no trend beyond their seed-to-seed scatter between 1/200 and 1/5 of
    // a cycle).
    p.max_dt = Some(0.05);
    let settings = p.validate().map_err(|source| SynthError::Solver { source })?;
    let mut stepper = Stepper::new(&settings);
    let dt = stepper.dt();
    let substeps = (1.0 / dt).round() as usize;
    // Each cycle keeps the continuum at every substep (`snaps`); the checks in `validate` keep
    // this small for any series a packing can follow, this catches what they do not foresee.
    if substeps.saturating_mul(cells) > MAX_SUBSTEP_CELLS {
        return Err(SynthError::Invalid {
            name: "S_r, rms_step",
            value: String::new(),
            why: format!(
                "the continuum drive needs {substeps} substeps per cycle (time step {dt:.2e} cycle) of {cells} \
                 cells: the drift or the steps are too fast for the spheres to follow; lower S_r (--sr, [demo] sr) or \
                 the RMS step (--rms-step, [demo] rms_step)"
            ),
        });
    }
    let step_sigma = (2.0 * series.rms_step.powi(2) / 6.0 * dt).sqrt();
    let cell_h = h / cells as f64;
    bar.set_length(u64::from(series.cycles));
    bar.inc(1);
    let mut cycles = vec![start];
    let mut relax_stats = Vec::new();
    let mut solution = vec![stepper.phi().to_vec()];
    let mut mixing = RelaxMixing::default();
    let mut last_applied = [0.0; MIXING_BINS];
    for c in 1..series.cycles {
        let mut spheres = cycles[cycles.len() - 1].clone();
        // The continuum through this cycle at every substep boundary, then each sphere through the
        // substeps on its own random stream (deterministic for any number of threads).
        let mut snaps = Vec::with_capacity(substeps + 1);
        snaps.push(stepper.phi().to_vec());
        for _ in 0..substeps {
            stepper.step();
            snaps.push(stepper.phi().to_vec());
        }
        let drive = ContinuumDrive { flux, sr, amplitude: a, h, cell_h, dt };
        // One key per experiment and a stream per (cycle, sphere). (Until 2026-12-20 the key was
        // seed ^ (K + cycle): the experiments of seeds s and s' drew the same steps in cycles c and
        // s ^ s' ^ c, so seeds of one block of 64 summed nearly the same steps per sphere and their
        // fits erred alike: S_r +1.6 % over seeds 1–15, −0.2 % over 101–120, +3.4 % over 201–204.)
        let key = rand_chacha::ChaCha8Rng::seed_from_u64(scene.seed ^ 0x5EED_C0DE_0000).get_seed();
        let lateral = [bx.lx(), bx.ly()];
        // Lateral steps now, vertical steps drawn per substep and kept for the drift pass.
        let mut vertical: Vec<Vec<f64>> = spheres
            .par_iter_mut()
            .enumerate()
            .map(|(i, s)| {
                let mut rng = rand_chacha::ChaCha8Rng::from_seed(key);
                rng.set_stream((u64::from(c) << 32) | i as u64);
                // Heavy tails: a share of the spheres takes the whole cycle's steps wider.
                let w = if f > 0.0 && rng.random::<f64>() < f { scale } else { 1.0 };
                let sigma = w * step_sigma;
                let mut steps = Vec::with_capacity(substeps);
                for _ in 0..substeps {
                    for (axis, l) in lateral.iter().enumerate() {
                        let xi: f64 = StandardNormal.sample(&mut rng);
                        s.center[axis] = reflect(s.center[axis] + sigma * xi, s.radius, l - s.radius);
                    }
                    let xi: f64 = StandardNormal.sample(&mut rng);
                    steps.push(sigma * xi);
                }
                steps
            })
            .collect();
        let species: Vec<Species> = spheres.iter().map(|s| s.species).collect();
        centre_species_steps(&species, &mut vertical, substeps);
        // The relaxation mixes the sizes too (a share of the steps' own diffusivity, measured over
        // the cycles so far): the vertical steps are narrowed so that steps and relaxation together
        // spread φ at the continuum's D.
        let profile = ShareProfile { bins: mixing.applied_bins() };
        last_applied = profile.bins;
        spheres.par_iter_mut().zip(vertical.par_iter()).for_each(|(s, steps)| {
            let map = WallMap::new(h, s.radius, layer);
            let mut zeta = map.to_zeta(s.center[2]);
            for (k, &noise) in steps.iter().enumerate() {
                // Steps of D/(1 + share(φ)) at the sphere's φ, with no drift for their varying
                // width. Were the relaxation's pushes a jitter whose strength varies with φ, two
                // jitters whose strengths sum to D everywhere would spread φ as one of D does; that is
                // a model, and the measurement is what keeps it: with the Itô drift that makes the
                // steps alone Fickian, S_r came out +1.56 % on 12 seeds, without it +0.35 %.
                let share = profile.at(phi_at(&snaps[k], cell_h, zeta));
                zeta = drive.step(&snaps[k], &snaps[k + 1], s.species, zeta, noise / (1.0 + share).sqrt());
            }
            s.center[2] = map.to_z(zeta);
        });
        solution.push(stepper.phi().to_vec());
        let before: Vec<f64> =
            spheres.iter().map(|s| WallMap::new(h, s.radius, layer).to_zeta(s.center[2])).collect();
        relax_stats.push(relax_keeping_drift(&mut spheres, bx, &opts));
        mixing.add(&before, &spheres, h, layer, stepper.phi(), |p| d / (1.0 + profile.at(p)));
        cycles.push(spheres);
        bar.inc(1);
    }
    if let Some((share, range)) = mixing.beyond_limit() {
        warnings.push(format!(
            "the overlap relaxation {} the sizes{range} by {:.0} % of the random steps' diffusivity, beyond the \
             {:.0} % the steps can make up for: φ(z, t) spreads {} than at the continuum's D_r, so a \
             fitted D_r is not the imposed one; loosen the packing (--fraction, [demo] fraction) or lengthen the RMS \
             step against the drift (--rms-step, [demo] rms_step): the pushes that undo the drift's overlaps \
             mix too",
            if share > 0.0 { "mixes" } else { "unmixes" },
            100.0 * share.abs(),
            100.0 * MAX_RELAX_MIXING,
            if share > 0.0 { "faster" } else { "slower" },
        ));
    }
    let (share, sigma) = mixing.estimate();
    let relax_mixing = mixing.measured().then_some(RelaxShare { share, sigma, by_phi: last_applied });
    Ok(Driven { cycles, relax: relax_stats, continuum: Some(solution), relax_mixing })
}

/// The share made up for as a function of φ: piecewise linear between the bins' centres, flat
/// beyond the outer ones.
struct ShareProfile {
    bins: [f64; MIXING_BINS],
}

impl ShareProfile {
    fn at(&self, phi: f64) -> f64 {
        if !phi.is_finite() {
            return 0.0;
        }
        at_fraction(&self.bins, phi * MIXING_BINS as f64 - 0.5)
    }
}

/// [`RelaxMixing`]'s outcome over a series: the relaxations' vertical mixing of the sizes as a share
/// of the random steps' diffusivity, over all φ, its standard error over the cycles (infinite when
/// only one cycle had a gradient), and the shares made up for in the last cycle in each of the
/// [`MIXING_BINS`] equal bins of φ (each bin's estimate over the cycles before it, shrunk by its
/// noise). Absent when no cycle had a gradient to measure against.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RelaxShare {
    pub share: f64,
    #[serde(skip_serializing_if = "not_finite")]
    pub sigma: f64,
    pub by_phi: [f64; MIXING_BINS],
}

fn not_finite(v: &f64) -> bool {
    !v.is_finite()
}

/// Largest share of the random steps' diffusivity the relaxation's own mixing may take up (or add,
/// when it unmixes) before the series says that it cannot follow its continuum's D.
const MAX_RELAX_MIXING: f64 = 0.5;

/// The vertical mixing of the overlap relaxations against the random steps' diffusivity, pooled
/// over cycles. Each cycle's relaxation carries volume of each size through the continuum's cell
/// boundaries of the bulk (outside the wall layers): J_k, the small spheres' volume carried up
/// through boundary k less the large spheres'. Where it spreads φ as diffusion does, −J_k =
/// D_relax ∂(c_s − c_l)/∂ζ = 2 S ν̄ D_relax g_k, with g_k = ∂φ/∂ζ of the continuum and S ν̄ the
/// bulk's solid volume per mm of height; pooled as a ratio of sums over boundaries and cycles,
/// Σ −J_k g_k / Σ 2 S ν̄ g_k² D_steps (a least-squares fit weighted by 1/D_steps), over all boundaries
/// and by the continuum's φ there. Its standard error treats the cycles as independent.
/// Measured (40 mm box, 3,900 spheres 2/4 mm, solid fraction 0.45, S_r/D_r = 10, 12 seeds): the
/// relaxation added 5–9 % of the steps' D, and D_r fitted at truth level came out +5.7 % high for
/// it (+1.0 % at solid fraction 0.30; +10.7 % with the pushes' vertical weight raised from 0.1 to
/// 0.5); by φ (4 seeds) 17–30 % where φ < 0.2 (a few small spheres among large ones, which every
/// push moves twice as far), 6–12 % at 0.2–0.4, 4–9 % at 0.4–0.6, 2–5 % above.
#[derive(Default)]
struct RelaxMixing {
    /// Per cycle and bin of the continuum's φ at the boundary ([`MIXING_BINS`]):
    /// (Σ_k −J_k g_k, Σ_k 2 S ν̄ g_k² D_steps); a cycle's totals over all φ are their sums.
    binned: Vec<[(f64, f64); MIXING_BINS]>,
}

/// Bins of φ (equal, over [0, 1]) over which the relaxation's mixing is measured and made up for.
pub const MIXING_BINS: usize = 5;

/// Pooled share and its standard error over cycles of (num, den).
fn pooled(cycles: impl Iterator<Item = (f64, f64)> + Clone) -> (f64, f64) {
    let den: f64 = cycles.clone().map(|c| c.1).sum();
    let n = cycles.clone().filter(|c| c.1 > 0.0).count();
    if den <= 0.0 {
        return (0.0, f64::INFINITY);
    }
    let share = cycles.clone().map(|c| c.0).sum::<f64>() / den;
    if n < 2 {
        return (share, f64::INFINITY);
    }
    let spread: f64 = cycles.map(|c| (c.0 - share * c.1).powi(2)).sum();
    (share, (spread * n as f64 / (n - 1) as f64).sqrt() / den)
}

/// A share shrunk by its own noise, share · max(0, 1 − (se/share)²) (a positive-part shrinkage
/// towards no correction), held within ±[`MAX_RELAX_MIXING`].
fn shrunk((share, se): (f64, f64)) -> f64 {
    if share == 0.0 || !se.is_finite() {
        return 0.0;
    }
    (share * (1.0 - (se / share).powi(2)).max(0.0)).clamp(-MAX_RELAX_MIXING, MAX_RELAX_MIXING)
}

impl RelaxMixing {
    /// One cycle: the spheres' continuum heights `before` the relaxation and the spheres after it,
    /// the continuum `phi` (cells over [0, h]), the steps' diffusivity `d_steps` (mm² per cycle).
    fn add(
        &mut self,
        before: &[f64],
        spheres: &[Sphere],
        h: f64,
        layer: f64,
        phi: &[f64],
        d_steps: impl Fn(f64) -> f64,
    ) {
        let cells = phi.len();
        let dz = h / cells as f64;
        let first = ((layer / dz).ceil() as usize).max(1);
        let last = (((h - layer) / dz).floor() as usize).min(cells.saturating_sub(1));
        if first > last || h <= 2.0 * layer {
            return;
        }
        let mut carried = vec![0.0f64; cells];
        let mut bulk_volume = 0.0;
        for (s, &z0) in spheres.iter().zip(before) {
            let z1 = WallMap::new(h, s.radius, layer).to_zeta(s.center[2]);
            let v = crate::geometry::sphere_volume(s.radius);
            if (layer..=h - layer).contains(&z1) {
                bulk_volume += v;
            }
            let signed = if s.species == Species::Small { v } else { -v };
            let (lo, hi, up) = if z1 > z0 { (z0, z1, signed) } else { (z1, z0, -signed) };
            // The boundaries k·dz in (lo, hi].
            let k0 = ((lo / dz).floor() as usize + 1).max(first);
            let k1 = ((hi / dz).floor() as usize).min(last);
            for c in carried.iter_mut().take(k1 + 1).skip(k0) {
                *c += up;
            }
        }
        let per_mm = bulk_volume / (h - 2.0 * layer);
        let mut bins = [(0.0, 0.0); MIXING_BINS];
        for k in first..=last {
            let g = (phi[k] - phi[k - 1]) / dz;
            let phi_here = 0.5 * (phi[k] + phi[k - 1]);
            let b = ((phi_here * MIXING_BINS as f64) as usize).min(MIXING_BINS - 1);
            bins[b].0 -= carried[k] * g;
            bins[b].1 += 2.0 * per_mm * g * g * d_steps(phi_here);
        }
        self.binned.push(bins);
    }

    /// Each cycle's totals over all φ.
    fn totals(&self) -> impl Iterator<Item = (f64, f64)> + Clone + '_ {
        self.binned.iter().map(|c| c.iter().fold((0.0, 0.0), |t, b| (t.0 + b.0, t.1 + b.1)))
    }

    /// The shares made up for per bin of φ: each bin's estimate shrunk by its own noise ([`shrunk`]),
    /// so a few cycles of few spheres (an estimate mostly noise) leave the steps as they are.
    fn applied_bins(&self) -> [f64; MIXING_BINS] {
        std::array::from_fn(|b| shrunk(pooled(self.binned.iter().map(|c| c[b]))))
    }

    /// D_relax over the steps' D, pooled over the cycles (0 before a gradient was seen), and its
    /// standard error from the cycles' scatter about it (infinite before two cycles with one).
    fn estimate(&self) -> (f64, f64) {
        pooled(self.totals())
    }

    /// Whether any cycle had a gradient to measure the mixing against.
    fn measured(&self) -> bool {
        self.totals().any(|c| c.1 > 0.0)
    }

    /// The share, over all φ or in a bin of φ (the worst), that lies beyond ±[`MAX_RELAX_MIXING`]
    /// by more than two standard errors, with the bin's range for the message ("" for all φ): there
    /// the steps' narrowing is held at the limit and the series does not follow its continuum's D.
    fn beyond_limit(&self) -> Option<(f64, String)> {
        let over = |(share, se): (f64, f64)| share.abs() - 2.0 * se - MAX_RELAX_MIXING;
        let all = self.estimate();
        let mut worst = (over(all) > 0.0).then(|| (over(all), all.0, String::new()));
        for b in 0..MIXING_BINS {
            let e = pooled(self.binned.iter().map(|c| c[b]));
            if over(e) > 0.0 && worst.as_ref().is_none_or(|w| over(e) > w.0) {
                let w = 1.0 / MIXING_BINS as f64;
                worst = Some((
                    over(e),
                    e.0,
                    format!(" where φ is {:.1}–{:.1}", b as f64 * w, (b + 1) as f64 * w),
                ));
            }
        }
        worst.map(|(_, share, range)| (share, range))
    }
}

/// Relax overlaps without letting the relaxation carry either species up or down on average.
/// Each push moves the smaller sphere of a pair further than the larger (radius weights), so in a
/// mixed layer the pushes undo part of the relative drift: the demo's spheres lagged their own
/// continuum solution by 1.7 mm after 20 cycles (small spheres' centre of mass) and gave S_r −20 %
/// when their centre share was fitted. Here the relaxation's mean vertical displacement per species
/// in bands of `RELAX_BAND` mm is taken out again and the overlaps relaxed once more, for
/// `RELAX_ROUNDS` rounds; what the pushes leave is local noise around the drift (lag 0.25 mm,
/// S_r +0.9 % ± 0.6 % on the same series).
fn relax_keeping_drift(spheres: &mut [Sphere], bx: BoxMm, opts: &RelaxOptions) -> RelaxStats {
    let h = bx.lz();
    let bands = ((h / RELAX_BAND).ceil() as usize).max(1);
    let band_of = |z: f64| ((z.max(0.0) / RELAX_BAND) as usize).min(bands - 1);
    let start: Vec<f64> = spheres.iter().map(|s| s.center[2]).collect();
    // Each sphere's (band, species) group, by its height before the relaxation.
    let group: Vec<usize> =
        spheres.iter().zip(&start).map(|(s, &z0)| 2 * band_of(z0) + s.species.index()).collect();
    let mut count = vec![0usize; 2 * bands];
    group.iter().for_each(|&g| count[g] += 1);
    let mut stats = relax(spheres, bx, opts);
    for _ in 0..RELAX_ROUNDS {
        let mut sum = vec![0.0f64; 2 * bands];
        for ((s, &z0), &g) in spheres.iter().zip(&start).zip(&group) {
            sum[g] += s.center[2] - z0;
        }
        for (s, &g) in spheres.iter_mut().zip(&group) {
            s.center[2] -= sum[g] / count[g] as f64;
        }
        stats = relax(spheres, bx, opts);
    }
    stats
}

/// Between a sphere's continuum height ζ ∈ [0, h] and its centre height z ∈ [r, h − r]: the
/// identity in the bulk, and each wall layer of `w` (the same for both sizes) squeezed affinely onto
/// [r, w] (at the top [h − w, h − r]). A centre cannot come within r of the floor or the top, so the
/// continuum's content of those strips must go somewhere; it goes into the wall layers, which a fit
/// leaves out (`fit.wall_margin`, 1.5 d_l by default, is the layer's width), so outside them the
/// spheres sit at the continuum's heights and move at its speeds. The map that was here before
/// squeezed the whole height affinely per size (z = r + ζ(h − 2r)/h): each size's speeds became
/// (h − 2r)/h of the continuum's and its bulk density h/(h − 2r) of it, so the bulk φ(z, t) was
/// not the continuum's (small spheres' bulk volume 2–4 % short; truth-level S_r +3 % at
/// S_r/D_r = 10, −11 % on the demo). With w = h/2 (boxes lower than two layers) this map is that
/// one again, and [`Experiment::warnings`] says so.
struct WallMap {
    h: f64,
    r: f64,
    w: f64,
}

impl WallMap {
    fn new(h: f64, r: f64, layer: f64) -> Self {
        Self { h, r, w: layer.min(0.5 * h).max(r + 1e-9) }
    }

    /// (w − r)/w: the layer's centre range over its continuum range.
    fn squeeze(&self) -> f64 {
        ((self.w - self.r) / self.w).max(0.0)
    }

    fn to_z(&self, zeta: f64) -> f64 {
        let (h, r, w) = (self.h, self.r, self.w);
        if zeta < w {
            r + zeta * self.squeeze()
        } else if zeta > h - w {
            h - r - (h - zeta) * self.squeeze()
        } else {
            zeta
        }
    }

    fn to_zeta(&self, z: f64) -> f64 {
        let (h, r, w) = (self.h, self.r, self.w);
        let k = self.squeeze();
        if k == 0.0 {
            return 0.5 * h;
        }
        let zeta = if z < w {
            (z - r) / k
        } else if z > h - w {
            h - (h - r - z) / k
        } else {
            z
        };
        zeta.clamp(0.0, h)
    }
}

/// The wall layer of [`WallMap`] for a scene: the fit's default wall margin, 1.5 d_l.
fn wall_layer(scene: &SceneSettings) -> f64 {
    crate::theory::fit::WALL_MARGIN_DIAMETERS * scene.packing.d_large
}

/// Cells of the continuum under [`Drive::Continuum`] over the box height: ¼ d_s each, refined by a
/// whole factor until two cells span the interface D/(S_r A_κ A) the diffusion holds against the
/// drift (mm; at S_r/D_r = 100 and A = 23 mm it is 0.23 mm, under a base cell of 0.5 mm, where the
/// solver's own numerical diffusion set the front the spheres were driven by), at most 4000.
fn continuum_cells(scene: &SceneSettings, series: &SeriesSettings, amplitude: f64) -> usize {
    let h = scene.packing.box_mm.lz();
    let base = ((h / (0.25 * scene.packing.d_small)).ceil() as usize).clamp(50, 4000);
    let a_kappa = series.flux_function().map_or(1.0, |f| f.max_speed());
    let speed = series.sr * a_kappa * amplitude;
    let d = continuum_diffusivity(series);
    let refine = if speed > 0.0 && d > 0.0 {
        let interface = d / speed;
        ((h / base as f64) / (0.5 * interface)).ceil().max(1.0) as usize
    } else {
        1
    };
    let most = (4000 / base).max(1);
    base * refine.min(most)
}

/// The interface the diffusion holds against the drift, ℓ = D/(S_r A_κ A), thinner than a small
/// sphere (S_r A_κ/D_r > A/d_s): the centres follow their drift, but the spheres' volume profiles
/// are smeared by their own size, so D_r cannot be read from them and S_r fitted from them departs
/// (truth level, S_r/D_r = 100, A/d_s = 11.5: slab profiles −3.5, −3.5, −6.5, −9.0 % on 4 seeds,
/// σ ≈ 3 %; before the sharper start of 2026-12-20 +8 to +9 %). Said with the series.
fn thin_interface_warning(scene: &SceneSettings, series: &SeriesSettings, amplitude: f64) -> Option<String> {
    let a_kappa = series.flux_function().map_or(1.0, |f| f.max_speed());
    let speed = series.sr * a_kappa * amplitude;
    let d = continuum_diffusivity(series);
    let ds = scene.packing.d_small;
    if !(speed > 0.0 && d > 0.0) || d / speed >= ds {
        return None;
    }
    let ell = d / speed;
    Some(format!(
        "the interface the diffusion holds against the drift, D/(S_r A_κ A) = {ell:.3} mm, is thinner than a small \
         sphere (d_s = {ds} mm; S_r A_κ/D_r = {:.0} above A/d_s = {:.1}): the spheres' centres follow the drift, but \
         their volume profiles φ(z, t) are smeared by their own size, D_r cannot be recovered from them and S_r \
         fitted from them departs by several % (S_r/D_r = 100: −4 to −9 % at truth level); for a measurable D_r \
         raise the RMS step (--rms-step, [demo] rms_step) or lower S_r (--sr, [demo] sr)",
        series.sr * a_kappa * amplitude * amplitude / d,
        amplitude / ds
    ))
}

/// Diffusivity (mm² per cycle, per axis) of the series' random steps, heavy tails included:
/// D = rms²/6 · ((1 − f) + f·s²).
pub fn continuum_diffusivity(series: &SeriesSettings) -> f64 {
    let f = series.tail_fraction;
    series.rms_step.powi(2) / 6.0 * ((1.0 - f) + f * series.tail_scale.powi(2))
}

/// The small spheres' share of the volume of the centres in each of `cells` equal cells of
/// continuum height ζ over [0, h], each sphere spread by a Gaussian of width `sigma` (truncated at
/// the walls). It starts the continuum where the spheres are, not where their volume reaches: a
/// volume profile is smeared by a radius at a layered interface and biased towards the small near
/// the walls, which the spheres would then not follow. Cells without centres take the nearest
/// defined value (`fallback` when none is).
fn centre_share(spheres: &[Sphere], h: f64, cells: usize, sigma: f64, fallback: f64, layer: f64) -> Vec<f64> {
    let dz = h / cells as f64;
    let mut nu = [vec![0.0; cells], vec![0.0; cells]];
    for s in spheres {
        let zeta = WallMap::new(h, s.radius, layer).to_zeta(s.center[2]);
        let lo = (((zeta - 3.0 * sigma) / dz).floor().max(0.0)) as usize;
        let hi = ((((zeta + 3.0 * sigma) / dz).ceil()) as usize).min(cells);
        let w: Vec<f64> =
            (lo..hi).map(|i| (-0.5 * (((i as f64 + 0.5) * dz - zeta) / sigma).powi(2)).exp()).collect();
        let total: f64 = w.iter().sum();
        if total <= 0.0 {
            continue;
        }
        let v = s.radius.powi(3);
        for (i, wi) in (lo..hi).zip(w) {
            nu[s.species.index()][i] += v * wi / total;
        }
    }
    let phi: Vec<Option<f64>> = (0..cells)
        .map(|i| {
            let t = nu[0][i] + nu[1][i];
            (t > 0.0).then(|| nu[0][i] / t)
        })
        .collect();
    fill_gaps(&phi, fallback)
}

/// φ per bin, bins without solids taking the nearest defined value (`fallback` when none is).
fn fill_gaps(phi: &[Option<f64>], fallback: f64) -> Vec<f64> {
    let n = phi.len();
    let defined: Vec<(usize, f64)> = (0..n).filter_map(|k| phi[k].map(|v| (k, v))).collect();
    (0..n)
        .map(|k| {
            defined.iter().min_by_key(|(j, _)| j.abs_diff(k)).map_or(fallback, |&(_, v)| v.clamp(0.0, 1.0))
        })
        .collect()
}

/// `series.toml`: the scene, the series settings, the derived quantities and the packing report.
pub fn series_toml(
    scene: &SceneSettings,
    series: &SeriesSettings,
    exp: &Experiment,
) -> Result<String, SynthError> {
    #[derive(Serialize)]
    struct Derived {
        /// A = LZ tan θ_max, mm.
        amplitude_mm: f64,
        /// D = rms²/6 · ((1 − f) + f·s²) with tails, mm² per cycle.
        diffusivity_mm2_per_cycle: f64,
        /// D_r = D / A², per cycle.
        d_r: f64,
        /// A_κ of the flux (1 for the quadratic).
        a_kappa: f64,
        /// Field of view: corner in the box and extent, mm (truth.csv is in its coordinates).
        view_origin_mm: [f64; 3],
        view_extent_mm: [f64; 3],
        /// Worst overlap after each cycle's relaxation, largest over the series, mm.
        worst_relaxed_overlap_mm: f64,
        relax_unconverged_cycles: usize,
        /// The relaxations' vertical mixing over the random steps' diffusivity, made up for by
        /// narrower vertical steps ([`Experiment::relax_mixing`]); absent under the local drive and
        /// when no cycle had a gradient.
        #[serde(skip_serializing_if = "Option::is_none")]
        relax_mixing: Option<RelaxShare>,
    }
    #[derive(Serialize)]
    struct File<'a> {
        scene: &'a SceneSettings,
        series: &'a SeriesSettings,
        derived: Derived,
        report: &'a super::PackReport,
    }
    let flux = series.flux_function()?;
    let d = continuum_diffusivity(series);
    let derived = Derived {
        amplitude_mm: exp.amplitude,
        diffusivity_mm2_per_cycle: d,
        d_r: if exp.amplitude > 0.0 { d / exp.amplitude.powi(2) } else { 0.0 },
        a_kappa: flux.amplitude_constant(),
        view_origin_mm: exp.view.0,
        view_extent_mm: exp.view.1.xyz(),
        worst_relaxed_overlap_mm: exp.relax.iter().map(|r| r.worst_overlap).fold(0.0, f64::max),
        relax_unconverged_cycles: exp.relax.iter().filter(|r| !r.converged).count(),
        relax_mixing: exp.relax_mixing,
    };
    let file = File { scene, series, derived, report: &exp.pack };
    let text =
        toml::to_string(&file).map_err(|source| SynthError::WriteToml { what: "series settings", source })?;
    Ok(format!("# rims synthetic series: `rims render OUT --cycles N` with these parameters\n{text}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::VoxelSize;
    use crate::synth::{Effects, PackSettings};

    /// Spheres whose sizes follow a tanh interface φ(ζ) (6 mm wide) at uniform solid density, each
    /// jittered up or down by `delta` mm: a diffusion of δ²/2 mm² per cycle, which [`RelaxMixing`]
    /// must read off the volume it carries through the cell boundaries against φ's gradient.
    fn jittered(delta: f64, smalls_on_top: bool) -> f64 {
        let (h, layer, cells) = (40.0, 0.5, 400);
        let interface = |z: f64| {
            let t = 0.4 * ((z - 20.0) / 6.0).tanh();
            0.5 + if smalls_on_top { t } else { -t }
        };
        let phi: Vec<f64> = (0..cells).map(|i| interface((i as f64 + 0.5) * h / cells as f64)).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut spheres = Vec::new();
        // Small spheres at density ∝ φ, large (8× the volume) at an eighth of the density ∝ 1 − φ.
        for (species, radius, trials) in [(Species::Small, 0.01, 400_000), (Species::Large, 0.02, 50_000)] {
            for _ in 0..trials {
                let z = 0.5 + 39.0 * rng.random::<f64>();
                let share = if species == Species::Small { interface(z) } else { 1.0 - interface(z) };
                if rng.random::<f64>() < share {
                    spheres.push(Sphere { center: [0.0, 0.0, z], radius, species });
                }
            }
        }
        let before: Vec<f64> = spheres.iter().map(|s| s.center[2]).collect();
        for s in spheres.iter_mut() {
            s.center[2] += if rng.random::<bool>() { delta } else { -delta };
        }
        let mut m = RelaxMixing::default();
        m.add(&before, &spheres, h, layer, &phi, |_| 2.0);
        m.estimate().0
    }

    #[test]
    fn relaxation_mixing_counts_the_boundaries_crossed() {
        // Cells of 0.1 mm over 40 mm, φ stepping from 0 to 1 at the boundary 10.1 mm (g = 10 per mm):
        // one small sphere carried from 10.05 to 10.15 mm crosses it, its volume v all of the bulk's
        // (S ν̄ = v/39 mm): share = −v g / (2 (v/39) g² D) = −39/20 at D = 1.
        let phi: Vec<f64> = (0..400).map(|i| if i >= 101 { 1.0 } else { 0.0 }).collect();
        // D_steps is read at the boundary's φ, ½ (read anywhere else, 10⁶ would shrink the share).
        let carried = |from: f64, to: f64, species: Species| {
            let mut m = RelaxMixing::default();
            let sphere = Sphere { center: [0.0, 0.0, to], radius: 0.01, species };
            m.add(&[from], &[sphere], 40.0, 0.5, &phi, |p| if (p - 0.5).abs() < 1e-12 { 1.0 } else { 1e6 });
            m
        };
        let share = |from: f64, to: f64| carried(from, to, Species::Small).estimate().0;
        assert!((share(10.05, 10.15) + 1.95).abs() < 1e-9, "{}", share(10.05, 10.15));
        assert!((share(10.15, 10.05) - 1.95).abs() < 1e-9, "{}", share(10.15, 10.05));
        // A large sphere carried up counts against the small: the opposite sign. All of it in the
        // bin of φ = ½.
        let m = carried(10.05, 10.15, Species::Large);
        assert!((m.estimate().0 - 1.95).abs() < 1e-9, "{}", m.estimate().0);
        let bin = pooled(m.binned.iter().map(|c| c[2])).0;
        assert!((bin - 1.95).abs() < 1e-9 && m.binned[0][0].1 == 0.0 && m.binned[0][4].1 == 0.0, "{bin}");
        // From just above the boundary, or below it to below it: nothing carried through it.
        assert_eq!(share(10.15, 10.25), 0.0);
        assert_eq!(share(10.0, 10.05), 0.0);
    }

    #[test]
    fn pooled_shares_shrink_by_their_noise() {
        // Two cycles of shares 0.1 and 0.3 at equal weight: 0.2, standard error 0.1.
        let (share, se) = pooled([(0.1, 1.0), (0.3, 1.0)].into_iter());
        assert!((share - 0.2).abs() < 1e-12 && (se - 0.1).abs() < 1e-12, "{share} {se}");
        assert!((shrunk((share, se)) - 0.15).abs() < 1e-12);
        // Noise as large as the share: no correction; one cycle: no standard error, none either.
        assert_eq!(shrunk((0.1, 0.1)), 0.0);
        assert_eq!(pooled([(0.1, 1.0)].into_iter()).1, f64::INFINITY);
        assert_eq!(shrunk((0.1, f64::INFINITY)), 0.0);
        // Held at the limit, either way.
        assert_eq!(shrunk((2.0, 0.01)), MAX_RELAX_MIXING);
        assert_eq!(shrunk((-2.0, 0.01)), -MAX_RELAX_MIXING);
        // The profile: the bins' values at their centres, linear between, flat beyond.
        let p = ShareProfile { bins: [0.5, 0.1, 0.0, 0.0, 0.2] };
        assert!((p.at(0.1) - 0.5).abs() < 1e-12 && (p.at(0.2) - 0.3).abs() < 1e-12);
        assert!((p.at(0.0) - 0.5).abs() < 1e-12 && (p.at(1.0) - 0.2).abs() < 1e-12);
        assert_eq!(p.at(f64::NAN), 0.0);
    }

    #[test]
    fn relaxation_mixing_reads_a_known_diffusion() {
        // Against steps of D = 2 mm² per cycle: δ = 2 mm is a share of 1, δ = 1 mm a quarter, either
        // way up (over 6 seeds of the spheres: 0.95–1.11 and 0.21–0.29).
        for top in [true, false] {
            let share = jittered(2.0, top);
            assert!((share - 1.0).abs() < 0.15, "share {share}");
            let share = jittered(1.0, top);
            assert!((share - 0.25).abs() < 0.07, "share {share}");
        }
        assert_eq!(jittered(0.0, true), 0.0);
    }

    fn scene(mixed: bool) -> SceneSettings {
        SceneSettings {
            seed: 3,
            voxel: VoxelSize::isotropic(0.25).unwrap(),
            packing: PackSettings {
                mixed,
                ..PackSettings::new(BoxMm::new(12.0, 12.0, 16.0).unwrap(), 2.0, 4.0, 0.5)
            },
            effects: Effects::clean(),
        }
    }

    #[test]
    fn kinematics_move_small_down_and_large_up_without_overlaps() {
        // Tall enough that the walls do not hold most spheres back.
        let mut sc = scene(true);
        sc.packing.box_mm = BoxMm::new(12.0, 12.0, 32.0).unwrap();
        sc.packing.fraction = 0.5;
        let series = SeriesSettings {
            sr: 0.05,
            theta_max_deg: 30.0,
            rms_step: 0.2,
            phi_width: 2.0,
            ..SeriesSettings::new(6)
        };
        let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
        assert_eq!(exp.cycles.len(), 6);
        let [small, large] = crate::score::drift::mean_drift(&exp.truth());
        assert!(small < 0.0 && large > 0.0, "small {small} mm, large {large} mm per cycle");
        let tol = sc.packing.overlap_tol * sc.packing.d_small;
        assert!(exp.relax.iter().all(|r| r.worst_overlap <= tol + 1e-9), "{:?}", exp.relax);
        for s in exp.cycles.last().unwrap() {
            for c in 0..3 {
                let l = exp.box_mm.xyz()[c];
                assert!(s.center[c] >= s.radius - 1e-9 && s.center[c] <= l - s.radius + 1e-9, "{s:?}");
            }
        }
    }

    #[test]
    fn wall_map_spans_the_centres_range_and_inverts() {
        let m = WallMap::new(40.0, 2.0, 6.0);
        assert_eq!(m.to_z(0.0), 2.0);
        assert_eq!(m.to_z(40.0), 38.0);
        // The bulk is the continuum's own heights; the wall layers are squeezed.
        for zeta in [6.0, 13.5, 20.0, 34.0] {
            assert_eq!(m.to_z(zeta), zeta);
        }
        assert!((m.to_z(3.0) - 4.0).abs() < 1e-12);
        for zeta in [0.0, 1.0, 3.9, 20.0, 37.5, 40.0] {
            assert!((m.to_zeta(m.to_z(zeta)) - zeta).abs() < 1e-12, "{zeta}");
        }
        // Layers of half the box: the affine map of the whole range onto the centres'.
        let whole = WallMap::new(40.0, 2.0, 25.0);
        for zeta in [0.0, 7.0, 20.0, 33.0, 40.0] {
            assert!((whole.to_z(zeta) - (2.0 + zeta * 36.0 / 40.0)).abs() < 1e-12, "{zeta}");
        }
        assert_eq!(reflect(-0.5, 0.0, 10.0), 0.5);
        assert_eq!(reflect(10.25, 0.0, 10.0), 9.75);
    }

    #[test]
    fn a_box_lower_than_its_wall_layers_is_reported() {
        // 10 mm high with 4 mm spheres: layers of 6 mm cannot fit, the bulk speeds are not the
        // continuum's.
        let mut sc = scene(true);
        sc.packing.box_mm = BoxMm::new(12.0, 12.0, 10.0).unwrap();
        sc.packing.fraction = 0.4;
        let series = SeriesSettings { sr: 0.05, theta_max_deg: 30.0, ..SeriesSettings::new(2) };
        let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
        assert!(
            exp.warnings.iter().any(|w| w.contains("lower than its two wall layers")),
            "{:?}",
            exp.warnings
        );
        let tall = {
            let mut t = scene(true);
            t.packing.box_mm = BoxMm::new(12.0, 12.0, 32.0).unwrap();
            t.packing.fraction = 0.45;
            t
        };
        let exp = make_series(&tall, &series, &ProgressBar::hidden()).unwrap();
        assert!(!exp.warnings.iter().any(|w| w.contains("wall layers")), "{:?}", exp.warnings);
        // RMS 0.2 mm at S_r = 0.05: an interface of 0.007 mm, far thinner than a 2 mm sphere.
        assert!(exp.warnings.iter().any(|w| w.contains("thinner than a small sphere")), "{:?}", exp.warnings);
        // RMS 4 mm: 2.9 mm, wider than one; no warning.
        let wide = SeriesSettings { rms_step: 4.0, ..series.clone() };
        let exp = make_series(&tall, &wide, &ProgressBar::hidden()).unwrap();
        assert!(exp.warnings.is_empty(), "{:?}", exp.warnings);
    }

    #[test]
    fn continuum_drive_follows_its_solution_and_local_drive_lags() {
        // A mixed bed at ±30°: the continuum drive's small spheres sink as fast as the solution
        // says (within 5 %: 13 % short before the relaxation kept the drift); the local drive (dense
        // relaxation along centre lines) realises less of its drift.
        let mut sc = scene(true);
        sc.packing.box_mm = BoxMm::new(16.0, 16.0, 32.0).unwrap();
        sc.packing.fraction = 0.45;
        let series =
            SeriesSettings { sr: 0.05, theta_max_deg: 30.0, rms_step: 0.6, ..SeriesSettings::new(8) };
        let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
        assert_eq!(exp.continuum.as_ref().expect("the continuum drive keeps its solution").len(), 8);
        let f = exp.followed().expect("a continuum series");
        let (theory, spheres) = (f.solution_mm, f.spheres_mm);
        assert!(theory < -0.5, "the solution should sink the small spheres: {theory} mm");
        assert!(
            !f.departs() && (f.ratio() - 1.0).abs() < 0.05,
            "spheres {spheres} mm vs solution {theory} mm"
        );
        let local =
            make_series(&sc, &SeriesSettings { drive: Drive::Local, ..series }, &ProgressBar::hidden())
                .unwrap();
        assert!(local.continuum.is_none());
        let small_z = |sp: &[Sphere]| {
            let v: Vec<f64> =
                sp.iter().filter(|s| s.species == Species::Small).map(|s| s.center[2]).collect();
            v.iter().sum::<f64>() / v.len() as f64
        };
        let lagged = small_z(&local.cycles[7]) - small_z(&local.cycles[0]);
        let driven = small_z(&exp.cycles[7]) - small_z(&exp.cycles[0]);
        assert!(lagged > driven, "local drive {lagged} mm vs continuum drive {driven} mm");
    }

    #[test]
    fn field_of_view_and_misses() {
        let sc = scene(false);
        let series = SeriesSettings { fov_margin: Some(2.0), ..SeriesSettings::new(2) };
        let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
        let all = exp.truth();
        let view = exp.truth_in_view();
        assert!(view.len() < all.len() && !view.is_empty());
        assert!(view.rows.iter().all(|p| p.x >= 0.0 && p.x <= 8.0 && p.y >= 0.0 && p.y <= 8.0));
        let g = exp.grid(&sc);
        assert_eq!((g.nx, g.ny, g.nz), (32, 32, 64));
        let kept = drop_detections(&all, 0.1, 1).unwrap();
        let share = 1.0 - kept.len() as f64 / all.len() as f64;
        assert!((0.05..0.15).contains(&share), "{share}");
        let err = drop_detections(&all, 1.5, 1).unwrap_err().to_string();
        assert!(err.contains("miss rate"), "{err}");
    }

    #[test]
    fn series_toml_round_trips() {
        let sc = scene(false);
        let series = SeriesSettings {
            flux: FluxKind::Cubic,
            kappa: 0.5,
            fov_margin: Some(1.0),
            ..SeriesSettings::new(2)
        };
        let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
        let text = series_toml(&sc, &series, &exp).unwrap();
        assert_eq!(parse_series_toml(&text).unwrap(), series);
        // Files written before the drive existed were made by the local drive.
        let old: String = text.lines().filter(|l| !l.starts_with("drive =")).collect::<Vec<_>>().join("\n");
        assert_eq!(parse_series_toml(&old).unwrap().drive, Drive::Local);
        let err = parse_series_toml("[scene]\nseed = 1\n").unwrap_err().to_string();
        assert!(err.contains("[series]"), "{err}");
    }

    #[test]
    fn bad_settings_name_the_parameter() {
        let sc = scene(false);
        let cases = [
            (SeriesSettings { cycles: 0, ..SeriesSettings::new(1) }, "cycles"),
            (SeriesSettings { sr: -1.0, ..SeriesSettings::new(2) }, "S_r"),
            (SeriesSettings { flux: FluxKind::Cubic, kappa: 1.0, ..SeriesSettings::new(2) }, "kappa"),
            (SeriesSettings { theta_max_deg: 90.0, ..SeriesSettings::new(2) }, "theta_max"),
            (SeriesSettings { rms_step: f64::NAN, ..SeriesSettings::new(2) }, "rms_step"),
            (SeriesSettings { fov_margin: Some(5.0), ..SeriesSettings::new(2) }, "fov_margin"),
            // Faster than any packing can follow (this once ran out of memory in the continuum).
            (SeriesSettings { sr: 1e9, ..SeriesSettings::new(2) }, "no packing can follow"),
            (SeriesSettings { rms_step: 1e6, ..SeriesSettings::new(2) }, "rms_step"),
        ];
        for (s, name) in cases {
            let e = s.validate(&sc).unwrap_err().to_string();
            assert!(e.contains(name), "{e} should name {name}");
        }
    }
}
