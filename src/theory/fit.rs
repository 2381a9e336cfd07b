//! Least-squares fits of the segregation equation to data, with model choice.
//!
//! * [`fit_profiles`]: S_r, D_r (and κ for the cubic) from a measured φ(z, t) table. The first
//!   frame is the initial condition; the solver is run from it and its bin averages are compared
//!   with every later measured value. Levenberg–Marquardt on ln S_r, ln D_r, κ with a forward-
//!   difference Jacobian. Residuals are weighted by the counting noise of bounded φ where the table
//!   carries the solid fractions ([`NoiseModel`]); 1σ uncertainties from a sandwich estimator that
//!   allows for residuals correlated along z and t ([`ErrorModel`] says which model a fit used).
//! * [`fit_segregation_times`]: S_r (and κ) from segregation times t̂_s(Φ) at a fixed S_r/D_r, as
//!   the paper fitted its Fig. 2b.
//! * Model choice: both fluxes side by side with AIC and BIC; the cubic is reported only when its
//!   BIC beats the quadratic's by more than 2 (positive evidence), otherwise the simpler
//!   quadratic.
//!
//! Heights: the table's z (any unit, mm for measured profiles) maps to ẑ = z/A with the grain
//! displacement amplitude A = h·tan θ_max in the same unit ([`FitParams::amplitude_for`]).

use crate::settings::{self, Invalid};
use crate::table::Profiles;
use crate::theory::flux::{Flux, FluxKind, Normalisation};
use crate::theory::solve::{Initial, Limiter, Order, SolveError, SolveParams, SolveSettings, solve_observed};
use indicatif::ProgressBar;

/// The paper's shear amplitude θ_max (degrees): the one default of every θ_max in rims.
pub const PAPER_THETA_MAX_DEG: f64 = 30.0;

/// Which models to fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelChoice {
    Quadratic,
    Cubic,
    /// Fit both, report the simplest the data support.
    #[default]
    Auto,
}

impl ModelChoice {
    /// The flux families fitted.
    pub fn kinds(self) -> &'static [FluxKind] {
        match self {
            ModelChoice::Quadratic => &[FluxKind::Quadratic],
            ModelChoice::Cubic => &[FluxKind::Cubic],
            ModelChoice::Auto => &[FluxKind::Quadratic, FluxKind::Cubic],
        }
    }
}

/// Settings of a profile fit (the pipeline's `[fit]` table); [`FitParams::validate`] checks them once.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FitParams {
    pub model: ModelChoice,
    /// Shear amplitude θ_max in degrees: heights map to ẑ = z/A with A = h tan θ_max.
    pub theta_max: f64,
    /// A given directly (mm, the unit of z) instead of from θ_max.
    pub amplitude: Option<f64>,
    /// Fill height h (unit of z) in A = h tan θ_max; default: the top of the top bin.
    pub fill_height: Option<f64>,
    /// Wall layers (unit of z) left out: bins whose centre lies within this of the floor or the top
    /// are not compared, and the initial profile there takes the nearest bulk bin's value. Sphere
    /// centres cannot reach the walls, so a measured φ there shows exclusion, not composition.
    /// Default: 1.5 × the large diameter where the diameters are known ([`FitParams::for_diameters`]:
    /// the pipeline, `rims fit --diameters`), else none.
    pub wall_margin: Option<f64>,
    /// Normalisation of the cubic's A_κ.
    pub normalisation: Normalisation,
    /// Solver cells per data bin (≥ 1).
    pub refine: usize,
    pub max_iter: usize,
    /// The per-bin noise of φ the fit weights by ([`NoiseModel`]).
    pub noise: NoiseModel,
    /// Small and large diameters (mm), for the counting noise's effective sphere volumes; set with
    /// the wall margin by [`FitParams::for_diameters`] (not a key of the `[fit]` table: the
    /// pipeline takes them from its geometry). Without them both sizes count alike.
    #[serde(skip_deserializing)]
    pub diameters: Option<[f64; 2]>,
    /// How the error bars are estimated ([`ErrorBars`]).
    pub error_bars: ErrorBars,
    /// Replicates of the parametric bootstrap ([`ErrorBars::Bootstrap`]).
    pub bootstrap_replicates: usize,
    /// Seed of the bootstrap's random streams: the same seed gives the same error bars.
    pub bootstrap_seed: u64,
    /// Cross-section (unit of z squared, mm² for the experiment) the profiles average over: with the
    /// solid fractions and the diameters it counts the spheres the bootstrap moves. The pipeline's
    /// default is its box's LX·LY ([`FitParams::for_cross_section`]).
    pub cross_section: Option<f64>,
    /// The kernel the profiles were coarse-grained with (`rims profile --kernel`, the pipeline's
    /// `[profiles]`): the bootstrap coarse-grains its replicates alike. The pipeline sets it from
    /// its profiles.
    pub profile_kernel: crate::fields::KernelKind,
    /// Its width (unit of z; gaussian and lucy only).
    pub profile_width: Option<f64>,
    /// Where the solve starts from the first frame ([`InitialChoice`]).
    pub initial: InitialChoice,
}

/// Where a profile fit's solve starts. A layered packing binned is a sharp interface inside one
/// mixed bin; started from that bin's average spread flat over it, the model's early profiles are
/// wider than the data's and S_r comes out low (−0.44 % bias and 72 % coverage of its 2σ bars
/// over 40 seeds of the independent reference solver's cubic case).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InitialChoice {
    /// Layered where the first frame is one: every bin within [`LAYERED_TOLERANCE`] of a sharp
    /// interface (large below, small on top) at the height that holds the frame's small fraction;
    /// otherwise the measured bins.
    #[default]
    Auto,
    /// The first frame's bin averages, each flat over its bin.
    Measured,
    /// A sharp interface, large below and small on top, at the height that holds the first frame's
    /// small fraction, whatever the frame looks like.
    Layered,
}

/// Largest departure (in φ) of a first frame's bin from the binned sharp interface for `auto` to
/// take it as layered. A layered packing binned departs by 0 (its one mixed bin holds the mass the
/// interface's height is found from); a start mixed over two bins or more departs by the smaller
/// bin's mixing, and a start that is really mixed by far more.
pub const LAYERED_TOLERANCE: f64 = 0.1;

/// The start a profile fit solved from, as its record says.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct InitialRecord {
    /// `layered` or `measured`.
    pub kind: String,
    /// The first frame's small fraction Φ over the whole height (wall layers filled).
    pub phi: f64,
    /// The layered start's interface height (unit of z), where layered.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub interface: Option<f64>,
    /// The largest departure (in φ) of a first-frame bin from the binned sharp interface.
    pub departure: f64,
    /// Why this start: the setting, and for `auto` the departure against [`LAYERED_TOLERANCE`].
    pub why: String,
}

impl InitialRecord {
    /// One sentence for the CLI and the report.
    pub fn describe(&self) -> String {
        match self.interface {
            Some(z) => {
                format!(
                    "a sharp layered interface at z = {z:.2} (the table's unit of z, mm for rims's profiles; Φ = {:.4}; {})",
                    self.phi, self.why
                )
            }
            None => format!("the first frame's bins, each flat (Φ = {:.4}; {})", self.phi, self.why),
        }
    }
}

/// How a profile fit's error bars are estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ErrorBars {
    /// From the residuals alone: the sandwich estimator of [`Covariance::Sandwich`]. Blind to the
    /// spheres' coherent departure from their continuum, which the fit absorbs into S_r: on 20
    /// seeds of synthetic truth its 2σ bars held the imposed S_r in 50 % of them.
    Sandwich,
    /// Parametric bootstrap of the dynamics: the fitted model run on the experiment's own number of
    /// point particles from its first frame ([`crate::theory::particles::ParticleModel`]),
    /// coarse-grained like the measurement, each replicate refitted by a Gauss–Newton step from the
    /// optimum; σ the larger of the replicates' spread and the sandwich's. Needs the solid fractions
    /// in the table, the diameters and the cross-section; without them the sandwich is used and the
    /// record says why. The default: 95 % coverage of S_r on the same 20 seeds, at about 20× the
    /// cost of a fit (6 s instead of 0.3 s for 3,900 spheres over 60 cycles).
    #[default]
    Bootstrap,
}

/// The noise model of the profile fit: how the variance of a measured φ varies from bin to bin.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NoiseModel {
    /// Counting noise of bounded φ: Var φ ∝ φ(1 − φ)·v(φ)/ν, with ν = ν_s + ν_l the bin's solid
    /// fraction from the table and v(φ) = (1 − φ)v_s + φ·v_l the spheres' effective volumes, φ(1 − φ)
    /// floored at [`PHI_FLOOR`]; evaluated on a first, unweighted fit's model and used as the
    /// weights of a weighted least-squares fit. A table without ν columns is fitted unweighted.
    #[default]
    Counts,
    /// One variance for every bin: ordinary least squares.
    Constant,
}

/// The error model a fit used, as its record says: the weights and the covariance estimator.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ErrorModel {
    /// [`NoiseModel::Counts`] only where the table carried ν; otherwise constant.
    pub noise: NoiseModel,
    pub covariance: Covariance,
    /// The bootstrap's figures where [`Covariance::Bootstrap`] was used.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bootstrap: Option<BootstrapRecord>,
    /// Why a bootstrap that was asked for was not made (the sandwich's σ stand).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bootstrap_skipped: Option<String>,
}

/// What a parametric bootstrap of the dynamics found ([`ErrorBars::Bootstrap`]): relative 1σ of S_r
/// and D_r from the residuals (sandwich) and from the replicates' spread, and the replicates' mean
/// shift from the fitted values (relative; the estimator's bias under the particle model, reported,
/// not corrected).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BootstrapRecord {
    pub replicates: usize,
    pub seed: u64,
    /// Spheres moved per replicate, [small, large].
    pub spheres: [usize; 2],
    pub sr_rel_sigma_sandwich: f64,
    pub sr_rel_sigma_replicates: f64,
    pub dr_rel_sigma_sandwich: f64,
    pub dr_rel_sigma_replicates: f64,
    pub sr_rel_shift: f64,
    pub dr_rel_shift: f64,
}

impl ErrorModel {
    /// One sentence for the CLI and the report.
    pub fn describe(&self) -> String {
        let noise = match self.noise {
            _ if self.covariance == Covariance::GivenErrors => {
                "least squares weighted by each point's own 1σ"
            }
            NoiseModel::Counts => {
                "weighted least squares, Var φ ∝ φ(1 − φ)/N from the sphere counts (RSS of the weighted residuals)"
            }
            NoiseModel::Constant => "unweighted least squares (one variance for every bin)",
        };
        let cov = match self.covariance {
            Covariance::Independent => "σ for independent residuals",
            Covariance::GivenErrors => {
                "σ from the points' errors, widened by √(χ²/dof) where the scatter exceeds them"
            }
            Covariance::Sandwich => {
                "σ from a sandwich estimator allowing for residuals correlated along z and t"
            }
            Covariance::Bootstrap => {
                "σ the larger of a sandwich estimator's (residuals correlated along z and t) and a parametric \
                 bootstrap's of the fitted dynamics on the experiment's own number of spheres"
            }
        };
        let mut out = format!("{noise}; {cov}");
        if let Some(b) = &self.bootstrap {
            out += &format!(
                " ({} replicates of {} + {} spheres, seed {}: S_r ±{:.2} % replicates, ±{:.2} % sandwich; D_r ±{:.1} %, \
                 ±{:.1} %; replicates' mean shift S_r {:+.2} %, D_r {:+.1} %)",
                b.replicates,
                b.spheres[0],
                b.spheres[1],
                b.seed,
                100.0 * b.sr_rel_sigma_replicates,
                100.0 * b.sr_rel_sigma_sandwich,
                100.0 * b.dr_rel_sigma_replicates,
                100.0 * b.dr_rel_sigma_sandwich,
                100.0 * b.sr_rel_shift,
                100.0 * b.dr_rel_shift
            );
        }
        if let Some(why) = &self.bootstrap_skipped {
            out += &format!(" (no bootstrap: {why})");
        }
        out
    }
}

/// How the parameters' covariance was estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Covariance {
    /// σ̂²(JᵀJ)⁻¹: independent residuals (segregation times without errors; a singular sandwich).
    Independent,
    /// (JᵀJ)⁻¹ of residuals weighted by each point's own 1σ (segregation times with errors), scaled
    /// by χ²/dof only where that exceeds 1: the points' errors are taken as known, and a scatter
    /// beyond them widens the bars. (σ̂² from a handful of points, five in a campaign, is itself
    /// noisy: below 1 it shrank the bars with the luck of the draw, the demo campaign's κ by 0.44×.)
    /// The record's `noise` then says nothing of the weights (its variants are the profile fit's).
    GivenErrors,
    /// Sandwich allowing for residuals correlated along z and t ([`correlated_cov`]).
    Sandwich,
    /// The larger of the sandwich's σ and a parametric bootstrap's ([`ErrorBars::Bootstrap`]).
    Bootstrap,
}

/// φ(1 − φ) in the counting noise is floored at its value at this φ: bins at φ = 0 or 1 (a pure
/// layer, where the model's φ may be 10⁻⁶) would otherwise carry unbounded weight.
pub const PHI_FLOOR: f64 = 0.05;

impl Default for FitParams {
    fn default() -> Self {
        Self {
            model: ModelChoice::Auto,
            theta_max: PAPER_THETA_MAX_DEG,
            amplitude: None,
            fill_height: None,
            wall_margin: None,
            normalisation: Normalisation::Amplitude,
            refine: 4,
            max_iter: 60,
            noise: NoiseModel::Counts,
            diameters: None,
            error_bars: ErrorBars::default(),
            bootstrap_replicates: 40,
            bootstrap_seed: 1,
            cross_section: None,
            profile_kernel: crate::fields::KernelKind::default(),
            profile_width: None,
            initial: InitialChoice::default(),
        }
    }
}

/// Wall layers left out by default, in large diameters.
pub const WALL_MARGIN_DIAMETERS: f64 = 1.5;

impl FitParams {
    pub fn new(model: ModelChoice) -> Self {
        Self { model, ..Self::default() }
    }

    /// The default wall margin for these diameters (mm), unless one was given.
    pub fn for_diameters(mut self, diameters: [f64; 2]) -> Self {
        self.wall_margin.get_or_insert(WALL_MARGIN_DIAMETERS * diameters[1]);
        self.diameters.get_or_insert(diameters);
        self
    }

    /// The cross-section the profiles average over (unit of z²), unless one was given.
    pub fn for_cross_section(mut self, area: f64) -> Self {
        self.cross_section.get_or_insert(area);
        self
    }

    /// The kernel of the profiles made with `profiles` (a pipeline's own: it overrides any given).
    pub fn for_profiles(mut self, profiles: &crate::fields::ProfileParams) -> Self {
        self.profile_kernel = profiles.kernel;
        self.profile_width = profiles.width;
        self
    }

    /// A (unit of z) for a table whose top bin ends at `top`: the given amplitude, or h tan θ_max.
    pub fn amplitude_for(&self, top: f64) -> f64 {
        self.amplitude.unwrap_or_else(|| self.fill_height.unwrap_or(top) * self.theta_max.to_radians().tan())
    }

    pub fn validate(self) -> Result<FitSettings, Invalid> {
        settings::fraction("theta_max", self.theta_max / 90.0, true, false).map_err(|_| {
            Invalid::new("theta_max", format!("must be in (0, 90) degrees (got {})", self.theta_max))
        })?;
        if let Some(a) = self.amplitude {
            settings::positive("amplitude", a)?;
        }
        if let Some(h) = self.fill_height {
            settings::positive("fill_height", h)?;
        }
        if let Some(m) = self.wall_margin {
            settings::non_negative("wall_margin", m)?;
        }
        settings::at_least("refine", self.refine, 1)?;
        settings::at_least("max_iter", self.max_iter, 1)?;
        // Fewer replicates than this estimate a standard deviation to worse than ±25 %.
        settings::at_least("bootstrap_replicates", self.bootstrap_replicates, 8)?;
        // Each replicate is a run of the dynamics: beyond this a fit would run for hours.
        if self.bootstrap_replicates > MAX_REPLICATES {
            return Err(Invalid::new(
                "bootstrap_replicates",
                format!("must be at most {MAX_REPLICATES}, got {}", self.bootstrap_replicates),
            ));
        }
        if let Some(a) = self.cross_section {
            settings::positive("cross_section", a)?;
        }
        let kernel =
            self.profile_kernel.with_width(self.profile_width, ["profile_kernel", "profile_width"])?;
        Ok(FitSettings { p: self, kernel })
    }
}

/// Most replicates a bootstrap may ask for.
const MAX_REPLICATES: usize = 10_000;

/// Validated [`FitParams`].
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FitSettings {
    p: FitParams,
    #[serde(skip)]
    kernel: crate::fields::Kernel,
}

impl FitSettings {
    pub fn params(&self) -> &FitParams {
        &self.p
    }

    /// The profiles' kernel ([`FitParams::profile_kernel`]).
    pub fn profile_kernel(&self) -> crate::fields::Kernel {
        self.kernel
    }
}

/// Errors of the fits, naming the frame, height or parameter at fault.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    #[error("profiles: a wall margin of {margin} leaves no bulk bin between z = {bottom} and {top}")]
    NoBulk { margin: f64, bottom: f64, top: f64 },
    #[error("refine (solver cells per bin) must be ≥ 1")]
    Refine,
    #[error("profiles: need at least 2 frames (the first is the initial condition), found {0}")]
    TooFewFrames(usize),
    #[error("profiles: frame {frame} has no height bins")]
    EmptyFrame { frame: u32 },
    #[error("profiles: frame {frame}: heights are not evenly spaced (bin at z = {z}): a gap or an odd bin")]
    UnevenHeights { frame: u32, z: f64 },
    #[error("profiles: frame {frame} has other height bins than frame {first}")]
    HeightsDiffer { frame: u32, first: u32 },
    #[error("profiles: frame {frame} (the initial condition) has a gap: no phi at z = {z}")]
    Gap { frame: u32, z: f64 },
    #[error("profiles: frame {frame}, z = {z}: phi = {value} is outside [0, 1]")]
    PhiRange { frame: u32, z: f64, value: f64 },
    #[error("{what}: {n} data points cannot fix {k} parameters")]
    TooFewPoints { what: &'static str, n: usize, k: usize },
    #[error("segregation times: Φ = {0} must be inside (0, 1)")]
    TimesPhi(f64),
    #[error("segregation times: t_s = {0} cycles must be finite and > 0")]
    TimesValue(f64),
    #[error("segregation times: {name} must be finite and > 0, got {value}")]
    TimesSetting { name: &'static str, value: f64 },
    #[error("segregation time: no steady state within {0} cycles")]
    NotSteady(u32),
    #[error("solver: {0}")]
    Solve(#[from] SolveError),
}

/// A fitted value and its 1σ uncertainty.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    pub value: f64,
    pub sigma: f64,
}

/// One model fitted to the data.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelFit {
    pub kind: FluxKind,
    pub flux: Flux,
    pub sr: Estimate,
    pub dr: Estimate,
    /// κ for the cubic.
    pub kappa: Option<Estimate>,
    /// Sum of squared residuals and number of residuals.
    pub rss: f64,
    pub n: usize,
    /// Number of fitted parameters.
    pub k: usize,
    pub aic: f64,
    pub bic: f64,
    pub iterations: usize,
    pub errors: ErrorModel,
    /// Where a profile fit's solve started (none for segregation times).
    pub initial: Option<InitialRecord>,
}

/// A fitted parameter the data do not determine, and why: one record for the CLI's JSON, the
/// pipeline's `fit.json` and the report.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Undetermined {
    pub parameter: String,
    pub why: String,
}

impl Undetermined {
    fn new(parameter: &str, why: &str) -> Self {
        Self { parameter: parameter.into(), why: why.into() }
    }
}

impl ModelFit {
    /// κ more than two standard errors from 0 (false for the quadratic, or an undetermined κ).
    pub fn kappa_resolved(&self) -> bool {
        self.kappa.is_some_and(|k| k.sigma.is_finite() && k.value > 2.0 * k.sigma)
    }

    /// Parameters the data do not determine (a standard error as large as the value, or as the
    /// whole range of κ), with the reason, for the report to print instead of a number.
    pub fn undetermined(&self) -> Vec<Undetermined> {
        let mut out = Vec::new();
        let loose = |e: &Estimate| !e.sigma.is_finite() || e.sigma > e.value.abs();
        if loose(&self.sr) {
            out.push(Undetermined::new(
                "S_r",
                "its standard error exceeds its value: too few cycles or no mixed zone to follow",
            ));
        }
        if loose(&self.dr) {
            out.push(Undetermined::new(
                "D_r",
                "its standard error exceeds its value: the profiles do not resolve the interface's width",
            ));
        }
        if let Some(k) = self.kappa
            && (!k.sigma.is_finite() || k.sigma > 0.5)
        {
            out.push(Undetermined::new(
                "κ",
                "its standard error spans the range [0, 1): the profiles cannot tell the flux's asymmetry",
            ));
        }
        out
    }
}

/// All fitted models and the chosen one.
#[derive(Debug, Clone, PartialEq)]
pub struct FitReport {
    pub fits: Vec<ModelFit>,
    pub chosen: usize,
    /// The displacement amplitude A (unit of z) the fit worked with.
    pub amplitude: f64,
}

impl FitReport {
    pub fn best(&self) -> &ModelFit {
        &self.fits[self.chosen]
    }
}

/// Average a solution's snapshots over `bins` equal bins (cells must be a multiple of bins).
pub fn bin_solution(sol: &crate::theory::Solution, bins: usize) -> Vec<Vec<f64>> {
    let per = (sol.zhat.len() / bins).max(1);
    sol.phi.iter().map(|s| s.chunks(per).map(|c| c.iter().sum::<f64>() / c.len() as f64).collect()).collect()
}

/// The measured table reshaped for fitting.
struct Data {
    bins: usize,
    /// Domain height in ẑ.
    height_hat: f64,
    /// A, in the unit of z.
    amplitude: f64,
    /// The solve's start ([`InitialChoice`]) and its record.
    initial: Initial,
    start: InitialRecord,
    /// (cycles after the first frame, bin, φ).
    obs: Vec<(usize, usize, f64)>,
    /// The solid fraction ν_s + ν_l of each observation's bin, where every one is in the table.
    solids: Option<Vec<f64>>,
    /// Bin height, unit of z.
    dz: f64,
    last: usize,
    /// The first frame's [ν_s, ν_l] per bin, where every bin has them.
    first_nu: Option<Vec<[f64; 2]>>,
    /// The first and last bulk bins (outside the wall margin).
    bulk: (usize, usize),
}

fn prepare(table: &Profiles, s: &FitSettings) -> Result<Data, FitError> {
    let frames: Vec<(u32, &[crate::table::ProfileRow])> = table.frames().collect();
    if frames.len() < 2 {
        return Err(FitError::TooFewFrames(frames.len()));
    }
    let (first, rows0) = frames[0];
    let zs: Vec<f64> = rows0.iter().map(|r| r.z).collect();
    if zs.is_empty() {
        return Err(FitError::EmptyFrame { frame: first });
    }
    let dz = if zs.len() > 1 { zs[1] - zs[0] } else { 2.0 * zs[0] };
    if dz.is_nan() || dz <= 0.0 {
        return Err(FitError::UnevenHeights { frame: first, z: zs[0] });
    }
    for (i, &z) in zs.iter().enumerate() {
        if (z - (zs[0] + i as f64 * dz)).abs() > 1e-3 * dz {
            return Err(FitError::UnevenHeights { frame: first, z });
        }
    }
    let bottom = zs[0] - 0.5 * dz;
    let top = zs[zs.len() - 1] + 0.5 * dz;
    let a = s.p.amplitude_for(top);
    let m = s.p.wall_margin.unwrap_or(0.0);
    let bulk: Vec<bool> = zs.iter().map(|&z| z - bottom >= m && top - z >= m).collect();
    let (Some(first_bulk), Some(last_bulk)) = (bulk.iter().position(|&b| b), bulk.iter().rposition(|&b| b))
    else {
        return Err(FitError::NoBulk { margin: m, bottom, top });
    };
    let mut initial = Vec::with_capacity(zs.len());
    let mut obs = Vec::new();
    let mut solids = Vec::new();
    let mut last = 0;
    for &(frame, rows) in &frames {
        if rows.len() != zs.len() || rows.iter().zip(&zs).any(|(r, z)| (r.z - z).abs() > 1e-3 * dz) {
            return Err(FitError::HeightsDiffer { frame, first });
        }
        for (bin, r) in rows.iter().enumerate() {
            match r.phi {
                Some(v) if !(0.0..=1.0).contains(&v) => {
                    return Err(FitError::PhiRange { frame, z: r.z, value: v });
                }
                Some(v) if frame == first => initial.push(v),
                _ if frame != first && !bulk[bin] => {}
                Some(v) => {
                    let t = (frame - first) as usize;
                    obs.push((t, bin, v));
                    solids.push(r.nu_small.zip(r.nu_large).map(|(a, b)| a + b).filter(|n| *n > 0.0));
                    last = last.max(t);
                }
                None if frame == first => return Err(FitError::Gap { frame, z: r.z }),
                None => {}
            }
        }
    }
    fill_walls(&mut initial, (first_bulk, last_bulk));
    let (initial, start) = initial_condition(s.p.initial, &initial, bottom, dz);
    let solids = solids.into_iter().collect::<Option<Vec<f64>>>();
    let first_nu = rows0.iter().map(|r| Some([r.nu_small?, r.nu_large?])).collect::<Option<Vec<_>>>();
    Ok(Data {
        bins: zs.len(),
        height_hat: (top - bottom) / a,
        amplitude: a,
        initial,
        start,
        obs,
        solids,
        dz,
        last,
        first_nu,
        bulk: (first_bulk, last_bulk),
    })
}

/// The solver's start from a first frame's bins (wall layers filled, bottom first, `dz` high from
/// `bottom`) under `choice`, and its record.
fn initial_condition(choice: InitialChoice, bins: &[f64], bottom: f64, dz: f64) -> (Initial, InitialRecord) {
    let n = bins.len() as f64;
    let phi = (bins.iter().sum::<f64>() / n).clamp(0.0, 1.0);
    // The sharp interface binned as the solver lays it (small on top, at (1 − Φ) of the height).
    let sharp = crate::theory::solve::layered(phi, bins.len());
    let departure = bins.iter().zip(&sharp).map(|(v, s)| (v - s).abs()).fold(0.0, f64::max);
    let (layered, why) = match choice {
        InitialChoice::Layered => (true, "initial = layered".to_string()),
        InitialChoice::Measured => (false, "initial = measured".to_string()),
        InitialChoice::Auto if phi <= 0.0 || phi >= 1.0 => {
            (false, format!("auto: Φ = {phi}, one species only, nothing to layer"))
        }
        InitialChoice::Auto if departure <= LAYERED_TOLERANCE => (
            true,
            format!(
                "auto: every bin within {departure:.3} of it, at most {LAYERED_TOLERANCE} taken as layered"
            ),
        ),
        InitialChoice::Auto => (
            false,
            format!(
                "auto: a bin departs by {departure:.3} from a sharp interface, more than {LAYERED_TOLERANCE}"
            ),
        ),
    };
    let record = InitialRecord {
        kind: if layered { "layered" } else { "measured" }.into(),
        phi,
        interface: layered.then_some(bottom + (1.0 - phi) * n * dz),
        departure,
        why,
    };
    let initial = if layered { Initial::Layered { phi } } else { Initial::Profile(bins.to_vec()) };
    (initial, record)
}

/// The solver's start a profile fit of `table` under `s` solves from ([`InitialChoice`]): for
/// drawing the fitted model beside the data.
pub fn fit_start(table: &Profiles, s: &FitSettings) -> Result<Initial, FitError> {
    Ok(prepare(table, s)?.initial)
}

/// The initial profile in the wall layers takes the nearest bulk bin's value.
fn fill_walls(initial: &mut [f64], (first_bulk, last_bulk): (usize, usize)) {
    let (low, high) = (initial[first_bulk], initial[last_bulk]);
    initial[..first_bulk].fill(low);
    initial[last_bulk + 1..].fill(high);
}

/// Model parameters x = [ln S_r, ln D_r, κ] (κ only for the cubic) → flux and coefficients.
fn unpack(kind: FluxKind, norm: Normalisation, x: &[f64]) -> (Flux, f64, f64) {
    let flux = match kind {
        FluxKind::Quadratic => Flux::Quadratic,
        FluxKind::Cubic => {
            let k = x[2].clamp(0.0, KAPPA_MAX);
            Flux::Cubic { kappa: k, a: crate::theory::flux::a_kappa(k, norm), norm }
        }
    };
    (flux, x[0].exp(), x[1].exp())
}

const KAPPA_MAX: f64 = 0.995;

/// Largest step in ln S_r per iteration; the time step is fixed from it so the Jacobian sees a
/// smooth model (a CFL-chosen step would jump as S_r crosses step-count boundaries).
const MAX_LN_STEP: f64 = 0.5;

fn fixed_dt(flux_bound: f64, sr: f64, dz: f64) -> f64 {
    let dt = 0.45 * dz / (sr * MAX_LN_STEP.exp() * 1.01 * flux_bound);
    1.0 / (1.0 / dt.min(1.0)).ceil()
}

fn profile_residuals(
    d: &Data,
    s: &FitSettings,
    kind: FluxKind,
    x: &[f64],
    dt: f64,
) -> Result<Vec<f64>, FitError> {
    let m = model_values(d, s, kind, x, d.initial.clone(), dt)?;
    Ok(m.iter().zip(&d.obs).map(|(m, o)| m - o.2).collect())
}

/// The model's φ at every observation, solved from `initial`.
fn model_values(
    d: &Data,
    s: &FitSettings,
    kind: FluxKind,
    x: &[f64],
    initial: Initial,
    dt: f64,
) -> Result<Vec<f64>, FitError> {
    let (flux, sr, dr) = unpack(kind, s.p.normalisation, x);
    let mut p = SolveParams::new(flux, sr, dr, d.height_hat, 0.0, d.last as u32);
    p.cells = d.bins * s.p.refine;
    p.initial = initial;
    p.order = Order::Second(Limiter::VanLeer);
    p.max_dt = Some(dt);
    let settings = p.validate()?;
    let sol = crate::theory::solve::solve(&settings, &ProgressBar::hidden());
    let binned = bin_solution(&sol, d.bins);
    Ok(d.obs.iter().map(|&(t, b, _)| binned[t][b]).collect())
}

struct LmResult {
    x: Vec<f64>,
    rss: f64,
    n: usize,
    cov: Vec<Vec<f64>>,
    iterations: usize,
    /// Jacobian columns, residuals and (JᵀJ)⁻¹ at the optimum, for other error models.
    cols: Vec<Vec<f64>>,
    r: Vec<f64>,
    jtj_inv: Option<Vec<Vec<f64>>>,
}

/// Levenberg–Marquardt with a forward-difference Jacobian. `resid(x, dt)`; `dt_of(x)` fixes the
/// time step for one iteration; `bounds` clamps each parameter.
fn levenberg_marquardt(
    mut x: Vec<f64>,
    bounds: &[(f64, f64)],
    max_iter: usize,
    dt_of: impl Fn(&[f64]) -> f64,
    resid: impl Fn(&[f64], f64) -> Result<Vec<f64>, FitError>,
    bar: &ProgressBar,
) -> Result<LmResult, FitError> {
    let k = x.len();
    let sq = |r: &[f64]| r.iter().map(|v| v * v).sum::<f64>();
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let jac_at = |x: &[f64], dt: f64, r0: &[f64]| -> Result<Vec<Vec<f64>>, FitError> {
        let mut cols = Vec::with_capacity(k);
        for j in 0..k {
            let mut xp = x.to_vec();
            let mut h = 1e-5 * x[j].abs().max(1.0);
            if xp[j] + h > bounds[j].1 {
                h = -h;
            }
            xp[j] += h;
            let rp = resid(&xp, dt)?;
            cols.push(rp.iter().zip(r0).map(|(a, b)| (a - b) / h).collect::<Vec<f64>>());
        }
        Ok(cols)
    };
    let normal = |cols: &[Vec<f64>], r: &[f64]| {
        let jtj: Vec<Vec<f64>> = (0..k)
            .map(|a| (0..k).map(|b| cols[a].iter().zip(&cols[b]).map(|(p, q)| p * q).sum()).collect())
            .collect();
        let jtr: Vec<f64> = (0..k).map(|a| cols[a].iter().zip(r).map(|(p, q)| p * q).sum()).collect();
        (jtj, jtr)
    };
    loop {
        iterations += 1;
        bar.inc(1);
        let dt = dt_of(&x);
        let r = resid(&x, dt)?;
        let rss = sq(&r);
        let cols = jac_at(&x, dt, &r)?;
        let (jtj, jtr) = normal(&cols, &r);
        let mut improved = false;
        let mut step_small = false;
        for _ in 0..12 {
            let mut a = jtj.clone();
            for (i, row) in a.iter_mut().enumerate() {
                row[i] += lambda * jtj[i][i].max(1e-12);
            }
            let Some(mut delta) = crate::linalg::solve(a, jtr.iter().map(|v| -v).collect()) else {
                lambda *= 10.0;
                continue;
            };
            if delta[0].abs() > MAX_LN_STEP {
                let f = MAX_LN_STEP / delta[0].abs();
                delta.iter_mut().for_each(|d| *d *= f);
            }
            let xn: Vec<f64> =
                x.iter().zip(&delta).zip(bounds).map(|((v, d), (lo, hi))| (v + d).clamp(*lo, *hi)).collect();
            let rn = resid(&xn, dt)?;
            let rss_n = sq(&rn);
            if rss_n < rss {
                step_small =
                    x.iter().zip(&xn).all(|(a, b)| (a - b).abs() < 1e-7) || (rss - rss_n) < 1e-10 * rss;
                x = xn;
                lambda = (lambda * 0.3).max(1e-9);
                improved = true;
                break;
            }
            lambda *= 10.0;
        }
        if !improved || step_small || iterations >= max_iter {
            break;
        }
    }
    // Covariance at the optimum.
    let dt = dt_of(&x);
    let r = resid(&x, dt)?;
    let n = r.len();
    let rss = sq(&r);
    let cols = jac_at(&x, dt, &r)?;
    let (jtj, _) = normal(&cols, &r);
    let s2 = rss / (n - k) as f64;
    let jtj_inv = crate::linalg::inverse(&jtj);
    let cov = jtj_inv
        .as_ref()
        .map(|inv| inv.iter().map(|row| row.iter().map(|v| v * s2).collect()).collect())
        .unwrap_or_else(|| vec![vec![f64::INFINITY; k]; k]);
    Ok(LmResult { x, rss, n, cov, iterations, cols, r, jtj_inv })
}

/// Covariance of the parameters that allows for residuals correlated along z within a profile and
/// along t within a bin (the same spheres sit in a bin cycle after cycle; a misfit of the model runs
/// over neighbouring bins): the sandwich A⁻¹ M A⁻¹ with A = JᵀJ and M the sum of g_i g_jᵀ
/// (g_i = J_i r_i) over pairs of observations up to L frames and L bins apart, with product-Bartlett
/// weights (positive semi-definite), L = ⌈n^⅓⌉ of the frames and bins. With independent residuals it
/// is the usual σ̂²A⁻¹.
fn correlated_cov(
    obs: &[(usize, usize, f64)],
    cols: &[Vec<f64>],
    r: &[f64],
    inv: &[Vec<f64>],
) -> Option<Vec<Vec<f64>>> {
    let k = cols.len();
    let mut times: Vec<usize> = obs.iter().map(|o| o.0).collect();
    times.sort_unstable();
    times.dedup();
    let bins = obs.iter().map(|o| o.1).max()? + 1;
    let frames = times.len();
    let mut grid: Vec<Option<Vec<f64>>> = vec![None; frames * bins];
    for (i, &(t, b, _)) in obs.iter().enumerate() {
        let f = times.binary_search(&t).ok()?;
        grid[f * bins + b] = Some((0..k).map(|a| cols[a][i] * r[i]).collect());
    }
    let lag = |n: usize| (n as f64).cbrt().ceil() as isize;
    let (lt, lb) = (lag(frames), lag(bins));
    let mut meat = vec![vec![0.0; k]; k];
    for f in 0..frames as isize {
        for b in 0..bins as isize {
            let Some(gi) = &grid[(f * bins as isize + b) as usize] else { continue };
            for df in -lt..=lt {
                for db in -lb..=lb {
                    let (g, c) = (f + df, b + db);
                    if g < 0 || c < 0 || g >= frames as isize || c >= bins as isize {
                        continue;
                    }
                    let Some(gj) = &grid[(g * bins as isize + c) as usize] else { continue };
                    let w =
                        (1.0 - df.abs() as f64 / (lt + 1) as f64) * (1.0 - db.abs() as f64 / (lb + 1) as f64);
                    for a in 0..k {
                        for bb in 0..k {
                            meat[a][bb] += w * gi[a] * gj[bb];
                        }
                    }
                }
            }
        }
    }
    let mul = |x: &[Vec<f64>], y: &[Vec<f64>]| -> Vec<Vec<f64>> {
        (0..k).map(|a| (0..k).map(|b| (0..k).map(|c| x[a][c] * y[c][b]).sum()).collect()).collect()
    };
    Some(mul(&mul(inv, &meat), inv))
}

fn criteria(rss: f64, n: usize, k: usize) -> (f64, f64) {
    // Gaussian errors of unknown variance; a floor keeps ln finite for an exact fit.
    let base = n as f64 * (rss / n as f64).max(1e-300).ln();
    (base + 2.0 * k as f64, base + k as f64 * (n as f64).ln())
}

fn sigma(cov: &[Vec<f64>], i: usize) -> f64 {
    let v = cov[i][i];
    if v.is_finite() && v >= 0.0 { v.sqrt() } else { f64::INFINITY }
}

/// The solver's time step of a profile fit at x. One rule for both models (the cubic's larger
/// speed bound), so that at κ = 0 the two solve the same discrete equations and their RSS agree.
fn profile_dt(d: &Data, s: &FitSettings, x: &[f64]) -> f64 {
    fixed_dt(27.0 / 16.0, x[0].exp(), d.height_hat / (d.bins * s.p.refine) as f64)
}

/// x = [ln S_r, ln D_r, (κ)] of a fitted model.
fn params_of(f: &ModelFit) -> Vec<f64> {
    let mut x = vec![f.sr.value.ln(), f.dr.value.ln()];
    if let Some(k) = f.kappa {
        x.push(k.value);
    }
    x
}

/// How a fit starts: from the coarse grid, or from a given point (a fit of the same model with
/// other weights).
enum Start<'a> {
    Grid { nested: Option<&'a ModelFit> },
    At(Vec<f64>),
}

/// Fit one model with weights `w` (√ of 1/variance per observation, or none). From the grid,
/// `nested` is the quadratic's optimum, from which the cubic also starts (at κ = 0 the cubic is
/// the quadratic), so the cubic's RSS is never above the quadratic's.
fn fit_one(
    d: &Data,
    s: &FitSettings,
    kind: FluxKind,
    start: Start,
    w: Option<&[f64]>,
    bootstrap: bool,
    bar: &ProgressBar,
) -> Result<ModelFit, FitError> {
    let k = match kind {
        FluxKind::Quadratic => 2,
        FluxKind::Cubic => 3,
    };
    if d.obs.len() <= k {
        return Err(FitError::TooFewPoints { what: "profiles", n: d.obs.len(), k });
    }
    let dt_of = |x: &[f64]| profile_dt(d, s, x);
    let resid = |x: &[f64], dt: f64| {
        let mut r = profile_residuals(d, s, kind, x, dt)?;
        if let Some(w) = w {
            r.iter_mut().zip(w).for_each(|(r, w)| *r *= w);
        }
        Ok(r)
    };
    let bounds = [(-20.0, 3.0), (-30.0, 3.0), (0.0, KAPPA_MAX)];
    let mut lm = match start {
        Start::At(x) => levenberg_marquardt(x, &bounds[..k], s.p.max_iter, &dt_of, &resid, bar)?,
        Start::Grid { nested } => {
            // Coarse start: a grid in S_r and S_r/D_r (κ = ½), the best one seeds Levenberg–Marquardt.
            let mut start = vec![(0.01f64).ln(), (0.01f64 / 25.0).ln(), 0.5];
            let mut best = f64::INFINITY;
            for sr in [0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2] {
                for ratio in [5.0, 20.0, 80.0] {
                    let x = vec![f64::ln(sr), f64::ln(sr / ratio), 0.5];
                    let r = resid(&x[..k], dt_of(&x))?;
                    let rss: f64 = r.iter().map(|v| v * v).sum();
                    if rss < best {
                        best = rss;
                        start = x;
                    }
                }
            }
            start.truncate(k);
            let mut lm = levenberg_marquardt(start, &bounds[..k], s.p.max_iter, &dt_of, &resid, bar)?;
            if let (FluxKind::Cubic, Some(q)) = (kind, nested) {
                let from_q = vec![q.sr.value.ln(), q.dr.value.ln(), 0.0];
                let alt = levenberg_marquardt(from_q, &bounds[..k], s.p.max_iter, &dt_of, &resid, bar)?;
                if alt.rss < lm.rss {
                    lm = alt;
                }
            }
            lm
        }
    };
    // Over 20 seeds of synthetic truth (weighted fits) the independent-residual σ was under half the
    // seed-to-seed scatter (S_r 0.34 % against 0.79 %, D_r 1.6 % against 3.1 %), this one 0.57 % and
    // 3.0 %. Wider windows did not close S_r's gap: 6 frames 0.56 %, 8 bins 0.59 %, every frame
    // (clusters of whole bin histories) 0.45–0.48 % — what is missing is not residual correlation
    // the window cuts off (measured: 0.67, 0.19, −0.08 at 1, 2, 3 bins; 0.15, 0.04 at 1, 2 frames).
    let mut covariance = Covariance::Independent;
    if let Some(cov) = lm.jtj_inv.as_deref().and_then(|inv| correlated_cov(&d.obs, &lm.cols, &lm.r, inv)) {
        lm.cov = cov;
        covariance = Covariance::Sandwich;
    }
    let (flux, sr, dr) = unpack(kind, s.p.normalisation, &lm.x);
    let (aic, bic) = criteria(lm.rss, lm.n, k);
    let noise = if w.is_some() { NoiseModel::Counts } else { NoiseModel::Constant };
    let mut errors = ErrorModel { noise, covariance, bootstrap: None, bootstrap_skipped: None };
    let mut sig: Vec<f64> = (0..k).map(|i| sigma(&lm.cov, i)).collect();
    if bootstrap && s.p.error_bars == ErrorBars::Bootstrap {
        // A spread that is not a number (replicates whose refits all failed) is no bootstrap.
        let spread = bootstrap_spread(d, s, kind, &lm, w).and_then(|b| {
            if b.sd.iter().all(|v| v.is_finite()) {
                Ok(b)
            } else {
                Err("the replicates' refits gave no finite spread".to_string())
            }
        });
        match spread {
            Ok(b) => {
                errors.bootstrap = Some(BootstrapRecord {
                    replicates: s.p.bootstrap_replicates,
                    seed: s.p.bootstrap_seed,
                    spheres: b.spheres,
                    sr_rel_sigma_sandwich: sig[0],
                    sr_rel_sigma_replicates: b.sd[0],
                    dr_rel_sigma_sandwich: sig[1],
                    dr_rel_sigma_replicates: b.sd[1],
                    sr_rel_shift: b.mean[0].exp() - 1.0,
                    dr_rel_shift: b.mean[1].exp() - 1.0,
                });
                sig.iter_mut().zip(&b.sd).for_each(|(a, b)| *a = a.max(*b));
                errors.covariance = Covariance::Bootstrap;
            }
            Err(why) => errors.bootstrap_skipped = Some(why),
        }
    }
    Ok(ModelFit {
        kind,
        flux,
        sr: Estimate { value: sr, sigma: sr * sig[0] },
        dr: Estimate { value: dr, sigma: dr * sig[1] },
        kappa: (kind == FluxKind::Cubic).then(|| Estimate { value: flux.kappa(), sigma: sig[2] }),
        rss: lm.rss,
        n: lm.n,
        k,
        aic,
        bic,
        iterations: lm.iterations,
        errors,
        initial: Some(d.start.clone()),
    })
}

/// The parametric bootstrap's replicates of a fit, each as the shift of its refit from the
/// fitted x = [ln S_r, ln D_r, (κ)]: mean and standard deviation per parameter.
struct Spread {
    mean: Vec<f64>,
    sd: Vec<f64>,
    spheres: [usize; 2],
}

/// [`ErrorBars::Bootstrap`] for the fit `lm` of model `kind`: the fitted model's dynamics replicated
/// on the experiment's spheres ([`ParticleModel`]), each replicate's profiles refitted with the
/// measured fit's weights. A refit is one Gauss–Newton step from the optimum, Δx = −(JᵀJ)⁻¹Jᵀr, with
/// the optimum's Jacobian and r the weighted residuals of the replicate against the model solved from
/// the replicate's own first frame (as the measured fit solves from its own): the replicates move x
/// by about a σ, where the model is close to linear, and a full fit per replicate would cost a fit
/// each. `Err` says why no bootstrap could be made.
fn bootstrap_spread(
    d: &Data,
    s: &FitSettings,
    kind: FluxKind,
    lm: &LmResult,
    w: Option<&[f64]>,
) -> Result<Spread, String> {
    use crate::theory::particles::ParticleModel;
    let first = d
        .first_nu
        .as_deref()
        .ok_or("the table has no solid fractions (nu_small, nu_large) to count the spheres from")?;
    let diameters = s.p.diameters.ok_or("no diameters to count the spheres with (--diameters DS,DL)")?;
    let area = s.p.cross_section.ok_or("no cross-section to count the spheres over (--cross-section)")?;
    let inv = lm.jtj_inv.as_ref().ok_or("a singular Jacobian")?;
    let (flux, sr, dr) = unpack(kind, s.p.normalisation, &lm.x);
    let mut times: Vec<usize> = d.obs.iter().map(|o| o.0).collect();
    times.sort_unstable();
    times.dedup();
    let model = ParticleModel {
        flux,
        sr,
        dr,
        amplitude: d.amplitude,
        dz: d.dz,
        refine: s.p.refine,
        radii: [0.5 * diameters[0], 0.5 * diameters[1]],
        area,
        kernel: s.profile_kernel(),
        first,
        times: &times,
    };
    let reps = model.replicate(s.p.bootstrap_replicates, s.p.bootstrap_seed).map_err(|e| e.to_string())?;
    let mut initial = fill_nearest(&reps.start);
    fill_walls(&mut initial, d.bulk);
    // The replicates' spheres start spread evenly through each bin of the first frame (a layered
    // frame's mixed bin too), so the model they are compared with starts from those bins, flat,
    // whatever start the measured fit took: a sharp start here would shift every replicate alike
    // and skew the replicates' mean shift the record reports as the estimator's bias.
    let m = model_values(d, s, kind, &lm.x, Initial::Profile(initial), profile_dt(d, s, &lm.x))
        .map_err(|e| e.to_string())?;
    let k = lm.x.len();
    let at: Vec<usize> = d.obs.iter().map(|o| times.binary_search(&o.0).unwrap_or(0)).collect();
    let shifts: Vec<Vec<f64>> = reps
        .runs
        .iter()
        .map(|run| {
            let r: Vec<f64> = d
                .obs
                .iter()
                .enumerate()
                .map(|(i, &(_, b, _))| run[at[i]][b].map_or(0.0, |y| (m[i] - y) * w.map_or(1.0, |w| w[i])))
                .collect();
            let g: Vec<f64> = (0..k).map(|a| lm.cols[a].iter().zip(&r).map(|(j, r)| j * r).sum()).collect();
            (0..k).map(|a| -(0..k).map(|c| inv[a][c] * g[c]).sum::<f64>()).collect()
        })
        .collect();
    let n = shifts.len() as f64;
    let mean: Vec<f64> = (0..k).map(|a| shifts.iter().map(|x| x[a]).sum::<f64>() / n).collect();
    let sd = (0..k)
        .map(|a| (shifts.iter().map(|x| (x[a] - mean[a]).powi(2)).sum::<f64>() / (n - 1.0)).sqrt())
        .collect();
    Ok(Spread { mean, sd, spheres: reps.spheres })
}

/// φ per bin with bins that have none taking the nearest defined value (0.5 when none is).
fn fill_nearest(phi: &[Option<f64>]) -> Vec<f64> {
    let defined: Vec<(usize, f64)> = phi.iter().enumerate().filter_map(|(i, p)| p.map(|v| (i, v))).collect();
    (0..phi.len()).map(|i| defined.iter().min_by_key(|(j, _)| j.abs_diff(i)).map_or(0.5, |d| d.1)).collect()
}

/// A sphere's effective volume in the counting noise of a bin `dz` high: the mean of its volume
/// inside the bin, weighted by that volume, over a uniformly placed centre (E[c²]/E[c]): the
/// sphere's volume for bins taller than it, ≈ 0.8 π r² dz for thinner ones.
fn effective_volume(r: f64, dz: f64) -> f64 {
    let inside = |u: f64| {
        let cum = |z: f64| {
            let t = (z - u).clamp(-r, r);
            std::f64::consts::PI * (r * r * t - t * t * t / 3.0)
        };
        cum(0.5 * dz) - cum(-0.5 * dz)
    };
    let (half, n) = (r + 0.5 * dz, 400);
    let h = 2.0 * half / n as f64;
    let (mut c1, mut c2) = (0.0, 0.0);
    for i in 0..n {
        let c = inside(-half + (i as f64 + 0.5) * h);
        c1 += c;
        c2 += c * c;
    }
    c2 / c1
}

/// √(1/Var φ) per observation under the counting noise ([`NoiseModel::Counts`]), at the model's φ
/// `model` (normalised to a mean weight of 1); `None` when the table has no solid fractions.
fn count_weights(d: &Data, s: &FitSettings, model: &[f64]) -> Option<Vec<f64>> {
    let solids = d.solids.as_ref()?;
    // Only the two sizes' ratio matters: the scale of the variance is estimated from the residuals.
    let (vs, vl) = match s.p.diameters {
        Some([ds, dl]) => (1.0, effective_volume(0.5 * dl, d.dz) / effective_volume(0.5 * ds, d.dz)),
        None => (1.0, 1.0),
    };
    let floor = PHI_FLOOR * (1.0 - PHI_FLOOR);
    let var: Vec<f64> = model
        .iter()
        .zip(solids)
        .map(|(&m, &nu)| {
            let m = m.clamp(0.0, 1.0);
            (m * (1.0 - m)).max(floor) * ((1.0 - m) * vs + m * vl) / nu
        })
        .collect();
    let mean_w = var.iter().map(|v| 1.0 / v).sum::<f64>() / var.len() as f64;
    Some(var.iter().map(|v| (1.0 / (v * mean_w)).sqrt()).collect())
}

/// The rule of [`FitReport::chosen`]: the cubic only with BIC lower by more than this.
pub const BIC_MARGIN: f64 = 2.0;

/// One fitted model as written out: the one record of `rims fit --json` (the chosen model's fields
/// at the top level, every model under `candidates`), the Python package's `fit` and the pipeline's
/// `fit.json` (`fits`). `kappa` is null for the quadratic (it has no κ); a non-finite σ (singular
/// Jacobian) prints as null, and such a record does not read back: the pipeline then fits again
/// (cheap, and the same report; read back as NaN it would print NaN where the first run said inf).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModelRecord {
    pub model: FluxKind,
    pub sr: f64,
    pub sr_sigma: f64,
    pub dr: f64,
    pub dr_sigma: f64,
    pub kappa: Option<f64>,
    pub kappa_sigma: Option<f64>,
    pub rss: f64,
    pub n: usize,
    pub aic: f64,
    pub bic: f64,
    pub iterations: usize,
    /// Parameters the data do not determine, each with the reason ([`ModelFit::undetermined`]).
    #[serde(default)]
    pub undetermined: Vec<Undetermined>,
    /// The noise model and covariance estimator behind the σ (absent in records of older fits).
    #[serde(default)]
    pub error_model: Option<ErrorModel>,
    /// Where a profile fit's solve started (absent for segregation times and older records).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial: Option<InitialRecord>,
}

impl From<&ModelFit> for ModelRecord {
    fn from(f: &ModelFit) -> Self {
        Self {
            model: f.kind,
            sr: f.sr.value,
            sr_sigma: f.sr.sigma,
            dr: f.dr.value,
            dr_sigma: f.dr.sigma,
            kappa: f.kappa.map(|k| k.value),
            kappa_sigma: f.kappa.map(|k| k.sigma),
            rss: f.rss,
            n: f.n,
            aic: f.aic,
            bic: f.bic,
            iterations: f.iterations,
            undetermined: f.undetermined(),
            error_model: Some(f.errors.clone()),
            initial: f.initial.clone(),
        }
    }
}

impl ModelRecord {
    pub fn sr_estimate(&self) -> Estimate {
        Estimate { value: self.sr, sigma: self.sr_sigma }
    }
}

/// The displacement statistics' S_r ([`DriftEstimate`]) as written out, with whether it disagrees
/// with the profile fit's beyond their errors ([`estimates_disagree`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DriftRecord {
    #[serde(flatten)]
    pub estimate: DriftEstimate,
    #[serde(default)]
    pub disagrees: bool,
}

impl DriftRecord {
    pub fn new(profile: &Estimate, estimate: DriftEstimate) -> Self {
        Self { estimate, disagrees: estimates_disagree(profile, &estimate) }
    }
}

/// The JSON object of `rims fit --json` (and of the Python package's `fit`): the chosen model's
/// [`ModelRecord`] fields, every model tried under `candidates`, and with the displacement
/// statistics' estimate `drift` (`sr, sr_sigma, chi2_red, bins, disagrees`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FitRecord {
    #[serde(flatten)]
    pub chosen: ModelRecord,
    pub candidates: Vec<ModelRecord>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub drift: Option<DriftRecord>,
}

/// [`FitRecord`] of a fit as JSON.
pub fn report_json(best: &ModelFit, fits: &[ModelFit], drift: Option<&DriftEstimate>) -> serde_json::Value {
    let record = FitRecord {
        chosen: best.into(),
        candidates: fits.iter().map(ModelRecord::from).collect(),
        drift: drift.map(|d| DriftRecord::new(&best.sr, *d)),
    };
    serde_json::to_value(record).unwrap_or_default()
}

/// Fit the chosen model(s) to a profiles table (the first frame is the initial condition).
pub fn fit_profiles(table: &Profiles, s: &FitSettings, bar: &ProgressBar) -> Result<FitReport, FitError> {
    let d = prepare(table, s)?;
    // `kinds` lists the quadratic first: the cubic starts from its optimum too.
    let kinds = s.p.model.kinds();
    // The counting noise's weights come from the model's φ, not the data's (a bin that happens to
    // read φ = 0 would take the floor's weight): an unweighted fit first, its model then weighs
    // every model's fit alike, so their RSS, AIC and BIC compare.
    let mut first = None;
    let weights = match (s.p.noise, &d.solids) {
        (NoiseModel::Counts, Some(_)) => {
            let f = fit_one(&d, s, kinds[0], Start::Grid { nested: None }, None, false, bar)?;
            let x = params_of(&f);
            let r = profile_residuals(&d, s, f.kind, &x, profile_dt(&d, s, &x))?;
            let model: Vec<f64> = r.iter().zip(&d.obs).map(|(r, o)| r + o.2).collect();
            first = Some(f);
            count_weights(&d, s, &model)
        }
        _ => None,
    };
    let mut fits: Vec<ModelFit> = Vec::with_capacity(kinds.len());
    for &k in kinds {
        let start = match &first {
            Some(f) if f.kind == k => Start::At(params_of(f)),
            _ => Start::Grid { nested: fits.iter().find(|f| f.kind == FluxKind::Quadratic) },
        };
        let fit = fit_one(&d, s, k, start, weights.as_deref(), true, bar)?;
        fits.push(fit);
    }
    Ok(FitReport { chosen: choose(&fits), fits, amplitude: d.amplitude })
}

/// The model [`FitReport::chosen`] takes among `fits` (profiles or segregation times alike): the
/// cubic only where κ is resolved and the BIC prefers it by more than [`BIC_MARGIN`].
pub fn choose(fits: &[ModelFit]) -> usize {
    let q = fits.iter().position(|f| f.kind == FluxKind::Quadratic);
    let c = fits.iter().position(|f| f.kind == FluxKind::Cubic);
    match (q, c) {
        // The cubic only where κ is told apart from 0 (the quadratic is the cubic at κ = 0) and the
        // criterion prefers it.
        (Some(q), Some(c)) if fits[c].bic < fits[q].bic - BIC_MARGIN && fits[c].kappa_resolved() => c,
        (Some(q), _) => q,
        _ => 0,
    }
}

// ------------------------------------------------------------ a second estimator

/// S_r read from the displacement statistics instead of the profiles: the mean per-cycle Δz of each
/// species in bins of local φ (`rims stats`'s `mean_dz_phi.csv`) against the kinematics
/// Δz_s = −A S_r F(φ)/φ, Δz_l = +A S_r F(φ)/(1 − φ) of a given flux (κ held). The model is linear
/// in S_r, so this is a weighted least-squares line through the origin, weights 1/sem²; its error
/// is scaled up by √χ²_red when the bins scatter more than their standard errors say.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DriftEstimate {
    pub sr: f64,
    pub sr_sigma: f64,
    /// χ² per degree of freedom of the line (1 when the bins scatter as their errors say).
    pub chi2_red: f64,
    /// φ bins used.
    pub bins: usize,
}

/// [`DriftEstimate`] from `(species, φ̄, ⟨Δz⟩ mm per cycle, its standard error)` per bin; bins without
/// an error or with φ̄ at 0 or 1 (no mixing) are left out. `None` with fewer than two bins.
pub fn drift_estimate(
    bins: &[(crate::table::Species, f64, f64, Option<f64>)],
    flux: Flux,
    amplitude: f64,
) -> Option<DriftEstimate> {
    let (mut sgm, mut sgg, mut smm, mut n) = (0.0, 0.0, 0.0, 0usize);
    for &(species, phi, m, sem) in bins {
        let Some(e) = sem.filter(|e| e.is_finite() && *e > 0.0) else { continue };
        if !(phi > 0.0 && phi < 1.0) || !m.is_finite() {
            continue;
        }
        let g = amplitude * flux.dz(species, 1.0, phi);
        let w = 1.0 / (e * e);
        sgm += w * g * m;
        sgg += w * g * g;
        smm += w * m * m;
        n += 1;
    }
    if n < 2 || sgg <= 0.0 {
        return None;
    }
    let sr = sgm / sgg;
    let chi2 = (smm - 2.0 * sr * sgm + sr * sr * sgg).max(0.0);
    let chi2_red = chi2 / (n - 1) as f64;
    let sr_sigma = (chi2_red.max(1.0) / sgg).sqrt();
    Some(DriftEstimate { sr, sr_sigma, chi2_red, bins: n })
}

/// Whether the profile fit's S_r and the displacement statistics' disagree beyond their errors
/// (more than 2σ of the difference).
pub fn estimates_disagree(profile: &Estimate, drift: &DriftEstimate) -> bool {
    let s = (profile.sigma.powi(2) + drift.sr_sigma.powi(2)).sqrt();
    (profile.value - drift.sr).abs() > 2.0 * s
}

/// The warning the CLI and the pipeline report give when [`estimates_disagree`]; `None` otherwise.
pub fn disagreement(profile: &Estimate, drift: &DriftEstimate) -> Option<String> {
    estimates_disagree(profile, drift).then(|| {
        format!(
            "S_r from the profiles ({:.5} ± {:.1e}) and from the displacement statistics ({:.5} ± {:.1e}) \
             disagree beyond their errors: the kinematics are not the model's (check the wall margin, the \
             flux, θ_max) or the error bars are too narrow; publish neither without finding out why",
            profile.value, profile.sigma, drift.sr, drift.sr_sigma
        )
    })
}

// ------------------------------------------------------------ segregation times

/// Raw settings for segregation-time predictions and fits.
#[derive(Debug, Clone, PartialEq)]
pub struct TimesFitParams {
    pub kind: FluxKind,
    pub norm: Normalisation,
    /// S_r/D_r, held fixed (the times alone hardly separate S_r from D_r).
    pub ratio: f64,
    /// Domain height Ĥ = h/A = 1/tan θ_max.
    pub height_hat: f64,
    pub cells: usize,
    /// t_s: the last time either species' centre of mass is farther than `tol` × its total travel
    /// from its final value.
    pub tol: f64,
    pub max_iter: usize,
}

impl TimesFitParams {
    pub fn new(kind: FluxKind, ratio: f64, height_hat: f64) -> Self {
        Self { kind, norm: Normalisation::Amplitude, ratio, height_hat, cells: 100, tol: 0.05, max_iter: 40 }
    }
    pub fn validate(self) -> Result<TimesFitSettings, FitError> {
        for (name, value) in [("ratio", self.ratio), ("height_hat", self.height_hat), ("tol", self.tol)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(FitError::TimesSetting { name, value });
            }
        }
        if self.tol >= 1.0 {
            return Err(FitError::TimesSetting { name: "tol", value: self.tol });
        }
        if self.cells < 2 {
            return Err(FitError::TimesSetting { name: "cells", value: self.cells as f64 });
        }
        Ok(TimesFitSettings { p: self })
    }
}

/// Validated [`TimesFitParams`].
#[derive(Debug, Clone, PartialEq)]
pub struct TimesFitSettings {
    p: TimesFitParams,
}

impl TimesFitSettings {
    pub fn params(&self) -> &TimesFitParams {
        &self.p
    }
}

/// Segregation time (cycles) from the layered start at global fraction `phi`.
fn segregation_time(
    phi: f64,
    flux: &Flux,
    sr: f64,
    s: &TimesFitParams,
    dt: Option<f64>,
) -> Result<f64, FitError> {
    if !(phi > 0.0 && phi < 1.0) {
        return Err(FitError::TimesPhi(phi));
    }
    let dr = sr / s.ratio;
    // Long enough for the inviscid complete-segregation time several times over.
    let tc = (1.0 + 2.0 * (phi * (1.0 - phi)).sqrt()) * s.height_hat
        / (sr * flux.amplitude_constant() * (1.0 - flux.kappa()).max(0.05));
    let cycles = (6.0 * tc).ceil().min(1e7) as u32;
    let mut p = SolveParams::new(*flux, sr, dr, s.height_hat, phi, cycles);
    p.cells = s.cells;
    p.order = Order::Second(Limiter::VanLeer);
    p.max_dt = dt;
    let settings: SolveSettings = p.validate()?;
    let dz = settings.dz();
    let mut track: Vec<(f64, f64, f64)> = Vec::new();
    let sol = solve_observed(&settings, &ProgressBar::hidden(), |t, phi| {
        let (mut ms, mut ml, mut zs, mut zl) = (0.0, 0.0, 0.0, 0.0);
        for (i, &v) in phi.iter().enumerate() {
            let z = (i as f64 + 0.5) * dz;
            ms += v;
            ml += 1.0 - v;
            zs += z * v;
            zl += z * (1.0 - v);
        }
        track.push((t, zs / ms, zl / ml));
    });
    let n = sol.phi.len();
    let change: f64 =
        sol.phi[n - 1].iter().zip(&sol.phi[n - 2]).map(|(a, b)| (a - b).abs()).sum::<f64>() * dz;
    if change > 1e-6 {
        return Err(FitError::NotSteady(cycles));
    }
    let (_, zs_end, zl_end) = track[track.len() - 1];
    let (_, zs0, zl0) = track[0];
    let (tol_s, tol_l) = (s.tol * (zs0 - zs_end).abs(), s.tol * (zl0 - zl_end).abs());
    let outside = |&(_, zs, zl): &(f64, f64, f64)| (zs - zs_end).abs() > tol_s || (zl - zl_end).abs() > tol_l;
    // Last sample still outside the band; interpolate the crossing with the next one.
    let Some(i) = track.iter().rposition(outside) else { return Ok(0.0) };
    let (t0, zs_a, zl_a) = track[i];
    let (t1, zs_b, zl_b) = track[(i + 1).min(track.len() - 1)];
    let f = band_entry(zs_a, zs_b, zs_end, tol_s).max(band_entry(zl_a, zl_b, zl_end, tol_l));
    Ok(t0 + f * (t1 - t0))
}

/// The fraction of a step from a to b at which |z − end| falls to `band`, linearly interpolated (0
/// when the step does not enter the band): the crossing time of a segregation time between samples.
pub fn band_entry(a: f64, b: f64, end: f64, band: f64) -> f64 {
    let (da, db) = ((a - end).abs() - band, (b - end).abs() - band);
    if da > 0.0 && db <= 0.0 && da - db > 0.0 { da / (da - db) } else { 0.0 }
}

/// Predicted segregation times (cycles) for each Φ at S_r, with D_r = S_r/ratio.
pub fn segregation_times(
    phis: &[f64],
    flux: &Flux,
    sr: f64,
    s: &TimesFitSettings,
) -> Result<Vec<f64>, FitError> {
    if !(sr.is_finite() && sr > 0.0) {
        return Err(FitError::TimesSetting { name: "sr", value: sr });
    }
    phis.iter().map(|&phi| segregation_time(phi, flux, sr, &s.p, None)).collect()
}

/// Fit S_r (and κ for the cubic) to measured (Φ, t̂_s) pairs at the fixed S_r/D_r; with `errors`
/// (each time's 1σ, cycles) each residual is weighted by its error.
pub fn fit_segregation_times(
    data: &[(f64, f64)],
    errors: Option<&[f64]>,
    s: &TimesFitSettings,
    bar: &ProgressBar,
) -> Result<ModelFit, FitError> {
    if let Some(e) = errors
        && (e.len() != data.len() || e.iter().any(|v| !(v.is_finite() && *v > 0.0)))
    {
        return Err(FitError::TimesSetting {
            name: "sigma",
            value: e.iter().copied().fold(f64::NAN, f64::min),
        });
    }
    for &(phi, t) in data {
        if !(phi > 0.0 && phi < 1.0) {
            return Err(FitError::TimesPhi(phi));
        }
        if !(t.is_finite() && t > 0.0) {
            return Err(FitError::TimesValue(t));
        }
    }
    let p = &s.p;
    let k = if p.kind == FluxKind::Cubic { 2 } else { 1 };
    if data.len() <= k {
        return Err(FitError::TooFewPoints { what: "segregation times", n: data.len(), k });
    }
    let flux_of = |x: &[f64]| match p.kind {
        FluxKind::Quadratic => Flux::Quadratic,
        FluxKind::Cubic => {
            let kk = x[1].clamp(0.0, KAPPA_MAX);
            Flux::Cubic { kappa: kk, a: crate::theory::flux::a_kappa(kk, p.norm), norm: p.norm }
        }
    };
    let dz = p.height_hat / p.cells as f64;
    let dt_of = |x: &[f64]| fixed_dt(27.0 / 16.0, x[0].exp(), dz);
    let resid = |x: &[f64], dt: f64| -> Result<Vec<f64>, FitError> {
        let flux = flux_of(x);
        data.iter()
            .enumerate()
            .map(|(i, &(phi, t))| {
                let w = errors.map_or(1.0, |e| e[i]);
                Ok((segregation_time(phi, &flux, x[0].exp(), p, Some(dt))? - t) / w)
            })
            .collect()
    };
    // Start: S_r from the inviscid quadratic t̃_c at the middle point, κ = ½.
    let (phi_m, t_m) = data[data.len() / 2];
    let sr0 = (1.0 + 2.0 * (phi_m * (1.0 - phi_m)).sqrt()) * p.height_hat / t_m;
    let mut x0 = vec![sr0.ln()];
    if k == 2 {
        x0.push(0.5);
    }
    let bounds = [(-20.0, 3.0), (0.0, KAPPA_MAX)];
    let mut lm = levenberg_marquardt(x0, &bounds[..k], p.max_iter, dt_of, resid, bar)?;
    let (covariance, (aic, bic)) = match errors {
        Some(_) => {
            // A singular JᵀJ keeps the optimiser's infinite covariance.
            if let Some(inv) = &lm.jtj_inv {
                let scale = (lm.rss / (lm.n - k) as f64).max(1.0);
                lm.cov = inv.iter().map(|row| row.iter().map(|v| v * scale).collect()).collect();
            }
            // With the errors known, −2 ln L is χ² itself (up to a constant), not n ln(RSS/n).
            (Covariance::GivenErrors, (lm.rss + 2.0 * k as f64, lm.rss + k as f64 * (lm.n as f64).ln()))
        }
        None => (Covariance::Independent, criteria(lm.rss, lm.n, k)),
    };
    let flux = flux_of(&lm.x);
    let sr = lm.x[0].exp();
    let dr = sr / p.ratio;
    let sig_sr = sr * sigma(&lm.cov, 0);
    Ok(ModelFit {
        kind: p.kind,
        flux,
        sr: Estimate { value: sr, sigma: sig_sr },
        dr: Estimate { value: dr, sigma: sig_sr / p.ratio },
        kappa: (k == 2).then(|| Estimate { value: flux.kappa(), sigma: sigma(&lm.cov, 1) }),
        rss: lm.rss,
        n: lm.n,
        k,
        aic,
        bic,
        iterations: lm.iterations,
        errors: ErrorModel {
            noise: NoiseModel::Constant,
            covariance,
            bootstrap: None,
            bootstrap_skipped: None,
        },
        initial: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drift_estimate_recovers_the_rate_and_flags_disagreement() {
        use crate::table::Species;
        // Bins on the quadratic law at S_r = 0.05, A = 20 mm, with ±1 sem of alternating sign.
        let (sr, a, sem) = (0.05, 20.0, 0.01);
        let f = Flux::Quadratic;
        let bins: Vec<_> = (1..10)
            .flat_map(|i| {
                let phi = i as f64 / 10.0;
                let e = if i % 2 == 0 { sem } else { -sem };
                [
                    (Species::Small, phi, a * f.dz_small(sr, phi) + e, Some(sem)),
                    (Species::Large, phi, a * f.dz_large(sr, phi) - e, Some(sem)),
                ]
            })
            .chain([(Species::Small, 1.0, 5.0, Some(sem)), (Species::Large, 0.3, 9.0, None)])
            .collect();
        let d = drift_estimate(&bins, f, a).unwrap();
        assert_eq!(d.bins, 18, "φ = 1 and a bin without an error are left out");
        assert!((d.sr - sr).abs() < 3.0 * d.sr_sigma && d.sr_sigma < 0.01 * sr, "{d:?}");
        assert!((d.chi2_red - 1.0).abs() < 0.2, "{d:?}");
        assert!(!estimates_disagree(&Estimate { value: sr, sigma: 0.001 }, &d));
        assert!(estimates_disagree(&Estimate { value: 0.8 * sr, sigma: 0.001 }, &d));
        assert!(drift_estimate(&bins[..1], f, a).is_none());
    }

    #[test]
    fn effective_volume_is_the_sphere_in_tall_bins_and_a_disc_in_thin_ones() {
        let r: f64 = 2.0;
        let v = 4.0 / 3.0 * std::f64::consts::PI * r.powi(3);
        assert!((effective_volume(r, 1000.0) / v - 1.0).abs() < 0.01);
        let thin = 0.01;
        assert!((effective_volume(r, thin) / (0.8 * std::f64::consts::PI * r * r * thin) - 1.0).abs() < 0.01);
    }

    #[test]
    fn a_binned_layered_frame_starts_sharp_and_a_smeared_one_as_measured() {
        // 10 bins of 2 mm from z = 0, Φ = 0.35: the interface at 13 mm cuts bin 6 in half.
        let layered = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 1.0, 1.0, 1.0];
        let (init, rec) = initial_condition(InitialChoice::Auto, &layered, 0.0, 2.0);
        assert_eq!(init, Initial::Layered { phi: 0.35 });
        assert_eq!(rec.kind, "layered");
        assert!((rec.interface.unwrap() - 13.0).abs() < 1e-12 && rec.departure < 1e-12, "{rec:?}");
        // The same mass mixed over two bins departs by 0.25 from the sharp interface.
        let smeared = [0.0, 0.0, 0.0, 0.0, 0.0, 0.25, 0.25, 1.0, 1.0, 1.0];
        let (init, rec) = initial_condition(InitialChoice::Auto, &smeared, 0.0, 2.0);
        assert_eq!(init, Initial::Profile(smeared.to_vec()));
        assert!(rec.interface.is_none() && (rec.departure - 0.25).abs() < 1e-12, "{rec:?}");
        // Each setting overrides what the frame looks like; a uniform frame is not layered.
        assert_eq!(
            initial_condition(InitialChoice::Layered, &smeared, 0.0, 2.0).0,
            Initial::Layered { phi: 0.35 }
        );
        let measured = initial_condition(InitialChoice::Measured, &layered, 0.0, 2.0).0;
        assert_eq!(measured, Initial::Profile(layered.to_vec()));
        let uniform = initial_condition(InitialChoice::Auto, &[0.5; 4], 0.0, 1.0).1;
        assert!(uniform.kind == "measured" && (uniform.departure - 0.5).abs() < 1e-12, "{uniform:?}");
        assert_eq!(initial_condition(InitialChoice::Auto, &[0.0; 4], 0.0, 1.0).1.kind, "measured");
    }

    #[test]
    fn bic_prefers_fewer_parameters_at_equal_fit() {
        let (_, b2) = criteria(1.0, 100, 2);
        let (_, b3) = criteria(1.0, 100, 3);
        assert!(b2 < b3);
    }
}
