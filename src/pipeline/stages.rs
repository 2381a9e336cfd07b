//! The whole-experiment stages the pipeline calls after locate — render (demo), link, fit and
//! figures — each a thin adapter from the pipeline's validated settings to one library call, with a
//! small serialisable summary kept for the report (so a cached stage still reports).

use super::cache::{json, key_of};
use super::config::{Pipeline, Source};
use super::{PipelineError, StageRun, stage, write_err};
use crate::figures::Heatmap;
use crate::figures::stats::{
    COM, DZ_MAP_LARGE, DZ_MAP_SMALL, MEAN_DZ, PHI_MAP, RMSD, StatsFigureOptions, write_figures,
};
use crate::figures::theory::{DisplacementModel, HeightAxis, solution_heatmap};
use crate::io::atomic::write_atomic_bytes;
use crate::io::stack::write_tiff;
use crate::io::tables::write_positions;
use crate::stats::compute as compute_stats;
use crate::synth::series::make_series;
use crate::table::{Positions, Profiles};
use crate::theory::fit::{DriftRecord, ModelRecord, fit_profiles};
use crate::theory::{Flux, FluxError, SolveParams, solve};
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Render the `[demo]` experiment into `OUT/demo/scans/cycle_NNNN.tif` (ground truth in
/// `OUT/demo/truth.csv`) unless it is already there under the same settings; returns the folder.
///
/// The series is `synth::series`: a layered (or mixed) packing moved each cycle by the segregation
/// theory's drift at the local φ plus diffusive steps, the overlaps relaxed and the walls kept, each
/// cycle rendered with the realistic imaging effects at the given contrast-to-noise ratio.
pub fn render_demo(
    p: &Pipeline,
    out: &Path,
    stages_dir: &Path,
    bar: &ProgressBar,
) -> Result<(StageRun, PathBuf, Vec<String>), PipelineError> {
    let Source::Demo(d) = &p.source else {
        return Err(PipelineError::Stage {
            stage: "render",
            detail: "the pipeline has no [demo] table".into(),
        });
    };
    let dir = out.join("demo");
    let scans = dir.join("scans");
    let key = render_key(p);
    let (run, ()) = stage(stages_dir, super::Stage::Render, &key, || {
        let voxel = p.voxel.ok_or_else(|| PipelineError::Stage {
            stage: "render",
            detail: "geometry.voxel is needed for [demo]".into(),
        })?;
        let scene = d.scene(p.box_mm, p.locate.diameters, voxel);
        let series = d.series(p.fit.params(), p.locate.diameters);
        let experiment = make_series(&scene, &series, &ProgressBar::hidden())?;
        bar.set_length(d.cycles as u64);
        let mut outputs = Vec::new();
        std::fs::create_dir_all(&scans).map_err(write_err(&scans))?;
        // The generator's warnings stay with the scans, so a run that finds them rendered already
        // reports them too.
        let said = dir.join(WARNINGS);
        let text: String = experiment.warnings.iter().map(|w| format!("{w}\n")).collect();
        write_atomic_bytes(&said, text.as_bytes()).map_err(write_err(&said))?;
        outputs.push(said);
        for frame in 0..experiment.cycles.len() {
            let volume = experiment.render_cycle(frame, &scene, &ProgressBar::hidden())?;
            let path = scans.join(crate::io::experiment::cycle_file_name(frame as u64));
            write_tiff(&path, &volume, scene.effects.bits).map_err(PipelineError::Render)?;
            outputs.push(path);
            bar.inc(1);
        }
        let series_truth = experiment.truth();
        let truth = dir.join("truth.csv");
        write_positions(&truth, &series_truth)?;
        outputs.push(truth);
        Ok((outputs, ()))
    })?;
    // The stage's outputs were checked present; a warnings file that cannot be read is an error,
    // not a run reported as free of warnings.
    let said = dir.join(WARNINGS);
    let said = std::fs::read_to_string(&said).map_err(|source| PipelineError::Read { path: said, source })?;
    Ok((run, scans, said.lines().map(str::to_owned).collect()))
}

/// The demo generator's warnings, one a line, beside its scans.
const WARNINGS: &str = "warnings.txt";

/// The key of the rendered demo experiment: everything that defines the scans.
pub fn render_key(p: &Pipeline) -> String {
    let demo = match &p.source {
        Source::Demo(d) => json(d),
        Source::Folder { .. } => String::new(),
    };
    // The file names are part of what the stage wrote: a change of naming renders again.
    let names = crate::io::experiment::cycle_file_name(0);
    key_of(&[
        "render",
        super::VERSION,
        crate::synth::series::GENERATOR,
        &demo,
        &json(&p.raw.geometry),
        // What of the fit settings the series reads (`Demo::series`): the error bars' settings do
        // not render the scans again.
        &json(&(p.fit.params().normalisation, p.fit.params().theta_max)),
        &names,
    ])
}

/// What linking found: the library's one link record.
pub type LinkSummary = crate::link::LinkReport;

/// Link the positions into `OUT/tracks.csv`.
pub fn link(
    p: &Pipeline,
    positions: &Positions,
    path: &Path,
    bar: &dyn Fn(&str, u64) -> ProgressBar,
) -> Result<(Vec<PathBuf>, LinkSummary), PipelineError> {
    let b = bar("link", positions.n_frames().saturating_sub(1) as u64);
    let linked = crate::link::link(positions, &p.link, &b)?;
    b.finish_and_clear();
    write_positions(path, &linked.tracks)?;
    let summary = linked.report();
    Ok((vec![path.to_path_buf()], summary))
}

/// The fit of the profiles: every model tried and the chosen one, or why there is none.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct FitSummary {
    pub fits: Vec<ModelRecord>,
    pub chosen: Option<usize>,
    /// Shear amplitude A = h tan θ_max (mm) used for ẑ = z/A.
    pub amplitude_mm: f64,
    pub error: Option<String>,
    /// S_r from the displacement statistics (⟨Δz⟩(φ) of `rims stats`) with the chosen model's flux:
    /// a second estimate beside the profile fit's.
    #[serde(default)]
    pub drift: Option<DriftRecord>,
}

/// Fit the segregation equation to the profiles into `OUT/fit.json`. A fit that cannot be made
/// (too few cycles, gaps in the first profile…) is recorded with its reason, not fatal.
pub fn fit(
    p: &Pipeline,
    table: &Profiles,
    mean_dz: Option<&[(crate::table::Species, f64, f64, Option<f64>)]>,
    path: &Path,
    bar: &dyn Fn(&str, u64) -> ProgressBar,
) -> Result<(Vec<PathBuf>, FitSummary), PipelineError> {
    let params = p.fit.params();
    let b = bar("fit", (params.max_iter * params.model.kinds().len()) as u64);
    let mut summary =
        FitSummary { amplitude_mm: params.amplitude_for(p.box_mm.lz()), ..FitSummary::default() };
    match fit_profiles(table, &p.fit, &b) {
        Ok(r) => {
            summary.chosen = Some(r.chosen);
            if let Some(bins) = mean_dz {
                summary.drift = crate::theory::fit::drift_estimate(bins, r.best().flux, r.amplitude)
                    .map(|d| DriftRecord::new(&r.best().sr, d));
            }
            summary.fits = r.fits.iter().map(ModelRecord::from).collect();
        }
        Err(e) => summary.error = Some(e.to_string()),
    }
    b.finish_and_clear();
    // Non-finite values (a singular Jacobian's σ) become null rather than invalid JSON.
    let text = serde_json::to_vec_pretty(&summary).unwrap_or_default();
    write_atomic_bytes(path, &text).map_err(write_err(path))?;
    Ok((vec![path.to_path_buf()], summary))
}

/// Figures written (relative paths and captions) and figures that could not be drawn (why).
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Figures {
    pub written: Vec<(PathBuf, String)>,
    pub skipped: Vec<String>,
}

fn keep(
    figs: &mut Figures,
    name: &str,
    caption: &str,
    result: Result<(), crate::figures::FigureError>,
) -> Result<(), PipelineError> {
    match result {
        Ok(()) => figs.written.push((PathBuf::from("figures").join(name), caption.to_string())),
        Err(e @ crate::figures::FigureError::Write { .. }) => return Err(e.into()),
        Err(e) => figs.skipped.push(format!("{name}: {e}")),
    }
    Ok(())
}

/// The figures: the statistics figures of `figures::stats` (φ(z/h, t), centres of mass, P(Δz | φ)
/// per species, ⟨Δz⟩(φ) in units of A with the fitted model's curves, σ(τ)), and the fitted model's
/// φ(z, t) solved from the measured first profile, and the linked steps against the learned step model. The statistics are recomputed from the tracks
/// (deterministic, and cheap next to locate) rather than kept from the stats stage.
pub fn figures(
    p: &Pipeline,
    profiles: &Profiles,
    tracks: &Positions,
    fit: &FitSummary,
    learned: Option<&crate::link::learn::Learned>,
    out: &Path,
) -> Result<(Vec<PathBuf>, Figures), PipelineError> {
    let dir = out.join("figures");
    std::fs::create_dir_all(&dir).map_err(write_err(&dir))?;
    let mut figs = Figures::default();
    let report = compute_stats(tracks, &p.stats, &ProgressBar::hidden())?;
    let chosen = fit.chosen.map(|c| &fit.fits[c]);
    let models = match chosen.map(|m| model_flux(p, m).map(|flux| (flux, m))) {
        Some(Ok((flux, m))) => vec![DisplacementModel { flux, sr: significant(m.sr, 3), dashed: false }],
        Some(Err(e)) => {
            figs.skipped.push(format!("theory curves: {e}"));
            Vec::new()
        }
        None => Vec::new(),
    };
    let opts = StatsFigureOptions {
        bed_height: p.fit.params().fill_height,
        amplitude: chosen.map(|_| fit.amplitude_mm),
        models,
    };
    let written = write_figures(&dir, &report, &opts)?;
    for path in &written.written {
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let caption = match name.as_str() {
            PHI_MAP => "measured small-particle fraction φ(z/h, t)",
            COM => "centres of mass per species",
            DZ_MAP_SMALL => "P(Δz | φ), small spheres",
            DZ_MAP_LARGE => "P(Δz | φ), large spheres",
            MEAN_DZ => "mean per-cycle displacement against local φ, with the fitted model",
            RMSD => "RMS displacement σ(τ)",
            _ => "statistics figure",
        };
        figs.written.push((PathBuf::from("figures").join(&name), caption.to_string()));
    }
    for sk in written.skipped {
        figs.skipped.push(format!("{}: {}", sk.figure, sk.reason));
    }
    if let Some(l) = learned {
        match crate::figures::link::step_chart(tracks, l) {
            Ok(chart) => keep(
                &mut figs,
                "link_steps.png",
                "linked steps per cycle against the step model the linker learned (log scale: the tail the search radius covers)",
                chart.write(&dir.join("link_steps.png")),
            )?,
            Err(why) => figs.skipped.push(format!("link_steps.png: {why}")),
        }
    }
    if let Some(m) = chosen {
        match fitted_heatmap(p, profiles, fit, m) {
            Ok(heat) => keep(
                &mut figs,
                "phi_fitted.png",
                "fitted model φ(z, t) from the fit's start (the first profile, or its layered interface made sharp)",
                heat.write(&dir.join("phi_fitted.png")),
            )?,
            Err(why) => figs.skipped.push(format!("phi_fitted.png: {why}")),
        }
    }
    let outputs = figs.written.iter().map(|(f, _)| out.join(f)).collect();
    Ok((outputs, figs))
}

fn model_flux(p: &Pipeline, m: &ModelRecord) -> Result<Flux, FluxError> {
    Flux::new(m.model, m.kappa.unwrap_or(0.0), p.fit.params().normalisation)
}

/// The chosen model solved from the fit's start (the measured first profile, or the sharp layered
/// interface it was taken for: [`crate::theory::fit::fit_start`]) over the measured cycles, on the
/// same height axis (z/h, h the box height) as the measured map.
fn fitted_heatmap(
    p: &Pipeline,
    profiles: &Profiles,
    fit: &FitSummary,
    m: &ModelRecord,
) -> Result<Heatmap, Box<dyn std::error::Error + Send + Sync>> {
    let mut frames = profiles.frames();
    let (first, rows) = frames.next().ok_or("no profiles")?;
    let last = profiles.frames().last().map_or(first, |(f, _)| f);
    // The start the fit solved from (a layered one sharp inside its mixed bin, wall layers filled).
    let initial = crate::theory::fit::fit_start(profiles, &p.fit)?;
    let flux = model_flux(p, m)?;
    let height_hat = p.box_mm.lz() / fit.amplitude_mm;
    let mut sp = SolveParams::new(flux, m.sr, m.dr, height_hat, 0.0, last - first);
    sp.cells = rows.len() * 4;
    sp.initial = initial;
    let settings = sp.validate()?;
    let sol = solve(&settings, &ProgressBar::hidden());
    let title = format!(
        "{}: fitted {} model, S_r = {}, S_r/D_r = {}",
        p.raw.name,
        m.model,
        short(m.sr),
        short(m.sr / m.dr)
    );
    let mut heat = solution_heatmap(&sol, &HeightAxis::Relative, &title);
    heat.x = heat.x.iter().map(|t| t + first as f64).collect();
    Ok(heat)
}

/// Three significant digits, in scientific notation when far from 1.
fn short(v: f64) -> String {
    if v != 0.0 && !(1e-3..1e4).contains(&v.abs()) {
        format!("{v:.2e}")
    } else {
        significant(v, 3).to_string()
    }
}

/// `v` rounded to `digits` significant digits.
fn significant(v: f64, digits: i32) -> f64 {
    if v == 0.0 || !v.is_finite() {
        return v;
    }
    let scale = 10f64.powi(digits - 1 - v.abs().log10().floor() as i32);
    (v * scale).round() / scale
}
