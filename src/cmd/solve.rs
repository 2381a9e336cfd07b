//! `rims solve`: the segregation equation from the layered start, written as a profiles table, with
//! optional figures (φ(z, t) heatmap, theoretical displacement curves).
//!
//! Heights: `--height H` is the fill height h in any unit; the displacement amplitude is
//! A = h·tan θ_max (`--theta-max`, default the paper's 30°) unless `--amplitude A` gives it in the
//! same unit. The solver works in ẑ = z/A on 0 ≤ ẑ ≤ h/A; the table's z is ẑ·A, in the unit of H.

use crate::cmd::Global;
use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use rims::figures::LineChart;
use rims::figures::theory::{DisplacementModel, HeightAxis, displacement_charts, solution_heatmap};
use rims::theory::fit::FitParams;
use rims::theory::{Flux, FluxKind, Initial, Limiter, Normalisation, Order, SolveParams};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum FluxArg {
    Quadratic,
    Cubic,
}

impl From<FluxArg> for FluxKind {
    fn from(f: FluxArg) -> Self {
        match f {
            FluxArg::Quadratic => FluxKind::Quadratic,
            FluxArg::Cubic => FluxKind::Cubic,
        }
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum NormArg {
    /// max F = 1/4 (the quadratic's amplitude).
    Amplitude,
    /// ∫F dφ = 1/6 (the quadratic's integral): A_κ = 2/(2 − κ).
    Integral,
}

impl From<Normalisation> for NormArg {
    fn from(n: Normalisation) -> Self {
        match n {
            Normalisation::Amplitude => NormArg::Amplitude,
            Normalisation::EqualIntegral => NormArg::Integral,
        }
    }
}

impl From<NormArg> for Normalisation {
    fn from(n: NormArg) -> Self {
        match n {
            NormArg::Amplitude => Normalisation::Amplitude,
            NormArg::Integral => Normalisation::EqualIntegral,
        }
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum AxisArg {
    /// ẑ = z/A (the paper's theoretical panels).
    Zhat,
    /// z in the unit of --height.
    Height,
    /// z/h.
    Relative,
}

/// Heights → ẑ options shared with `rims fit`.
#[derive(Debug, Clone, Args)]
pub struct ScaleArgs {
    /// Grain displacement amplitude A = h·tan θ_max, in the unit of the heights (overrides --theta-max).
    #[arg(long)]
    pub amplitude: Option<f64>,
    /// Wall angle θ_max in degrees; A = h·tan θ_max.
    #[arg(long, default_value_t = FitParams::default().theta_max)]
    pub theta_max: f64,
    /// Unit of the heights, for labels only.
    #[arg(long, default_value = "mm")]
    pub unit: String,
}

/// Solve the segregation equation from the layered start (small on top).
#[derive(Debug, Clone, Args)]
pub struct SolveArgs {
    /// Flux function: quadratic (symmetric) or cubic (asymmetric, needs --kappa).
    #[arg(long, value_enum)]
    pub flux: FluxArg,
    /// Segregation coefficient S_r = qT/A (per cycle, ẑ units).
    #[arg(long)]
    pub sr: f64,
    /// Diffusive remixing coefficient D_r = DT/A².
    #[arg(long)]
    pub dr: f64,
    /// Asymmetry κ in [0, 1) of the cubic flux.
    #[arg(long)]
    pub kappa: Option<f64>,
    /// Global small-particle fraction Φ; the interface starts at H·(1 − Φ).
    #[arg(long)]
    pub phi: f64,
    /// Fill height h; heights in the output are in its unit.
    #[arg(long)]
    pub height: f64,
    /// Number of cycles; frames 0..=N are written.
    #[arg(long)]
    pub cycles: u32,
    /// Output profiles table.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub scale: ScaleArgs,
    /// Number of cells.
    #[arg(long, default_value_t = 200)]
    pub cells: usize,
    /// Spatial order: 1 (Godunov) or 2 (MUSCL, van Leer limiter).
    #[arg(long, default_value_t = 2)]
    pub order: u8,
    /// Normalisation of the cubic's A_κ.
    #[arg(long, value_enum, default_value = "amplitude")]
    pub normalisation: NormArg,
    /// Start fully mixed instead of layered.
    #[arg(long)]
    pub mixed: bool,
    /// Also write a φ(z, t) heatmap PNG.
    #[arg(long)]
    pub figure: Option<PathBuf>,
    /// Height axis of the heatmap.
    #[arg(long, value_enum, default_value = "zhat")]
    pub figure_axis: AxisArg,
    /// Heatmap title (default: the model and its parameters).
    #[arg(long)]
    pub title: Option<String>,
    /// Also write the theoretical per-cycle displacement curves |Δz_l|/A, |Δz_s|/A vs φ (PNG).
    #[arg(long)]
    pub displacement_figure: Option<PathBuf>,
    /// Extra model for the displacement figure, drawn dashed: `quadratic:SR` or `cubic:SR:KAPPA`
    /// (repeatable).
    #[arg(long = "also")]
    pub also: Vec<String>,
}

fn parse_model(text: &str, norm: Normalisation) -> Result<DisplacementModel> {
    let parts: Vec<&str> = text.split(':').collect();
    let num = |s: &str, what: &str| -> Result<f64> {
        s.trim().parse::<f64>().with_context(|| format!("--also {text:?}: {what} is not a number"))
    };
    let (flux, sr) = match parts.as_slice() {
        ["quadratic", sr] => (Flux::quadratic(), num(sr, "S_r")?),
        ["cubic", sr, k] => (
            Flux::cubic(num(k, "kappa")?, norm).with_context(|| format!("--also {text:?}"))?,
            num(sr, "S_r")?,
        ),
        _ => bail!("--also {text:?}: expected `quadratic:SR` or `cubic:SR:KAPPA`"),
    };
    if !(sr.is_finite() && sr >= 0.0) {
        bail!("--also {text:?}: S_r must be finite and ≥ 0");
    }
    Ok(DisplacementModel { flux, sr, dashed: true })
}

impl ScaleArgs {
    /// Put θ_max and A into the fit settings.
    pub fn apply(&self, p: &mut FitParams) {
        p.theta_max = self.theta_max;
        p.amplitude = self.amplitude;
    }
}

/// The amplitude A from the height and the scale flags (checked as the fit's settings are).
pub fn amplitude(scale: &ScaleArgs, height: f64) -> Result<f64> {
    let mut p = FitParams { fill_height: Some(height), ..FitParams::default() };
    scale.apply(&mut p);
    let s = p.validate().map_err(super::flag_error)?;
    Ok(s.params().amplitude_for(height))
}

pub fn run(args: &SolveArgs, g: &Global) -> Result<()> {
    super::writable(&args.out)?;
    if !(args.height.is_finite() && args.height > 0.0) {
        bail!("--height must be finite and > 0, got {}", args.height);
    }
    let a = amplitude(&args.scale, args.height)?;
    let norm: Normalisation = args.normalisation.into();
    let kind: FluxKind = args.flux.into();
    let flux = match (kind, args.kappa) {
        (FluxKind::Cubic, None) => bail!("--flux cubic needs --kappa"),
        (FluxKind::Quadratic, Some(k)) if k != 0.0 => {
            bail!("--kappa {k} given with --flux quadratic (use --flux cubic)")
        }
        (k, kappa) => Flux::new(k, kappa.unwrap_or(0.0), norm)?,
    };
    let order = match args.order {
        1 => Order::First,
        2 => Order::Second(Limiter::VanLeer),
        o => bail!("--order must be 1 or 2, got {o}"),
    };
    let extra = args.also.iter().map(|m| parse_model(m, norm)).collect::<Result<Vec<_>>>()?;
    let mut p = SolveParams::new(flux, args.sr, args.dr, args.height / a, args.phi, args.cycles);
    p.cells = args.cells;
    p.order = order;
    if args.mixed {
        p.initial = Initial::Mixed { phi: args.phi };
    }
    let settings = p.validate()?;

    let bar = g.bar(args.cycles as u64, "solve");
    let started = Instant::now();
    let sol = rims::theory::solve(&settings, &bar);
    bar.finish_and_clear();
    let elapsed = started.elapsed();

    let table = sol.table(a);
    rims::io::tables::write_profiles(&args.out, &table)?;
    g.say(format!(
        "solved {} flux (A_κ = {:.4}), S_r = {} /cycle, D_r = {} /cycle, S_r/D_r = {:.2}, {} cells of Δẑ = {:.5} \
         (Δz = {:.3} {}), Δt = {:.4} cycles, {} cycles in {:.1} ms",
        flux.label(),
        flux.amplitude_constant(),
        args.sr,
        args.dr,
        args.sr / args.dr,
        args.cells,
        sol.dz,
        sol.dz * a,
        args.scale.unit,
        sol.dt,
        args.cycles,
        elapsed.as_secs_f64() * 1e3,
    ));
    g.say(format!(
        "heights: h = {} {u}, A = {:.3} {u}, ĥ = h/A = {:.4}; wrote {} ({} rows)",
        args.height,
        a,
        args.height / a,
        args.out.display(),
        table.rows.len(),
        u = args.scale.unit
    ));

    if let Some(path) = &args.figure {
        let axis = match args.figure_axis {
            AxisArg::Zhat => HeightAxis::ZHat,
            AxisArg::Height => HeightAxis::Height { amplitude: a, unit: args.scale.unit.clone() },
            AxisArg::Relative => HeightAxis::Relative,
        };
        let title = args.title.clone().unwrap_or_else(|| match flux {
            Flux::Quadratic => format!(
                "symmetric flux: S_r = {}, S_r/D_r = {:.1}, Φ = {}",
                args.sr,
                args.sr / args.dr,
                args.phi
            ),
            Flux::Cubic { kappa, .. } => format!(
                "asymmetric flux: S_r = {}, S_r/D_r = {:.1}, κ = {kappa}, Φ = {}",
                args.sr,
                args.sr / args.dr,
                args.phi
            ),
        });
        solution_heatmap(&sol, &axis, &title).write(path)?;
        g.say(format!("wrote {}", path.display()));
    }
    if let Some(path) = &args.displacement_figure {
        let mut models = vec![DisplacementModel { flux, sr: args.sr, dashed: false }];
        models.extend(extra);
        let charts = displacement_charts(&models, [None, None]);
        LineChart::write_panels(path, &charts, (1400, 560))?;
        g.say(format!("wrote {}", path.display()));
    }
    Ok(())
}
