//! `rims inspect`: read a stack and describe it (size, bit depth, voxel size, grey levels). Doubles as
//! the raw-read baseline of the benchmarks.

use super::Global;
use anyhow::Result;
use rims::io::stack::read_stack;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct InspectArgs {
    /// Stacks (multi-page TIFF files or folders of slices).
    #[arg(required = true)]
    stacks: Vec<PathBuf>,
}

pub fn run(args: InspectArgs, g: &Global) -> Result<()> {
    for path in &args.stacks {
        let start = Instant::now();
        let s = read_stack(path)?;
        let secs = start.elapsed().as_secs_f64();
        let (ny, nz, nx) = s.data.dim();
        let (mut lo, mut hi, mut sum) = (f32::INFINITY, f32::NEG_INFINITY, 0.0f64);
        for &v in s.data.iter() {
            lo = lo.min(v);
            hi = hi.max(v);
            sum += v as f64;
        }
        let voxel = s.voxel.map(|v| v.to_string()).unwrap_or_else(|| "not recorded".into());
        let mvox = (nx * ny * nz) as f64 / 1e6;
        if !g.quiet {
            super::to_stdout(&format!(
                "{}: {nx} × {ny} × {nz} voxels (x × y × z, {mvox:.1} M), {}-bit, voxel {voxel}, grey {lo}–{hi} (mean {:.1}), read in {secs:.3} s ({:.0} M voxels/s)",
                path.display(),
                s.depth.bits(),
                sum / (nx * ny * nz).max(1) as f64,
                mvox / secs.max(1e-9)
            ));
        }
    }
    Ok(())
}
