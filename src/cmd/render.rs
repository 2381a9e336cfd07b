//! `rims render`: flags → validated scene settings → one library call → `OUT/stack.tif`,
//! `OUT/truth.csv`, `OUT/scene.toml` (each written atomically), then a summary with units.

use crate::cmd::Global;
use anyhow::{Context, Result, bail};
use rims::geometry::{BoxMm, VoxelSize, parse_pair};
use rims::io::atomic::write_atomic_bytes;
use rims::io::stack::{BitDepth, write_tiff};
use rims::io::tables::write_positions;
use rims::synth::{self, Effects, PackSettings, SceneSettings, Streaks, render::STREAK_WIDTH};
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
        required_unless_present = "scene",
        conflicts_with = "scene"
    )]
    pub box_mm: Option<BoxMm>,
    /// Voxel size DX,DY,DZ in mm.
    #[arg(long, value_name = "DX,DY,DZ", required_unless_present = "scene")]
    pub voxel: Option<VoxelSize>,
    /// Sphere diameters DS,DL in mm (small, large).
    #[arg(long, value_name = "DS,DL", required_unless_present = "scene", conflicts_with = "scene")]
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

    fn settings(&self) -> Result<SceneSettings> {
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
