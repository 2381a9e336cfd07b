//! The built-in demo experiment (the pipeline's `[demo]` table): a packing in the pipeline's box,
//! driven cycle by cycle by [`super::series`] and rendered with the realistic imaging effects.

use super::series::SeriesSettings;
use super::{Effects, PackSettings, SceneSettings};
use crate::geometry::{BoxMm, VoxelSize};
use crate::settings::{self, Invalid};
use crate::theory::FluxKind;
use crate::theory::fit::FitParams;
use serde::{Deserialize, Serialize};

/// Settings of the demo experiment; [`DemoParams::validate`] checks them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DemoParams {
    /// Number of cycles (stacks) to render.
    pub cycles: u32,
    pub seed: u64,
    /// Small spheres' share of the solid volume.
    pub phi: f64,
    /// Contrast-to-noise ratio of the rendered scans.
    pub cnr: f64,
    /// RMS diffusive 3D step of a sphere per cycle (mm).
    pub rms_step: f64,
    /// Mixed start instead of layered (large at the bottom).
    pub mixed: bool,
    /// Solid fraction of the starting packing (default: synth's dense packing). A looser packing leaves
    /// the spheres room to pass each other, so the driven segregation is not all undone by the overlap
    /// relaxation of each cycle.
    pub fraction: Option<f64>,
    /// Segregation driven in the series: S_r per cycle (0: none, a purely diffusive series).
    pub sr: f64,
    /// Flux of the driven segregation (`kappa` for the cubic).
    pub flux: FluxKind,
    pub kappa: f64,
    /// Exact number of small spheres instead of `phi` (which is then not used; 1: a single small
    /// intruder among large ones, the Φ = 0⁺ experiment); the large spheres fill the box.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub n_small: Option<usize>,
    /// Exact number of large spheres instead of `phi` (1: the Φ = 100⁻ experiment).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub n_large: Option<usize>,
}

impl Default for DemoParams {
    fn default() -> Self {
        Self {
            cycles: 24,
            seed: 7,
            phi: 0.5,
            cnr: 10.0,
            rms_step: 0.15,
            mixed: false,
            fraction: None,
            sr: 0.0,
            flux: FluxKind::Quadratic,
            kappa: 0.0,
            n_small: None,
            n_large: None,
        }
    }
}

impl DemoParams {
    pub fn validate(&self) -> Result<(), Invalid> {
        if self.cycles < 2 {
            return Err(Invalid::new("cycles", format!("must be ≥ 2 (got {})", self.cycles)));
        }
        settings::fraction("phi", self.phi, true, false)?;
        settings::positive("cnr", self.cnr)?;
        settings::positive("rms_step", self.rms_step)?;
        settings::non_negative("sr", self.sr)?;
        if let Some(f) = self.fraction {
            settings::fraction("fraction", f, true, false)?;
        }
        if self.flux == FluxKind::Cubic {
            settings::fraction("kappa", self.kappa, false, false)?;
        }
        if self.n_small.is_some() && self.n_large.is_some() {
            return Err(Invalid::new(
                "n_small",
                "give n_small or n_large (the other species fills the box), not both",
            ));
        }
        for (key, n) in [("n_small", self.n_small), ("n_large", self.n_large)] {
            if n == Some(0) {
                return Err(Invalid::new(
                    key,
                    "a count must be ≥ 1 (for one species only, set phi to 0 or 1)",
                ));
            }
        }
        Ok(())
    }

    /// The scene of cycle 0: the packing in `box_mm` with these diameters, rendered at `voxel`.
    pub fn scene(&self, box_mm: BoxMm, diameters: [f64; 2], voxel: VoxelSize) -> SceneSettings {
        let mut packing = PackSettings::new(box_mm, diameters[0], diameters[1], self.phi);
        packing.mixed = self.mixed;
        if self.n_small.is_some() || self.n_large.is_some() {
            packing.phi = None;
            packing.n_small = self.n_small;
            packing.n_large = self.n_large;
        }
        if let Some(f) = self.fraction {
            packing.fraction = f;
        }
        SceneSettings { seed: self.seed, voxel, packing, effects: Effects::realistic().with_cnr(self.cnr) }
    }

    /// The motion between cycles: the same A = LZ tan θ_max and normalisation as the fit assumes, so
    /// the fit can try to recover S_r.
    pub fn series(&self, fit: &FitParams, diameters: [f64; 2]) -> SeriesSettings {
        let mut series = SeriesSettings::for_diameter(self.cycles, diameters[0]);
        series.flux = self.flux;
        series.kappa = self.kappa;
        series.normalisation = fit.normalisation;
        series.sr = self.sr;
        series.theta_max_deg = fit.theta_max;
        series.rms_step = self.rms_step;
        series
    }
}
