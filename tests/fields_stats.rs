//! Volume-fraction fields and statistics against constructed truth: exact sphere volumes, a
//! uniform lattice, mass balance with spheres crossing every wall, kernel renormalisation, a
//! displacement law Δz = −a(1 − φ), a random walk with drift for σ(τ), an exponential approach of
//! the centres of mass, and the command line.

use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, Normal};
use rims::fields::{
    Kernel, ProfileSettings, frame_profile, local_phi, normalised_height, profiles, slab_volume,
    volume_in_box,
};
use rims::io::tables::{read_profiles, write_positions};
use rims::stats::{StatsParams, StatsSettings, compute, fit_exponential, neighbour_rmsd};
use rims::{BoxMm, Particle, Positions, Species};
use std::f64::consts::PI;
use std::path::PathBuf;
use std::process::Command;

fn sphere(frame: u32, xyz: [f64; 3], d: f64, s: Species) -> Particle {
    Particle::new(frame, xyz, d, s)
}

fn tracked(mut p: Particle, id: u64) -> Particle {
    p.particle = Some(id);
    p
}

fn ball(r: f64) -> f64 {
    4.0 / 3.0 * PI * r.powi(3)
}

/// Volume of the part of a sphere of radius r above a plane at distance `below` under its centre.
fn above_plane(r: f64, below: f64) -> f64 {
    let h = r + below.clamp(-r, r);
    PI * h * h * (3.0 * r - h) / 3.0
}

fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * b.abs().max(1e-300)
}

#[test]
fn single_sphere_slabs_sum_to_its_volume() {
    let r = 2.0;
    let mut total = 0.0;
    let mut a = -1.0;
    while a < 12.0 {
        total += slab_volume(5.3, r, a, a + 0.7);
        a += 0.7;
    }
    assert!(close(total, ball(r), 1e-12), "{total}");
    // Through a profile: Σ ν · bin volume.
    let b = BoxMm::new(10.0, 10.0, 12.0).unwrap();
    for bin in [0.5, 0.7, 3.0, 12.0] {
        let s = ProfileSettings::new(b, bin, Kernel::Slab).unwrap();
        let prof = frame_profile(0, &[sphere(0, [5.0, 5.0, 5.3], 2.0 * r, Species::Small)], &s);
        assert!(close(prof.solid_volume(Species::Small, b), ball(r), 1e-12), "bin {bin}");
        assert_eq!(prof.solid_volume(Species::Large, b), 0.0);
    }
}

#[test]
fn spheres_crossing_walls_count_only_their_part_inside() {
    let b = BoxMm::new(10.0, 8.0, 12.0).unwrap();
    let d = 4.0;
    let v = |xyz| volume_in_box(&sphere(0, xyz, d, Species::Large), b);
    assert!(close(v([0.0, 4.0, 6.0]), ball(2.0) / 2.0, 1e-9));
    assert!(close(v([10.0, 4.0, 6.0]), ball(2.0) / 2.0, 1e-9));
    assert!(close(v([0.0, 0.0, 6.0]), ball(2.0) / 4.0, 1e-9));
    assert!(close(v([10.0, 8.0, 6.0]), ball(2.0) / 4.0, 1e-9));
    // Floor cut plus a side wall through the centre: half of the part above the floor.
    assert!(close(v([0.0, 4.0, 1.0]), above_plane(2.0, 1.0) / 2.0, 1e-9));
    assert!(close(v([5.0, 4.0, 11.0]), ball(2.0) - above_plane(2.0, -1.0), 1e-12));
    assert_eq!(v([-3.0, 4.0, 6.0]), 0.0);
}

#[test]
fn uniform_lattice_gives_its_packing_fraction() {
    // Simple cubic lattice, spacing a, one sphere per cell: ν = π d³ / (6 a³) in any bin of height a.
    let (a, d) = (4.0, 3.6);
    let b = BoxMm::new(40.0, 32.0, 48.0).unwrap();
    let mut rows = Vec::new();
    for i in 0..10 {
        for j in 0..8 {
            for k in 0..12 {
                let xyz = [(i as f64 + 0.5) * a, (j as f64 + 0.5) * a, (k as f64 + 0.5) * a];
                rows.push(sphere(0, xyz, d, if k < 6 { Species::Large } else { Species::Small }));
            }
        }
    }
    let nu = PI * d.powi(3) / (6.0 * a.powi(3));
    let s = ProfileSettings::new(b, a, Kernel::Slab).unwrap();
    let prof = frame_profile(0, &rows, &s);
    assert_eq!(prof.n_bins(), 12);
    for k in 0..12 {
        let total = prof.nu[0][k] + prof.nu[1][k];
        assert!(close(total, nu, 1e-12), "bin {k}: {total} vs {nu}");
        assert_eq!(prof.phi(k), Some(if k < 6 { 0.0 } else { 1.0 }));
    }
    // Finer bins: averages over one lattice period still give ν.
    let fine = frame_profile(0, &rows, &ProfileSettings::new(b, 0.5, Kernel::Slab).unwrap());
    for period in 0..12 {
        let mean: f64 =
            (0..8).map(|k| fine.nu[0][period * 8 + k] + fine.nu[1][period * 8 + k]).sum::<f64>() / 8.0;
        assert!(close(mean, nu, 1e-12));
    }
    // Local φ at each particle follows its layer (interpolation between centres blends only at the
    // interface layer).
    let phis = local_phi(&rows, &prof);
    for (p, phi) in rows.iter().zip(&phis) {
        if p.z < 20.0 {
            assert_eq!(*phi, Some(0.0));
        }
        if p.z > 28.0 {
            assert_eq!(*phi, Some(1.0));
        }
    }
    assert_eq!(normalised_height(24.0, 48.0), 0.5);
}

#[test]
fn mass_balance_with_spheres_on_every_wall() {
    let b = BoxMm::new(51.0, 37.0, 87.0).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let mut rows = Vec::new();
    let mut truth = 0.0;
    for _ in 0..400 {
        let (d, s) = if rng.random::<f64>() < 0.5 { (4.0, Species::Small) } else { (8.0, Species::Large) };
        let r = d / 2.0;
        let x = rng.random_range(r..51.0 - r);
        let y = rng.random_range(r..37.0 - r);
        let z = rng.random_range(-r..87.0 + r);
        truth += if z < r { above_plane(r, z) } else { ball(r) - above_plane(r, z - 87.0) };
        rows.push(sphere(0, [x, y, z], d, s));
    }
    // Centres on side walls and edges: exactly a half or a quarter inside (times any floor cut).
    for (x, y, frac) in
        [(0.0, 10.0, 0.5), (51.0, 20.0, 0.5), (30.0, 0.0, 0.5), (0.0, 37.0, 0.25), (51.0, 0.0, 0.25)]
    {
        for z in [1.0, 40.0, 86.0] {
            let r = 4.0;
            let vz = if z < r { above_plane(r, z) } else { ball(r) - above_plane(r, z - 87.0) };
            truth += frac * vz;
            rows.push(sphere(0, [x, y, z], 8.0, Species::Large));
        }
    }
    let slab_total = |k: Kernel, bin: f64| {
        let s = ProfileSettings::new(b, bin, k).unwrap();
        let p = frame_profile(0, &rows, &s);
        p.solid_volume(Species::Small, b) + p.solid_volume(Species::Large, b)
    };
    for bin in [1.0, 2.5, 4.0, 7.3] {
        let v = slab_total(Kernel::Slab, bin);
        assert!(close(v, truth, 1e-3), "slab bin {bin}: {v} vs {truth}");
        assert!(close(v, truth, 1e-7), "slab bin {bin}: {v} vs {truth} (quadrature accuracy)");
    }
    for k in [Kernel::Gaussian { width: 2.0 }, Kernel::Lucy { width: 3.0 }] {
        let v = slab_total(k, 2.0);
        assert!(close(v, truth, 1e-7), "{k:?}: {v} vs {truth}");
    }
}

#[test]
fn kernels_are_renormalised_at_floor_and_top() {
    let b = BoxMm::new(20.0, 20.0, 30.0).unwrap();
    let near_floor = [sphere(0, [10.0, 10.0, 2.0], 4.0, Species::Small)];
    for k in [Kernel::Gaussian { width: 4.0 }, Kernel::Lucy { width: 4.0 }] {
        let p = frame_profile(0, &near_floor, &ProfileSettings::new(b, 1.0, k).unwrap());
        assert!(close(p.solid_volume(Species::Small, b), ball(2.0), 1e-12), "{k:?}");
        // Smooth and peaked at the floor side, nothing beyond the cut-off 3w above the centre.
        assert!(p.nu[0][0] > p.nu[0][10]);
        assert_eq!(p.nu[0][29], 0.0);
        assert!(p.nu[0].iter().all(|v| *v >= 0.0 && v.is_finite()));
    }
    // Centre beyond the top by more than the cut-off, cap inside: its mass stays in the top bin.
    let over = [sphere(0, [10.0, 10.0, 31.0], 4.0, Species::Small)];
    let p = frame_profile(0, &over, &ProfileSettings::new(b, 1.0, Kernel::Gaussian { width: 0.2 }).unwrap());
    assert!(close(p.solid_volume(Species::Small, b), above_plane(2.0, -1.0), 1e-12));
    assert!(p.nu[0][29] > 0.0 && p.nu[0][28] == 0.0);
    // A narrow Gaussian reproduces the slab profile away from the sphere's edges in total.
    let mid = [sphere(0, [10.0, 10.0, 15.0], 4.0, Species::Large)];
    let g = frame_profile(0, &mid, &ProfileSettings::new(b, 30.0, Kernel::Gaussian { width: 0.5 }).unwrap());
    assert!(close(g.nu[1][0] * 20.0 * 20.0 * 30.0, ball(2.0), 1e-12));
}

#[test]
fn settings_are_checked_once_with_clear_errors() {
    let b = BoxMm::new(10.0, 10.0, 20.0).unwrap();
    let msg = ProfileSettings::new(b, 0.0, Kernel::Slab).unwrap_err().to_string();
    assert!(msg.contains("bin height 0") && msg.contains("> 0"), "{msg}");
    let msg = ProfileSettings::new(b, 25.0, Kernel::Slab).unwrap_err().to_string();
    assert!(msg.contains("bin height 25") && msg.contains("box height 20"), "{msg}");
    let msg = ProfileSettings::new(b, 1.0, Kernel::Gaussian { width: 20.0 }).unwrap_err().to_string();
    assert!(msg.contains("kernel width 20") && msg.contains("below the box height"), "{msg}");
    assert!(ProfileSettings::new(b, 1.0, Kernel::Lucy { width: -1.0 }).is_err());
    assert!(ProfileSettings::new(b, f64::NAN, Kernel::Slab).is_err());
    let msg = ProfileSettings::new(b, 1e-9, Kernel::Slab).unwrap_err().to_string();
    assert!(msg.contains("more than 1000000 bins"), "{msg}");
    // Bad diameters in the data are named, not a NaN in the output.
    let t = Positions::new(vec![sphere(3, [1.0, 1.0, 1.0], -2.0, Species::Small)]);
    let s = ProfileSettings::new(b, 1.0, Kernel::Slab).unwrap();
    let msg = profiles(&t, &s, &indicatif::ProgressBar::hidden()).unwrap_err().to_string();
    assert!(msg.contains("frame 3") && msg.contains("diameter -2"), "{msg}");
    let opts = StatsParams { tolerance: 1.5, ..StatsParams::default() };
    let msg = StatsSettings::new(s, opts).unwrap_err().to_string();
    assert!(msg.contains("tolerance"), "{msg}");
}

#[test]
fn empty_bins_have_no_phi() {
    let b = BoxMm::new(10.0, 10.0, 20.0).unwrap();
    let t = Positions::new(vec![sphere(0, [5.0, 5.0, 2.0], 4.0, Species::Small)]);
    let s = ProfileSettings::new(b, 4.0, Kernel::Slab).unwrap();
    let p = profiles(&t, &s, &indicatif::ProgressBar::hidden()).unwrap();
    assert_eq!(p.rows.len(), 5);
    assert_eq!(p.rows[0].phi, Some(1.0));
    assert!(p.rows[1..].iter().all(|r| r.phi.is_none() && r.nu_small == Some(0.0)));
}

/// A bed whose small fraction grows with height; every sphere then moves by the displacement law
/// of the theory for one cycle: small Δz = −a(1 − φ), large Δz = +aφ.
fn law_tracks(a: f64) -> (Positions, BoxMm) {
    let b = BoxMm::new(40.0, 40.0, 60.0).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut start = Vec::new();
    for i in 0..10 {
        for j in 0..10 {
            for k in 0..15 {
                let z = (k as f64 + 0.5) * 4.0;
                let small = rng.random::<f64>() < z / 60.0;
                let (d, s) = if small { (3.0, Species::Small) } else { (3.8, Species::Large) };
                let xyz = [(i as f64 + 0.5) * 4.0, (j as f64 + 0.5) * 4.0, z + rng.random_range(-0.1..0.1)];
                start.push(tracked(sphere(0, xyz, d, s), (i * 150 + j * 15 + k) as u64));
            }
        }
    }
    let settings = ProfileSettings::new(b, 4.0, Kernel::Slab).unwrap();
    let prof = frame_profile(0, &start, &settings);
    let phis = local_phi(&start, &prof);
    let mut rows = start.clone();
    for (p, phi) in start.iter().zip(phis) {
        let phi = phi.expect("every sphere sits in solids");
        let dz = match p.species {
            Species::Small => -a * (1.0 - phi),
            Species::Large => a * phi,
        };
        let mut q = *p;
        q.frame = 1;
        q.z += dz;
        rows.push(q);
    }
    (Positions::new(rows), b)
}

#[test]
fn conditional_displacements_recover_the_law() {
    let a = 0.3;
    let (tracks, b) = law_tracks(a);
    let settings = StatsSettings::new(
        ProfileSettings::new(b, 4.0, Kernel::Slab).unwrap(),
        StatsParams { phi_bins: 6, ..StatsParams::default() },
    )
    .unwrap();
    let r = compute(&tracks, &settings, &indicatif::ProgressBar::hidden()).unwrap();
    assert_eq!(r.displacements.len(), 1500);
    let small: Vec<_> = r.mean_dz.iter().filter(|m| m.species == Species::Small).collect();
    let large: Vec<_> = r.mean_dz.iter().filter(|m| m.species == Species::Large).collect();
    assert_eq!(small.len(), 6);
    assert_eq!(large.len(), 6);
    // Equal-count bins.
    let n_small = r.displacements.iter().filter(|d| d.species == Species::Small).count();
    assert!(small.iter().all(|m| m.n == n_small / 6 || m.n == n_small / 6 + 1));
    for m in &small {
        assert!((m.dz_mean + a * (1.0 - m.phi_mean)).abs() < 1e-9, "{m:?}");
        assert!(m.phi_lo <= m.phi_mean && m.phi_mean <= m.phi_hi);
    }
    for m in &large {
        assert!((m.dz_mean - a * m.phi_mean).abs() < 1e-9, "{m:?}");
    }
    // Small spheres sink, and faster where φ is low.
    assert!(small[0].dz_mean < small[5].dz_mean && small[5].dz_mean <= 0.0);
    // P(Δz | φ) is a density within each φ bin.
    for m in &small {
        let mass: f64 = r
            .dz_given_phi
            .iter()
            .filter(|h| h.species == Species::Small && h.phi_lo == m.phi_lo && h.phi_hi == m.phi_hi)
            .map(|h| h.density * (h.dz_hi - h.dz_lo))
            .sum();
        assert!((mass - 1.0).abs() < 1e-9, "{mass}");
    }
    // Only two frames: σ(τ) has one lag; the fit is refused with a warning, the rest is there.
    assert!(r.warnings.iter().any(|w| w.contains("sigma(tau)")), "{:?}", r.warnings);
    assert!(r.rmsd_fit.is_empty());
    assert_eq!(r.rmsd.len(), 2);
    assert!(!r.com.is_empty() && !r.neighbours.is_empty());
}

#[test]
fn rmsd_fit_recovers_diffusion_and_drift() {
    // Δr per cycle = drift (w, 0, 0) + isotropic Gaussian noise with ⟨|noise|²⟩ = D₀:
    // ⟨Δr²⟩(τ) = D₀τ + w²τ².
    let (d0, w) = (0.5, 0.3);
    let noise = Normal::new(0.0, (d0 / 3.0f64).sqrt()).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let b = BoxMm::new(100.0, 100.0, 100.0).unwrap();
    let mut rows = Vec::new();
    for id in 0..1500u64 {
        let mut p =
            [rng.random_range(10.0..60.0), rng.random_range(10.0..90.0), rng.random_range(10.0..90.0)];
        let species = if id % 2 == 0 { Species::Small } else { Species::Large };
        for f in 0..25u32 {
            rows.push(tracked(sphere(f, p, 2.0, species), id));
            p = [
                p[0] + w + noise.sample(&mut rng),
                p[1] + noise.sample(&mut rng),
                p[2] + noise.sample(&mut rng),
            ];
        }
    }
    let tracks = Positions::new(rows);
    let settings = StatsSettings::new(
        ProfileSettings::new(b, 5.0, Kernel::Slab).unwrap(),
        StatsParams { tau_max: Some(10), bootstrap: 100, ..StatsParams::default() },
    )
    .unwrap();
    let r = compute(&tracks, &settings, &indicatif::ProgressBar::hidden()).unwrap();
    assert_eq!(r.rmsd_fit.len(), 2);
    for f in &r.rmsd_fit {
        assert!((f.d0 - d0).abs() < 0.05, "{f:?}");
        let fw = f.w.expect("w² > 0");
        assert!((fw - w).abs() < 0.01, "{f:?}");
        assert!(f.d0_lo < f.d0 && f.d0 < f.d0_hi && f.d0_hi - f.d0_lo < 0.2, "{f:?}");
        assert!(f.w2_lo <= w * w + 0.01 && w * w - 0.01 <= f.w2_hi, "{f:?}");
    }
    let at = |tau| r.rmsd.iter().find(|x| x.species == Species::Small && x.tau == tau).unwrap();
    let expect = |tau: f64| (d0 * tau + w * w * tau * tau).sqrt();
    assert!(close(at(1).sigma, expect(1.0), 0.03), "{:?}", at(1));
    assert!(close(at(10).sigma, expect(10.0), 0.03), "{:?}", at(10));
    assert!(at(10).sigma_lo < at(10).sigma && at(10).sigma < at(10).sigma_hi);
    assert!(!r.warnings.iter().any(|w| w.contains("sigma")), "{:?}", r.warnings);
}

#[test]
fn segregation_time_and_exponential_fit() {
    // One small and one large sphere whose heights approach their final values exponentially.
    let tau = 5.0;
    let b = BoxMm::new(20.0, 20.0, 80.0).unwrap();
    let mut rows = Vec::new();
    for f in 0..40u32 {
        let e = (-(f as f64) / tau).exp();
        rows.push(tracked(sphere(f, [5.0, 5.0, 30.0 + 20.0 * e], 4.0, Species::Small), 0));
        rows.push(tracked(sphere(f, [15.0, 15.0, 50.0 - 20.0 * e], 8.0, Species::Large), 1));
    }
    let settings = StatsSettings::new(
        ProfileSettings::new(b, 4.0, Kernel::Slab).unwrap(),
        StatsParams { tolerance: 0.1, final_window: 1, ..StatsParams::default() },
    )
    .unwrap();
    let r = compute(&Positions::new(rows), &settings, &indicatif::ProgressBar::hidden()).unwrap();
    assert_eq!(r.com.len(), 80);
    // Within 10 % of the total change once e^{−t/τ} ≤ 0.1 (relative to the change to frame 39): t ≥ 11.5.
    assert_eq!(r.segregation.t_s, Some(12));
    assert_eq!(r.segregation.fits.len(), 2);
    for f in &r.segregation.fits {
        assert!((f.tau - tau).abs() < 1e-4, "{f:?}");
        let z_inf = if f.species == Species::Small { 30.0 } else { 50.0 };
        assert!((f.z_inf - z_inf).abs() < 1e-6, "{f:?}");
        assert!(f.rms < 1e-6);
    }
    // A steady linear climb never levels off: no τ inside the search range, so no fit.
    let t: Vec<f64> = (0..10).map(f64::from).collect();
    let z: Vec<f64> = t.iter().map(|t| 3.0 + 2.0 * t).collect();
    assert_eq!(fit_exponential(&t, &z), None);
}

#[test]
fn neighbour_rmsd_sees_the_odd_one_out() {
    let (tracks, _) = law_tracks(0.0);
    let mut rows = tracks.rows.clone();
    // Frame 1 = frame 0 shifted by 0.1 mm in x, except particle 0 which jumps 1 mm up.
    for p in rows.iter_mut().filter(|p| p.frame == 1) {
        p.x += 0.1;
        if p.particle == Some(0) {
            p.x -= 0.1;
            p.z += 1.0;
        }
    }
    let b = BoxMm::new(40.0, 40.0, 60.0).unwrap();
    let settings = StatsSettings::new(
        ProfileSettings::new(b, 4.0, Kernel::Slab).unwrap(),
        StatsParams { neighbour_radius: Some(4.5), ..StatsParams::default() },
    )
    .unwrap();
    let r = compute(&Positions::new(rows), &settings, &indicatif::ProgressBar::hidden()).unwrap();
    let odd = r.neighbours.iter().find(|n| n.particle == 0).unwrap();
    assert!((odd.varsigma - 1.0).abs() < 1e-9);
    // Particle 0 sits in a lattice corner: 3 neighbours at spacing 4 mm, all moving 0.1 mm.
    assert_eq!(odd.n_neighbours, 3);
    assert!((odd.varsigma_neighbours.unwrap() - 0.1).abs() < 1e-9);
    let next = r.neighbours.iter().find(|n| n.particle == 1).unwrap();
    let expect = ((0.01 * (next.n_neighbours - 1) as f64 + 1.0) / next.n_neighbours as f64).sqrt();
    assert!((next.varsigma_neighbours.unwrap() - expect).abs() < 1e-9);
    let far = r.neighbours.iter().find(|n| n.particle == 777).unwrap();
    assert!((far.varsigma - 0.1).abs() < 1e-9 && (far.varsigma_neighbours.unwrap() - 0.1).abs() < 1e-9);
    assert_eq!(far.n_neighbours, 6);
    assert!(neighbour_rmsd(&[], 1.0).is_empty());
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rims-fields-stats-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn cli_profile_and_stats() {
    let dir = scratch("cli");
    let (tracks, _) = law_tracks(0.3);
    let input = dir.join("tracks.csv");
    write_positions(&input, &tracks).unwrap();
    let out = dir.join("profiles.csv");
    let run = Command::new(env!("CARGO_BIN_EXE_rims"))
        .args(["profile", input.to_str().unwrap(), "--box", "40,40,60", "--bin", "4", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let p = read_profiles(&out).unwrap();
    assert_eq!(p.rows.len(), 2 * 15);
    let stats_dir = dir.join("stats");
    let run = Command::new(env!("CARGO_BIN_EXE_rims"))
        .args(["stats", input.to_str().unwrap(), "--box", "40,40,60", "--bootstrap", "20", "--out"])
        .arg(&stats_dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    assert!(stderr.contains("mm") && stderr.contains("warning: sigma(tau)"), "{stderr}");
    for f in
        ["com.csv", "displacements.csv", "mean_dz_phi.csv", "rmsd.csv", "neighbour_rmsd.csv", "profiles.csv"]
    {
        assert!(stats_dir.join(f).exists(), "{f}");
    }
    let disp = std::fs::read_to_string(stats_dir.join("displacements.csv")).unwrap();
    assert_eq!(disp.lines().count(), 1501);
    assert!(!disp.contains("NaN"));
    let run = Command::new(env!("CARGO_BIN_EXE_rims"))
        .args(["profile", input.to_str().unwrap(), "--box", "40,40,60", "--bin", "0", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success() && stderr.contains("--bin: must be > 0 (got 0)"), "{stderr}");
    // A bin that does not divide the box: the nearest equal bins, and a line saying so.
    let run = Command::new(env!("CARGO_BIN_EXE_rims"))
        .args(["profile", input.to_str().unwrap(), "--box", "40,40,60", "--bin", "7", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success() && stderr.contains("9 equal bins of 6.6667 mm"), "{stderr}");
    assert_eq!(read_profiles(&out).unwrap().rows.len(), 2 * 9);
    std::fs::remove_dir_all(&dir).unwrap();
}
