//! anytop: character animation diffusion for skeletons of any topology (AnyTop, SIGGRAPH 2025), in Rust.
//!
//! Rooms: [`bvh`] (read/write), [`skeleton`] (hierarchy, topology, names, the one pose type [`skeleton::Animation`]), [`motion`] (the 13-feature
//! representation and its inverse), [`dataset`] (processed datasets, `preprocess`), [`augment`] (joint
//! removal / insertion), [`model`] and [`diffusion`] (the denoiser), [`train`], [`inference`] (checkpoints, skeletons and clips for a trained model), [`sample`], [`dift`]
//! (diffusion features, correspondence), [`segment`], [`inpaint`] (editing), [`eval`]. Shared helpers: [`math`], [`io`], [`error`].

// Index loops over several parallel arrays are kept as written where they mirror the formulas they
// implement (kernels, kinematics, metrics); iterator chains there would hide the math.
#![allow(clippy::needless_range_loop)]

pub mod augment;
pub mod bvh;
pub mod dataset;
pub mod diffusion;
pub mod dift;
pub mod error;
pub mod eval;
pub mod import;
pub mod inference;
pub mod inpaint;
pub mod io;
pub mod math;
pub mod model;
pub mod motion;
pub mod progress;
pub mod render;
pub mod sample;
pub mod segment;
pub mod skeleton;
pub mod synth;
pub mod text;
pub mod train;

pub use candle_core;
pub use error::{Error, Result};

/// Version of the feature layout written by `preprocess` (recorded in manifests and checkpoints).
pub const FEATURE_LAYOUT_VERSION: u32 = 1;
