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
    /// Search radius in mm (both species) [default: learned, covering the measured steps with
    /// probability --coverage; 0.6 × each species' median diameter with --no-learn].
    #[arg(long, value_name = "MM", allow_negative_numbers = true)]
    pub search_radius: Option<f64>,
    /// Cycles a particle may go undetected and still continue its track [default: learned, 0 when
    /// no detection goes missing; 2 with --no-learn].
    #[arg(long, value_name = "N")]
    pub memory: Option<u32>,
    /// Predict each track's position from its previous displacement (steady motion).
    #[arg(long)]
    pub predict: bool,
    /// Fit and remove a global drift and a height-linear shear offset per pair of cycles [default:
    /// learned, on when the data show drift or shear].
    #[arg(long, conflicts_with = "no_drift")]
    pub drift: bool,
    /// Never remove a drift.
    #[arg(long)]
    pub no_drift: bool,
    /// Do not measure the motion model first: fixed defaults (0.6 d radius, memory 2, no drift,
    /// Euclidean costs).
    #[arg(long)]
    pub no_learn: bool,
    /// Probability that the learned search radius covers a step.
    #[arg(long, default_value_t = LinkParams::default().coverage, allow_negative_numbers = true)]
    pub coverage: f64,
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
            memory: self.memory.or(d.memory),
            predict: d.predict || self.predict,
            drift: if self.drift {
                Some(true)
            } else if self.no_drift {
                Some(false)
            } else {
                d.drift
            },
            learn: d.learn && !self.no_learn,
            coverage: self.coverage,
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
    if let Some(l) = &s.learned {
        for (sp, m) in l.species.iter().enumerate() {
            if let Some(m) = m {
                g.say(format!(
                    "learned ({} spheres, {} pilot steps): RMS step per axis ({:.3}, {:.3}, {:.3}) mm, median step \
                     ({:.3}, {:.3}, {:.3}) mm, search radius {:.3} mm covering {:.2} % of steps ({:.3} % beyond the \
                     Gaussian radius)",
                    rims::Species::BOTH[sp].as_str(),
                    m.steps,
                    m.sigma[0],
                    m.sigma[1],
                    m.sigma[2],
                    m.mean_step[0],
                    m.mean_step[1],
                    m.mean_step[2],
                    m.radius,
                    100.0 * l.coverage,
                    100.0 * m.tail_share
                ));
                if m.step_scale > 0.0 {
                    g.say(format!(
                        "learned ({} spheres): expected wrong links calibrated by simulating the pilot cycles with steps \
                         {:.2} × the learned ones{}: {:.2} % wrong there, cost-gap estimate {}",
                        rims::Species::BOTH[sp].as_str(),
                        m.step_scale,
                        if l.hard_spheres { ", overlaps relaxed as in a packing" } else { "" },
                        100.0 * m.sim_wrong_share,
                        match (m.uncaught_share, m.wrong_factor) {
                            (Some(u), _) => format!("+ {:.2} % per link (wrong links the gaps miss)", 100.0 * u),
                            (None, Some(f)) => format!("× {f:.2}"),
                            (None, None) => "(too few priced: each link at that share)".to_string(),
                        }
                    ));
                }
                if m.heavy_tail {
                    g.say(format!(
                        "learned ({} spheres): heavy-tailed steps: costs weighted by the RMS step per axis ({:.3}, \
                         {:.3}, {:.3}) mm, search radius covering an exponential tail",
                        rims::Species::BOTH[sp].as_str(),
                        m.rms[0],
                        m.rms[1],
                        m.rms[2]
                    ));
                }
            }
        }
        for (sp, r) in l.sparse_radius.iter().enumerate() {
            if let (Some(r), None) = (r, l.species[sp]) {
                g.say(format!(
                    "learned ({}): too few spheres to learn a step model; search radius {r:.3} mm, half their \
                     smallest spacing (at most 2 d)",
                    rims::Species::BOTH[sp].as_str()
                ));
            }
        }
        g.say(format!(
            "learned: {} re-found after a missed cycle ({:.3} % of detections) → memory {} cycle(s){}; drift {}",
            if l.gap_share > 0.0 { "detections" } else { "no detection" },
            100.0 * l.gap_share,
            l.memory,
            if s.memory != l.memory { format!(" (--memory {} given)", s.memory) } else { String::new() },
            match (l.drift, s.drift_removed) {
                (true, true) => "seen and removed",
                (false, false) => "not seen",
                (true, false) => "seen, kept (--no-drift)",
                (false, true) => "not seen, removed (--drift)",
            }
        ));
    }
    if s.expected_wrong.is_finite() {
        let worst = s.pairs.iter().max_by(|a, b| a.wrong_share().total_cmp(&b.wrong_share()));
        g.say(format!(
            "link quality: {} uncertain links ({:.2} %), expected wrong links {:.1} ({:.3} %){}",
            s.uncertain_links,
            100.0 * s.uncertain_links as f64 / s.links.max(1) as f64,
            s.expected_wrong,
            100.0 * s.expected_wrong / s.links.max(1) as f64,
            worst.map_or(String::new(), |w| format!(
                "; worst pair of cycles: frame {} ({:.3} % expected wrong)",
                w.frame,
                100.0 * w.wrong_share()
            ))
        ));
    }
    g.say(format!(
        "{} assignment components, largest {} tracks + detections, {} ambiguous ({:.2} %)",
        s.components,
        s.largest_component,
        s.ambiguous,
        if s.components == 0 { 0.0 } else { 100.0 * s.ambiguous as f64 / s.components as f64 }
    ));
    if !s.drift.is_empty() {
        let n = s.drift.len() as f64;
        for (sp, species) in rims::Species::BOTH.iter().enumerate() {
            let mean = |f: &dyn Fn(&rims::link::Drift) -> f64| {
                s.drift.iter().map(|(_, d)| f(&d[sp])).sum::<f64>() / n
            };
            g.say(format!(
                "drift removed ({} spheres): mean offset per cycle ({:.4}, {:.4}, {:.4}) mm at z = 0, shear dx/dz {:.5} mm/mm per cycle",
                species.as_str(),
                mean(&|d| d.offset[0]),
                mean(&|d| d.offset[1]),
                mean(&|d| d.offset[2]),
                mean(&|d| d.shear[0])
            ));
        }
    }
    for w in &linked.warnings {
        g.say(format!("rims: warning: {w}"));
    }
    g.say(format!("wrote {}", args.out.display()));
    Ok(())
}
