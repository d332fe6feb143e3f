//! nebula3d: 3D dust volumes of reflection nebulae from a single image, after Lintu et
//! al., "3D Reconstruction of Reflection Nebulae from a Single Image" (VMV 2007).
//!
//! The modules are the pipeline's stages, and each depends only on those below it:
//!
//! - `cli`: the command line (argument types, lowering to settings, one file per
//!   command, progress and messages); nothing below imports it.
//! - `bench`: the benchmarks' fixtures and fits (ideal frames of known nebulae, their
//!   settings and scores); `cli::bench` times and prints them.
//! - `fit`: the reconstruction: settings, the per-voxel optimizer, levels, checkpoints,
//!   outputs and the report figure.
//! - `prepare`: sky, noise, masks, the crop and resampling that make the target.
//! - `ingest`: frames (FITS and pictures) and their WCS.
//! - `io`: files: FITS and PNG writers, the HDF5 volume file, exports, atomic writes.
//! - `render`: the forward model (OpenCL kernels and their pure-Rust mirror), spectral
//!   renders.
//! - `model`: the physics and the data it acts on: dust, the volume, the scene and
//!   camera, catalogs, synthetic nebulae.

pub mod batch;
pub mod bench;
pub mod cli;
pub mod error;
pub mod fit;
pub mod ingest;
pub mod io;
pub mod model;
pub mod prepare;
pub mod render;

/// "nebula3d X.Y.Z", recorded in every file the program writes.
pub fn version_string() -> String {
    format!("nebula3d {}", env!("CARGO_PKG_VERSION"))
}
