//! Scoring against ground truth: detections (`detect`) and links (`links`). Used by tests,
//! benchmarks and sweeps, and by `rims score`.

pub mod detect;
pub mod links;
