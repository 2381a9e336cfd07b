//! Scoring against ground truth: detections (`detect`), links (`links`) and a synthetic series' drift
//! (`drift`). Used by tests, benchmarks and sweeps, and by `rims score`.

pub mod detect;
pub mod drift;
pub mod links;
