//! Limits: mutated and truncated TIFF headers and CSV tables, read in-process within a memory
//! budget. Every one must end in `Ok` or an error, never a panic; and a crafted header run through
//! the binary under an address-space limit must end in one `rims: error:` line, not an abort.
//!
//! The random part runs `RIMS_FUZZ_ITERATIONS` mutations per input (default 100, about a second)
//! from seeds offset by `RIMS_FUZZ_SEED` (default 0); `scripts/fuzz.sh` runs it over fresh seeds for
//! a fixed time budget. A mutation that panics is kept beside the scratch file as `*.panicked`.

use rand::{RngExt, SeedableRng};
use rims::io::stack::{BitDepth, ReadOptions, read_stack_with, write_tiff};
use rims::io::tables::{read_mean_dz, read_positions, read_profiles, read_tracks};
use rims::{Volume, VoxelSize};
use std::fs;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

mod common;
use common::claimed_tiff;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rims-fuzz-{}-{name}", std::process::id()));
    let _ = fs::remove_dir_all(&dir);
    fs::create_dir_all(&dir).unwrap();
    dir
}

fn iterations() -> usize {
    std::env::var("RIMS_FUZZ_ITERATIONS").ok().and_then(|s| s.parse().ok()).unwrap_or(100)
}

/// Write `bytes` to `path` and run `read` on it; a panic fails the test with the mutation named.
fn survives(path: &Path, bytes: &[u8], what: &str, read: &dyn Fn(&Path)) {
    fs::write(path, bytes).unwrap();
    if catch_unwind(AssertUnwindSafe(|| read(path))).is_err() {
        let keep = path.with_extension("panicked");
        fs::write(&keep, bytes).unwrap();
        panic!("reading {what} panicked; the input is kept as {}", keep.display());
    }
}

/// Deterministic mutations of `base`: every byte of the first `head` bytes set to 0, 0xff and
/// flipped, every truncation length in the head, then seeded random multi-byte mutations.
fn mutate_all(base: &[u8], head: usize, seed: u64, mut each: impl FnMut(&[u8], String)) {
    let head = head.min(base.len());
    for i in 0..head {
        for v in [0u8, 0xff, base[i] ^ 0x80, base[i].wrapping_add(1)] {
            let mut b = base.to_vec();
            b[i] = v;
            each(&b, format!("byte {i} = {v:#04x}"));
        }
        each(&base[..i], format!("truncated to {i} bytes"));
    }
    let offset: u64 = std::env::var("RIMS_FUZZ_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(0);
    let seed = seed + 1000 * offset;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    for n in 0..iterations() {
        let mut b = base.to_vec();
        for _ in 0..rng.random_range(1..6) {
            let i = rng.random_range(0..b.len());
            b[i] = match rng.random_range(0..4) {
                0 => 0,
                1 => 0xff,
                2 => b[i] ^ (1 << rng.random_range(0..8)),
                _ => rng.random(),
            };
        }
        if rng.random_range(0..4) == 0 {
            b.truncate(rng.random_range(0..b.len()));
        }
        each(&b, format!("random mutation {n} (seed {seed})"));
    }
}

fn small_stack(dir: &Path, depth: BitDepth) -> Vec<u8> {
    let voxel = VoxelSize::new(0.2, 0.3, 0.25).unwrap();
    let data = ndarray::Array3::from_shape_fn((3, 5, 7), |(j, k, i)| ((j * 31 + k * 7 + i) % 200) as f32);
    let path = dir.join("base.tif");
    write_tiff(&path, &Volume::new(data, voxel), depth).unwrap();
    fs::read(&path).unwrap()
}

#[test]
fn mutated_tiff_headers_end_in_an_error_or_a_stack_never_a_panic() {
    let dir = scratch("tiff");
    // A small budget: whatever a header claims, nothing bigger may be allocated.
    let opts = ReadOptions { memory_gb: 0.25, ..ReadOptions::default() };
    let path = dir.join("m.tif");
    let (ok, err) = (std::cell::Cell::new(0usize), std::cell::Cell::new(0usize));
    for (seed, depth) in [(1, BitDepth::Eight), (2, BitDepth::Sixteen)] {
        let base = small_stack(&dir, depth);
        // The IFDs follow the pixel data in files the tiff crate writes: mutate the whole file.
        mutate_all(&base, base.len(), seed, |bytes, what| {
            survives(&path, bytes, &what, &|p| match read_stack_with(p, &opts) {
                Ok(_) => ok.set(ok.get() + 1),
                Err(e) => {
                    let m = e.to_string();
                    assert!(m.contains("m.tif"), "{what}: the error does not name the file: {m}");
                    err.set(err.get() + 1);
                }
            });
        });
    }
    eprintln!("{} mutations still read, {} refused", ok.get(), err.get());
    assert!(err.get() > 0 && ok.get() > 0);
    fs::remove_dir_all(&dir).unwrap();
}

const POSITIONS: &str = "frame,x,y,z,diameter,species,chi2,low_confidence\n0,1.5,2.5,3.5,4,small,0.1,0\n0,9.5,2.5,3.5,8,large,0.2,0\n1,1.6,2.4,3.5,4,small,0.1,1\n";
const TRACKS: &str = "frame,particle,x,y,z,diameter,species\n0,0,1.5,2.5,3.5,4,small\n0,1,9.5,2.5,3.5,8,large\n1,0,1.6,2.4,3.5,4,small\n";
const PROFILES: &str =
    "frame,z,phi,nu_small,nu_large\n0,0.5,0.6,0.3,0.7\n0,1.5,0.58,0.31,0.69\n1,0.5,0.6,0.32,0.68\n";
const MEAN_DZ: &str = "species,phi_lo,phi_hi,phi_mean,n,dz_mean,dz_sem\nsmall,0,0.3,0.2,40,-1.05,0.007\nlarge,0,0.3,0.2,30,0.5,0.008\n";

#[test]
fn mutated_tables_end_in_an_error_or_a_table_never_a_panic() {
    let dir = scratch("csv");
    let path = dir.join("t.csv");
    let readers: [(&str, &str, &dyn Fn(&Path) -> Result<(), String>); 4] = [
        ("positions", POSITIONS, &|p| read_positions(p).map(drop).map_err(|e| e.to_string())),
        ("tracks", TRACKS, &|p| read_tracks(p).map(drop).map_err(|e| e.to_string())),
        ("profiles", PROFILES, &|p| read_profiles(p).map(drop).map_err(|e| e.to_string())),
        ("mean_dz", MEAN_DZ, &|p| read_mean_dz(p).map(drop).map_err(|e| e.to_string())),
    ];
    for (seed, (name, base, read)) in readers.into_iter().enumerate() {
        assert!(
            read(&{
                fs::write(&path, base).unwrap();
                path.clone()
            })
            .is_ok(),
            "the {name} base table must read"
        );
        mutate_all(base.as_bytes(), base.len(), seed as u64 + 10, |bytes, what| {
            survives(&path, bytes, &format!("{name}: {what}"), &|p| {
                if let Err(m) = read(p) {
                    assert!(m.contains("t.csv"), "{name}, {what}: the error does not name the file: {m}");
                }
            });
        });
    }
    fs::remove_dir_all(&dir).unwrap();
}

/// A 186-byte TIFF claiming 100000 × 100000 pixels, through the binary with 1 GiB of address space:
/// one error line and exit 1, where an allocation from the header would abort.
#[cfg(unix)]
#[test]
fn a_crafted_header_under_an_address_space_limit_is_one_error_line() {
    let dir = scratch("bomb");
    let mut b = claimed_tiff(100_000, 100_000, 8, 8, 60);
    b.resize(186, 0);
    let bomb = dir.join("bomb.tif");
    fs::write(&bomb, &b).unwrap();
    let script =
        format!("ulimit -v 1048576 && exec '{}' inspect '{}'", env!("CARGO_BIN_EXE_rims"), bomb.display());
    let out = std::process::Command::new("sh").arg("-c").arg(&script).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.starts_with("rims: error: ") && err.contains("bomb.tif"), "{err}");
    fs::remove_dir_all(&dir).unwrap();
}
