//! The continuum drive's stochastic step (`synth::series`, `Drive::Continuum`) on point particles
//! with no packing and no relaxation, against the continuum that drives it: separates what the
//! drift-and-diffusion step does from what the spheres' packing and relaxation do. One ignored
//! test, a measurement (asserts nothing): `cargo test --release --test sde_points -- --ignored
//! --nocapture`, ~10 s. `START3D=1` starts from the ζ heights of a real packing (the 40 mm box of
//! `tests/theory_e2e.rs`, seed `SEED`, side `L`) replicated `K` times, with the generator's own
//! continuum start; otherwise `N` points per species, layered (`VRATIO`: a large point's volume in
//! small ones, `RANDOM=1`: uniform random instead of even). `SR`, `RATIO` (S_r/D_r), `CELLS`,
//! `COUNTS=1` for counting-noise weights.
use indicatif::ProgressBar;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use rims::synth::series::ContinuumDrive;
use rims::table::{ProfileRow, Profiles, Species};
use rims::theory::fit::{FitParams, ModelChoice, NoiseModel, fit_profiles};
use rims::theory::flux::Flux;
use rims::theory::solve::{Initial, SolveParams, Stepper};

fn env(n: &str, d: f64) -> f64 {
    std::env::var(n).ok().and_then(|v| v.parse().ok()).unwrap_or(d)
}

#[test]
#[ignore]
fn point_particles_under_the_continuum_drive() {
    let h = 40.0;
    let a = h * 30f64.to_radians().tan();
    let sr = env("SR", 0.05);
    let dr = sr / env("RATIO", 10.0);
    let d = dr * a * a;
    let n = env("N", 100000.0) as usize;
    let cycles = 61u32;
    let flux = Flux::quadratic();
    let start3d = env("START3D", 0.0) > 0.0;
    let k_copies = env("K", 1.0) as usize;
    let l = env("L", 40.0);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(env("SEED", 1.0) as u64);
    // (species, ζ, volume weight) of every point, and the continuum's start.
    let (points, initial): (Vec<(Species, f64, f64)>, Vec<f64>) = if start3d {
        use rims::geometry::{BoxMm, VoxelSize};
        use rims::synth::series::{SeriesSettings, make_series};
        use rims::synth::{Effects, PackSettings, SceneSettings};
        let sc = SceneSettings {
            seed: env("SEED", 1.0) as u64,
            voxel: VoxelSize::isotropic(0.25).unwrap(),
            packing: PackSettings {
                fraction: 0.45,
                ..PackSettings::new(BoxMm::new(l, l, h).unwrap(), 2.0, 4.0, 0.5)
            },
            effects: Effects::default(),
        };
        let series = SeriesSettings {
            sr,
            theta_max_deg: 30.0,
            rms_step: (6.0 * d).sqrt(),
            ..SeriesSettings::for_diameter(2, 2.0)
        };
        let exp = make_series(&sc, &series, &ProgressBar::hidden()).unwrap();
        let one: Vec<_> =
            exp.cycles[0].iter().map(|s| (s.species, exp.continuum_height(s), s.radius.powi(3))).collect();
        (one.iter().cycle().take(one.len() * k_copies).copied().collect(), exp.continuum.unwrap()[0].clone())
    } else {
        let cells = env("CELLS", 80.0) as usize;
        let nl = (n as f64 / env("VRATIO", 1.0)).round() as usize;
        let wl = n as f64 / nl as f64;
        let random = env("RANDOM", 0.0) > 0.0;
        let mut pts = Vec::new();
        for (sp, count, w, lo) in [(Species::Large, nl, wl, 0.0), (Species::Small, n, 1.0, 20.0)] {
            for i in 0..count {
                let u = if random { rng.random::<f64>() } else { (i as f64 + 0.5) / count as f64 };
                pts.push((sp, lo + 20.0 * u, w));
            }
        }
        let init =
            (0..cells).map(|i| if (i as f64 + 0.5) * h / cells as f64 > 20.0 { 1.0 } else { 0.0 }).collect();
        (pts, init)
    };
    let cells = initial.len();
    let mut p = SolveParams::new(flux, sr, dr, h / a, 0.5, cycles);
    p.cells = cells;
    p.initial = Initial::Profile(initial);
    p.max_dt = Some(0.05);
    let st = p.validate().unwrap();
    let mut stepper = Stepper::new(&st);
    let dt = stepper.dt();
    let substeps = (1.0 / dt).round() as usize;
    let cell_h = h / cells as f64;
    let sigma = (2.0 * d * dt).sqrt();
    let mut zs: Vec<(Species, f64)> = points.iter().map(|&(s, z, _)| (s, z)).collect();
    let ws: Vec<f64> = points.iter().map(|p| p.2).collect();
    let small_volume: f64 = points.iter().filter(|p| p.0 == Species::Small).map(|p| p.2).sum();
    let (bin, nb) = (1.0, 40usize);
    // ν in units where the bulk's solid fraction is about 0.45 (only ratios and relative weights matter).
    let vol = if start3d {
        l * l * k_copies as f64 * bin * 3.0 / (4.0 * std::f64::consts::PI)
    } else {
        small_volume / 20.0 / 0.45
    };
    let (mut rows, mut crows) = (Vec::new(), Vec::new());
    for c in 0..cycles {
        if c > 0 {
            let mut snaps = vec![stepper.phi().to_vec()];
            for _ in 0..substeps {
                stepper.step();
                snaps.push(stepper.phi().to_vec());
            }
            // The generator's own drive step, on points instead of packed spheres.
            let drive = ContinuumDrive { flux: &flux, sr, amplitude: a, h, cell_h, dt };
            for (sp, z) in zs.iter_mut() {
                for k in 0..substeps {
                    let xi: f64 = StandardNormal.sample(&mut rng);
                    *z = drive.step(&snaps[k], &snaps[k + 1], *sp, *z, sigma * xi);
                }
            }
        }
        if c % 4 == 0 {
            let mut cnt = [vec![0.0; nb], vec![0.0; nb]];
            for ((sp, z), w) in zs.iter().zip(&ws) {
                cnt[sp.index()][((z / bin) as usize).min(nb - 1)] += w;
            }
            let phi = stepper.phi();
            let per = cells / nb;
            for b in 0..nb {
                let t = cnt[0][b] + cnt[1][b];
                let z = (b as f64 + 0.5) * bin;
                rows.push(ProfileRow {
                    frame: c,
                    z,
                    phi: Some(if t > 0.0 { cnt[0][b] / t } else { 0.5 }),
                    nu_small: Some(cnt[0][b] / vol),
                    nu_large: Some(cnt[1][b] / vol),
                });
                let cp = phi[b * per..(b + 1) * per].iter().sum::<f64>() / per as f64;
                crows.push(ProfileRow { frame: c, z, phi: Some(cp), nu_small: None, nu_large: None });
            }
        }
    }
    for (name, t) in [("continuum", Profiles::new(crows)), ("points", Profiles::new(rows))] {
        let mut fp = FitParams::new(ModelChoice::Quadratic).for_diameters([2.0, 4.0]);
        fp.noise = if env("COUNTS", 0.0) > 0.0 { NoiseModel::Counts } else { NoiseModel::Constant };
        fp.wall_margin = Some(6.0);
        fp.theta_max = 30.0;
        fp.fill_height = Some(h);
        let r = fit_profiles(&t, &fp.validate().unwrap(), &ProgressBar::hidden()).unwrap();
        let q = &r.fits[0];
        eprintln!(
            "fit {name}: S_r {:+.3} % ± {:.3} %, D_r {:+.2} % ± {:.2} %",
            100.0 * (q.sr.value / sr - 1.0),
            100.0 * q.sr.sigma / sr,
            100.0 * (q.dr.value / dr - 1.0),
            100.0 * q.dr.sigma / dr
        );
    }
}
