//! The locate scheduler: one job per cycle, keyed by its input and every setting that affects
//! locate; as many cycles in flight as the memory budget holds, one shared `Locator`; each cycle's
//! positions and record cached atomically, bad cycles recorded with their reason.

use super::*;
use crate::geometry::VoxelSize;
use crate::io::stack::{LOCATE_BYTES_PER_VOXEL, ReadOptions, StackShape, read_stack_slices, stack_shape};
use crate::locate::LocateResult;
use crate::locate::parts::{self, PartsError, PartsInfo, Plan};
use std::ops::Range;

/// How an experiment's cycles are located in parts: the first cycle's split, and its cropped grid
/// (slices, rows, columns; voxel), which every cycle must share.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Split {
    pub(super) plan: Plan,
    dims: [usize; 3],
    voxel: VoxelSize,
}

/// A cycle's split (`None`: it is located whole), its crop, voxel and stack shape, from its headers
/// alone.
fn cycle_split(
    p: &Pipeline,
    cycle: &CyclePath,
) -> Result<(Option<Plan>, Crop, VoxelSize, StackShape), Failure> {
    let path = &cycle.path;
    let shape = stack_shape(path, &p.read).map_err(|e| Failure::Bad(e.into()))?;
    let voxel = p
        .voxel
        .or(shape.voxel)
        .ok_or_else(|| Failure::Bad(StackError::NoVoxelSize { path: path.clone() }.into()))?;
    let crop = Crop::new([shape.slices, shape.rows, shape.columns], voxel, p)
        .map_err(|e| Failure::Bad(CycleError::Crop(e)))?;
    let [rows, columns] = crop.page();
    let cropped = StackShape { slices: crop.slices(), rows, columns, ..shape };
    // The pipeline file's budget, not this machine's (`--memory-gb`, ¾ of its memory): every shard,
    // the merge and a later run on another node then split alike, and their cache keys agree.
    let read = ReadOptions { memory_gb: p.raw.memory_gb, ..p.read.clone() }.for_locate();
    let plan = parts::plan(path, &cropped, voxel, &p.locate, &read)
        .map_err(|e| Failure::Fatal(PipelineError::Parts(e)))?;
    Ok((plan, crop, voxel, shape))
}

/// Whether the experiment is located in parts, from the first of `cycles` whose headers read (a
/// cycle that cannot be read is reported when it is located).
pub(super) fn split_of(p: &Pipeline, cycles: &[CyclePath]) -> Result<Option<Split>, PipelineError> {
    for cycle in cycles {
        let (plan, crop, voxel, shape) = match cycle_split(p, cycle) {
            Ok(found) => found,
            Err(Failure::Fatal(e)) => return Err(e),
            Err(Failure::Bad(_)) => continue,
        };
        let Some(plan) = plan else { return Ok(None) };
        let [rows, columns] = crop.page();
        let widest = plan.widest();
        // A part is read as whole pages (the crop comes after): they must fit this machine's read
        // budget too, or every cycle would fail alike.
        let read_bytes = (widest * shape.rows * shape.columns) as f64 * p.read.bytes_per_voxel;
        if read_bytes > p.read.memory_budget() as f64 {
            return Err(PipelineError::Stage {
                stage: "locate",
                detail: format!(
                    "{}: a part of {widest} slices needs {} to read, more than the budget of {} (--memory-gb): raise --memory-gb, or lower memory_gb or locate.part_slices in the pipeline file",
                    cycle.path.display(),
                    crate::io::stack::size(read_bytes as u64),
                    crate::io::stack::size(p.read.memory_budget())
                ),
            });
        }
        return Ok(Some(Split { plan, dims: [crop.slices(), rows, columns], voxel }));
    }
    Ok(None)
}

/// One cycle located in parts as `split` says, its slices read through its crop, and its record.
/// `bar` advances once for the model's measurement and once per part.
fn locate_in_parts(
    job: &Job,
    p: &Pipeline,
    split: &Split,
    dir: &Path,
    bar: &ProgressBar,
) -> Result<CycleRecord, Failure> {
    let path = &job.cycle.path;
    // A cycle that cannot be split as the first was is a bad cycle, not the end of the run.
    let (plan, crop, voxel, _) = match cycle_split(p, &job.cycle) {
        Err(Failure::Fatal(PipelineError::Parts(e))) => return Err(Failure::Bad(CycleError::Parts(e))),
        other => other?,
    };
    let [rows, columns] = crop.page();
    let dims = [crop.slices(), rows, columns];
    if plan.as_ref() != Some(&split.plan) || dims != split.dims || voxel != split.voxel {
        let [gy, gz, gx] = dims;
        let [wy, wz, wx] = split.dims;
        return Err(Failure::Bad(CycleError::Locate(LocateError::GridMismatch {
            got_x: gx,
            got_y: gy,
            got_z: gz,
            got_voxel: voxel.to_string(),
            want_x: wx,
            want_y: wy,
            want_z: wz,
            want_voxel: split.voxel.to_string(),
        })));
    }
    let plan = &split.plan;
    let read_slices = |r: Range<usize>| -> Result<Volume, PartsError> {
        let stack = read_stack_slices(path, &p.read, crop.pages(&r))?;
        Ok(Volume::new(crop.apply(stack.data), voxel))
    };
    let result = parts::locate_in_parts_from(path, voxel, plan, &p.locate, &read_slices, bar).map_err(
        |e| match e {
            // As for a cycle located whole: a scan no sphere explains ends the run (its
            // diameters or polarity are wrong for every cycle).
            PartsError::Read(_)
            | PartsError::Locate {
                source: LocateError::GridMismatch { .. } | LocateError::Preprocess(_),
                ..
            } => Failure::Bad(CycleError::Parts(e)),
            e => Failure::Fatal(PipelineError::Parts(e)),
        },
    )?;
    store(job, &result, dir)
}

/// One cycle to locate.
#[derive(Debug, Clone)]
pub(super) struct Job {
    pub(super) cycle: CyclePath,
    pub(super) key: String,
}

/// The key of one cycle: its input's identity and every setting that affects locate. A rendered
/// demo stack is identified by the render key instead of its mtime: rendering is deterministic, so
/// shards that each render their own copy still agree on the keys.
pub(super) fn cycle_key(p: &Pipeline, cycle: &CyclePath) -> Result<String, PipelineError> {
    let id = match &p.source {
        Source::Demo(_) => {
            let name = cycle.path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            format!("{name} rendered under {}", stages::render_key(p))
        }
        Source::Folder { .. } => json(
            &cache::identity(cycle)
                .map_err(|source| PipelineError::Read { path: cycle.path.clone(), source })?,
        ),
    };
    let g = &p.raw.geometry;
    let mut settings = json(&(&p.voxel.map(|v| v.xyz()), &g.flip, &g.origin, &g.box_mm, &g.diameters));
    // Only when set, so the keys of every cache made before channels existed still hold.
    if let Some(c) = p.read.channel {
        settings.push_str(&format!(" channel {c}"));
    }
    // The validated settings (diameters and preprocessing are in them, skipped by serde: added here).
    let mut locate = locate_key_text(&p.locate);
    // `destreak = on` changed meaning (it now forces the model's division of the stripes too):
    // only the cycles located with it are located again.
    if p.locate.preprocess.destreak == crate::preprocess::Toggle::On {
        locate.push_str(" destreak on forces the model's division (2026-12-20)");
    }
    Ok(key_of(&["locate", VERSION, LOCATOR, &id, &settings, &json(&p.locate.preprocess), &locate]))
}

/// The locator's revision, in each cycle's key: a cycle located before it changed is located again.
const LOCATOR: &str = "the first pass on the scan binned 2×2×2 where the small radius spans 8 voxels, bright scans placed again on the full scan (2026-12-25, fifteenth session); the settle's iteration after the polish wakes no neighbours (sixteenth session)";

/// The locate settings in a cycle's key. The settings of locating in parts are left out, so every
/// cache made before they existed still holds: a cycle located in parts gets how it was split
/// (core and overlap, which with the settings here fix the parts) appended to its key instead. (The two are adjacent in the struct's order, so their text is cut out of the
/// struct's.)
fn locate_key_text(l: &crate::locate::LocateSettings) -> String {
    let parts =
        format!(",\"part_slices\":{},\"part_overlap\":{}", json(&l.part_slices), json(&l.part_overlap));
    json(l).replacen(&parts, "", 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::locate::LocateSettings;

    #[test]
    fn the_parts_settings_are_not_in_the_key() {
        let d = LocateSettings::default();
        let key = locate_key_text(&d);
        assert!(key.ends_with("\"residual_rounds\":1}") && !key.contains("part_"), "{key}");
        assert_eq!(locate_key_text(&LocateSettings { part_overlap: 6.0, ..d }), key);
    }
}

pub(super) enum Failure {
    Bad(CycleError),
    Fatal(PipelineError),
}

pub(super) fn read_cycle(job: &Job, p: &Pipeline) -> Result<Volume, Failure> {
    let volume = read_volume_with(&job.cycle.path, p.voxel, &p.read).map_err(|e| Failure::Bad(e.into()))?;
    orient_and_crop(volume, p).map_err(|e| Failure::Bad(CycleError::Crop(e)))
}

pub(super) fn locate_one(
    job: &Job,
    volume: Volume,
    locator: &Locator,
    dir: &Path,
) -> Result<CycleRecord, Failure> {
    let result = match locator.locate(volume, &ProgressBar::hidden()) {
        Ok(r) => r,
        Err(e @ (LocateError::GridMismatch { .. } | LocateError::Preprocess(_))) => {
            return Err(Failure::Bad(e.into()));
        }
        Err(source) => {
            return Err(Failure::Fatal(PipelineError::Locate { path: job.cycle.path.clone(), source }));
        }
    };
    store(job, &result, dir)
}

/// A located cycle's positions and record, cached.
fn store(job: &Job, result: &LocateResult, dir: &Path) -> Result<CycleRecord, Failure> {
    let r = &result.report;
    let record = CycleRecord {
        cycle: job.cycle.cycle,
        key: job.key.clone(),
        file: job.cycle.path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        csv_hash: String::new(),
        count: r.count,
        cnr: r.preprocess.cnr,
        rms_residual: r.refine.rms_residual,
        fitted_diameters: r.fitted_diameters,
        fitted_psf: r.fitted_psf,
        diameter_spread: r.diameter_spread,
        low_confidence: r.low_confidence,
        flattened: r.preprocess.flattened,
        destreaked: r.preprocess.destreaked,
        warnings: r.warnings.clone(),
        dropped: r.dropped,
        stripes: r.stripes,
    };
    cache::store_cycle(dir, record, &result.particles).map_err(|e| Failure::Fatal(e.into()))
}

/// Cycles located at once: as many as the memory budget holds (at least one, at most the threads).
pub fn cycles_in_flight(budget_bytes: f64, voxels: usize, threads: usize) -> (usize, f64) {
    let bytes = voxels as f64 * BYTES_PER_VOXEL;
    let k = (budget_bytes / bytes).floor().clamp(1.0, threads.max(1) as f64) as usize;
    (k, bytes)
}

/// What the locate stage did.
pub(super) struct Located {
    pub(super) records: Vec<CycleRecord>,
    pub(super) located: Vec<u64>,
    pub(super) reused: Vec<u64>,
    pub(super) bad: Vec<BadCycle>,
    pub(super) in_flight: usize,
    pub(super) bytes_per_cycle: f64,
    /// Voxels of one cycle (0 when none was read).
    pub(super) voxels_per_cycle: usize,
    pub(super) parts: Option<PartsInfo>,
}

pub(super) fn bad_cycle(p: &Pipeline, job: &Job, source: CycleError) -> Result<BadCycle, PipelineError> {
    let (cycle, path) = (job.cycle.cycle, job.cycle.path.clone());
    match p.raw.on_bad_cycle {
        OnBadCycle::Skip => Ok(BadCycle { cycle, path, reason: source.to_string() }),
        OnBadCycle::Fail => Err(PipelineError::BadCycle { path, cycle, source }),
    }
}

/// Locate stage: every job whose cache in `dir` is missing or stale, `k` cycles at a time, one shared
/// Locator. `merging_into`: a merge into that output folder, which locates nothing — a job without a
/// cache entry is then an error naming the cycles.
pub(super) fn locate_stage(
    p: &Pipeline,
    jobs: &[Job],
    dir: &Path,
    merging_into: Option<&Path>,
    split: Option<&Split>,
    bar: &ProgressBar,
) -> Result<Located, PipelineError> {
    let mut records = Vec::new();
    let mut reused = Vec::new();
    let mut todo = Vec::new();
    for job in jobs {
        match cache::load_record(dir, job.cycle.cycle, &job.key) {
            Some(r) => {
                reused.push(r.cycle);
                records.push(r);
            }
            None => todo.push(job),
        }
    }
    if let (Some(out), false) = (merging_into, todo.is_empty()) {
        let mut cycles: Vec<String> = todo.iter().take(20).map(|j| j.cycle.cycle.to_string()).collect();
        if todo.len() > 20 {
            cycles.push("…".into());
        }
        return Err(PipelineError::NotMerged {
            out: out.to_path_buf(),
            count: todo.len(),
            cycles: cycles.join(", "),
        });
    }
    bar.set_length(todo.len() as u64);
    if let Some(split) = split {
        return locate_stage_in_parts(p, &todo, dir, split, records, reused, bar);
    }
    let mut bad = Vec::new();
    // The first readable cycle (in cycle order, so the choice is deterministic) fixes the grid.
    let mut first: Option<(usize, Volume)> = None;
    for (n, job) in todo.iter().enumerate() {
        match read_cycle(job, p) {
            Ok(v) => {
                first = Some((n, v));
                break;
            }
            Err(Failure::Bad(reason)) => {
                bad.push(bad_cycle(p, job, reason)?);
                bar.inc(1);
            }
            Err(Failure::Fatal(e)) => return Err(e),
        }
    }
    let Some((start, volume)) = first else {
        return Ok(Located {
            records,
            located: Vec::new(),
            reused,
            bad,
            in_flight: 0,
            bytes_per_cycle: 0.0,
            voxels_per_cycle: 0,
            parts: None,
        });
    };
    let locator = Locator::new(volume.grid(), p.locate)
        .map_err(|source| PipelineError::Locate { path: todo[start].cycle.path.clone(), source })?;
    let voxels = volume.len();
    let (k, bytes) = cycles_in_flight(p.memory_bytes, voxels, rayon::current_num_threads());
    // The measured rate on the bar (its ETA follows from the cycles per second), from the cycles
    // located (a bad cycle's voxels are no work done).
    let started = std::time::Instant::now();
    let done = AtomicUsize::new(0);
    let rest = &todo[start..];
    let pending = Mutex::new(Some(volume));
    let next = AtomicUsize::new(0);
    let stop = AtomicBool::new(false);
    let results: Mutex<Vec<(usize, Result<CycleRecord, Failure>)>> = Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..k {
            s.spawn(|| {
                loop {
                    if stop.load(Ordering::Relaxed) {
                        break;
                    }
                    let n = next.fetch_add(1, Ordering::Relaxed);
                    let Some(job) = rest.get(n) else { break };
                    let pre = if n == 0 {
                        pending.lock().unwrap_or_else(PoisonError::into_inner).take()
                    } else {
                        None
                    };
                    let out = match pre.map_or_else(|| read_cycle(job, p), Ok) {
                        Ok(v) => locate_one(job, v, &locator, dir),
                        Err(f) => Err(f),
                    };
                    let fatal = match &out {
                        Err(Failure::Fatal(_)) => true,
                        Err(Failure::Bad(_)) => p.raw.on_bad_cycle == OnBadCycle::Fail,
                        Ok(_) => false,
                    };
                    if fatal {
                        stop.store(true, Ordering::Relaxed);
                    }
                    if out.is_ok() {
                        let d = done.fetch_add(1, Ordering::Relaxed) + 1;
                        let rate = (d * voxels) as f64 / started.elapsed().as_secs_f64().max(1e-9);
                        bar.set_message(format!("locate {:.2} Mvox/s", rate / 1e6));
                    }
                    results.lock().unwrap_or_else(PoisonError::into_inner).push((n, out));
                    bar.inc(1);
                }
            });
        }
    });
    let mut results = results.into_inner().unwrap_or_else(PoisonError::into_inner);
    results.sort_by_key(|(n, _)| *n);
    let mut located = Vec::new();
    for (n, out) in results {
        match out {
            Ok(r) => {
                located.push(r.cycle);
                records.push(r);
            }
            Err(Failure::Bad(reason)) => bad.push(bad_cycle(p, rest[n], reason)?),
            Err(Failure::Fatal(e)) => return Err(e),
        }
    }
    records.sort_by_key(|r| r.cycle);
    bad.sort_by_key(|b| b.cycle);
    Ok(Located {
        records,
        located,
        reused,
        bad,
        in_flight: k,
        bytes_per_cycle: bytes,
        voxels_per_cycle: voxels,
        parts: None,
    })
}

/// The locate stage for cycles located in parts: one cycle at a time (each part has every thread,
/// and the budget holds one part).
fn locate_stage_in_parts(
    p: &Pipeline,
    todo: &[&Job],
    dir: &Path,
    split: &Split,
    mut records: Vec<CycleRecord>,
    reused: Vec<u64>,
    bar: &ProgressBar,
) -> Result<Located, PipelineError> {
    let started = std::time::Instant::now();
    let voxels = split.dims.iter().product::<usize>();
    let (mut located, mut bad) = (Vec::new(), Vec::new());
    // A cycle in parts may take long: the bar moves with its measurement and each part.
    let steps = split.plan.cores.len() as u64 + 1;
    bar.set_length(todo.len() as u64 * steps);
    for (n, job) in todo.iter().enumerate() {
        match locate_in_parts(job, p, split, dir, bar) {
            Ok(record) => {
                located.push(record.cycle);
                records.push(record);
                let rate = (located.len() * voxels) as f64 / started.elapsed().as_secs_f64().max(1e-9);
                bar.set_message(format!("locate {:.2} Mvox/s", rate / 1e6));
            }
            Err(Failure::Bad(reason)) => bad.push(bad_cycle(p, job, reason)?),
            Err(Failure::Fatal(e)) => return Err(e),
        }
        // A bad cycle stops short of its parts.
        bar.set_position((n as u64 + 1) * steps);
    }
    records.sort_by_key(|r| r.cycle);
    bad.sort_by_key(|b| b.cycle);
    Ok(Located {
        records,
        located,
        reused,
        bad,
        in_flight: 1,
        // The widest part's working memory, and how the cycles are split (also when every cycle
        // comes from the cache).
        bytes_per_cycle: (split.plan.widest() * split.dims[1] * split.dims[2]) as f64
            * LOCATE_BYTES_PER_VOXEL,
        voxels_per_cycle: voxels,
        parts: Some(split.plan.info()),
    })
}
