//! `rims inspect`: read a stack and describe it (size, bit depth, voxel size, grey levels). Doubles as
//! the raw-read baseline of the benchmarks.

use super::Global;
use anyhow::Result;
use rims::io::stack::read_stack_with;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct InspectArgs {
    /// Stacks (multi-page TIFF files or folders of slices).
    #[arg(required = true)]
    stacks: Vec<PathBuf>,
    #[command(flatten)]
    read: super::ReadArgs,
}

pub fn run(args: InspectArgs, g: &Global) -> Result<()> {
    let opts = args.read.options()?;
    for path in &args.stacks {
        let start = Instant::now();
        let s = read_stack_with(path, &opts)?;
        let secs = start.elapsed().as_secs_f64();
        let (ny, nz, nx) = s.data.dim();
        let (mut lo, mut hi, mut sum) = (f32::INFINITY, f32::NEG_INFINITY, 0.0f64);
        for &v in s.data.iter() {
            lo = lo.min(v);
            hi = hi.max(v);
            sum += v as f64;
        }
        let voxel = match (s.voxel, s.voxel_from) {
            (Some(v), Some(from)) if from != "rims" => format!("{v} (from the {from} metadata)"),
            (Some(v), _) => v.to_string(),
            (None, _) => "not recorded".into(),
        };
        let channel = s.channel.map(|(c, n)| format!(", channel {c} of {n}")).unwrap_or_default();
        let mvox = (nx * ny * nz) as f64 / 1e6;
        if !g.quiet {
            super::to_stdout(&format!(
                "{}: {nx} × {ny} × {nz} voxels (x × y × z, {mvox:.1} M), {}-bit{channel}, voxel {voxel}, grey {lo}–{hi} (mean {:.1}), read in {secs:.3} s ({:.0} M voxels/s)",
                path.display(),
                s.depth.bits(),
                sum / (nx * ny * nz).max(1) as f64,
                mvox / secs.max(1e-9)
            ));
        }
    }
    Ok(())
}
