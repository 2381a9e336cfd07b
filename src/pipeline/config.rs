//! Pipeline files (`pipelines/*.toml`): the file's tables are the stages' own settings types (serde,
//! unknown keys rejected, defaults from each type's `Default`), and [`Pipeline::load`] runs each
//! type's `validate` before any work. Each error names the file and the key
//! (`pipelines/x.toml: locate.max_chi2: must be > 0`).

use crate::fields::{ProfileParams, ProfileSettings};
use crate::geometry::{BoxMm, GeometryError, VoxelSize};
use crate::io::stack::ReadOptions;
use crate::link::{LinkParams, LinkSettings};
use crate::locate::LocateSettings;
use crate::preprocess::PreprocessSettings;
use crate::settings::Invalid;
use crate::stats::{StatsError, StatsParams, StatsSettings};
use crate::synth::demo::DemoParams;
use crate::theory::fit::{FitParams, FitSettings};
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
    #[error("{}: {key}: {source}", file.display())]
    Geometry { file: PathBuf, key: &'static str, source: GeometryError },
    #[error("{}: stats: {source}", file.display())]
    Stats { file: PathBuf, source: StatsError },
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
    /// The channel (from 1) of multi-channel ImageJ or OME-TIFF stacks.
    pub channel: Option<usize>,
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
    pub min_particles: usize,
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
    /// Memory budget (GiB) for the cycles located at the same time; a cycle whose locate alone
    /// exceeds it (10 B/voxel) is located in parts.
    #[serde(default = "default_memory")]
    pub memory_gb: f64,
    pub input: Option<InputTable>,
    pub demo: Option<DemoParams>,
    pub geometry: GeometryTable,
    #[serde(default)]
    pub preprocess: PreprocessSettings,
    #[serde(default)]
    pub locate: LocateSettings,
    #[serde(default)]
    pub link: LinkParams,
    #[serde(default)]
    pub profiles: ProfileParams,
    #[serde(default)]
    pub stats: StatsParams,
    #[serde(default)]
    pub fit: FitParams,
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
    Demo(DemoParams),
}

/// A validated pipeline: every stage's settings, checked, plus the file as written (for the report).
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
    pub link: LinkSettings,
    pub fit: FitSettings,
    pub memory_bytes: f64,
    /// How each cycle's stack is read (channel; the budget is the machine's unless the command line
    /// gives one).
    pub read: ReadOptions,
    pub min_particles: usize,
}

struct Checker<'a> {
    file: &'a Path,
}

impl Checker<'_> {
    fn bad(&self, key: &str, problem: impl Into<String>) -> ConfigError {
        ConfigError::Invalid { file: self.file.to_path_buf(), key: key.to_string(), problem: problem.into() }
    }
    fn geometry(&self, key: &'static str) -> impl FnOnce(GeometryError) -> ConfigError + '_ {
        move |source| ConfigError::Geometry { file: self.file.to_path_buf(), key, source }
    }
    fn positive(&self, key: &str, v: f64) -> Result<f64, ConfigError> {
        crate::settings::positive(key, v).map_err(|e| self.invalid("", e))
    }
    /// A stage's validation error, its key placed in `table`.
    fn invalid(&self, table: &str, e: Invalid) -> ConfigError {
        let e = if table.is_empty() { e } else { e.in_table(table) };
        ConfigError::Invalid { file: self.file.to_path_buf(), key: e.key, problem: e.problem }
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
                d.validate().map_err(|e| c.invalid("demo", e))?;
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
        let read =
            ReadOptions { channel: raw.input.as_ref().and_then(|i| i.channel), ..ReadOptions::default() };
        read.validate().map_err(|e| c.invalid("input", e))?;

        let g = &raw.geometry;
        let voxel = match g.voxel {
            Some([dx, dy, dz]) => {
                for (k, v) in
                    [("geometry.voxel[0]", dx), ("geometry.voxel[1]", dy), ("geometry.voxel[2]", dz)]
                {
                    c.positive(k, v)?;
                }
                Some(VoxelSize::new(dx, dy, dz).map_err(c.geometry("geometry.voxel"))?)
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
        let box_mm = BoxMm::new(g.box_mm[0], g.box_mm[1], g.box_mm[2]).map_err(c.geometry("geometry.box"))?;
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

        raw.preprocess.validate().map_err(|e| c.invalid("preprocess", e))?;
        let locate = LocateSettings { diameters: g.diameters, preprocess: raw.preprocess, ..raw.locate };
        locate.validate().map_err(|e| c.invalid("locate", e))?;
        let link = raw.link.clone().validate().map_err(|e| c.invalid("link", e))?;
        let profiles = raw.profiles.resolve(box_mm, ds).map_err(|e| c.invalid("profiles", e))?;
        let stats = StatsSettings::new(profiles, raw.stats).map_err(|e| match e {
            StatsError::Invalid(e) => c.invalid("stats", e),
            source => ConfigError::Stats { file: file.to_path_buf(), source },
        })?;
        // The pipeline makes its own profiles: their kernel is the one in [profiles].
        let given = (raw.fit.profile_kernel, raw.fit.profile_width);
        if given != (Default::default(), None) && given != (raw.profiles.kernel, raw.profiles.width) {
            return Err(c.bad(
                "fit.profile_kernel",
                "the pipeline's profiles are made with [profiles] kernel and width: set the kernel there",
            ));
        }
        let fit = raw
            .fit
            .clone()
            .for_diameters(g.diameters)
            .for_cross_section(box_mm.lx() * box_mm.ly())
            .for_profiles(&raw.profiles)
            .validate()
            .map_err(|e| c.invalid("fit", e))?;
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
            link,
            fit,
            memory_bytes: raw.memory_gb * crate::io::stack::GIB,
            read,
            min_particles: raw.checks.min_particles,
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
pub(crate) fn line_col(text: &str, offset: usize) -> (usize, usize) {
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
        // The paper's 2 mm bins in a 45 mm box: the nearest equal bins, said in the report.
        let p = Pipeline::parse(Path::new("p.toml"), &format!("{MIN}[profiles]\nbin = 3.0\n")).unwrap();
        assert!((p.profiles.bin() - 20.0 / 7.0).abs() < 1e-12);
        assert_eq!(p.profiles.asked_bin(), Some(3.0));
        assert!(p.profiles.bin_note().unwrap().contains("7 equal bins of 2.8571 mm"));
        let e = err("[profiles]\nbin = 30.0\n");
        assert!(e.starts_with("p.toml: profiles.bin: 30 mm is taller than the box"), "{e}");
    }

    #[test]
    fn errors_name_the_key() {
        assert_eq!(err("[locate]\nmax_chi2 = -1.0\n"), "p.toml: locate.max_chi2: must be > 0 (got -1)");
        let e = err("[profiles]\nkernel = \"box\"\n");
        assert!(e.starts_with("p.toml: line 10, column 10: [profiles]: unknown variant `box`"), "{e}");
        assert!(err("[link]\nmemory = -1\n").contains("[link]: invalid value: integer `-1`"));
        assert!(err("[link]\nmethod = \"nearest\"\n").contains("unknown variant `nearest`"));
        assert!(err("[fit]\nmodel = \"linear\"\n").contains("unknown variant `linear`"));
        assert_eq!(err("[locate]\ncoarsen = 0\n").lines().count(), 1);
        assert!(err("[locate]\ncoarsen = 0\n").contains("expected \"auto\" or a whole number ≥ 1 (got 0)"));
        assert_eq!(err("[link]\nambiguity = 1.0\n"), "p.toml: link.ambiguity: must be in [0, 1) (got 1)");
        assert_eq!(
            err("[preprocess]\nauto_threshold = 0.0\n"),
            "p.toml: preprocess.auto_threshold: must be > 0 (got 0)"
        );
        assert_eq!(
            err("[fit]\ntheta_max = 90.0\n"),
            "p.toml: fit.theta_max: must be in (0, 90) degrees (got 90)"
        );
        assert!(err("[stats]\ntolerance = 2.0\n").starts_with("p.toml: stats.tolerance: must be in (0, 1)"));
        assert!(err("[locate]\nwhatever = 1\n").contains("unknown field `whatever`"));
        assert_eq!(err("[fit]\nwall_margin = -1.0\n"), "p.toml: fit.wall_margin: must be ≥ 0 (got -1)");
        // Default wall margin: 1.5 d_l.
        assert_eq!(Pipeline::parse(Path::new("p.toml"), MIN).unwrap().fit.params().wall_margin, Some(6.0));
        assert!(
            err("[locate]\nwhatever = 1\n").starts_with("p.toml: line 10, column 1: [locate]: unknown field")
        );
        let with_channel =
            |c: &str| MIN.replace("folder = \"scans\"", &format!("folder = \"scans\"\nchannel = {c}"));
        let e = Pipeline::parse(Path::new("p.toml"), &with_channel("0")).unwrap_err().to_string();
        assert_eq!(e, "p.toml: input.channel: must be ≥ 1 (got 0)");
        assert_eq!(Pipeline::parse(Path::new("p.toml"), &with_channel("2")).unwrap().read.channel, Some(2));
    }
}
