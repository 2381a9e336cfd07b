//! Render a scan with the independent reference renderer (tests/common/refrender.rs), which shares no
//! model code with the locator, for benchmarks and sweeps:
//!
//! `cargo run --release --example refscan -- OUT_DIR [key=value ...]`
//!
//! Writes OUT_DIR/stack.tif (8-bit, voxel size recorded) and OUT_DIR/truth.csv. Keys (defaults: the
//! paper-scale scan of the imaging-model issue): box=LX,LY,LZ voxel=DX,DY,DZ diameters=DS,DL phi=
//! spread= fraction= edge=ramp:W|pv:N psf=SX,SY,SZ falloff= streaks= noise= bright=0|1 seed= scene=paper|small

#[path = "../tests/common/refrender.rs"]
mod refrender;

use refrender::{EdgeFamily, RefScene};
use rims::geometry::VoxelSize;
use rims::io::stack::{BitDepth, write_tiff};
use rims::io::tables::write_positions;
use rims::table::{Particle, Positions, Species};
use rims::volume::Volume;

fn triple(v: &str) -> Result<[f64; 3], String> {
    let p: Vec<f64> = v
        .split(',')
        .map(|t| t.trim().parse::<f64>().map_err(|e| format!("{v}: {e}")))
        .collect::<Result<_, _>>()?;
    p.try_into().map_err(|_| format!("{v}: expected three numbers"))
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = std::path::PathBuf::from(args.first().ok_or("usage: refscan OUT_DIR [key=value ...]")?);
    let mut s = RefScene::paper();
    let mut bright = false;
    for kv in &args[1..] {
        let (k, v) = kv.split_once('=').ok_or_else(|| format!("{kv}: expected key=value"))?;
        let num = || v.parse::<f64>().map_err(|e| format!("{k}: {e}"));
        match k {
            "scene" => s = if v == "small" { RefScene::small() } else { RefScene::paper() },
            "box" => s.box_mm = triple(v)?,
            "voxel" => s.voxel = triple(v)?,
            "diameters" => {
                let t: Vec<f64> = v.split(',').map(|t| t.parse::<f64>()).collect::<Result<_, _>>()?;
                s.diameters = [t[0], t[1]];
            }
            "phi" => s.phi = num()?,
            "spread" => s.spread = num()?,
            "fraction" => s.fraction = num()?,
            "edge" => {
                s.edge = match v.split_once(':') {
                    Some(("ramp", w)) => EdgeFamily::Ramp { width: w.parse()? },
                    Some(("pv", n)) => EdgeFamily::PartialVolume { sub: n.parse()? },
                    _ => return Err(format!("edge={v}: expected ramp:W or pv:N").into()),
                }
            }
            "psf" => s.psf = triple(v)?,
            "falloff" => s.falloff = num()?,
            "streaks" => s.streaks = num()?,
            "noise" => s.noise = num()?,
            "seed" => s.seed = v.parse()?,
            "bright" => bright = v == "1" || v == "true",
            _ => return Err(format!("unknown key {k}").into()),
        }
    }
    if bright {
        std::mem::swap(&mut s.liquid, &mut s.particle);
    }
    let t = std::time::Instant::now();
    let (img, balls) = refrender::render(&s);
    std::fs::create_dir_all(&out)?;
    let voxel = VoxelSize::new(s.voxel[0], s.voxel[1], s.voxel[2])?;
    write_tiff(&out.join("stack.tif"), &Volume::new(img, voxel), BitDepth::Eight)?;
    let rows = balls
        .iter()
        .map(|b| Particle::new(0, b.c, b.d, if b.species == 0 { Species::Small } else { Species::Large }))
        .collect();
    write_positions(&out.join("truth.csv"), &Positions::new(rows))?;
    eprintln!("refscan: {} spheres, {:?} voxels, {:.2} s", balls.len(), s.dims(), t.elapsed().as_secs_f64());
    Ok(())
}
