//! `rims link`: positions table → tracks table.

use super::Global;
use anyhow::Context;
use rims::io::tables::{read_positions, write_positions};
use rims::link::{LinkParams, link};
use std::path::PathBuf;

/// Link per-cycle positions into tracks (adds a `particle` column).
#[derive(Debug, clap::Args)]
pub struct LinkArgs {
    /// Positions table (`frame,x,y,z,diameter,species`, sorted by frame).
    pub positions: PathBuf,
    /// Tracks table to write (the positions columns plus `particle`).
    #[arg(long)]
    pub out: PathBuf,
    /// Search radius in mm (both species) [default: 0.6 × each species' median diameter].
    #[arg(long, value_name = "MM", allow_negative_numbers = true)]
    pub search_radius: Option<f64>,
    /// Cycles a particle may go undetected and still continue its track.
    #[arg(long, default_value_t = LinkParams::default().memory, value_name = "N")]
    pub memory: u32,
    /// Predict each track's position from its previous displacement (steady motion).
    #[arg(long)]
    pub predict: bool,
    /// Fit and remove a global drift and a height-linear shear offset per pair of cycles.
    #[arg(long)]
    pub drift: bool,
    /// Greedy nearest-neighbour linking instead of optimal assignment (a baseline).
    #[arg(long)]
    pub greedy: bool,
    /// Near-equal margin (units of R²) within which another set of links counts as ambiguous.
    #[arg(long, default_value_t = LinkParams::default().ambiguity, allow_negative_numbers = true)]
    pub ambiguity: f64,
    /// Components with more nodes than this are linked greedily (and reported).
    #[arg(long, default_value_t = LinkParams::default().max_component)]
    pub max_component: usize,
}

impl LinkArgs {
    /// The library's settings from the flags.
    pub fn params(&self) -> LinkParams {
        let d = LinkParams::default();
        LinkParams {
            search_radius: self.search_radius,
            memory: self.memory,
            predict: d.predict || self.predict,
            drift: d.drift || self.drift,
            method: if self.greedy { rims::link::Method::Greedy } else { d.method },
            max_component: self.max_component,
            ambiguity: self.ambiguity,
        }
    }
}

pub fn run(args: &LinkArgs, g: &Global) -> anyhow::Result<()> {
    super::writable(&args.out)?;
    let settings = args.params().validate().map_err(super::flag_error)?;
    let positions = read_positions(&args.positions)?;
    let bar = g.bar(0, "linking");
    let linked =
        link(&positions, &settings, &bar).with_context(|| format!("{}", args.positions.display()))?;
    write_positions(&args.out, &linked.tracks)?;
    let s = &linked.stats;
    g.say(format!(
        "linked {} detections in {} frames into {} tracks: {} links ({} across gaps); search radius {:.3} mm \
         (small), {:.3} mm (large)",
        positions.len(),
        s.frames,
        s.tracks,
        s.links,
        s.gap_links,
        s.radius[0],
        s.radius[1]
    ));
    g.say(format!(
        "{} assignment components, largest {} tracks + detections, {} ambiguous ({:.2} %)",
        s.components,
        s.largest_component,
        s.ambiguous,
        if s.components == 0 { 0.0 } else { 100.0 * s.ambiguous as f64 / s.components as f64 }
    ));
    if !s.drift.is_empty() {
        let n = s.drift.len() as f64;
        let mean = |f: &dyn Fn(&rims::link::Drift) -> f64| s.drift.iter().map(|(_, d)| f(d)).sum::<f64>() / n;
        g.say(format!(
            "drift removed: mean offset per cycle ({:.4}, {:.4}, {:.4}) mm at z = 0, shear dx/dz {:.5} mm/mm per cycle",
            mean(&|d| d.offset[0]),
            mean(&|d| d.offset[1]),
            mean(&|d| d.offset[2]),
            mean(&|d| d.shear[0])
        ));
    }
    for w in &linked.warnings {
        g.say(format!("rims: warning: {w}"));
    }
    g.say(format!("wrote {}", args.out.display()));
    Ok(())
}
