//! Voxel sizes, boxes and the voxel-index ↔ millimetre conversions of CONVENTIONS.md.
//!
//! A volume is indexed `(slice j, row k, column i)`: columns run along x, rows along z with row 0 at
//! the top, slices along y (the scan direction). Voxel centres sit at
//! `x = (i + 0.5)·dx`, `y = (j + 0.5)·dy`, `z = (n_rows − k − 0.5)·dz`, so z is height above the bottom
//! of the imaged volume.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Errors in geometric parameters: each names the parameter and the value at fault.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GeometryError {
    #[error("{name} must be a finite number > 0, got {value}")]
    NotPositive { name: &'static str, value: f64 },
    #[error("{name}: expected three comma-separated numbers like 0.2,0.2,0.2, got {text:?}")]
    BadTriplet { name: &'static str, text: String },
    #[error("{name}: expected two comma-separated numbers like 4,8, got {text:?}")]
    BadPair { name: &'static str, text: String },
}

/// Volume (mm³) of a sphere of radius `r` (mm).
pub fn sphere_volume(r: f64) -> f64 {
    4.0 / 3.0 * std::f64::consts::PI * r.powi(3)
}

fn positive(name: &'static str, value: f64) -> Result<f64, GeometryError> {
    if value.is_finite() && value > 0.0 { Ok(value) } else { Err(GeometryError::NotPositive { name, value }) }
}

/// Parse `"a,b,c"` into three numbers (no validation of sign).
pub fn parse_triplet(name: &'static str, text: &str) -> Result<[f64; 3], GeometryError> {
    let bad = || GeometryError::BadTriplet { name, text: text.to_string() };
    let parts: Vec<f64> =
        text.split(',').map(|s| s.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|_| bad())?;
    match parts[..] {
        [a, b, c] => Ok([a, b, c]),
        _ => Err(bad()),
    }
}

/// Parse `"a,b"` into two numbers (no validation of sign).
pub fn parse_pair(name: &'static str, text: &str) -> Result<[f64; 2], GeometryError> {
    let bad = || GeometryError::BadPair { name, text: text.to_string() };
    let parts: Vec<f64> =
        text.split(',').map(|s| s.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|_| bad())?;
    match parts[..] {
        [a, b] => Ok([a, b]),
        _ => Err(bad()),
    }
}

/// Voxel size in mm along x (columns), y (slices) and z (rows). Always finite and > 0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "[f64; 3]", into = "[f64; 3]")]
pub struct VoxelSize {
    dx: f64,
    dy: f64,
    dz: f64,
}

impl VoxelSize {
    pub fn new(dx: f64, dy: f64, dz: f64) -> Result<Self, GeometryError> {
        Ok(Self {
            dx: positive("voxel size dx", dx)?,
            dy: positive("voxel size dy", dy)?,
            dz: positive("voxel size dz", dz)?,
        })
    }
    pub fn isotropic(d: f64) -> Result<Self, GeometryError> {
        Self::new(d, d, d)
    }
    pub fn dx(&self) -> f64 {
        self.dx
    }
    pub fn dy(&self) -> f64 {
        self.dy
    }
    pub fn dz(&self) -> f64 {
        self.dz
    }
    /// `[dx, dy, dz]` in mm.
    pub fn xyz(&self) -> [f64; 3] {
        [self.dx, self.dy, self.dz]
    }
    /// Volume of one voxel in mm³.
    pub fn voxel_volume(&self) -> f64 {
        self.dx * self.dy * self.dz
    }
}

impl TryFrom<[f64; 3]> for VoxelSize {
    type Error = GeometryError;
    fn try_from(v: [f64; 3]) -> Result<Self, GeometryError> {
        Self::new(v[0], v[1], v[2])
    }
}

impl From<VoxelSize> for [f64; 3] {
    fn from(v: VoxelSize) -> [f64; 3] {
        v.xyz()
    }
}

impl FromStr for VoxelSize {
    type Err = GeometryError;
    fn from_str(s: &str) -> Result<Self, GeometryError> {
        let [a, b, c] = parse_triplet("voxel size", s)?;
        Self::new(a, b, c)
    }
}

impl fmt::Display for VoxelSize {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} × {} × {} mm", self.dx, self.dy, self.dz)
    }
}

/// A box `0 ≤ x ≤ lx, 0 ≤ y ≤ ly, 0 ≤ z ≤ lz` in mm. Always finite and > 0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "[f64; 3]", into = "[f64; 3]")]
pub struct BoxMm {
    lx: f64,
    ly: f64,
    lz: f64,
}

impl BoxMm {
    pub fn new(lx: f64, ly: f64, lz: f64) -> Result<Self, GeometryError> {
        Ok(Self {
            lx: positive("box length LX", lx)?,
            ly: positive("box length LY", ly)?,
            lz: positive("box length LZ", lz)?,
        })
    }
    pub fn lx(&self) -> f64 {
        self.lx
    }
    pub fn ly(&self) -> f64 {
        self.ly
    }
    pub fn lz(&self) -> f64 {
        self.lz
    }
    pub fn xyz(&self) -> [f64; 3] {
        [self.lx, self.ly, self.lz]
    }
    pub fn volume(&self) -> f64 {
        self.lx * self.ly * self.lz
    }
    /// Number of voxels along (x, y, z) that fill the box, rounded to the nearest voxel.
    pub fn voxels(&self, voxel: VoxelSize) -> [usize; 3] {
        let n = |l: f64, d: f64| ((l / d).round() as usize).max(1);
        [n(self.lx, voxel.dx), n(self.ly, voxel.dy), n(self.lz, voxel.dz)]
    }
}

impl TryFrom<[f64; 3]> for BoxMm {
    type Error = GeometryError;
    fn try_from(v: [f64; 3]) -> Result<Self, GeometryError> {
        Self::new(v[0], v[1], v[2])
    }
}

impl From<BoxMm> for [f64; 3] {
    fn from(b: BoxMm) -> [f64; 3] {
        b.xyz()
    }
}

impl FromStr for BoxMm {
    type Err = GeometryError;
    fn from_str(s: &str) -> Result<Self, GeometryError> {
        let [a, b, c] = parse_triplet("box", s)?;
        Self::new(a, b, c)
    }
}

/// A voxel grid: voxel size plus the number of voxels along each axis. Owns the index ↔ mm maps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    pub voxel: VoxelSize,
    /// Columns (along x).
    pub nx: usize,
    /// Slices (along y).
    pub ny: usize,
    /// Rows (along z, row 0 at the top).
    pub nz: usize,
}

impl Grid {
    pub fn new(voxel: VoxelSize, nx: usize, ny: usize, nz: usize) -> Self {
        Self { voxel, nx, ny, nz }
    }

    /// Array shape `(slices, rows, columns)`.
    pub fn shape(&self) -> (usize, usize, usize) {
        (self.ny, self.nz, self.nx)
    }

    /// Physical extent of the grid `[LX, LY, LZ]` in mm.
    pub fn extent(&self) -> [f64; 3] {
        [self.nx as f64 * self.voxel.dx, self.ny as f64 * self.voxel.dy, self.nz as f64 * self.voxel.dz]
    }

    /// x (mm) of a (fractional) column index.
    pub fn x_of_col(&self, i: f64) -> f64 {
        (i + 0.5) * self.voxel.dx
    }
    /// y (mm) of a (fractional) slice index.
    pub fn y_of_slice(&self, j: f64) -> f64 {
        (j + 0.5) * self.voxel.dy
    }
    /// z (mm) of a (fractional) row index: row 0 is the top.
    pub fn z_of_row(&self, k: f64) -> f64 {
        (self.nz as f64 - k - 0.5) * self.voxel.dz
    }
    /// Fractional column index of x (mm).
    pub fn col_of_x(&self, x: f64) -> f64 {
        x / self.voxel.dx - 0.5
    }
    /// Fractional slice index of y (mm).
    pub fn slice_of_y(&self, y: f64) -> f64 {
        y / self.voxel.dy - 0.5
    }
    /// Fractional row index of z (mm).
    pub fn row_of_z(&self, z: f64) -> f64 {
        self.nz as f64 - 0.5 - z / self.voxel.dz
    }

    /// Physical `[x, y, z]` (mm) of a fractional index `[slice j, row k, column i]`.
    pub fn to_mm(&self, jki: [f64; 3]) -> [f64; 3] {
        [self.x_of_col(jki[2]), self.y_of_slice(jki[0]), self.z_of_row(jki[1])]
    }

    /// Fractional index `[slice j, row k, column i]` of a physical `[x, y, z]` (mm).
    pub fn to_index(&self, xyz: [f64; 3]) -> [f64; 3] {
        [self.slice_of_y(xyz[1]), self.row_of_z(xyz[2]), self.col_of_x(xyz[0])]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn voxel_centres_follow_conventions() {
        let g = Grid::new(VoxelSize::new(0.1, 0.2, 0.4).unwrap(), 10, 5, 20);
        // Column 0 centre at half a voxel; row 0 is the top row.
        assert!((g.x_of_col(0.0) - 0.05).abs() < 1e-12);
        assert!((g.y_of_slice(0.0) - 0.1).abs() < 1e-12);
        assert!((g.z_of_row(0.0) - (20.0 - 0.5) * 0.4).abs() < 1e-12);
        assert!((g.z_of_row(19.0) - 0.2).abs() < 1e-12);
        let p = [1.234, 0.567, 3.21];
        let back = g.to_mm(g.to_index(p));
        for a in 0..3 {
            assert!((back[a] - p[a]).abs() < 1e-12);
        }
        assert_eq!(g.extent(), [1.0, 1.0, 8.0]);
    }

    #[test]
    fn rejects_nonsense() {
        assert!(VoxelSize::new(-0.2, 0.2, 0.2).is_err());
        assert!(VoxelSize::new(0.2, 0.0, 0.2).is_err());
        assert!(VoxelSize::new(0.2, f64::NAN, 0.2).is_err());
        assert!("0.2,0.2".parse::<VoxelSize>().is_err());
        assert!("a,b,c".parse::<VoxelSize>().is_err());
        assert_eq!("0.2, 0.4,0.2".parse::<VoxelSize>().unwrap().dy(), 0.4);
        assert!(BoxMm::new(51.0, -37.0, 87.0).is_err());
    }
}
