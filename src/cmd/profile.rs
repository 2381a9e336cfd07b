//! `rims profile`: volume-fraction profiles φ(z) per frame from a positions (or tracks) table.

use crate::cmd::Global;
use anyhow::Context;
use clap::{Args, ValueEnum};
use rims::BoxMm;
use rims::fields::{KernelKind, ProfileParams, ProfileSettings, profiles};
use rims::io::tables::{read_positions, write_profiles};
use rims::table::Positions;
use std::path::PathBuf;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum KernelArg {
    /// Exact sphere–slab volumes.
    Slab,
    /// Gaussian of standard deviation --width, cut off at 3·width.
    Gaussian,
    /// Lucy kernel with support 3·width.
    Lucy,
}

impl From<KernelKind> for KernelArg {
    fn from(k: KernelKind) -> Self {
        match k {
            KernelKind::Slab => KernelArg::Slab,
            KernelKind::Gaussian => KernelArg::Gaussian,
            KernelKind::Lucy => KernelArg::Lucy,
        }
    }
}

impl From<KernelArg> for KernelKind {
    fn from(k: KernelArg) -> Self {
        match k {
            KernelArg::Slab => KernelKind::Slab,
            KernelArg::Gaussian => KernelKind::Gaussian,
            KernelArg::Lucy => KernelKind::Lucy,
        }
    }
}

/// Coarse-graining flags shared by `profile` and `stats`.
#[derive(Debug, Clone, Args)]
pub struct FieldArgs {
    /// Box LX,LY,LZ (mm): the volume 0 ≤ x ≤ LX, 0 ≤ y ≤ LY, 0 ≤ z ≤ LZ.
    #[arg(long = "box", value_name = "LX,LY,LZ", allow_hyphen_values = true)]
    pub box_mm: BoxMm,
    /// How sphere volume is spread over height.
    #[arg(long, value_enum, default_value_t = ProfileParams::default().kernel.into())]
    pub kernel: KernelArg,
    /// Kernel width w (mm) for gaussian/lucy.
    #[arg(long, value_name = "W", allow_negative_numbers = true)]
    pub width: Option<f64>,
    /// Bin height DZ (mm); one that does not divide the box height is replaced by the nearest that
    /// does [default: the smallest diameter in the table].
    #[arg(long, value_name = "DZ", allow_negative_numbers = true)]
    pub bin: Option<f64>,
}

impl FieldArgs {
    /// The library's settings from the flags.
    pub fn params(&self) -> ProfileParams {
        ProfileParams { bin: self.bin, kernel: self.kernel.into(), width: self.width }
    }

    /// Checked for the box, with the table's smallest diameter as the default bin.
    pub fn settings(&self, table: &Positions) -> anyhow::Result<ProfileSettings> {
        self.params().resolve_for_table(self.box_mm, table).map_err(super::flag_error)
    }
}

/// Volume-fraction profiles of each frame in height bins.
#[derive(Debug, Clone, Args)]
pub struct ProfileArgs {
    /// Positions or tracks CSV.
    pub positions: PathBuf,
    #[command(flatten)]
    pub field: FieldArgs,
    /// Output profiles CSV (frame,z,phi,nu_small,nu_large).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: ProfileArgs, g: &Global) -> anyhow::Result<()> {
    super::writable(&args.out)?;
    let table = read_positions(&args.positions)?;
    let settings = args.field.settings(&table).with_context(|| args.positions.display().to_string())?;
    if let Some(note) = settings.bin_note() {
        g.say(note);
    }
    // Centres outside the box add nothing to φ(z): most of them outside means the box (or the
    // axes) do not match the table, and the profile would be silently near empty.
    let [lx, ly, lz] = args.field.box_mm.xyz();
    let outside = table
        .rows
        .iter()
        .filter(|p| !((0.0..=lx).contains(&p.x) && (0.0..=ly).contains(&p.y) && (0.0..=lz).contains(&p.z)))
        .count();
    if 2 * outside > table.len() {
        g.say(format!(
            "rims: warning: {}: {outside} of {} centres lie outside --box {lx},{ly},{lz} mm; check --box and the \
             table's axes (x, y, z in mm, CONVENTIONS.md)",
            args.positions.display(),
            table.len()
        ));
    }
    let bar = g.bar(table.n_frames() as u64, "profile");
    let result = profiles(&table, &settings, &bar)?;
    bar.finish_and_clear();
    write_profiles(&args.out, &result).with_context(|| "writing profiles")?;
    let bins = settings.edges().len() - 1;
    g.say(format!(
        "{} frames × {bins} bins of {} mm ({} particles) → {}",
        table.n_frames(),
        settings.bin(),
        table.len(),
        args.out.display()
    ));
    Ok(())
}
