//! One default per setting: every key of each stage's settings type is walked, the command line's
//! flags with nothing given and a pipeline file with nothing given must both reach the library's
//! `Default`, and each flag named after a key must set that key.

use super::{fit::FitArgs, link::LinkArgs, locate::LocateArgs, profile::ProfileArgs, stats::StatsArgs};
use clap::{CommandFactory, Parser};
use rims::fields::ProfileParams;
use rims::link::LinkParams;
use rims::locate::LocateSettings;
use rims::pipeline::config::Pipeline;
use rims::preprocess::PreprocessSettings;
use rims::stats::StatsParams;
use rims::theory::fit::FitParams;
use serde_json::Value;
use std::path::Path;

#[derive(Parser)]
struct Wrap<T: clap::Args> {
    #[command(flatten)]
    inner: T,
}

fn parse<T: clap::Args>(args: &[&str]) -> T {
    let mut all = vec!["rims"];
    all.extend_from_slice(args);
    match Wrap::<T>::try_parse_from(all) {
        Ok(w) => w.inner,
        Err(e) => panic!("{args:?}: {e}"),
    }
}

fn longs<T: clap::Args>() -> Vec<String> {
    Wrap::<T>::command().get_arguments().filter_map(|a| a.get_long().map(str::to_string)).collect()
}

fn keys<S: serde::Serialize>(s: &S) -> serde_json::Map<String, Value> {
    match serde_json::to_value(s).unwrap() {
        Value::Object(m) => m,
        other => panic!("not a table: {other}"),
    }
}

/// Walk every key of `default`: a flag of the same name (`--key-with-dashes`) must exist unless the
/// key is in `other` (reached by a differently named flag, or not on the command line, with why);
/// each numeric or boolean flag, given, must change exactly its key.
fn walk<T: clap::Args, S: serde::Serialize>(
    stage: &str,
    base: &[&str],
    default: &S,
    params: impl Fn(&T) -> S,
    other: &[(&str, &str)],
) -> Vec<String> {
    let flags = longs::<T>();
    let want = keys(default);
    assert_eq!(keys(&params(&parse::<T>(base))), want, "{stage}: no flags must give the library's defaults");
    for (key, value) in &want {
        if let Some((_, why)) = other.iter().find(|(k, _)| k == key) {
            assert!(!why.is_empty(), "{stage}.{key}: say how it is reached");
            continue;
        }
        let flag = key.replace('_', "-");
        assert!(flags.contains(&flag), "{stage}.{key}: no flag --{flag} (flags: {flags:?})");
        let given: Vec<String> = match value {
            Value::Bool(true) => continue,
            Value::Bool(false) => vec![format!("--{flag}")],
            Value::Number(n) if n.is_u64() => {
                vec![format!("--{flag}"), (n.as_u64().unwrap() + 3).to_string()]
            }
            Value::Number(n) => vec![format!("--{flag}"), (n.as_f64().unwrap() * 0.5 + 0.125).to_string()],
            Value::Null => vec![format!("--{flag}"), "3".into()],
            // Enums: a word; the flag exists and its default is the library's (checked above).
            Value::String(_) => continue,
            other => panic!("{stage}.{key}: unexpected {other}"),
        };
        let mut args: Vec<&str> = base.to_vec();
        args.extend(given.iter().map(String::as_str));
        let got = keys(&params(&parse::<T>(&args)));
        for (k, v) in &got {
            let changed = v != &want[k];
            assert_eq!(changed, k == key, "{stage}: {given:?} must set {key} and nothing else ({k} = {v})");
        }
    }
    let mut reached: Vec<String> = want.keys().map(|k| k.replace('_', "-")).collect();
    for (_, why) in other {
        reached.extend(why.split_whitespace().filter_map(|w| w.strip_prefix("--")).map(str::to_string));
    }
    reached
}

/// Every flag of a command sets a settings key (`reached`, from [`walk`]) or is one of the flags
/// that name inputs, outputs or reports (`io`).
fn all_flags_reached<T: clap::Args>(command: &str, reached: &[String], io: &[&str]) {
    for flag in longs::<T>() {
        assert!(
            reached.contains(&flag) || io.contains(&flag.as_str()),
            "{command}: flag --{flag} reaches no key of the settings"
        );
    }
}

const PIPE: &str = r#"
name = "t"
out = "out"
[input]
folder = "scans"
[geometry]
box = [40.0, 40.0, 48.0]
diameters = [4.0, 8.0]
"#;

#[test]
fn locate_flags_and_keys_share_the_library_defaults() {
    let base = ["a.tif", "--diameters", "4,8", "--out", "p.csv"];
    let d = LocateSettings { diameters: [4.0, 8.0], ..LocateSettings::default() };
    let mut reached = walk::<LocateArgs, _>(
        "locate",
        &base,
        &d,
        |a| a.settings(),
        &[("fit_model", "--no-model-fit switches it off"), ("coarsen", "--coarsen")],
    );
    reached.extend(walk::<LocateArgs, _>(
        "preprocess",
        &base,
        &d.preprocess,
        |a| a.settings().preprocess,
        &[("polarity", "--bright / --dark")],
    ));
    all_flags_reached::<LocateArgs>(
        "locate",
        &reached,
        &["out", "voxel", "channel", "memory-gb", "diameters", "timings"],
    );
    let a = parse::<LocateArgs>(&[&base[..], &["--bright", "--no-model-fit", "--coarsen", "2"]].concat());
    let s = a.settings();
    assert_eq!(s.preprocess.polarity, rims::preprocess::Polarity::Bright);
    assert!(!s.fit_model);
    assert_eq!(s.coarsen, rims::locate::Coarsen::Factor(2));
    let p = Pipeline::parse(Path::new("p.toml"), PIPE).unwrap();
    assert_eq!(p.locate, d);
    assert_eq!(p.locate.preprocess, PreprocessSettings::default());
}

#[test]
fn link_flags_and_keys_share_the_library_defaults() {
    let base = ["p.csv", "--out", "t.csv"];
    let reached = walk::<LinkArgs, _>(
        "link",
        &base,
        &LinkParams::default(),
        |a| a.params(),
        &[("method", "--greedy"), ("drift", "--drift / --no-drift"), ("learn", "--no-learn")],
    );
    all_flags_reached::<LinkArgs>("link", &reached, &["out"]);
    assert_eq!(
        parse::<LinkArgs>(&[&base[..], &["--greedy"]].concat()).params().method,
        rims::link::Method::Greedy
    );
    let p = Pipeline::parse(Path::new("p.toml"), PIPE).unwrap();
    assert_eq!(p.link.params(), &LinkParams::default());
}

#[test]
fn profile_and_stats_flags_and_keys_share_the_library_defaults() {
    let base = ["t.csv", "--box", "40,40,48", "--out", "o"];
    let profile =
        walk::<ProfileArgs, _>("profiles", &base, &ProfileParams::default(), |a| a.field.params(), &[]);
    all_flags_reached::<ProfileArgs>("profile", &profile, &["out", "box"]);
    let mut reached = walk::<StatsArgs, _>("stats", &base, &StatsParams::default(), |a| a.params(), &[]);
    reached.extend(profile);
    // The figure flags set the figures' axes and curves, not the statistics.
    let figures = ["no-figures", "height", "amplitude", "theory", "normalisation"];
    all_flags_reached::<StatsArgs>("stats", &reached, &[&["out", "box"][..], &figures[..]].concat());
    let p = Pipeline::parse(Path::new("p.toml"), PIPE).unwrap();
    assert_eq!(p.stats.options(), &StatsParams::default());
    // The default bin is the small diameter on both paths.
    let table =
        rims::Positions::new(vec![rims::Particle::new(0, [1.0, 1.0, 1.0], 4.0, rims::Species::Small)]);
    let cli = parse::<ProfileArgs>(&base).field.settings(&table).unwrap();
    assert_eq!(cli, p.profiles);
    assert_eq!(cli.bin(), 4.0);
}

#[test]
fn fit_flags_and_keys_share_the_library_defaults() {
    let reached = walk::<FitArgs, _>(
        "fit",
        &["profiles.csv"],
        &FitParams::default(),
        |a| a.params(),
        &[
            ("model", "--flux"),
            ("max_iter", "not on the command line: the solver's iteration cap"),
            ("diameters", "--diameters DS,DL, which also sets the default wall margin"),
        ],
    );
    let io = ["json", "diameters", "times", "ratio", "unit", "mean-dz"];
    all_flags_reached::<FitArgs>("fit", &reached, &io);
    // The pipeline knows the diameters, so its default wall margin is 1.5 d_l; `rims fit` gets the
    // same with --diameters.
    let p = Pipeline::parse(Path::new("p.toml"), PIPE).unwrap();
    // It also knows the box, whose cross-section the bootstrap counts the spheres over.
    let cli = parse::<FitArgs>(&["profiles.csv", "--diameters", "4,8", "--cross-section", "1600"]).params();
    assert_eq!(p.fit.params(), &cli);
    assert_eq!(cli.wall_margin, Some(12.0));
    // θ_max: one default for every command that takes it.
    let render = render_args("4,8");
    assert_eq!(render.series.theta_max, FitParams::default().theta_max);
    let solve = parse::<super::solve::SolveArgs>(&[
        "--flux",
        "quadratic",
        "--sr",
        "0.01",
        "--dr",
        "0.001",
        "--phi",
        "0.5",
        "--height",
        "10",
        "--cycles",
        "2",
        "--out",
        "o.csv",
    ]);
    assert_eq!(solve.scale.theta_max, FitParams::default().theta_max);
}

/// `rims render` of a 40 × 40 × 48 mm scene of spheres `diameters` across.
fn render_args(diameters: &str) -> super::render::Args {
    parse(&["o", "--box", "40,40,48", "--voxel", "0.5,0.5,0.5", "--diameters", diameters, "--phi", "0.5"])
}

#[test]
fn render_series_flags_and_keys_share_the_library_defaults() {
    // The series' settings depend on the scene only through d_s (the local-φ kernel's width).
    let render = render_args("3,6");
    let scene = render.settings().unwrap();
    let base = ["--cycles", "3"];
    let d = rims::synth::series::SeriesSettings::for_diameter(3, 3.0);
    let reached = walk::<super::render::SeriesArgs, _>(
        "render",
        &base,
        &d,
        |a| a.settings(&scene).unwrap().unwrap(),
        &[
            ("cycles", "--cycles is the series itself (the base of every case here)"),
            ("theta_max_deg", "--theta-max"),
            ("fov_margin", "--fov-margin (no key when the whole box is in view: checked below)"),
        ],
    );
    all_flags_reached::<super::render::SeriesArgs>("render", &reached, &["diffusion"]);
    // --diffusion D is --rms-step √(6D).
    let a = parse::<super::render::SeriesArgs>(&["--cycles", "3", "--diffusion", "0.06"]);
    assert!((a.settings(&scene).unwrap().unwrap().rms_step - 0.6).abs() < 1e-12);
    let a = parse::<super::render::SeriesArgs>(&["--cycles", "3", "--fov-margin", "2"]);
    assert_eq!(
        a.settings(&scene).unwrap().unwrap(),
        rims::synth::series::SeriesSettings { fov_margin: Some(2.0), ..d }
    );
}
