//! Synthetic scenes with ground truth: dense bidisperse packings ([`packing`]) rendered as
//! laser-sheet stacks ([`render`]), each imaging effect a switchable step. Every accuracy figure of
//! the later stages is measured against these scenes.

pub mod demo;
pub mod packing;
pub mod render;
pub mod series;
pub mod tracks;

pub use packing::{
    PackReport, PackSettings, Packing, RelaxOptions, RelaxStats, extent, overlapping_share, pack, relax,
};
pub use render::{Effects, Streaks, gaussian_kernel, render, scene_grid};

use crate::geometry::VoxelSize;
use crate::table::{Particle, Positions, Species};
use crate::volume::Volume;
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// One sphere of a scene: centre (mm, CONVENTIONS axes), radius (mm) and species.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    pub center: [f64; 3],
    pub radius: f64,
    pub species: Species,
}

impl Sphere {
    /// The positions-table row of this sphere in cycle `frame`.
    pub fn particle(&self, frame: u32) -> Particle {
        Particle::new(frame, self.center, 2.0 * self.radius, self.species)
    }
}

/// The spheres as a positions table (one frame).
pub fn positions(spheres: &[Sphere], frame: u32) -> Positions {
    Positions::new(spheres.iter().map(|s| s.particle(frame)).collect())
}

/// Errors of scene settings, packing and rendering: each names the parameter at fault.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SynthError {
    #[error("{name}{}: {why}", if value.is_empty() { String::new() } else { format!(" = {value}") })]
    Invalid { name: &'static str, value: String, why: String },
    #[error(
        "could not pack the spheres without overlap: worst overlap {worst:.4} d_s > tolerance {tol} d_s at \
         solid fraction {fraction:.3}; lower the fraction or enlarge the box"
    )]
    Overlap { worst: f64, tol: f64, fraction: f64 },
    /// A flux the series settings ask for that cannot be made.
    #[error("kappa = {kappa}: {source}")]
    Flux { kappa: f64, source: crate::theory::FluxError },
    /// Profile settings (the φ kernel of width `value`) that cannot be made.
    #[error("{name} = {value}: {source}")]
    Profile { name: &'static str, value: f64, source: crate::fields::FieldError },
    #[error("series step: {source}")]
    Step { source: tracks::SeriesError },
    #[error("series solver: {source}")]
    Solver { source: crate::theory::SolveError },
    #[error("scene file: {0}")]
    SceneFile(String),
    #[error("scene file: {0}")]
    SceneToml(TomlError),
    #[error("scene file: cannot write the {what} as TOML: {source}")]
    WriteToml { what: &'static str, source: toml::ser::Error },
}

/// A TOML parse error on one line, as every error is printed: toml's own text is a multi-line
/// excerpt of the file. Not its source, so that the chain does not print it again in full.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}", .0.to_string().trim().replace('\n', " "))]
pub struct TomlError(pub toml::de::Error);

impl From<toml::de::Error> for SynthError {
    fn from(e: toml::de::Error) -> Self {
        SynthError::SceneToml(TomlError(e))
    }
}

/// Everything that defines a scene, so it can be made again exactly (`OUT/scene.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneSettings {
    /// Seed of the packing and of the imaging noise.
    pub seed: u64,
    /// Voxel size `[dx, dy, dz]` in mm.
    pub voxel: VoxelSize,
    pub packing: PackSettings,
    pub effects: Effects,
}

impl SceneSettings {
    /// Validate every part once, before any work; the error names the parameter at fault.
    pub fn validate(&self) -> Result<(), SynthError> {
        self.packing.validate()?;
        self.effects.validate()?;
        let b = self.packing.box_mm;
        for (name, d, l) in [
            ("voxel size dx", self.voxel.dx(), b.lx()),
            ("voxel size dy", self.voxel.dy(), b.ly()),
            ("voxel size dz", self.voxel.dz(), b.lz()),
        ] {
            if d > l {
                return Err(SynthError::Invalid {
                    name,
                    value: d.to_string(),
                    why: format!("is larger than the box side {l} mm"),
                });
            }
        }
        let dmax = [self.voxel.dx(), self.voxel.dy(), self.voxel.dz()].into_iter().fold(0.0, f64::max);
        if self.packing.d_small < 2.0 * dmax {
            return Err(SynthError::Invalid {
                name: "small diameter d_s",
                value: self.packing.d_small.to_string(),
                why: format!("must span at least 2 voxels (largest voxel side {dmax} mm)"),
            });
        }
        let grid = scene_grid(b, self.voxel);
        let n = grid.nx as f64 * grid.ny as f64 * grid.nz as f64;
        if n > 2.0e9 {
            return Err(SynthError::Invalid {
                name: "voxel size",
                value: self.voxel.to_string(),
                why: format!("gives {n:.3e} voxels; more than 2e9 will not fit in memory"),
            });
        }
        Ok(())
    }
}

/// A made scene: the packing (truth) and its rendered stack, with the time each took.
#[derive(Debug, Clone)]
pub struct Scene {
    pub packing: Packing,
    pub volume: Volume,
    /// Wall-clock seconds spent packing.
    pub pack_seconds: f64,
    /// Wall-clock seconds spent rendering.
    pub render_seconds: f64,
}

/// Validate `settings`, pack, and render: the whole scene in one call. `bar` follows the rendering.
pub fn make_scene(settings: &SceneSettings, bar: &ProgressBar) -> Result<Scene, SynthError> {
    settings.validate()?;
    let t0 = Instant::now();
    bar.set_message("packing");
    let packing = pack(&settings.packing, settings.seed)?;
    bar.set_message("rendering");
    let t1 = Instant::now();
    let grid = scene_grid(settings.packing.box_mm, settings.voxel);
    let volume = render(&packing.spheres, &grid, &settings.effects, settings.seed, bar)?;
    let t2 = Instant::now();
    Ok(Scene {
        packing,
        volume,
        pack_seconds: (t1 - t0).as_secs_f64(),
        render_seconds: (t2 - t1).as_secs_f64(),
    })
}

/// `scene.toml`: the settings, then the packing report as a `[report]` table (informative; ignored
/// when the file is read back).
pub fn scene_toml(settings: &SceneSettings, report: &PackReport) -> Result<String, SynthError> {
    #[derive(Serialize)]
    struct Report<'a> {
        report: &'a PackReport,
    }
    let text = |source| SynthError::WriteToml { what: "settings", source };
    let head = toml::to_string(settings).map_err(text)?;
    let tail = toml::to_string(&Report { report }).map_err(text)?;
    Ok(format!("# rims synthetic scene: re-render with `rims render OUT --scene scene.toml`\n{head}\n{tail}"))
}

/// Read the settings back from the text of a `scene.toml` (its `[report]` table is skipped).
pub fn parse_scene_toml(text: &str) -> Result<SceneSettings, SynthError> {
    let mut table: toml::Table = toml::from_str(text)?;
    table.remove("report");
    let settings: SceneSettings = table.try_into()?;
    settings.validate()?;
    Ok(settings)
}
