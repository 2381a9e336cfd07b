//! Write a synthetic tracks table with the paper's asymmetric segregation kinematics (cubic flux,
//! κ = 0.89, S_r = 0.030, S_r/D_r = 29.6, A = h·tan 30°, h = 87 mm) for `rims stats`:
//!
//! `cargo run --release --example segregating_tracks -- OUT.csv [FRAMES] [SEED] [walls|free]`
//!
//! `walls` (default): 1,200 spheres between a reflecting floor at z = 0 and a lid at z = 96 mm (the
//! bed's top), in the box 51 × 37 × 96 mm (`--box 51,37,96`). `free`: no walls, the bed starts
//! 30 mm up in a 51 × 37 × 155 mm box (`--box 51,37,155`) and diffusion spreads it; every step then
//! follows the drift law exactly, as the kinematics check in tests/figures_stats.rs needs.

use rims::fields::{Kernel, ProfileSettings};
use rims::io::tables::write_positions;
use rims::synth::tracks::{SegregationDrift, SeriesSpec, evolve, generate};
use rims::theory::{Flux, Normalisation};
use rims::{BoxMm, Particle};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let usage = "usage: segregating_tracks OUT.csv [FRAMES] [SEED] [walls|free]";
    let out = args.get(1).ok_or(usage)?;
    let frames: u32 = args.get(2).map_or(Ok(40), |s| s.parse())?;
    let seed: u64 = args.get(3).map_or(Ok(7), |s| s.parse())?;
    let walls = match args.get(4).map(String::as_str) {
        None | Some("walls") => true,
        Some("free") => false,
        Some(_) => return Err(usage.into()),
    };
    let (sr, ratio, h) = (0.030, 29.6, 87.0);
    let (lift, lz) = if walls { (0.0, 96.0) } else { (30.0, 155.0) };
    let amplitude = h * 30f64.to_radians().tan();
    let dr = sr / ratio;
    // 1,200 spheres fill the 51 × 37 mm base to about 93 mm at the generator's lattice spacing.
    let base = SeriesSpec { n_particles: 1200, frames: 1, seed, ..Default::default() };
    let start: Vec<Particle> = generate(&base)?
        .truth
        .rows
        .iter()
        .map(|p| Particle { z: (p.z + lift).min(lz - p.radius()), ..*p })
        .collect();
    let spec = SeriesSpec {
        frames,
        rms_step: 0.3,
        cage: 0.5,
        segregation: Some(SegregationDrift {
            flux: Flux::cubic(0.89, Normalisation::Amplitude)?,
            sr,
            amplitude,
            diffusion: (2.0 * dr).sqrt() * amplitude,
            profile: ProfileSettings::new(BoxMm::new(51.0, 37.0, lz)?, 4.0, Kernel::Slab)?,
            walls: walls.then_some([0.0, lz]),
        }),
        seed,
        ..Default::default()
    };
    let series = evolve(&start, &spec)?;
    write_positions(std::path::Path::new(out), &series.truth)?;
    eprintln!(
        "{} rows, {frames} cycles, A = {amplitude:.2} mm, box 51,37,{lz} mm{} → {out}",
        series.truth.rows.len(),
        if walls { " with walls" } else { "" }
    );
    Ok(())
}
