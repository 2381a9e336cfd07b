//! Pipeline files (`pipelines/*.toml`): the raw TOML tables (serde, unknown keys rejected) and
//! [`Pipeline::load`], the one place where every value is checked before any work. Each error names
//! the file and the key (`pipelines/x.toml: locate.max_chi2: must be > 0`).

use crate::fields::{Kernel, ProfileSettings};
use crate::geometry::{BoxMm, VoxelSize};
use crate::link::{LinkParams, LinkSettings, Method};
use crate::locate::{Coarsen, LocateSettings};
use crate::preprocess::{Polarity, PreprocessSettings, Toggle};
use crate::stats::{StatsOptions, StatsSettings};
use crate::theory::FluxKind;
use crate::theory::fit::{FitParams, FitSettings, ModelChoice, Scale};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A pipeline file that cannot be used: the file and the key at fault.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{}: cannot read", file.display())]
    Read { file: PathBuf, source: std::io::Error },
    #[error("{}: line {line}, column {column}: {message}", file.display())]
    Parse { file: PathBuf, line: usize, column: usize, message: String },
    #[error("{}: {key}: {problem}", file.display())]
    Invalid { file: PathBuf, key: String, problem: String },
}

/// What to do with a cycle whose stack is missing, unreadable or unusable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum OnBadCycle {
    /// Report it (file name and reason) and go on without it.
    #[default]
    Skip,
    /// Stop the run with an error naming the file.
    Fail,
}

/// How a cycle's index is read from an entry of the experiment folder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Naming {
    /// The last number in the file or folder name (`cycle_007.tif` → 7), as `io::experiment` does.
    #[default]
    LastNumber,
}

/// `[input]`: the experiment folder of real scans.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputTable {
    /// Folder of stacks (TIFF files or folders of slices), relative to the pipeline file.
    pub folder: PathBuf,
    #[serde(default)]
    pub naming: Naming,
    /// Only cycles `first ≤ cycle ≤ last` (by the number in the name).
    pub first: Option<u64>,
    pub last: Option<u64>,
}

/// `[demo]`: render a synthetic experiment instead of reading scans.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoTable {
    /// Number of cycles (stacks) to render.
    pub cycles: u32,
    pub seed: u64,
    /// Small spheres' share of the solid volume.
    pub phi: f64,
    /// Contrast-to-noise ratio of the rendered scans.
    #[serde(default = "default_demo_cnr")]
    pub cnr: f64,
    /// RMS diffusive 3D step of a sphere per cycle (mm).
    #[serde(default = "default_demo_step")]
    pub rms_step: f64,
    /// Mixed start instead of layered (large at the bottom).
    #[serde(default)]
    pub mixed: bool,
    /// Solid fraction of the starting packing (default: synth's dense packing). A looser packing leaves
    /// the spheres room to pass each other, so the driven segregation is not all undone by the overlap
    /// relaxation of each cycle.
    pub fraction: Option<f64>,
    /// Segregation driven in the series: S_r per cycle (0: none, a purely diffusive series).
    #[serde(default)]
    pub sr: f64,
    /// Flux of the driven segregation: "quadratic" or "cubic" (with `kappa`).
    #[serde(default = "default_demo_flux")]
    pub flux: String,
    #[serde(default)]
    pub kappa: f64,
}

fn default_demo_flux() -> String {
    "quadratic".into()
}

fn default_demo_cnr() -> f64 {
    10.0
}
fn default_demo_step() -> f64 {
    0.15
}

/// An axis of the stack files that runs against CONVENTIONS.md and must be mirrored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    X,
    Y,
    Z,
}

/// `[geometry]`: voxel size, orientation, region of interest (the box interior) and diameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeometryTable {
    /// `[dx, dy, dz]` in mm; default: the size recorded in each TIFF.
    pub voxel: Option<[f64; 3]>,
    /// Axes to mirror so the stack follows CONVENTIONS.md (`"z"` when row 0 is the bottom).
    #[serde(default)]
    pub flip: Vec<Axis>,
    /// Box interior `[LX, LY, LZ]` in mm: the region of interest and the volume of the profiles.
    #[serde(rename = "box")]
    pub box_mm: [f64; 3],
    /// Corner of the box interior in the stack's coordinates (mm); default `[0, 0, 0]`.
    #[serde(default)]
    pub origin: [f64; 3],
    /// Small and large sphere diameters in mm.
    pub diameters: [f64; 2],
}

/// `[preprocess]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PreprocessTable {
    pub polarity: Polarity,
    pub flatten: Toggle,
    pub destreak: Toggle,
    pub auto_threshold: f32,
}

impl Default for PreprocessTable {
    fn default() -> Self {
        let d = PreprocessSettings::default();
        Self {
            polarity: d.polarity,
            flatten: d.flatten,
            destreak: d.destreak,
            auto_threshold: d.auto_threshold,
        }
    }
}

/// Block size of the coarse χ² maps: `"auto"` or a whole number.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum CoarsenValue {
    Factor(i64),
    Word(String),
}

/// `[locate]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LocateTable {
    pub edge: Option<f64>,
    pub coarsen: CoarsenValue,
    pub max_chi2: f64,
    pub min_separation: f64,
    pub margin: f64,
    pub iterations: i64,
    pub fit_model: bool,
    pub fixed_radii: bool,
    pub residual_rounds: i64,
}

impl Default for LocateTable {
    fn default() -> Self {
        let d = LocateSettings::default();
        Self {
            edge: d.edge,
            coarsen: CoarsenValue::Word("auto".into()),
            max_chi2: d.max_chi2,
            min_separation: d.min_separation,
            margin: d.margin,
            iterations: d.iterations as i64,
            fit_model: d.fit_model,
            fixed_radii: d.fixed_radii,
            residual_rounds: d.residual_rounds as i64,
        }
    }
}

/// `[link]`: linking between cycles (the `link` stage).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkTable {
    /// Search radius in mm; default 0.6 × each species' diameter.
    pub search_radius: Option<f64>,
    /// Cycles a track may go undetected.
    pub memory: i64,
    pub predict: bool,
    pub drift: bool,
    /// `"assignment"` (optimal) or `"greedy"`.
    pub method: String,
    pub ambiguity: f64,
    pub max_component: i64,
}

impl Default for LinkTable {
    /// The library's defaults, so the pipeline file and `rims link` agree.
    fn default() -> Self {
        let d = LinkParams::default();
        Self {
            search_radius: d.search_radius,
            memory: d.memory as i64,
            predict: d.predict,
            drift: d.drift,
            method: match d.method {
                Method::Assignment => "assignment",
                Method::Greedy => "greedy",
            }
            .into(),
            ambiguity: d.ambiguity,
            max_component: d.max_component as i64,
        }
    }
}

/// `[profiles]`: volume-fraction profiles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProfilesTable {
    /// Bin height in mm; must divide the box height. Default: the divisor nearest the small diameter.
    pub bin: Option<f64>,
    /// `"slab"`, `"gaussian"` or `"lucy"`.
    pub kernel: String,
    /// Kernel width in mm (gaussian, lucy).
    pub width: Option<f64>,
}

impl Default for ProfilesTable {
    fn default() -> Self {
        Self { bin: None, kernel: "slab".into(), width: None }
    }
}

/// `[stats]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StatsTable {
    pub tolerance: f64,
    pub final_window: i64,
    pub phi_bins: i64,
    pub dz_bins: i64,
    pub tau_max: Option<i64>,
    pub bootstrap: i64,
    pub seed: u64,
    pub neighbour_radius: Option<f64>,
}

impl Default for StatsTable {
    fn default() -> Self {
        let d = StatsOptions::default();
        Self {
            tolerance: d.tolerance,
            final_window: d.final_window as i64,
            phi_bins: d.phi_bins as i64,
            dz_bins: d.dz_bins as i64,
            tau_max: None,
            bootstrap: d.bootstrap as i64,
            seed: d.seed,
            neighbour_radius: None,
        }
    }
}

/// `[fit]`: the segregation-theory fit of the profiles (the `fit` stage).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FitTable {
    /// `"quadratic"`, `"cubic"` or `"auto"` (fit both, choose by the criterion).
    pub model: String,
    /// Shear amplitude θ_max in degrees (A = h tan θ_max).
    pub theta_max: f64,
    /// Fill height h in mm; default the box height.
    pub fill_height: Option<f64>,
    /// Wall layers (mm) left out of the fit at the floor and the top, where the measured φ shows
    /// the walls' exclusion of the large spheres rather than the composition; default 1.5 d_l.
    pub wall_margin: Option<f64>,
}

impl Default for FitTable {
    fn default() -> Self {
        Self { model: "auto".into(), theta_max: 30.0, fill_height: None, wall_margin: None }
    }
}

/// `[figures]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FiguresTable {
    pub enabled: bool,
}

impl Default for FiguresTable {
    fn default() -> Self {
        Self { enabled: true }
    }
}

/// `[checks]`: thresholds of the warnings in the report.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChecksTable {
    /// A cycle with fewer located spheres is flagged.
    pub min_particles: i64,
    /// A cycle whose contrast-to-noise ratio is lower is flagged.
    pub min_cnr: f64,
}

impl Default for ChecksTable {
    fn default() -> Self {
        Self { min_particles: 10, min_cnr: 5.0 }
    }
}

/// The whole pipeline file as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PipelineFile {
    /// Name of the pipeline: part of the output folder's identity.
    pub name: String,
    /// Default output folder, relative to the pipeline file.
    pub out: PathBuf,
    #[serde(default)]
    pub on_bad_cycle: OnBadCycle,
    /// Memory budget (GiB) for the cycles located at the same time.
    #[serde(default = "default_memory")]
    pub memory_gb: f64,
    pub input: Option<InputTable>,
    pub demo: Option<DemoTable>,
    pub geometry: GeometryTable,
    #[serde(default)]
    pub preprocess: PreprocessTable,
    #[serde(default)]
    pub locate: LocateTable,
    #[serde(default)]
    pub link: LinkTable,
    #[serde(default)]
    pub profiles: ProfilesTable,
    #[serde(default)]
    pub stats: StatsTable,
    #[serde(default)]
    pub fit: FitTable,
    #[serde(default)]
    pub figures: FiguresTable,
    #[serde(default)]
    pub checks: ChecksTable,
}

fn default_memory() -> f64 {
    2.0
}

/// Where the cycles come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Source {
    /// An experiment folder (absolute or relative to the working directory) and a cycle range.
    Folder { folder: PathBuf, first: Option<u64>, last: Option<u64> },
    /// A synthetic experiment rendered into the output folder.
    Demo(DemoTable),
}

/// Fit model choice, kept as data until the theory stage consumes it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FitModel {
    Quadratic,
    Cubic,
    Auto,
}

/// A validated pipeline: every stage's settings, checked, plus the raw file for keys and reports.
#[derive(Debug, Clone)]
pub struct Pipeline {
    /// The pipeline file it came from.
    pub file: PathBuf,
    pub raw: PipelineFile,
    pub source: Source,
    /// Default output folder (resolved against the pipeline file's folder).
    pub out: PathBuf,
    pub voxel: Option<VoxelSize>,
    pub flip: Vec<Axis>,
    /// Region of interest in the stack's coordinates (mm): corner and size.
    pub origin: [f64; 3],
    pub box_mm: BoxMm,
    pub locate: LocateSettings,
    pub profiles: ProfileSettings,
    pub stats: StatsSettings,
    pub fit_model: FitModel,
    pub link: LinkSettings,
    pub fit: FitSettings,
    pub memory_bytes: f64,
    pub min_particles: usize,
}

struct Checker<'a> {
    file: &'a Path,
}

impl Checker<'_> {
    fn bad(&self, key: &str, problem: impl Into<String>) -> ConfigError {
        ConfigError::Invalid { file: self.file.to_path_buf(), key: key.to_string(), problem: problem.into() }
    }
    fn positive(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        if v.is_finite() && v > 0.0 { Ok(v) } else { Err(self.bad(key, format!("must be > 0 (got {v})"))) }
    }
    fn fraction(&self, key: &str, v: f64, lo_open: bool, hi_closed: bool) -> Result<f64, ConfigError> {
        let lo_ok = if lo_open { v > 0.0 } else { v >= 0.0 };
        let hi_ok = if hi_closed { v <= 1.0 } else { v < 1.0 };
        if v.is_finite() && lo_ok && hi_ok {
            Ok(v)
        } else {
            let range =
                format!("{}0, 1{}", if lo_open { "(" } else { "[" }, if hi_closed { "]" } else { ")" });
            Err(self.bad(key, format!("must be in {range} (got {v})")))
        }
    }
    fn count(&self, key: &str, v: i64, min: i64) -> Result<usize, ConfigError> {
        if v >= min {
            Ok(v as usize)
        } else {
            Err(self.bad(key, format!("must be a whole number ≥ {min} (got {v})")))
        }
    }
}

impl Pipeline {
    /// Read and validate a pipeline file.
    pub fn load(file: &Path) -> Result<Pipeline, ConfigError> {
        let text = std::fs::read_to_string(file)
            .map_err(|source| ConfigError::Read { file: file.to_path_buf(), source })?;
        Self::parse(file, &text)
    }

    /// Validate the text of a pipeline file (`file` names it in errors and anchors relative paths).
    pub fn parse(file: &Path, text: &str) -> Result<Pipeline, ConfigError> {
        let raw: PipelineFile = toml::from_str(text).map_err(|e| {
            let start = e.span().map_or(0, |s| s.start);
            let (line, column) = line_col(text, start);
            let message = e.message().trim().replace('\n', " ");
            let message = match table_at(text, start) {
                Some(t) => format!("[{t}]: {message}"),
                None => message,
            };
            ConfigError::Parse { file: file.to_path_buf(), line, column, message }
        })?;
        Self::validate(file, raw)
    }

    /// Check every value of `raw`; the first problem found is returned, naming its key.
    pub fn validate(file: &Path, raw: PipelineFile) -> Result<Pipeline, ConfigError> {
        let c = Checker { file };
        let base = file.parent().map(Path::to_path_buf).unwrap_or_default();
        let join = |rel: &Path| normalise(&base.join(rel));
        if raw.name.trim().is_empty() {
            return Err(c.bad("name", "must not be empty"));
        }
        let source = match (&raw.input, &raw.demo) {
            (Some(_), Some(_)) => return Err(c.bad("demo", "give either [input] or [demo], not both")),
            (None, None) => return Err(c.bad("input", "missing: give [input] (scans) or [demo] (synthetic)")),
            (Some(i), None) => {
                if let (Some(a), Some(b)) = (i.first, i.last)
                    && a > b
                {
                    return Err(c.bad("input.last", format!("must be ≥ input.first = {a} (got {b})")));
                }
                Source::Folder { folder: join(&i.folder), first: i.first, last: i.last }
            }
            (None, Some(d)) => {
                if d.cycles < 2 {
                    return Err(c.bad("demo.cycles", format!("must be ≥ 2 (got {})", d.cycles)));
                }
                c.fraction("demo.phi", d.phi, true, false)?;
                c.positive("demo.cnr", d.cnr)?;
                c.positive("demo.rms_step", d.rms_step)?;
                if !(d.sr.is_finite() && d.sr >= 0.0) {
                    return Err(c.bad("demo.sr", format!("must be ≥ 0 (got {})", d.sr)));
                }
                if let Some(f) = d.fraction {
                    c.fraction("demo.fraction", f, true, false)?;
                }
                match d.flux.as_str() {
                    "quadratic" => {}
                    "cubic" => {
                        c.fraction("demo.kappa", d.kappa, false, false)?;
                    }
                    other => {
                        return Err(c.bad(
                            "demo.flux",
                            format!("expected \"quadratic\" or \"cubic\" (got {other:?})"),
                        ));
                    }
                }
                if raw.geometry.voxel.is_none() {
                    return Err(c.bad("geometry.voxel", "needed for [demo] (the voxel size to render at)"));
                }
                if raw.geometry.origin != [0.0; 3] {
                    return Err(
                        c.bad("geometry.origin", "must be [0, 0, 0] for [demo] (the stack is the box)")
                    );
                }
                Source::Demo(d.clone())
            }
        };
        if raw.out.as_os_str().is_empty() {
            return Err(c.bad("out", "must name a folder"));
        }
        let out = join(&raw.out);
        c.positive("memory_gb", raw.memory_gb)?;

        let g = &raw.geometry;
        let voxel = match g.voxel {
            Some([dx, dy, dz]) => {
                for (k, v) in
                    [("geometry.voxel[0]", dx), ("geometry.voxel[1]", dy), ("geometry.voxel[2]", dz)]
                {
                    c.positive(k, v)?;
                }
                Some(VoxelSize::new(dx, dy, dz).map_err(|e| c.bad("geometry.voxel", e.to_string()))?)
            }
            None => None,
        };
        for (n, v) in g.box_mm.iter().enumerate() {
            c.positive(&format!("geometry.box[{n}]"), *v)?;
        }
        for (n, v) in g.origin.iter().enumerate() {
            if !(v.is_finite() && *v >= 0.0) {
                return Err(c.bad(&format!("geometry.origin[{n}]"), format!("must be ≥ 0 mm (got {v})")));
            }
        }
        let box_mm = BoxMm::new(g.box_mm[0], g.box_mm[1], g.box_mm[2])
            .map_err(|e| c.bad("geometry.box", e.to_string()))?;
        let [ds, dl] = g.diameters;
        c.positive("geometry.diameters[0]", ds)?;
        c.positive("geometry.diameters[1]", dl)?;
        if dl < ds {
            return Err(
                c.bad("geometry.diameters", format!("large diameter {dl} mm is below the small {ds} mm"))
            );
        }
        if dl > g.box_mm.iter().copied().fold(f64::INFINITY, f64::min) {
            return Err(
                c.bad("geometry.diameters[1]", format!("{dl} mm does not fit the box {:?} mm", g.box_mm))
            );
        }
        let mut flip = g.flip.clone();
        flip.sort_by_key(|a| *a as u8);
        if flip.windows(2).any(|w| w[0] == w[1]) {
            return Err(c.bad("geometry.flip", "names an axis twice"));
        }

        let p = &raw.preprocess;
        c.positive("preprocess.auto_threshold", p.auto_threshold as f64)?;
        let preprocess = PreprocessSettings {
            polarity: p.polarity,
            flatten: p.flatten,
            destreak: p.destreak,
            auto_threshold: p.auto_threshold,
        };

        let l = &raw.locate;
        let coarsen = match &l.coarsen {
            CoarsenValue::Word(w) if w == "auto" => Coarsen::Auto,
            CoarsenValue::Factor(f) => Coarsen::Factor(c.count("locate.coarsen", *f, 1)?),
            CoarsenValue::Word(w) => {
                return Err(
                    c.bad("locate.coarsen", format!("expected \"auto\" or a whole number (got {w:?})"))
                );
            }
        };
        if let Some(w) = l.edge {
            c.positive("locate.edge", w)?;
            if w >= 0.5 * ds {
                return Err(c.bad("locate.edge", format!("{w} mm must be below half the small diameter")));
            }
        }
        let locate = LocateSettings {
            diameters: g.diameters,
            edge: l.edge,
            coarsen,
            max_chi2: c.positive("locate.max_chi2", l.max_chi2)?,
            min_separation: c.fraction("locate.min_separation", l.min_separation, true, false)?,
            margin: c.fraction("locate.margin", l.margin, true, true)?,
            iterations: c.count("locate.iterations", l.iterations, 1)?,
            fit_model: l.fit_model,
            fixed_radii: l.fixed_radii,
            radius_prior: LocateSettings::default().radius_prior,
            residual_rounds: c.count("locate.residual_rounds", l.residual_rounds, 0)?,
            preprocess,
        };

        let k = &raw.link;
        if let Some(r) = k.search_radius {
            c.positive("link.search_radius", r)?;
        }
        c.count("link.memory", k.memory, 0)?;
        if k.memory > u32::MAX as i64 {
            return Err(c.bad("link.memory", "too large"));
        }
        if !matches!(k.method.as_str(), "assignment" | "greedy") {
            return Err(
                c.bad("link.method", format!("expected \"assignment\" or \"greedy\" (got {:?})", k.method))
            );
        }
        c.fraction("link.ambiguity", k.ambiguity, false, false)?;
        let link = LinkParams {
            search_radius: k.search_radius,
            memory: k.memory as u32,
            predict: k.predict,
            drift: k.drift,
            method: if k.method == "greedy" { Method::Greedy } else { Method::Assignment },
            max_component: c.count("link.max_component", k.max_component, 2)?,
            ambiguity: k.ambiguity,
        }
        .validate()
        .map_err(|e| c.bad("link", e.to_string()))?;

        let pr = &raw.profiles;
        // Default: the bin nearest the small diameter that divides the box height equally.
        let bin = pr.bin.unwrap_or_else(|| box_mm.lz() / (box_mm.lz() / ds).round().max(1.0));
        c.positive("profiles.bin", bin)?;
        if bin > box_mm.lz() {
            return Err(
                c.bad("profiles.bin", format!("{bin} mm is taller than the box ({} mm)", box_mm.lz()))
            );
        }
        let bins = box_mm.lz() / bin;
        if (bins - bins.round()).abs() > 1e-6 * bins.max(1.0) {
            return Err(c.bad(
                "profiles.bin",
                format!(
                    "{bin} mm must divide the box height geometry.box[2] = {} mm into equal bins (the fit needs them)",
                    box_mm.lz()
                ),
            ));
        }
        let kernel = match (pr.kernel.as_str(), pr.width) {
            ("slab", None) => Kernel::Slab,
            ("slab", Some(_)) => {
                return Err(c.bad("profiles.width", "only for kernel = \"gaussian\" or \"lucy\""));
            }
            ("gaussian" | "lucy", None) => {
                return Err(c.bad("profiles.width", format!("kernel = {:?} needs a width (mm)", pr.kernel)));
            }
            ("gaussian", Some(w)) => Kernel::Gaussian { width: c.positive("profiles.width", w)? },
            ("lucy", Some(w)) => Kernel::Lucy { width: c.positive("profiles.width", w)? },
            (other, _) => {
                return Err(c.bad(
                    "profiles.kernel",
                    format!("expected \"slab\", \"gaussian\" or \"lucy\" (got {other:?})"),
                ));
            }
        };
        let profiles =
            ProfileSettings::new(box_mm, bin, kernel).map_err(|e| c.bad("profiles", e.to_string()))?;

        let s = &raw.stats;
        let opts = StatsOptions {
            tolerance: c.fraction("stats.tolerance", s.tolerance, true, false)?,
            final_window: c.count("stats.final_window", s.final_window, 1)?,
            phi_bins: c.count("stats.phi_bins", s.phi_bins, 1)?,
            dz_bins: c.count("stats.dz_bins", s.dz_bins, 1)?,
            tau_max: match s.tau_max {
                Some(t) => Some(c.count("stats.tau_max", t, 1)?.min(u32::MAX as usize) as u32),
                None => None,
            },
            bootstrap: c.count("stats.bootstrap", s.bootstrap, 0)?,
            seed: s.seed,
            neighbour_radius: match s.neighbour_radius {
                Some(r) => Some(c.positive("stats.neighbour_radius", r)?),
                None => None,
            },
        };
        let stats = StatsSettings::new(profiles, opts).map_err(|e| c.bad("stats", e.to_string()))?;

        let f = &raw.fit;
        let fit_model = match f.model.as_str() {
            "quadratic" => FitModel::Quadratic,
            "cubic" => FitModel::Cubic,
            "auto" => FitModel::Auto,
            other => {
                return Err(c.bad(
                    "fit.model",
                    format!("expected \"quadratic\", \"cubic\" or \"auto\" (got {other:?})"),
                ));
            }
        };
        if !(f.theta_max.is_finite() && f.theta_max > 0.0 && f.theta_max < 90.0) {
            return Err(c.bad("fit.theta_max", format!("must be in (0, 90) degrees (got {})", f.theta_max)));
        }
        if let Some(h) = f.fill_height {
            c.positive("fit.fill_height", h)?;
        }
        let mut fp = FitParams::new(match fit_model {
            FitModel::Quadratic => ModelChoice::Fixed(FluxKind::Quadratic),
            FitModel::Cubic => ModelChoice::Fixed(FluxKind::Cubic),
            FitModel::Auto => ModelChoice::Auto,
        });
        fp.scale = Scale::ThetaMaxDeg(f.theta_max);
        fp.height = f.fill_height;
        fp.wall_margin = match f.wall_margin {
            Some(m) if !(m.is_finite() && m >= 0.0) => {
                return Err(c.bad("fit.wall_margin", format!("must be a finite number ≥ 0 mm (got {m})")));
            }
            Some(m) => m,
            None => 1.5 * raw.geometry.diameters[1],
        };
        let fit = fp.validate().map_err(|e| c.bad("fit", e.to_string()))?;
        let min_particles = c.count("checks.min_particles", raw.checks.min_particles, 0)?;
        c.positive("checks.min_cnr", raw.checks.min_cnr)?;

        Ok(Pipeline {
            file: file.to_path_buf(),
            source,
            out,
            voxel,
            flip,
            origin: g.origin,
            box_mm,
            locate,
            profiles,
            stats,
            fit_model,
            link,
            fit,
            memory_bytes: raw.memory_gb * 1024.0 * 1024.0 * 1024.0,
            min_particles,
            raw,
        })
    }
}

/// `a/b/../c` → `a/c` without touching the file system (the folders may not exist yet).
fn normalise(path: &Path) -> PathBuf {
    use std::path::Component;
    let mut out = PathBuf::new();
    for c in path.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir if matches!(out.components().next_back(), Some(Component::Normal(_))) => {
                out.pop();
            }
            other => out.push(other),
        }
    }
    out
}

/// The `[table]` header in force at a byte offset, if any.
fn table_at(text: &str, offset: usize) -> Option<String> {
    let before = &text[..offset.min(text.len())];
    before
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('['))
        .map(|l| l.trim_matches(['[', ']']).trim().to_string())
}

/// 1-based line and column of a byte offset.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, column)
}

#[cfg(test)]
mod tests {
    use super::*;

    const MIN: &str = r#"
name = "t"
out = "out"
[input]
folder = "scans"
[geometry]
box = [10.0, 10.0, 20.0]
diameters = [2.0, 4.0]
"#;

    fn err(extra: &str) -> String {
        match Pipeline::parse(Path::new("p.toml"), &format!("{MIN}{extra}")) {
            Ok(_) => panic!("accepted {extra:?}"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn minimal_file_is_valid_and_resolves_paths() {
        let p = Pipeline::parse(Path::new("pipes/p.toml"), MIN).unwrap();
        assert_eq!(p.out, Path::new("pipes/out"));
        assert_eq!(p.source, Source::Folder { folder: "pipes/scans".into(), first: None, last: None });
        assert_eq!(p.profiles.bin(), 2.0);
        let e = err("[profiles]\nbin = 3.0\n");
        assert!(e.starts_with("p.toml: profiles.bin: 3 mm must divide the box height"), "{e}");
    }

    #[test]
    fn errors_name_the_key() {
        assert_eq!(err("[locate]\nmax_chi2 = -1.0\n"), "p.toml: locate.max_chi2: must be > 0 (got -1)");
        assert!(err("[profiles]\nkernel = \"box\"\n").starts_with("p.toml: profiles.kernel: expected"));
        assert!(err("[stats]\ntolerance = 2.0\n").starts_with("p.toml: stats.tolerance: must be in (0, 1)"));
        assert!(err("[locate]\nwhatever = 1\n").contains("unknown field `whatever`"));
        assert!(err("[fit]\nwall_margin = -1.0\n").starts_with("p.toml: fit.wall_margin: must be a finite"));
        // Default wall margin: 1.5 d_l.
        assert_eq!(Pipeline::parse(Path::new("p.toml"), MIN).unwrap().fit.params().wall_margin, 6.0);
        assert!(
            err("[locate]\nwhatever = 1\n").starts_with("p.toml: line 10, column 1: [locate]: unknown field")
        );
    }
}
