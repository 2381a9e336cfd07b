//! Everything that touches files: stacks (multi-page TIFF, slice folders), experiment folders,
//! CSV tables (all written through `csvfmt`), and atomic writes (temporary name, then rename) so a
//! crash never leaves a partial file under a final name.

pub mod atomic;
pub mod csvfmt;
pub mod experiment;
pub mod metadata;
pub mod stack;
pub mod tables;

pub use atomic::{write_atomic, write_atomic_bytes};
