//! Positions and tracks tables that parse but cannot be right: one particle listed twice, a track id
//! twice in a frame, a track changing species. Every reader refuses them with the file and lines.

use rims::io::tables::{TableError, read_positions, read_tracks};
use std::fs;
use std::path::PathBuf;

fn file(name: &str, text: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rims-tables-{}", std::process::id()));
    fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    fs::write(&path, text).unwrap();
    path
}

const HEADER: &str = "frame,x,y,z,diameter,species,particle\n";

#[test]
fn a_table_with_every_row_twice_is_refused_with_both_lines() {
    let rows = "0,10,10,10,4,small,\n0,20,10,10,8,large,\n";
    let path = file("twice.csv", &format!("{HEADER}{rows}{rows}"));
    let e = read_positions(&path).unwrap_err();
    assert!(matches!(e, TableError::Coincident { line: 2, other: 4, frame: 0, .. }), "{e:?}");
    let m = e.to_string();
    assert!(m.contains("twice.csv") && m.contains("lines 2 and 4") && m.contains("listed twice"), "{m}");
    // Touching spheres are far from coincident and read fine.
    let path = file("touching.csv", &format!("{HEADER}0,10,10,10,4,small,\n0,14,10,10,4,small,\n"));
    assert_eq!(read_positions(&path).unwrap().rows.len(), 2);
}

#[test]
fn a_track_id_twice_in_one_frame_is_refused() {
    let text = format!("{HEADER}0,10,10,10,4,small,1\n0,30,10,10,4,small,1\n1,10,10,11,4,small,1\n");
    let path = file("id_twice.csv", &text);
    for e in [read_positions(&path).unwrap_err(), read_tracks(&path).unwrap_err()] {
        let m = e.to_string();
        assert!(m.contains("id_twice.csv") && m.contains("particle 1 appears twice in frame 0"), "{m}");
    }
}

#[test]
fn a_track_that_changes_species_is_refused() {
    let text = format!("{HEADER}0,10,10,10,4,small,7\n1,10,10,11,8,large,7\n");
    let path = file("switch.csv", &text);
    let m = read_tracks(&path).unwrap_err().to_string();
    assert!(m.contains("switch.csv") && m.contains("line 3") && m.contains("particle 7 is large"), "{m}");
}

#[test]
fn tracks_need_an_id_on_every_row_and_consistent_tracks_read() {
    let path = file("no_id.csv", &format!("{HEADER}0,10,10,10,4,small,\n"));
    let m = read_tracks(&path).unwrap_err().to_string();
    assert!(m.contains("no_id.csv") && m.contains("line 2") && m.contains("`particle` id"), "{m}");
    // Positions without ids are a positions table, not tracks.
    assert_eq!(read_positions(&path).unwrap().rows.len(), 1);
    let good = "0,10,10,10,4,small,1\n0,20,10,10,8,large,2\n1,10,10,11,4,small,1\n1,20,10,11,8,large,2\n";
    let path = file("good.csv", &format!("{HEADER}{good}"));
    assert_eq!(read_tracks(&path).unwrap().rows.len(), 4);
}

#[test]
fn line_numbers_hold_for_windows_line_endings() {
    let text = "frame,x,y,z,diameter,species,particle\r\n0,10,10,10,4,small,7\r\n1,10,10,11,8,large,7\r\n";
    let path = file("crlf.csv", text);
    let m = read_tracks(&path).unwrap_err().to_string();
    assert!(m.contains("line 3") && m.contains("on line 2"), "{m}");
}
