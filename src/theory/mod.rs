//! Continuum segregation theory (SCIENCE.md §4): flux functions, a conservative solver for the
//! segregation equation, and least-squares fits with model choice. Depends on no image code.

pub mod fit;
pub mod flux;
pub mod particles;
pub mod solve;

pub use flux::{Flux, FluxError, FluxKind, Normalisation};
pub use solve::{Initial, Limiter, Order, Solution, SolveError, SolveParams, SolveSettings, solve};
