//! Stack reading and writing: round trips of every on-disk form, natural slice order, experiment
//! folders, and one test per kind of bad input checking that the message names the file and the
//! problem.

use ndarray::Array3;
use rand::{RngExt, SeedableRng};
use rims::io::experiment::{CycleKind, list_cycles, scan_cycles};
use rims::io::stack::{BitDepth, SliceFormat, StackError, read_stack, read_volume, write_slices, write_tiff};
use rims::{Volume, VoxelSize};
use std::fs;
use std::path::{Path, PathBuf};
use tiff::encoder::{TiffEncoder, colortype};

mod common;
use common::claimed_tiff;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rims-io-stack-{}-{name}", std::process::id()));
    let _ = fs::remove_dir_all(&dir);
    fs::create_dir_all(&dir).unwrap();
    dir
}

fn random_volume(shape: (usize, usize, usize), depth: BitDepth, voxel: VoxelSize, seed: u64) -> Volume {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let max = depth.max_value() as u32;
    let data = Array3::from_shape_fn(shape, |_| rng.random_range(0..=max) as f32);
    Volume::new(data, voxel)
}

fn aniso() -> VoxelSize {
    VoxelSize::new(0.2, 0.45, 0.25).unwrap()
}

fn message(e: StackError) -> String {
    e.to_string()
}

fn expect_err(path: &Path) -> String {
    match read_stack(path) {
        Ok(s) => panic!("{} read as a stack of shape {:?}", path.display(), s.data.dim()),
        Err(e) => {
            let m = message(e);
            eprintln!("{m}");
            m
        }
    }
}

/// Write one greyscale PNG page with the image crate (no rims metadata).
fn plain_png8(path: &Path, w: u32, h: u32, value: u8) {
    image::GrayImage::from_pixel(w, h, image::Luma([value])).save(path).unwrap();
}

#[test]
fn multipage_tiff_round_trips_8_and_16_bit() {
    let dir = scratch("tiff-rt");
    for (depth, seed) in [(BitDepth::Eight, 1), (BitDepth::Sixteen, 2)] {
        let vol = random_volume((7, 11, 13), depth, aniso(), seed);
        let path = dir.join(format!("stack{}.tif", depth.bits()));
        write_tiff(&path, &vol, depth).unwrap();
        let stack = read_stack(&path).unwrap();
        assert_eq!(stack.depth, depth);
        assert_eq!(stack.voxel, Some(aniso()));
        assert_eq!(stack.data, vol.data);
        assert_eq!(read_volume(&path, None).unwrap(), vol);
    }
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn slice_folders_round_trip_png_and_tiff() {
    let dir = scratch("slices-rt");
    for format in [SliceFormat::Png, SliceFormat::Tiff] {
        for (depth, seed) in [(BitDepth::Eight, 3), (BitDepth::Sixteen, 4)] {
            let vol = random_volume((12, 9, 6), depth, aniso(), seed);
            let sub = dir.join(format!("{format:?}-{}", depth.bits()));
            let written = write_slices(&sub, &vol, depth, format).unwrap();
            assert_eq!(written.len(), 12);
            assert!(written[0].to_string_lossy().ends_with(&format!("slice_0000.{}", format.extension())));
            let stack = read_stack(&sub).unwrap();
            assert_eq!(stack.depth, depth, "{format:?}");
            assert_eq!(stack.voxel, Some(aniso()), "{format:?}");
            assert_eq!(stack.data, vol.data, "{format:?} {}-bit", depth.bits());
        }
    }
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn slices_are_read_in_natural_order() {
    let dir = scratch("natural");
    // Lexical order would put s10 before s2.
    for k in [1u8, 2, 10, 3] {
        plain_png8(&dir.join(format!("s{k}.png")), 4, 3, k);
    }
    fs::write(dir.join(".DS_Store"), b"junk").unwrap();
    fs::create_dir(dir.join("thumbs")).unwrap();
    let stack = read_stack(&dir).unwrap();
    let firsts: Vec<f32> = (0..4).map(|j| stack.data[[j, 0, 0]]).collect();
    assert_eq!(firsts, vec![1.0, 2.0, 3.0, 10.0]);
    assert_eq!(stack.voxel, None);
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn voxel_size_explicit_wins_then_metadata_then_error() {
    let dir = scratch("voxel");
    let vol = random_volume((2, 3, 4), BitDepth::Eight, aniso(), 5);
    let tagged = dir.join("tagged.tif");
    write_tiff(&tagged, &vol, BitDepth::Eight).unwrap();
    let other = VoxelSize::isotropic(0.1).unwrap();
    assert_eq!(read_volume(&tagged, Some(other)).unwrap().voxel, other);
    assert_eq!(read_volume(&tagged, None).unwrap().voxel, aniso());

    let plain = dir.join("plain");
    fs::create_dir(&plain).unwrap();
    plain_png8(&plain.join("a1.png"), 4, 3, 9);
    let msg = message(read_volume(&plain, None).unwrap_err());
    assert!(msg.contains("plain") && msg.contains("--voxel"), "{msg}");
    assert_eq!(read_volume(&plain, Some(other)).unwrap().voxel, other);
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn missing_path_and_empty_folder() {
    let dir = scratch("missing");
    let msg = expect_err(&dir.join("nope.tif"));
    assert!(msg.contains("nope.tif") && msg.contains("no such file"), "{msg}");
    let empty = dir.join("empty");
    fs::create_dir(&empty).unwrap();
    fs::write(empty.join(".hidden"), b"x").unwrap();
    let msg = expect_err(&empty);
    assert!(msg.contains("empty") && msg.contains("no slice images"), "{msg}");
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn not_an_image() {
    let dir = scratch("notimage");
    let csv = dir.join("positions.csv");
    fs::write(&csv, "frame,x,y,z\n0,1,2,3\n").unwrap();
    let msg = expect_err(&csv);
    assert!(msg.contains("positions.csv") && msg.contains("not an image"), "{msg}");

    let folder = dir.join("slices");
    fs::create_dir(&folder).unwrap();
    plain_png8(&folder.join("s1.png"), 4, 3, 1);
    fs::write(folder.join("notes.txt"), "scan notes").unwrap();
    let msg = expect_err(&folder);
    assert!(msg.contains("notes.txt") && msg.contains("not an image"), "{msg}");
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn truncated_and_corrupt_tiff() {
    let dir = scratch("bad-tiff");
    let vol = random_volume((6, 20, 30), BitDepth::Sixteen, aniso(), 6);
    let good = dir.join("good.tif");
    write_tiff(&good, &vol, BitDepth::Sixteen).unwrap();
    let bytes = fs::read(&good).unwrap();

    let half = dir.join("half.tif");
    fs::write(&half, &bytes[..bytes.len() / 2]).unwrap();
    let msg = expect_err(&half);
    assert!(msg.contains("half.tif") && msg.contains("truncated TIFF"), "{msg}");

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let garbage: Vec<u8> = (0..4096).map(|_| rng.random::<u8>()).collect();
    let junk = dir.join("junk.tif");
    fs::write(&junk, &garbage).unwrap();
    let msg = expect_err(&junk);
    assert!(msg.contains("junk.tif") && msg.contains("corrupt TIFF"), "{msg}");

    // A valid header followed by garbage: the first directory points nowhere sensible.
    let mut header_junk = bytes[..8].to_vec();
    header_junk.extend_from_slice(&garbage);
    let hj = dir.join("header_junk.tif");
    fs::write(&hj, &header_junk).unwrap();
    let msg = expect_err(&hj);
    assert!(
        msg.contains("header_junk.tif") && (msg.contains("corrupt TIFF") || msg.contains("truncated TIFF")),
        "{msg}"
    );

    let empty = dir.join("empty.tif");
    fs::write(&empty, b"").unwrap();
    let msg = expect_err(&empty);
    assert!(msg.contains("empty.tif") && msg.contains("truncated TIFF"), "{msg}");
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn truncated_and_corrupt_png_slices() {
    let dir = scratch("bad-png");
    let vol = random_volume((3, 40, 50), BitDepth::Eight, aniso(), 8);
    let folder = dir.join("slices");
    let paths = write_slices(&folder, &vol, BitDepth::Eight, SliceFormat::Png).unwrap();
    let bytes = fs::read(&paths[1]).unwrap();
    fs::write(&paths[1], &bytes[..bytes.len() / 2]).unwrap();
    let msg = expect_err(&folder);
    assert!(msg.contains("slice_0001.png") && msg.contains("truncated PNG"), "{msg}");

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let garbage: Vec<u8> = (0..2000).map(|_| rng.random::<u8>()).collect();
    fs::write(&paths[1], &garbage).unwrap();
    let msg = expect_err(&folder);
    assert!(msg.contains("slice_0001.png") && msg.contains("corrupt PNG"), "{msg}");

    // A good signature with a garbage body.
    let mut sig_junk = bytes[..8].to_vec();
    sig_junk.extend_from_slice(&garbage);
    fs::write(&paths[1], &sig_junk).unwrap();
    let msg = expect_err(&folder);
    assert!(msg.contains("slice_0001.png") && msg.contains("corrupt PNG"), "{msg}");
    // The decoder's own error is kept as the source, and is what the message ends with.
    let e = read_stack(&folder).unwrap_err();
    let source = std::error::Error::source(&e).expect("the decoder's error");
    assert!(msg.ends_with(&source.to_string()), "{msg}");
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn slices_of_mixed_size() {
    let dir = scratch("mixed-size");
    plain_png8(&dir.join("s1.png"), 4, 3, 1);
    plain_png8(&dir.join("s2.png"), 4, 3, 1);
    plain_png8(&dir.join("s3.png"), 5, 3, 1);
    let msg = expect_err(&dir);
    assert!(
        msg.contains("s3.png") && msg.contains("5×3") && msg.contains("4×3") && msg.contains("same size"),
        "{msg}"
    );

    // Pages of different size inside one multi-page TIFF.
    let path = dir.join("pages.tif");
    let mut enc = TiffEncoder::new(fs::File::create(&path).unwrap()).unwrap();
    enc.write_image::<colortype::Gray8>(4, 3, &[0u8; 12]).unwrap();
    enc.write_image::<colortype::Gray8>(4, 2, &[0u8; 8]).unwrap();
    drop(enc);
    let msg = expect_err(&path);
    assert!(msg.contains("pages.tif") && msg.contains("page 2") && msg.contains("same size"), "{msg}");
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn slices_of_mixed_bit_depth() {
    let dir = scratch("mixed-depth");
    plain_png8(&dir.join("s1.png"), 4, 3, 1);
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(4, 3, image::Luma([300]))
        .save(dir.join("s2.png"))
        .unwrap();
    let msg = expect_err(&dir);
    assert!(msg.contains("s2.png") && msg.contains("16-bit") && msg.contains("same bit depth"), "{msg}");

    let path = dir.join("pages.tif");
    let mut enc = TiffEncoder::new(fs::File::create(&path).unwrap()).unwrap();
    enc.write_image::<colortype::Gray16>(4, 3, &[0u16; 12]).unwrap();
    enc.write_image::<colortype::Gray8>(4, 3, &[0u8; 12]).unwrap();
    drop(enc);
    let msg = expect_err(&path);
    assert!(
        msg.contains("pages.tif (page 2)") && msg.contains("8-bit") && msg.contains("same bit depth"),
        "{msg}"
    );
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn colour_images_are_refused() {
    let dir = scratch("colour");
    let png = dir.join("rgb.png");
    image::RgbImage::from_pixel(4, 3, image::Rgb([1, 2, 3])).save(&png).unwrap();
    let msg = expect_err(&png);
    assert!(msg.contains("rgb.png") && msg.contains("colour") && msg.contains("RGB"), "{msg}");

    let tif = dir.join("rgb.tif");
    let mut enc = TiffEncoder::new(fs::File::create(&tif).unwrap()).unwrap();
    enc.write_image::<colortype::RGB8>(4, 3, &[7u8; 36]).unwrap();
    drop(enc);
    let msg = expect_err(&tif);
    assert!(msg.contains("rgb.tif") && msg.contains("colour") && msg.contains("RGB"), "{msg}");
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn float_tiff_is_an_unsupported_depth() {
    let dir = scratch("float");
    let tif = dir.join("float32.tif");
    let mut enc = TiffEncoder::new(fs::File::create(&tif).unwrap()).unwrap();
    enc.write_image::<colortype::Gray32Float>(4, 3, &[0.5f32; 12]).unwrap();
    drop(enc);
    let msg = expect_err(&tif);
    assert!(
        msg.contains("float32.tif") && msg.contains("unsupported bit depth") && msg.contains("32-bit"),
        "{msg}"
    );

    let tif = dir.join("gray32.tif");
    let mut enc = TiffEncoder::new(fs::File::create(&tif).unwrap()).unwrap();
    enc.write_image::<colortype::Gray32>(4, 3, &[5u32; 12]).unwrap();
    drop(enc);
    let msg = expect_err(&tif);
    assert!(msg.contains("gray32.tif") && msg.contains("unsupported bit depth"), "{msg}");
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn experiment_cycles_in_order_and_gaps_named() {
    let dir = scratch("experiment");
    let vol = random_volume((2, 3, 4), BitDepth::Eight, aniso(), 10);
    for k in [0, 1, 2, 10] {
        write_tiff(&dir.join(format!("cycle_{k}.tif")), &vol, BitDepth::Eight).unwrap();
    }
    write_slices(&dir.join("cycle_3"), &vol, BitDepth::Eight, SliceFormat::Png).unwrap();
    fs::write(dir.join("pipeline.toml"), "").unwrap();
    let scan = scan_cycles(&dir).unwrap();
    let got: Vec<u64> = scan.cycles.iter().map(|c| c.cycle).collect();
    assert_eq!(got, vec![0, 1, 2, 3, 10]);
    assert_eq!(scan.cycles[3].kind, CycleKind::Folder);
    assert_eq!(scan.missing, vec![4, 5, 6, 7, 8, 9]);
    let msg = message(list_cycles(&dir).unwrap_err());
    assert!(
        msg.contains("experiment") && msg.contains("cycle 4 is missing") && msg.contains("cycle_10"),
        "{msg}"
    );
    assert!(matches!(list_cycles(&dir), Err(StackError::MissingCycle { missing: 4, .. })));

    for k in 4..10 {
        write_tiff(&dir.join(format!("cycle_{k:03}.tif")), &vol, BitDepth::Eight).unwrap();
    }
    let cycles = list_cycles(&dir).unwrap();
    assert_eq!(cycles.len(), 11);
    assert!(cycles.iter().enumerate().all(|(i, c)| c.cycle == i as u64));
    for c in &cycles {
        assert_eq!(read_stack(&c.path).unwrap().data, vol.data);
    }

    write_tiff(&dir.join("cycle_0004.tif"), &vol, BitDepth::Eight).unwrap();
    let msg = message(list_cycles(&dir).unwrap_err());
    assert!(
        msg.contains("cycle_004.tif") && msg.contains("cycle_0004.tif") && msg.contains("cycle 4"),
        "{msg}"
    );
    fs::remove_file(dir.join("cycle_0004.tif")).unwrap();

    write_tiff(&dir.join("final.tif"), &vol, BitDepth::Eight).unwrap();
    let msg = message(list_cycles(&dir).unwrap_err());
    assert!(msg.contains("final.tif") && msg.contains("no cycle number"), "{msg}");
    fs::remove_dir_all(&dir).unwrap();

    let empty = scratch("experiment-empty");
    let msg = message(list_cycles(&empty).unwrap_err());
    assert!(msg.contains("no stacks"), "{msg}");
    fs::remove_dir_all(&empty).unwrap();
}

/// Read speed of a 20 M-voxel 8-bit multi-page TIFF. Not a timing assertion: run with
/// `cargo test --release --test io_stack -- --ignored --nocapture read_speed`.
#[test]
#[ignore]
fn read_speed() {
    let dir = scratch("speed");
    let voxel = VoxelSize::isotropic(0.2).unwrap();
    let vol = random_volume((185, 435, 255), BitDepth::Eight, voxel, 11);
    let path = dir.join("big.tif");
    write_tiff(&path, &vol, BitDepth::Eight).unwrap();
    let mb = fs::metadata(&path).unwrap().len() as f64 / 1e6;
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let t = std::time::Instant::now();
        let stack = read_stack(&path).unwrap();
        best = best.min(t.elapsed().as_secs_f64());
        assert_eq!(stack.data.dim(), (185, 435, 255));
    }
    let slices = dir.join("slices");
    write_slices(&slices, &vol, BitDepth::Eight, SliceFormat::Tiff).unwrap();
    let t = std::time::Instant::now();
    let folder = read_stack(&slices).unwrap();
    let t_folder = t.elapsed().as_secs_f64();
    assert_eq!(folder.data, vol.data);
    println!(
        "multi-page TIFF: {mb:.1} MB in {:.3} s = {:.0} MB/s; TIFF slice folder: {:.3} s = {:.0} MB/s",
        best,
        mb / best,
        t_folder,
        mb / t_folder
    );
    fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_header_claiming_more_than_the_file_holds_is_refused_before_allocating() {
    let dir = scratch("bomb");
    // 10¹⁰ pixels claimed, uncompressed, in a file of ~100 bytes: would need 40 GB as f32.
    let bomb = dir.join("bomb.tif");
    fs::write(&bomb, claimed_tiff(100_000, 100_000, 1, 200, 4_000_000_000)).unwrap();
    let msg = expect_err(&bomb);
    assert!(
        msg.contains("bomb.tif") && msg.contains("truncated TIFF") && msg.contains("past the end"),
        "{msg}"
    );
    // The strip's count fits the file but not the page.
    let short = dir.join("short.tif");
    fs::write(&short, claimed_tiff(100_000, 100_000, 1, 8, 50)).unwrap();
    let msg = expect_err(&short);
    assert!(msg.contains("short.tif") && msg.contains("truncated TIFF") && msg.contains("needs"), "{msg}");
    // Deflate-compressed: 10¹⁰ pixels from 50 stored bytes is no real compression.
    let packed = dir.join("packed.tif");
    fs::write(&packed, claimed_tiff(100_000, 100_000, 8, 8, 50)).unwrap();
    let msg = expect_err(&packed);
    assert!(
        msg.contains("packed.tif") && msg.contains("corrupt TIFF") && msg.contains("compression"),
        "{msg}"
    );
}

/// A multi-page 8-bit TIFF whose every page carries `description` and (when given) ImageJ's
/// X/YResolution in pixels per unit; page `p` is filled with grey level `p`.
fn described_tiff(path: &Path, pages: usize, w: u32, h: u32, description: &str, res: Option<(u32, u32)>) {
    use tiff::encoder::Rational;
    use tiff::tags::{ResolutionUnit, Tag};
    let mut enc = TiffEncoder::new(fs::File::create(path).unwrap()).unwrap();
    for p in 0..pages {
        let mut img = enc.new_image::<colortype::Gray8>(w, h).unwrap();
        if p == 0 {
            img.encoder().write_tag(Tag::ImageDescription, description).unwrap();
        }
        if let Some((x, y)) = res {
            img.resolution(ResolutionUnit::None, Rational { n: x, d: 1 });
            img.y_resolution(Rational { n: y, d: 1 });
        }
        img.write_data(&vec![p as u8; (w * h) as usize]).unwrap();
    }
}

#[test]
fn imagej_hyperstacks_give_their_voxel_size_and_one_channel_at_a_time() {
    use rims::io::stack::{ReadOptions, read_stack_with};
    let dir = scratch("imagej");
    // Two channels × 3 slices, as Fiji saves them (channel fastest); 5 and 4 pixels per mm, i.e.
    // 0.2 mm pixels in x, 0.25 mm in z, slices 0.3 mm apart.
    let two = dir.join("two.tif");
    let desc = "ImageJ=1.54f\nimages=6\nchannels=2\nslices=3\nhyperstack=true\nmode=composite\nunit=mm\nspacing=0.3\nloop=false\n";
    described_tiff(&two, 6, 5, 4, desc, Some((5, 4)));
    let msg = expect_err(&two);
    assert!(msg.contains("two.tif") && msg.contains("2 channels") && msg.contains("--channel"), "{msg}");
    let opts = ReadOptions { channel: Some(2), ..ReadOptions::default() };
    let s = read_stack_with(&two, &opts).unwrap();
    assert_eq!(s.data.dim(), (3, 4, 5));
    let firsts: Vec<f32> = (0..3).map(|j| s.data[[j, 0, 0]]).collect();
    assert_eq!(firsts, [1.0, 3.0, 5.0], "channel 2 is pages 2, 4, 6");
    assert_eq!((s.channel, s.voxel_from), (Some((2, 2)), Some("ImageJ")));
    let v = s.voxel.unwrap().xyz();
    assert!((v[0] - 0.2).abs() < 1e-12 && (v[1] - 0.3).abs() < 1e-12 && (v[2] - 0.25).abs() < 1e-12, "{v:?}");
    let bad = ReadOptions { channel: Some(3), ..ReadOptions::default() };
    let msg = read_stack_with(&two, &bad).unwrap_err().to_string();
    assert!(msg.contains("--channel 3") && msg.contains("2 channel"), "{msg}");

    // Micrometres (10 pixels per µm), one channel: read as it is, the voxel converted to mm.
    let um = dir.join("um.tif");
    described_tiff(
        &um,
        2,
        3,
        3,
        "ImageJ=1.54f\nimages=2\nslices=2\nunit=micron\nspacing=500\n",
        Some((10, 10)),
    );
    let s = read_stack(&um).unwrap();
    let v = s.voxel.unwrap().xyz();
    assert!(
        (v[0] - 1e-4).abs() < 1e-15 && (v[1] - 0.5).abs() < 1e-12 && (v[2] - 1e-4).abs() < 1e-15,
        "{v:?}"
    );
    // An explicit --voxel still wins.
    let given = VoxelSize::new(1.0, 1.0, 1.0).unwrap();
    assert_eq!(read_volume(&um, Some(given)).unwrap().voxel, given);

    // Time frames are separate scans: refused with what to do.
    let frames = dir.join("frames.tif");
    described_tiff(&frames, 4, 3, 3, "ImageJ=1.54f\nimages=4\nslices=2\nframes=2\n", None);
    let msg = expect_err(&frames);
    assert!(msg.contains("2 time frames") && msg.contains("one scan per file"), "{msg}");
    // Pages that disagree with the dimensions: refused, not guessed.
    let short = dir.join("short.tif");
    described_tiff(&short, 5, 3, 3, "ImageJ=1.54f\nimages=6\nchannels=2\nslices=3\n", None);
    let opts = ReadOptions { channel: Some(1), ..ReadOptions::default() };
    let msg = read_stack_with(&short, &opts).unwrap_err().to_string();
    assert!(msg.contains("6 pages") && msg.contains("has 5"), "{msg}");
}

#[test]
fn ome_tiff_gives_its_physical_sizes_and_dimension_order() {
    use rims::io::stack::{ReadOptions, read_stack_with};
    let dir = scratch("ome");
    let path = dir.join("scan.ome.tif");
    // Z-major pages (XYZCT): pages 0–2 are channel 1, 3–5 channel 2. Sizes in µm (OME's default)
    // and one in mm.
    let xml = r#"<?xml version="1.0" encoding="UTF-8"?><OME xmlns="http://www.openmicroscopy.org/Schemas/OME/2016-06"><Image ID="Image:0"><Pixels ID="Pixels:0" DimensionOrder="XYZCT" Type="uint8" SizeX="4" SizeY="3" SizeZ="3" SizeC="2" SizeT="1" PhysicalSizeX="200" PhysicalSizeY="250.0" PhysicalSizeZ="0.4" PhysicalSizeZUnit="mm"><TiffData/></Pixels></Image></OME>"#;
    described_tiff(&path, 6, 4, 3, xml, None);
    let msg = expect_err(&path);
    assert!(msg.contains("OME hyperstack with 2 channels"), "{msg}");
    let s = read_stack_with(&path, &ReadOptions { channel: Some(2), ..ReadOptions::default() }).unwrap();
    let firsts: Vec<f32> = (0..3).map(|j| s.data[[j, 0, 0]]).collect();
    assert_eq!(firsts, [3.0, 4.0, 5.0]);
    let v = s.voxel.unwrap().xyz();
    assert!((v[0] - 0.2).abs() < 1e-12 && (v[1] - 0.4).abs() < 1e-12 && (v[2] - 0.25).abs() < 1e-12, "{v:?}");
    assert_eq!(s.voxel_from, Some("OME"));
}

#[test]
fn a_stack_bigger_than_the_memory_budget_is_refused_naming_the_flag() {
    use rims::io::stack::{ReadOptions, read_stack_with};
    let dir = scratch("budget");
    let v = random_volume((20, 30, 40), BitDepth::Eight, aniso(), 3);
    let tif = dir.join("s.tif");
    write_tiff(&tif, &v, BitDepth::Eight).unwrap();
    write_slices(&dir.join("slices"), &v, BitDepth::Sixteen, SliceFormat::Png).unwrap();
    // 24 000 voxels × 4 B = 96 000 B; a 64 kB budget holds neither form, 1 MB both.
    let small = ReadOptions { memory_gb: 64e3 / (1u64 << 30) as f64, ..ReadOptions::default() };
    for path in [tif.clone(), dir.join("slices")] {
        let msg = read_stack_with(&path, &small).unwrap_err().to_string();
        assert!(msg.contains("memory budget") && msg.contains("--memory-gb"), "{msg}");
    }
    let enough = ReadOptions { memory_gb: 1e6 / (1u64 << 30) as f64, ..ReadOptions::default() };
    assert_eq!(read_stack_with(&tif, &enough).unwrap().data, v.data);
    assert!(ReadOptions { memory_gb: 0.0, ..ReadOptions::default() }.validate().is_err());
}
