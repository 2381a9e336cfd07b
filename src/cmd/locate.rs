//! `rims locate`: stacks in, one positions table out (one frame per stack, in the order given).

use super::Global;
use anyhow::{Context, Result, bail};
use rims::geometry::Grid;
use rims::geometry::{VoxelSize, parse_pair};
use rims::io::stack::{StackError, read_volume_with, stack_shape};
use rims::io::tables::write_positions;
use rims::locate::{Coarsen, LocateSettings, Locator, parts};
use rims::preprocess::{Polarity, PreprocessSettings, Toggle};
use rims::table::Positions;
use std::path::PathBuf;
use std::time::Instant;

pub fn parse_diameters(s: &str) -> Result<[f64; 2], String> {
    parse_pair("diameters", s).map_err(|e| e.to_string())
}

/// The library's defaults, the only ones the flags show and use.
fn d() -> LocateSettings {
    LocateSettings::default()
}

#[derive(clap::Args, Debug)]
pub struct LocateArgs {
    /// Stacks (multi-page TIFF files or folders of slices), one frame each, in the order given.
    #[arg(required = true)]
    stacks: Vec<PathBuf>,
    /// Voxel size DX,DY,DZ in mm (default: the size recorded in the file by `rims render`, ImageJ/Fiji
    /// or an OME-TIFF writer).
    #[arg(long, allow_hyphen_values = true)]
    voxel: Option<VoxelSize>,
    #[command(flatten)]
    read: super::ReadArgs,
    /// Small and large sphere diameters DS,DL in mm (equal for one size).
    #[arg(long, value_parser = parse_diameters, allow_hyphen_values = true)]
    diameters: [f64; 2],
    /// Output positions table (CSV).
    #[arg(long)]
    out: PathBuf,
    /// Particles are brighter than the liquid (default: found from the scan, both tried).
    #[arg(long, conflicts_with = "dark")]
    bright: bool,
    /// Particles are darker than the liquid (default: found from the scan, both tried).
    #[arg(long)]
    dark: bool,
    /// Block size of the coarse χ² maps: `auto` or a whole number of voxels (1 = full resolution).
    #[arg(long, default_value_t = d().coarsen)]
    coarsen: Coarsen,
    /// Gauss–Newton iterations of the sub-voxel refinement.
    #[arg(long, default_value_t = d().iterations)]
    iterations: usize,
    /// Keep diameters, PSF widths and intensity scale fixed during refinement.
    #[arg(long)]
    no_model_fit: bool,
    /// Every sphere gets its species' mean diameter instead of fitting its own.
    #[arg(long)]
    fixed_radii: bool,
    /// Starting PSF width σ in mm along every axis [default: half a voxel per axis], then fitted per
    /// axis.
    #[arg(long, allow_negative_numbers = true)]
    edge: Option<f64>,
    /// Print the wall time of each stage per frame.
    #[arg(long)]
    timings: bool,
    /// Locate N slices (along y) at a time, each part read with an overlap, the imaging model
    /// measured once [default: the whole scan when it fits --memory-gb, else parts that fit].
    #[arg(long)]
    part_slices: Option<usize>,
    /// Overlap read on each side of a part, in large diameters.
    #[arg(long, default_value_t = d().part_overlap, allow_negative_numbers = true)]
    part_overlap: f64,
    /// Largest normalised χ² of a candidate.
    #[arg(long, default_value_t = d().max_chi2, allow_negative_numbers = true)]
    max_chi2: f64,
    /// Two kept spheres are at least this fraction of the sum of their radii apart.
    #[arg(long, default_value_t = d().min_separation, allow_negative_numbers = true)]
    min_separation: f64,
    /// Width of the liquid ring of the template, as a fraction of the radius.
    #[arg(long, default_value_t = d().margin, allow_negative_numbers = true)]
    margin: f64,
    /// Relative width of the prior holding each sphere's own radius near its species' mean.
    #[arg(long, default_value_t = d().radius_prior, allow_negative_numbers = true)]
    radius_prior: f64,
    /// Rounds of searching the residual image for missed spheres.
    #[arg(long, default_value_t = d().residual_rounds)]
    residual_rounds: usize,
    /// Flatten the illumination across the image: auto (when detected), on, off.
    #[arg(long, default_value_t = d().preprocess.flatten)]
    flatten: Toggle,
    /// Remove stripes along the beam and per-slice drift: auto, on, off.
    #[arg(long, default_value_t = d().preprocess.destreak)]
    destreak: Toggle,
    /// Relative illumination variation above which `auto` flattening and destreaking switch on.
    #[arg(long, default_value_t = d().preprocess.auto_threshold, allow_negative_numbers = true)]
    auto_threshold: f32,
}

impl LocateArgs {
    /// The library's settings from the flags.
    pub fn settings(&self) -> LocateSettings {
        LocateSettings {
            diameters: self.diameters,
            edge: self.edge,
            coarsen: self.coarsen,
            max_chi2: self.max_chi2,
            min_separation: self.min_separation,
            margin: self.margin,
            iterations: self.iterations,
            // The flags switch the defaults over, so they start from them.
            fit_model: d().fit_model && !self.no_model_fit,
            fixed_radii: d().fixed_radii || self.fixed_radii,
            radius_prior: self.radius_prior,
            residual_rounds: self.residual_rounds,
            part_slices: self.part_slices,
            part_overlap: self.part_overlap,
            preprocess: PreprocessSettings {
                polarity: if self.bright {
                    Polarity::Bright
                } else if self.dark {
                    Polarity::Dark
                } else {
                    d().preprocess.polarity
                },
                flatten: self.flatten,
                destreak: self.destreak,
                auto_threshold: self.auto_threshold,
            },
        }
    }
}

pub fn run(args: LocateArgs, g: &Global) -> Result<()> {
    super::writable(&args.out)?;
    let settings = args.settings();
    settings.validate().map_err(super::flag_error)?;
    let read = args.read.options()?.for_locate();
    let bar = g.bar(args.stacks.len() as u64 * 5, "locate");
    let mut locator: Option<Locator> = None;
    let mut first: Option<Grid> = None;
    let mut rows = Vec::new();
    let mut frames_meta = Vec::new();
    let start = Instant::now();
    for (frame, path) in args.stacks.iter().enumerate() {
        // The headers first: a scan too big for the memory budget is located in parts.
        let shape = stack_shape(path, &read)?;
        let voxel =
            args.voxel.or(shape.voxel).ok_or_else(|| StackError::NoVoxelSize { path: path.to_path_buf() })?;
        let grid = Grid::new(voxel, shape.columns, shape.slices, shape.rows);
        let first = *first.get_or_insert(grid);
        if grid != first {
            bail!(
                "{}: {} × {} × {} voxels at {} differs from the first stack ({} × {} × {} at {})",
                path.display(),
                grid.nx,
                grid.ny,
                grid.nz,
                grid.voxel,
                first.nx,
                first.ny,
                first.nz,
                first.voxel
            );
        }
        let result = match parts::plan(path, &shape, voxel, &settings, &read)? {
            Some(plan) => {
                // One step per part and one for the model's measurement, in the stack's 5 steps.
                let part_bar = g.bar(plan.cores.len() as u64 + 1, "locate in parts");
                let r = parts::locate_in_parts(path, voxel, &plan, &settings, &read, &part_bar)?;
                part_bar.finish_and_clear();
                bar.inc(5);
                r
            }
            None => {
                let volume = read_volume_with(path, Some(voxel), &read)?;
                let loc = match &locator {
                    Some(l) => l,
                    None => locator.insert(Locator::new(volume.grid(), settings)?),
                };
                loc.locate(volume, &bar).with_context(|| path.display().to_string())?
            }
        };
        let r = &result.report;
        bar.suspend(|| {
            g.say(format!(
                "frame {frame}: {} particles{}; {} small + {} large spheres ({} from the residual; {} ghosts and {} duplicates dropped); mean d = {:.3}, {:.3} mm (spread {:.1} %, {:.1} %); PSF σ x, y, z = {:.3}, {:.3}, {:.3} mm; light across x {:.2}× (fitted); RMS residual {:.3} of contrast; CNR {:.1}{}{}{}{}",
                r.preprocess.polarity.name(),
                match r.preprocess.polarity_fit {
                    [d, b] if d.is_finite() && b.is_finite() => format!(" (candidates leave {:.0} % of the variance unexplained as dark, {:.0} % as bright)", 100.0 * d, 100.0 * b),
                    _ => String::new(),
                },
                r.count[0],
                r.count[1],
                r.from_residual,
                r.dropped[0],
                r.dropped[1],
                r.fitted_diameters[0],
                r.fitted_diameters[1],
                100.0 * r.diameter_spread[0],
                100.0 * r.diameter_spread[1],
                r.fitted_psf[0],
                r.fitted_psf[1],
                r.fitted_psf[2],
                r.light_ratio,
                r.refine.rms_residual,
                r.preprocess.cnr,
                if r.preprocess.flattened {
                    format!("; illumination flattened first (it varies by {:.0} %)", 100.0 * r.preprocess.illumination_spread)
                } else {
                    String::new()
                },
                if r.preprocess.destreaked {
                    format!("; stripes removed ({:.1} % line to line)", 100.0 * r.preprocess.streak_spread)
                } else {
                    String::new()
                },
                match r.stripes {
                    Some(st) if st.divided => format!(
                        "; stripes along the beam measured against the model and divided out ({:.1} % line to line beyond the noise of {:.1} % per line)",
                        100.0 * st.spread,
                        100.0 * st.noise
                    ),
                    _ => String::new(),
                },
                match r.parts {
                    Some(p) => format!(
                        "; located in {} parts of {} slices (each read with {} more on both sides; the residual and dropped counts are the parts' sums, overlaps included), the imaging model measured on slices {} to {}",
                        p.parts, p.slices, p.overlap, p.measured_on[0], p.measured_on[1]
                    ),
                    None => String::new(),
                },
            ));
            if args.timings {
                let parts: Vec<String> = r.timings.iter().map(|(n, t)| format!("{n} {t:.3} s")).collect();
                g.say(format!("frame {frame} timings: {}", parts.join(", ")));
            }
            for w in &r.warnings {
                g.say(format!("rims: warning: {}: {w}", path.display()));
            }
        });
        let mut meta = r.summary_json(frame as u32);
        meta["file"] = path.display().to_string().into();
        meta["timings_s"] = serde_json::json!(
            r.timings.iter().map(|(n, t)| (n.to_string(), *t)).collect::<std::collections::BTreeMap<_, _>>()
        );
        frames_meta.push(meta);
        rows.extend(result.particles.into_iter().map(|mut p| {
            p.frame = frame as u32;
            p
        }));
    }
    bar.finish_and_clear();
    let table = Positions::new(rows);
    write_positions(&args.out, &table)?;
    // The imaging model measured from each stack, beside the table (`positions.csv.json`).
    let meta_path = {
        let mut name = args.out.as_os_str().to_owned();
        name.push(".json");
        PathBuf::from(name)
    };
    let meta = serde_json::json!({ "rims_version": env!("CARGO_PKG_VERSION"), "frames": frames_meta });
    rims::io::atomic::write_atomic_bytes(&meta_path, serde_json::to_string_pretty(&meta)?.as_bytes())
        .with_context(|| format!("{}: cannot write", meta_path.display()))?;
    g.say(format!(
        "wrote {} positions in {} frames to {} ({:.2} s)",
        table.len(),
        args.stacks.len(),
        args.out.display(),
        start.elapsed().as_secs_f64()
    ));
    Ok(())
}
