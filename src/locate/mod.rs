//! Sphere location: sub-voxel centres of spheres of two sizes by χ² template matching
//! (SCIENCE.md §2).
//!
//! 1. `preprocess` normalises the scan to particle ≈ 1, liquid ≈ 0.
//! 2. A block-averaged copy is matched against one template per size by FFT (`chi2`); spheres span
//!    many voxels, so the coarse grid loses nothing that refinement does not restore.
//! 3. Local minima of each χ̃² map are candidates; taken best first, a candidate is kept only if no kept
//!    sphere is closer than a fraction of the two radii, so a large sphere never hosts small ghosts and
//!    a cluster of small ones never spawns a large ghost.
//! 4. `refine` fits every centre jointly at full resolution; the residual is then searched for missed
//!    spheres and the new ones refined with the rest.
//!
//! A `Locator` holds everything that depends only on the geometry (plans, template spectra), so one
//! built for an experiment serves every cycle.

pub mod chi2;
pub mod fft;
pub mod parts;
pub mod refine;
pub mod streaks;

use crate::geometry::Grid;
use crate::linalg::quantile;
use crate::preprocess::{self, Polarity, PreprocessError, PreprocessReport, PreprocessSettings, Toggle};
use crate::settings::{self, Invalid};
use crate::table::{Particle, Species};
use crate::volume::Volume;
use chi2::{Chi2Bank, CoarseGrid, TemplateSpec};
use indicatif::ProgressBar;
use ndarray::Array3;
use refine::{Model, RefineReport, RefineSettings, Sphere};
use serde::{Deserialize, Serialize};

/// The first pass (model measured, every sphere placed) runs on the scan binned 2×2×2 where the
/// small radius spans at least this many voxels along every axis (4 binned ones): it only places
/// the spheres and gives the model a start; the model is measured again on the full scan right
/// after it, the spheres in the final settle. (A scan passes `Locator::new` only if it spans a
/// large diameter, so every binned axis then has at least 8 voxels.)
const BIN_FIRST_PASS: f64 = 8.0;

/// A scan whose candidate spheres leave more than this share of its variance unexplained (on the
/// coarse grid, before refinement) in both polarities holds no spheres of the given sizes.
const MAX_UNEXPLAINED: f32 = 0.6;

/// The warning of a scan in which no sphere was found.
const NO_SPHERES: &str = "no spheres found: the table is empty";

/// A refined sphere's own radius stays within this relative distance of its species' mean.
const MAX_RADIUS_DEPARTURE: f64 = 0.3;

/// A refined sphere must explain at least this share of the particle–liquid contrast on its own.
const MIN_CONTRAST: f64 = 0.5;

/// How coarse the χ² maps are: `"auto"` or a whole number in a pipeline file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "CoarsenRepr", into = "CoarsenRepr")]
pub enum Coarsen {
    /// Blocks chosen so a small sphere's radius spans at least 2.5 coarse voxels.
    Auto,
    /// The same block size (fine voxels) along every axis; 1 = full resolution.
    Factor(usize),
}

/// How [`Coarsen`] is written: a word or a number.
#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum CoarsenRepr {
    Factor(u64),
    Word(String),
}

impl TryFrom<CoarsenRepr> for Coarsen {
    type Error = String;
    fn try_from(r: CoarsenRepr) -> Result<Self, String> {
        match r {
            CoarsenRepr::Word(w) if w == "auto" => Ok(Coarsen::Auto),
            CoarsenRepr::Factor(f) if f >= 1 => Ok(Coarsen::Factor(f.min(usize::MAX as u64) as usize)),
            CoarsenRepr::Factor(f) => Err(format!("expected \"auto\" or a whole number ≥ 1 (got {f})")),
            CoarsenRepr::Word(w) => Err(format!("expected \"auto\" or a whole number ≥ 1 (got {w:?})")),
        }
    }
}

impl From<Coarsen> for CoarsenRepr {
    fn from(c: Coarsen) -> Self {
        match c {
            Coarsen::Auto => CoarsenRepr::Word("auto".into()),
            Coarsen::Factor(f) => CoarsenRepr::Factor(f as u64),
        }
    }
}

impl std::fmt::Display for Coarsen {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Coarsen::Auto => f.write_str("auto"),
            Coarsen::Factor(n) => write!(f, "{n}"),
        }
    }
}

impl std::str::FromStr for Coarsen {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "auto" => Ok(Coarsen::Auto),
            n => match n.parse::<u64>() {
                Ok(f) => CoarsenRepr::Factor(f).try_into(),
                Err(_) => Err(format!("expected `auto` or a whole number, got {n:?}")),
            },
        }
    }
}

/// Settings of `locate` (the pipeline's `[locate]` table), checked by [`LocateSettings::validate`]
/// and, against the scan's grid, by [`Locator::new`] before any work. The diameters come from the
/// pipeline's `[geometry]` and the preprocessing from its `[preprocess]`, so neither is a key of
/// `[locate]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LocateSettings {
    /// Small and large diameters in mm (equal for a monodisperse packing).
    #[serde(skip)]
    pub diameters: [f64; 2],
    /// Starting width σ (mm) of the point-spread function, in-plane and along the sheet; `None`: half
    /// a voxel. The model fit then measures the in-plane (x, z) and sheet (y) widths from the scan.
    pub edge: Option<f64>,
    pub coarsen: Coarsen,
    /// Largest normalised χ̃² of a candidate.
    pub max_chi2: f64,
    /// Two kept spheres are at least this fraction of the sum of their radii apart.
    pub min_separation: f64,
    /// Width of the liquid ring of the weight ball, as a fraction of the radius.
    pub margin: f64,
    /// Gauss–Newton iterations of the refinement.
    pub iterations: usize,
    /// Fit the PSF widths, intensity scale (and species radii) along with the positions.
    pub fit_model: bool,
    /// Every sphere fits its own radius (held near its species' mean where its shell is weak); `true`
    /// fixes radii at the species mean.
    pub fixed_radii: bool,
    /// Relative width of the prior that holds a sphere's own radius near its species' mean.
    pub radius_prior: f64,
    /// Rounds of searching the residual for missed spheres.
    pub residual_rounds: usize,
    /// Slices (along y) located at a time. `None`: the whole scan when it fits the memory budget,
    /// else parts sized to fit it ([`parts`]).
    pub part_slices: Option<usize>,
    /// Slices read on each side of a part beyond it, in large diameters: the spheres near a part's
    /// ends are fitted among their neighbours as in the whole scan. What a part's cut faces do to
    /// the spheres inside fades with the distance, through the chains of touching neighbours
    /// (tests/parts.rs, reference scan: largest change 4·10⁻⁴ mm at 2, 2·10⁻⁴ at 3, 1·10⁻⁵ at 3.5,
    /// 9·10⁻⁷ at 4 large diameters; over four scenes and both splits with and without the stripes
    /// divided out, up to 4.7·10⁻⁵ mm at 4, and 5.4·10⁻⁴ once, where a refinement decision near its
    /// threshold went the other way; at most 9.4·10⁻⁷ mm at 5).
    pub part_overlap: f64,
    #[serde(skip)]
    pub preprocess: PreprocessSettings,
}

impl Default for LocateSettings {
    fn default() -> Self {
        Self {
            diameters: [4.0, 8.0],
            edge: None,
            coarsen: Coarsen::Auto,
            max_chi2: 0.8,
            min_separation: 0.7,
            margin: 0.35,
            iterations: 16,
            fit_model: true,
            fixed_radii: false,
            radius_prior: 0.05,
            residual_rounds: 1,
            part_slices: None,
            part_overlap: 5.0,
            preprocess: PreprocessSettings::default(),
        }
    }
}

/// Errors of the locate stage; each names the parameter or the problem.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LocateError {
    #[error(transparent)]
    Invalid(#[from] Invalid),
    #[error(
        "diameter {diameter} mm does not fit the volume ({extent_x:.2} × {extent_y:.2} × {extent_z:.2} mm)"
    )]
    DiameterTooLarge { diameter: f64, extent_x: f64, extent_y: f64, extent_z: f64 },
    #[error("diameter {diameter} mm spans only {voxels:.1} voxels along some axis; at least 3 are needed")]
    DiameterTooSmall { diameter: f64, voxels: f64 },
    #[error(
        "the stack is {got_x} × {got_y} × {got_z} voxels at {got_voxel} but the locator was set up for {want_x} × {want_y} × {want_z} at {want_voxel}"
    )]
    GridMismatch {
        got_x: usize,
        got_y: usize,
        got_z: usize,
        got_voxel: String,
        want_x: usize,
        want_y: usize,
        want_z: usize,
        want_voxel: String,
    },
    #[error(
        "no spheres of the given diameters in either polarity: the best candidates leave {:.0} % of the scan's variance unexplained (more than {:.0} %); check --diameters, --voxel and --dark/--bright",
        100.0 * unexplained, 100.0 * MAX_UNEXPLAINED
    )]
    NoSpheres { unexplained: f32 },
    #[error(transparent)]
    Preprocess(#[from] PreprocessError),
    #[error(
        "the imaging model was measured on slices of {rows} rows × {columns} columns, this part has {got_rows} × {got_columns}"
    )]
    ModelMismatch { rows: usize, columns: usize, got_rows: usize, got_columns: usize },
}

fn g_rows(v: &Volume) -> usize {
    v.data.dim().1
}

fn g_columns(v: &Volume) -> usize {
    v.data.dim().2
}

/// What one `locate` call measured and did.
#[derive(Debug, Clone, PartialEq)]
pub struct LocateReport {
    pub preprocess: PreprocessReport,
    pub coarse_block: [usize; 3],
    pub candidates: usize,
    pub from_residual: usize,
    pub count: [usize; 2],
    /// Fitted mean diameters (mm) and PSF widths σ_x, σ_y, σ_z (mm; the voxel's own averaging
    /// excluded; x and z share the in-plane width).
    pub fitted_diameters: [f64; 2],
    pub fitted_psf: [f64; 3],
    /// Fitted light at the far side of the image relative to the near side along x (1 = uniform).
    pub light_ratio: f64,
    /// Relative spread (standard deviation / mean) of each species' fitted diameters.
    pub diameter_spread: [f64; 2],
    pub refine: RefineReport,
    /// Share of particles whose residual is more than 3× the median (low confidence).
    pub low_confidence: f64,
    /// What the user should act on (a poor fit, low contrast, species that cannot be told apart).
    pub warnings: Vec<String>,
    /// Candidates dropped after refinement: [ghosts (no contrast of their own), duplicates or
    /// outside the volume].
    pub dropped: [usize; 2],
    /// Spheres kept from the first χ² pass (before the residual search).
    pub first_pass: usize,
    /// Wall time of each stage in seconds.
    pub timings: Vec<(&'static str, f64)>,
    /// How a scan too big for memory was split (`None`: located whole).
    pub parts: Option<parts::PartsInfo>,
    /// Stripes along the beam measured against the fitted model (`None`: not measured, with
    /// `destreak` off or no sphere found).
    pub stripes: Option<streaks::StripeSummary>,
}

impl LocateReport {
    /// What the locator measured from one stack, as the JSON object of `positions.csv.json` (one
    /// per frame; the command line adds the file and the timings) and of the Python package's
    /// `attrs["rims"]`.
    pub fn summary_json(&self, frame: u32) -> serde_json::Value {
        serde_json::json!({
            "frame": frame,
            "polarity": self.preprocess.polarity.name(),
            "unexplained_as_dark_bright": self.preprocess.polarity_fit.map(|v| if v.is_finite() { Some(v) } else { None }),
            "psf_sigma_xyz_mm": self.fitted_psf,
            "mean_diameters_mm": self.fitted_diameters,
            "diameter_spread": self.diameter_spread,
            "light_ratio_across_x": self.light_ratio,
            "flattened": self.preprocess.flattened,
            "destreaked": self.preprocess.destreaked,
            "stripes": self.stripes,
            "rms_residual": self.refine.rms_residual,
            "dropped_ghosts_duplicates": self.dropped,
            "cnr": self.preprocess.cnr,
            "warnings": self.warnings,
            "parts": self.parts,
        })
    }
}

/// What locating one part of a scan measured, to locate its other parts alike: the preprocessing's
/// levels and corrections, the polarity, the imaging model and the statistics the fit of each
/// sphere is weighted by.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanModel {
    pub correction: preprocess::Correction,
    pub preprocess: PreprocessReport,
    /// The scan was normalised as dark and found bright: the normalised image is turned over.
    pub flip: bool,
    pub model: Model,
    /// Residual variance per shell voxel weighting the radius prior.
    pub sigma2: f64,
    /// Largest departure of a sphere's radius from its species' mean (relative) before it counts
    /// as swollen over two spheres.
    pub swelling: [f64; 2],
    /// The scan has stripes along the beam ([`streaks`]): every part divides out its lines' own,
    /// measured against this model (the one they were found with) and shrunk with these statistics.
    pub stripes: Option<(streaks::StripeStats, Model)>,
}

/// The located spheres of one stack (frame 0; the caller sets frames) and the report.
#[derive(Debug, Clone)]
pub struct LocateResult {
    pub particles: Vec<Particle>,
    pub report: LocateReport,
}

/// A locator for one geometry: validated settings, FFT plans and template spectra.
pub struct Locator {
    grid: Grid,
    settings: LocateSettings,
    coarse: CoarseGrid,
    bank: Chi2Bank,
    radius: [f64; 2],
    sigma: [f64; 2],
    n_sizes: usize,
}

impl LocateSettings {
    /// Every check that does not need the scan (the grid's are in [`Locator::new`]).
    pub fn validate(&self) -> Result<(), Invalid> {
        let [ds, dl] = self.diameters;
        settings::positive("diameters[0]", ds)?;
        settings::positive("diameters[1]", dl)?;
        if dl < ds {
            return Err(Invalid::new(
                "diameters",
                format!("large diameter {dl} mm is below the small {ds} mm"),
            ));
        }
        if let Some(w) = self.edge {
            settings::positive("edge", w)?;
            if w >= 0.5 * ds {
                return Err(Invalid::new("edge", format!("{w} mm must be below half the small diameter")));
            }
        }
        settings::positive("max_chi2", self.max_chi2)?;
        settings::fraction("min_separation", self.min_separation, true, false)?;
        settings::fraction("margin", self.margin, true, true)?;
        settings::at_least("iterations", self.iterations, 1)?;
        if !(self.radius_prior.is_finite() && self.radius_prior > 0.0 && self.radius_prior <= 0.5) {
            return Err(Invalid::new(
                "radius_prior",
                format!("must be in (0, 0.5] (got {})", self.radius_prior),
            ));
        }
        if let Coarsen::Factor(0) = self.coarsen {
            return Err(Invalid::new("coarsen", "must be ≥ 1"));
        }
        if let Some(n) = self.part_slices {
            settings::at_least("part_slices", n, 1)?;
        }
        // A sphere at a part's end must have its neighbours across it in the part.
        if !(1.0..=100.0).contains(&self.part_overlap) {
            return Err(Invalid::new(
                "part_overlap",
                format!("must be 1 to 100 large diameters (got {})", self.part_overlap),
            ));
        }
        self.preprocess.validate()
    }
}

/// Block size (fine voxels along y, z, x) of the coarse χ² grid for `settings` on voxels `voxel`.
pub fn coarse_block(
    settings: &LocateSettings,
    voxel: crate::geometry::VoxelSize,
) -> Result<[usize; 3], Invalid> {
    let [dx, dy, dz] = voxel.xyz();
    let ds = settings.diameters[0];
    let span = ds / dx.max(dy).max(dz);
    let rs = 0.5 * ds;
    Ok(match settings.coarsen {
        Coarsen::Factor(f) => {
            if (f as f64) >= span / 2.0 {
                return Err(Invalid::new(
                    "coarsen",
                    format!("{f} leaves fewer than 2 coarse voxels per small diameter ({span:.1} voxels)"),
                ));
            }
            [f; 3]
        }
        // Candidates need only be within a voxel or so: refinement does the rest. A small radius of
        // 2.5 coarse voxels still separates touching spheres (same F1 and RMSE as full resolution
        // on the paper scene, at a sixth of the FFT memory).
        Coarsen::Auto => [dy, dz, dx].map(|d| ((rs / 2.5) / d).floor().max(1.0) as usize),
    })
}

impl Locator {
    /// Validate `settings` against `grid` and plan the χ² maps.
    pub fn new(grid: Grid, settings: LocateSettings) -> Result<Self, LocateError> {
        settings.validate()?;
        let [ds, dl] = settings.diameters;
        let [ex, ey, ez] = grid.extent();
        if dl > ex.min(ey).min(ez) {
            return Err(LocateError::DiameterTooLarge {
                diameter: dl,
                extent_x: ex,
                extent_y: ey,
                extent_z: ez,
            });
        }
        let [dx, dy, dz] = grid.voxel.xyz();
        let span = ds / dx.max(dy).max(dz);
        if span < 3.0 {
            return Err(LocateError::DiameterTooSmall { diameter: ds, voxels: span });
        }
        let psf = match settings.edge {
            Some(w) => [w, w],
            // Some optics blur is the usual start; the model fit measures both widths.
            None => [0.5 * dx.max(dz), 0.5 * dy],
        };
        let sigma = Model::effective_sigma(psf, [dx, dy, dz]);
        let edge = Model::new([0.5 * ds, 0.5 * dl], sigma, true).tanh_width();
        let rs = 0.5 * ds;
        let fine_mm = [dy, dz, dx];
        let block = coarse_block(&settings, grid.voxel)?;
        let coarse = CoarseGrid::new([grid.ny, grid.nz, grid.nx], block, fine_mm);
        let n_sizes = if (dl - ds).abs() < 1e-9 { 1 } else { 2 };
        let radius = [rs, 0.5 * dl];
        let cmm = coarse.coarse_mm();
        let coarse_edge = (edge * edge + cmm.iter().fold(0.0f64, |a, &b| a.max(b)).powi(2) / 12.0).sqrt();
        let specs: Vec<TemplateSpec> = radius[..n_sizes]
            .iter()
            .map(|&r| TemplateSpec {
                radius: r,
                edge: coarse_edge.min(edge.max(0.0)),
                support: r * (1.0 + settings.margin),
            })
            .collect();
        let bank = Chi2Bank::new(coarse, &specs);
        Ok(Self { grid, settings, coarse, bank, radius, sigma, n_sizes })
    }

    pub fn grid(&self) -> Grid {
        self.grid
    }

    pub fn settings(&self) -> &LocateSettings {
        &self.settings
    }

    /// Locate the spheres of one stack. `progress` advances through the stages (length 5).
    pub fn locate(&self, volume: Volume, progress: &ProgressBar) -> Result<LocateResult, LocateError> {
        self.run(volume, None, progress).map(|(r, _)| r)
    }

    /// [`Locator::locate`], also returning the imaging model it measured, for the other parts of a
    /// scan located part by part ([`Locator::locate_with`]).
    pub fn measure(
        &self,
        volume: Volume,
        progress: &ProgressBar,
    ) -> Result<(LocateResult, ScanModel), LocateError> {
        self.run(volume, None, progress)
    }

    /// Locate the spheres of a part of a scan with the imaging model measured on another part:
    /// nothing of the scan's model (levels, polarity, PSF, light, species radii) is fitted again,
    /// so every part is located alike. An empty part is an empty table, not an error.
    pub fn locate_with(
        &self,
        volume: Volume,
        model: &ScanModel,
        progress: &ProgressBar,
    ) -> Result<LocateResult, LocateError> {
        self.run(volume, Some(model), progress).map(|(r, _)| r)
    }

    fn run(
        &self,
        mut volume: Volume,
        given: Option<&ScanModel>,
        progress: &ProgressBar,
    ) -> Result<(LocateResult, ScanModel), LocateError> {
        let g = volume.grid();
        if (g.nx, g.ny, g.nz) != (self.grid.nx, self.grid.ny, self.grid.nz) || g.voxel != self.grid.voxel {
            return Err(LocateError::GridMismatch {
                got_x: g.nx,
                got_y: g.ny,
                got_z: g.nz,
                got_voxel: g.voxel.to_string(),
                want_x: self.grid.nx,
                want_y: self.grid.ny,
                want_z: self.grid.nz,
                want_voxel: self.grid.voxel.to_string(),
            });
        }
        let mut clock = Clock::new();
        let smooth = (self.radius[0] / self.grid.voxel.dx().max(self.grid.voxel.dz())).round() as usize;
        let (mut pre, correction) = match given {
            Some(g) if (g.correction.rows, g.correction.columns) != (g_rows(&volume), g_columns(&volume)) => {
                return Err(LocateError::ModelMismatch {
                    rows: g.correction.rows,
                    columns: g.correction.columns,
                    got_rows: g_rows(&volume),
                    got_columns: g_columns(&volume),
                });
            }
            Some(g) => {
                preprocess::apply(&mut volume, &g.correction);
                if g.flip {
                    volume.data.par_mapv_inplace(|v| 1.0 - v);
                }
                (g.preprocess, g.correction.clone())
            }
            None => preprocess::measure_and_correct(&mut volume, &self.settings.preprocess, smooth)?,
        };
        clock.lap("preprocess");
        progress.inc(1);
        let mut img = volume.data;
        let mut coarse_img = chi2::downsample(&img, &self.coarse);
        let maps = self.bank.maps(&coarse_img);
        clock.lap("chi2 maps");
        progress.inc(1);
        let cands = self.candidates(&maps);
        drop(maps);
        let mut n_candidates = cands.len();
        let mut spheres = self.select(cands, &[]);
        let mut flip = false;
        let fit_dark = if given.is_some() { 0.0 } else { self.unexplained(&coarse_img, &spheres) };
        if self.settings.preprocess.polarity == Polarity::Auto && given.is_none() {
            // Bright particles are the same scan normalised the other way up; the polarity whose
            // candidates explain more of the scan is the scan's.
            let flipped = coarse_img.mapv(|v| 1.0 - v);
            let maps = self.bank.maps(&flipped);
            let cands = self.candidates(&maps);
            drop(maps);
            let n_bright = cands.len();
            let bright = self.select(cands, &[]);
            let fit_bright = self.unexplained(&flipped, &bright);
            pre.polarity_fit = [fit_dark, fit_bright];
            if fit_bright < fit_dark {
                img.par_mapv_inplace(|v| 1.0 - v);
                coarse_img = flipped;
                spheres = bright;
                n_candidates = n_bright;
                pre.polarity = Polarity::Bright;
                std::mem::swap(&mut pre.particle_level, &mut pre.liquid_level);
                flip = true;
            }
            clock.lap("polarity");
        }
        if given.is_none() {
            let best_fit = pre.polarity_fit[0].min(pre.polarity_fit[1]).min(fit_dark);
            if spheres.is_empty() || best_fit > MAX_UNEXPLAINED {
                return Err(LocateError::NoSpheres { unexplained: best_fit });
            }
        }
        let first_pass = spheres.len();
        clock.lap("candidates");
        let dark = pre.polarity != Polarity::Bright;
        let mut model = match given {
            Some(g) => g.model,
            None => Model::new(self.radius, self.sigma, dark),
        };
        let voxel = self.grid.voxel.xyz();
        let (vmin, vmax) =
            (voxel.iter().cloned().fold(f64::INFINITY, f64::min), voxel.iter().cloned().fold(0.0, f64::max));
        let refine_settings = RefineSettings {
            iterations: self.settings.iterations,
            fit_model: self.settings.fit_model,
            radius_prior: (!self.settings.fixed_radii).then_some(self.settings.radius_prior),
            // A hundredth of the accuracy the scans support (0.03 voxel) is converged.
            tolerance: 3e-3 * vmin,
            max_step: vmax,
            // A voxel's own averaging alone is σ = voxel/√12.
            min_sigma: 0.2 * vmin,
            // Light that varies smoothly over the image is part of the model unless the scan was
            // flattened already.
            fit_light: self.settings.fit_model && !pre.flattened && given.is_none(),
            held: given.map(|g| g.sigma2),
            settle: true,
        };
        let refine_settings = match given {
            // (A tighter tolerance here does not bring parts closer to the whole scan: spheres
            // against the side walls, whose cut shells barely fix them along the wall's normal,
            // then drift further along their own path, up to 6·10⁻³ mm on tests/parts.rs' scan.)
            Some(_) => RefineSettings { fit_model: false, ..refine_settings },
            None => refine_settings,
        };
        // Where the model is measured, it is measured again on the completed set of spheres (below):
        // the first pass only places them, and they settle on their whole shells once, at the end.
        // (Settling them here as well cost a quarter of the time on the paper-scale reference scan.)
        let first = RefineSettings { settle: !refine_settings.fit_model, ..refine_settings };
        let mut cache = refine::TemplateCache::default();
        let binned = refine_settings.fit_model && self.radius[0] >= BIN_FIRST_PASS * vmax;
        let mut rep = if binned {
            // The binned scan takes an eighth of the scan's memory while the coarse image, which
            // the residual search needs only later, is made again from the scan (as after the
            // stripes below; for bright particles equal to the flipped coarse image to rounding).
            drop(coarse_img);
            let mut rep = refine::first_pass_binned(&img, &self.grid, &mut spheres, &mut model, &first);
            coarse_img = chi2::downsample(&img, &self.coarse);
            // The model is measured on the full scan before the stripes are measured against it: the
            // binned scan's widths carry over only roughly (a box of two voxels is no Gaussian),
            // and stripes measured with them were divided out wrong (small-sphere RMSE along y
            // and z up 12 % on three scenes of `rims render`). All settled, the sample measures it.
            rep.absorb(&refine::refine(&img, &self.grid, &mut spheres, &mut model, &first, &mut cache));
            // On bright scans the spheres are placed again on the full scan's quarter shells, with
            // the model just measured there, before the stripes are read (inside the spheres, for
            // bright particles). Measured, not explained: on the independent renderer's bright
            // 0.6 mm sheet scan four touching small spheres were otherwise taken for one large
            // (as by the unbinned first pass before), small-sphere RMSE 0.064 voxel; with it F1
            // 1.000 large, 0.9996 small, 0.041 voxel, ~+25 % time. On dark scans the same step
            // bought only 0.0218 → 0.0214 voxel.
            if !dark {
                spheres.iter_mut().for_each(|s| s.settled = false);
                let place = RefineSettings { fit_model: false, settle: false, ..first };
                rep.absorb(&refine::refine(&img, &self.grid, &mut spheres, &mut model, &place, &mut cache));
            }
            rep
        } else {
            refine::refine(&img, &self.grid, &mut spheres, &mut model, &first, &mut cache)
        };
        let sigma2 = rep.sigma2;
        clock.lap("refine");
        progress.inc(1);
        // A template that swelled to cover two spheres merged by the blur (touching along the sheet)
        // is taken out before the residual search, which then finds the two.
        let swelling = match given {
            Some(g) => g.swelling,
            None => swelling_limits(&spheres, &model),
        };
        let place = RefineSettings { fit_model: false, ..first };
        let mut done = self.complete(
            &img,
            &coarse_img,
            &mut spheres,
            &mut model,
            swelling,
            &place,
            &mut rep,
            &mut cache,
        );
        clock.lap("residual search and prune");
        progress.inc(1);
        // Stripes along the beam, measured against the model now that the spheres are in place
        // (what the packing does to a line is then known); a scan located in parts divides them
        // out where the part the model was measured on found them.
        let mut stripes = None;
        let mut stats = None;
        if self.settings.preprocess.destreak != Toggle::Off && !spheres.is_empty() {
            // A part measures and divides its lines as the measured part did: with the model and
            // the statistics that part had then (before the model was measured again without them).
            let held = given.and_then(|g| g.stripes);
            let with = held.map_or(model, |h| h.1);
            let fit = streaks::measure(&img, &self.grid, &spheres, &with, held.map(|h| h.0));
            // `destreak = on` divides them out whatever their score (shrunk by their own noise, so
            // lines that vary only by it are hardly touched).
            let forced = self.settings.preprocess.destreak == Toggle::On;
            let divide = fit.lines > 0 && given.map_or(fit.present() || forced, |g| g.stripes.is_some());
            if divide {
                streaks::divide_out(&mut img, &with, &fit);
            }
            stripes = Some(fit.summary(divide));
            stats = divide.then_some((fit.stats, with));
        }
        clock.lap("stripes");
        // The model was measured on the first pass's spheres, among candidates that had swollen over
        // two spheres merged by the sheet and next to spheres not yet found: measured again on the
        // completed set (and on the scan with its stripes divided out), with every sphere settling in
        // it. Where the model is held, the spheres alone settle in it.
        let destriped = stats.is_some();
        let mut sigma2 = sigma2;
        let mut swelling = swelling;
        let settle = RefineSettings { fit_model: false, ..refine_settings };
        if refine_settings.fit_model {
            let steps =
                refine::refine(&img, &self.grid, &mut spheres, &mut model, &refine_settings, &mut cache);
            rep.absorb(&steps);
            sigma2 = steps.sigma2;
            // A sphere may swell over two only on its whole shell, which the first pass did not
            // fit: the limits from the settled radii, and the set completed again where one did.
            swelling = swelling_limits(&spheres, &model);
            let swollen = spheres.iter().any(|s| radius_departure(s, &model) >= swelling[s.species]);
            if swollen && self.settings.residual_rounds > 0 {
                // The residual is searched on the scan as it is now (its stripes divided out).
                if destriped {
                    coarse_img = chi2::downsample(&img, &self.coarse);
                }
                let again = self.complete(
                    &img,
                    &coarse_img,
                    &mut spheres,
                    &mut model,
                    swelling,
                    &settle,
                    &mut rep,
                    &mut cache,
                );
                done.absorb(&again);
            } else {
                // The settle may have pushed a sphere onto another, out of the volume or off its
                // contrast; the figures are now whole-shell ones.
                let dropped =
                    self.prune_and_refit(&img, &mut spheres, &mut model, &settle, &mut rep, &mut cache);
                done.absorb(&Completion { from_residual: 0, dropped });
            }
        } else if destriped {
            spheres.iter_mut().for_each(|s| s.settled = false);
            rep.absorb(&refine::refine(&img, &self.grid, &mut spheres, &mut model, &settle, &mut cache));
        }
        let mut report = self.report(pre, n_candidates, done.from_residual, &spheres, &model, rep);
        report.dropped = done.dropped;
        report.first_pass = first_pass;
        report.stripes = stripes;
        clock.lap("settle");
        report.timings = clock.laps;
        let particles = spheres
            .iter()
            .map(|s| {
                let species = if s.species == 0 { Species::Small } else { Species::Large };
                let mut p = Particle::new(0, s.c, 2.0 * s.radius, species);
                // A sphere at the volume's border may have no voxel left to compare (all within the
                // blur of a face): its figures are unknown, an empty cell, not "inf".
                p.residual = s.residual.is_finite().then_some(s.residual);
                p.uncertainty = s.sigma.is_finite().then_some(s.sigma);
                p
            })
            .collect();
        progress.inc(1);
        let scan = ScanModel {
            correction,
            preprocess: report.preprocess,
            flip,
            model,
            sigma2,
            swelling,
            stripes: stats,
        };
        Ok((LocateResult { particles, report }, scan))
    }

    /// Complete the set of spheres: take out those swollen beyond `swelling` over two merged by the
    /// blur, add what the residual search finds, then prune ghosts, duplicates and spheres outside;
    /// spheres added, and the neighbours of those taken out, are refined with `settle` (the model
    /// held).
    #[allow(clippy::too_many_arguments)]
    fn complete(
        &self,
        img: &Array3<f32>,
        coarse_img: &Array3<f32>,
        spheres: &mut Vec<Sphere>,
        model: &mut Model,
        swelling: [f64; 2],
        settle: &RefineSettings,
        rep: &mut refine::RefineReport,
        cache: &mut refine::TemplateCache,
    ) -> Completion {
        let mut done = Completion::default();
        if self.settings.residual_rounds > 0 {
            let mut swollen = Vec::new();
            retain_noting(spheres, &mut swollen, |s| radius_departure(s, model) < swelling[s.species]);
            // Settled spheres were fitted beside the swollen template: they settle again without it
            // (placed ones settle later in any case).
            if settle.settle {
                self.wake_around(spheres, &swollen, model);
            }
        }
        for _ in 0..self.settings.residual_rounds {
            let residual = self.coarse_residual(coarse_img, spheres, model);
            let maps = self.bank.maps(&residual);
            let extra = self.select(self.candidates(&maps), spheres);
            if extra.is_empty() {
                break;
            }
            done.from_residual += extra.len();
            spheres.extend(extra);
            rep.absorb(&refine::refine(img, &self.grid, spheres, model, settle, cache));
        }
        done.dropped = self.prune_and_refit(img, spheres, model, settle, rep, cache);
        done
    }

    /// `prune`, then the neighbours of the spheres dropped are refined with `settle` (removing a
    /// ghost changes what their residuals contain); the figures are whole-shell ones when `settle`
    /// settles. Returns the counts of `prune`.
    fn prune_and_refit(
        &self,
        img: &Array3<f32>,
        spheres: &mut Vec<Sphere>,
        model: &mut Model,
        settle: &RefineSettings,
        rep: &mut refine::RefineReport,
        cache: &mut refine::TemplateCache,
    ) -> [usize; 2] {
        let (dropped, removed) = self.prune(spheres, model, settle.settle);
        self.wake_around(spheres, &removed, model);
        if spheres.iter().any(|s| !s.settled) {
            let settle = RefineSettings { iterations: 3, ..*settle };
            rep.absorb(&refine::refine(img, &self.grid, spheres, model, &settle, cache));
        }
        dropped
    }

    /// Mark the spheres within reach of the centres `gone` (spheres taken out) as not settled.
    fn wake_around(&self, spheres: &mut [Sphere], gone: &[[f64; 3]], model: &Model) {
        let reach = 2.0 * self.radius[1] + 10.0 * model.sigma[0].max(model.sigma[1]);
        for g in gone {
            for s in spheres.iter_mut().filter(|s| dist(s.c, *g) < reach) {
                s.settled = false;
            }
        }
    }

    /// Local minima of each χ̃² map below the cut-off, with parabolic sub-voxel positions.
    fn candidates(&self, maps: &[Array3<f32>]) -> Vec<Candidate> {
        use rayon::prelude::*;
        let max = self.settings.max_chi2 as f32;
        let mut out = Vec::new();
        for (species, map) in maps.iter().enumerate().take(self.n_sizes) {
            let (n0, n1, n2) = map.dim();
            let found: Vec<Candidate> = (0..n0)
                .into_par_iter()
                .flat_map_iter(|j| {
                    let mut local = Vec::new();
                    for k in 0..n1 {
                        for i in 0..n2 {
                            let v = map[[j, k, i]];
                            if v.is_nan() || v >= max {
                                continue;
                            }
                            let mut is_min = true;
                            'n: for a in j.saturating_sub(1)..=(j + 1).min(n0 - 1) {
                                for b in k.saturating_sub(1)..=(k + 1).min(n1 - 1) {
                                    for c in i.saturating_sub(1)..=(i + 1).min(n2 - 1) {
                                        let u = map[[a, b, c]];
                                        // Ties broken by index so a flat minimum yields one candidate.
                                        if u < v || (u == v && (a, b, c) < (j, k, i)) {
                                            is_min = false;
                                            break 'n;
                                        }
                                    }
                                }
                            }
                            if !is_min {
                                continue;
                            }
                            let at = [j, k, i];
                            let dims = [n0, n1, n2];
                            let mut pos = [j as f64, k as f64, i as f64];
                            for ax in 0..3 {
                                if at[ax] == 0 || at[ax] + 1 >= dims[ax] {
                                    continue;
                                }
                                let mut lo = at;
                                lo[ax] -= 1;
                                let mut hi = at;
                                hi[ax] += 1;
                                let (fm, fp) = (map[lo] as f64, map[hi] as f64);
                                let curv = fm - 2.0 * v as f64 + fp;
                                if curv > 0.0 && fm.is_finite() && fp.is_finite() {
                                    pos[ax] += (0.5 * (fm - fp) / curv).clamp(-0.5, 0.5);
                                }
                            }
                            let fine = self.coarse.to_fine(pos);
                            local.push(Candidate { c: self.grid.to_mm(fine), species, chi2: v });
                        }
                    }
                    local
                })
                .collect();
            out.extend(found);
        }
        out
    }

    /// Share of the coarse image's variance that `spheres` (with the starting model) leave
    /// unexplained: small for the scan's polarity, large for the other or for wrong diameters.
    fn unexplained(&self, coarse_img: &Array3<f32>, spheres: &[Sphere]) -> f32 {
        if spheres.is_empty() {
            return f32::INFINITY;
        }
        let model = Model::new(self.radius, self.sigma, true);
        let res = self.coarse_residual(coarse_img, spheres, &model);
        let n = res.len() as f64;
        let mean = coarse_img.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = coarse_img.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
        let rss = res.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / n;
        (rss / var.max(1e-12)) as f32
    }

    /// Best-first selection: keep a candidate only if no kept sphere (including `existing`) is closer
    /// than `min_separation` × the sum of the radii.
    fn select(&self, mut cands: Vec<Candidate>, existing: &[Sphere]) -> Vec<Sphere> {
        cands.sort_by(|a, b| a.chi2.total_cmp(&b.chi2));
        let cell = 2.0 * self.radius[1];
        let mut hash = SpatialHash::new(cell);
        for s in existing {
            hash.insert(s.c, self.radius[s.species]);
        }
        let f = self.settings.min_separation;
        let mut kept = Vec::new();
        for c in cands {
            let r = self.radius[c.species];
            if hash.any_within(c.c, |q, rq| dist(q, c.c) < f * (r + rq)) {
                continue;
            }
            hash.insert(c.c, r);
            kept.push(Sphere {
                c: c.c,
                radius: r,
                settled: false,
                species: c.species,
                residual: 0.0,
                sigma: 0.0,
                voxels: 0,
                contrast: 0.0,
            });
        }
        kept
    }

    /// The coarse image minus the coarse model of the spheres found so far.
    fn coarse_residual(&self, coarse_img: &Array3<f32>, spheres: &[Sphere], model: &Model) -> Array3<f32> {
        // The spheres' summed occupancy first, then the imaging model (light included) on top of it.
        let mut occ = Array3::<f32>::zeros(coarse_img.dim());
        let cmm = self.coarse.coarse_mm();
        let w =
            (model.tanh_width().powi(2) + cmm.iter().fold(0.0f64, |a, &b| a.max(b)).powi(2) / 12.0).sqrt();
        let (n0, n1, n2) = occ.dim();
        for s in spheres {
            let r = s.radius;
            let reach = r + 3.0 * w;
            let idx = self.grid.to_index(s.c);
            let lo = |ax: usize, n: usize| {
                let b = self.coarse.block[ax] as f64;
                let a = ((idx[ax] - reach / self.coarse.fine_mm[ax]) / b).floor().max(0.0) as usize;
                let z = (((idx[ax] + reach / self.coarse.fine_mm[ax]) / b).ceil() as usize)
                    .min(n.saturating_sub(1));
                (a, z)
            };
            let (j0, j1) = lo(0, n0);
            let (k0, k1) = lo(1, n1);
            let (i0, i1) = lo(2, n2);
            for j in j0..=j1 {
                for k in k0..=k1 {
                    for i in i0..=i1 {
                        let p = self.grid.to_mm(self.coarse.to_fine([j as f64, k as f64, i as f64]));
                        let d = dist(p, s.c);
                        if d < reach {
                            occ[[j, k, i]] += chi2::ideal(d, r, w) as f32;
                        }
                    }
                }
            }
        }
        let ext = self.grid.extent();
        let mut res = coarse_img.clone();
        for ((j, k, i), v) in res.indexed_iter_mut() {
            let p = self.grid.to_mm(self.coarse.to_fine([j as f64, k as f64, i as f64]));
            *v -= model.image(p, ext, occ[[j, k, i]].min(1.0) as f64) as f32;
        }
        res
    }

    /// Drop ghosts (no contrast of their own, or far from their species' size), then duplicates and
    /// spheres outside the volume; returns how many of each (routine counts: the locator doing its
    /// job) and where they were.
    /// `measured`: the spheres' figures come from their whole shells (after a settle), so a sphere
    /// without an uncertainty is no measurement; placed on quarter shells, a sphere in a corner may
    /// have too few voxels for one yet and is kept until it settles.
    fn prune(&self, spheres: &mut Vec<Sphere>, model: &Model, measured: bool) -> ([usize; 2], Vec<[f64; 3]>) {
        let [ex, ey, ez] = self.grid.extent();
        let mut removed = Vec::new();
        // A template that had to shrink or swell far from its species' size to fit is not a sphere of
        // that species (real beads spread by a few %).
        retain_noting(spheres, &mut removed, |s| {
            s.contrast > MIN_CONTRAST && radius_departure(s, model) < MAX_RADIUS_DEPARTURE
        });
        let ghosts = removed.len();
        retain_noting(spheres, &mut removed, |s| {
            s.c.iter().all(|v| v.is_finite())
                && (0.0..=ex).contains(&s.c[0])
                && (0.0..=ey).contains(&s.c[1])
                && (0.0..=ez).contains(&s.c[2])
                // A sphere whose shell does not determine its centre (too few voxels inside the
                // volume) has no uncertainty to report and is no measurement.
                && (!measured || (s.residual.is_finite() && s.sigma.is_finite()))
        });
        let mut order: Vec<usize> = (0..spheres.len()).collect();
        order.sort_by(|&a, &b| spheres[a].residual.total_cmp(&spheres[b].residual));
        let mut hash = SpatialHash::new(2.0 * model.radius[1]);
        let mut keep = vec![false; spheres.len()];
        for n in order {
            let s = &spheres[n];
            let r = model.radius[s.species];
            if hash.any_within(s.c, |q, rq| dist(q, s.c) < 0.5 * (r + rq)) {
                continue;
            }
            hash.insert(s.c, r);
            keep[n] = true;
        }
        let mut it = keep.iter();
        retain_noting(spheres, &mut removed, |_| *it.next().unwrap_or(&false));
        let dropped = removed.len() - ghosts;
        ([ghosts, dropped], removed)
    }

    fn report(
        &self,
        pre: PreprocessReport,
        candidates: usize,
        from_residual: usize,
        spheres: &[Sphere],
        model: &Model,
        refine: RefineReport,
    ) -> LocateReport {
        let (count, spread, low_confidence) =
            sphere_figures(spheres.iter().map(|s| (s.species, s.radius, s.residual)));
        let fitted_diameters = [2.0 * model.radius[0], 2.0 * model.radius[1]];
        let warnings = warnings(
            self.settings.diameters,
            pre.cnr,
            refine.rms_residual,
            low_confidence,
            fitted_diameters,
            spheres.is_empty(),
        );
        LocateReport {
            preprocess: pre,
            coarse_block: self.coarse.block,
            candidates,
            from_residual,
            count,
            fitted_diameters,
            fitted_psf: model.psf(self.grid.voxel.xyz()),
            light_ratio: model.light_ratio(),
            diameter_spread: spread,
            refine,
            low_confidence,
            warnings,
            dropped: [0, 0],
            first_pass: 0,
            timings: Vec::new(),
            parts: None,
            stripes: None,
        }
    }
}

/// Per species the count and the relative spread of the sizes, and the share of spheres whose
/// residual is more than 3× the median (a residual that is not finite counts), from (species,
/// size, residual) of every sphere.
pub(crate) fn sphere_figures(
    spheres: impl Iterator<Item = (usize, f64, f64)>,
) -> ([usize; 2], [f64; 2], f64) {
    let all: Vec<(usize, f64, f64)> = spheres.collect();
    let mut count = [0usize; 2];
    for s in &all {
        count[s.0] += 1;
    }
    let mut res: Vec<f64> = all.iter().map(|s| s.2).collect();
    res.sort_by(f64::total_cmp);
    let median = res.get(res.len() / 2).copied().unwrap_or(0.0);
    let low = all.iter().filter(|s| s.2 > 3.0 * median).count();
    let spread = [0, 1].map(|sp| {
        let r: Vec<f64> = all.iter().filter(|s| s.0 == sp).map(|s| s.1).collect();
        if r.len() < 2 {
            return 0.0;
        }
        let m = r.iter().sum::<f64>() / r.len() as f64;
        (r.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (r.len() - 1) as f64).sqrt() / m
    });
    let low_confidence = if all.is_empty() { 0.0 } else { low as f64 / all.len() as f64 };
    (count, spread, low_confidence)
}

/// What the user should act on, from a locate's figures: `diameters` given, the scan's CNR, the
/// RMS residual, the share of poorly fitting spheres and the fitted mean diameters.
pub(crate) fn warnings(
    diameters: [f64; 2],
    cnr: f32,
    rms_residual: f64,
    low_confidence: f64,
    fitted_diameters: [f64; 2],
    empty: bool,
) -> Vec<String> {
    let mut warnings = Vec::new();
    if empty {
        warnings.push(NO_SPHERES.to_string());
    }
    // The residual holds the noise too (1/CNR in contrast units). Stability sweeps: fits limited by
    // noise alone stay below 0.95× that floor (CNR 4: residual 0.285, positions within 0.07 voxel),
    // while the failing scenes (sheet σ 0.8 mm, streaks 0.5, light lost 88 % across the box) sit at
    // 1.3–2.1× it; so a large residual only warns when it is also well above the noise.
    let noise_floor = 1.0 / f64::from(cnr).max(1e-6);
    if rms_residual > 0.25 && rms_residual > 1.2 * noise_floor {
        warnings.push(format!(
            "poor fit: RMS residual {:.3} of the particle–liquid contrast, {:.2}× the noise level 1/CNR (fits limited by noise stay below 1×); positions may be unreliable",
            rms_residual,
            rms_residual / noise_floor
        ));
    }
    if low_confidence > 0.02 {
        warnings
            .push(format!("{:.1} % of particles fit poorly (residual > 3× median)", 100.0 * low_confidence));
    }
    if cnr < 3.0 {
        warnings.push(format!("low contrast-to-noise ratio {cnr:.1}"));
    }
    // Size-ratio sweep (docs/sweep_size_ratio.png): at d_l/d_s = 1.1 a third of the large spheres
    // come out small while every fit still looks good; from 1.2 up the split is exact.
    const MIN_SIZE_RATIO: f64 = 1.15;
    let [ds, dl] = diameters;
    let fitted_ratio = fitted_diameters[1] / fitted_diameters[0];
    if dl > ds && fitted_ratio < MIN_SIZE_RATIO {
        warnings.push(format!(
            "species barely separable: fitted diameters {:.3} and {:.3} mm differ by only {:.1} % (below {:.0} %); the small/large labels are unreliable",
            fitted_diameters[0],
            fitted_diameters[1],
            100.0 * (fitted_ratio - 1.0),
            100.0 * (MIN_SIZE_RATIO - 1.0)
        ));
    }
    warnings
}

/// Wall-clock laps of the stages, for the report.
struct Clock {
    last: std::time::Instant,
    laps: Vec<(&'static str, f64)>,
}

impl Clock {
    fn new() -> Self {
        Self { last: std::time::Instant::now(), laps: Vec::new() }
    }
    fn lap(&mut self, name: &'static str) {
        let now = std::time::Instant::now();
        self.laps.push((name, (now - self.last).as_secs_f64()));
        self.last = now;
    }
}

#[derive(Debug, Clone, Copy)]
struct Candidate {
    c: [f64; 3],
    species: usize,
    chi2: f32,
}

/// How far a sphere's own radius is from its species' mean, relative to the mean.
fn radius_departure(s: &Sphere, model: &Model) -> f64 {
    (s.radius / model.radius[s.species] - 1.0).abs()
}

/// Per species, the relative departure from the mean radius beyond which a sphere has swollen to
/// cover two (touching along a thick sheet, they look like one elongated blob): 4 robust standard
/// deviations of the species' own radii, at least 5 % and at most half the pruning limit. (A fixed
/// 15 % let spheres swollen by 8–13 % stand on the dy = 2·dx reference scans with a 1 mm sheet, each
/// covering one and a half of a chain of three; the spread there is 1.3 %.)
fn swelling_limits(spheres: &[Sphere], model: &Model) -> [f64; 2] {
    [0, 1].map(|species| {
        let rel: Vec<f64> = spheres
            .iter()
            .filter(|s| s.species == species)
            .map(|s| s.radius / model.radius[species] - 1.0)
            .collect();
        if rel.len() < refine::MIN_SPECIES_MEAN {
            return MAX_RADIUS_DEPARTURE / 2.0;
        }
        let m = quantile(&rel, 0.5);
        let dev: Vec<f64> = rel.iter().map(|r| (r - m).abs()).collect();
        let spread = 1.4826 * quantile(&dev, 0.5);
        (4.0 * spread).clamp(0.05, MAX_RADIUS_DEPARTURE / 2.0)
    })
}

/// What completing the set of spheres did (routine counts).
#[derive(Debug, Default)]
struct Completion {
    from_residual: usize,
    /// Ghosts, then duplicates and spheres outside the volume.
    dropped: [usize; 2],
}

impl Completion {
    fn absorb(&mut self, later: &Completion) {
        self.from_residual += later.from_residual;
        self.dropped = [0, 1].map(|k| self.dropped[k] + later.dropped[k]);
    }
}

/// `retain` that notes the centres of the spheres it drops.
fn retain_noting(
    spheres: &mut Vec<Sphere>,
    removed: &mut Vec<[f64; 3]>,
    mut keep: impl FnMut(&Sphere) -> bool,
) {
    spheres.retain(|s| {
        let k = keep(s);
        if !k {
            removed.push(s.c);
        }
        k
    });
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// A uniform grid of points with radii, for "is anything kept nearby" while points are being added
/// (a kd-tree would have to be rebuilt after every insertion).
struct SpatialHash {
    cell: f64,
    map: std::collections::HashMap<[i64; 3], Vec<([f64; 3], f64)>>,
}

impl SpatialHash {
    fn new(cell: f64) -> Self {
        Self { cell, map: Default::default() }
    }
    fn key(&self, p: [f64; 3]) -> [i64; 3] {
        p.map(|v| (v / self.cell).floor() as i64)
    }
    fn insert(&mut self, p: [f64; 3], r: f64) {
        let k = self.key(p);
        self.map.entry(k).or_default().push((p, r));
    }
    /// True if any stored point within one cell ring satisfies `pred`.
    fn any_within(&self, p: [f64; 3], pred: impl Fn([f64; 3], f64) -> bool) -> bool {
        let k = self.key(p);
        for a in -1..=1 {
            for b in -1..=1 {
                for c in -1..=1 {
                    if let Some(v) = self.map.get(&[k[0] + a, k[1] + b, k[2] + c])
                        && v.iter().any(|&(q, r)| pred(q, r))
                    {
                        return true;
                    }
                }
            }
        }
        false
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn swelling_limit_follows_each_species_spread() {
        use super::{MAX_RADIUS_DEPARTURE, swelling_limits};
        use crate::locate::refine::{Model, Sphere};
        let model = Model::new([2.0, 4.0], [0.1, 0.3], true);
        let sphere = |species: usize, radius: f64| Sphere {
            c: [0.0; 3],
            radius,
            species,
            residual: 0.0,
            sigma: 0.0,
            voxels: 0,
            contrast: 1.0,
            settled: true,
        };
        // Small spheres within ±1 % (robust sd 0.7 %) and one swollen by 10 %; large within ±3 %.
        let mut spheres: Vec<Sphere> =
            (0..200).map(|n| sphere(0, 2.0 * (1.0 + 0.01 * ((n % 21) as f64 / 10.0 - 1.0)))).collect();
        spheres.push(sphere(0, 2.2));
        spheres.extend((0..200).map(|n| sphere(1, 4.0 * (1.0 + 0.03 * ((n % 21) as f64 / 10.0 - 1.0)))));
        let [small, large] = swelling_limits(&spheres, &model);
        assert!((0.05..0.06).contains(&small), "tight species: the 5 % floor, got {small}");
        assert!(small < 0.1, "the sphere swollen by 10 % is taken out");
        // Uniform over ±3 %: robust sd 1.4826 × 1.5 % = 2.2 %, so the limit is 8.9 %.
        assert!((0.085..0.095).contains(&large), "±3 % spread: 4 robust sd, got {large}");
        // Too few spheres to measure a spread: the fixed limit.
        assert_eq!(swelling_limits(&spheres[..5], &model)[0], MAX_RADIUS_DEPARTURE / 2.0);
    }

    use super::*;
    use crate::geometry::VoxelSize;
    use rand::{RngExt, SeedableRng};

    /// Dark spheres (grey 20) in bright liquid (grey 200) with linear partial-volume edges and
    /// Gaussian noise; a stand-in for the full renderer in unit tests.
    fn render_simple(grid: Grid, spheres: &[([f64; 3], f64)], noise: f64, seed: u64) -> Volume {
        let mut v = Volume::zeros(grid);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let h = grid.voxel.dx();
        for ((j, k, i), val) in v.data.indexed_iter_mut() {
            let p = grid.to_mm([j as f64, k as f64, i as f64]);
            let mut cover: f64 = 0.0;
            for (c, d) in spheres {
                let r = dist(p, *c);
                cover += (0.5 - (r - 0.5 * d) / h).clamp(0.0, 1.0);
            }
            let gauss: f64 = (0..12).map(|_| rng.random::<f64>()).sum::<f64>() - 6.0;
            *val = (200.0 - 180.0 * cover.min(1.0) + noise * gauss) as f32;
        }
        v
    }

    fn locate_scene(grid: Grid, truth: &[([f64; 3], f64)], noise: f64) -> LocateResult {
        let settings = LocateSettings { diameters: [2.0, 4.0], ..Default::default() };
        let loc = Locator::new(grid, settings).unwrap();
        loc.locate(render_simple(grid, truth, noise, 1), &ProgressBar::hidden()).unwrap()
    }

    #[test]
    fn finds_touching_spheres_of_both_sizes_sub_voxel() {
        let grid = Grid::new(VoxelSize::isotropic(0.2).unwrap(), 60, 50, 56);
        // A large sphere touched by two small ones, a pair of touching small ones, and one alone.
        let truth = vec![
            ([4.03, 4.51, 4.77], 4.0),
            ([4.03 + 3.0, 4.51, 4.77], 2.0),
            ([4.03, 4.51 + 0.6, 4.77 + 2.9], 2.0),
            ([9.21, 6.0, 8.1], 2.0),
            ([9.21, 6.0, 10.1], 2.0),
            ([9.6, 7.3, 3.2], 2.0),
        ];
        let res = locate_scene(grid, &truth, 4.0);
        assert_eq!(res.particles.len(), truth.len(), "{:?}", res.report);
        let mut worst: f64 = 0.0;
        for (c, d) in &truth {
            let best =
                res.particles.iter().min_by(|a, b| dist(a.xyz(), *c).total_cmp(&dist(b.xyz(), *c))).unwrap();
            assert!((best.diameter - d).abs() < 0.05 * d, "diameter {} for {d}", best.diameter);
            worst = worst.max(dist(best.xyz(), *c));
        }
        // Well under a tenth of a voxel (0.2 mm).
        assert!(worst < 0.02, "worst centre error {worst} mm; {:?}", res.report);
    }

    #[test]
    fn empty_liquid_has_no_contrast_and_rejects_bad_diameters() {
        let grid = Grid::new(VoxelSize::isotropic(0.2).unwrap(), 30, 30, 30);
        let vol = render_simple(grid, &[], 2.0, 3);
        let loc = Locator::new(grid, LocateSettings { diameters: [2.0, 4.0], ..Default::default() }).unwrap();
        assert!(matches!(loc.locate(vol, &ProgressBar::hidden()), Err(LocateError::Preprocess(_))));
        let too_big = Locator::new(grid, LocateSettings { diameters: [2.0, 8.0], ..Default::default() });
        assert!(matches!(too_big, Err(LocateError::DiameterTooLarge { .. })));
        let neg = Locator::new(grid, LocateSettings { diameters: [-2.0, 4.0], ..Default::default() });
        assert_eq!(neg.err().unwrap().to_string(), "diameters[0]: must be > 0 (got -2)");
        let tiny = Locator::new(grid, LocateSettings { diameters: [0.4, 4.0], ..Default::default() });
        assert!(matches!(tiny, Err(LocateError::DiameterTooSmall { .. })));
    }
}
