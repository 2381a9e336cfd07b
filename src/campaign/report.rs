//! The campaign's `report.md`: the experiments, the cross-experiment tables with their units and
//! errors, the fits of t_s(Φ) and the figures. Built from the results only (no clock), so a
//! resumed campaign writes the same bytes.

use super::config::Campaign;
use super::cross::ExperimentData;
use super::{CrossReport, experiment_dir};
use std::fmt::Write as _;

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("–".into(), |v| format!("{v:.digits$}"))
}

pub fn markdown(c: &Campaign, data: &[ExperimentData], r: &CrossReport) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Campaign {}\n", c.name);
    let _ = writeln!(s, "Campaign file `{}`; {} experiments.\n", c.file.display(), c.experiments.len());
    let _ = writeln!(s, "## Experiments\n");
    let _ = writeln!(
        s,
        "| experiment | Φ used | Φ measured (cycle 0) | cycles | spheres (cycle 0) | fitted S_r | report |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    for d in data {
        let frames = d.tracks.n_frames();
        let first = d.tracks.frames().next().map_or(0, |(_, rows)| rows.len());
        let sr = d.fit.best().map_or("–".into(), |f| match (f.sr, f.sr_sigma) {
            (Some(v), Some(e)) if e.is_finite() && e < v.abs() => {
                format!("{v:.4} ± {e:.4} ({})", f.model.as_str())
            }
            _ => format!("undetermined ({})", f.model.as_str()),
        });
        let rel = experiment_dir(std::path::Path::new("."), &d.name).join("report.md");
        let _ = writeln!(
            s,
            "| {} | {:.4} | {:.4} | {} | {} | {} | [{}]({}) |",
            d.label,
            d.phi,
            d.phi_measured,
            frames,
            first,
            sr,
            rel.display(),
            rel.display()
        );
    }
    let _ = writeln!(s, "\n## Segregation time t_s(Φ)\n");
    let _ = writeln!(
        s,
        "t_s: the last time a centre of mass is farther than {} of its total travel from its final value \
         (mean of the last {} cycles), interpolated between cycles — the definition of the theory's t_s(Φ). \
         An intruder experiment uses the intruder's own height. Errors: a wild bootstrap of the spheres' \
         random motion ({} resamples), or for a single intruder the first-passage scatter 2DL/v³ of its own walk.\n",
        c.cross.tolerance, c.cross.final_window, c.cross.bootstrap
    );
    let _ = writeln!(
        s,
        "| experiment | Φ | t_s (cycles) | 1σ (cycles) | 95 % interval (cycles) | error from | species | imposed kinematics predict (cycles) |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
    for t in &r.times {
        let interval = match (t.lo, t.hi) {
            (Some(lo), Some(hi)) => format!("{lo:.2}–{hi:.2}"),
            _ => "–".into(),
        };
        let _ = writeln!(
            s,
            "| {} | {:.4} | {} | {} | {} | {} | {} | {} |",
            t.label,
            t.phi,
            opt(t.t_s, 2),
            opt(t.sigma, 2),
            interval,
            if t.error.is_empty() { "–" } else { &t.error },
            t.species,
            opt(t.predicted, 2)
        );
    }
    match &r.linear {
        Some(l) => {
            let _ = writeln!(
                s,
                "\nLinear fit (weighted, {} points; σ widened by √(χ²/dof) where above 1): t_s = ({:.2} ± {:.2}) + ({:.2} ± {:.2}) Φ cycles, χ²/dof {:.2}.",
                l.points, l.intercept, l.intercept_sigma, l.slope, l.slope_sigma, l.chi2_red
            );
        }
        None => {
            let _ = writeln!(s, "\nNo linear fit: fewer than 3 experiments with a t_s and its error.");
        }
    }
    let tf = &r.times_fit;
    match (&tf.error, tf.chosen) {
        (Some(e), _) => {
            let _ = writeln!(s, "\nTheory fitted to t_s(Φ): not done: {e}.");
        }
        (None, Some(i)) => {
            let _ = writeln!(
                s,
                "\nTheory fitted to t_s(Φ) (S_r/D_r held at {:.1}, from {}; h/A = {:.3}):\n",
                tf.ratio, tf.ratio_from, tf.height_hat
            );
            if tf.left_out > 0 {
                let _ = writeln!(
                    s,
                    "{} experiment(s) left out (no t_s or no error, or Φ not inside (0, 1)).\n",
                    tf.left_out
                );
            }
            let _ = writeln!(
                s,
                "Each time weighted by its error; χ² in units of those errors; σ from those errors, widened by \
                 √(χ²/dof) where above 1.\n"
            );
            let _ = writeln!(s, "| model | S_r (per cycle) | κ | χ² | BIC | chosen |");
            let _ = writeln!(s, "|---|---|---|---|---|---|");
            for (j, f) in tf.fits.iter().enumerate() {
                let kappa = match (f.kappa, f.kappa_sigma) {
                    (Some(k), Some(e)) => format!("{k:.3} ± {e:.3}"),
                    _ => "–".into(),
                };
                let _ = writeln!(
                    s,
                    "| {} | {:.5} ± {:.5} | {} | {:.3} | {:.2} | {} |",
                    f.model.as_str(),
                    f.sr,
                    f.sr_sigma,
                    kappa,
                    f.rss,
                    f.bic,
                    if j == i { "yes" } else { "" }
                );
            }
        }
        (None, None) => {}
    }
    if let Some(im) = data.first().and_then(|d| d.imposed)
        && r.imposed_curve.is_some()
    {
        let _ = writeln!(
            s,
            "\nImposed (synthetic): {} flux, S_r = {:.5}, D_r = {:.3e}{}.",
            im.flux.as_str(),
            im.sr,
            im.dr,
            im.kappa.map(|k| format!(", κ = {k:.3}")).unwrap_or_default()
        );
    }
    let _ = writeln!(s, "\n## Segregation velocities\n");
    let _ = writeln!(
        s,
        "w from σ² = D₀τ + w²τ² per experiment and species (`rims stats`' fit, 95 % bootstrap interval over \
         particles; none for fewer than 10 tracks). Synthetic experiments: the same fit on the true trajectories.\n"
    );
    let _ = writeln!(
        s,
        "| experiment | Φ | species | tracks | w (mm/cycle) | 95 % interval (mm/cycle) | D₀ (mm²/cycle) | w, true trajectories (mm/cycle) | measured/true |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    for v in &r.velocities {
        let interval = match (v.w, v.w_lo, v.w_hi) {
            (None, _, _) => "no drift (fitted w² < 0)".into(),
            (Some(_), Some(lo), Some(hi)) => format!("{lo:.3}–{hi:.3}"),
            _ => "–".into(),
        };
        let ratio = match (v.w, v.w_truth) {
            (Some(w), Some(t)) if t > 0.0 => format!("{:.3}", w / t),
            _ => "–".into(),
        };
        let _ = writeln!(
            s,
            "| {} | {:.4} | {} | {} | {} | {} | {} | {} | {} |",
            v.label,
            v.phi,
            v.species.as_str(),
            v.tracks,
            opt(v.w, 3),
            interval,
            opt(v.d0, 3),
            opt(v.w_truth, 3),
            ratio
        );
    }
    if !r.notes.is_empty() {
        let _ = writeln!(s, "\n## Notes\n");
        for n in &r.notes {
            let _ = writeln!(s, "- {n}");
        }
    }
    let _ = writeln!(s, "\n## Figures\n");
    for (f, caption) in &r.figures {
        let _ = writeln!(s, "- [figures/{f}](figures/{f}): {caption}");
    }
    for (f, why) in &r.skipped_figures {
        let _ = writeln!(s, "- figures/{f}: not drawn: {why}");
    }
    let _ = writeln!(
        s,
        "\nTables: `segregation_times.csv`, `velocities.csv`, `rmsd.csv`; everything in `campaign.json`."
    );
    s
}
