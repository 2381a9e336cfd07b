use indicatif::ProgressBar;
use rims::io::stack::read_volume;
use rims::io::tables::read_positions;
use rims::locate::{LocateSettings, Locator};
use std::path::Path;
use std::time::Instant;
fn main() {
    let dir = std::env::args().nth(1).unwrap();
    let rounds: usize = std::env::args().nth(2).map(|s| s.parse().unwrap()).unwrap_or(1);
    let t = Instant::now();
    let vol = read_volume(&Path::new(&dir).join("stack.tif"), None).unwrap();
    eprintln!("read {:.3}", t.elapsed().as_secs_f64());
    let t = Instant::now();
    let arg = |n: usize, d: f64| std::env::args().nth(n).map(|s| s.parse().unwrap()).unwrap_or(d);
    let settings = LocateSettings { residual_rounds: rounds, max_chi2: arg(3, 0.45), margin: arg(4, 0.35), iterations: arg(5, 12.0) as usize, ..Default::default() };
    let loc = Locator::new(vol.grid(), settings).unwrap();
    eprintln!("locator {:.3}", t.elapsed().as_secs_f64());
    let t = Instant::now();
    let r = loc.locate(vol, &ProgressBar::hidden()).unwrap();
    eprintln!("locate {:.3} {:?}", t.elapsed().as_secs_f64(), r.report);
    let truth = read_positions(&Path::new(&dir).join("truth.csv")).unwrap();
    let found = rims::Positions::new(r.particles.clone());
    rims::io::tables::write_positions(&Path::new(&dir).join("dbg.csv"), &found).unwrap();
    // Misses: print truth spheres with no located centre within 2 mm, with their distance to the walls.
    let ext = loc.grid().extent();
    for t in &truth.rows {
        let best = found.rows.iter().map(|p| ((p.x-t.x).powi(2)+(p.y-t.y).powi(2)+(p.z-t.z).powi(2)).sqrt()).fold(f64::INFINITY, f64::min);
        if best > 2.0 {
            let wall = [t.x, ext[0]-t.x, t.y, ext[1]-t.y, t.z, ext[2]-t.z].iter().fold(f64::INFINITY, |a, &b| a.min(b)) - t.diameter/2.0;
            eprintln!("miss {} at {:.2},{:.2},{:.2} wall gap {:.2}", t.species, t.x, t.y, t.z, wall);
        }
    }
}
#[allow(dead_code)]
fn unused() {}
