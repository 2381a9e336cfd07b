//! Volume orientation: the stack's axes mirrored into CONVENTIONS.md and cropped to the box interior.

use super::*;

/// Mirror the axes the pipeline file names and crop to the box interior.
pub fn orient_and_crop(volume: Volume, p: &Pipeline) -> Result<Volume, String> {
    let voxel = volume.voxel;
    let mut data = volume.data;
    for axis in &p.flip {
        let ax = match axis {
            Axis::Y => 0,
            Axis::Z => 1,
            Axis::X => 2,
        };
        data.invert_axis(ndarray::Axis(ax));
    }
    let (ny, nz, nx) = data.dim();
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
    let (k0, k1) = (nz - h1, nz - h0);
    let whole = (i0, i1, j0, j1, k0, k1) == (0, nx, 0, ny, 0, nz);
    let data = if whole && p.flip.is_empty() {
        data
    } else {
        data.slice(ndarray::s![j0..j1, k0..k1, i0..i1]).as_standard_layout().into_owned()
    };
    Ok(Volume::new(data, voxel))
}
