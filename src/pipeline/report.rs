//! `report.md` and `cycles.csv` of an output folder: what was run (pipeline, version, settings),
//! per-cycle detection counts and fit quality, warnings, the statistics and fitted model, and the
//! figures. Built only from cached, deterministic data (no clock, no cache hits), so a resumed run
//! writes the same bytes as a fresh one.

use super::cache::CycleRecord;
use super::config::Pipeline;
use super::stages::{Figures, FitSummary, LinkSummary};
use super::{BadCycle, Manifest, PipelineError, StageRun, StatsSummary, VERSION, write_err};
use crate::io::atomic::{write_atomic, write_atomic_bytes};
use crate::io::csvfmt::{opt_display, write_table};
use serde::Serialize;
use std::fmt::Write as _;
use std::path::Path;

/// Everything the report shows.
pub struct ReportInput<'a> {
    pub pipeline: &'a Pipeline,
    pub manifest: &'a Manifest,
    pub records: &'a [CycleRecord],
    pub bad: &'a [BadCycle],
    pub first_cycle: u64,
    pub stages: &'a [(super::Stage, StageRun)],
    pub stats: &'a StatsSummary,
    pub link: &'a LinkSummary,
    pub fit: &'a FitSummary,
    pub figures: &'a Figures,
    /// The demo generator's warnings (none for scans read from a folder).
    pub generator: &'a [String],
}

/// Warnings of a run, each once with the cycles it concerns: bad cycles, cycles with too few
/// spheres or low contrast, locate's, linking's and the statistics' own warnings. Routine counts
/// (ghosts and duplicates dropped, near-tie links below the warning share) are in the tables, not
/// here.
pub fn warnings(r: &ReportInput) -> Vec<String> {
    let p = r.pipeline;
    let mut out: Vec<String> = r.generator.iter().map(|w| format!("[demo] {w}")).collect();
    for b in r.bad {
        out.push(format!("cycle {} ({}): skipped: {}", b.cycle, b.path.display(), b.reason));
    }
    // Per-cycle warnings grouped by kind (the message with its numbers left out), so forty cycles
    // with the same problem make one line.
    let mut kinds: Vec<(String, Vec<(u64, String)>)> = Vec::new();
    let mut add = |cycle: u64, message: String| {
        let kind: String = message.chars().filter(|c| !c.is_ascii_digit() && *c != '.').collect();
        match kinds.iter_mut().find(|(k, _)| *k == kind) {
            Some((_, list)) => list.push((cycle, message)),
            None => kinds.push((kind, vec![(cycle, message)])),
        }
    };
    for c in r.records {
        let n = c.count[0] + c.count[1];
        if n < p.min_particles {
            add(c.cycle, format!("only {n} spheres located (checks.min_particles = {})", p.min_particles));
        }
        if (c.cnr as f64) < p.raw.checks.min_cnr {
            add(
                c.cycle,
                format!("low contrast, CNR {:.1} < checks.min_cnr = {}", c.cnr, p.raw.checks.min_cnr),
            );
        }
        for w in &c.warnings {
            add(c.cycle, w.clone());
        }
    }
    for (_, list) in kinds {
        let (first, message) = &list[0];
        let cycles: Vec<String> = list.iter().map(|(c, _)| c.to_string()).collect();
        out.push(if list.len() == 1 {
            format!("cycle {first}: {message}")
        } else {
            format!(
                "{} cycles ({}): {message} (cycle {first}; the others alike)",
                list.len(),
                cycles.join(", ")
            )
        });
    }
    for w in &r.link.warnings {
        out.push(format!("link: {w}"));
    }
    for w in &r.stats.warnings {
        out.push(format!("stats: {w}"));
    }
    if let Some(e) = &r.fit.error {
        out.push(format!("fit: {e}"));
    }
    if let (Some(c), Some(d)) = (r.fit.chosen, &r.fit.drift)
        && let Some(m) = r.fit.fits.get(c)
    {
        if let Some(w) = crate::theory::fit::disagreement(&m.sr_estimate(), &d.estimate) {
            out.push(format!("fit: {w}"));
        }
    }
    for w in &r.figures.skipped {
        out.push(format!("figures: {w}"));
    }
    out
}

fn num(v: Option<f64>, digits: usize) -> String {
    v.map_or("–".into(), |x| format!("{x:.digits$}"))
}

/// The text of `report.md`.
pub fn markdown(r: &ReportInput) -> String {
    let p = r.pipeline;
    let mut s = String::new();
    let _ = writeln!(s, "# rims pipeline report: {}\n", p.raw.name);
    let _ = writeln!(s, "- pipeline file: `{}`", p.file.display());
    let _ = writeln!(s, "- input: {}", r.manifest.input);
    let _ = writeln!(s, "- rims version: {VERSION}");
    let _ = writeln!(
        s,
        "- box interior: {} × {} × {} mm at origin ({}, {}, {}) mm; diameters {} and {} mm",
        p.box_mm.lx(),
        p.box_mm.ly(),
        p.box_mm.lz(),
        p.origin[0],
        p.origin[1],
        p.origin[2],
        p.locate.diameters[0],
        p.locate.diameters[1]
    );
    let good = r.records.len();
    let _ = writeln!(
        s,
        "- cycles: {good} located, {} bad (on_bad_cycle = \"{}\"); frame = cycle − {}\n",
        r.bad.len(),
        match p.raw.on_bad_cycle {
            super::config::OnBadCycle::Skip => "skip",
            super::config::OnBadCycle::Fail => "fail",
        },
        r.first_cycle
    );

    let _ = writeln!(s, "## Stages\n");
    let _ = writeln!(s, "| stage | state |\n|---|---|");
    for (name, run) in r.stages {
        let state = match run {
            StageRun::Computed | StageRun::Cached => "done".to_string(),
            StageRun::NotRun(why) => format!("not run: {why}"),
        };
        let _ = writeln!(s, "| {name} | {state} |");
    }

    let _ = writeln!(s, "\n## Warnings\n");
    let w = warnings(r);
    if w.is_empty() {
        let _ = writeln!(s, "None.");
    }
    for line in &w {
        let _ = writeln!(s, "- {line}");
    }

    let _ = writeln!(s, "\n## Cycles\n");
    let _ = writeln!(
        s,
        "Counts of located spheres; CNR = contrast-to-noise ratio of the scan; RMS residual of the \
         refined model image (fraction of the contrast); low-confidence share = spheres whose residual \
         exceeds 3× the median.\n"
    );
    let _ = writeln!(
        s,
        "| cycle | frame | file | small | large | CNR | RMS residual | fitted d_s, d_l (mm) | d spread s, l | PSF σ_x, σ_y, σ_z (mm) | low-confidence | ghosts, duplicates dropped | stripes along the beam |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for c in r.records {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {:.1} | {:.4} | {:.3}, {:.3} | {:.1} %, {:.1} % | {:.3}, {:.3}, {:.3} | {:.1} % | {}, {} | {} |",
            c.cycle,
            c.cycle - r.first_cycle,
            c.file,
            c.count[0],
            c.count[1],
            c.cnr,
            c.rms_residual,
            c.fitted_diameters[0],
            c.fitted_diameters[1],
            100.0 * c.diameter_spread[0],
            100.0 * c.diameter_spread[1],
            c.fitted_psf[0],
            c.fitted_psf[1],
            c.fitted_psf[2],
            100.0 * c.low_confidence,
            c.dropped[0],
            c.dropped[1],
            c.stripes_measured().map_or("–".to_string(), |t| format!(
                "{:.2} % spread, score {:.1}{}",
                100.0 * t.spread,
                t.score,
                if t.divided { ", divided out" } else { "" }
            ))
        );
    }
    for b in r.bad {
        let _ =
            writeln!(s, "| {} | – | {} | bad: {} | | | | | | | | | |", b.cycle, b.path.display(), b.reason);
    }

    let _ = writeln!(s, "\n## Tracks\n");
    let l = r.link;
    let _ = writeln!(
        s,
        "{} tracks from {} links ({} across gaps); search radius {:.3} mm (small), {:.3} mm (large); \
         {} assignment components, {} of them with near-equal alternatives (within link.ambiguity = {} R²), \
         which leave {} links ({:.2} %) uncertain; {} components linked greedily (oversized). Table: \
         [tracks.csv](tracks.csv).",
        l.tracks,
        l.links,
        l.gap_links,
        l.search_radius_mm[0],
        l.search_radius_mm[1],
        l.components,
        l.ambiguous_components,
        p.link.params().ambiguity,
        l.uncertain_links,
        100.0 * l.uncertain_links as f64 / l.links.max(1) as f64,
        l.oversized
    );
    if let Some(m) = &l.learned {
        let _ = writeln!(
            s,
            "\nMotion model measured from {} pilot pairs of cycles (link.learn; any value set in [link] overrides it):\n",
            m.pairs
        );
        let _ = writeln!(
            s,
            "| species | pilot steps | RMS step x, y, z (mm/cycle) | median step x, y, z (mm) | search radius (mm) | beyond the Gaussian radius |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|");
        for (sp, sm) in m.species.iter().enumerate() {
            if let Some(sm) = sm {
                let _ = writeln!(
                    s,
                    "| {} | {} | {:.3}, {:.3}, {:.3} | {:.3}, {:.3}, {:.3} | {:.3}{} | {:.3} %{} |",
                    crate::table::Species::BOTH[sp].as_str(),
                    sm.steps,
                    sm.sigma[0],
                    sm.sigma[1],
                    sm.sigma[2],
                    sm.mean_step[0],
                    sm.mean_step[1],
                    sm.mean_step[2],
                    sm.radius,
                    if sm.capped { " (capped at 2 d)" } else { "" },
                    100.0 * sm.tail_share,
                    if sm.heavy_tail {
                        format!(
                            " (heavy tail: costs weighted by the RMS steps {:.3}, {:.3}, {:.3} mm)",
                            sm.rms[0], sm.rms[1], sm.rms[2]
                        )
                    } else {
                        String::new()
                    }
                );
            }
        }
        for (sp, r) in m.sparse_radius.iter().enumerate() {
            if let (Some(r), None) = (r, m.species[sp]) {
                let _ = writeln!(
                    s,
                    "| {} | too few to learn from | | | {:.3} (half their smallest spacing, at most 2 d) | |",
                    crate::table::Species::BOTH[sp].as_str(),
                    r
                );
            }
        }
        let _ = writeln!(
            s,
            "\nRadius covering {:.2} % of steps; {:.3} % of detections found again after a missed cycle → memory {} \
             (used: {}); drift {} (removed: {}).",
            100.0 * m.coverage,
            100.0 * m.gap_share,
            m.memory,
            l.memory,
            if m.drift { "seen" } else { "not seen" },
            if l.drift_removed { "yes" } else { "no" }
        );
    }
    if let Some(w) = l.expected_wrong {
        let _ = writeln!(
            s,
            "\nExpected wrong links (from each link's cost gap to its best alternative under the learned model, \
             calibrated on the pilot cycles re-linked after moving them by simulated steps{}; see the README's \
             Linking section): {w:.1} of {} ({:.3} %).",
            if l.learned.as_ref().is_some_and(|m| m.hard_spheres) {
                ", with their overlaps relaxed as in a packing (on rims's own rendered packings 0.8–1.0× the \
                 actual wrong links summed over five of them, on the demo pipeline 2.2×)"
            } else {
                ""
            },
            l.links,
            100.0 * w / l.links.max(1) as f64
        );
        // The pairs of cycles to look at first.
        let mut worst: Vec<&crate::link::PairQuality> = l.pairs.iter().collect();
        worst.sort_by(|a, b| b.wrong_share().total_cmp(&a.wrong_share()));
        if !worst.is_empty() {
            let _ = writeln!(
                s,
                "\n| pair of cycles (later frame) | links | uncertain | expected wrong |\n|---|---|---|---|"
            );
            for q in worst.iter().take(5) {
                let _ = writeln!(
                    s,
                    "| {} | {} | {} ({:.2} %) | {:.1} ({:.3} %) |",
                    q.frame,
                    q.links,
                    q.uncertain,
                    100.0 * q.uncertain as f64 / q.links.max(1) as f64,
                    q.expected_wrong,
                    100.0 * q.wrong_share()
                );
            }
            let _ = writeln!(
                s,
                "\n(the {} worst of {} pairs by expected wrong share)",
                worst.len().min(5),
                worst.len()
            );
        }
    }

    let _ = writeln!(s, "\n## Statistics\n");
    let st = r.stats;
    match st.t_s {
        Some(t) => {
            let _ = writeln!(s, "- segregation time t_s = {t} cycles (tolerance {})", st.tolerance);
        }
        None => {
            let _ = writeln!(s, "- segregation time: not reached (tolerance {})", st.tolerance);
        }
    }
    let _ = writeln!(
        s,
        "- final centres of mass: small {} mm, large {} mm",
        num(st.final_com[0], 3),
        num(st.final_com[1], 3)
    );
    for (sp, tau, z) in &st.com_fits {
        let _ = writeln!(s, "- {sp} centre of mass: exponential τ = {tau:.3} cycles, z∞ = {z:.3} mm");
    }
    for (sp, d0, w2) in &st.rmsd_fits {
        let _ = writeln!(s, "- {sp} σ² = D₀τ + w²τ²: D₀ = {d0:.4} mm²/cycle, w² = {w2:.4} mm²/cycle²");
    }
    let _ = writeln!(s, "- {} per-cycle displacements", st.displacements);
    for n in &st.notes {
        let _ = writeln!(s, "- {n}");
    }
    if let Some(n) = p.profiles.bin_note() {
        let _ = writeln!(s, "- profiles: {n}");
    }
    let tables: Vec<String> = st.files.iter().map(|f| format!("[{f}](stats/{f})")).collect();
    let _ = writeln!(s, "- tables: {}; profiles: [profiles.csv](profiles.csv)", tables.join(", "));

    let _ = writeln!(s, "\n## Fitted model\n");
    let f = r.fit;
    match (&f.error, f.chosen) {
        (Some(e), _) => {
            let _ = writeln!(s, "Not fitted: {e}.");
        }
        (None, Some(c)) => {
            let best = &f.fits[c];
            let _ = writeln!(
                s,
                "Chosen: **{}** flux (fit.model = \"{}\"; the cubic only when κ is more than 2σ from 0 and its BIC is lower by more than 2). \
                 Heights in ẑ = z/A with A = h tan θ_max = {:.3} mm.\n",
                best.model,
                json_word(&p.fit.params().model),
                f.amplitude_mm
            );
            let _ =
                writeln!(s, "| model | S_r (1/cycle) | D_r (1/cycle) | S_r/D_r | κ | RSS | n | AIC | BIC |");
            let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
            for m in &f.fits {
                let kappa = match (m.kappa, m.kappa_sigma) {
                    (Some(k), Some(e)) => format!("{k:.3} ± {e:.3}"),
                    _ => "–".into(),
                };
                let _ = writeln!(
                    s,
                    "| {} | {:.5} ± {:.1e} | {:.3e} ± {:.1e} | {:.2} | {} | {:.4} | {} | {:.1} | {:.1} |",
                    m.model,
                    m.sr,
                    m.sr_sigma,
                    m.dr,
                    m.dr_sigma,
                    m.sr / m.dr,
                    kappa,
                    m.rss,
                    m.n,
                    m.aic,
                    m.bic
                );
            }
            for m in &f.fits {
                for u in &m.undetermined {
                    let _ = writeln!(s, "\n{} fit: {} is undetermined ({}).", m.model, u.parameter, u.why);
                }
            }
            if let Some(d) = &f.drift {
                let _ = writeln!(
                    s,
                    "| from ⟨Δz⟩(φ) (stats, {} flux held) | {:.5} ± {:.1e} | | | | χ²/dof {:.2} | {} bins | | |",
                    best.model, d.estimate.sr, d.estimate.sr_sigma, d.estimate.chi2_red, d.estimate.bins
                );
            }
            if let super::config::Source::Demo(d) = &p.source {
                // The demo's series is driven by the continuum with these coefficients, so the
                // fit should find them (within the scatter of so few spheres).
                let series = d.series(p.fit.params(), p.locate.diameters);
                let a = series.amplitude(p.box_mm);
                let dr = crate::synth::series::continuum_diffusivity(&series) / (a * a);
                let kappa = if d.flux == crate::theory::FluxKind::Cubic {
                    format!("{:.3}", d.kappa)
                } else {
                    "–".into()
                };
                let _ = writeln!(
                    s,
                    "| imposed (demo) | {:.5} | {:.3e} | {:.2} | {} | | | | |",
                    d.sr,
                    dr,
                    d.sr / dr,
                    kappa
                );
            }
            if let Some(i) = &best.initial {
                let _ = writeln!(s, "\nThe model is solved from {}.", i.describe());
            }
            if let Some(e) = &best.error_model {
                let _ = writeln!(s, "\nErrors are 1σ: {}.", e.describe());
            }
        }
        (None, None) => {
            let why = match r.stages.iter().find(|(n, _)| *n == super::Stage::Fit) {
                Some((_, StageRun::NotRun(w))) => w.clone(),
                _ => "no model".into(),
            };
            let _ = writeln!(s, "Not fitted: {why}.");
        }
    }

    let _ = writeln!(s, "\n## Figures\n");
    if r.figures.written.is_empty() {
        let _ = writeln!(s, "None in this run.");
    }
    for (path, caption) in &r.figures.written {
        let _ = writeln!(s, "{caption}:\n\n![{caption}]({})\n", path.display());
    }

    let _ = writeln!(s, "\n## Settings\n");
    let toml = toml::to_string(&p.raw).unwrap_or_default();
    let _ = writeln!(s, "```toml\n{}```", toml);
    s
}

/// One line of `cycles.csv`; a bad cycle has only its number, frame, file and status.
#[derive(Default, Serialize)]
struct CycleRow {
    cycle: u64,
    frame: u64,
    /// Quoted by csv should a name hold a comma or a quote, which would otherwise shift the row.
    file: String,
    status: &'static str,
    n_small: Option<usize>,
    n_large: Option<usize>,
    #[serde(serialize_with = "opt_display")]
    cnr: Option<f32>,
    #[serde(serialize_with = "opt_display")]
    rms_residual: Option<f64>,
    #[serde(serialize_with = "opt_display")]
    low_confidence: Option<f64>,
    ghosts: Option<usize>,
    duplicates: Option<usize>,
    warnings: Option<usize>,
    /// Line-to-line spread of the light along the beam beyond the noise (a fraction; empty where
    /// not measured), and whether it was divided out.
    #[serde(serialize_with = "opt_display")]
    stripe_spread: Option<f64>,
    stripes_divided: Option<bool>,
}

/// The rows of `cycles.csv`: one per cycle, good or bad, in cycle order.
fn cycle_rows(r: &ReportInput) -> Vec<CycleRow> {
    let mut rows: Vec<CycleRow> = r
        .records
        .iter()
        .map(|c| CycleRow {
            cycle: c.cycle,
            frame: c.cycle - r.first_cycle,
            file: c.file.clone(),
            status: "ok",
            n_small: Some(c.count[0]),
            n_large: Some(c.count[1]),
            cnr: Some(c.cnr),
            rms_residual: Some(c.rms_residual),
            low_confidence: Some(c.low_confidence),
            ghosts: Some(c.dropped[0]),
            duplicates: Some(c.dropped[1]),
            warnings: Some(c.warnings.len()),
            stripe_spread: c.stripes_measured().map(|t| t.spread),
            stripes_divided: c.stripes_measured().map(|t| t.divided),
        })
        .collect();
    rows.extend(r.bad.iter().map(|b| CycleRow {
        cycle: b.cycle,
        frame: b.cycle - r.first_cycle,
        file: b.path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        status: "bad",
        ..CycleRow::default()
    }));
    rows.sort_by_key(|row| row.cycle);
    rows
}

/// Write `report.md`, `cycles.csv` and a copy of the pipeline file into `out`.
pub fn write(out: &Path, r: &ReportInput) -> Result<(), PipelineError> {
    let path = out.join("cycles.csv");
    write_atomic(&path, |w| write_table(w, CycleRow::default(), cycle_rows(r))).map_err(write_err(&path))?;
    let path = out.join("pipeline.toml");
    let text = toml::to_string(&r.pipeline.raw).unwrap_or_default();
    write_atomic_bytes(&path, text.as_bytes()).map_err(write_err(&path))?;
    let path = out.join("report.md");
    write_atomic_bytes(&path, markdown(r).as_bytes()).map_err(write_err(&path))
}

/// A unit enum as its pipeline-file word (`"auto"`).
fn json_word<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_value(v).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default()
}
