//! Per-link calibration of the linker's expected wrong links on series with known identities (the
//! README's Linking section). For each DIR holding `truth.csv` and `detections.csv` (as written by
//! `RIMS_E2E_DIR=… cargo test --release --test series -- --ignored --exact
//! learned_linking_end_to_end`, or `RIMS_LINK_SERIES_DIR` of `learned_sweep`): links the
//! detections at defaults and prints the wrong links against the expected, by bins of the
//! estimated probability (per directory and summed), the wrong links whose true partner lay beyond
//! the search radius, the learned model, and for the small spheres their true RMS step per axis and
//! the mean count of next-cycle
//! spheres within half a diameter of each sphere's last position (true positions) against the same
//! count with the true steps resampled independently.
//!
//!   cargo run --release --example link_calibration -- DIR...
use indicatif::ProgressBar;
use rims::io::tables::read_positions;
use rims::link::{LinkParams, link};
use rims::score::links::{ScoreParams, score_links};
use rims::{Positions, Species};
use std::collections::HashMap;

/// Each detection's true particle: the nearest true sphere of its species within 0.5 mm.
fn truth_ids(det: &Positions, truth: &Positions) -> Vec<Option<u64>> {
    det.rows
        .iter()
        .map(|p| {
            truth
                .frame(p.frame)
                .iter()
                .filter(|t| t.species == p.species)
                .map(|t| ((t.x - p.x).powi(2) + (t.y - p.y).powi(2) + (t.z - p.z).powi(2), t.particle))
                .filter(|(d, _)| *d < 0.25)
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .and_then(|x| x.1)
        })
        .collect()
}

/// Mean count, per small sphere and pair of consecutive frames, of small spheres of the next frame
/// within half their median diameter of its position; the share of it that is its own; and the
/// count with each sphere moved by a true step drawn at random (fixed seed) instead of its own.
fn near_counts(truth: &Positions) -> (f64, f64, f64, [f64; 3]) {
    use rand::{RngExt, SeedableRng};
    let small: Vec<&rims::Particle> = truth.rows.iter().filter(|p| p.species == Species::Small).collect();
    let mut d: Vec<f64> = small.iter().map(|p| p.diameter).collect();
    d.sort_by(f64::total_cmp);
    let r2 = (0.5 * d.get(d.len() / 2).copied().unwrap_or(0.0)).powi(2);
    let at: HashMap<(u32, u64), [f64; 3]> =
        small.iter().filter_map(|p| Some(((p.frame, p.particle?), p.xyz()))).collect();
    let frames: std::collections::BTreeSet<u32> = small.iter().map(|p| p.frame).collect();
    let mut steps = Vec::new();
    for p in &small {
        if let Some(q) = p.particle.and_then(|id| at.get(&(p.frame + 1, id))) {
            steps.push(std::array::from_fn::<f64, 3, _>(|c| q[c] - p.xyz()[c]));
        }
    }
    let near = |x: [f64; 3], b: &[[f64; 3]]| {
        b.iter().filter(|y| (0..3).map(|c| (y[c] - x[c]).powi(2)).sum::<f64>() < r2).count()
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let (mut real, mut own, mut indep, mut n) = (0usize, 0usize, 0usize, 0usize);
    for &f in &frames {
        let a: Vec<&&rims::Particle> = small.iter().filter(|p| p.frame == f).collect();
        let b: Vec<[f64; 3]> = small.iter().filter(|p| p.frame == f + 1).map(|p| p.xyz()).collect();
        if b.is_empty() || steps.is_empty() {
            continue;
        }
        let moved: Vec<[f64; 3]> = a
            .iter()
            .map(|p| {
                let s = steps[rng.random_range(0..steps.len())];
                std::array::from_fn(|c| p.xyz()[c] + s[c])
            })
            .collect();
        for p in &a {
            real += near(p.xyz(), &b);
            own += p.particle.and_then(|id| at.get(&(f + 1, id))).is_some_and(|q| near(p.xyz(), &[*q]) == 1)
                as usize;
            indep += near(p.xyz(), &moved);
            n += 1;
        }
    }
    let n = n.max(1) as f64;
    let rms = std::array::from_fn(|c| {
        (steps.iter().map(|s| s[c] * s[c]).sum::<f64>() / steps.len().max(1) as f64).sqrt()
    });
    (real as f64 / n, own as f64 / n, indep as f64 / n, rms)
}

fn main() {
    let bins = [0.0, 0.01, 0.05, 0.2, 0.5, 1.01];
    let mut total = vec![(0usize, 0usize, 0.0f64); bins.len() - 1];
    for dir in std::env::args().skip(1) {
        let d = std::path::Path::new(&dir);
        let truth = read_positions(&d.join("truth.csv")).unwrap();
        let det = read_positions(&d.join("detections.csv")).unwrap();
        let ids = truth_ids(&det, &truth);
        let l = link(&det, &LinkParams::default().validate().unwrap(), &ProgressBar::hidden()).unwrap();
        let rows = &l.tracks.rows;
        // Each row's previous row on its track.
        let mut last: HashMap<u64, usize> = HashMap::new();
        let mut prev = vec![usize::MAX; rows.len()];
        for (k, p) in rows.iter().enumerate() {
            let id = p.particle.unwrap();
            if let Some(&q) = last.get(&id) {
                prev[k] = q;
            }
            last.insert(id, k);
        }
        let mut at: HashMap<(u32, u64), usize> = HashMap::new();
        for (k, id) in ids.iter().enumerate() {
            if let Some(id) = id {
                at.insert((rows[k].frame, *id), k);
            }
        }
        let learned = l.stats.learned.clone().unwrap();
        let (mut links, mut wrong, mut beyond) = (0usize, 0usize, 0usize);
        let mut bin = vec![(0usize, 0usize, 0.0f64); bins.len() - 1];
        for k in 0..rows.len() {
            let p = &rows[k];
            if p.frame == 0 || prev[k] == usize::MAX {
                continue;
            }
            let sp = p.species.index();
            // The detection of the same true sphere in the previous frame.
            let tp = ids[k].and_then(|id| at.get(&(p.frame - 1, id)).copied());
            links += 1;
            let ok = tp == Some(prev[k]);
            let pw = l.link_wrong[k].max(0.0);
            let b = bins.iter().rposition(|&x| pw >= x).unwrap().min(bin.len() - 1);
            bin[b].0 += 1;
            bin[b].1 += !ok as usize;
            bin[b].2 += pw;
            if !ok {
                wrong += 1;
                if let (Some(t), Some(m)) = (tp, learned.species[sp]) {
                    let w = m.weights();
                    let (a, c) = (rows[t].xyz(), p.xyz());
                    let q: f64 = (0..3).map(|i| w[i] * (a[i] - c[i]).powi(2)).sum::<f64>().sqrt();
                    beyond += (q > l.stats.radius[sp]) as usize;
                }
            }
        }
        let sc =
            score_links(&l.tracks, &truth, &ScoreParams { tolerance: 0.5, gate: None }.validate().unwrap())
                .unwrap();
        println!(
            "{dir}: {links} links, {wrong} wrong ({} false links scored, {:.5} correct), expected {:.1}; true partner \
             beyond the radius for {beyond}; radius {:.3}, {:.3} mm",
            sc.false_links, sc.correct_fraction, l.stats.expected_wrong, l.stats.radius[0], l.stats.radius[1]
        );
        for (sp, m) in learned.species.iter().enumerate() {
            if let Some(m) = m {
                println!(
                    "  {}: widths {:.3?} (rms {:.3?}), heavy tail {}, mixture {:.3?}; scale {:.3}, simulated wrong {:.4}, \
                     factor {:?}, uncaught share {:?}, packing relaxed {}",
                    Species::BOTH[sp],
                    m.sigma,
                    m.rms,
                    m.heavy_tail,
                    m.mixture,
                    m.step_scale,
                    m.sim_wrong_share,
                    m.wrong_factor,
                    m.uncaught_share,
                    learned.hard_spheres
                );
            }
        }
        let (real, own, indep, rms) = near_counts(&truth);
        println!(
            "  small spheres: true steps RMS {rms:.3?} mm; within d/2 of their last position, next cycle: {real:.3} \
             (own {own:.3}); true steps resampled independently: {indep:.3}"
        );
        print_bins(&bins, &bin);
        for (t, x) in total.iter_mut().zip(&bin) {
            t.0 += x.0;
            t.1 += x.1;
            t.2 += x.2;
        }
    }
    println!("all:");
    print_bins(&bins, &total);
}

/// One line per probability bin: its links, how many are wrong, and how many were expected.
fn print_bins(bins: &[f64], rows: &[(usize, usize, f64)]) {
    for (b, x) in rows.iter().enumerate() {
        println!(
            "  p in [{:.2}, {:.2}): {} links, {} wrong, {:.1} expected",
            bins[b],
            bins[b + 1],
            x.0,
            x.1,
            x.2
        );
    }
}
