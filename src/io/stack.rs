//! Stacks on disk: multi-page TIFF (one page per slice, 8- or 16-bit greyscale) and folders of
//! single-slice images (TIFF or PNG) in natural file-name order.
//!
//! rims records the voxel size in each page's ImageDescription (TIFF) or `Description` tEXt chunk
//! (PNG) as `rims voxel_mm=DX,DY,DZ`, so a stack written by `rims render` carries its own geometry.
//! Stacks saved by ImageJ/Fiji or as OME-TIFF bring their voxel size and dimensions too
//! ([`crate::io::metadata`]): a multi-channel file is read one chosen channel at a time, never as
//! interleaved slices. Grey levels are read as they are stored (0–255 or 0–65535), as `f32`, within
//! a memory budget checked before anything is allocated ([`ReadOptions`]).

use crate::geometry::VoxelSize;
use crate::io::atomic::write_atomic;
use crate::io::metadata::{Hyperstack, parse_imagej, parse_ome};
use crate::volume::Volume;
use ndarray::Array3;
use rayon::prelude::*;
use std::cmp::Ordering;
use std::fs::File;
use std::io::{self, BufReader, Read};
use std::ops::Range;
use std::path::{Path, PathBuf};
use tiff::ColorType;
use tiff::decoder::{Decoder, DecodingResult, Limits};
use tiff::encoder::{TiffEncoder, colortype};
use tiff::tags::Tag;

/// Grey levels per voxel on disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum BitDepth {
    #[serde(rename = "8")]
    Eight,
    #[serde(rename = "16")]
    Sixteen,
}

impl BitDepth {
    /// Largest grey level.
    pub fn max_value(&self) -> f32 {
        match self {
            BitDepth::Eight => 255.0,
            BitDepth::Sixteen => 65535.0,
        }
    }
    pub fn bits(&self) -> u8 {
        match self {
            BitDepth::Eight => 8,
            BitDepth::Sixteen => 16,
        }
    }
}

/// File format of the slices written by [`write_slices`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SliceFormat {
    Png,
    Tiff,
}

impl SliceFormat {
    pub fn extension(&self) -> &'static str {
        match self {
            SliceFormat::Png => "png",
            SliceFormat::Tiff => "tif",
        }
    }
}

/// Errors reading or writing stacks: each names the file (or folder) at fault and the problem.
/// Pages are counted from 1 in messages.
#[derive(Debug, thiserror::Error)]
pub enum StackError {
    #[error("{}: cannot write stack: {source}", path.display())]
    Write { path: PathBuf, source: io::Error },
    #[error("{}: no such file or folder", path.display())]
    Missing { path: PathBuf },
    #[error("{}: cannot read: {source}", path.display())]
    Read { path: PathBuf, source: io::Error },
    #[error("{}: folder holds no slice images (.tif, .tiff or .png)", path.display())]
    EmptyFolder { path: PathBuf },
    #[error("{}: not an image: {reason}", path.display())]
    NotImage { path: PathBuf, reason: String },
    #[error("{}{}: truncated {format} file: {detail}", path.display(), page_note(*page))]
    Truncated { path: PathBuf, format: &'static str, page: Option<usize>, detail: String },
    #[error("{}{}: corrupt {format} file: {detail}", path.display(), page_note(*page))]
    Corrupt { path: PathBuf, format: &'static str, page: Option<usize>, detail: String },
    /// [`StackError::Corrupt`] with the decoder's own error (TIFF, PNG, or pixels that do not fill
    /// the stack's shape).
    #[error("{}{}: corrupt {format} file: {source}", path.display(), page_note(*page))]
    Undecodable {
        path: PathBuf,
        format: &'static str,
        page: Option<usize>,
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// [`StackError::Truncated`] as the decoder reported it.
    #[error("{}{}: truncated {format} file: {source}", path.display(), page_note(*page))]
    EndsEarly {
        path: PathBuf,
        format: &'static str,
        page: Option<usize>,
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error(
        "{}{}: slice is {}×{} pixels but the first slice ({}) is {}×{}: all slices of a stack must have the same size",
        path.display(), page_note(*page), found.0, found.1, reference.display(), expected.0, expected.1
    )]
    MixedSize {
        path: PathBuf,
        page: Option<usize>,
        found: (u32, u32),
        reference: PathBuf,
        expected: (u32, u32),
    },
    #[error(
        "{}{}: slice is {found}-bit but the first slice ({}) is {expected}-bit: all slices of a stack must have the same bit depth",
        path.display(), page_note(*page), reference.display()
    )]
    MixedDepth { path: PathBuf, page: Option<usize>, found: u8, reference: PathBuf, expected: u8 },
    #[error("{}{}: colour image ({kind}): only greyscale stacks are supported", path.display(), page_note(*page))]
    Colour { path: PathBuf, page: Option<usize>, kind: String },
    #[error(
        "{}{}: unsupported bit depth ({detail}): only 8- or 16-bit unsigned greyscale is supported",
        path.display(), page_note(*page)
    )]
    UnsupportedDepth { path: PathBuf, page: Option<usize>, detail: String },
    /// [`StackError::UnsupportedDepth`] as the TIFF decoder reported it.
    #[error(
        "{}{}: unsupported bit depth ({source}): only 8- or 16-bit unsigned greyscale is supported",
        path.display(), page_note(*page)
    )]
    UnsupportedTiff { path: PathBuf, page: Option<usize>, source: tiff::TiffUnsupportedError },
    #[error("{}: a slice file must hold one page, found more", path.display())]
    MultiPageSlice { path: PathBuf },
    #[error(
        "{}: no voxel size in the file metadata (no rims, ImageJ or OME calibration): pass --voxel DX,DY,DZ",
        path.display()
    )]
    NoVoxelSize { path: PathBuf },
    #[error(
        "{}: cycle {missing} is missing (cycles {first} to {last} present around it; next is {})",
        dir.display(), next.display()
    )]
    MissingCycle { dir: PathBuf, missing: u64, first: u64, last: u64, next: PathBuf },
    #[error("{}: no cycle number in the name (an experiment's stacks need one, e.g. cycle_003.tif)", path.display())]
    NoCycleNumber { path: PathBuf },
    #[error(
        "{}: the stack needs at least {} ({} B per voxel{}), more than the memory budget of {}: \
         raise it with --memory-gb GIB, or crop the stack",
        path.display(), size(*needed), bytes_per_voxel, if *bytes_per_voxel > 4.0 { " to read and locate" } else { " as 32-bit grey levels" }, size(*budget)
    )]
    OverBudget { path: PathBuf, needed: u64, budget: u64, bytes_per_voxel: f64 },
    #[error(
        "{}: {software} hyperstack with {channels} channels: choose one with --channel N (1 to {channels})",
        path.display()
    )]
    MultiChannel { path: PathBuf, software: &'static str, channels: usize },
    #[error("{}: --channel {channel} asked for, but the stack has {channels} channel(s)", path.display())]
    NoSuchChannel { path: PathBuf, channel: usize, channels: usize },
    #[error(
        "{}: {software} hyperstack with {frames} time frames: rims reads one scan per file; save each \
         frame as its own stack (e.g. cycle_001.tif, cycle_002.tif, …)",
        path.display()
    )]
    MultiFrame { path: PathBuf, software: &'static str, frames: usize },
    #[error(
        "{}: {software} hyperstack says {expected} pages ({channels} channels × {slices} slices × {frames} frames), \
         the file has {found}",
        path.display()
    )]
    PageCount {
        path: PathBuf,
        software: &'static str,
        expected: usize,
        found: usize,
        channels: usize,
        slices: usize,
        frames: usize,
    },
    #[error("{} and {}: both are cycle {cycle}", first.display(), second.display())]
    DuplicateCycle { first: PathBuf, second: PathBuf, cycle: u64 },
    #[error("{}: experiment folder holds no stacks (TIFF files or folders of slices)", path.display())]
    EmptyExperiment { path: PathBuf },
    #[error("{}: slices {start} to {end} asked for, but the stack has {slices}", path.display())]
    SliceRange { path: PathBuf, start: usize, end: usize, slices: usize },
    #[error("{}: slices {start} to {end} asked for: no slice", path.display())]
    EmptyRange { path: PathBuf, start: usize, end: usize },
}

fn page_note(page: Option<usize>) -> String {
    page.map(|p| format!(" (page {})", p + 1)).unwrap_or_default()
}

/// Bytes in a GiB (memory budgets are given in GiB).
pub const GIB: f64 = 1024.0 * 1024.0 * 1024.0;

/// A size in GiB, or MiB below a tenth of one.
pub fn size(bytes: u64) -> String {
    let gib = bytes as f64 / GIB;
    if gib >= 0.1 { format!("{gib:.2} GiB") } else { format!("{:.2} MiB", gib * 1024.0) }
}

/// A stack as read: raw grey levels indexed `(slice j, row k, column i)`, the stored bit depth and
/// the voxel size if the file recorded one.
#[derive(Debug, Clone, PartialEq)]
pub struct Stack {
    pub data: Array3<f32>,
    pub depth: BitDepth,
    pub voxel: Option<VoxelSize>,
    /// Which metadata gave the voxel size: "rims", "ImageJ" or "OME".
    pub voxel_from: Option<&'static str>,
    /// The channel read (1-based) and how many the file holds, for multi-channel hyperstacks.
    pub channel: Option<(usize, usize)>,
}

/// How a stack is read: the memory it may take and, for multi-channel files, which channel.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReadOptions {
    /// Most memory (GiB) the grey levels of one stack may take; checked against the declared size
    /// before anything is allocated.
    pub memory_gb: f64,
    /// The channel (1-based) of a multi-channel ImageJ or OME stack.
    pub channel: Option<usize>,
    /// Working memory per voxel the budget must hold: 4 (the grey levels as f32) to read; the
    /// caller that locates sets [`LOCATE_BYTES_PER_VOXEL`].
    pub bytes_per_voxel: f64,
}

/// Peak working memory of locate per voxel, the volume included: measured 5.6–6.0 B/voxel on the
/// 20.5 M-voxel paper-scale scans and 8.4 on the dy = 2·dx one (README, speed of the exact model),
/// rounded up.
pub const LOCATE_BYTES_PER_VOXEL: f64 = 10.0;

impl Default for ReadOptions {
    /// Budget: three quarters of this machine's memory, or of the cgroup's limit (16 GiB where
    /// neither can be read), so a
    /// stack that cannot fit is refused with a message instead of ending in an out-of-memory abort.
    fn default() -> Self {
        let total = physical_memory().map_or(16.0, |b| b as f64 / GIB);
        Self { memory_gb: total * 0.75, channel: None, bytes_per_voxel: 4.0 }
    }
}

impl ReadOptions {
    /// The defaults with the budget (GiB) and channel a caller was given, validated.
    pub fn new(memory_gb: Option<f64>, channel: Option<usize>) -> Result<Self, crate::settings::Invalid> {
        let d = Self::default();
        let opts = Self { memory_gb: memory_gb.unwrap_or(d.memory_gb), channel: channel.or(d.channel), ..d };
        opts.validate()?;
        Ok(opts)
    }

    /// The same options for a caller that locates what it reads: the budget must hold locate's
    /// working memory, not just the grey levels.
    pub fn for_locate(self) -> Self {
        Self { bytes_per_voxel: LOCATE_BYTES_PER_VOXEL, ..self }
    }

    /// The budget in bytes.
    pub fn memory_budget(&self) -> u64 {
        (self.memory_gb * GIB) as u64
    }

    pub fn validate(&self) -> Result<(), crate::settings::Invalid> {
        crate::settings::positive("memory_gb", self.memory_gb)?;
        crate::settings::positive("bytes_per_voxel", self.bytes_per_voxel)?;
        if let Some(c) = self.channel {
            crate::settings::at_least("channel", c, 1)?;
        }
        Ok(())
    }
}

/// Memory this process may use (bytes): the machine's (/proc/meminfo on Linux), or less when a
/// cgroup (a Slurm job's `--mem`, a container) limits it.
fn physical_memory() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    let cgroup = ["/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"]
        .iter()
        .filter_map(|f| std::fs::read_to_string(f).ok()?.trim().parse::<u64>().ok())
        .min();
    Some(cgroup.map_or(kib * 1024, |c| c.min(kib * 1024)))
}

fn check_budget(path: &Path, voxels: u128, opts: &ReadOptions) -> Result<(), StackError> {
    let needed = (voxels as f64 * opts.bytes_per_voxel.max(4.0)) as u128;
    if needed > u128::from(opts.memory_budget()) {
        return Err(StackError::OverBudget {
            path: path.to_path_buf(),
            needed: u64::try_from(needed).unwrap_or(u64::MAX),
            budget: opts.memory_budget(),
            bytes_per_voxel: opts.bytes_per_voxel.max(4.0),
        });
    }
    Ok(())
}

/// The ImageDescription text that records a voxel size.
pub fn voxel_description(voxel: VoxelSize) -> String {
    format!("rims voxel_mm={},{},{}", voxel.dx(), voxel.dy(), voxel.dz())
}

/// Parse a voxel size from an ImageDescription written by [`voxel_description`].
pub fn parse_voxel_description(text: &str) -> Option<VoxelSize> {
    let rest = text.split("voxel_mm=").nth(1)?;
    let token = rest.split_whitespace().next()?;
    token.parse().ok()
}

/// Compare file names in natural order: runs of digits compare as numbers (`s2` < `s10`), the rest
/// character by character; ties (e.g. `s01` vs `s1`) fall back to plain string order.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (mut x, mut y) = (a.as_bytes(), b.as_bytes());
    loop {
        match (x.first(), y.first()) {
            (None, None) => return a.cmp(b),
            (None, Some(_)) => return Ordering::Less,
            (Some(_), None) => return Ordering::Greater,
            (Some(c), Some(d)) if c.is_ascii_digit() && d.is_ascii_digit() => {
                let run = |s: &[u8]| s.iter().take_while(|c| c.is_ascii_digit()).count();
                let (nx, ny) = (run(x), run(y));
                let strip = |s: &'_ [u8]| -> usize { s.iter().take_while(|&&c| c == b'0').count() };
                let (dx, dy) = (&x[..nx], &y[..ny]);
                let (tx, ty) = (&dx[strip(dx).min(nx)..], &dy[strip(dy).min(ny)..]);
                let ord = tx.len().cmp(&ty.len()).then_with(|| tx.cmp(ty));
                if ord != Ordering::Equal {
                    return ord;
                }
                x = &x[nx..];
                y = &y[ny..];
            }
            (Some(c), Some(d)) => {
                if c != d {
                    return c.cmp(d);
                }
                x = &x[1..];
                y = &y[1..];
            }
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Format {
    Tiff,
    Png,
}

impl Format {
    fn name(&self) -> &'static str {
        match self {
            Format::Tiff => "TIFF",
            Format::Png => "PNG",
        }
    }
}

fn has_image_extension(path: &Path) -> bool {
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase());
    matches!(ext.as_deref(), Some("tif" | "tiff" | "png"))
}

/// Tell TIFF from PNG by the magic bytes; a file with an image extension but neither header is
/// corrupt, anything else is not an image.
fn sniff(path: &Path) -> Result<Format, StackError> {
    let mut head = [0u8; 8];
    let mut file = File::open(path).map_err(|e| open_error(path, e))?;
    let mut n = 0;
    while n < head.len() {
        match file.read(&mut head[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(source) => return Err(StackError::Read { path: path.to_path_buf(), source }),
        }
    }
    let head = &head[..n];
    if head.starts_with(b"II*\0") || head.starts_with(b"MM\0*") || head.starts_with(b"II+\0") {
        return Ok(Format::Tiff);
    }
    if head.starts_with(b"\x89PNG\r\n\x1a\n") {
        return Ok(Format::Png);
    }
    if has_image_extension(path) {
        let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
        let format = if ext == "png" { "PNG" } else { "TIFF" };
        if n == 0 {
            return Err(StackError::Truncated {
                path: path.to_path_buf(),
                format,
                page: None,
                detail: "file is empty".into(),
            });
        }
        return Err(StackError::Corrupt {
            path: path.to_path_buf(),
            format,
            page: None,
            detail: format!("no {format} header (the first bytes are not a {format} signature)"),
        });
    }
    Err(StackError::NotImage {
        path: path.to_path_buf(),
        reason: "neither a TIFF nor a PNG file (expected a multi-page TIFF or a folder of slices)".into(),
    })
}

fn open_error(path: &Path, source: io::Error) -> StackError {
    if source.kind() == io::ErrorKind::NotFound {
        StackError::Missing { path: path.to_path_buf() }
    } else {
        StackError::Read { path: path.to_path_buf(), source }
    }
}

fn tiff_error(path: &Path, page: Option<usize>, e: tiff::TiffError) -> StackError {
    let path = path.to_path_buf();
    match e {
        tiff::TiffError::IoError(source) if source.kind() == io::ErrorKind::UnexpectedEof => {
            StackError::Truncated {
                path,
                format: "TIFF",
                page,
                detail: "the file ends before its data does".into(),
            }
        }
        tiff::TiffError::IoError(source) => StackError::Read { path, source },
        tiff::TiffError::UnsupportedError(source) => StackError::UnsupportedTiff { path, page, source },
        other => StackError::Undecodable { path, format: "TIFF", page, source: Box::new(other) },
    }
}

/// Size and depth of one slice, checked to be 8/16-bit greyscale.
#[derive(Debug, Clone, Copy)]
struct SliceInfo {
    width: u32,
    height: u32,
    depth: BitDepth,
}

fn depth_of_bits(path: &Path, page: Option<usize>, bits: u8, what: &str) -> Result<BitDepth, StackError> {
    match bits {
        8 => Ok(BitDepth::Eight),
        16 => Ok(BitDepth::Sixteen),
        b => Err(StackError::UnsupportedDepth {
            path: path.to_path_buf(),
            page,
            detail: format!("{b}-bit {what}"),
        }),
    }
}

fn tiff_page_info(
    dec: &mut Decoder<BufReader<File>>,
    path: &Path,
    page: Option<usize>,
) -> Result<SliceInfo, StackError> {
    let (width, height) = dec.dimensions().map_err(|e| tiff_error(path, page, e))?;
    let colour = dec.colortype().map_err(|e| tiff_error(path, page, e))?;
    let colour_err = |kind: &str| StackError::Colour { path: path.to_path_buf(), page, kind: kind.into() };
    let depth = match colour {
        ColorType::Gray(bits) => {
            // A float or signed sample format is not a grey level we can trust to mean intensity.
            let format = dec.find_tag_unsigned::<u16>(Tag::SampleFormat).ok().flatten().unwrap_or(1);
            let what = match format {
                1 => "unsigned",
                2 => "signed integer",
                3 => "floating point",
                _ => "unknown sample format",
            };
            if format != 1 {
                return Err(StackError::UnsupportedDepth {
                    path: path.to_path_buf(),
                    page,
                    detail: format!("{bits}-bit {what}"),
                });
            }
            depth_of_bits(path, page, bits, "greyscale")?
        }
        ColorType::RGB(_) => return Err(colour_err("RGB")),
        ColorType::RGBA(_) => return Err(colour_err("RGBA")),
        ColorType::Palette(_) => return Err(colour_err("palette")),
        ColorType::GrayA(_) => return Err(colour_err("grey with alpha")),
        other => return Err(colour_err(&format!("{other:?}"))),
    };
    let info = SliceInfo { width, height, depth };
    check_page_data(dec, path, page, info)?;
    Ok(info)
}

/// No TIFF compression (deflate's limit is ~1032:1) packs more pixels bytes into one stored byte.
const MAX_COMPRESSION: u128 = 1100;

/// Check a page's declared size against the data the file holds for it, before anything is
/// allocated for it: a header can claim any size (100000² pixels in a 186-byte file), and
/// allocating from the header alone aborts the process on an out-of-memory.
fn check_page_data(
    dec: &mut Decoder<BufReader<File>>,
    path: &Path,
    page: Option<usize>,
    info: SliceInfo,
) -> Result<(), StackError> {
    let declared = u128::from(info.width) * u128::from(info.height) * u128::from(info.depth.bits() / 8);
    let file_len = std::fs::metadata(path).map_err(|e| open_error(path, e))?.len();
    let counts = match dec.get_tag_u64_vec(Tag::StripByteCounts) {
        Ok(v) => v,
        Err(_) => dec.get_tag_u64_vec(Tag::TileByteCounts).map_err(|_| StackError::Corrupt {
            path: path.to_path_buf(),
            format: "TIFF",
            page,
            detail: "the page says neither where its strips nor its tiles end".into(),
        })?,
    };
    let stored: u128 = counts.iter().map(|&c| u128::from(c)).sum();
    let truncated =
        |detail: String| StackError::Truncated { path: path.to_path_buf(), format: "TIFF", page, detail };
    if stored > u128::from(file_len) {
        return Err(truncated(format!(
            "the page's data ({stored} bytes) runs past the end of the file ({file_len} bytes)"
        )));
    }
    let compression = dec.find_tag_unsigned::<u16>(Tag::Compression).ok().flatten().unwrap_or(1);
    if compression == 1 && stored < declared {
        return Err(truncated(format!(
            "a {} × {} page needs {declared} bytes, the file stores {stored}",
            info.width, info.height
        )));
    }
    if declared > MAX_COMPRESSION * stored.max(1) {
        return Err(StackError::Corrupt {
            path: path.to_path_buf(),
            format: "TIFF",
            page,
            detail: format!(
                "a {} × {} page ({declared} bytes) from {stored} stored bytes is more than any compression packs",
                info.width, info.height
            ),
        });
    }
    Ok(())
}

/// What a TIFF's first ImageDescription says: rims's own voxel size, or an ImageJ/OME hyperstack
/// with (perhaps) its calibration.
#[derive(Default)]
struct Described {
    voxel: Option<VoxelSize>,
    voxel_from: Option<&'static str>,
    hyper: Option<Hyperstack>,
}

fn rational(dec: &mut Decoder<BufReader<File>>, tag: Tag) -> Option<f64> {
    match dec.get_tag_u32_vec(tag).ok()?.as_slice() {
        [n, d] if *d > 0 => Some(f64::from(*n) / f64::from(*d)),
        _ => None,
    }
}

fn tiff_described(dec: &mut Decoder<BufReader<File>>) -> Described {
    let Ok(text) = dec.get_tag_ascii_string(Tag::ImageDescription) else {
        return Described::default();
    };
    if let Some(v) = parse_voxel_description(&text) {
        return Described { voxel: Some(v), voxel_from: Some("rims"), hyper: None };
    }
    let resolution = rational(dec, Tag::XResolution).zip(rational(dec, Tag::YResolution));
    let hyper = parse_imagej(&text, resolution).or_else(|| parse_ome(&text));
    let voxel = hyper.as_ref().and_then(Hyperstack::voxel);
    Described { voxel, voxel_from: voxel.and(hyper.as_ref().map(|h| h.source)), hyper }
}

fn open_tiff(path: &Path, opts: &ReadOptions) -> Result<Decoder<BufReader<File>>, StackError> {
    let file = File::open(path).map_err(|e| open_error(path, e))?;
    // A page may be as big as the budget (the default 256 MiB would refuse big scans); a tag's
    // values (strip offsets, descriptions) far less, so a header cannot make the decoder allocate
    // gigabytes for them either.
    let mut limits = Limits::default();
    limits.decoding_buffer_size = usize::try_from(opts.memory_budget()).unwrap_or(usize::MAX);
    // One strip per page (ImageJ's way) needs an intermediate buffer of the page's size.
    limits.intermediate_buffer_size = limits.decoding_buffer_size;
    limits.ifd_value_size = 64 << 20;
    Decoder::new(BufReader::with_capacity(1 << 20, file))
        .map(|d| d.with_limits(limits))
        .map_err(|e| tiff_error(path, None, e))
}

/// Decode the current page into `buf` and append its grey levels to `out` (or write into it).
fn decode_tiff_page(
    dec: &mut Decoder<BufReader<File>>,
    path: &Path,
    page: Option<usize>,
    buf: &mut DecodingResult,
    out: &mut [f32],
) -> Result<(), StackError> {
    dec.read_image_to_buffer(buf).map_err(|e| tiff_error(path, page, e))?;
    let n = out.len();
    let short = || StackError::Truncated {
        path: path.to_path_buf(),
        format: "TIFF",
        page,
        detail: "page holds fewer pixels than its size says".into(),
    };
    match buf {
        DecodingResult::U8(v) => {
            let v = v.get(..n).ok_or_else(short)?;
            out.iter_mut().zip(v).for_each(|(o, &x)| *o = f32::from(x));
        }
        DecodingResult::U16(v) => {
            let v = v.get(..n).ok_or_else(short)?;
            out.iter_mut().zip(v).for_each(|(o, &x)| *o = f32::from(x));
        }
        _ => {
            return Err(StackError::UnsupportedDepth {
                path: path.to_path_buf(),
                page,
                detail: "non-integer samples".into(),
            });
        }
    }
    Ok(())
}

fn check_same(
    path: &Path,
    page: Option<usize>,
    info: SliceInfo,
    reference: &Path,
    first: SliceInfo,
) -> Result<(), StackError> {
    if (info.width, info.height) != (first.width, first.height) {
        return Err(StackError::MixedSize {
            path: path.to_path_buf(),
            page,
            found: (info.width, info.height),
            reference: reference.to_path_buf(),
            expected: (first.width, first.height),
        });
    }
    if info.depth != first.depth {
        return Err(StackError::MixedDepth {
            path: path.to_path_buf(),
            page,
            found: info.depth.bits(),
            reference: reference.to_path_buf(),
            expected: first.depth.bits(),
        });
    }
    Ok(())
}

/// The channel to read from a file described by `hyper` (0-based), checked against what was asked.
fn chosen_channel(path: &Path, hyper: Option<&Hyperstack>, opts: &ReadOptions) -> Result<usize, StackError> {
    let channels = hyper.map_or(1, |h| h.channels);
    if let Some(h) = hyper.filter(|h| h.frames > 1) {
        return Err(StackError::MultiFrame {
            path: path.to_path_buf(),
            software: h.source,
            frames: h.frames,
        });
    }
    match opts.channel {
        None if channels > 1 => Err(StackError::MultiChannel {
            path: path.to_path_buf(),
            software: hyper.map_or("TIFF", |h| h.source),
            channels,
        }),
        None => Ok(0),
        Some(c) if c >= 1 && c <= channels => Ok(c - 1),
        Some(c) => Err(StackError::NoSuchChannel { path: path.to_path_buf(), channel: c, channels }),
    }
}

/// A hyperstack's pages must be as many as its description says.
fn check_page_count(path: &Path, h: &Hyperstack, found: usize) -> Result<(), StackError> {
    let expected = h.channels.saturating_mul(h.slices).saturating_mul(h.frames);
    if found != expected {
        return Err(StackError::PageCount {
            path: path.to_path_buf(),
            software: h.source,
            expected,
            found,
            channels: h.channels,
            slices: h.slices,
            frames: h.frames,
        });
    }
    Ok(())
}

/// Read a multi-page TIFF: one page per slice, in file order (of one channel, for a multi-channel
/// hyperstack).
fn read_multipage_tiff(
    path: &Path,
    opts: &ReadOptions,
    range: Option<Range<usize>>,
) -> Result<Stack, StackError> {
    let mut dec = open_tiff(path, opts)?;
    let first = tiff_page_info(&mut dec, path, Some(0))?;
    let described = tiff_described(&mut dec);
    let hyper = described.hyper.as_ref();
    let channel = chosen_channel(path, hyper, opts)?;
    let page_len = first.width as usize * first.height as usize;
    // The page count is only known at the end; the metadata or the file size (exact for
    // uncompressed pages) bounds it, which checks the budget before anything is allocated and
    // spares the copies of a growing buffer.
    let file_len = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    let bytes_per_page = (page_len as u64 * u64::from(first.depth.bits() / 8)).max(1);
    let pages = match hyper {
        Some(h) => h.slices,
        None => usize::try_from(file_len / bytes_per_page).unwrap_or(usize::MAX).max(1),
    };
    let pages = range.as_ref().map_or(pages, |r| pages.min(r.len()));
    check_budget(path, pages as u128 * page_len as u128, opts)?;
    let mut data: Vec<f32> = Vec::with_capacity(pages * page_len);
    let mut buf = DecodingResult::U8(Vec::new());
    let mut page = 0usize;
    // Slices of the chosen channel seen so far: the index `range` counts in.
    let mut slice = 0usize;
    loop {
        if page > 0 {
            let info = tiff_page_info(&mut dec, path, Some(page))?;
            check_same(path, Some(page), info, path, first)?;
        }
        if hyper.is_none_or(|h| h.channel_of(page) == channel) {
            if range.as_ref().is_none_or(|r| r.contains(&slice)) {
                // Compressed pages can hold more than the file size suggests: check as they come.
                check_budget(path, (data.len() + page_len) as u128, opts)?;
                let start = data.len();
                data.resize(start + page_len, 0.0);
                decode_tiff_page(&mut dec, path, Some(page), &mut buf, &mut data[start..])?;
            }
            slice += 1;
        }
        // A part of the stack ends where its last slice was read.
        if range.as_ref().is_some_and(|r| slice >= r.end) || !dec.more_images() {
            break;
        }
        page += 1;
        dec.next_image().map_err(|e| tiff_error(path, Some(page), e))?;
    }
    if let Some(r) = range.as_ref().filter(|r| slice < r.end) {
        return Err(StackError::SliceRange {
            path: path.to_path_buf(),
            start: r.start,
            end: r.end,
            slices: slice,
        });
    }
    if let Some(h) = hyper.filter(|_| range.is_none()) {
        check_page_count(path, h, page + 1)?;
    }
    let shape = (data.len() / page_len.max(1), first.height as usize, first.width as usize);
    let data = Array3::from_shape_vec(shape, data).map_err(|e| StackError::Undecodable {
        path: path.to_path_buf(),
        format: "TIFF",
        page: None,
        source: Box::new(e),
    })?;
    Ok(Stack {
        data,
        depth: first.depth,
        voxel: described.voxel,
        voxel_from: described.voxel_from,
        channel: hyper.filter(|h| h.channels > 1).map(|h| (channel + 1, h.channels)),
    })
}

fn png_error(path: &Path, e: image::ImageError) -> StackError {
    let path = path.to_path_buf();
    let text = e.to_string();
    match e {
        image::ImageError::IoError(source) if source.kind() == io::ErrorKind::UnexpectedEof => {
            StackError::Truncated { path, format: "PNG", page: None, detail: "the file ends early".into() }
        }
        image::ImageError::IoError(source) => StackError::Read { path, source },
        e if text.contains("EOF") || text.contains("end of") || text.contains("truncated") => {
            StackError::EndsEarly { path, format: "PNG", page: None, source: Box::new(e) }
        }
        e => StackError::Undecodable { path, format: "PNG", page: None, source: Box::new(e) },
    }
}

fn png_info(path: &Path) -> Result<(SliceInfo, Option<VoxelSize>), StackError> {
    let file = File::open(path).map_err(|e| open_error(path, e))?;
    let reader = png::Decoder::new(BufReader::new(file)).read_info().map_err(|e| {
        let path = path.to_path_buf();
        match e {
            png::DecodingError::IoError(ref source) if source.kind() == io::ErrorKind::UnexpectedEof => {
                StackError::EndsEarly { path, format: "PNG", page: None, source: Box::new(e) }
            }
            png::DecodingError::IoError(source) => StackError::Read { path, source },
            e => StackError::Undecodable { path, format: "PNG", page: None, source: Box::new(e) },
        }
    })?;
    let info = reader.info();
    let colour_err =
        |kind: &str| StackError::Colour { path: path.to_path_buf(), page: None, kind: kind.into() };
    match info.color_type {
        png::ColorType::Grayscale => {}
        png::ColorType::Rgb => return Err(colour_err("RGB")),
        png::ColorType::Rgba => return Err(colour_err("RGBA")),
        png::ColorType::Indexed => return Err(colour_err("palette")),
        png::ColorType::GrayscaleAlpha => return Err(colour_err("grey with alpha")),
    }
    let depth = depth_of_bits(path, None, info.bit_depth as u8, "greyscale")?;
    let voxel = info
        .uncompressed_latin1_text
        .iter()
        .filter(|t| t.keyword == "Description")
        .find_map(|t| parse_voxel_description(&t.text));
    Ok((SliceInfo { width: info.width, height: info.height, depth }, voxel))
}

/// Decode one PNG slice (pixels through the `image` crate) into `out`.
fn decode_png(path: &Path, out: &mut [f32]) -> Result<(), StackError> {
    let mut reader = image::ImageReader::open(path).map_err(|e| open_error(path, e))?;
    reader.set_format(image::ImageFormat::Png);
    reader.no_limits();
    let img = reader.decode().map_err(|e| png_error(path, e))?;
    let short = || StackError::Truncated {
        path: path.to_path_buf(),
        format: "PNG",
        page: None,
        detail: "image holds fewer pixels than its size says".into(),
    };
    match img {
        image::DynamicImage::ImageLuma8(g) => {
            let v = g.as_raw().get(..out.len()).ok_or_else(short)?;
            out.iter_mut().zip(v).for_each(|(o, &x)| *o = f32::from(x));
        }
        image::DynamicImage::ImageLuma16(g) => {
            let v = g.as_raw().get(..out.len()).ok_or_else(short)?;
            out.iter_mut().zip(v).for_each(|(o, &x)| *o = f32::from(x));
        }
        other => {
            return Err(StackError::Colour {
                path: path.to_path_buf(),
                page: None,
                kind: format!("{:?}", other.color()),
            });
        }
    }
    Ok(())
}

/// Size, depth and voxel size of one slice file, checked to be a single greyscale page.
type VoxelFrom = Option<(VoxelSize, &'static str)>;

fn slice_info(path: &Path, opts: &ReadOptions) -> Result<(Format, SliceInfo, VoxelFrom), StackError> {
    match sniff(path)? {
        Format::Png => png_info(path).map(|(i, v)| (Format::Png, i, v.map(|v| (v, "rims")))),
        Format::Tiff => {
            let mut dec = open_tiff(path, opts)?;
            let info = tiff_page_info(&mut dec, path, None)?;
            if dec.more_images() {
                return Err(StackError::MultiPageSlice { path: path.to_path_buf() });
            }
            let d = tiff_described(&mut dec);
            Ok((Format::Tiff, info, d.voxel.zip(d.voxel_from)))
        }
    }
}

/// Read one slice file into `out`, checking it against the first slice.
fn read_slice_into(
    path: &Path,
    reference: &Path,
    first: SliceInfo,
    opts: &ReadOptions,
    buf: &mut DecodingResult,
    out: &mut [f32],
) -> Result<(), StackError> {
    match sniff(path)? {
        Format::Png => {
            let (info, _) = png_info(path)?;
            check_same(path, None, info, reference, first)?;
            decode_png(path, out)
        }
        Format::Tiff => {
            let mut dec = open_tiff(path, opts)?;
            let info = tiff_page_info(&mut dec, path, None)?;
            check_same(path, None, info, reference, first)?;
            if dec.more_images() {
                return Err(StackError::MultiPageSlice { path: path.to_path_buf() });
            }
            decode_tiff_page(&mut dec, path, None, buf, out)
        }
    }
}

/// The slice files of a folder in natural name order. Hidden files and sub-folders are skipped;
/// any other file that is not a `.tif`/`.tiff`/`.png` is an error, so a stray file is never
/// silently taken for (or dropped from) the stack.
pub fn slice_files(dir: &Path) -> Result<Vec<PathBuf>, StackError> {
    let read_err = |source| StackError::Read { path: dir.to_path_buf(), source };
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| open_error(dir, e))? {
        let entry = entry.map_err(read_err)?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        let path = entry.path();
        if path.is_dir() {
            continue;
        }
        if !has_image_extension(&path) {
            return Err(StackError::NotImage {
                path,
                reason: "a slice folder may hold only .tif, .tiff or .png slices".into(),
            });
        }
        files.push((name, path));
    }
    if files.is_empty() {
        return Err(StackError::EmptyFolder { path: dir.to_path_buf() });
    }
    files.sort_by(|a, b| natural_cmp(&a.0, &b.0));
    Ok(files.into_iter().map(|(_, p)| p).collect())
}

/// Read a folder of single-slice images, in parallel (one slice per task, one decode buffer per
/// worker thread).
fn read_slice_folder(
    dir: &Path,
    opts: &ReadOptions,
    range: Option<Range<usize>>,
) -> Result<Stack, StackError> {
    let mut files = slice_files(dir)?;
    if let Some(r) = range {
        if r.end > files.len() {
            return Err(StackError::SliceRange {
                path: dir.to_path_buf(),
                start: r.start,
                end: r.end,
                slices: files.len(),
            });
        }
        files = files[r].to_vec();
    }
    chosen_channel(dir, None, opts)?;
    let (_, first, voxel) = slice_info(&files[0], opts)?;
    let page_len = first.width as usize * first.height as usize;
    check_budget(dir, page_len as u128 * files.len() as u128, opts)?;
    let mut data = vec![0.0f32; page_len * files.len()];
    let results: Vec<Result<(), StackError>> = data
        .par_chunks_mut(page_len.max(1))
        .zip(files.par_iter())
        .map_init(
            || DecodingResult::U8(Vec::new()),
            |buf, (out, path)| read_slice_into(path, &files[0], first, opts, buf, out),
        )
        .collect();
    // Report the first bad slice in file order, whichever thread found it.
    results.into_iter().collect::<Result<Vec<()>, _>>()?;
    let shape = (files.len(), first.height as usize, first.width as usize);
    let data = Array3::from_shape_vec(shape, data).map_err(|e| StackError::Undecodable {
        path: dir.to_path_buf(),
        format: first_format_name(&files[0]),
        page: None,
        source: Box::new(e),
    })?;
    Ok(Stack {
        data,
        depth: first.depth,
        voxel: voxel.map(|v| v.0),
        voxel_from: voxel.map(|v| v.1),
        channel: None,
    })
}

fn first_format_name(path: &Path) -> &'static str {
    sniff(path).map(|f| f.name()).unwrap_or("image")
}

/// Read a stack: a multi-page TIFF (pages are slices along y) or a folder of single-slice TIFF/PNG
/// images in natural file-name order. A single PNG or single-page TIFF is a one-slice stack.
pub fn read_stack(path: &Path) -> Result<Stack, StackError> {
    read_stack_with(path, &ReadOptions::default())
}

/// [`read_stack`] within a memory budget and, for a multi-channel file, of one channel.
pub fn read_stack_with(path: &Path, opts: &ReadOptions) -> Result<Stack, StackError> {
    read_stack_part(path, opts, None)
}

/// Slices `range` (along y, from 0) of a stack, read without the others: how a scan too big for
/// memory is located, part by part.
pub fn read_stack_slices(path: &Path, opts: &ReadOptions, range: Range<usize>) -> Result<Stack, StackError> {
    read_stack_part(path, opts, Some(range))
}

fn read_stack_part(
    path: &Path,
    opts: &ReadOptions,
    range: Option<Range<usize>>,
) -> Result<Stack, StackError> {
    if let Some(r) = range.as_ref().filter(|r| r.start >= r.end) {
        return Err(StackError::EmptyRange { path: path.to_path_buf(), start: r.start, end: r.end });
    }
    let meta = std::fs::metadata(path).map_err(|e| open_error(path, e))?;
    if meta.is_dir() {
        return read_slice_folder(path, opts, range);
    }
    match sniff(path)? {
        Format::Tiff => read_multipage_tiff(path, opts, range),
        Format::Png if range.as_ref().is_some_and(|r| r.start > 0 || r.end > 1) => {
            let r = range.unwrap_or_default();
            Err(StackError::SliceRange { path: path.to_path_buf(), start: r.start, end: r.end, slices: 1 })
        }
        Format::Png => {
            chosen_channel(path, None, opts)?;
            let (info, voxel) = png_info(path)?;
            let len = info.width as usize * info.height as usize;
            check_budget(path, len as u128, opts)?;
            let mut data = vec![0.0f32; len];
            decode_png(path, &mut data)?;
            let data = Array3::from_shape_vec((1, info.height as usize, info.width as usize), data).map_err(
                |e| StackError::Undecodable {
                    path: path.to_path_buf(),
                    format: "PNG",
                    page: None,
                    source: Box::new(e),
                },
            )?;
            Ok(Stack { data, depth: info.depth, voxel, voxel_from: voxel.map(|_| "rims"), channel: None })
        }
    }
}

/// Read a stack as a [`Volume`]. The voxel size is `voxel` if given, else the one recorded in the
/// file; with neither it is an error asking for `--voxel`.
pub fn read_volume(path: &Path, voxel: Option<VoxelSize>) -> Result<Volume, StackError> {
    read_volume_with(path, voxel, &ReadOptions::default())
}

/// [`read_volume`] with [`ReadOptions`].
pub fn read_volume_with(
    path: &Path,
    voxel: Option<VoxelSize>,
    opts: &ReadOptions,
) -> Result<Volume, StackError> {
    let stack = read_stack_with(path, opts)?;
    let voxel = voxel.or(stack.voxel).ok_or_else(|| StackError::NoVoxelSize { path: path.to_path_buf() })?;
    Ok(Volume::new(stack.data, voxel))
}

/// A stack's size and voxel size, read from its headers without decoding a pixel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StackShape {
    /// Slices (along y), rows (z) and columns (x).
    pub slices: usize,
    pub rows: usize,
    pub columns: usize,
    pub depth: BitDepth,
    pub voxel: Option<VoxelSize>,
}

impl StackShape {
    pub fn voxels(&self) -> u128 {
        self.slices as u128 * self.rows as u128 * self.columns as u128
    }
}

/// The shape of a stack without reading its pixels: every page's header checked as a read checks
/// it (of a folder, the first slice's; the others are checked as they are read).
pub fn stack_shape(path: &Path, opts: &ReadOptions) -> Result<StackShape, StackError> {
    let meta = std::fs::metadata(path).map_err(|e| open_error(path, e))?;
    if meta.is_dir() {
        let files = slice_files(path)?;
        chosen_channel(path, None, opts)?;
        let (_, first, voxel) = slice_info(&files[0], opts)?;
        return Ok(StackShape {
            slices: files.len(),
            rows: first.height as usize,
            columns: first.width as usize,
            depth: first.depth,
            voxel: voxel.map(|v| v.0),
        });
    }
    match sniff(path)? {
        Format::Png => {
            chosen_channel(path, None, opts)?;
            let (info, voxel) = png_info(path)?;
            Ok(StackShape {
                slices: 1,
                rows: info.height as usize,
                columns: info.width as usize,
                depth: info.depth,
                voxel,
            })
        }
        Format::Tiff => {
            let mut dec = open_tiff(path, opts)?;
            let first = tiff_page_info(&mut dec, path, Some(0))?;
            let described = tiff_described(&mut dec);
            let hyper = described.hyper.as_ref();
            let channel = chosen_channel(path, hyper, opts)?;
            let (mut page, mut slices) = (0usize, 0usize);
            loop {
                if page > 0 {
                    let info = tiff_page_info(&mut dec, path, Some(page))?;
                    check_same(path, Some(page), info, path, first)?;
                }
                if hyper.is_none_or(|h| h.channel_of(page) == channel) {
                    slices += 1;
                }
                if !dec.more_images() {
                    break;
                }
                page += 1;
                dec.next_image().map_err(|e| tiff_error(path, Some(page), e))?;
            }
            // Parts are read without walking to the end: the page count is checked here, once.
            if let Some(h) = hyper {
                check_page_count(path, h, page + 1)?;
            }
            Ok(StackShape {
                slices,
                rows: first.height as usize,
                columns: first.width as usize,
                depth: first.depth,
                voxel: described.voxel,
            })
        }
    }
}

fn to_u8(slice: ndarray::ArrayView2<f32>, out: &mut [u8]) {
    for (dst, &v) in out.iter_mut().zip(slice.iter()) {
        *dst = v.round().clamp(0.0, 255.0) as u8;
    }
}

fn to_u16(slice: ndarray::ArrayView2<f32>, out: &mut [u16]) {
    for (dst, &v) in out.iter_mut().zip(slice.iter()) {
        *dst = v.round().clamp(0.0, 65535.0) as u16;
    }
}

/// Write `volume` as a multi-page TIFF, one page per slice (y), rows along z (row 0 at the top),
/// columns along x. Values are rounded and clamped to the range of `depth`. Atomic.
pub fn write_tiff(path: &Path, volume: &Volume, depth: BitDepth) -> Result<(), StackError> {
    let ny = volume.data.dim().0;
    write_tiff_slices(path, volume, depth, 0..ny)
}

fn write_tiff_slices(
    path: &Path,
    volume: &Volume,
    depth: BitDepth,
    slices: std::ops::Range<usize>,
) -> Result<(), StackError> {
    let (_, nz, nx) = volume.data.dim();
    let description = voxel_description(volume.voxel);
    let to_io = io::Error::other::<tiff::TiffError>;
    write_atomic(path, |w| {
        let mut enc = TiffEncoder::new(w).map_err(to_io)?;
        let mut page8 = vec![0u8; nx * nz];
        let mut page16 = vec![0u16; nx * nz];
        for j in slices {
            let slice = volume.data.index_axis(ndarray::Axis(0), j);
            match depth {
                BitDepth::Eight => {
                    to_u8(slice, &mut page8);
                    let mut img = enc.new_image::<colortype::Gray8>(nx as u32, nz as u32).map_err(to_io)?;
                    img.encoder().write_tag(Tag::ImageDescription, description.as_str()).map_err(to_io)?;
                    img.write_data(&page8).map_err(to_io)?;
                }
                BitDepth::Sixteen => {
                    to_u16(slice, &mut page16);
                    let mut img = enc.new_image::<colortype::Gray16>(nx as u32, nz as u32).map_err(to_io)?;
                    img.encoder().write_tag(Tag::ImageDescription, description.as_str()).map_err(to_io)?;
                    img.write_data(&page16).map_err(to_io)?;
                }
            }
        }
        Ok(())
    })
    .map_err(|source| StackError::Write { path: path.to_path_buf(), source })
}

fn write_png_slice(path: &Path, volume: &Volume, depth: BitDepth, j: usize) -> Result<(), StackError> {
    let (_, nz, nx) = volume.data.dim();
    let slice = volume.data.index_axis(ndarray::Axis(0), j);
    let bytes: Vec<u8> = match depth {
        BitDepth::Eight => {
            let mut v = vec![0u8; nx * nz];
            to_u8(slice, &mut v);
            v
        }
        BitDepth::Sixteen => {
            let mut v = vec![0u16; nx * nz];
            to_u16(slice, &mut v);
            // PNG stores 16-bit samples big-endian.
            v.iter().flat_map(|x| x.to_be_bytes()).collect()
        }
    };
    let to_io = io::Error::other::<png::EncodingError>;
    write_atomic(path, |w| {
        let mut enc = png::Encoder::new(w, nx as u32, nz as u32);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(match depth {
            BitDepth::Eight => png::BitDepth::Eight,
            BitDepth::Sixteen => png::BitDepth::Sixteen,
        });
        enc.add_text_chunk("Description".into(), voxel_description(volume.voxel)).map_err(to_io)?;
        let mut writer = enc.write_header().map_err(to_io)?;
        writer.write_image_data(&bytes).map_err(to_io)?;
        writer.finish().map_err(to_io)
    })
    .map_err(|source| StackError::Write { path: path.to_path_buf(), source })
}

/// Write `volume` as a folder of single-slice images `slice_0000.png` (or `.tif`), one per slice
/// along y, each carrying the voxel size. Each file is written atomically; existing files of other
/// names in `dir` are left alone. Returns the paths written, in slice order.
pub fn write_slices(
    dir: &Path,
    volume: &Volume,
    depth: BitDepth,
    format: SliceFormat,
) -> Result<Vec<PathBuf>, StackError> {
    std::fs::create_dir_all(dir).map_err(|source| StackError::Write { path: dir.to_path_buf(), source })?;
    let ny = volume.data.dim().0;
    let width = ny.saturating_sub(1).to_string().len().max(4);
    let paths: Vec<PathBuf> =
        (0..ny).map(|j| dir.join(format!("slice_{j:0width$}.{}", format.extension()))).collect();
    let results: Vec<Result<(), StackError>> = paths
        .par_iter()
        .enumerate()
        .map(|(j, path)| match format {
            SliceFormat::Tiff => write_tiff_slices(path, volume, depth, j..j + 1),
            SliceFormat::Png => write_png_slice(path, volume, depth, j),
        })
        .collect();
    results.into_iter().collect::<Result<Vec<()>, _>>()?;
    Ok(paths)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn voxel_description_round_trips() {
        let v = VoxelSize::new(0.2, 0.4, 0.25).unwrap();
        assert_eq!(parse_voxel_description(&voxel_description(v)), Some(v));
        assert_eq!(parse_voxel_description("ImageJ=1.52"), None);
    }

    #[test]
    fn natural_order() {
        let mut names = vec!["s10.tif", "s2.tif", "s1.tif", "s01.tif", "a.tif", "s2b.tif", "s002.tif"];
        names.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(names, vec!["a.tif", "s01.tif", "s1.tif", "s002.tif", "s2.tif", "s2b.tif", "s10.tif"]);
        assert_eq!(natural_cmp("cycle_9", "cycle_10"), Ordering::Less);
        assert_eq!(natural_cmp("x", "x"), Ordering::Equal);
    }
}
