//! Drift checks of a synthetic series against the kinematics that made it: the mean vertical
//! displacement per species, and the drift in the mixed zone beside what was imposed there.

use crate::fields::{Kernel, ProfileSettings, frame_profile};
use crate::geometry::BoxMm;
use crate::synth::SynthError;
use crate::synth::series::SeriesSettings;
use crate::table::{Particle, Positions, Species};

/// Mean vertical displacement per cycle of each species [small, large] over the whole series (mm per
/// cycle), from the truth: the sign check of the chosen kinematics (small down, large up).
pub fn mean_drift(truth: &Positions) -> [f64; 2] {
    let mut by_id: std::collections::HashMap<u64, (u32, f64, u32, f64, Species)> = Default::default();
    for p in &truth.rows {
        let Some(id) = p.particle else { continue };
        let e = by_id.entry(id).or_insert((p.frame, p.z, p.frame, p.z, p.species));
        if p.frame < e.0 {
            (e.0, e.1) = (p.frame, p.z);
        }
        if p.frame > e.2 {
            (e.2, e.3) = (p.frame, p.z);
        }
    }
    let mut sum = [0.0; 2];
    let mut cycles = [0u64; 2];
    for (f0, z0, f1, z1, sp) in by_id.into_values() {
        sum[sp.index()] += z1 - z0;
        cycles[sp.index()] += u64::from(f1 - f0);
    }
    std::array::from_fn(|s| if cycles[s] == 0 { 0.0 } else { sum[s] / cycles[s] as f64 })
}

/// Vertical drift in the mixed zone: per species [small, large], the mean measured Δz per cycle of
/// spheres whose local φ (at the start of the step) lies in `phi_range`, beside the mean displacement
/// the kinematics imposed on them before relaxation (mm per cycle), and the number of steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZoneDrift {
    pub measured: [f64; 2],
    pub imposed: [f64; 2],
    pub steps: [usize; 2],
}

/// [`ZoneDrift`] of a truth table (with `particle` ids) in a box of height `bx.lz()`, with the local
/// φ and the kinematics of `series`.
pub fn zone_drift(
    truth: &Positions,
    bx: BoxMm,
    series: &SeriesSettings,
    phi_range: (f64, f64),
) -> Result<ZoneDrift, SynthError> {
    let flux = series.flux_function()?;
    let amplitude = series.amplitude(bx);
    let ps = ProfileSettings::new(bx, 0.25 * series.phi_width, Kernel::Gaussian { width: series.phi_width })
        .map_err(|source| SynthError::Profile { name: "phi_width", value: series.phi_width, source })?;
    let frames: Vec<(u32, &[Particle])> = truth.frames().collect();
    let (mut sum, mut imposed, mut steps) = ([0.0; 2], [0.0; 2], [0usize; 2]);
    for w in frames.windows(2) {
        let ((f0, a), (f1, b)) = (w[0], w[1]);
        if f1 != f0 + 1 {
            continue;
        }
        let profile = frame_profile(f0, a, &ps);
        let next: std::collections::HashMap<u64, f64> =
            b.iter().filter_map(|p| p.particle.map(|id| (id, p.z))).collect();
        for p in a {
            let (Some(id), Some(phi)) = (p.particle, profile.phi_at(p.z)) else { continue };
            let Some(&z1) = next.get(&id) else { continue };
            if !(phi_range.0..=phi_range.1).contains(&phi) {
                continue;
            }
            let s = p.species.index();
            sum[s] += z1 - p.z;
            imposed[s] += amplitude * flux.dz(p.species, series.sr, phi);
            steps[s] += 1;
        }
    }
    let mean =
        |v: [f64; 2]| std::array::from_fn(|s| if steps[s] == 0 { 0.0 } else { v[s] / steps[s] as f64 });
    Ok(ZoneDrift { measured: mean(sum), imposed: mean(imposed), steps })
}
