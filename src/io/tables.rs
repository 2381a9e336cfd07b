//! CSV tables (CONVENTIONS.md): positions/tracks `frame[,particle],x,y,z,diameter,species
//! [,residual,uncertainty]` and profiles `frame,z,phi,nu_small,nu_large`.
//!
//! Readers name the file, the line and the column of anything wrong; writers are atomic, their
//! columns the fields of one row type each (`io::csvfmt`).

use crate::io::atomic::write_atomic;
use crate::io::csvfmt::{Group, fixed6, opt_fixed6, write_table};
use crate::table::{Particle, Positions, ProfileRow, Profiles, Species};
use serde::Serialize;
use std::io;
use std::path::{Path, PathBuf};

/// Errors reading or writing a CSV table.
#[derive(Debug, thiserror::Error)]
pub enum TableError {
    #[error("{}: cannot read: {source}", path.display())]
    Read { path: PathBuf, source: csv::Error },
    #[error("{}: missing column `{column}`", path.display())]
    MissingColumn { path: PathBuf, column: &'static str },
    #[error("{}: line {line}: column `{column}`: {problem} ({value:?})", path.display())]
    BadValue { path: PathBuf, line: u64, column: &'static str, value: String, problem: &'static str },
    #[error("{}: line {line}: frame {frame} comes after frame {previous}: frames must be in order", path.display())]
    FramesOutOfOrder { path: PathBuf, line: u64, frame: u32, previous: u32 },
    #[error("{}: cannot write: {source}", path.display())]
    Write { path: PathBuf, source: io::Error },
    #[error(
        "{}: lines {line} and {other}: two rows of frame {frame} are {distance:.3} mm apart, one particle \
         listed twice (rows repeated?); remove the duplicates",
        path.display()
    )]
    Coincident { path: PathBuf, line: u64, other: u64, frame: u32, distance: f64 },
    #[error("{}: line {line}: a tracks table needs a `particle` id on every row", path.display())]
    NoParticle { path: PathBuf, line: u64 },
    #[error("{}: lines {other} and {line}: particle {id} appears twice in frame {frame}", path.display())]
    IdTwice { path: PathBuf, line: u64, other: u64, id: u64, frame: u32 },
    #[error("{}: line {line}: particle {id} is {now} here but {before} on line {other}: a track keeps its species", path.display())]
    SpeciesSwitch { path: PathBuf, line: u64, other: u64, id: u64, now: Species, before: Species },
}

/// Rows of one frame closer than this fraction of the smallest diameter are one particle listed
/// twice: no two spheres of a packing come near it (and a locator's centres are far better than it).
/// It is kept well below a tenth of d so that synthetic kinematics without excluded volume, whose
/// random steps bring centres within a few tenths of a millimetre now and then, still read.
const COINCIDENT: f64 = 0.01;

/// Refuse two rows of one frame at (nearly) the same place: a table with every row twice would
/// otherwise double every volume fraction downstream without a word.
fn check_coincident(path: &Path, rows: &[Particle], lines: &[u64]) -> Result<(), TableError> {
    let mut start = 0;
    while start < rows.len() {
        let frame = rows[start].frame;
        let end = start + rows[start..].iter().take_while(|p| p.frame == frame).count();
        let pts: Vec<[f64; 3]> = rows[start..end].iter().map(|p| [p.x, p.y, p.z]).collect();
        let d_min = rows[start..end].iter().map(|p| p.diameter).fold(f64::INFINITY, f64::min);
        let r = COINCIDENT * d_min;
        let tree =
            (pts.len() > 1).then(|| kiddo::ImmutableKdTree::<f64, 3>::new_from_slice(&pts).ok()).flatten();
        if let Some(tree) = tree {
            for (a, p) in pts.iter().enumerate() {
                let near = tree.query(p).within::<kiddo::SquaredEuclidean<f64>>(r * r).unsorted().execute();
                if let Some(b) = near.into_iter().map(|n| n.item as usize).filter(|&b| b != a).min() {
                    let (a, b) = (a.min(b), a.max(b));
                    let distance = (0..3).map(|k| (pts[a][k] - pts[b][k]).powi(2)).sum::<f64>().sqrt();
                    return Err(TableError::Coincident {
                        path: path.to_path_buf(),
                        line: lines[start + a],
                        other: lines[start + b],
                        frame,
                        distance,
                    });
                }
            }
        }
        start = end;
    }
    Ok(())
}

/// One check of a tracks table for every reader: each row has an id, no id twice in a frame, and a
/// track keeps its species.
fn check_tracks(path: &Path, rows: &[Particle], lines: &[u64]) -> Result<(), TableError> {
    let mut species: std::collections::HashMap<u64, (Species, u64)> = std::collections::HashMap::new();
    let mut in_frame: std::collections::HashMap<u64, u64> = std::collections::HashMap::new();
    let mut frame = None;
    for (p, &line) in rows.iter().zip(lines) {
        let Some(id) = p.particle else {
            return Err(TableError::NoParticle { path: path.to_path_buf(), line });
        };
        if frame != Some(p.frame) {
            in_frame.clear();
            frame = Some(p.frame);
        }
        if let Some(&other) = in_frame.get(&id) {
            return Err(TableError::IdTwice { path: path.to_path_buf(), line, other, id, frame: p.frame });
        }
        in_frame.insert(id, line);
        let &mut (before, other) = species.entry(id).or_insert((p.species, line));
        if before != p.species {
            return Err(TableError::SpeciesSwitch {
                path: path.to_path_buf(),
                line,
                other,
                id,
                now: p.species,
                before,
            });
        }
    }
    Ok(())
}

/// Read a tracks table (positions with a `particle` id on every row), checked as a whole: see
/// [`read_positions`] and the track rules (ids unique per frame, species kept along a track).
pub fn read_tracks(path: &Path) -> Result<Positions, TableError> {
    let (table, lines) = read_rows(path)?;
    check_coincident(path, &table.rows, &lines)?;
    check_tracks(path, &table.rows, &lines)?;
    Ok(table)
}

struct Header {
    names: Vec<String>,
}

impl Header {
    fn find(&self, column: &str) -> Option<usize> {
        self.names.iter().position(|n| n.trim() == column)
    }
    fn need(&self, path: &Path, column: &'static str) -> Result<usize, TableError> {
        self.find(column).ok_or_else(|| TableError::MissingColumn { path: path.to_path_buf(), column })
    }
}

struct Cell<'a> {
    path: &'a Path,
    line: u64,
}

impl Cell<'_> {
    fn bad(&self, column: &'static str, value: &str, problem: &'static str) -> TableError {
        TableError::BadValue {
            path: self.path.to_path_buf(),
            line: self.line,
            column,
            value: value.to_string(),
            problem,
        }
    }
    fn float(&self, rec: &csv::StringRecord, idx: usize, column: &'static str) -> Result<f64, TableError> {
        let text = rec.get(idx).unwrap_or("").trim();
        let v: f64 = text.parse().map_err(|_| self.bad(column, text, "not a number"))?;
        if v.is_finite() { Ok(v) } else { Err(self.bad(column, text, "not a finite number")) }
    }
    fn opt_float(
        &self,
        rec: &csv::StringRecord,
        idx: Option<usize>,
        column: &'static str,
    ) -> Result<Option<f64>, TableError> {
        match idx.map(|i| rec.get(i).unwrap_or("").trim()) {
            None | Some("") => Ok(None),
            Some(_) => self.float(rec, idx.unwrap(), column).map(Some),
        }
    }
    fn uint(&self, rec: &csv::StringRecord, idx: usize, column: &'static str) -> Result<u64, TableError> {
        let text = rec.get(idx).unwrap_or("").trim();
        // Accept "3" and "3.0" (pandas writes floats), nothing fractional or negative.
        if let Ok(v) = text.parse::<u64>() {
            return Ok(v);
        }
        match text.parse::<f64>() {
            Ok(v) if v >= 0.0 && v.fract() == 0.0 && v < 9.0e15 => Ok(v as u64),
            _ => Err(self.bad(column, text, "not a whole number ≥ 0")),
        }
    }
}

fn reader(path: &Path) -> Result<(csv::Reader<std::fs::File>, Header), TableError> {
    let read = |source| TableError::Read { path: path.to_path_buf(), source };
    let mut rdr = csv::ReaderBuilder::new().trim(csv::Trim::All).from_path(path).map_err(read)?;
    let names = rdr.headers().map_err(read)?.iter().map(str::to_string).collect();
    Ok((rdr, Header { names }))
}

/// Read a positions or tracks table. Frames must be non-decreasing (CONVENTIONS.md: `frame` sorted),
/// no particle may be listed twice in a frame, and a table with `particle` ids is checked as tracks
/// (see [`read_tracks`]).
pub fn read_positions(path: &Path) -> Result<Positions, TableError> {
    let (table, lines) = read_rows(path)?;
    check_coincident(path, &table.rows, &lines)?;
    if table.rows.iter().any(|p| p.particle.is_some()) {
        check_tracks(path, &table.rows, &lines)?;
    }
    Ok(table)
}

/// The rows and the line each came from.
fn read_rows(path: &Path) -> Result<(Positions, Vec<u64>), TableError> {
    let (mut rdr, h) = reader(path)?;
    let c_frame = h.need(path, "frame")?;
    let c_x = h.need(path, "x")?;
    let c_y = h.need(path, "y")?;
    let c_z = h.need(path, "z")?;
    let c_d = h.need(path, "diameter")?;
    let c_s = h.need(path, "species")?;
    let c_p = h.find("particle");
    let c_res = h.find("residual");
    let c_unc = h.find("uncertainty");
    let mut rows = Vec::new();
    let mut lines = Vec::new();
    let mut previous: Option<u32> = None;
    // After a CRLF header the csv crate numbers every record one line short (the first data row
    // as line 1, which is the header's); the header is line 1, so the first row is at least line 2.
    let mut offset = None;
    for rec in rdr.records() {
        let rec = rec.map_err(|source| TableError::Read { path: path.to_path_buf(), source })?;
        let raw = rec.position().map_or(0, |p| p.line());
        let line = raw + *offset.get_or_insert(2u64.saturating_sub(raw));
        let cell = Cell { path, line };
        let frame = cell.uint(&rec, c_frame, "frame")?;
        let frame = u32::try_from(frame).map_err(|_| cell.bad("frame", &frame.to_string(), "too large"))?;
        if let Some(prev) = previous.filter(|&p| frame < p) {
            return Err(TableError::FramesOutOfOrder {
                path: path.to_path_buf(),
                line,
                frame,
                previous: prev,
            });
        }
        previous = Some(frame);
        let species_text = rec.get(c_s).unwrap_or("");
        let species: Species = species_text
            .parse()
            .map_err(|_| cell.bad("species", species_text, "must be `small` or `large`"))?;
        let diameter = cell.float(&rec, c_d, "diameter")?;
        if diameter <= 0.0 {
            return Err(cell.bad("diameter", rec.get(c_d).unwrap_or(""), "must be > 0"));
        }
        let mut p = Particle::new(
            frame,
            [cell.float(&rec, c_x, "x")?, cell.float(&rec, c_y, "y")?, cell.float(&rec, c_z, "z")?],
            diameter,
            species,
        );
        p.particle = match c_p.map(|i| rec.get(i).unwrap_or("").trim()) {
            None | Some("") => None,
            Some(_) => Some(cell.uint(&rec, c_p.unwrap(), "particle")?),
        };
        p.residual = cell.opt_float(&rec, c_res, "residual")?;
        p.uncertainty = cell.opt_float(&rec, c_unc, "uncertainty")?;
        rows.push(p);
        lines.push(line);
    }
    Ok((Positions { rows }, lines))
}

// A positions row in four groups, csv flattening the tuple into one record: the optional columns
// are `Group`s a table has or lacks as a whole, so one row type covers all four shapes and the
// header follows from the same fields.
type PositionRow = (Frame, Group<Track>, Sphere, Group<Quality>);

#[derive(Serialize)]
struct Frame {
    frame: u32,
}

/// Empty for a row without a track id in a table where some rows have one.
#[derive(Serialize)]
struct Track {
    particle: Option<u64>,
}

#[derive(Serialize)]
struct Sphere {
    #[serde(serialize_with = "fixed6")]
    x: f64,
    #[serde(serialize_with = "fixed6")]
    y: f64,
    #[serde(serialize_with = "fixed6")]
    z: f64,
    #[serde(serialize_with = "fixed6")]
    diameter: f64,
    species: Species,
}

#[derive(Serialize)]
struct Quality {
    #[serde(serialize_with = "opt_fixed6")]
    residual: Option<f64>,
    #[serde(serialize_with = "opt_fixed6")]
    uncertainty: Option<f64>,
}

fn position_row(p: &Particle, with_particle: bool, with_quality: bool) -> PositionRow {
    (
        Frame { frame: p.frame },
        Group(with_particle.then_some(Track { particle: p.particle })),
        Sphere { x: p.x, y: p.y, z: p.z, diameter: p.diameter, species: p.species },
        Group(with_quality.then_some(Quality { residual: p.residual, uncertainty: p.uncertainty })),
    )
}

/// Write a positions or tracks table atomically. The `particle` column is written when any row has
/// a track id; quality columns when any row has them.
pub fn write_positions(path: &Path, table: &Positions) -> Result<(), TableError> {
    let with_particle = table.rows.iter().any(|p| p.particle.is_some());
    let with_quality = table.rows.iter().any(|p| p.residual.is_some() || p.uncertainty.is_some());
    let columns = position_row(&Particle::new(0, [0.0; 3], 0.0, Species::Small), with_particle, with_quality);
    let rows = table.rows.iter().map(|p| position_row(p, with_particle, with_quality));
    write_atomic(path, |w| write_table(w, columns, rows))
        .map_err(|source| TableError::Write { path: path.to_path_buf(), source })
}

/// Read a profiles table `frame,z,phi,nu_small,nu_large` (`nu_*` and `phi` may be empty).
pub fn read_profiles(path: &Path) -> Result<Profiles, TableError> {
    let (mut rdr, h) = reader(path)?;
    let c_frame = h.need(path, "frame")?;
    let c_z = h.need(path, "z")?;
    let c_phi = h.need(path, "phi")?;
    let c_ns = h.find("nu_small");
    let c_nl = h.find("nu_large");
    let mut rows = Vec::new();
    for rec in rdr.records() {
        let rec = rec.map_err(|source| TableError::Read { path: path.to_path_buf(), source })?;
        let cell = Cell { path, line: rec.position().map_or(0, |p| p.line()) };
        let frame = cell.uint(&rec, c_frame, "frame")?;
        let frame = u32::try_from(frame).map_err(|_| cell.bad("frame", &frame.to_string(), "too large"))?;
        rows.push(ProfileRow {
            frame,
            z: cell.float(&rec, c_z, "z")?,
            phi: cell.opt_float(&rec, Some(c_phi), "phi")?,
            nu_small: cell.opt_float(&rec, c_ns, "nu_small")?,
            nu_large: cell.opt_float(&rec, c_nl, "nu_large")?,
        });
    }
    Ok(Profiles::new(rows))
}

/// Read `rims stats`'s `mean_dz_phi.csv` back as `(species, φ̄, ⟨Δz⟩, its standard error)` per bin
/// (the input of [`crate::theory::fit::drift_estimate`]).
pub fn read_mean_dz(path: &Path) -> Result<Vec<(Species, f64, f64, Option<f64>)>, TableError> {
    let (mut rdr, h) = reader(path)?;
    let c_sp = h.need(path, "species")?;
    let c_phi = h.need(path, "phi_mean")?;
    let c_dz = h.need(path, "dz_mean")?;
    let c_sem = h.find("dz_sem");
    let mut out = Vec::new();
    for rec in rdr.records() {
        let rec = rec.map_err(|source| TableError::Read { path: path.to_path_buf(), source })?;
        let cell = Cell { path, line: rec.position().map_or(0, |p| p.line()) };
        let text = rec.get(c_sp).unwrap_or("");
        let species: Species =
            text.parse().map_err(|_| cell.bad("species", text, "not a species (small or large)"))?;
        out.push((
            species,
            cell.float(&rec, c_phi, "phi_mean")?,
            cell.float(&rec, c_dz, "dz_mean")?,
            cell.opt_float(&rec, c_sem, "dz_sem")?,
        ));
    }
    Ok(out)
}

/// Write a profiles table atomically (its columns are [`ProfileRow`]'s fields).
pub fn write_profiles(path: &Path, table: &Profiles) -> Result<(), TableError> {
    write_atomic(path, |w| write_table(w, &ProfileRow::default(), &table.rows))
        .map_err(|source| TableError::Write { path: path.to_path_buf(), source })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::fs;

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("rims-tables-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        dir.join(name)
    }

    #[test]
    fn positions_round_trip() {
        let mut a = Particle::new(0, [1.0, 2.0, 3.0], 4.0, Species::Small);
        a.residual = Some(0.01);
        let mut b = Particle::new(1, [5.5, 6.25, 7.125], 8.0, Species::Large);
        b.particle = Some(7);
        a.particle = Some(3);
        let t = Positions::new(vec![a, b]);
        let path = tmp("pos.csv");
        write_positions(&path, &t).unwrap();
        let back = read_positions(&path).unwrap();
        assert_eq!(back, t);
    }

    #[test]
    fn unknown_quality_is_written_as_an_empty_cell_and_read_back() {
        // A sphere at the border with no voxel to compare has no residual; "inf" would be refused.
        let mut a = Particle::new(0, [1.0, 2.0, 3.0], 4.0, Species::Small);
        a.residual = Some(f64::INFINITY);
        a.uncertainty = Some(0.02);
        let path = tmp("inf.csv");
        write_positions(&path, &Positions::new(vec![a])).unwrap();
        let back = read_positions(&path).unwrap();
        assert_eq!(back.rows[0].residual, None);
        assert_eq!(back.rows[0].uncertainty, Some(0.02));
    }

    #[test]
    fn written_bytes_keep_the_format() {
        // The bytes are a contract with users' scripts (CONVENTIONS.md): header, fixed decimals,
        // empty cells, optional columns present for all rows or none, and an empty table's header.
        let path = tmp("format.csv");
        write_positions(&path, &Positions::default()).unwrap();
        assert_eq!(fs::read_to_string(&path).unwrap(), "frame,x,y,z,diameter,species\n");
        let mut a = Particle::new(0, [1.0, 2.0, 3.0], 4.0, Species::Small);
        a.particle = Some(3);
        a.residual = Some(0.01);
        let b = Particle::new(1, [5.5, 6.25, 7.125], 8.0, Species::Large);
        write_positions(&path, &Positions::new(vec![a, b])).unwrap();
        assert_eq!(
            fs::read_to_string(&path).unwrap(),
            "frame,particle,x,y,z,diameter,species,residual,uncertainty\n\
             0,3,1.000000,2.000000,3.000000,4.000000,small,0.010000,\n\
             1,,5.500000,6.250000,7.125000,8.000000,large,,\n"
        );
        write_positions(&path, &Positions::new(vec![b])).unwrap();
        assert_eq!(
            fs::read_to_string(&path).unwrap(),
            "frame,x,y,z,diameter,species\n1,5.500000,6.250000,7.125000,8.000000,large\n"
        );
        write_profiles(&path, &Profiles::default()).unwrap();
        assert_eq!(fs::read_to_string(&path).unwrap(), "frame,z,phi,nu_small,nu_large\n");
        let row = ProfileRow { frame: 2, z: 1.5, phi: Some(0.25), nu_small: None, nu_large: Some(f64::NAN) };
        write_profiles(&path, &Profiles::new(vec![row])).unwrap();
        assert_eq!(
            fs::read_to_string(&path).unwrap(),
            "frame,z,phi,nu_small,nu_large\n2,1.500000,0.250000,,\n"
        );
    }

    #[test]
    fn errors_name_line_and_column() {
        let path = tmp("bad.csv");
        fs::write(&path, "frame,x,y,z,diameter,species\n0,1,2,3,4,small\n0,1,NaN,3,4,small\n").unwrap();
        let e = read_positions(&path).unwrap_err().to_string();
        assert!(e.contains("line 3") && e.contains("`y`"), "{e}");
        fs::write(&path, "x,y,z,diameter,species\n1,2,3,4,small\n").unwrap();
        let e = read_positions(&path).unwrap_err().to_string();
        assert!(e.contains("missing column `frame`"), "{e}");
        fs::write(&path, "frame,x,y,z,diameter,species\n1,1,2,3,4,small\n0,1,2,3,4,small\n").unwrap();
        let e = read_positions(&path).unwrap_err().to_string();
        assert!(e.contains("line 3") && e.contains("in order"), "{e}");
        fs::write(&path, "frame,x,y,z,diameter,species\n0,1,2,3,4,medium\n").unwrap();
        assert!(read_positions(&path).unwrap_err().to_string().contains("species"));
    }
}
