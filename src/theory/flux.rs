//! Segregation flux functions F(φ) (SCIENCE.md §4): the symmetric quadratic φ(1−φ) and the asymmetric
//! cubic A_κ φ(1−φ)(1−κφ) of Gajjar & Gray (2014), with the normalisation A_κ chosen explicitly, and
//! the per-cycle displacements of each size that follow from them.

use std::fmt;
use std::str::FromStr;

/// How the cubic's constant A_κ is fixed. Both readings of "the same amplitude as the symmetric flux"
/// are kept; [`Normalisation::Amplitude`] is the default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum Normalisation {
    /// max F = 1/4, the quadratic's maximum: A_κ = 27κ² / (4[2s³ − 2κ³ + 3κ² + 3κ − 2]),
    /// s = √(κ² − κ + 1) (A_0 = 1, A_½ = 3√3/4, A_κ → 27/16 as κ → 1).
    #[default]
    #[serde(rename = "amplitude")]
    Amplitude,
    /// ∫₀¹ F dφ = 1/6, the quadratic's integral: A_κ = 2/(2 − κ).
    #[serde(rename = "integral")]
    EqualIntegral,
}

impl Normalisation {
    pub fn as_str(&self) -> &'static str {
        match self {
            Normalisation::Amplitude => "amplitude",
            Normalisation::EqualIntegral => "integral",
        }
    }
}

impl fmt::Display for Normalisation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(self.as_str())
    }
}

impl FromStr for Normalisation {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "amplitude" | "max" => Ok(Normalisation::Amplitude),
            "integral" | "equal-integral" => Ok(Normalisation::EqualIntegral),
            other => Err(format!("normalisation must be `amplitude` or `integral`, got {other:?}")),
        }
    }
}

/// Which family of flux function (for command lines and model choice).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FluxKind {
    #[default]
    Quadratic,
    Cubic,
}

impl FluxKind {
    pub fn as_str(&self) -> &'static str {
        match self {
            FluxKind::Quadratic => "quadratic",
            FluxKind::Cubic => "cubic",
        }
    }
}

impl fmt::Display for FluxKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for FluxKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "quadratic" | "symmetric" => Ok(FluxKind::Quadratic),
            "cubic" | "asymmetric" => Ok(FluxKind::Cubic),
            other => Err(format!("flux must be `quadratic` or `cubic`, got {other:?}")),
        }
    }
}

/// Errors building a flux function.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FluxError {
    #[error("kappa must be in [0, 1), got {0}")]
    Kappa(f64),
}

/// A flux function F(φ) on [0, 1] with F(0) = F(1) = 0 and a single maximum at φ*.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Flux {
    /// F = φ(1 − φ).
    Quadratic,
    /// F = A_κ φ(1 − φ)(1 − κφ); `a` is A_κ, fixed at construction by the chosen normalisation.
    Cubic { kappa: f64, a: f64, norm: Normalisation },
}

/// max over [0, 1] of φ(1−φ)(1−κφ) without A_κ, evaluated stably for small κ (the closed form in
/// SCIENCE.md is 0/0 at κ = 0). φ* = (1 + κ − s)/(3κ) = 1/(1 + κ + s) after rationalising.
fn cubic_peak(kappa: f64) -> (f64, f64) {
    let s = (kappa * kappa - kappa + 1.0).sqrt();
    let phi = 1.0 / (1.0 + kappa + s);
    (phi, phi * (1.0 - phi) * (1.0 - kappa * phi))
}

/// A_κ under the chosen normalisation (κ must already be in [0, 1)).
pub fn a_kappa(kappa: f64, norm: Normalisation) -> f64 {
    match norm {
        Normalisation::Amplitude => 0.25 / cubic_peak(kappa).1,
        Normalisation::EqualIntegral => 2.0 / (2.0 - kappa),
    }
}

/// The closed form of SCIENCE.md for the amplitude normalisation (valid for κ > 0; kept to test the
/// stable evaluation against).
pub fn a_kappa_closed_form(kappa: f64) -> f64 {
    let s = (kappa * kappa - kappa + 1.0).sqrt();
    let k = kappa;
    27.0 * k * k / (4.0 * (2.0 * s.powi(3) - 2.0 * k.powi(3) + 3.0 * k * k + 3.0 * k - 2.0))
}

impl Flux {
    /// The quadratic (symmetric) flux.
    pub fn quadratic() -> Self {
        Flux::Quadratic
    }

    /// The cubic (asymmetric) flux with 0 ≤ κ < 1.
    pub fn cubic(kappa: f64, norm: Normalisation) -> Result<Self, FluxError> {
        if !(kappa.is_finite() && (0.0..1.0).contains(&kappa)) {
            return Err(FluxError::Kappa(kappa));
        }
        Ok(Flux::Cubic { kappa, a: a_kappa(kappa, norm), norm })
    }

    /// Build from a kind; κ is ignored for the quadratic.
    pub fn new(kind: FluxKind, kappa: f64, norm: Normalisation) -> Result<Self, FluxError> {
        match kind {
            FluxKind::Quadratic => Ok(Flux::Quadratic),
            FluxKind::Cubic => Flux::cubic(kappa, norm),
        }
    }

    pub fn kind(&self) -> FluxKind {
        match self {
            Flux::Quadratic => FluxKind::Quadratic,
            Flux::Cubic { .. } => FluxKind::Cubic,
        }
    }

    /// κ (0 for the quadratic).
    pub fn kappa(&self) -> f64 {
        match self {
            Flux::Quadratic => 0.0,
            Flux::Cubic { kappa, .. } => *kappa,
        }
    }

    /// A_κ (1 for the quadratic).
    pub fn amplitude_constant(&self) -> f64 {
        match self {
            Flux::Quadratic => 1.0,
            Flux::Cubic { a, .. } => *a,
        }
    }

    /// F(φ).
    #[inline]
    pub fn f(&self, phi: f64) -> f64 {
        match *self {
            Flux::Quadratic => phi * (1.0 - phi),
            Flux::Cubic { kappa, a, .. } => a * phi * (1.0 - phi) * (1.0 - kappa * phi),
        }
    }

    /// dF/dφ.
    #[inline]
    pub fn df(&self, phi: f64) -> f64 {
        match *self {
            Flux::Quadratic => 1.0 - 2.0 * phi,
            Flux::Cubic { kappa, a, .. } => a * (1.0 - 2.0 * (1.0 + kappa) * phi + 3.0 * kappa * phi * phi),
        }
    }

    /// φ*, where F is largest on [0, 1].
    pub fn phi_star(&self) -> f64 {
        match *self {
            Flux::Quadratic => 0.5,
            Flux::Cubic { kappa, .. } => cubic_peak(kappa).0,
        }
    }

    /// max |dF/dφ| on [0, 1] (it sits at φ = 0: F'(0) = A_κ, |F'(1)| = A_κ(1 − κ)); sets the CFL limit.
    pub fn max_speed(&self) -> f64 {
        self.amplitude_constant()
    }

    /// Per-cycle vertical displacement of a small particle at local fraction φ, in ẑ units (negative:
    /// small go down): Δẑ_s = −S_r F/φ, continuous at φ = 0.
    pub fn dz_small(&self, sr: f64, phi: f64) -> f64 {
        -sr * match *self {
            Flux::Quadratic => 1.0 - phi,
            Flux::Cubic { kappa, a, .. } => a * (1.0 - phi) * (1.0 - kappa * phi),
        }
    }

    /// Per-cycle vertical displacement of a large particle (positive: large go up):
    /// Δẑ_l = S_r F/(1 − φ), continuous at φ = 1.
    pub fn dz_large(&self, sr: f64, phi: f64) -> f64 {
        sr * match *self {
            Flux::Quadratic => phi,
            Flux::Cubic { kappa, a, .. } => a * phi * (1.0 - kappa * phi),
        }
    }

    /// Per-cycle vertical displacement of a sphere of `species` ([`Self::dz_small`] or
    /// [`Self::dz_large`]).
    pub fn dz(&self, species: crate::table::Species, sr: f64, phi: f64) -> f64 {
        match species {
            crate::table::Species::Small => self.dz_small(sr, phi),
            crate::table::Species::Large => self.dz_large(sr, phi),
        }
    }

    /// Short label for legends and reports.
    pub fn label(&self) -> String {
        match self {
            Flux::Quadratic => "quadratic".into(),
            Flux::Cubic { kappa, .. } => format!("cubic κ = {kappa:.2}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_kappa_known_values() {
        let a = |k| a_kappa(k, Normalisation::Amplitude);
        assert!((a(0.5) - 3.0 * 3f64.sqrt() / 4.0).abs() < 1e-12);
        assert!((a(0.0) - 1.0).abs() < 1e-15);
        assert!((a(1.0 - 1e-9) - 27.0 / 16.0).abs() < 1e-6);
        for k in [0.05, 0.3, 0.5, 0.89, 0.99] {
            assert!((a(k) - a_kappa_closed_form(k)).abs() < 1e-9, "κ = {k}");
        }
        assert!((a_kappa(0.5, Normalisation::EqualIntegral) - 4.0 / 3.0).abs() < 1e-15);
    }

    #[test]
    fn max_is_a_quarter_and_sits_at_phi_star() {
        for k in [0.0, 0.2, 0.5, 0.89, 0.999] {
            let f = Flux::cubic(k, Normalisation::Amplitude).unwrap();
            let brute = (0..=100_000).map(|i| f.f(i as f64 / 1e5)).fold(0.0, f64::max);
            assert!((brute - 0.25).abs() < 1e-9, "κ = {k}: {brute}");
            assert!(f.df(f.phi_star()).abs() < 1e-12);
            assert!((f.f(f.phi_star()) - 0.25).abs() < 1e-12);
        }
    }

    #[test]
    fn equal_integral_reading() {
        let f = Flux::cubic(0.89, Normalisation::EqualIntegral).unwrap();
        let n = 100_000;
        let integral: f64 = (0..n).map(|i| f.f((i as f64 + 0.5) / n as f64)).sum::<f64>() / n as f64;
        assert!((integral - 1.0 / 6.0).abs() < 1e-9);
    }

    #[test]
    fn derivative_matches_finite_difference() {
        let f = Flux::cubic(0.7, Normalisation::Amplitude).unwrap();
        for phi in [0.0, 0.1, 0.5, 0.9, 1.0] {
            let h = 1e-6;
            let fd = (f.f(phi + h) - f.f(phi - h)) / (2.0 * h);
            assert!((fd - f.df(phi)).abs() < 1e-8);
        }
    }

    #[test]
    fn displacements_carry_no_net_volume() {
        for f in [Flux::quadratic(), Flux::cubic(0.89, Normalisation::Amplitude).unwrap()] {
            for phi in [0.05, 0.3, 0.5, 0.8, 0.95] {
                let sr = 0.03;
                let net = phi * f.dz_small(sr, phi) + (1.0 - phi) * f.dz_large(sr, phi);
                assert!(net.abs() < 1e-15);
                assert!((f.dz_small(sr, phi).abs() - sr * f.f(phi) / phi).abs() < 1e-14);
            }
        }
        // Cubic large-particle speed peaks at φ = 1/(2κ).
        let k = 0.89;
        let f = Flux::cubic(k, Normalisation::Amplitude).unwrap();
        let best = (0..=10_000)
            .map(|i| i as f64 / 1e4)
            .max_by(|a, b| f.dz_large(1.0, *a).total_cmp(&f.dz_large(1.0, *b)));
        assert!((best.unwrap() - 0.5 / k).abs() < 1e-3);
    }

    #[test]
    fn bad_kappa_is_named() {
        for k in [-0.1, 1.0, f64::NAN] {
            assert!(Flux::cubic(k, Normalisation::Amplitude).unwrap_err().to_string().contains("kappa"));
        }
    }
}
