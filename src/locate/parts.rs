//! Locating a scan too big for memory: part by part along the scan axis (y, the page order of a
//! stack, so a part is a run of pages read on its own), each part read with an overlap on both
//! sides. The imaging model is measured once, on a part at the middle of the scan, and held for
//! every part, so that no part's own statistics change how its spheres are fitted; each part keeps
//! the spheres whose centres lie in it, and the overlap lets those near its ends be fitted among
//! the same neighbours as in the whole scan.

use super::{LocateError, LocateReport, LocateResult, LocateSettings, Locator, ScanModel, coarse_block};
use crate::geometry::{Grid, VoxelSize};
use crate::io::stack::{LOCATE_BYTES_PER_VOXEL, ReadOptions, StackError, StackShape, read_stack_slices};
use crate::table::{Particle, Species};
use crate::volume::Volume;
use indicatif::ProgressBar;
use serde::Serialize;
use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

/// How a scan was split.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PartsInfo {
    pub parts: usize,
    /// Slices each part keeps the spheres of (the last may have fewer), and slices read beyond it
    /// on each side.
    pub slices: usize,
    pub overlap: usize,
    /// Slices of the part the imaging model was measured on (overlap included).
    pub measured_on: [usize; 2],
}

#[derive(Debug, thiserror::Error)]
pub enum PartsError {
    #[error(transparent)]
    Read(#[from] StackError),
    #[error("{}{}: {source}", path.display(), slices.as_ref().map(|s| format!(" (slices {} to {})", s.start, s.end)).unwrap_or_default())]
    Locate { path: PathBuf, slices: Option<Range<usize>>, source: LocateError },
    #[error("{}: the stack has no slice to locate", path.display())]
    Empty { path: PathBuf },
    #[error(
        "{}: a part needs at least {needed} slices ({overlap} of overlap on each side) but the memory budget of {} holds {fits} ({bytes_per_voxel} B/voxel, {page} voxels a slice): raise --memory-gb (a pipeline's memory_gb), or lower --part-overlap (locate.part_overlap)",
        path.display(), crate::io::stack::size(*budget)
    )]
    Budget {
        path: PathBuf,
        needed: usize,
        overlap: usize,
        fits: usize,
        budget: u64,
        bytes_per_voxel: f64,
        page: usize,
    },
}

/// The split of `slices` slices: cores of `core` slices (the last may be shorter), each read with
/// `overlap` slices more on both sides.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub core: usize,
    pub overlap: usize,
    pub cores: Vec<Range<usize>>,
    pub slices: usize,
    /// The coarse block along y, which every part and the measurement start on.
    pub block: usize,
}

impl Plan {
    /// The slices read for a core.
    pub fn read_range(&self, core: &Range<usize>) -> Range<usize> {
        core.start.saturating_sub(self.overlap)..(core.end + self.overlap).min(self.slices)
    }

    /// The slices the model is measured on: one part's worth at the middle of the scan, starting on
    /// a coarse block.
    pub fn measure_range(&self) -> Range<usize> {
        let len = (self.core + 2 * self.overlap).min(self.slices);
        let start = ((self.slices - len) / 2) / self.block * self.block;
        start..(start + len).min(self.slices)
    }

    /// Slices read for the widest part, overlaps included.
    pub fn widest(&self) -> usize {
        self.cores.iter().map(|c| self.read_range(c).len()).max().unwrap_or(0)
    }

    /// How the scan is split, as reports give it.
    pub fn info(&self) -> PartsInfo {
        let measured = self.measure_range();
        PartsInfo {
            parts: self.cores.len(),
            slices: self.core,
            overlap: self.overlap,
            measured_on: [measured.start, measured.end],
        }
    }
}

/// Slices of overlap for `settings` on voxels `voxel`, a whole number of coarse blocks along y
/// (so every part's coarse grid is the whole scan's).
fn overlap_slices(settings: &LocateSettings, voxel: VoxelSize, block: usize, slices: usize) -> usize {
    let mm = settings.part_overlap * settings.diameters[1];
    // More than the whole stack reads nothing more.
    let n = ((mm / voxel.dy()).ceil().min(slices as f64)) as usize;
    n.div_ceil(block) * block
}

/// The coarse block along y: every part starts on one.
fn block_y(path: &Path, settings: &LocateSettings, voxel: VoxelSize) -> Result<usize, PartsError> {
    coarse_block(settings, voxel).map(|b| b[0]).map_err(|e| PartsError::Locate {
        path: path.to_path_buf(),
        slices: None,
        source: LocateError::Invalid(e),
    })
}

/// Slices `range` of the stack at `path` as a volume.
fn read_part(
    path: &Path,
    read: &ReadOptions,
    voxel: VoxelSize,
    range: Range<usize>,
) -> Result<Volume, PartsError> {
    Ok(Volume::new(read_stack_slices(path, read, range)?.data, voxel))
}

/// Whether the scan of `shape` must be located in parts, and how: `None` when it is located whole
/// (it fits the budget and no part size was asked for).
pub fn plan(
    path: &Path,
    shape: &StackShape,
    voxel: VoxelSize,
    settings: &LocateSettings,
    read: &ReadOptions,
) -> Result<Option<Plan>, PartsError> {
    if shape.slices == 0 {
        return Err(PartsError::Empty { path: path.to_path_buf() });
    }
    let budget = read.memory_budget();
    let page = shape.rows * shape.columns;
    let whole = shape.voxels() as f64 * LOCATE_BYTES_PER_VOXEL;
    if settings.part_slices.is_none() && whole <= budget as f64 {
        return Ok(None);
    }
    let block = block_y(path, settings, voxel)?;
    let overlap = overlap_slices(settings, voxel, block, shape.slices);
    let fits = (budget as f64 / (LOCATE_BYTES_PER_VOXEL * page.max(1) as f64)).floor() as usize;
    let core = match settings.part_slices {
        Some(n) => n.min(shape.slices).div_ceil(block) * block,
        None => {
            let core = fits.saturating_sub(2 * overlap) / block * block;
            // A part must hold more than its overlap, or most of what is read is read again.
            if core < overlap.max(block) {
                return Err(PartsError::Budget {
                    path: path.to_path_buf(),
                    needed: 2 * overlap + overlap.max(block),
                    overlap,
                    fits,
                    budget,
                    bytes_per_voxel: LOCATE_BYTES_PER_VOXEL,
                    page,
                });
            }
            core
        }
    };
    // Parts of equal size (to the block), none much thinner than the others.
    let n = shape.slices.div_ceil(core.max(1)).max(1);
    let core = shape.slices.div_ceil(n).div_ceil(block) * block;
    let cores = (0..shape.slices).step_by(core).map(|a| a..(a + core).min(shape.slices)).collect();
    Ok(Some(Plan { core, overlap, cores, slices: shape.slices, block }))
}

/// Locate the stack at `path` part by part as `plan` says. `progress` advances once for the
/// model's measurement and once per part.
pub fn locate_in_parts(
    path: &Path,
    voxel: VoxelSize,
    plan: &Plan,
    settings: &LocateSettings,
    read: &ReadOptions,
    progress: &ProgressBar,
) -> Result<LocateResult, PartsError> {
    locate_in_parts_from(path, voxel, plan, settings, &|r| read_part(path, read, voxel, r), progress)
}

/// As `locate_in_parts`, with slices read by `read_slices` (a run of the scan's slices as a volume:
/// the pipeline reads them through its crop); `path` names the scan in errors.
pub fn locate_in_parts_from(
    path: &Path,
    voxel: VoxelSize,
    plan: &Plan,
    settings: &LocateSettings,
    read_slices: &dyn Fn(Range<usize>) -> Result<Volume, PartsError>,
    progress: &ProgressBar,
) -> Result<LocateResult, PartsError> {
    let fail = |slices: &Range<usize>| {
        let slices = slices.clone();
        move |source| PartsError::Locate { path: path.to_path_buf(), slices: Some(slices), source }
    };
    let mut locators: HashMap<usize, Locator> = HashMap::new();
    let hidden = ProgressBar::hidden();
    let measured_on = plan.measure_range();
    let volume = read_slices(measured_on.clone())?;
    let loc = locator_for(&mut locators, volume.grid(), settings).map_err(fail(&measured_on))?;
    let (measured, scan) = loc.measure(volume, &hidden).map_err(fail(&measured_on))?;
    // Its spectra are no part's unless a part reads as many slices.
    if !plan.cores.iter().any(|c| plan.read_range(c).len() == measured_on.len()) {
        locators.remove(&measured_on.len());
    }
    progress.inc(1);
    let (particles, reports) =
        parts_with(path, voxel, plan, settings, read_slices, &scan, &mut locators, progress)?;
    let report =
        combined_report(settings.diameters, measured.report, &reports, &particles, &scan, plan.info());
    Ok(LocateResult { particles, report })
}

// Plans and template spectra per part thickness: all parts but the ends share one.
fn locator_for<'a>(
    locators: &'a mut HashMap<usize, Locator>,
    grid: Grid,
    settings: &LocateSettings,
) -> Result<&'a Locator, LocateError> {
    use std::collections::hash_map::Entry;
    match locators.entry(grid.ny) {
        Entry::Occupied(e) => Ok(e.into_mut()),
        Entry::Vacant(e) => Ok(e.insert(Locator::new(grid, *settings)?)),
    }
}

/// The spheres of every part of the stack at `path` located with the imaging model `scan`, and
/// each part's report. (Public for the tests that compare a split scan with the whole.)
#[allow(clippy::too_many_arguments)]
pub fn locate_parts_with(
    path: &Path,
    voxel: VoxelSize,
    plan: &Plan,
    settings: &LocateSettings,
    read: &ReadOptions,
    scan: &ScanModel,
    locators: &mut HashMap<usize, Locator>,
    progress: &ProgressBar,
) -> Result<(Vec<Particle>, Vec<LocateReport>), PartsError> {
    parts_with(path, voxel, plan, settings, &|r| read_part(path, read, voxel, r), scan, locators, progress)
}

#[allow(clippy::too_many_arguments)]
fn parts_with(
    path: &Path,
    voxel: VoxelSize,
    plan: &Plan,
    settings: &LocateSettings,
    read_slices: &dyn Fn(Range<usize>) -> Result<Volume, PartsError>,
    scan: &ScanModel,
    locators: &mut HashMap<usize, Locator>,
    progress: &ProgressBar,
) -> Result<(Vec<Particle>, Vec<LocateReport>), PartsError> {
    let hidden = ProgressBar::hidden();
    let dy = voxel.dy();
    // A sphere may come out just past a part's end in one part and just before it in the next:
    // each part keeps a little beyond its core and the pairs so found once are merged.
    let margin = 0.1 * settings.diameters[0];
    let mut kept: Vec<(Particle, bool)> = Vec::new();
    let mut reports: Vec<LocateReport> = Vec::new();
    let lengths: Vec<usize> = plan.cores.iter().map(|c| plan.read_range(c).len()).collect();
    for (n, core) in plan.cores.iter().enumerate() {
        let range = plan.read_range(core);
        let volume = read_slices(range.clone())?;
        let fail =
            |source| PartsError::Locate { path: path.to_path_buf(), slices: Some(range.clone()), source };
        let loc = locator_for(locators, volume.grid(), settings).map_err(fail)?;
        let result = loc.locate_with(volume, scan, &hidden).map_err(fail)?;
        // A locator's spectra are a part's coarse grid over: none is kept past its last part.
        if !lengths[n + 1..].contains(&range.len()) {
            locators.remove(&range.len());
        }
        let (lo, hi) = (core.start as f64 * dy, core.end as f64 * dy);
        let first = core.start == 0;
        let last = core.end == plan.slices;
        for mut p in result.particles {
            p.y += range.start as f64 * dy;
            let inside = (first || p.y >= lo) && (last || p.y < hi);
            if inside || (p.y >= lo - margin && p.y < hi + margin) {
                kept.push((p, inside));
            }
        }
        reports.push(result.report);
        progress.inc(1);
    }
    Ok((merge_boundaries(kept, plan, dy, margin), reports))
}

/// The spheres of all parts with each one found on both sides of a part boundary kept once (the
/// copy inside its own part's core, else the lower part's).
fn merge_boundaries(kept: Vec<(Particle, bool)>, plan: &Plan, dy: f64, margin: f64) -> Vec<Particle> {
    let near = |p: &Particle| plan.cores.iter().skip(1).any(|c| (p.y - c.start as f64 * dy).abs() < margin);
    let mut drop = vec![false; kept.len()];
    let boundary: Vec<usize> = (0..kept.len()).filter(|&i| near(&kept[i].0)).collect();
    for (a, &i) in boundary.iter().enumerate() {
        for &j in &boundary[a + 1..] {
            if drop[i] || drop[j] {
                continue;
            }
            let (p, q) = (&kept[i].0, &kept[j].0);
            let d = ((p.x - q.x).powi(2) + (p.y - q.y).powi(2) + (p.z - q.z).powi(2)).sqrt();
            // The same sphere twice, as the locator's own duplicate test has it.
            if d < 0.25 * (p.diameter + q.diameter) {
                // `kept` is in part order: i came from the lower part.
                let drop_i = !kept[i].1 && kept[j].1;
                drop[if drop_i { i } else { j }] = true;
            }
        }
    }
    // A copy just outside its part with no twin in the next is a sphere only that part found: kept.
    kept.into_iter().zip(drop).filter(|(_, dropped)| !dropped).map(|((p, _), _)| p).collect()
}

/// One report for the whole scan: the model as measured, counts and statistics over the parts.
fn combined_report(
    settings_diameters: [f64; 2],
    measured: LocateReport,
    parts: &[LocateReport],
    particles: &[Particle],
    scan: &ScanModel,
    info: PartsInfo,
) -> LocateReport {
    let mut r = measured;
    r.preprocess = scan.preprocess;
    r.candidates = parts.iter().map(|p| p.candidates).sum();
    r.from_residual = parts.iter().map(|p| p.from_residual).sum();
    r.first_pass = parts.iter().map(|p| p.first_pass).sum();
    r.dropped = parts.iter().fold([0, 0], |a, p| [a[0] + p.dropped[0], a[1] + p.dropped[1]]);
    let (count, spread, low_confidence) = super::sphere_figures(particles.iter().map(|p| {
        (usize::from(p.species == Species::Large), p.diameter, p.residual.unwrap_or(f64::INFINITY))
    }));
    r.count = count;
    r.diameter_spread = spread;
    r.low_confidence = low_confidence;
    // An RMS over the kept spheres (each counts once; the whole-scan figure weights each by its
    // shell's voxels).
    let res: Vec<f64> = particles.iter().filter_map(|p| p.residual).collect();
    if !res.is_empty() {
        r.refine.rms_residual = (res.iter().map(|v| v * v).sum::<f64>() / res.len() as f64).sqrt();
    }
    // Judged once on the whole scan's figures, as a scan located whole is.
    r.warnings = super::warnings(
        settings_diameters,
        r.preprocess.cnr,
        r.refine.rms_residual,
        r.low_confidence,
        r.fitted_diameters,
        particles.is_empty(),
    );
    let mut timings: Vec<(&'static str, f64)> = r.timings.iter().map(|(n, t)| (*n, *t)).collect();
    for p in parts {
        for (n, t) in &p.timings {
            match timings.iter_mut().find(|(m, _)| m == n) {
                Some(e) => e.1 += t,
                None => timings.push((n, *t)),
            }
        }
    }
    r.timings = timings;
    r.parts = Some(info);
    r
}
