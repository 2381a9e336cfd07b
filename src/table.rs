//! The plain tables that flow between stages: positions (and tracks) and volume-fraction profiles.
//!
//! Rows are kept sorted by `frame`, so one cycle is a contiguous slice (`Positions::frames`).
//! Reading and writing them as CSV lives in `io::tables` (a profile row's fields are its columns).

use crate::io::csvfmt::{fixed6, opt_fixed6};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Which of the two sphere sizes a particle is. `Default` (small) only so that table rows can
/// derive it: an empty table's header comes from a default row (`io::csvfmt::write_table`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Species {
    #[default]
    Small,
    Large,
}

impl Species {
    pub const BOTH: [Species; 2] = [Species::Small, Species::Large];
    pub fn as_str(&self) -> &'static str {
        match self {
            Species::Small => "small",
            Species::Large => "large",
        }
    }
    /// Index 0 for small, 1 for large (to index `[small, large]` arrays).
    pub fn index(&self) -> usize {
        match self {
            Species::Small => 0,
            Species::Large => 1,
        }
    }
}

impl fmt::Display for Species {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Species {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "small" | "s" => Ok(Species::Small),
            "large" | "l" => Ok(Species::Large),
            other => Err(format!("species must be `small` or `large`, got {other:?}")),
        }
    }
}

/// One located (or true) sphere in one cycle. Positions in mm (CONVENTIONS.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Particle {
    pub frame: u32,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    /// Diameter in mm.
    pub diameter: f64,
    pub species: Species,
    /// Track id (tracks and series truth); `None` in a plain positions table.
    pub particle: Option<u64>,
    /// Fit quality: normalised residual of the particle's own Voronoi cell (locate only).
    pub residual: Option<f64>,
    /// Estimated 1σ position uncertainty in mm (locate only).
    pub uncertainty: Option<f64>,
}

impl Particle {
    pub fn new(frame: u32, xyz: [f64; 3], diameter: f64, species: Species) -> Self {
        Self {
            frame,
            x: xyz[0],
            y: xyz[1],
            z: xyz[2],
            diameter,
            species,
            particle: None,
            residual: None,
            uncertainty: None,
        }
    }
    pub fn xyz(&self) -> [f64; 3] {
        [self.x, self.y, self.z]
    }
    pub fn radius(&self) -> f64 {
        0.5 * self.diameter
    }
}

/// A positions (or tracks) table: rows sorted by frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Positions {
    pub rows: Vec<Particle>,
}

impl Positions {
    /// Build a table, sorting rows by frame (stable, so order within a frame is kept).
    pub fn new(mut rows: Vec<Particle>) -> Self {
        rows.sort_by_key(|p| p.frame);
        Self { rows }
    }
    pub fn len(&self) -> usize {
        self.rows.len()
    }
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }
    /// True when every row carries a track id.
    pub fn has_tracks(&self) -> bool {
        !self.rows.is_empty() && self.rows.iter().all(|p| p.particle.is_some())
    }
    /// Each cycle's rows as a contiguous slice, in frame order.
    pub fn frames(&self) -> impl Iterator<Item = (u32, &[Particle])> {
        self.rows.chunk_by(|a, b| a.frame == b.frame).map(|chunk| (chunk[0].frame, chunk))
    }
    /// The rows of one frame (empty if absent).
    pub fn frame(&self, frame: u32) -> &[Particle] {
        let lo = self.rows.partition_point(|p| p.frame < frame);
        let hi = self.rows.partition_point(|p| p.frame <= frame);
        &self.rows[lo..hi]
    }
    /// Number of distinct frames.
    pub fn n_frames(&self) -> usize {
        self.frames().count()
    }
}

/// One row of a volume-fraction profile: one height bin in one cycle. Its fields, in order, are
/// the columns of a profiles table (`io::tables::write_profiles`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ProfileRow {
    pub frame: u32,
    /// Bin-centre height (mm, or the unit of H for `rims solve`).
    #[serde(serialize_with = "fixed6")]
    pub z: f64,
    /// Small-particle share of the solids, ν_s/(ν_s + ν_l); `None` where there are no solids.
    #[serde(serialize_with = "opt_fixed6")]
    pub phi: Option<f64>,
    /// Volume fraction of small spheres in the bin (`None` when not known, e.g. from the solver).
    #[serde(serialize_with = "opt_fixed6")]
    pub nu_small: Option<f64>,
    /// Volume fraction of large spheres in the bin.
    #[serde(serialize_with = "opt_fixed6")]
    pub nu_large: Option<f64>,
}

/// A profiles table in long form, sorted by frame then height.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Profiles {
    pub rows: Vec<ProfileRow>,
}

impl Profiles {
    pub fn new(mut rows: Vec<ProfileRow>) -> Self {
        rows.sort_by(|a, b| a.frame.cmp(&b.frame).then(a.z.total_cmp(&b.z)));
        Self { rows }
    }
    pub fn frames(&self) -> impl Iterator<Item = (u32, &[ProfileRow])> {
        self.rows.chunk_by(|a, b| a.frame == b.frame).map(|chunk| (chunk[0].frame, chunk))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_are_contiguous_slices() {
        let p = |f| Particle::new(f, [0.0; 3], 4.0, Species::Small);
        let t = Positions::new(vec![p(2), p(0), p(2), p(1), p(0)]);
        let frames: Vec<(u32, usize)> = t.frames().map(|(f, r)| (f, r.len())).collect();
        assert_eq!(frames, vec![(0, 2), (1, 1), (2, 2)]);
        assert_eq!(t.frame(2).len(), 2);
        assert_eq!(t.frame(5).len(), 0);
        assert_eq!(t.n_frames(), 3);
    }
}
