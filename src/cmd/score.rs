//! `rims score`: located positions against ground truth.

use super::Global;
use anyhow::Result;
use rims::geometry::VoxelSize;
use rims::io::tables::read_positions;
use rims::score::detect::score_detections;
use rims::score::links::{ScoreParams, best_possible, score_links};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct ScoreArgs {
    /// True positions (e.g. `truth.csv` of `rims render`).
    truth: PathBuf,
    /// Located positions.
    positions: PathBuf,
    /// Voxel size DX,DY,DZ in mm, for errors in voxels and the pixel-locking histogram.
    #[arg(long)]
    voxel: Option<VoxelSize>,
    /// Matching tolerance in mm (default: half the small diameter).
    #[arg(long)]
    tolerance: Option<f64>,
    /// Print the scores as one JSON object.
    #[arg(long)]
    json: bool,
}

pub fn run(args: ScoreArgs, _g: &Global) -> Result<()> {
    let truth = read_positions(&args.truth)?;
    let found = read_positions(&args.positions)?;
    let s = score_detections(&truth, &found, args.tolerance, args.voxel)?;
    if args.json {
        super::to_stdout(&serde_json::to_string(&s)?);
        return Ok(());
    }
    super::to_stdout(&format!("matching tolerance {:.3} mm", s.tolerance_mm));
    super::to_stdout(&format!(
        "{:<7} {:>6} {:>6} {:>6} {:>9} {:>9} {:>9} {:>8}  {:>26}  {:>26}",
        "species",
        "truth",
        "found",
        "match",
        "precision",
        "recall",
        "F1",
        "ghosts",
        "RMSE x,y,z (mm)",
        "bias x,y,z (mm)"
    ));
    for sp in &s.species {
        super::to_stdout(&format!(
            "{:<7} {:>6} {:>6} {:>6} {:>9.5} {:>9.5} {:>9.5} {:>8}  {:>8.5},{:>8.5},{:>8.5}  {:>8.5},{:>8.5},{:>8.5}",
            sp.species.as_str(),
            sp.truth,
            sp.found,
            sp.matched,
            sp.precision,
            sp.recall,
            sp.f1,
            sp.interior_ghosts,
            sp.rmse_mm[0],
            sp.rmse_mm[1],
            sp.rmse_mm[2],
            sp.bias_mm[0],
            sp.bias_mm[1],
            sp.bias_mm[2]
        ));
        if let (Some(r), Some(b)) = (sp.rmse_voxels, sp.bias_voxels) {
            super::to_stdout(&format!(
                "{:<7} RMSE {:.4}, {:.4}, {:.4} voxel; bias {:+.4}, {:+.4}, {:+.4} voxel; {} found as the other size",
                "", r[0], r[1], r[2], b[0], b[1], b[2], sp.wrong_size
            ));
        }
    }
    if let Some(l) = &s.locking {
        super::to_stdout(&format!(
            "pixel locking: χ² of located vs true fractional voxel positions (0 when located fractions follow the true ones; ≫ 9 means locking) x {:.1}, y {:.1}, z {:.1}",
            l.chi2[0], l.chi2[1], l.chi2[2]
        ));
    }
    // Tracks against a truth with identities: the link scores too.
    if truth.has_tracks() && found.has_tracks() && found.n_frames() > 1 {
        let settings = ScoreParams { tolerance: s.tolerance_mm, gate: None }.validate()?;
        let l = score_links(&found, &truth, &settings)?;
        let best = best_possible(&truth)?;
        super::to_stdout(&format!(
            "links: {:.4} % of {} true links correct, {:.4} % of {} track links false; {:.2} % of {} true trajectories covered first to last by one track; completeness {:.4}; ISBI α {:.4}, β {:.4}, Jaccard detections {:.4}, tracks {:.4}",
            100.0 * l.correct_fraction,
            l.reference_links,
            100.0 * l.false_fraction,
            l.track_links,
            100.0 * l.covered_first_to_last,
            l.true_trajectories,
            l.completeness,
            l.alpha,
            l.beta,
            l.jaccard_detections,
            l.jaccard_tracks
        ));
        super::to_stdout(&format!(
            "best possible (optimal assignment of the true positions, per species and pair of cycles): {:.4} % of true links",
            100.0 * best.fraction
        ));
    }
    Ok(())
}
