//! How every CSV table is written: rows are structs deriving `Serialize`, the header their field
//! names, the cells in the formats of CONVENTIONS.md.
//!
//! csv's own f64 cells (ryu: `1.0`, `1e-7`) are not the tables' format, so every f64 field names
//! one of the formats here with `#[serde(serialize_with = "...")]`: [`fixed6`] (positions,
//! heights), [`display`] (statistics: Rust's shortest round-trip `Display`, `1`, `0.0000001`), and
//! their optional forms, an empty cell when there is no value.

use serde::{Serialize, Serializer};
use std::fmt::Display;
use std::io::{self, Write};

/// `{:.6}`: positions and heights in mm to a nanometre, always six decimals, so tables diff well.
pub fn fixed6<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    s.collect_str(&format_args!("{v:.6}"))
}

/// [`fixed6`] or an empty cell for an unknown or non-finite value, which the readers take back as
/// unknown (they refuse "inf").
pub fn opt_fixed6<S: Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
    match v.filter(|v| v.is_finite()) {
        Some(v) => fixed6(&v, s),
        None => s.serialize_none(),
    }
}

/// The value's `Display`: for f64 the shortest text that reads back to the same number.
pub fn display<T: Display, S: Serializer>(v: &T, s: S) -> Result<S::Ok, S::Error> {
    s.collect_str(v)
}

/// [`display`] or an empty cell for `None`.
pub fn opt_display<T: Display, S: Serializer>(v: &Option<T>, s: S) -> Result<S::Ok, S::Error> {
    match v {
        Some(v) => s.collect_str(v),
        None => s.serialize_none(),
    }
}

/// A group of columns a table has or has not as a whole (positions' `particle`, or `residual,
/// uncertainty`): csv flattens a sequence of structs into the record, so `Some` is the group's
/// columns and `None` no columns at all (where an `Option` field would still be one empty cell).
pub struct Group<T>(pub Option<T>);

impl<T: Serialize> Serialize for Group<T> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(&self.0)
    }
}

/// Write a table: the header from the field names of `columns` (any row of the table's shape; its
/// values are not written), then `rows`, `\n`-terminated and quoted only where a cell needs it (csv's
/// defaults). csv writes a header only with a first row, and an empty table keeps its header.
pub fn write_table<R: Serialize>(
    w: &mut impl Write,
    columns: R,
    rows: impl IntoIterator<Item = R>,
) -> io::Result<()> {
    let mut probe = csv::Writer::from_writer(Vec::new());
    probe.serialize(&columns).map_err(io_error)?;
    let probe = probe.into_inner().map_err(|e| e.into_error())?;
    let header_end = probe.iter().position(|&b| b == b'\n').map_or(0, |i| i + 1);
    w.write_all(&probe[..header_end])?;
    let mut csv = csv::WriterBuilder::new().has_headers(false).from_writer(w);
    for row in rows {
        csv.serialize(row).map_err(io_error)?;
    }
    csv.flush()
}

/// The io::Error underneath, so that a full disk still reads as one; anything else (a row type
/// csv cannot flatten, a bug) becomes an io::Error of its own.
fn io_error(e: csv::Error) -> io::Error {
    if !e.is_io_error() {
        return io::Error::other(e);
    }
    match e.into_kind() {
        csv::ErrorKind::Io(e) => e,
        kind => io::Error::other(format!("{kind:?}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Serialize)]
    struct Row {
        #[serde(serialize_with = "fixed6")]
        x: f64,
        #[serde(serialize_with = "display")]
        y: f64,
        #[serde(serialize_with = "opt_display")]
        z: Option<f64>,
        #[serde(serialize_with = "opt_fixed6")]
        q: Option<f64>,
    }

    #[derive(Serialize)]
    struct Id {
        id: u64,
    }

    fn table<R: Serialize>(columns: R, rows: Vec<R>) -> String {
        let mut out = Vec::new();
        write_table(&mut out, columns, rows).unwrap();
        String::from_utf8(out).unwrap()
    }

    #[test]
    fn cells_keep_the_tables_formats() {
        let row = |x, y, z, q| Row { x, y, z, q };
        let text = table(
            row(0.0, 0.0, None, None),
            vec![row(1.0, 1.0, Some(1e-7), Some(f64::INFINITY)), row(0.25, 0.1, None, Some(2.0))],
        );
        assert_eq!(text, "x,y,z,q\n1.000000,1,0.0000001,\n0.250000,0.1,,2.000000\n");
    }

    #[test]
    fn an_empty_table_keeps_its_header_and_groups_come_and_go_whole() {
        let with = (Id { id: 0 }, Group(Some(Id { id: 0 })));
        assert_eq!(table(with, vec![]), "id,id\n");
        let without = (Id { id: 0 }, Group(None::<Id>));
        assert_eq!(table(without, vec![(Id { id: 3 }, Group(None))]), "id\n3\n");
    }
}
