//! `rims fit`: S_r, D_r (and κ) fitted to a profiles table, or S_r (and κ) to segregation times
//! t̂_s(Φ) with `--times`, each with its 1σ uncertainty; `--flux auto` fits both models and reports
//! the one the data support, showing AIC and BIC of each.
//!
//! Heights map to ẑ = z/A as for `rims solve`: A = h·tan θ_max with h the top of the table's top bin
//! (or `--height`), unless `--amplitude` gives A.

use crate::cmd::Global;
use crate::cmd::solve::{NormArg, ScaleArgs};
use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use rims::theory::fit::{
    self, BIC_MARGIN, ErrorBars, Estimate, FitParams, InitialChoice, ModelChoice, ModelFit, NoiseModel,
    TimesFitParams,
};
use std::path::PathBuf;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum FitFlux {
    Quadratic,
    Cubic,
    Auto,
}

impl From<FitFlux> for ModelChoice {
    fn from(f: FitFlux) -> Self {
        match f {
            FitFlux::Quadratic => ModelChoice::Quadratic,
            FitFlux::Cubic => ModelChoice::Cubic,
            FitFlux::Auto => ModelChoice::Auto,
        }
    }
}

/// The per-bin noise of φ the profile fit weights by.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum NoiseArg {
    /// Counting noise of bounded φ, ∝ φ(1 − φ)/N from the table's ν columns (weighted least
    /// squares; unweighted where the table has none).
    Counts,
    /// One variance for every bin (ordinary least squares).
    Constant,
}

impl From<NoiseModel> for NoiseArg {
    fn from(n: NoiseModel) -> Self {
        match n {
            NoiseModel::Counts => NoiseArg::Counts,
            NoiseModel::Constant => NoiseArg::Constant,
        }
    }
}

impl From<NoiseArg> for NoiseModel {
    fn from(n: NoiseArg) -> Self {
        match n {
            NoiseArg::Counts => NoiseModel::Counts,
            NoiseArg::Constant => NoiseModel::Constant,
        }
    }
}

/// Where the profile fit's solve starts from the first frame.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum InitialArg {
    /// Layered where the first frame is one (every bin within 0.1 of a sharp interface holding its
    /// small fraction), else the measured bins.
    Auto,
    /// The first frame's bins, each flat.
    Measured,
    /// A sharp interface, large below and small on top, holding the first frame's small fraction.
    Layered,
}

impl From<InitialChoice> for InitialArg {
    fn from(c: InitialChoice) -> Self {
        match c {
            InitialChoice::Auto => InitialArg::Auto,
            InitialChoice::Measured => InitialArg::Measured,
            InitialChoice::Layered => InitialArg::Layered,
        }
    }
}

impl From<InitialArg> for InitialChoice {
    fn from(c: InitialArg) -> Self {
        match c {
            InitialArg::Auto => InitialChoice::Auto,
            InitialArg::Measured => InitialChoice::Measured,
            InitialArg::Layered => InitialChoice::Layered,
        }
    }
}

/// How the profile fit's error bars are estimated.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum ErrorBarsArg {
    /// From the residuals alone (sandwich estimator, residuals correlated along z and t).
    Sandwich,
    /// Also a parametric bootstrap of the fitted dynamics on the experiment's own spheres (needs the
    /// table's ν columns, --diameters and --cross-section); σ the larger of the two.
    Bootstrap,
}

impl From<ErrorBars> for ErrorBarsArg {
    fn from(e: ErrorBars) -> Self {
        match e {
            ErrorBars::Sandwich => ErrorBarsArg::Sandwich,
            ErrorBars::Bootstrap => ErrorBarsArg::Bootstrap,
        }
    }
}

impl From<ErrorBarsArg> for ErrorBars {
    fn from(e: ErrorBarsArg) -> Self {
        match e {
            ErrorBarsArg::Sandwich => ErrorBars::Sandwich,
            ErrorBarsArg::Bootstrap => ErrorBars::Bootstrap,
        }
    }
}

impl From<ModelChoice> for FitFlux {
    fn from(m: ModelChoice) -> Self {
        match m {
            ModelChoice::Quadratic => FitFlux::Quadratic,
            ModelChoice::Cubic => FitFlux::Cubic,
            ModelChoice::Auto => FitFlux::Auto,
        }
    }
}

/// Fit the segregation equation to a profiles table (or to segregation times with --times).
#[derive(Debug, Clone, Args)]
pub struct FitArgs {
    /// Profiles table `frame,z,phi,...` (the first frame is the initial condition), or with --times a
    /// table `phi,t_s` (global small fraction, segregation time in cycles).
    pub table: PathBuf,
    /// Model: quadratic, cubic, or auto (both, reporting the simplest the data support).
    #[arg(long, value_enum, default_value_t = FitParams::default().model.into())]
    pub flux: FitFlux,
    /// Print one JSON object {model, sr, dr, kappa, ...} on stdout.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub scale: ScaleArgs,
    /// Fill height h for A = h·tan θ_max (default: top of the top bin).
    #[arg(long, alias = "height")]
    pub fill_height: Option<f64>,
    /// Normalisation of the cubic's A_κ.
    #[arg(long, value_enum, default_value_t = FitParams::default().normalisation.into())]
    pub normalisation: NormArg,
    /// Leave out wall layers this thick (unit of z) at the floor and the top: sphere centres cannot
    /// reach the walls, so φ there shows exclusion, not composition [default: 1.5 d_l with
    /// --diameters, else none].
    #[arg(long, value_name = "Z", allow_negative_numbers = true)]
    pub wall_margin: Option<f64>,
    /// Noise model of φ per bin.
    #[arg(long, value_enum, default_value_t = FitParams::default().noise.into())]
    pub noise: NoiseArg,
    /// Small and large diameters DS,DL (mm), for the default wall margin and the counting noise's
    /// sphere volumes.
    #[arg(long, value_parser = crate::cmd::locate::parse_diameters, allow_hyphen_values = true)]
    pub diameters: Option<[f64; 2]>,
    /// Solver cells per data bin.
    #[arg(long, default_value_t = FitParams::default().refine)]
    pub refine: usize,
    /// Where the solve starts from the first frame (a layered start binned is a sharp interface
    /// inside one mixed bin).
    #[arg(long, value_enum, default_value_t = FitParams::default().initial.into())]
    pub initial: InitialArg,
    /// How the error bars are estimated.
    #[arg(long, value_enum, default_value_t = FitParams::default().error_bars.into())]
    pub error_bars: ErrorBarsArg,
    /// Replicates of the bootstrap (--error-bars bootstrap).
    #[arg(long, default_value_t = FitParams::default().bootstrap_replicates)]
    pub bootstrap_replicates: usize,
    /// Seed of the bootstrap's random streams (the same seed gives the same error bars).
    #[arg(long, default_value_t = FitParams::default().bootstrap_seed)]
    pub bootstrap_seed: u64,
    /// Cross-section the profiles average over, in the unit of z squared (mm²: the box's LX·LY):
    /// with ν and the diameters it counts the spheres the bootstrap moves.
    #[arg(long, value_name = "AREA")]
    pub cross_section: Option<f64>,
    /// The kernel the profiles were made with (`rims profile --kernel`): the bootstrap
    /// coarse-grains its replicates alike.
    #[arg(long, value_enum, default_value_t = FitParams::default().profile_kernel.into())]
    pub profile_kernel: crate::cmd::profile::KernelArg,
    /// That kernel's width (`rims profile --width`), in the unit of z.
    #[arg(long, value_name = "W", allow_negative_numbers = true)]
    pub profile_width: Option<f64>,
    /// Fit segregation times t̂_s(Φ) instead of profiles (S_r/D_r held at --ratio).
    #[arg(long)]
    pub times: bool,
    /// S_r/D_r held fixed for --times.
    #[arg(long, default_value_t = 25.0)]
    pub ratio: f64,
    /// `rims stats`'s `mean_dz_phi.csv`: S_r also from the displacement statistics (the chosen model's
    /// flux held), printed beside the profile fit, with a warning when the two disagree.
    #[arg(long, value_name = "TABLE", conflicts_with = "times")]
    pub mean_dz: Option<PathBuf>,
}

fn pm(e: &Estimate) -> String {
    format!("{:.5} ± {:.2e}", e.value, e.sigma)
}

fn describe(f: &ModelFit) -> String {
    let kappa = f.kappa.map_or("-".to_string(), |k| pm(&k));
    format!(
        "{:<9}  S_r = {} /cycle  D_r = {:.3e} ± {:.1e} /cycle  S_r/D_r = {:.2}  κ = {}  RSS = {:.4} (n = {})  \
         AIC = {:.1}  BIC = {:.1}",
        f.kind.as_str(),
        pm(&f.sr),
        f.dr.value,
        f.dr.sigma,
        f.sr.value / f.dr.value,
        kappa,
        f.rss,
        f.n,
        f.aic,
        f.bic
    )
}

fn read_times(path: &PathBuf) -> Result<Vec<(f64, f64)>> {
    let mut rdr = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    let head = rdr.headers().with_context(|| format!("{}: cannot read header", path.display()))?.clone();
    let col = |name: &str| {
        head.iter()
            .position(|h| h == name)
            .with_context(|| format!("{}: missing column `{name}`", path.display()))
    };
    let (cp, ct) = (col("phi")?, col("t_s")?);
    let mut out = Vec::new();
    for rec in rdr.records() {
        let rec = rec.with_context(|| format!("{}: cannot read", path.display()))?;
        let line = rec.position().map_or(0, |p| p.line());
        let num = |i: usize, name: &str| -> Result<f64> {
            let t = rec.get(i).unwrap_or("").trim();
            t.parse::<f64>().with_context(|| {
                format!("{}: line {line}: column `{name}`: not a number ({t:?})", path.display())
            })
        };
        out.push((num(cp, "phi")?, num(ct, "t_s")?));
    }
    Ok(out)
}

impl FitArgs {
    /// The library's fit settings from the flags (defaults from [`FitParams::default`]).
    pub fn params(&self) -> FitParams {
        let mut p = FitParams {
            model: self.flux.into(),
            fill_height: self.fill_height,
            normalisation: self.normalisation.into(),
            wall_margin: self.wall_margin,
            refine: self.refine,
            initial: self.initial.into(),
            noise: self.noise.into(),
            error_bars: self.error_bars.into(),
            bootstrap_replicates: self.bootstrap_replicates,
            bootstrap_seed: self.bootstrap_seed,
            cross_section: self.cross_section,
            profile_kernel: self.profile_kernel.into(),
            profile_width: self.profile_width,
            ..FitParams::default()
        };
        self.scale.apply(&mut p);
        match self.diameters {
            Some(d) => p.for_diameters(d),
            None => p,
        }
    }
}

pub fn run(args: &FitArgs, g: &Global) -> Result<()> {
    let params = args.params();
    let settings = params.clone().validate().map_err(super::flag_error)?;
    let (best, fits, amplitude) = if args.times {
        let data = read_times(&args.table)?;
        if params.amplitude.is_some() || params.fill_height.is_some() {
            bail!(
                "--times works in ẑ = z/A with A = h·tan θ_max: give --theta-max, not --amplitude or --fill-height"
            );
        }
        let kinds = params.model.kinds();
        let bar = g.bar((40 * kinds.len()) as u64, "fit (iterations)");
        let mut fits = Vec::new();
        for &k in kinds {
            // Ĥ = h/A = 1/tan θ_max.
            let mut p = TimesFitParams::new(k, args.ratio, 1.0 / params.amplitude_for(1.0));
            p.norm = params.normalisation;
            let s = p.validate()?;
            fits.push(
                fit::fit_segregation_times(&data, None, &s, &bar)
                    .with_context(|| args.table.display().to_string())?,
            );
        }
        bar.finish_and_clear();
        let chosen = fit::choose(&fits);
        (fits[chosen].clone(), fits, None)
    } else {
        let table = rims::io::tables::read_profiles(&args.table)?;
        let iterations = (params.max_iter * params.model.kinds().len()) as u64;
        let bar = g.bar(iterations, "fit (iterations)");
        let report =
            fit::fit_profiles(&table, &settings, &bar).with_context(|| args.table.display().to_string())?;
        bar.finish_and_clear();
        if params.wall_margin.is_none() && !args.json {
            g.say("no wall layers left out: give --diameters DS,DL (1.5 d_l) or --wall-margin Z to leave out the floor and top layers that sphere centres cannot reach");
        }
        (report.best().clone(), report.fits, Some(report.amplitude))
    };
    let drift = match (&args.mean_dz, amplitude) {
        (Some(path), Some(a)) => {
            let bins = rims::io::tables::read_mean_dz(path)?;
            Some(fit::drift_estimate(&bins, best.flux, a).with_context(|| {
                format!("{}: fewer than two φ bins with a standard error", path.display())
            })?)
        }
        _ => None,
    };
    if args.json {
        super::to_stdout(&fit::report_json(&best, &fits, drift.as_ref()).to_string());
        return Ok(());
    }
    if let Some(w) = drift.as_ref().and_then(|d| fit::disagreement(&best.sr, d)) {
        g.say(format!("rims: warning: {w}"));
    }
    if !g.quiet {
        for f in &fits {
            let mark = if f.kind == best.kind { "*" } else { " " };
            super::to_stdout(&format!("{mark} {}", describe(f)));
            for u in f.undetermined() {
                super::to_stdout(&format!("    {} undetermined: {}", u.parameter, u.why));
            }
        }
        if fits.len() > 1 {
            super::to_stdout(&format!(
                "chosen: {} (the cubic only when κ is more than 2σ from 0 and its BIC is lower by more than \
                 {BIC_MARGIN}; ΔBIC = {:.1})",
                best.kind.as_str(),
                fits[1].bic - fits[0].bic
            ));
        }
        if let Some(i) = &best.initial {
            super::to_stdout(&format!("start: {}", i.describe()));
        }
        super::to_stdout(&format!("errors (1σ): {}", best.errors.describe()));
        if let Some(why) = &best.errors.bootstrap_skipped {
            g.say(format!(
                "rims: warning: no bootstrap of the dynamics ({why}): the σ are the sandwich's, which on synthetic \
                 truth were 2.3× narrower than the seeds' scatter of S_r (give --diameters and --cross-section, or \
                 --error-bars sandwich to silence this)"
            ));
        }
        if let Some(d) = &drift {
            super::to_stdout(&format!(
                "from ⟨Δz⟩(φ) ({} flux held): S_r = {:.5} ± {:.2e} /cycle over {} φ bins (χ²/dof {:.2})",
                best.kind.as_str(),
                d.sr,
                d.sr_sigma,
                d.bins,
                d.chi2_red
            ));
        }
    }
    Ok(())
}
