//! nebula3d: 3D dust volumes of reflection nebulae from a single image, after Lintu et
//! al., "3D Reconstruction of Reflection Nebulae from a Single Image" (VMV 2007).
//!
//! Stages, one module each: `volume` (the HDF5 volume file), `render` (the forward
//! model on OpenCL and CPU), `output` (FITS and PNG), `synth` (synthetic nebulae),
//! `bench`; `cli` turns command lines into calls on them.

pub mod atomic;
pub mod bench;
pub mod catalog;
pub mod cli;
pub mod dust;
pub mod export;
pub mod ingest;
pub mod optimize;
pub mod output;
pub mod prepare;
pub mod reconstruct;
pub mod render;
pub mod scene;
pub mod spectral;
pub mod synth;
pub mod volume;
pub mod wcs;

/// "nebula3d X.Y.Z", recorded in every file the program writes.
pub fn version_string() -> String {
    format!("nebula3d {}", env!("CARGO_PKG_VERSION"))
}
