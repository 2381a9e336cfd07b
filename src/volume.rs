//! `Volume`: one scan as a 3D array of intensities with its voxel size.

use crate::geometry::{Grid, VoxelSize};
use ndarray::Array3;

/// A scan: intensities indexed `(slice j, row k, column i)` (see `geometry`) and the voxel size.
#[derive(Debug, Clone, PartialEq)]
pub struct Volume {
    pub data: Array3<f32>,
    pub voxel: VoxelSize,
}

impl Volume {
    pub fn new(data: Array3<f32>, voxel: VoxelSize) -> Self {
        Self { data, voxel }
    }

    /// A volume of zeros filling `grid`.
    pub fn zeros(grid: Grid) -> Self {
        Self::new(Array3::zeros(grid.shape()), grid.voxel)
    }

    /// The grid (voxel size and counts) of this volume.
    pub fn grid(&self) -> Grid {
        let (ny, nz, nx) = self.data.dim();
        Grid::new(self.voxel, nx, ny, nz)
    }

    /// Number of voxels.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
}
