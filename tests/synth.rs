//! Synthetic scenes: the packing against its specification (fraction, overlaps, Φ, walls, layering,
//! seeds, limits) and the rendered stack against the scene it was made from.

use indicatif::ProgressBar;
use rims::io::stack::BitDepth;
use rims::synth::{
    self, Effects, PackSettings, Packing, RelaxOptions, SceneSettings, Sphere, Streaks, SynthError, pack,
    relax, render, scene_grid,
};
use rims::{BoxMm, Grid, Species, Volume, VoxelSize};
use std::f64::consts::PI;

fn paper_box() -> BoxMm {
    BoxMm::new(51.0, 37.0, 87.0).unwrap()
}

fn small_box() -> BoxMm {
    BoxMm::new(20.0, 20.0, 25.0).unwrap()
}

/// Worst overlap over ALL pairs, by brute force (independent of the packing's cell lists), / d_s.
fn brute_worst_overlap(spheres: &[Sphere], d_small: f64) -> f64 {
    let mut worst = 0.0f64;
    for (i, a) in spheres.iter().enumerate() {
        for b in &spheres[i + 1..] {
            let d = (0..3).map(|k| (a.center[k] - b.center[k]).powi(2)).sum::<f64>().sqrt();
            worst = worst.max(a.radius + b.radius - d);
        }
    }
    worst / d_small
}

fn mean_z(spheres: &[Sphere], species: Species) -> f64 {
    let z: Vec<f64> = spheres.iter().filter(|s| s.species == species).map(|s| s.center[2]).collect();
    z.iter().sum::<f64>() / z.len() as f64
}

/// Everything a packing must satisfy whatever was asked: inside the walls, overlaps within tolerance
/// (checked independently), the report telling the truth about counts, fraction and Φ.
fn check_packing(p: &Packing, s: &PackSettings) {
    let b = s.box_mm;
    let (mut ns, mut nl, mut vs, mut vl) = (0, 0, 0.0, 0.0);
    for sp in &p.spheres {
        let d = 2.0 * sp.radius;
        match sp.species {
            Species::Small => {
                assert!((d - s.d_small).abs() < 1e-12);
                ns += 1;
                vs += PI / 6.0 * d.powi(3);
            }
            Species::Large => {
                assert!((d - s.d_large).abs() < 1e-12);
                nl += 1;
                vl += PI / 6.0 * d.powi(3);
            }
        }
        for (k, l) in b.xyz().into_iter().enumerate() {
            assert!(
                sp.center[k] - sp.radius >= -1e-9 && sp.center[k] + sp.radius <= l + 1e-9,
                "{sp:?} pokes out"
            );
        }
    }
    let r = &p.report;
    assert_eq!((ns, nl), (r.n_small, r.n_large));
    assert!(((vs + vl) / b.volume() - r.fraction).abs() < 1e-9);
    assert!((vs / (vs + vl) - r.phi).abs() < 1e-9);
    let worst = brute_worst_overlap(&p.spheres, s.d_small);
    assert!(worst <= s.overlap_tol, "worst overlap {worst} d_s");
    assert!((worst - r.worst_overlap).abs() < 1e-9 || (worst <= 0.0 && r.worst_overlap <= 0.0));
}

#[test]
fn paper_scale_layered_packing_is_dense_and_layered() {
    let s = PackSettings::new(paper_box(), 4.0, 8.0, 0.5);
    let p = pack(&s, 7).unwrap();
    check_packing(&p, &s);
    let r = &p.report;
    assert!(r.fraction >= 0.55, "fraction {}", r.fraction);
    assert!((r.phi - 0.5).abs() < 0.01, "Φ {}", r.phi);
    assert!((1300..1500).contains(&r.n_small) && (160..200).contains(&r.n_large), "{r:?}");
    // Interior, free of the wall layers, is denser still.
    assert!(r.interior_fraction.unwrap() > r.fraction);
    // Layered: the large spheres fill the bottom, the small the top, the interface where the volumes
    // say (LZ·(1 − Φ)); the centres of mass sit about a quarter of the height from each end.
    let (zl, zs) = (mean_z(&p.spheres, Species::Large), mean_z(&p.spheres, Species::Small));
    assert!((r.interface_z - 87.0 * (1.0 - r.phi)).abs() < 1e-9);
    assert!(zl < r.interface_z && zs > r.interface_z, "{zl} {zs}");
    assert!((zl - r.interface_z / 2.0).abs() < 4.0 && (zs - (87.0 + r.interface_z) / 2.0).abs() < 4.0);
    // Small spheres cannot pass the large ones' throats; only the channels along the box's vertical
    // edges, where large spheres leave room, may hold a stray one.
    let deep = p.spheres.iter().filter(|s| s.species == Species::Small && s.center[2] < r.interface_z - 8.0);
    assert!(deep.count() <= r.n_small / 200, "small spheres deep inside the large layer");
}

#[test]
fn paper_scale_limits_and_mixed_stay_dense() {
    type Case = (Option<f64>, Option<usize>, Option<usize>, bool);
    let cases: [Case; 5] = [
        (Some(0.0), None, None, false),
        (Some(1.0), None, None, false),
        (None, Some(1), None, false),
        (None, None, Some(1), false),
        (Some(0.5), None, None, true),
    ];
    for (phi, n_small, n_large, mixed) in cases {
        let s =
            PackSettings { phi, n_small, n_large, mixed, ..PackSettings::new(paper_box(), 4.0, 8.0, 0.0) };
        let p = pack(&s, 3).unwrap();
        check_packing(&p, &s);
        let r = &p.report;
        assert!(r.fraction >= 0.55, "{phi:?} {n_small:?} {n_large:?}: fraction {}", r.fraction);
        match (phi, n_small, n_large) {
            (Some(0.0), ..) => assert_eq!((r.n_small, r.phi), (0, 0.0)),
            (Some(1.0), ..) => assert_eq!((r.n_large, r.phi), (0, 1.0)),
            (_, Some(1), _) => assert!(r.n_small == 1 && r.n_large > 300),
            (_, _, Some(1)) => assert!(r.n_large == 1 && r.n_small > 2500),
            _ => {
                // Mixed: the centres of mass of the species at the same height (within 5 % of LZ).
                let (zl, zs) = (mean_z(&p.spheres, Species::Large), mean_z(&p.spheres, Species::Small));
                assert!((zl - zs).abs() < 0.05 * 87.0, "mixed but z_l {zl}, z_s {zs}");
            }
        }
    }
    // Layered single-sphere limits: the one small sphere is on top, the one large at the bottom.
    let one_small = pack(
        &PackSettings { phi: None, n_small: Some(1), ..PackSettings::new(small_box(), 2.0, 4.0, 0.0) },
        1,
    )
    .unwrap();
    let s = one_small.spheres.iter().find(|s| s.species == Species::Small).unwrap();
    assert!(s.center[2] > 25.0 - 4.0, "lone small sphere at z = {}", s.center[2]);
    let one_large = pack(
        &PackSettings { phi: None, n_large: Some(1), ..PackSettings::new(small_box(), 2.0, 4.0, 0.0) },
        1,
    )
    .unwrap();
    let l = one_large.spheres.iter().find(|s| s.species == Species::Large).unwrap();
    assert!(l.center[2] < 4.0, "lone large sphere at z = {}", l.center[2]);
}

#[test]
fn small_box_any_share_layered_or_mixed() {
    for mixed in [false, true] {
        for phi in [0.0, 0.3, 0.7, 1.0] {
            let s = PackSettings { mixed, ..PackSettings::new(small_box(), 2.0, 4.0, phi) };
            let p = pack(&s, 11).unwrap();
            check_packing(&p, &s);
            let r = &p.report;
            // A box only 5 large diameters wide has loose wall layers: a packing of large spheres
            // alone cannot reach 0.55 there (its interior still does).
            let floor = if phi == 0.0 { 0.52 } else { 0.55 };
            assert!(r.fraction >= floor, "Φ {phi} mixed {mixed}: fraction {}", r.fraction);
            assert!(r.interior_fraction.unwrap() >= 0.58, "{r:?}");
            assert!((r.phi - phi).abs() < 0.01, "asked Φ {phi}, got {}", r.phi);
            if (0.2..=0.8).contains(&phi) {
                let (zl, zs) = (mean_z(&p.spheres, Species::Large), mean_z(&p.spheres, Species::Small));
                if mixed {
                    assert!((zl - zs).abs() < 0.1 * 25.0, "Φ {phi}: mixed but z_l {zl}, z_s {zs}");
                } else {
                    assert!(zs - zl > 0.35 * 25.0, "Φ {phi}: layered but z_l {zl}, z_s {zs}");
                }
            }
        }
    }
}

#[test]
fn region_fraction_measures_solid_volume() {
    let b = BoxMm::new(10.0, 10.0, 10.0).unwrap();
    let one = one_sphere([5.0, 5.0, 5.0], 4.0);
    let f = synth::packing::region_fraction(&one, [0.0; 3], [10.0; 3]).unwrap();
    let ball = PI / 6.0 * 64.0;
    assert!((f - ball / 1000.0).abs() < 1e-12, "{f}");
    // Half the sphere in the lower half of the box; a cap of height 1 mm (π h²(3r − h)/3) in a slab.
    let f = synth::packing::region_fraction(&one, [0.0; 3], [10.0, 10.0, 5.0]).unwrap();
    assert!((f * 500.0 / (ball / 2.0) - 1.0).abs() < 2e-3, "{f}");
    let f = synth::packing::region_fraction(&one, [0.0, 0.0, 6.0], [10.0, 10.0, 10.0]).unwrap();
    let cap = PI * 1.0 * (3.0 * 2.0 - 1.0) / 3.0;
    assert!((f * 400.0 / cap - 1.0).abs() < 1e-2, "{f} vs {}", cap / 400.0);
    // A corner: an eighth of the sphere.
    let f = synth::packing::region_fraction(&one, [5.0; 3], [10.0; 3]).unwrap();
    assert!((f * 125.0 / (ball / 8.0) - 1.0).abs() < 2e-3, "{f}");
    assert_eq!(synth::packing::interior_fraction(&one, b, 6.0), None);
}

#[test]
fn packing_is_reproducible_from_its_seed() {
    let s = PackSettings { mixed: true, ..PackSettings::new(small_box(), 2.0, 4.0, 0.4) };
    let a = pack(&s, 5).unwrap();
    let b = pack(&s, 5).unwrap();
    let c = pack(&s, 6).unwrap();
    assert_eq!(a, b);
    assert_ne!(a.spheres, c.spheres);
}

#[test]
fn relax_repairs_a_disturbed_packing() {
    let s = PackSettings::new(small_box(), 2.0, 4.0, 0.5);
    let mut p = pack(&s, 2).unwrap();
    // Shift every sphere by a pseudo-random 0.3 d_s, some out through the walls.
    for (n, sp) in p.spheres.iter_mut().enumerate() {
        for k in 0..3 {
            sp.center[k] += 0.6 * (((n * 7 + k * 13) % 11) as f64 / 10.0 - 0.5);
        }
    }
    assert!(brute_worst_overlap(&p.spheres, 2.0) > 0.1);
    // The linker's test for a packing of hard spheres: the share of spheres overlapping another by
    // more than a tenth of their contact distance, against brute force.
    let brute_share = |sp: &[Sphere]| {
        let hit = (0..sp.len())
            .filter(|&i| {
                (0..sp.len()).any(|j| {
                    let d = (0..3).map(|k| (sp[i].center[k] - sp[j].center[k]).powi(2)).sum::<f64>().sqrt();
                    j != i && sp[i].radius + sp[j].radius - d > 0.1 * (sp[i].radius + sp[j].radius)
                })
            })
            .count();
        hit as f64 / sp.len() as f64
    };
    let disturbed = synth::overlapping_share(&p.spheres, 0.1);
    assert!(disturbed > 0.05 && (disturbed - brute_share(&p.spheres)).abs() < 1e-12, "{disturbed}");
    let stats = relax(&mut p.spheres, small_box(), &RelaxOptions::isotropic(0.01 * 2.0, 20_000));
    assert!(stats.converged, "{stats:?}");
    assert!(brute_worst_overlap(&p.spheres, 2.0) <= 0.01 + 1e-9);
    assert_eq!(synth::overlapping_share(&p.spheres, 0.1), 0.0);
    assert!(
        p.spheres.iter().all(|s| s
            .center
            .iter()
            .zip(small_box().xyz())
            .all(|(&c, l)| c >= s.radius && c <= l - s.radius))
    );
}

fn invalid(result: Result<impl std::fmt::Debug, SynthError>) -> String {
    result.expect_err("bad settings were accepted").to_string()
}

#[test]
fn bad_packing_settings_name_the_parameter() {
    let base = PackSettings::new(small_box(), 2.0, 4.0, 0.5);
    let msg = invalid(pack(&PackSettings { d_small: 5.0, ..base.clone() }, 0));
    assert!(msg.contains("d_s") && msg.contains("d_l"), "{msg}");
    let msg = invalid(pack(&PackSettings { d_small: -1.0, ..base.clone() }, 0));
    assert!(msg.contains("d_s") && msg.contains("> 0"), "{msg}");
    let msg = invalid(pack(&PackSettings { phi: Some(1.5), ..base.clone() }, 0));
    assert!(msg.contains("phi") && msg.contains("[0, 1]"), "{msg}");
    let msg = invalid(pack(&PackSettings { phi: Some(f64::NAN), ..base.clone() }, 0));
    assert!(msg.contains("phi"), "{msg}");
    let msg = invalid(pack(&PackSettings { d_large: 30.0, ..base.clone() }, 0));
    assert!(msg.contains("d_l") && msg.contains("does not fit"), "{msg}");
    let msg = invalid(pack(&PackSettings { n_small: Some(3), ..base.clone() }, 0));
    assert!(msg.contains("phi") && msg.contains("not both"), "{msg}");
    let msg = invalid(pack(&PackSettings { fraction: 0.7, ..base.clone() }, 0));
    assert!(msg.contains("fraction"), "{msg}");
    let msg =
        invalid(pack(&PackSettings { phi: None, n_small: Some(5000), n_large: Some(0), ..base.clone() }, 0));
    assert!(msg.contains("n_small") && msg.contains("0.64"), "{msg}");
    // A feasible count pair that is far too dense for the relaxation fails with the overlap error.
    let msg = invalid(pack(&PackSettings { phi: None, n_small: Some(860), n_large: Some(80), ..base }, 0));
    assert!(msg.contains("overlap"), "{msg}");
}

// ---------------------------------------------------------------------------------------------
// Rendering

const MAX16: f64 = 65535.0;

fn one_sphere(center: [f64; 3], d: f64) -> Vec<Sphere> {
    vec![Sphere { center, radius: d / 2.0, species: Species::Small }]
}

fn grid(voxel: [f64; 3], n: [usize; 3]) -> Grid {
    Grid::new(VoxelSize::new(voxel[0], voxel[1], voxel[2]).unwrap(), n[0], n[1], n[2])
}

fn draw(spheres: &[Sphere], g: &Grid, e: &Effects, seed: u64) -> Volume {
    render(spheres, g, e, seed, &ProgressBar::hidden()).unwrap()
}

/// Coverage (0 liquid, 1 glass) of a clean dark-particle render.
fn coverage_of(v: f32, e: &Effects) -> f64 {
    (e.lit_level - f64::from(v) / MAX16) / (e.lit_level - e.dark_level)
}

/// The two edges (mm) of the chord along a line of voxels through a sphere's centre, from the
/// partial volumes: from the covered voxels beside the centre outwards, the edge lies where the
/// summed coverage ends (exact for a partial-volume image of a flat edge). Also the two 50 %
/// crossings by linear interpolation between neighbours, which is not exact for a ramp one voxel
/// wide (good to ~0.1 voxel).
fn edges(values: &[f64], pos: impl Fn(usize) -> f64, centre: f64) -> ((f64, f64), (f64, f64)) {
    let d = (pos(1) - pos(0)).abs();
    let m = (0..values.len())
        .min_by(|&a, &b| (pos(a) - centre).abs().total_cmp(&(pos(b) - centre).abs()))
        .unwrap();
    let (ml, mr) = (m - 1, m + 1);
    assert!(values[ml] > 0.999 && values[m] > 0.999 && values[mr] > 0.999, "centre not covered");
    // Rows run down in z, so walk each side by index and let positions give the direction.
    let side = |range: Vec<usize>| {
        let covered: f64 = range.iter().map(|&t| values[t]).sum::<f64>() * d;
        let from = range[0];
        let outward = (pos(range[1]) - pos(from)).signum();
        pos(from) - outward * 0.5 * d + outward * covered
    };
    let a = side((mr..values.len()).collect());
    let b = side((0..=ml).rev().collect());
    let cross = |a: usize, b: usize| pos(a) + (0.5 - values[a]) / (values[b] - values[a]) * (pos(b) - pos(a));
    let first = (0..values.len() - 1).find(|&t| values[t] < 0.5 && values[t + 1] >= 0.5).unwrap();
    let last = (0..values.len() - 1).rev().find(|&t| values[t] >= 0.5 && values[t + 1] < 0.5).unwrap();
    let (c1, c2) = (cross(first, first + 1), cross(last, last + 1));
    ((a.min(b), a.max(b)), (c1.min(c2), c1.max(c2)))
}

/// On a noise-free render the sphere is dark at its centre, the liquid bright, and its edge along
/// lines through the centre in x, y and z sits at the radius to ≪ 0.1 voxel (0.02 voxel asserted),
/// for isotropic voxels and for a sheet step twice the pixel.
#[test]
fn clean_render_puts_edges_at_the_radius() {
    for voxel in [[0.2, 0.2, 0.2], [0.2, 0.4, 0.2]] {
        let g = grid(voxel, [60, (12.0 / voxel[1]) as usize, 60]);
        let e = Effects::clean();
        let r = 2.0;
        // Off-grid along the axis being tested, on voxel centres across it, so the line of voxels
        // passes through the centre.
        let on = |j: f64, d: f64| (j + 0.5) * d;
        let tests = [
            (0, [on(30.0, voxel[0]) + 0.37 * voxel[0], on(14.0, voxel[1]), on(28.0, voxel[2])]),
            (1, [on(30.0, voxel[0]), on(14.0, voxel[1]) + 0.29 * voxel[1], on(28.0, voxel[2])]),
            (2, [on(30.0, voxel[0]), on(14.0, voxel[1]), on(28.0, voxel[2]) + 0.61 * voxel[2]]),
        ];
        for (axis, c) in tests {
            let vol = draw(&one_sphere(c, 2.0 * r), &g, &e, 0);
            let [j, k, i] = g.to_index(c).map(|v| v.round() as usize);
            // Centre dark, liquid bright (exact grey levels: no noise, no blur).
            let centre = vol.data[[j, k, i]] as f64;
            assert!((centre - (e.dark_level * MAX16).round()).abs() < 0.5, "centre {centre}");
            assert!((vol.data[[0, 0, 0]] as f64 - (e.lit_level * MAX16).round()).abs() < 0.5);
            let (values, pos): (Vec<f64>, Box<dyn Fn(usize) -> f64>) = match axis {
                0 => (
                    (0..g.nx).map(|t| coverage_of(vol.data[[j, k, t]], &e)).collect(),
                    Box::new(|t| g.x_of_col(t as f64)),
                ),
                1 => (
                    (0..g.ny).map(|t| coverage_of(vol.data[[t, k, i]], &e)).collect(),
                    Box::new(|t| g.y_of_slice(t as f64)),
                ),
                _ => (
                    (0..g.nz).map(|t| coverage_of(vol.data[[j, t, i]], &e)).collect(),
                    Box::new(|t| g.z_of_row(t as f64)),
                ),
            };
            let ((lo, hi), (c_lo, c_hi)) = edges(&values, pos, c[axis]);
            let d = voxel[axis];
            for (edge, what) in [(c[axis] - lo, "low"), (hi - c[axis], "high")] {
                assert!(
                    (edge - r).abs() < 0.02 * d,
                    "voxel {voxel:?} axis {axis}: {what} edge {edge} mm from centre"
                );
            }
            // Interpolated 50 % crossings: within a tenth of a voxel.
            assert!((c[axis] - c_lo - r).abs() < 0.1 * d && (c_hi - c[axis] - r).abs() < 0.1 * d);
        }
    }
}

/// Each voxel's value is its partial volume: checked against brute-force supersampling on every
/// voxel near a sphere's surface, and the summed coverage gives the sphere's volume.
#[test]
fn clean_render_is_the_partial_volume() {
    for voxel in [[0.2, 0.2, 0.2], [0.2, 0.4, 0.25]] {
        let g = grid(voxel, [40, (8.0 / voxel[1]) as usize, (8.0 / voxel[2]) as usize]);
        let e = Effects::clean();
        let (c, r) = ([4.03, 3.91, 4.17], 1.6);
        let vol = draw(&one_sphere(c, 2.0 * r), &g, &e, 0);
        let total: f64 = vol.data.iter().map(|&v| coverage_of(v, &e)).sum::<f64>() * g.voxel.voxel_volume();
        let exact = 4.0 / 3.0 * PI * r.powi(3);
        assert!((total / exact - 1.0).abs() < 5e-4, "voxel {voxel:?}: volume {total} vs {exact}");
        let n = 12;
        let (mut worst, mut bias, mut count) = (0.0f64, 0.0, 0);
        for ((j, k, i), &v) in vol.data.indexed_iter() {
            let p = g.to_mm([j as f64, k as f64, i as f64]);
            let dist = (0..3).map(|a| (p[a] - c[a]).powi(2)).sum::<f64>().sqrt();
            if (dist - r).abs() > 0.6 {
                continue;
            }
            let mut inside = 0;
            for a in 0..n {
                for b in 0..n {
                    for q in 0..n {
                        let off = [a, b, q].map(|t| (t as f64 + 0.5) / n as f64 - 0.5);
                        let s: [f64; 3] = std::array::from_fn(|ax| p[ax] + off[ax] * voxel[ax]);
                        inside += ((0..3).map(|ax| (s[ax] - c[ax]).powi(2)).sum::<f64>() < r * r) as usize;
                    }
                }
            }
            let truth = inside as f64 / (n * n * n) as f64;
            let err = coverage_of(v, &e) - truth;
            worst = worst.max(err.abs());
            bias += err;
            count += 1;
        }
        bias /= count as f64;
        eprintln!(
            "voxel {voxel:?}: {count} surface voxels, worst error {worst:.4}, mean {bias:.2e}, volume {:.2e}",
            total / exact - 1.0
        );
        // Measured: worst 0.012 (isotropic), 0.03 (coarse anisotropic voxels, R = 4 slices); mean ~1e-5.
        let tol = if voxel == [0.2, 0.2, 0.2] { 0.02 } else { 0.04 };
        assert!(worst < tol, "voxel {voxel:?}: worst partial-volume error {worst}");
        assert!(bias.abs() < 1e-3, "voxel {voxel:?}: mean partial-volume error {bias}");
    }
}

fn effect_scene() -> (Vec<Sphere>, Grid) {
    (one_sphere([6.1, 5.9, 6.05], 4.0), grid([0.2, 0.2, 0.2], [60, 60, 60]))
}

fn f64s(v: &Volume) -> Vec<f64> {
    v.data.iter().map(|&x| f64::from(x)).collect()
}

fn mean_std(xs: impl Iterator<Item = f64>) -> (f64, f64) {
    let v: Vec<f64> = xs.collect();
    let m = v.iter().sum::<f64>() / v.len() as f64;
    (m, (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt())
}

/// Liquid voxels far from the sphere: slices 0..8, all rows and columns.
fn liquid(v: &Volume) -> impl Iterator<Item = f64> + '_ {
    v.data.slice(ndarray::s![0..8, .., ..]).into_iter().map(|&x| f64::from(x)).collect::<Vec<_>>().into_iter()
}

#[test]
fn bright_option_inverts_the_image() {
    let (s, g) = effect_scene();
    let dark = draw(&s, &g, &Effects::clean(), 0);
    let bright = draw(&s, &g, &Effects { bright: true, ..Effects::clean() }, 0);
    let e = Effects::clean();
    let sum = ((e.dark_level + e.lit_level) * MAX16).round();
    for (a, b) in dark.data.iter().zip(bright.data.iter()) {
        assert!((f64::from(*a) + f64::from(*b) - sum).abs() <= 1.0);
    }
    let [j, k, i] = g.to_index(s[0].center).map(|v| v.round() as usize);
    assert!(bright.data[[j, k, i]] > bright.data[[0, 0, 0]]);
}

/// The blur kernel has unit sum and variance σ² (voxels²), also below a voxel, where a sampled
/// Gaussian would lose most of it.
#[test]
fn blur_kernel_has_the_asked_variance() {
    for sigma in [0.1, 0.25, 0.5, 1.0, 1.5, 2.9, 3.1, 6.0] {
        let w = synth::gaussian_kernel(sigma);
        let r = (w.len() / 2) as f64;
        let sum: f64 = w.iter().map(|&v| f64::from(v)).sum();
        let var: f64 = w.iter().enumerate().map(|(t, &v)| f64::from(v) * (t as f64 - r).powi(2)).sum();
        assert!((sum - 1.0).abs() < 1e-6, "σ {sigma}: sum {sum}");
        assert!((var / (sigma * sigma) - 1.0).abs() < 2e-3, "σ {sigma}: variance {var}");
        assert!(w.windows(2).take(w.len() / 2).all(|p| p[0] <= p[1]), "σ {sigma}: not bell-shaped");
    }
}

#[test]
fn each_effect_switches_on_alone() {
    let (s, g) = effect_scene();
    let clean = Effects::clean();
    let base = draw(&s, &g, &clean, 1);
    let lit = clean.lit_level * MAX16;
    let differs = |v: &Volume| base.data.iter().zip(v.data.iter()).filter(|(a, b)| a != b).count();

    // Blurs: change the voxels near the surface only, and keep the total light (mean grey level).
    for e in [Effects { sheet_sigma: Some(0.1), ..clean }, Effects { blur_sigma: Some(0.1), ..clean }] {
        let v = draw(&s, &g, &e, 1);
        assert!(differs(&v) > 1000, "{e:?} changed nothing");
        let (m0, m1) = (mean_std(f64s(&base).into_iter()).0, mean_std(f64s(&v).into_iter()).0);
        assert!((m1 / m0 - 1.0).abs() < 1e-3, "{e:?}: mean {m0} → {m1}");
        assert_eq!(v.data[[0, 0, 0]], base.data[[0, 0, 0]]);
    }
    // The sheet blurs along y only and the optics in x and z only, each with its σ: compare with a
    // Gaussian blur of the clean image written out here (edges replicated, 4σ cut-off).
    let emission: Vec<f64> = base.data.iter().map(|&v| f64::from(v)).collect();
    let base_arr = ndarray::Array3::from_shape_vec(base.data.dim(), emission).unwrap();
    let blur_axis = |a: &ndarray::Array3<f64>, axis: usize, sigma: f64| {
        let w: Vec<f64> = synth::gaussian_kernel(sigma).into_iter().map(f64::from).collect();
        let r = (w.len() / 2) as isize;
        let n = a.dim();
        let len = [n.0, n.1, n.2][axis] as isize;
        ndarray::Array3::from_shape_fn(n, |(j, k, i)| {
            let mut idx = [j, k, i];
            let at = idx[axis] as isize;
            (-r..=r)
                .zip(&w)
                .map(|(t, wt)| {
                    idx[axis] = (at + t).clamp(0, len - 1) as usize;
                    wt * a[idx]
                })
                .sum::<f64>()
        })
    };
    let sheet = draw(&s, &g, &Effects { sheet_sigma: Some(0.3), ..clean }, 1);
    let want = blur_axis(&base_arr, 0, 0.3 / 0.2);
    let worst =
        sheet.data.iter().zip(want.iter()).map(|(&a, &b)| (f64::from(a) - b).abs()).fold(0.0, f64::max);
    assert!(worst <= 1.5, "sheet blur is not a σ = 1.5 slice blur along y: off by {worst} grey levels");
    let blur = draw(&s, &g, &Effects { blur_sigma: Some(0.3), ..clean }, 1);
    let want = blur_axis(&blur_axis(&base_arr, 1, 1.5), 2, 1.5);
    let worst =
        blur.data.iter().zip(want.iter()).map(|(&a, &b)| (f64::from(a) - b).abs()).fold(0.0, f64::max);
    assert!(worst <= 1.5, "optical blur is not a σ = 1.5 voxel blur in x, z: off by {worst} grey levels");

    // Attenuation: liquid falls as exp(−x/L) along the beam.
    let v = draw(&s, &g, &Effects { attenuation: Some(20.0), ..clean }, 1);
    let (x0, x1) = (g.x_of_col(0.0), g.x_of_col(59.0));
    let span = (clean.lit_level - clean.dark_level) * MAX16;
    let expect = |f: f64| clean.dark_level * MAX16 + span * f;
    assert!((f64::from(v.data[[0, 0, 0]]) - expect((-x0 / 20.0).exp())).abs() <= 1.0);
    assert!((f64::from(v.data[[0, 0, 59]]) - expect((-x1 / 20.0).exp())).abs() <= 1.0);
    // Fan-out: f/(f + x).
    let v = draw(&s, &g, &Effects { fan: Some(30.0), ..clean }, 1);
    assert!((f64::from(v.data[[0, 0, 59]]) - expect(30.0 / (30.0 + x1))).abs() <= 1.0);
    // Streaks: constant along each row (x), varying across rows with the asked rms.
    let v = draw(&s, &g, &Effects { streaks: Some(Streaks { amplitude: 0.05, width: 0.4 }), ..clean }, 1);
    let mut row_means = Vec::new();
    for j in 0..8usize {
        for k in 0..60usize {
            let row = v.data.slice(ndarray::s![j, k, ..]);
            assert!(row.iter().all(|&x| x == row[0]), "streak not constant along x");
            row_means.push(f64::from(row[0]));
        }
    }
    let (m, sd) = mean_std(row_means.into_iter());
    let rel = sd / (m - clean.dark_level * MAX16);
    assert!((rel - 0.05).abs() < 0.02, "streak rms {rel}");
    // Shot noise: Poisson at the lit level, σ = lit/√N.
    let v = draw(&s, &g, &Effects { photons: Some(400.0), ..clean }, 1);
    let (m, sd) = mean_std(liquid(&v));
    assert!((m - lit).abs() < 0.01 * lit && (sd / (lit / 20.0) - 1.0).abs() < 0.05, "shot: {m} ± {sd}");
    // Read noise: Gaussian σ.
    let v = draw(&s, &g, &Effects { read_noise: Some(0.02), ..clean }, 1);
    let (m, sd) = mean_std(liquid(&v));
    assert!((m - lit).abs() < 0.01 * lit && (sd / (0.02 * MAX16) - 1.0).abs() < 0.05, "read: {m} ± {sd}");
    // 8 bits: the same image at 1/257 of the 16-bit levels.
    let v = draw(&s, &g, &Effects { bits: BitDepth::Eight, ..clean }, 1);
    assert_eq!(f64::from(v.data[[0, 0, 0]]), (clean.lit_level * 255.0).round());
}

#[test]
fn default_effects_give_the_asked_contrast_to_noise() {
    let (s, g) = effect_scene();
    let e = Effects::default();
    assert!((e.cnr() - 10.0).abs() < 1e-9);
    // Measure on the noise alone (blur and illumination off) so the number is the noise's.
    let v = draw(
        &s,
        &g,
        &Effects {
            photons: e.photons,
            read_noise: e.read_noise,
            bits: BitDepth::Sixteen,
            ..Effects::clean()
        },
        4,
    );
    let (lit, sd) = mean_std(liquid(&v));
    let [jc, kc, ic] = g.to_index(s[0].center).map(|v| v.round() as usize);
    let (dark, _) = mean_std(
        v.data
            .slice(ndarray::s![jc - 3..jc + 3, kc - 3..kc + 3, ic - 3..ic + 3])
            .iter()
            .map(|&x| f64::from(x)),
    );
    let cnr = (lit - dark) / sd;
    assert!((cnr - 10.0).abs() < 0.5, "measured contrast-to-noise {cnr}");
    // The preset renders, is 8-bit, reproducible from its seed and different for another seed.
    let a = draw(&s, &g, &e, 9);
    assert!(a.data.iter().all(|&x| (0.0..=255.0).contains(&x) && x.fract() == 0.0));
    assert_eq!(a, draw(&s, &g, &e, 9));
    assert_ne!(a, draw(&s, &g, &e, 10));
}

#[test]
fn bad_effects_and_scene_settings_name_the_parameter() {
    let (s, g) = effect_scene();
    let bar = ProgressBar::hidden();
    let bad = |e: Effects| render(&s, &g, &e, 0, &bar).expect_err("accepted").to_string();
    let msg = bad(Effects { sheet_sigma: Some(-0.1), ..Effects::clean() });
    assert!(msg.contains("sheet") && msg.contains("> 0"), "{msg}");
    let msg = bad(Effects { photons: Some(0.5), ..Effects::clean() });
    assert!(msg.contains("photons"), "{msg}");
    let msg = bad(Effects { streaks: Some(Streaks { amplitude: 2.0, width: 0.4 }), ..Effects::clean() });
    assert!(msg.contains("streaks"), "{msg}");
    let msg = bad(Effects { lit_level: 0.1, ..Effects::clean() });
    assert!(msg.contains("lit_level"), "{msg}");
    let msg = bad(Effects { attenuation: Some(f64::NAN), ..Effects::clean() });
    assert!(msg.contains("attenuation"), "{msg}");

    let scene = |voxel: [f64; 3], d_small: f64| SceneSettings {
        seed: 0,
        voxel: VoxelSize::new(voxel[0], voxel[1], voxel[2]).unwrap(),
        packing: PackSettings::new(small_box(), d_small, 4.0, 0.5),
        effects: Effects::clean(),
    };
    assert!(scene([0.2, 0.2, 0.2], 2.0).validate().is_ok());
    let msg = scene([0.2, 30.0, 0.2], 2.0).validate().unwrap_err().to_string();
    assert!(msg.contains("dy") && msg.contains("box"), "{msg}");
    let msg = scene([0.2, 0.2, 1.5], 2.0).validate().unwrap_err().to_string();
    assert!(msg.contains("d_s") && msg.contains("2 voxels"), "{msg}");
}

#[test]
fn scene_toml_round_trips_and_renders_the_same_scene() {
    let settings = SceneSettings {
        seed: 3,
        voxel: VoxelSize::new(0.25, 0.5, 0.25).unwrap(),
        packing: PackSettings {
            mixed: true,
            ..PackSettings::new(BoxMm::new(10.0, 10.0, 12.0).unwrap(), 2.0, 4.0, 0.3)
        },
        effects: Effects { fan: Some(100.0), ..Effects::default() },
    };
    let scene = synth::make_scene(&settings, &ProgressBar::hidden()).unwrap();
    let text = synth::scene_toml(&settings, &scene.packing.report).unwrap();
    let back = synth::parse_scene_toml(&text).unwrap();
    assert_eq!(back, settings);
    let again = synth::make_scene(&back, &ProgressBar::hidden()).unwrap();
    assert_eq!(again.volume, scene.volume);
    assert_eq!(again.packing, scene.packing);
    let g = scene_grid(settings.packing.box_mm, settings.voxel);
    assert_eq!(scene.volume.data.dim(), (20, 48, 40));
    assert_eq!((g.nx, g.ny, g.nz), (40, 20, 48));
    let msg = synth::parse_scene_toml(&text.replace("phi = 0.3", "phi = 3.0")).unwrap_err().to_string();
    assert!(msg.contains("phi"), "{msg}");
    let msg = synth::parse_scene_toml(&text.replace("seed = 3", "sead = 3")).unwrap_err().to_string();
    assert!(msg.contains("sead"), "{msg}");
}

// ---------------------------------------------------------------------------------------------
// Command line

fn rims(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_rims")).args(args).output().unwrap()
}

fn temp_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("rims-synth-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn cli_render_writes_stack_truth_and_scene() {
    let dir = temp_dir("cli");
    let out = dir.join("scene");
    let o = rims(&[
        "render",
        out.to_str().unwrap(),
        "--box",
        "10,8,12",
        "--voxel",
        "0.25,0.5,0.25",
        "--diameters",
        "2,4",
        "--phi",
        "0.4",
        "--seed",
        "5",
        "--blur",
        "0",
        "--cnr",
        "8",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let say = String::from_utf8_lossy(&o.stderr);
    assert!(say.contains("solid fraction") && say.contains("% of d_s") && say.contains(" s"), "{say}");
    let truth = rims::io::tables::read_positions(&out.join("truth.csv")).unwrap();
    let text = std::fs::read_to_string(out.join("scene.toml")).unwrap();
    let settings = synth::parse_scene_toml(&text).unwrap();
    assert_eq!(settings.effects.blur_sigma, None);
    assert!((settings.effects.cnr() - 8.0).abs() < 1e-9);
    assert_eq!(settings.seed, 5);
    let packed = pack(&settings.packing, 5).unwrap();
    assert_eq!(truth.len(), packed.spheres.len());
    assert!(truth.rows.iter().all(|p| p.frame == 0));
    // The stack: 16 slices of 48 rows × 40 columns, 8-bit, voxel size in the description.
    let file = std::fs::File::open(out.join("stack.tif")).unwrap();
    let mut dec = tiff::decoder::Decoder::new(std::io::BufReader::new(file)).unwrap();
    let mut pages = 1;
    assert_eq!(dec.dimensions().unwrap(), (40, 48));
    assert_eq!(dec.colortype().unwrap(), tiff::ColorType::Gray(8));
    let desc = dec.get_tag_ascii_string(tiff::tags::Tag::ImageDescription).unwrap();
    assert_eq!(
        rims::io::stack::parse_voxel_description(&desc),
        Some(VoxelSize::new(0.25, 0.5, 0.25).unwrap())
    );
    while dec.more_images() {
        dec.next_image().unwrap();
        pages += 1;
    }
    assert_eq!(pages, 16);
    // Re-rendering from scene.toml (its seed included) gives the same stack, byte for byte.
    let again = dir.join("again");
    let o =
        rims(&["render", again.to_str().unwrap(), "--scene", out.join("scene.toml").to_str().unwrap(), "-q"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(o.stderr.is_empty(), "--quiet printed {}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        std::fs::read(out.join("stack.tif")).unwrap(),
        std::fs::read(again.join("stack.tif")).unwrap()
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn cli_render_rejects_bad_parameters_in_one_line() {
    let dir = temp_dir("bad");
    let out = dir.join("x");
    let out = out.to_str().unwrap();
    let geo = ["--box", "10,10,12", "--voxel", "0.25,0.25,0.25"];
    let cases: [(&[&str], &str); 6] = [
        (&["--diameters", "4,2", "--phi", "0.5"], "d_s"),
        (&["--diameters", "2,4", "--phi", "1.5"], "phi"),
        (&["--diameters", "2,40", "--phi", "0.5"], "does not fit"),
        (&["--diameters", "2,4", "--phi", "0.5", "--sheet", "-1"], "sheet"),
        (&["--diameters", "2,4", "--phi", "0.5", "--cnr", "-3"], "cnr"),
        (&["--diameters", "2;4", "--phi", "0.5"], "diameters"),
    ];
    for (extra, needle) in cases {
        let mut args = vec!["render", out];
        args.extend(geo);
        args.extend(extra);
        let o = rims(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{extra:?} accepted");
        assert!(err.starts_with("rims: error:") && err.trim().lines().count() == 1, "{extra:?}: {err}");
        assert!(err.contains(needle), "{extra:?}: {err}");
    }
    let o = rims(&[
        "render",
        out,
        "--box",
        "10,10,12",
        "--voxel",
        "0,0.25,0.25",
        "--diameters",
        "2,4",
        "--phi",
        "0.5",
    ]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("dx"));
    assert!(!std::path::Path::new(out).exists(), "a failed render left output behind");
}
