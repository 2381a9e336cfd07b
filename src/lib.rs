//! rims: sphere centres, tracks and segregation physics from refractive-index-matched laser-sheet
//! scans of granular packings.
//!
//! Data flows one way through plain types: stack files → [`io`] → [`volume::Volume`] →
//! `preprocess` → `locate` → [`table::Positions`] → `link` → tracks → `fields` → `stats`, with
//! `theory` (segregation equation) and `synth` (synthetic scenes with ground truth) beside them.

pub mod campaign;
pub mod fields;
pub mod figures;
pub mod geometry;
pub mod io;
pub mod linalg;
pub mod link;
pub mod locate;
pub mod pipeline;
pub mod preprocess;
pub mod score;
pub mod settings;
pub mod stats;
pub mod synth;
pub mod table;
pub mod theory;
pub mod volume;

pub use geometry::{BoxMm, Grid, VoxelSize};
pub use table::{Particle, Positions, ProfileRow, Profiles, Species};
pub use volume::Volume;
