//! The plotting layer writes valid PNGs of the requested size, draws text with the embedded font
//! (no system font needed), and names the figure or file when something is wrong.

use rims::figures::theory::{
    DisplacementModel, HeightAxis, MeasuredDisplacement, displacement_charts, solution_heatmap,
};
use rims::figures::{Heatmap, LineChart, Mark, Series, SlopeLine};
use rims::theory::{Flux, Normalisation, SolveParams, solve};
use std::path::PathBuf;

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rims-figures-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn decode(path: &PathBuf) -> image::DynamicImage {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "not a PNG signature");
    image::load_from_memory_with_format(&bytes, image::ImageFormat::Png).unwrap()
}

fn small_heatmap() -> Heatmap {
    let mut p =
        SolveParams::new(Flux::cubic(0.89, Normalisation::Amplitude).unwrap(), 0.03, 0.001, 1.732, 0.5, 40);
    p.cells = 40;
    let sol = solve(&p.validate().unwrap(), &indicatif::ProgressBar::hidden());
    let mut h = solution_heatmap(&sol, &HeightAxis::ZHat, "test heatmap");
    h.size = (640, 400);
    h
}

#[test]
fn heatmap_is_a_png_of_the_requested_size() {
    let path = tmp("heat.png");
    let h = small_heatmap();
    h.write(&path).unwrap();
    let img = decode(&path).to_rgb8();
    assert_eq!(img.dimensions(), (640, 400));
    // The field is drawn: both ends of the colour map appear.
    let has =
        |c: [u8; 3]| img.pixels().any(|p| p.0.iter().zip(c).all(|(a, b)| (*a as i32 - b as i32).abs() < 8));
    assert!(has([68, 1, 84]) && has([253, 231, 37]));
}

#[test]
fn line_chart_with_log_axes_error_bars_slopes_and_legend() {
    let mut c = LineChart::new("σ(τ)", "lag τ (cycles)", "rms displacement σ (mm)");
    c.log_x = true;
    c.log_y = true;
    let pts: Vec<[f64; 2]> =
        (1..30).map(|t| [t as f64, (0.1 * t as f64 + 0.01 * (t * t) as f64).sqrt()]).collect();
    let err = pts.iter().map(|p| 0.1 * p[1]).collect();
    c.series.push(Series::points("measured", pts.clone(), Some(err), 0));
    c.series.push(Series {
        label: "fit".into(),
        points: pts,
        y_err: None,
        mark: Mark::LinePoints,
        colour: 1,
    });
    c.slopes.push(SlopeLine { slope: 0.5, through: [1.0, 0.3], label: "slope ½".into() });
    c.size = (700, 500);
    let path = tmp("line.png");
    c.write(&path).unwrap();
    assert_eq!(decode(&path).to_rgb8().dimensions(), (700, 500));
}

#[test]
fn displacement_panels_side_by_side() {
    let models = [
        DisplacementModel {
            flux: Flux::cubic(0.89, Normalisation::Amplitude).unwrap(),
            sr: 0.015,
            dashed: false,
        },
        DisplacementModel { flux: Flux::quadratic(), sr: 0.008, dashed: true },
    ];
    let measured = MeasuredDisplacement {
        phi: vec![0.2, 0.5, 0.8],
        dz_over_a: vec![0.004, 0.006, 0.005],
        sem: vec![0.001; 3],
    };
    let charts = displacement_charts(&models, [Some(&measured), None]);
    assert_eq!(charts[0].series.len(), 3);
    assert_eq!(charts[1].series.len(), 2);
    let path = tmp("panels.png");
    LineChart::write_panels(&path, &charts, (1000, 400)).unwrap();
    assert_eq!(decode(&path).to_rgb8().dimensions(), (1000, 400));
}

#[test]
fn text_is_drawn_with_the_embedded_font() {
    // Same chart, different titles: the pixels differ only if glyphs were rasterised.
    let mut a = small_heatmap();
    a.title = "AAAA".into();
    let mut b = a.clone();
    b.title = "WWWW".into();
    let (pa, pb) = (a.to_png().unwrap(), b.to_png().unwrap());
    let (ia, ib) =
        (image::load_from_memory(&pa).unwrap().to_rgb8(), image::load_from_memory(&pb).unwrap().to_rgb8());
    let differing = ia.pixels().zip(ib.pixels()).filter(|(x, y)| x != y).count();
    assert!(differing > 50, "titles left no trace ({differing} pixels)");
}

#[test]
fn bad_figures_are_named() {
    let mut h = small_heatmap();
    h.values.pop();
    let e = h.to_png().unwrap_err().to_string();
    assert!(e.contains("test heatmap") && e.contains("columns"), "{e}");
    let c = LineChart::new("empty chart", "x", "y");
    assert!(c.to_png().unwrap_err().to_string().contains("empty chart"));
    // A folder where the file should go: the error names the path, nothing is left behind.
    let dir = tmp("a-folder.png");
    std::fs::create_dir_all(&dir).unwrap();
    let e = small_heatmap().write(&dir).unwrap_err().to_string();
    assert!(e.contains("a-folder.png"), "{e}");
}

#[test]
fn heatmap_from_a_profiles_table() {
    let row = |frame, z, phi| rims::ProfileRow { frame, z, phi, nu_small: None, nu_large: None };
    let t = rims::Profiles::new(vec![
        row(0, 1.5, Some(0.0)),
        row(0, 4.5, Some(1.0)),
        row(1, 1.5, None),
        row(1, 4.5, Some(0.5)),
    ]);
    let h = Heatmap::from_profiles(&t, 1.0 / 6.0, "measured", "relative height z/h");
    assert_eq!(h.x, vec![0.0, 1.0]);
    assert_eq!(h.y, vec![0.25, 0.75]);
    assert_eq!(h.values[1], vec![None, Some(0.5)]);
    let path = tmp("measured.png");
    h.write(&path).unwrap();
    assert_eq!(decode(&path).to_rgb8().dimensions(), h.size);
}
