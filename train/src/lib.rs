//! Training of the OSIS network on a Sim4D (or any SemanticKITTI-layout) split, on the same
//! network code as inference: targets ([`sample`]), losses ([`losses`]), the loop ([`trainer`])
//! and its loss-curve picture ([`plot`]).

pub mod losses;
pub mod plot;
pub mod sample;
pub mod trainer;

pub use trainer::{train, TrainOptions, TrainReport};
