//! What determines a run: the validated settings (also the checkpoint's schema),
//! the presets and the multiresolution schedule.

use crate::fit::optimize::{Order, Prior};
use crate::fit::strategy::OptimizerKind;
use crate::model::dust::Dust;
use crate::prepare::PrepareOptions;
use crate::render::Illumination;
use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Speed against accuracy: line-search tolerance, the relative decrease of Err per
/// sweep below which a level ends, and the most sweeps per level.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    Fast,
    Balanced,
    Accurate,
}

crate::keywords!(Preset { Fast => "fast", Balanced => "balanced", Accurate => "accurate" });

impl Preset {
    /// (line-search tolerance, sweep tolerance, max sweeps per level)
    pub fn tolerances(&self) -> (f64, f64, usize) {
        match self {
            Self::Fast => (1e-2, 1e-2, 4),
            Self::Balanced => (3e-3, 3e-3, 12),
            Self::Accurate => (1e-3, 1e-3, 40),
        }
    }

    /// The coarsest level of the default schedule: fast skips the 8³ level (its sweeps
    /// are cheap but its shape is redone at 16³ anyway), accurate starts at 4³.
    pub fn coarsest(&self) -> usize {
        match self {
            Self::Fast => 16,
            Self::Balanced => 8,
            Self::Accurate => 4,
        }
    }

    /// `coarsest` for a fit under `prior`: the random field starts at 8³ at the
    /// coarsest. At 4³ (a 6³ padded grid) the field is little more than its envelope,
    /// and on ideal_clumps64 that level set an overall density the finer levels kept:
    /// `--preset accurate` ended at 19 times the true mass, column optical depth median
    /// 0.97 against 0.06, graded good (docs/BENCHMARKS.md, "Presets under the field").
    pub fn coarsest_for(&self, prior: super::optimize::Prior) -> usize {
        match prior {
            super::optimize::Prior::Field => self.coarsest().max(8),
            _ => self.coarsest(),
        }
    }
}

/// Where each level's fit starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Init {
    /// The smallest density step everywhere (the first level), the split previous level after.
    #[default]
    Flat,
    /// The uniform-depth fit: every column constant along the line of sight, fitted to
    /// the image, at the start of every level (the baseline a prior must beat).
    UniformDepth,
    /// The uniform-depth fit at the coarsest level only, then the per-voxel sweeps
    /// (the split previous level at the later levels): the fit starts from a volume
    /// with depth extent instead of an empty one.
    UniformStart,
}

/// The start the command line uses when `--init` is not given.
pub const DEFAULT_INIT: Init = Init::UniformStart;

impl Init {
    /// Whether level `level` begins with the uniform-depth column fit.
    pub fn columns_at(&self, level: usize) -> bool {
        match self {
            Self::Flat => false,
            Self::UniformDepth => true,
            Self::UniformStart => level == 0,
        }
    }
}

crate::keywords!(Init { Flat => "flat", UniformDepth => "uniform-depth", UniformStart => "uniform-start" });

/// Factor over the least luminosity that makes the image reachable, when nothing
/// measures the star (`--star-luminosity auto` without counts or magnitude): at the
/// least luminosity the brightest pixels need opaque dust against the star with
/// nothing in between; four times it lets them be lit by dust of moderate depth.
/// The absolute dust scale is then a guess, and the run says so.
pub const REACHABLE_FACTOR: f64 = 4.0;

fn prior_none() -> Prior {
    Prior::None
}

/// Voxels this close to the star (in voxels of the new level) are not smoothed when
/// a level is split (see `fit::upsample`).
pub const SMOOTH_KEEP_RADIUS: f64 = 4.0;

/// Everything that determines a run's result; stored in the checkpoint and the
/// volume file. Paths are as given.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    pub input: PathBuf,
    pub out: PathBuf,
    /// The validated options of the prepare stage (its resolution is overridden by
    /// `resolution`).
    pub prepare: PrepareOptions,
    pub resolution: usize,
    pub levels: Vec<usize>,
    pub star_luminosity: f64,
    pub albedo: f64,
    pub g: f64,
    pub kappa: f64,
    pub cube_side: f64,
    pub length_unit: String,
    pub order: Order,
    pub preset: Preset,
    pub max_time: Option<f64>,
    pub backend: String,
    pub device: Option<usize>,
    pub checkpoint_every: f64,
    /// Gaussian sigma (voxels of the new level) applied after splitting each voxel
    /// into 8 between levels; 0 = plain split.
    pub smooth: f64,
    pub teff: Option<f64>,
    pub target_name: Option<String>,
    /// Weight of masked pixels, as a fraction of the median weight, after they are
    /// filled in from their neighbours (0: masked pixels do not count at all).
    pub masked_weight: f64,
    /// True when the star luminosity is the default (the run says so).
    #[serde(default)]
    pub luminosity_default: bool,
    /// The input as an absolute path when the run started, so that `resume` finds it
    /// from any folder (`input` stays as given, for the record).
    #[serde(default)]
    pub input_absolute: Option<PathBuf>,
    /// `--star-luminosity auto`: from the star's counts, its magnitude and a zero
    /// point, or the least reachable luminosity (see `fit::luminosity`); then
    /// `star_luminosity` is what the run found.
    #[serde(default)]
    pub luminosity_auto: bool,
    /// The star's magnitude in the frame's band (`--star-mag`, or the `--target`'s V).
    #[serde(default)]
    pub star_mag: Option<f64>,
    /// Magnitude of one count (`--zero-point`; else PHOTZP, MAGZPT or MAGZERO).
    #[serde(default)]
    pub zero_point: Option<f64>,
    /// The prior; checkpoints from before priors had none.
    #[serde(default = "prior_none")]
    pub prior: Prior,
    /// λ of the prior; None: set from the data so that chi² per pixel is about 1.
    #[serde(default)]
    pub prior_weight: Option<f64>,
    #[serde(default)]
    pub init: Init,
    /// Most per-voxel sweeps per level, over the preset's (0 with `--init
    /// uniform-depth`: the uniform-depth fit alone).
    #[serde(default)]
    pub sweeps: Option<usize>,
    /// Per-voxel uncertainty after the fit (`fit::uncertainty`); off by default.
    #[serde(default)]
    pub uncertainty: crate::fit::uncertainty::Mode,
    /// Distance in pc (`--distance`, or the `--target`'s): the run's length unit is
    /// then pc, the cube's side the crop's angle at that distance.
    #[serde(default)]
    pub distance_pc: Option<f64>,
    /// The frame's photometric band (`--band`; else the header's FILTER).
    #[serde(default)]
    pub band: Option<String>,
    /// The strategy that fits the density.
    #[serde(default)]
    pub optimizer: OptimizerKind,
    /// Illumination inside the gradient fit (`Auto`: fast only where its error on the
    /// level's starting densities stays below 1e-3, `render::auto`).
    #[serde(default)]
    pub fit_illumination: Illumination,
    /// Fit a residual sky plane with the density (gradient fit).
    #[serde(default = "switch_off")]
    pub fit_sky: Switch,
    /// Fit the central star's flux on its PSF (gradient fit; `Auto`: where prepare
    /// left the star's light in the target).
    #[serde(default = "switch_auto")]
    pub fit_star_flux: Switch,
    /// Per star (the primary first, as prepare places them): how its luminosity is
    /// set; star 0's `Given` means `star_luminosity` as found. Empty: one star.
    #[serde(default)]
    pub star_luminosities: Vec<crate::fit::luminosity::StarLuminosity>,
    /// The random-field prior's hyperparameters (`--prior field`).
    #[serde(default)]
    pub field: crate::fit::field::Hyper,
    /// How `--uncertainty` samples the posterior under `--prior field`.
    #[serde(default)]
    pub sampler: crate::fit::uncertainty::Sampler,
}

/// The strategy the command line uses when `--optimizer` is not given.
pub const DEFAULT_OPTIMIZER: OptimizerKind = OptimizerKind::Powell;

/// An option that is on, off, or left to the program.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Switch {
    On,
    Off,
    Auto,
}

crate::keywords!(Switch { On => "on", Off => "off", Auto => "auto" });

fn switch_off() -> Switch {
    Switch::Off
}

fn switch_auto() -> Switch {
    Switch::Auto
}

impl Settings {
    pub fn dust(&self) -> Result<Dust> {
        Ok(Dust::new(self.albedo, self.g, self.kappa)?)
    }

    pub fn prepare_options(&self) -> Result<PrepareOptions> {
        let mut p = self.prepare.clone();
        p.resolution = Some(self.resolution);
        Ok(p)
    }
}

/// Level sizes from the coarsest: halving `n` while the result stays >= 8, or `k` levels.
pub fn level_sizes(n: usize, k: Option<usize>) -> Result<Vec<usize>> {
    level_sizes_from(n, k, 8)
}

/// As `level_sizes`, halving while the result stays >= `coarsest`.
pub fn level_sizes_from(n: usize, k: Option<usize>, coarsest: usize) -> Result<Vec<usize>> {
    if n == 0 {
        bail!("resolution must be at least 1");
    }
    let mut sizes = vec![n];
    loop {
        let next = sizes.last().unwrap().div_ceil(2);
        let want_more = match k {
            Some(k) => sizes.len() < k,
            None => next >= coarsest,
        };
        if !want_more || next == *sizes.last().unwrap() || next < 1 {
            break;
        }
        sizes.push(next);
    }
    if let Some(k) = k {
        if k == 0 {
            bail!("--levels must be at least 1");
        }
        if sizes.len() < k {
            bail!(
                "{k} levels do not fit a resolution of {n} (at most {})",
                sizes.len()
            );
        }
    }
    sizes.reverse();
    Ok(sizes)
}
