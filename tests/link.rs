//! Linking and link scoring on position-level synthetic series with known identities, plus the
//! `rims link` command line on bad input. The sweep and the benchmark are `#[ignore]`d; run them
//! with `scripts/bench_link.sh`.

use indicatif::ProgressBar;
use rims::io::tables::{read_positions, write_positions};
use rims::link::{LinkError, LinkParams, Linked, Method, link};
use rims::score::links::{LinkScore, ScoreParams, best_possible, score_links};
use rims::synth::tracks::{Series, SeriesSpec, generate};
use rims::{Particle, Positions, Species};
use std::collections::HashMap;
use std::path::PathBuf;
use std::process::Command;

fn run(det: &Positions, params: LinkParams) -> Linked {
    link(det, &params.validate().unwrap(), &ProgressBar::hidden()).unwrap()
}

fn score(tracks: &Positions, truth: &Positions) -> LinkScore {
    score_links(tracks, truth, &ScoreParams { tolerance: 0.5, gate: None }.validate().unwrap()).unwrap()
}

fn series(spec: SeriesSpec) -> Series {
    generate(&spec).unwrap()
}

/// Paper-like series, smaller in depth for speed: ~750 spheres in 51 × 37 × ~44 mm.
fn paper(frames: u32, rms: f64) -> SeriesSpec {
    SeriesSpec { n_particles: 750, frames, rms_step: rms, cage: 0.2, seed: 11, ..Default::default() }
}

#[test]
fn small_steps_link_almost_perfectly() {
    // RMS 0.05 d_s per cycle, full paper-like size: 1,500 spheres.
    let s = series(SeriesSpec { frames: 12, rms_step: 0.2, seed: 3, ..Default::default() });
    let l = run(&s.detections, LinkParams::default());
    let sc = score(&l.tracks, &s.truth);
    assert!(sc.reference_links > 15_000, "{sc:?}");
    assert!(sc.correct_fraction >= 0.999, "{sc:?}");
    assert!(sc.covered_first_to_last >= 0.99, "{sc:?}");
    assert!(sc.alpha > 0.99 && sc.jaccard_tracks > 0.99, "{sc:?}");
    assert!(l.warnings.is_empty(), "{:?}", l.warnings);
    assert_eq!(l.stats.tracks, 1500);
}

#[test]
fn localisation_noise_and_misses_at_small_steps() {
    // As `locate` would deliver: 0.05 mm noise per axis and 1 % missed detections.
    let s = series(SeriesSpec { noise: 0.05, miss_rate: 0.01, ..paper(12, 0.2) });
    let l = run(&s.detections, LinkParams::default());
    let sc = score(&l.tracks, &s.truth);
    assert_eq!(sc.unmatched_points, 0, "{sc:?}");
    assert!(sc.correct_fraction >= 0.999 && sc.false_fraction < 1e-3, "{sc:?}");
    assert!(sc.completeness > 0.985, "{sc:?}");
}

#[test]
fn large_steps_stay_within_half_a_point_of_the_best_possible() {
    // RMS 0.2 d_s with 5 % of steps three times wider (tails well beyond 0.5 d_s).
    let s = series(SeriesSpec { tail_fraction: 0.05, ..paper(8, 0.8) });
    let best = best_possible(&s.truth).unwrap();
    let l = run(&s.detections, LinkParams { search_radius: Some(5.0), ..Default::default() });
    let g = run(
        &s.detections,
        LinkParams { search_radius: Some(5.0), method: Method::Greedy, ..Default::default() },
    );
    let (sc, gs) = (score(&l.tracks, &s.truth), score(&g.tracks, &s.truth));
    assert!(best.fraction < 1.0, "the ceiling should show ambiguity: {best:?}");
    assert!(sc.correct_fraction >= best.fraction - 0.005, "rims {sc:?} vs best {best:?}");
    assert!(sc.correct_fraction >= gs.correct_fraction, "rims {sc:?} vs greedy {gs:?}");
}

#[test]
fn ambiguity_is_reported_beyond_the_spacing() {
    let s = series(paper(4, 2.4));
    let l = run(&s.detections, LinkParams { search_radius: Some(6.0), ..Default::default() });
    assert!(l.stats.ambiguous > 0, "{:?}", l.stats);
    // The warning gives the share of links that are uncertain (not of components).
    let share = l.stats.uncertain_links as f64 / l.stats.links as f64;
    assert!(share > 0.01, "{:?}", l.stats);
    let w = l.warnings.iter().find(|w| w.contains("of links") && w.contains("are uncertain"));
    assert!(
        w.is_some_and(|w| w.starts_with(&format!("{:.2} % of links", 100.0 * share))),
        "{:?}",
        l.warnings
    );
    // Steps well below the spacing: a few near-ties at most, counted, and no warning.
    let calm = series(paper(4, 0.4));
    let l = run(&calm.detections, LinkParams::default());
    assert!((l.stats.uncertain_links as f64) < 0.01 * l.stats.links as f64, "{:?}", l.stats);
    assert!(!l.warnings.iter().any(|w| w.contains("uncertain")), "{:?}", l.warnings);
}

#[test]
fn oversized_components_fall_back_to_greedy_and_say_so() {
    let s = series(paper(3, 0.8));
    let l =
        run(&s.detections, LinkParams { search_radius: Some(8.0), max_component: 20, ..Default::default() });
    assert!(l.stats.oversized > 0 && l.stats.largest_component > 20, "{:?}", l.stats);
    assert!(l.warnings.iter().any(|w| w.contains("greedily")), "{:?}", l.warnings);
    // A radius far beyond the spacing: candidate lists are capped, and it still finishes.
    let l = run(&s.detections, LinkParams { search_radius: Some(60.0), ..Default::default() });
    assert!(l.stats.capped_candidates > 0, "{:?}", l.stats);
    assert!(l.warnings.iter().any(|w| w.contains("nearest 24")), "{:?}", l.warnings);
    assert!(score(&l.tracks, &s.truth).correct_fraction > 0.95);
    assert!(score(&l.tracks, &s.truth).correct_fraction > 0.95);
}

#[test]
fn shear_offset_is_removed() {
    // Offset of 0.04 mm per mm of height per cycle: ~1.5 d_s at the top of the packing.
    let s = series(SeriesSpec { shear: 0.04, drift: [0.3, -0.2, 0.0], ..paper(6, 0.2) });
    let fixed = LinkParams { learn: false, ..Default::default() };
    let plain = score(&run(&s.detections, fixed.clone()).tracks, &s.truth);
    assert!(plain.correct_fraction < 0.9, "without drift removal this must fail: {plain:?}");
    let forced = run(&s.detections, LinkParams { drift: Some(true), ..fixed });
    assert!(score(&forced.tracks, &s.truth).correct_fraction >= 0.999, "{:?}", forced.warnings);
    // At defaults the drift is seen in the pilot links and removed.
    let l = run(&s.detections, LinkParams::default());
    assert!(l.stats.learned.as_ref().unwrap().drift && l.stats.drift_removed);
    let sc = score(&l.tracks, &s.truth);
    assert!(sc.correct_fraction >= 0.999, "{sc:?} {:?}", l.warnings);
    let none = run(&s.detections, LinkParams { drift: Some(false), ..Default::default() });
    assert!(!none.stats.drift_removed);
    // Per species (one shear, an offset each), judged at the species' own mean height (an offset at
    // z = 0 is an extrapolation for spheres that live higher up). The large spheres are few (~100
    // here) and caged (pulled back toward their start by the generator), so theirs is looser:
    // measured 0.028 mm from the imposed drift at their height in the first pair, shear 0.0407.
    let zc: Vec<f64> = Species::BOTH
        .iter()
        .map(|&sp| {
            let z: Vec<f64> =
                s.truth.rows.iter().filter(|p| p.species == sp && p.frame == 0).map(|p| p.z).collect();
            z.iter().sum::<f64>() / z.len() as f64
        })
        .collect();
    for (_, per) in &l.stats.drift {
        for (sp, (d, tol)) in per.iter().zip([0.02, 0.08]).enumerate() {
            let at = d.at(zc[sp]);
            assert!((d.shear[0] - 0.04).abs() < 2e-3 && d.shear[2].abs() < 2e-3, "{d:?}");
            let off = [at[0] - (0.3 + 0.04 * zc[sp]), at[1] + 0.2];
            assert!(off[0].abs() < tol && off[1].abs() < tol, "{sp}: {off:?} {d:?}");
        }
    }
}

#[test]
fn gaps_are_closed_with_memory() {
    let s = series(SeriesSpec { miss_rate: 0.05, ..paper(10, 0.2) });
    let none =
        score(&run(&s.detections, LinkParams { memory: Some(0), ..Default::default() }).tracks, &s.truth);
    let l = run(&s.detections, LinkParams { memory: Some(3), ..Default::default() });
    let sc = score(&l.tracks, &s.truth);
    assert!(l.stats.gap_links > 100, "{:?}", l.stats);
    assert!(sc.correct_fraction >= 0.999 && sc.false_fraction < 1e-3, "{sc:?}");
    // Completeness cannot exceed the detected share of true points (misses are not carried).
    let detected = sc.matched_points as f64 / s.truth.len() as f64;
    assert!(sc.completeness > detected - 0.002, "{sc:?}");
    assert!(none.completeness < sc.completeness - 0.05 && none.correct_fraction < 0.96, "{none:?}");
}

#[test]
fn particles_leave_and_enter_the_field_of_view() {
    let s = series(SeriesSpec { fov_margin: Some(6.0), drift: [0.5, 0.0, 0.0], ..paper(10, 0.2) });
    let l = run(&s.detections, LinkParams::default());
    let sc = score(&l.tracks, &s.truth);
    assert!(sc.correct_fraction >= 0.999 && sc.false_fraction < 1e-3, "{sc:?}");
    // Tracks end where spheres leave and new ones start where they enter.
    assert!(l.stats.tracks > s.truth.frame(0).len() + 10, "{:?}", l.stats);
}

#[test]
fn predictor_follows_steady_motion() {
    // Each sphere keeps its own velocity (RMS 1.6 mm per cycle, 0.4 d_s) plus 0.2 mm RMS noise:
    // without prediction neighbours' steps cross; with it mostly the noise remains.
    let s = series(SeriesSpec { steady_rms: 1.6, ..paper(8, 0.2) });
    let r = Some(4.0);
    let plain =
        score(&run(&s.detections, LinkParams { search_radius: r, ..Default::default() }).tracks, &s.truth);
    let l = run(&s.detections, LinkParams { predict: true, search_radius: r, ..Default::default() });
    let sc = score(&l.tracks, &s.truth);
    eprintln!("plain {:.5} predict {:.5}", plain.correct_fraction, sc.correct_fraction);
    assert!(sc.correct_fraction > plain.correct_fraction + 0.01, "{sc:?} vs {plain:?}");
    assert!(sc.correct_fraction >= 0.99, "{sc:?}");
}

#[test]
fn species_never_mix() {
    // A small sphere sits right where a large one was, and the large one moved far: linking across
    // species would be the nearest choice.
    let mk =
        |f, x, sp: Species| Particle::new(f, [x, 0.0, 0.0], if sp == Species::Small { 4.0 } else { 8.0 }, sp);
    let t = Positions::new(vec![
        mk(0, 0.0, Species::Large),
        mk(0, 20.0, Species::Small),
        mk(1, 0.1, Species::Small),
        mk(1, 4.0, Species::Large),
    ]);
    let l = run(&t, LinkParams { search_radius: Some(5.0), ..Default::default() });
    let r = &l.tracks.rows;
    assert_eq!(r[0].particle, r[3].particle, "large continues");
    assert_ne!(r[1].particle, r[2].particle, "small cannot be linked 19.9 mm away");
    assert_ne!(r[0].particle, r[2].particle);
    // And on a full series, every track keeps one species.
    let s = series(paper(5, 0.8));
    let l = run(&s.detections, LinkParams { search_radius: Some(6.0), ..Default::default() });
    let mut sp: HashMap<u64, Species> = HashMap::new();
    for p in &l.tracks.rows {
        assert_eq!(*sp.entry(p.particle.unwrap()).or_insert(p.species), p.species);
    }
}

#[test]
fn bad_input_is_named() {
    let ok =
        |s: &str| LinkParams { search_radius: Some(1.0), ..Default::default() }.validate().map(|_| s.len());
    assert!(ok("x").is_ok());
    let e = LinkParams { search_radius: Some(-1.0), ..Default::default() }.validate().unwrap_err();
    assert_eq!(e.to_string(), "search_radius: must be > 0 (got -1)");
    let e = LinkParams { ambiguity: f64::NAN, ..Default::default() }.validate().unwrap_err();
    assert!(e.to_string().contains("ambiguity"), "{e}");
    let settings = LinkParams::default().validate().unwrap();
    let bar = ProgressBar::hidden();
    assert!(matches!(link(&Positions::default(), &settings, &bar), Err(LinkError::Empty)));
    let p = |f, x| Particle::new(f, [x, 0.0, 0.0], 4.0, Species::Small);
    let e = link(&Positions { rows: vec![p(0, 0.0), p(1, f64::NAN)] }, &settings, &bar).unwrap_err();
    assert!(e.to_string().contains("row 2") && e.to_string().contains("`x`"), "{e}");
    let e = link(&Positions { rows: vec![p(1, 0.0), p(0, 1.0)] }, &settings, &bar).unwrap_err();
    assert!(e.to_string().contains("row 2") && e.to_string().contains("sorted by frame"), "{e}");
    // Repeated coordinates (e.g. a duplicated detection) are fine for the per-cycle tree.
    let dup: Vec<Particle> = (0..2).flat_map(|f| (0..20).map(move |_| p(f, 1.0))).collect();
    let l = link(&Positions::new(dup), &settings, &bar).unwrap();
    assert_eq!(l.stats.links, 20);
    // A gap in frame numbers is a warning, and memory bridges it.
    let l = link(&Positions { rows: vec![p(0, 0.0), p(3, 0.1)] }, &settings, &bar).unwrap();
    assert!(
        l.warnings.iter().any(|w| w.contains("frame number(s) have no rows") && w.contains("1–2")),
        "{:?}",
        l.warnings
    );
    assert_eq!(l.tracks.rows[0].particle, l.tracks.rows[1].particle);
    let l0 = link(
        &Positions { rows: vec![p(0, 0.0), p(3, 0.1)] },
        &LinkParams { memory: Some(1), ..Default::default() }.validate().unwrap(),
        &bar,
    )
    .unwrap();
    assert_ne!(l0.tracks.rows[0].particle, l0.tracks.rows[1].particle);
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rims-link-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn rims(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_rims")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn cli_links_and_rejects_bad_tables_without_writing() {
    let s = series(SeriesSpec { miss_rate: 0.02, ..paper(4, 0.2) });
    let pos = tmp("positions.csv");
    let out = tmp("tracks.csv");
    write_positions(&pos, &s.detections).unwrap();
    let (ok, err) = rims(&["link", pos.to_str().unwrap(), "--out", out.to_str().unwrap(), "--memory", "2"]);
    assert!(ok, "{err}");
    assert!(err.contains("tracks") && err.contains("mm"), "{err}");
    let tracks = read_positions(&out).unwrap();
    assert!(tracks.has_tracks() && tracks.len() == s.detections.len());
    assert!(score(&tracks, &s.truth).correct_fraction >= 0.999);
    // `rims score` scores the links too when both tables carry track ids.
    let truth = tmp("truth.csv");
    write_positions(&truth, &s.truth).unwrap();
    let scored = Command::new(env!("CARGO_BIN_EXE_rims"))
        .args(["score", truth.to_str().unwrap(), out.to_str().unwrap()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&scored.stdout);
    assert!(scored.status.success() && text.contains("links: ") && text.contains("best possible"), "{text}");
    let before = std::fs::read(&out).unwrap();
    let cases = [
        ("noframe.csv", "x,y,z,diameter,species\n1,2,3,4,small\n", "missing column `frame`"),
        ("order.csv", "frame,x,y,z,diameter,species\n1,1,2,3,4,small\n0,1,2,3,4,small\n", "line 3"),
        ("nan.csv", "frame,x,y,z,diameter,species\n0,1,2,3,4,small\n1,NaN,2,3,4,small\n", "line 3"),
        ("empty.csv", "frame,x,y,z,diameter,species\n", "empty"),
    ];
    for (name, text, expect) in cases {
        let bad = tmp(name);
        std::fs::write(&bad, text).unwrap();
        let (ok, err) = rims(&["link", bad.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        assert!(!ok, "{name} must fail");
        assert!(err.contains(expect) && err.contains(name), "{name}: {err}");
        assert_eq!(err.lines().count(), 1, "{err}");
        assert_eq!(std::fs::read(&out).unwrap(), before, "{name}: tracks must stay intact");
    }
    let (ok, err) =
        rims(&["link", pos.to_str().unwrap(), "--out", out.to_str().unwrap(), "--search-radius", "0"]);
    assert!(!ok && err.trim() == "rims: error: --search-radius: must be > 0 (got 0)", "{err}");
    // Frame gap: a warning, tracks still written.
    let gap = tmp("gap.csv");
    std::fs::write(&gap, "frame,x,y,z,diameter,species\n0,1,2,3,4,small\n2,1.1,2,3,4,small\n").unwrap();
    let (ok, err) = rims(&["link", gap.to_str().unwrap(), "--out", tmp("gap_tracks.csv").to_str().unwrap()]);
    assert!(ok && err.contains("warning") && err.contains("no rows"), "{err}");
    let (ok, err) =
        rims(&["--quiet", "link", gap.to_str().unwrap(), "--out", tmp("gap_tracks.csv").to_str().unwrap()]);
    assert!(ok && err.is_empty(), "{err}");
}

/// Stability sweep: fraction of correct links vs RMS step, for two spacings. Writes a CSV table
/// (`RIMS_LINK_SWEEP`, default `target/link_sweep.csv`). Run via `scripts/bench_link.sh`.
#[test]
#[ignore]
fn sweep() {
    use std::io::Write;
    let mut rows = Vec::new();
    for solid in [0.45, 0.55] {
        for step_ds in [0.02, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5] {
            let rms = step_ds * 4.0;
            let spec = SeriesSpec { n_particles: 1500, solid_fraction: solid, seed: 5, ..paper(6, rms) };
            let s = series(spec);
            let r = (2.5 * rms).max(2.4);
            let t0 = std::time::Instant::now();
            let l = run(&s.detections, LinkParams { search_radius: Some(r), ..Default::default() });
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            let g = run(
                &s.detections,
                LinkParams { search_radius: Some(r), method: Method::Greedy, ..Default::default() },
            );
            let (sc, gs) = (score(&l.tracks, &s.truth), score(&g.tracks, &s.truth));
            let best = best_possible(&s.truth).unwrap();
            let amb = l.stats.ambiguous_detections as f64 / l.stats.candidate_detections.max(1) as f64;
            let line = format!(
                "{solid},{:.3},{step_ds},{:.4},{r:.2},{:.5},{:.5},{:.5},{:.5},{:.4},{:.1}",
                s.spacing[0],
                rms / s.spacing[0],
                sc.correct_fraction,
                gs.correct_fraction,
                best.fraction,
                sc.covered_first_to_last,
                amb,
                ms
            );
            eprintln!("{line}");
            rows.push(line);
        }
    }
    let path = std::env::var("RIMS_LINK_SWEEP").unwrap_or_else(|_| "target/link_sweep.csv".into());
    rims::io::write_atomic(std::path::Path::new(&path), |w| {
        writeln!(
            w,
            "solid_fraction,spacing_small_mm,rms_step_ds,rms_step_over_spacing,search_radius_mm,rims_correct,\
             greedy_correct,best_possible,rims_covered_first_to_last,rims_ambiguous_detections,rims_ms"
        )?;
        rows.iter().try_for_each(|r| writeln!(w, "{r}"))
    })
    .unwrap();
    eprintln!("wrote {path}");
}

/// Benchmark: 1,000 cycles × 1,500 particles (RMS step 0.05 d_s). Prints times; asserts quality only.
#[test]
#[ignore]
fn bench_1000_cycles() {
    let t0 = std::time::Instant::now();
    let s = series(SeriesSpec { frames: 1000, rms_step: 0.2, cage: 0.2, seed: 9, ..Default::default() });
    eprintln!("generated {} detections in {:.2} s", s.detections.len(), t0.elapsed().as_secs_f64());
    for (name, params) in [
        ("default", LinkParams::default()),
        ("drift+predict", LinkParams { drift: Some(true), predict: true, ..Default::default() }),
    ] {
        let t0 = std::time::Instant::now();
        let l = run(&s.detections, params);
        let secs = t0.elapsed().as_secs_f64();
        let t1 = std::time::Instant::now();
        let sc = score(&l.tracks, &s.truth);
        eprintln!(
            "link {name}: {secs:.2} s for 1,000 cycles × 1,500 particles ({:.2} ms per cycle); correct {:.5}, \
             covered {:.4}; scoring {:.2} s",
            secs * 1e3 / 1000.0,
            sc.correct_fraction,
            sc.covered_first_to_last,
            t1.elapsed().as_secs_f64()
        );
        assert!(sc.correct_fraction >= 0.999);
    }
    // Solver cost on big components: R = 8 mm joins each species into one component per cycle.
    let s = series(SeriesSpec { frames: 20, rms_step: 0.8, cage: 0.2, seed: 9, ..Default::default() });
    let t0 = std::time::Instant::now();
    let l = run(&s.detections, LinkParams { search_radius: Some(8.0), ..Default::default() });
    eprintln!(
        "R = 8 mm: {:.1} ms per cycle, largest component {} nodes, {} components over 20 cycles",
        t0.elapsed().as_secs_f64() * 1e3 / 20.0,
        l.stats.largest_component,
        l.stats.components
    );
}

/// The case: dense 4/8 mm packing, 8 cycles, Gaussian steps of 0.8 mm per axis (RMS
/// 0.35 d_s in 3D), true positions. Defaults learn the model and come within 0.2 points of the
/// optimal assignment of the true positions; the fixed old defaults do not.
#[test]
fn learned_defaults_come_within_a_fifth_of_a_point_of_the_best_possible() {
    let s = series(SeriesSpec { frames: 8, rms_step: 0.8 * 3f64.sqrt(), seed: 21, ..Default::default() });
    let best = best_possible(&s.truth).unwrap();
    let learned = run(&s.detections, LinkParams::default());
    let fixed = run(&s.detections, LinkParams { learn: false, ..Default::default() });
    let (sl, sf) = (score(&learned.tracks, &s.truth), score(&fixed.tracks, &s.truth));
    let l = learned.stats.learned.as_ref().unwrap();
    eprintln!(
        "best {:.4}, learned {:.4}, fixed {:.4}; learned {:?}, memory {}, drift {}; expected wrong {:.1} of {} links, \
         actually wrong {:.0}",
        best.fraction,
        sl.correct_fraction,
        sf.correct_fraction,
        l.species,
        l.memory,
        l.drift,
        learned.stats.expected_wrong,
        learned.stats.links,
        (1.0 - sl.correct_fraction) * sl.reference_links as f64
    );
    assert!(sl.correct_fraction >= best.fraction - 0.002, "learned {sl:?} vs best {best:?}");
    assert!(sl.correct_fraction > sf.correct_fraction, "learned {sl:?} vs fixed {sf:?}");
    // The expected wrong links, calibrated by simulating the pilot cycles, match the actual within a
    // quarter (measured 325 against 319; the cost gaps alone, before 2026-12-20: 292).
    let (e, wrong) = (learned.stats.expected_wrong, sl.false_links as f64);
    assert!(wrong > 100.0 && (e - wrong).abs() < 0.25 * wrong, "expected {e}, actual {wrong}");
    // The widths are the generator's 0.8 mm per axis; nothing goes missing, so no gap closing.
    for m in l.species.iter().flatten() {
        assert!(m.sigma.iter().all(|s| (s - 0.8).abs() < 0.06), "{m:?}");
        assert!(!m.heavy_tail && m.mixture.is_none(), "Gaussian steps taken as heavy-tailed: {m:?}");
    }
    assert_eq!((l.memory, l.drift), (0, false));
}

/// The same case linked with a search radius the user gave, tighter (1.2 mm) or wider (2.4 mm) than
/// the learned (RMS steps of 1.39 mm): the expected wrong links are calibrated for linking with
/// that radius. (Calibrated with the learned radius, as before 2026-12-20, the estimate was 0.56–0.67×
/// the actual at 1.2 mm and 1.25–1.36× at 2.4 mm over seeds 30–37 of this series, with the user's
/// 0.89–1.18×: measured once by looping this test over those seeds; it checks seed 21.)
#[test]
fn expected_wrong_links_are_calibrated_for_the_users_radius() {
    let s = series(SeriesSpec { frames: 8, rms_step: 0.8 * 3f64.sqrt(), seed: 21, ..Default::default() });
    for radius in [1.2, 2.4] {
        let linked = run(&s.detections, LinkParams { search_radius: Some(radius), ..Default::default() });
        let sc = score(&linked.tracks, &s.truth);
        let (e, wrong) = (linked.stats.expected_wrong, sc.false_links as f64);
        eprintln!(
            "radius {radius} mm: expected wrong {e:.1}, actual {wrong:.0} of {} links",
            linked.stats.links
        );
        assert!(
            wrong > 100.0 && (e / wrong - 1.0).abs() < 0.22,
            "radius {radius}: expected {e}, actual {wrong}"
        );
    }
}

/// Steps from a scale mixture (10 % three times wider, as segregation and relaxation moves are):
/// the pilot sees the tail, prices the cost gaps with a fitted mixture, and the expected number of
/// wrong links comes within a factor two of the actual (Gaussian pricing of the core alone put it
/// 4–15× low on heavy tails).
#[test]
fn heavy_tailed_steps_are_priced_by_their_tail() {
    let s = series(SeriesSpec {
        frames: 6,
        rms_step: 0.6 * 3f64.sqrt(),
        tail_fraction: 0.1,
        tail_scale: 3.0,
        seed: 23,
        ..Default::default()
    });
    let best = best_possible(&s.truth).unwrap();
    let learned = run(&s.detections, LinkParams::default());
    let sl = score(&learned.tracks, &s.truth);
    let l = learned.stats.learned.as_ref().unwrap();
    let m = l.species[0].unwrap();
    let wrong = sl.false_links as f64;
    eprintln!(
        "best {:.4}, learned {:.4}; small {m:?}; expected wrong {:.1}, actually wrong {wrong} of {} links",
        best.fraction, sl.correct_fraction, learned.stats.expected_wrong, sl.track_links
    );
    assert!(m.heavy_tail, "{m:?}");
    let [core, wide] = m.mixture.expect("a mixture for heavy tails");
    assert!((0.04..0.2).contains(&wide.0) && (2.0..4.5).contains(&(wide.1 / core.1)), "{m:?}");
    let e = learned.stats.expected_wrong;
    assert!(wrong > 20.0 && e > 0.5 * wrong && e < 2.0 * wrong, "expected {e}, actual {wrong}");
    assert!(sl.correct_fraction >= best.fraction - 0.002, "learned {sl:?} vs best {best:?}");
}

/// Issue 12's sweep (scripts/link_learned_sweep.sh): RMS step / small-sphere spacing from 0.05 to
/// 0.6 on dense 4/8 mm series of 1,500 spheres (free random walks, 6 cycles): rims at its learned
/// defaults, at the fixed old defaults (`learn = false`), tuned (`learn = false`, R = 3 × the RMS 3D
/// step but at least 2.4 mm, memory 0), and the optimal assignment of the true positions.
/// With `RIMS_LINK_SERIES_DIR`, each series' truth and detections are written there for the
/// trackpy comparison.
#[test]
#[ignore]
fn learned_sweep() {
    use std::io::Write;
    let dir = std::env::var("RIMS_LINK_SERIES_DIR").ok().map(PathBuf::from);
    // More packings (`RIMS_LINK_SWEEP_SEEDS=5,6,7`) for the calibration of the expected wrong links;
    // the series and the chart are the first seed's.
    let seeds: Vec<u64> = std::env::var("RIMS_LINK_SWEEP_SEEDS")
        .map(|s| s.split(',').map(|x| x.trim().parse().unwrap()).collect())
        .unwrap_or_else(|_| vec![5]);
    let mut rows = Vec::new();
    // Spacing of the small spheres in this packing, measured once (~4.3 mm).
    let spacing = series(SeriesSpec { frames: 2, rms_step: 0.1, seed: 5, ..Default::default() }).spacing[0];
    for (seed, ratio) in
        seeds.iter().flat_map(|&s| [0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.6].map(|r| (s, r)))
    {
        let rms = ratio * spacing;
        let s = series(SeriesSpec { frames: 6, rms_step: rms, seed, ..Default::default() });
        let best = best_possible(&s.truth).unwrap().fraction;
        let t0 = std::time::Instant::now();
        let learned = run(&s.detections, LinkParams::default());
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let fixed = run(&s.detections, LinkParams { learn: false, ..Default::default() });
        let tuned_r = (3.0 * rms).max(2.4);
        let tuned = run(
            &s.detections,
            LinkParams { learn: false, search_radius: Some(tuned_r), memory: Some(0), ..Default::default() },
        );
        let c = |l: &Linked| score(&l.tracks, &s.truth).correct_fraction;
        let line = format!(
            "{ratio},{:.4},{rms:.4},{best:.5},{:.5},{:.5},{:.5},{tuned_r:.3},{:.3},{:.1},{:.1},{seed},{},{}",
            s.spacing[0],
            c(&learned),
            c(&fixed),
            c(&tuned),
            learned.stats.radius[0],
            learned.stats.expected_wrong,
            ms,
            learned.stats.links,
            score(&learned.tracks, &s.truth).false_links
        );
        eprintln!("{line}");
        if seed != seeds[0] {
            continue;
        }
        rows.push(line);
        if let Some(d) = &dir {
            let d = d.join(format!("step_{ratio}"));
            std::fs::create_dir_all(&d).unwrap();
            write_positions(&d.join("truth.csv"), &s.truth).unwrap();
            write_positions(&d.join("detections.csv"), &s.detections).unwrap();
        }
    }
    let path = std::env::var("RIMS_LINK_SWEEP").unwrap_or_else(|_| "target/link_learned_sweep.csv".into());
    rims::io::write_atomic(std::path::Path::new(&path), |w| {
        writeln!(
            w,
            "step_over_spacing,spacing_mm,rms_step_mm,best_possible,rims_learned,rims_fixed_defaults,rims_tuned,\
             tuned_radius_mm,learned_radius_small_mm,learned_expected_wrong,learned_ms,seed,learned_links,\
             learned_wrong_links"
        )?;
        rows.iter().try_for_each(|r| writeln!(w, "{r}"))
    })
    .unwrap();
    eprintln!("wrote {path}");
}

/// A lone small sphere (the Φ = 0⁺ intruder) stepping 1.5 small diameters per cycle through a lattice
/// of large ones: its species is too sparse to learn a step model from, so it links within half
/// its smallest spacing (here: no second small sphere, so 2 d), not the fixed 0.6 d it outran.
#[test]
fn a_lone_sphere_too_sparse_to_learn_from_is_one_track() {
    let mut rows = Vec::new();
    for f in 0..12u32 {
        for i in 0..4 {
            for j in 0..4 {
                for k in 0..4 {
                    let c = [3.0 + 5.0 * i as f64, 3.0 + 5.0 * j as f64, 3.0 + 5.0 * k as f64];
                    // The large spheres jiggle so that their steps can be learned.
                    let w = 0.05 * ((f as f64 + i as f64 * 1.3 + j as f64 * 0.7 + k as f64).sin());
                    rows.push(Particle::new(f, [c[0] + w, c[1] - w, c[2] + 0.5 * w], 4.0, Species::Large));
                }
            }
        }
        let z = 19.0 - 1.5 * f as f64;
        rows.push(Particle::new(f, [10.5 + 0.2 * (f % 2) as f64, 10.5, z], 2.0, Species::Small));
    }
    let l = run(&Positions::new(rows), LinkParams::default());
    let ids: std::collections::BTreeSet<u64> =
        l.tracks.rows.iter().filter(|p| p.species == Species::Small).filter_map(|p| p.particle).collect();
    assert_eq!(ids.len(), 1, "one track for the lone sphere, radius {:?}", l.report().search_radius_mm);
    let learned = l.report().learned.unwrap();
    assert!(learned.species[0].is_none() && learned.sparse_radius[0] == Some(4.0), "{learned:?}");
}

/// Tracers far smaller than their spacing (0.05 mm in a 50 mm volume) with one stray far off:
/// nothing like a packing, so no relaxation is simulated, and the neighbour grids stay small (a
/// grid of one diameter's cells over that extent would be 10⁹ cells or more).
#[test]
fn tiny_tracers_far_apart_are_not_taken_for_a_packing() {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let start: Vec<[f64; 3]> =
        (0..400).map(|_| std::array::from_fn(|_| rng.random::<f64>() * 50.0)).collect();
    let mut rows = Vec::new();
    for frame in 0..6u32 {
        for (i, p) in start.iter().enumerate() {
            let at: [f64; 3] = std::array::from_fn(|c| p[c] + 0.005 * frame as f64 * (1.0 + 0.1 * c as f64));
            rows.push(Particle::new(
                frame,
                at,
                0.05,
                if i % 2 == 0 { Species::Small } else { Species::Large },
            ));
        }
        rows.push(Particle::new(frame, [1e6, 1e6, 1e6], 0.05, Species::Small));
    }
    // The overlap test itself on such a frame: a small grid, no overlap.
    let frame: Vec<rims::synth::Sphere> = rows
        .iter()
        .filter(|p| p.frame == 0)
        .map(|p| rims::synth::Sphere { center: p.xyz(), radius: 0.025, species: p.species })
        .collect();
    assert_eq!(rims::synth::overlapping_share(&frame, 0.1), 0.0);
    let l = run(&Positions::new(rows), LinkParams::default());
    let learned = l.stats.learned.as_ref().unwrap();
    assert!(!learned.hard_spheres, "{learned:?}");
    assert!(l.stats.links >= 5 * 400, "{:?}", l.stats.links);
}
