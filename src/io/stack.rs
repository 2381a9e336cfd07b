//! Stacks on disk: multi-page TIFF (one page per slice, 8- or 16-bit greyscale) and folders of
//! single-slice images.
//!
//! rims records the voxel size in each page's ImageDescription as `rims voxel_mm=DX,DY,DZ`, so a
//! stack written by `rims render` carries its own geometry.

use crate::geometry::VoxelSize;
use crate::io::atomic::write_atomic;
use crate::volume::Volume;
use std::io;
use std::path::{Path, PathBuf};
use tiff::encoder::{TiffEncoder, colortype};
use tiff::tags::Tag;

/// Grey levels per voxel on disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum BitDepth {
    #[serde(rename = "8")]
    Eight,
    #[serde(rename = "16")]
    Sixteen,
}

impl BitDepth {
    /// Largest grey level.
    pub fn max_value(&self) -> f32 {
        match self {
            BitDepth::Eight => 255.0,
            BitDepth::Sixteen => 65535.0,
        }
    }
    pub fn bits(&self) -> u8 {
        match self {
            BitDepth::Eight => 8,
            BitDepth::Sixteen => 16,
        }
    }
}

/// Errors reading or writing stacks: each names the file at fault.
#[derive(Debug, thiserror::Error)]
pub enum StackError {
    #[error("{}: cannot write stack: {source}", path.display())]
    Write { path: PathBuf, source: io::Error },
}

/// The ImageDescription text that records a voxel size.
pub fn voxel_description(voxel: VoxelSize) -> String {
    format!("rims voxel_mm={},{},{}", voxel.dx(), voxel.dy(), voxel.dz())
}

/// Parse a voxel size from an ImageDescription written by [`voxel_description`].
pub fn parse_voxel_description(text: &str) -> Option<VoxelSize> {
    let rest = text.split("voxel_mm=").nth(1)?;
    let token = rest.split_whitespace().next()?;
    token.parse().ok()
}

/// Write `volume` as a multi-page TIFF, one page per slice (y), rows along z (row 0 at the top),
/// columns along x. Values are rounded and clamped to the range of `depth`. Atomic.
pub fn write_tiff(path: &Path, volume: &Volume, depth: BitDepth) -> Result<(), StackError> {
    let (ny, nz, nx) = volume.data.dim();
    let description = voxel_description(volume.voxel);
    let max = depth.max_value();
    let to_io = |e: tiff::TiffError| io::Error::other(e.to_string());
    write_atomic(path, |w| {
        let mut enc = TiffEncoder::new(w).map_err(to_io)?;
        let mut page8 = vec![0u8; nx * nz];
        let mut page16 = vec![0u16; nx * nz];
        for j in 0..ny {
            let slice = volume.data.index_axis(ndarray::Axis(0), j);
            match depth {
                BitDepth::Eight => {
                    for (dst, &v) in page8.iter_mut().zip(slice.iter()) {
                        *dst = v.round().clamp(0.0, max) as u8;
                    }
                    let mut img = enc.new_image::<colortype::Gray8>(nx as u32, nz as u32).map_err(to_io)?;
                    img.encoder().write_tag(Tag::ImageDescription, description.as_str()).map_err(to_io)?;
                    img.write_data(&page8).map_err(to_io)?;
                }
                BitDepth::Sixteen => {
                    for (dst, &v) in page16.iter_mut().zip(slice.iter()) {
                        *dst = v.round().clamp(0.0, max) as u16;
                    }
                    let mut img = enc.new_image::<colortype::Gray16>(nx as u32, nz as u32).map_err(to_io)?;
                    img.encoder().write_tag(Tag::ImageDescription, description.as_str()).map_err(to_io)?;
                    img.write_data(&page16).map_err(to_io)?;
                }
            }
        }
        Ok(())
    })
    .map_err(|source| StackError::Write { path: path.to_path_buf(), source })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn voxel_description_round_trips() {
        let v = VoxelSize::new(0.2, 0.4, 0.25).unwrap();
        assert_eq!(parse_voxel_description(&voxel_description(v)), Some(v));
        assert_eq!(parse_voxel_description("ImageJ=1.52"), None);
    }
}
