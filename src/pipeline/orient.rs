//! Volume orientation: the stack's axes mirrored into CONVENTIONS.md and cropped to the box interior.

use super::*;
use crate::geometry::VoxelSize;
use ndarray::Array3;
use std::ops::Range;

/// Where a cycle's volume lies in its stack: the axes the pipeline file mirrors, and the box
/// interior kept. A cycle located in parts reads each run of its slices through it.
#[derive(Debug, Clone, PartialEq)]
pub struct Crop {
    /// Mirrored axes, in array order (y, z, x).
    flip: [bool; 3],
    /// The stack's slices, rows and columns.
    dim: [usize; 3],
    /// What is kept along each array axis, counted after mirroring.
    keep: [Range<usize>; 3],
}

impl Crop {
    /// The crop of a stack of `dim` (slices, rows, columns) voxels of `voxel` for pipeline `p`.
    pub fn new(dim: [usize; 3], voxel: VoxelSize, p: &Pipeline) -> Result<Self, String> {
        let mut flip = [false; 3];
        for axis in &p.flip {
            flip[match axis {
                Axis::Y => 0,
                Axis::Z => 1,
                Axis::X => 2,
            }] = true;
        }
        let [ny, nz, nx] = dim;
        let [x0, y0, z0] = p.origin;
        let [lx, ly, lz] = p.box_mm.xyz();
        let span = |o: f64, l: f64, d: f64, n: usize, axis: &str| -> Result<(usize, usize), String> {
            let a = (o / d).round() as usize;
            let b = ((o + l) / d).round() as usize;
            if b > n || b <= a {
                return Err(format!(
                    "geometry.origin + geometry.box along {axis} ({o} + {l} mm) exceeds the stack ({:.3} mm = {n} voxels of {d} mm)",
                    n as f64 * d
                ));
            }
            Ok((a, b))
        };
        let (i0, i1) = span(x0, lx, voxel.dx(), nx, "x")?;
        let (j0, j1) = span(y0, ly, voxel.dy(), ny, "y")?;
        let (h0, h1) = span(z0, lz, voxel.dz(), nz, "z")?;
        // Heights count from the bottom row; rows from the top.
        Ok(Self { flip, dim, keep: [j0..j1, nz - h1..nz - h0, i0..i1] })
    }

    /// Slices of the cropped volume.
    pub fn slices(&self) -> usize {
        self.keep[0].len()
    }

    /// Rows and columns of the cropped volume.
    pub fn page(&self) -> [usize; 2] {
        [self.keep[1].len(), self.keep[2].len()]
    }

    /// The stack's pages that hold slices `r` of the cropped volume, in page order.
    pub fn pages(&self, r: &Range<usize>) -> Range<usize> {
        let (a, b) = (self.keep[0].start + r.start, self.keep[0].start + r.end);
        if self.flip[0] { self.dim[0] - b..self.dim[0] - a } else { a..b }
    }

    /// Slices `r` of the cropped volume from `data`, the stack's pages `self.pages(r)` as read.
    pub fn apply(&self, mut data: Array3<f32>) -> Array3<f32> {
        for (ax, &f) in self.flip.iter().enumerate() {
            if f {
                data.invert_axis(ndarray::Axis(ax));
            }
        }
        let (_, nz, nx) = data.dim();
        if !self.flip.iter().any(|&f| f) && self.keep[1] == (0..nz) && self.keep[2] == (0..nx) {
            return data;
        }
        data.slice(ndarray::s![.., self.keep[1].clone(), self.keep[2].clone()])
            .as_standard_layout()
            .into_owned()
    }
}

/// Mirror the axes the pipeline file names and crop to the box interior.
pub fn orient_and_crop(volume: Volume, p: &Pipeline) -> Result<Volume, String> {
    let voxel = volume.voxel;
    let (ny, nz, nx) = volume.data.dim();
    let crop = Crop::new([ny, nz, nx], voxel, p)?;
    let pages = crop.pages(&(0..crop.slices()));
    // A copy, so the slices cropped away are freed.
    let data =
        if pages == (0..ny) { volume.data } else { volume.data.slice(ndarray::s![pages, .., ..]).to_owned() };
    Ok(Volume::new(crop.apply(data), voxel))
}
