//! `rims render`: flags → validated scene settings → one library call → `OUT/stack.tif`,
//! `OUT/truth.csv`, `OUT/scene.toml` (each written atomically), then a summary with units.
//! With `--cycles N`, a synthetic experiment instead: `OUT/cycle_0000.tif` … one stack per cycle,
//! `OUT/truth.csv` with the `particle` ids, and `OUT/series.toml` with every parameter.

use crate::cmd::Global;
use anyhow::{Context, Result, bail};
use indicatif::ProgressBar;
use rims::geometry::{BoxMm, VoxelSize, parse_pair};
use rims::io::atomic::write_atomic_bytes;
use rims::io::stack::{BitDepth, write_tiff};
use rims::io::tables::write_positions;
use rims::synth::series::{self, Drive, SeriesSettings};
use rims::synth::{self, Effects, PackSettings, SceneSettings, Streaks, render::STREAK_WIDTH};
use rims::theory::flux::{FluxKind, Normalisation};
use std::path::PathBuf;
use std::time::Instant;

/// Make a synthetic laser-sheet scene with ground truth.
///
/// Effects start from the realistic preset (or none with --clean); each effect flag overrides it,
/// and a value of 0 switches that effect off.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder (created if missing).
    pub out: PathBuf,
    /// Box LX,LY,LZ in mm (0 ≤ x ≤ LX, ...); the stack fills it.
    #[arg(
        long = "box",
        value_name = "LX,LY,LZ",
        allow_hyphen_values = true,
        required_unless_present = "scene",
        conflicts_with = "scene"
    )]
    pub box_mm: Option<BoxMm>,
    /// Voxel size DX,DY,DZ in mm.
    #[arg(long, value_name = "DX,DY,DZ", allow_hyphen_values = true, required_unless_present = "scene")]
    pub voxel: Option<VoxelSize>,
    /// Sphere diameters DS,DL in mm (small, large).
    #[arg(
        long,
        value_name = "DS,DL",
        allow_hyphen_values = true,
        required_unless_present = "scene",
        conflicts_with = "scene"
    )]
    pub diameters: Option<String>,
    /// Small spheres' share of the solid volume, 0 to 1.
    #[arg(long, allow_negative_numbers = true, required_unless_present_any = ["scene", "n_small", "n_large"], conflicts_with_all = ["scene", "n_small", "n_large"])]
    pub phi: Option<f64>,
    /// Exact number of small spheres instead of --phi (e.g. 1 for the single-sphere limit); the
    /// large ones fill the box unless --n-large is given too.
    #[arg(long, value_name = "N", conflicts_with = "scene")]
    pub n_small: Option<usize>,
    /// Exact number of large spheres instead of --phi.
    #[arg(long, value_name = "N", conflicts_with = "scene")]
    pub n_large: Option<usize>,
    /// Seed of the packing and the noise (default 0, or the scene file's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Mix the species instead of layering them (large at the bottom, small on top).
    #[arg(long, conflicts_with = "scene")]
    pub mixed: bool,
    /// Target solid fraction; lowered in steps of 0.005 if the geometry cannot reach it.
    #[arg(long, allow_negative_numbers = true, default_value_t = synth::packing::DEFAULT_FRACTION, conflicts_with = "scene")]
    pub fraction: f64,
    /// Re-render the scene of a scene.toml written before (effect flags still apply on top).
    #[arg(long, value_name = "FILE")]
    pub scene: Option<PathBuf>,
    /// No effects at all: the ideal partial-volume image, 16-bit unless --bits says otherwise.
    #[arg(long)]
    pub clean: bool,
    /// Bright particles in dark liquid.
    #[arg(long)]
    pub bright: bool,
    /// Output bit depth.
    #[arg(long, value_parser = ["8", "16"])]
    pub bits: Option<String>,
    /// Laser-sheet σ along y in mm (realistic preset 0.1; 0 = off).
    #[arg(long, allow_negative_numbers = true, value_name = "MM")]
    pub sheet: Option<f64>,
    /// In-plane optical blur σ in mm (preset 0.1; 0 = off).
    #[arg(long, allow_negative_numbers = true, value_name = "MM")]
    pub blur: Option<f64>,
    /// Beam attenuation length in mm, intensity exp(−x/L) (preset 200; 0 = off).
    #[arg(long, allow_negative_numbers = true, value_name = "MM")]
    pub attenuation: Option<f64>,
    /// Sheet fan-out: distance of the virtual line source before x = 0 in mm (preset off; 0 = off).
    #[arg(long, allow_negative_numbers = true, value_name = "MM")]
    pub fan: Option<f64>,
    /// Streak amplitude along the beam, rms of the multiplier (preset 0.04; 0 = off).
    #[arg(long, allow_negative_numbers = true, value_name = "A")]
    pub streaks: Option<f64>,
    /// Streak width across the beam in mm (preset 0.4).
    #[arg(long, allow_negative_numbers = true, value_name = "MM")]
    pub streak_width: Option<f64>,
    /// Contrast-to-noise ratio: sets shot and read noise, half the variance each (preset 10).
    #[arg(long, allow_negative_numbers = true, value_name = "X", conflicts_with_all = ["photons", "read_noise"])]
    pub cnr: Option<f64>,
    /// Photons at the lit level for Poisson shot noise (0 = off).
    #[arg(long, allow_negative_numbers = true, value_name = "N")]
    pub photons: Option<f64>,
    /// Gaussian read noise σ as a fraction of full scale (0 = off).
    #[arg(long, allow_negative_numbers = true, value_name = "S")]
    pub read_noise: Option<f64>,
    #[command(flatten)]
    pub series: Box<SeriesArgs>,
}

/// A series of cycles moved by the segregation kinematics (SCIENCE.md §4).
#[derive(clap::Args, Debug)]
pub struct SeriesArgs {
    /// Render a synthetic experiment of N cycles: OUT/cycle_0000.tif, …, truth.csv, series.toml.
    #[arg(long, value_name = "N")]
    pub cycles: Option<u32>,
    /// Flux function of the drift: quadratic or cubic.
    #[arg(long, default_value_t = SeriesSettings::new(1).flux, requires = "cycles")]
    pub flux: FluxKind,
    /// κ of the cubic flux, in [0, 1).
    #[arg(long, default_value_t = SeriesSettings::new(1).kappa, allow_negative_numbers = true, requires = "cycles")]
    pub kappa: f64,
    /// Normalisation of the cubic's A_κ: amplitude or integral.
    #[arg(long, default_value_t = SeriesSettings::new(1).normalisation, requires = "cycles")]
    pub normalisation: Normalisation,
    /// Segregation rate S_r per cycle (ẑ = z/A units); 0 = no drift.
    #[arg(long, default_value_t = SeriesSettings::new(1).sr, allow_negative_numbers = true, requires = "cycles")]
    pub sr: f64,
    /// Shear angle θ_max in degrees (A = LZ tan θ_max).
    #[arg(long, value_name = "DEG", default_value_t = SeriesSettings::new(1).theta_max_deg, allow_negative_numbers = true, requires = "cycles")]
    pub theta_max: f64,
    /// RMS length of the diffusive 3D step per cycle, mm.
    #[arg(
        long,
        value_name = "MM",
        allow_negative_numbers = true,
        requires = "cycles",
        conflicts_with = "diffusion"
    )]
    pub rms_step: Option<f64>,
    /// Diffusivity D in mm² per cycle instead of --rms-step (RMS step √(6D)).
    #[arg(long, value_name = "MM2", allow_negative_numbers = true, requires = "cycles")]
    pub diffusion: Option<f64>,
    /// Share of steps drawn --tail-scale times wider (heavy tails).
    #[arg(long, default_value_t = SeriesSettings::new(1).tail_fraction, allow_negative_numbers = true, requires = "cycles")]
    pub tail_fraction: f64,
    /// Width of the tail steps, in RMS steps.
    #[arg(long, default_value_t = SeriesSettings::new(1).tail_scale, allow_negative_numbers = true, requires = "cycles")]
    pub tail_scale: f64,
    /// Bulk shear offset of the recorded positions per cycle: Δx = SHEAR · z (not felt by the walls).
    #[arg(long, default_value_t = SeriesSettings::new(1).shear, allow_negative_numbers = true, requires = "cycles")]
    pub shear: f64,
    /// Gaussian kernel width σ of the local-φ profile, mm (default d_s).
    #[arg(long, value_name = "MM", allow_negative_numbers = true, requires = "cycles")]
    pub phi_width: Option<f64>,
    /// Render only x in [M, LX − M], y in [M, LY − M]: spheres leave and enter the field of view.
    #[arg(long, value_name = "MM", allow_negative_numbers = true, requires = "cycles")]
    pub fov_margin: Option<f64>,
    /// Sweep budget of the overlap relaxation after each cycle.
    #[arg(long, default_value_t = SeriesSettings::new(1).relax_sweeps, requires = "cycles")]
    pub relax_sweeps: usize,
    /// Where the drift comes from: continuum (the solution of the segregation equation, so the
    /// series follows the theory) or local (the spheres' own φ; dense packings damp it).
    #[arg(long, default_value_t = SeriesSettings::new(1).drive, requires = "cycles")]
    pub drive: Drive,
}

impl SeriesArgs {
    pub(super) fn settings(&self, scene: &SceneSettings) -> Result<Option<SeriesSettings>> {
        let Some(cycles) = self.cycles else { return Ok(None) };
        let default = SeriesSettings::for_diameter(cycles, scene.packing.d_small);
        let rms_step = match (self.rms_step, self.diffusion) {
            (Some(r), _) => r,
            (None, Some(d)) => {
                if !(d.is_finite() && d >= 0.0) {
                    bail!("--diffusion = {d}: D must be a finite number ≥ 0 (mm² per cycle)");
                }
                (6.0 * d).sqrt()
            }
            (None, None) => default.rms_step,
        };
        let s = SeriesSettings {
            cycles,
            flux: self.flux,
            kappa: self.kappa,
            normalisation: self.normalisation,
            sr: self.sr,
            theta_max_deg: self.theta_max,
            rms_step,
            tail_fraction: self.tail_fraction,
            tail_scale: self.tail_scale,
            shear: self.shear,
            phi_width: self.phi_width.unwrap_or(default.phi_width),
            fov_margin: self.fov_margin,
            relax_sweeps: self.relax_sweeps,
            drive: self.drive,
        };
        s.validate(scene)?;
        Ok(Some(s))
    }
}

/// `Some(v)` for v ≠ 0, `None` for 0 (the flag switched the effect off).
fn on(v: f64) -> Option<f64> {
    (v != 0.0).then_some(v)
}

impl Args {
    fn effects(&self, base: Effects) -> Result<Effects> {
        let mut e = base;
        e.bright |= self.bright;
        if let Some(b) = &self.bits {
            e.bits = if b == "8" { BitDepth::Eight } else { BitDepth::Sixteen };
        }
        if let Some(v) = self.sheet {
            e.sheet_sigma = on(v);
        }
        if let Some(v) = self.blur {
            e.blur_sigma = on(v);
        }
        if let Some(v) = self.attenuation {
            e.attenuation = on(v);
        }
        if let Some(v) = self.fan {
            e.fan = on(v);
        }
        if let Some(a) = self.streaks {
            let width = e.streaks.map_or(STREAK_WIDTH, |s| s.width);
            e.streaks = on(a).map(|amplitude| Streaks { amplitude, width });
        }
        if let Some(w) = self.streak_width {
            match e.streaks.as_mut() {
                Some(s) => s.width = w,
                None => bail!("--streak-width needs streaks switched on (--streaks A)"),
            }
        }
        if let Some(x) = self.cnr {
            if !(x.is_finite() && x > 0.0) {
                bail!("--cnr = {x}: contrast-to-noise must be a finite number > 0");
            }
            e = e.with_cnr(x);
        }
        if let Some(v) = self.photons {
            e.photons = on(v);
        }
        if let Some(v) = self.read_noise {
            e.read_noise = on(v);
        }
        Ok(e)
    }

    pub(super) fn settings(&self) -> Result<SceneSettings> {
        if let Some(path) = &self.scene {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("{}: cannot read scene", path.display()))?;
            let mut s = synth::parse_scene_toml(&text).with_context(|| format!("{}", path.display()))?;
            if let Some(v) = self.voxel {
                s.voxel = v;
            }
            if let Some(seed) = self.seed {
                s.seed = seed;
            }
            let base = if self.clean { Effects::clean() } else { s.effects };
            s.effects = self.effects(base)?;
            return Ok(s);
        }
        let (Some(box_mm), Some(voxel), Some(diameters)) =
            (self.box_mm, self.voxel, self.diameters.as_deref())
        else {
            bail!("--box, --voxel and --diameters are required (or --scene FILE)");
        };
        let [d_small, d_large] = parse_pair("--diameters", diameters)?;
        let packing = PackSettings {
            phi: self.phi,
            n_small: self.n_small,
            n_large: self.n_large,
            mixed: self.mixed,
            fraction: self.fraction,
            ..PackSettings::new(box_mm, d_small, d_large, 0.0)
        };
        let base = if self.clean { Effects::clean() } else { Effects::realistic() };
        Ok(SceneSettings { seed: self.seed.unwrap_or(0), voxel, packing, effects: self.effects(base)? })
    }
}

pub fn run(args: Args, global: Global) -> Result<()> {
    let settings = args.settings()?;
    settings.validate()?;
    if let Some(series) = args.series.settings(&settings)? {
        return run_series(&args.out, &settings, &series, &global);
    }
    let grid = synth::scene_grid(settings.packing.box_mm, settings.voxel);
    global.say(format!(
        "rims render: {} × {} × {} voxels of {}, packing then rendering",
        grid.nx, grid.ny, grid.nz, settings.voxel
    ));
    let bar = global.bar(0, "render");
    let scene = synth::make_scene(&settings, &bar)?;
    bar.finish_and_clear();

    let t = Instant::now();
    let out = &args.out;
    std::fs::create_dir_all(out)
        .with_context(|| format!("{}: cannot create output folder", out.display()))?;
    write_tiff(&out.join("stack.tif"), &scene.volume, settings.effects.bits)?;
    write_positions(&out.join("truth.csv"), &synth::positions(&scene.packing.spheres, 0))?;
    let toml = synth::scene_toml(&settings, &scene.packing.report)?;
    let scene_path = out.join("scene.toml");
    write_atomic_bytes(&scene_path, toml.as_bytes())
        .with_context(|| format!("{}: cannot write scene", scene_path.display()))?;
    let write_seconds = t.elapsed().as_secs_f64();

    let r = &scene.packing.report;
    let interior = r.interior_fraction.map_or("n/a (box narrower than 2 d_l)".into(), |f| format!("{f:.3}"));
    global.say(format!(
        "spheres: {} small (d = {} mm), {} large (d = {} mm); Φ = {:.3} of the solid volume{}",
        r.n_small,
        settings.packing.d_small,
        r.n_large,
        settings.packing.d_large,
        r.phi,
        if settings.packing.mixed { ", mixed" } else { "" }
    ));
    if !settings.packing.mixed {
        global.say(format!("layered: interface the volumes ask for at z = {:.2} mm", r.interface_z));
    }
    global.say(format!(
        "solid fraction {:.3} of the box (target {:.3}, {} attempt(s)); interior (≥ d_l from the walls) {}",
        r.fraction, r.target_fraction, r.attempts, interior
    ));
    global.say(format!("worst overlap {:.2} % of d_s", 100.0 * r.worst_overlap));
    let e = &settings.effects;
    let noise =
        if e.photons.is_some() || e.read_noise.is_some() { format!("{:.1}", e.cnr()) } else { "∞".into() };
    global.say(format!(
        "image: {}-bit, {} particles, contrast-to-noise {noise}",
        e.bits.bits(),
        if e.bright { "bright" } else { "dark" }
    ));
    global.say(format!(
        "time: packing {:.2} s, rendering {:.2} s, writing {:.2} s",
        scene.pack_seconds, scene.render_seconds, write_seconds
    ));
    global.say(format!("wrote {}/{{stack.tif, truth.csv, scene.toml}}", out.display()));
    Ok(())
}

/// `rims render OUT --cycles N`: pack, move through the cycles, then render and write one cycle at a
/// time (each stack is parallel inside, so memory stays at one volume).
fn run_series(
    out: &std::path::Path,
    scene: &SceneSettings,
    series: &SeriesSettings,
    global: &Global,
) -> Result<()> {
    let bx = scene.packing.box_mm;
    let (_, view) = series.view(bx)?;
    let grid = synth::scene_grid(view, scene.voxel);
    global.say(format!(
        "rims render: {} cycles of {} × {} × {} voxels of {}; packing then moving ({} flux, S_r = {}, θ_max = {}°, \
         RMS step {} mm per cycle, shear {} per cycle)",
        series.cycles,
        grid.nx,
        grid.ny,
        grid.nz,
        scene.voxel,
        series.flux,
        series.sr,
        series.theta_max_deg,
        series.rms_step,
        series.shear
    ));
    let t = Instant::now();
    let bar = global.bar(u64::from(series.cycles), "move");
    let exp = series::make_series(scene, series, &bar)?;
    bar.finish_and_clear();
    let move_seconds = t.elapsed().as_secs_f64();

    std::fs::create_dir_all(out)
        .with_context(|| format!("{}: cannot create output folder", out.display()))?;
    let t = Instant::now();
    let bar = global.bar(u64::from(series.cycles), "render");
    for frame in 0..exp.cycles.len() {
        let volume = exp.render_cycle(frame, scene, &ProgressBar::hidden())?;
        write_tiff(
            &out.join(rims::io::experiment::cycle_file_name(frame as u64)),
            &volume,
            scene.effects.bits,
        )?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    let render_seconds = t.elapsed().as_secs_f64();
    let truth = exp.truth_in_view();
    write_positions(&out.join("truth.csv"), &truth)?;
    if let Some(profiles) = exp.continuum_profiles() {
        rims::io::tables::write_profiles(&out.join("continuum.csv"), &profiles)?;
    }
    let toml = series::series_toml(scene, series, &exp)?;
    let path = out.join("series.toml");
    write_atomic_bytes(&path, toml.as_bytes())
        .with_context(|| format!("{}: cannot write", path.display()))?;

    let r = &exp.pack;
    global.say(format!(
        "spheres: {} small (d = {} mm), {} large (d = {} mm); solid fraction {:.3}; A = {:.3} mm",
        r.n_small, scene.packing.d_small, r.n_large, scene.packing.d_large, r.fraction, exp.amplitude
    ));
    let [ds, dl] = rims::score::drift::mean_drift(&exp.truth());
    global.say(format!(
        "mean vertical drift per cycle: small {ds:+.4} mm, large {dl:+.4} mm; worst overlap after relaxing \
         {:.4} mm ({} of {} cycles not converged)",
        exp.relax.iter().map(|s| s.worst_overlap).fold(0.0, f64::max),
        exp.relax.iter().filter(|s| !s.converged).count(),
        exp.relax.len()
    ));
    for w in &exp.warnings {
        eprintln!("rims: warning: {w}");
    }
    if let Some(f) = exp.followed() {
        global.say(format!(
            "the spheres followed their continuum: small spheres' mean height {:+.3} mm over the series, \
             the solution's {:+.3} mm ({:.1} %; continuum.csv holds the solution)",
            f.spheres_mm,
            f.solution_mm,
            100.0 * f.ratio()
        ));
        if f.departs() {
            global.say(format!(
                "rims: warning: the spheres realised {:.0} % of the drift their continuum imposed, so S_r = {} is \
                 not this series' truth: loosen the packing (--fraction) or lower --sr",
                100.0 * f.ratio(),
                series.sr
            ));
        }
    }
    global.say(format!(
        "truth: {} rows in the field of view ({} × {} × {} mm); time: moving {move_seconds:.2} s, rendering and \
         writing {render_seconds:.2} s",
        truth.len(),
        view.lx(),
        view.ly(),
        view.lz()
    ));
    global.say(format!(
        "wrote {}/{{cycle_0000.tif … cycle_{:04}.tif, truth.csv, series.toml{}}}",
        out.display(),
        exp.cycles.len() - 1,
        if exp.continuum.is_some() { ", continuum.csv" } else { "" }
    ));
    Ok(())
}
