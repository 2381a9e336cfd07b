//! Scoring pipeline output against ground truth (used by tests, benchmarks and sweeps).

pub mod links;
