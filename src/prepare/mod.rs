//! Prepare: turns a frame into the target the optimizer fits — a square,
//! background-free image centred on the illuminating star, with per-pixel weights
//! 1/sigma² that are zero wherever the model cannot explain the light.
//!
//! The PSF (FWHM and Moffat beta) is measured on isolated, unsaturated stars; point
//! sources are told from nebular knots by a PSF-width test; every star (the central
//! one included) is modelled with the PSF, its flux fitted on its unsaturated wings,
//! and subtracted; only its core, where the model is uncertain relative to the
//! noise of a target pixel, is masked. Saturation comes from `SATURATE` or from
//! flat-topped compact cores. The sky is a constant or, where the frame has a
//! gradient, a mesh.

pub mod bands;
mod locate;
mod masks;
pub mod noise;
mod outputs;
pub mod psf;
mod sky;
mod stars;
pub mod stats;
mod subtract;

pub use noise::{NoiseModel, NoiseNumbers};
pub use outputs::{checksum, mask_tint, provenance_cards, tinted, write_mask_png, write_outputs};
use psf::moffat_fwhm;
pub use psf::{Psf, moffat_alpha, moffat_radius};
pub use sky::Background;
pub use stats::{box_mean, clipped_stats, gaussian};

use crate::ingest::wcs::Wcs;
use crate::ingest::{Frame, ReadOptions, read_frame};
use anyhow::{Result, anyhow, bail};
use std::path::{Path, PathBuf};

/// Mask bits (the MASK extension of target.fits).
pub const MASK_BLANK: u8 = 1;
pub const MASK_STAR: u8 = 2;
pub const MASK_SATURATED: u8 = 4;
pub const MASK_GLARE: u8 = 8;
pub const MASK_USER: u8 = 16;

/// Where the illuminating star is.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum StarLocator {
    /// Find the brightest compact source near the frame's centre.
    Auto,
    /// Sky position in degrees (needs a WCS).
    RaDec(f64, f64),
    /// FITS 1-based pixel position.
    Pixel(f64, f64),
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PrepareOptions {
    pub read: ReadOptions,
    pub star: StarLocator,
    pub mask_stars: bool,
    pub mask_radius_scale: f64,
    pub user_mask: Option<PathBuf>,
    /// Crop side in frame pixels (default: the largest square inside the frame).
    pub crop: Option<usize>,
    /// Output side in pixels (default: the crop side).
    pub resolution: Option<usize>,
    /// PSF FWHM in pixels (default: measured on the frame's stars).
    pub psf_fwhm: Option<f64>,
    /// Detection threshold of foreground stars, in sigma of the matched filter.
    pub detect_sigma: f64,
    pub background: Background,
    /// What becomes of the central star's light.
    /// Settings from before the choice existed (checkpoints, volume files) meant a
    /// subtracted star.
    #[serde(default = "central_before_choice")]
    pub central_star: CentralMode,
    /// Further illuminating stars (by pixel or sky position), after `star`: placed
    /// in the box from their positions in the frame; the crop stays on `star`.
    #[serde(default)]
    pub other_stars: Vec<StarLocator>,
    /// The noise model of the weights (settings from before the choice: auto).
    #[serde(default = "noise_before_choice")]
    pub noise: NoiseModel,
}

fn noise_before_choice() -> NoiseModel {
    NoiseModel::Auto
}

fn central_before_choice() -> CentralMode {
    CentralMode::Subtract
}

/// What prepare does with the central star's light.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CentralMode {
    /// Its model is subtracted; masked where the model's error exceeds the noise.
    Subtract,
    /// Its model is subtracted and it is masked out to where its light falls below
    /// the noise (at most a quarter of the crop).
    Mask,
    /// Left in the target for the fit to model (`Prepared::central`); only blank and
    /// saturated pixels are masked.
    Keep,
}

crate::keywords!(CentralMode {
    Subtract => "subtract",
    Mask => "mask",
    Keep => "keep",
});

/// The central star as prepare modelled it, for a fit that models its light.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CentralStar {
    /// Centre relative to the centre of the crop, fine (frame) pixels, as
    /// `Prepared::star_offset_fine`.
    pub x: f64,
    pub y: f64,
    /// PSF FWHM (fine pixels) and Moffat beta of its model.
    pub fwhm: f64,
    pub beta: f64,
    /// Total counts (frame units summed over its PSF).
    pub flux: f64,
    /// Whether its core was clipped (the flux then comes from its wings).
    pub saturated: bool,
    /// Whether its light was left in the target (`--central-star keep`).
    pub left_in_target: bool,
}

impl Default for PrepareOptions {
    fn default() -> Self {
        Self {
            read: ReadOptions::default(),
            star: StarLocator::Auto,
            mask_stars: true,
            mask_radius_scale: 1.0,
            user_mask: None,
            crop: None,
            resolution: None,
            psf_fwhm: None,
            detect_sigma: 5.0,
            background: Background::Auto,
            central_star: CentralMode::Mask,
            other_stars: vec![],
            noise: NoiseModel::Auto,
        }
    }
}

/// A masked source, in frame pixels (FITS 1-based centre).
#[derive(Debug, Clone, PartialEq)]
pub struct Source {
    pub x: f64,
    pub y: f64,
    /// Peak above the local background (frame units); at least the saturation
    /// level for saturated sources.
    pub peak: f64,
    pub radius: f64,
    pub kind: u8,
    /// Fitted total flux (frame units × pixels); 0 where no model was fitted.
    pub flux: f64,
    /// Whether its model was subtracted (the mask then covers only its core).
    pub subtracted: bool,
}

/// A square image with variances (infinite where masked) that can be resampled to
/// any resolution; the target of every multiresolution level comes from here.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightedImage {
    pub side: usize,
    pub value: Vec<f32>,
    /// sigma² per pixel; `f32::INFINITY` where the pixel carries no information.
    pub variance: Vec<f32>,
    pub mask: Vec<u8>,
}

impl WeightedImage {
    pub fn weight(&self) -> Vec<f32> {
        self.variance
            .iter()
            .map(|&v| {
                if v.is_finite() && v > 0.0 {
                    1.0 / v
                } else {
                    0.0
                }
            })
            .collect()
    }

    /// Area-averaged resampling to `n × n`: a coarse pixel is the overlap-weighted
    /// mean of its valid fine pixels (surface brightness is kept), its variance that
    /// of the mean, `Σ a² σ² / (Σ a)²`; it is masked only when no valid fine pixel
    /// falls in it. Its mask bits are those covering more than half its area.
    pub fn resample(&self, n: usize) -> Result<Self> {
        if n == 0 {
            bail!("resolution must be at least 1 pixel");
        }
        if n > self.side {
            bail!("resolution {n} exceeds the crop of {} pixels", self.side);
        }
        let s = self.side;
        let f = s as f64 / n as f64;
        // Fine pixels overlapping coarse index k along one axis, with overlap lengths.
        let spans: Vec<Vec<(usize, f64)>> = (0..n)
            .map(|k| {
                let (lo, hi) = (k as f64 * f, (k + 1) as f64 * f);
                let mut v = vec![];
                let mut i = lo.floor() as usize;
                while (i as f64) < hi && i < s {
                    let a = (hi.min(i as f64 + 1.0) - lo.max(i as f64)).max(0.0);
                    if a > 1e-12 {
                        v.push((i, a));
                    }
                    i += 1;
                }
                v
            })
            .collect();
        let mut value = vec![0f32; n * n];
        let mut variance = vec![f32::INFINITY; n * n];
        let mut mask = vec![0u8; n * n];
        for cy in 0..n {
            for cx in 0..n {
                let (mut sa, mut sv, mut sa2v) = (0.0f64, 0.0f64, 0.0f64);
                let mut bits = [0f64; 8];
                for &(fy, ay) in &spans[cy] {
                    for &(fx, ax) in &spans[cx] {
                        let i = fy * s + fx;
                        let a = ax * ay;
                        for (b, acc) in bits.iter_mut().enumerate() {
                            if self.mask[i] & (1 << b) != 0 {
                                *acc += a;
                            }
                        }
                        let var = self.variance[i];
                        if var.is_finite() {
                            sa += a;
                            sv += a * self.value[i] as f64;
                            sa2v += a * a * var as f64;
                        }
                    }
                }
                let o = cy * n + cx;
                if sa > 0.0 {
                    value[o] = (sv / sa) as f32;
                    variance[o] = (sa2v / (sa * sa)) as f32;
                }
                for (b, acc) in bits.iter().enumerate() {
                    if *acc > 0.5 * f * f {
                        mask[o] |= 1 << b;
                    }
                }
            }
        }
        Ok(Self {
            side: n,
            value,
            variance,
            mask,
        })
    }
}

/// Everything `prepare` found and made.
#[derive(Debug, Clone)]
pub struct Prepared {
    pub frame_path: PathBuf,
    pub frame_origin: String,
    pub frame_size: (usize, usize),
    pub checksum: String,
    pub unit: String,
    pub sky: f64,
    pub sky_sigma: f64,
    pub gain: Option<f64>,
    /// The noise model of the weights and its parameters.
    pub noise: NoiseNumbers,
    pub psf_fwhm: f64,
    /// Moffat beta of the PSF.
    pub psf_beta: f64,
    /// Stars the PSF was measured on (0: the stated defaults).
    pub psf_stars: usize,
    /// What the PSF rests on, for the user.
    pub psf_note: String,
    /// Background model subtracted (Auto resolved) and its per-pixel values.
    pub background: Background,
    pub sky_model: Vec<f32>,
    /// Star models subtracted from the frame (full size, frame units).
    pub subtracted: Vec<f32>,
    /// The central star's fitted total counts (frame units summed over its PSF), and
    /// whether it was saturated (then the flux comes from its wings).
    pub star_flux: Option<f64>,
    pub star_saturated: bool,
    /// The central star's model (None where none was fitted).
    pub central: Option<CentralStar>,
    /// Star in the frame, FITS 1-based.
    pub star_frame: (f64, f64),
    /// How the star was located, for the user.
    pub star_note: String,
    /// The further stars in the frame (`PrepareOptions::other_stars`), FITS 1-based.
    pub other_stars_frame: Vec<(f64, f64)>,
    /// Their total counts where a star model was fitted within a PSF FWHM of each
    /// and it was not saturated (frame units, summed over the PSF).
    pub other_stars_flux: Vec<Option<f64>>,
    /// Crop: 0-based lower-left pixel and side.
    pub crop_origin: (usize, usize),
    /// The crop at full resolution: the source of every resampled level.
    pub fine: WeightedImage,
    /// The target at the requested resolution.
    pub target: WeightedImage,
    /// WCS of `target` (None when the frame has none).
    pub wcs: Option<Wcs>,
    pub wcs_fine: Option<Wcs>,
    pub sources: Vec<Source>,
    /// The frame as read, and its full-size mask (for mask.png).
    pub frame: Frame,
    pub frame_mask: Vec<u8>,
}

impl Prepared {
    /// The central star's total counts where photometry measured them on its
    /// unsaturated core (a saturated star's flux from its wings is too uncertain to
    /// set the luminosity; a magnitude and zero point do better then).
    pub fn star_counts(&self) -> Option<f64> {
        self.star_flux
            .filter(|c| !self.star_saturated && c.is_finite() && *c > 0.0)
    }

    /// Star position relative to the centre of the crop, in crop pixels (fine).
    pub fn star_offset_fine(&self) -> (f64, f64) {
        self.offset_fine(self.star_frame)
    }

    /// Every star's position relative to the centre of the crop (the primary first),
    /// in crop pixels (fine).
    pub fn star_offsets_fine(&self) -> Vec<(f64, f64)> {
        std::iter::once(self.star_frame)
            .chain(self.other_stars_frame.iter().copied())
            .map(|f| self.offset_fine(f))
            .collect()
    }

    fn offset_fine(&self, frame: (f64, f64)) -> (f64, f64) {
        let s = self.fine.side as f64;
        (
            frame.0 - 0.5 - self.crop_origin.0 as f64 - s / 2.0,
            frame.1 - 0.5 - self.crop_origin.1 as f64 - s / 2.0,
        )
    }

    /// Star position in the target, FITS 1-based.
    pub fn star_target(&self) -> (f64, f64) {
        let f = self.fine.side as f64 / self.target.side as f64;
        let (ox, oy) = self.star_offset_fine();
        let n = self.target.side as f64;
        (ox / f + n / 2.0 + 0.5, oy / f + n / 2.0 + 0.5)
    }

    pub fn count(&self, kind: u8) -> usize {
        self.sources.iter().filter(|s| s.kind == kind).count()
    }

    /// The central star's image for unit total counts on the `n × n` level, resampled
    /// from the fine crop exactly as `at_resolution(n)` resamples the target (surface
    /// brightness per fine pixel, row 0 at the bottom); the Moffat is sampled at pixel
    /// centres, as its fit and subtraction were. None without a model.
    pub fn central_psf_at(&self, n: usize) -> Result<Option<Vec<f64>>> {
        let Some(c) = self.central else {
            return Ok(None);
        };
        let s = self.fine.side;
        let alpha = moffat_alpha(c.fwhm, c.beta);
        let amp = (c.beta - 1.0) / (std::f64::consts::PI * alpha * alpha);
        // Fine pixel (i, j) has its centre at offset (i + 0.5 - s/2, j + 0.5 - s/2).
        let value: Vec<f32> = (0..s * s)
            .map(|k| {
                let dx = (k % s) as f64 + 0.5 - s as f64 / 2.0 - c.x;
                let dy = (k / s) as f64 + 0.5 - s as f64 / 2.0 - c.y;
                (amp * (1.0 + (dx * dx + dy * dy) / (alpha * alpha)).powf(-c.beta)) as f32
            })
            .collect();
        let img = WeightedImage {
            side: s,
            value,
            variance: vec![1.0; s * s],
            mask: vec![0; s * s],
        };
        Ok(Some(
            img.resample(n)?.value.iter().map(|&v| v as f64).collect(),
        ))
    }

    /// The target at another resolution, with its WCS.
    pub fn at_resolution(&self, n: usize) -> Result<(WeightedImage, Option<Wcs>)> {
        let img = self.fine.resample(n)?;
        let f = self.fine.side as f64 / n as f64;
        let wcs = self.wcs_fine.as_ref().map(|w| w.crop_resample(0.0, 0.0, f));
        Ok((img, wcs))
    }
}

/// Candidates from which a fallback PSF is first measured on quick models (fewer
/// are modelled in full at once, as before quick models existed).
const QUICK_FIRST: usize = 1000;

/// Measurements of a fallback PSF on the modelled stars (each with a provisional
/// profile from the one before).
const REMEASURE_TRIES: usize = 3;

/// Each further star's counts: the nearest unsaturated star model within one PSF
/// FWHM (at least 1.5 pixels) of its position (FITS 1-based), None where there is
/// none.
fn other_star_counts(
    stars: &[(f64, f64)],
    entries: &[subtract::Entry],
    fwhm: f64,
) -> Vec<Option<f64>> {
    let reach = fwhm.max(1.5);
    stars
        .iter()
        .map(|&(fx, fy)| {
            entries
                .iter()
                .filter(|e| e.part.is_none())
                .filter_map(|e| e.model)
                .map(|m| ((m.x + 1.0 - fx).hypot(m.y + 1.0 - fy), m.flux))
                .filter(|&(d, f)| d <= reach && f.is_finite() && f > 0.0)
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .map(|(_, f)| f)
        })
        .collect()
}

/// The whole preparation, a chain of stages that each do one thing (the functions
/// below and the stage modules): read, saturation, sky, PSF, detection, the central
/// star and crop, star models, the glare policy, masks, the target. Nothing is
/// written here; see `write_outputs`.
pub fn prepare(input: &Path, opts: &PrepareOptions) -> Result<Prepared> {
    prepare_with(input, opts, &mut |_| {})
}

/// Stages as `prepare_with` reports them (for a progress bar), in order.
pub const STAGES: [&str; 7] = [
    "reading",
    "sky",
    "PSF",
    "detecting sources",
    "modelling stars",
    "measuring the PSF on the models",
    "masks and target",
];

/// Times each stage on standard error when `NEBULA3D_PREPARE_TIMES` is set (for
/// profiling), and tells `stage` (a progress bar) which stage runs.
struct Stages<'a> {
    stage: &'a mut dyn FnMut(&str),
    t: std::time::Instant,
    name: &'static str,
    print: bool,
}

impl<'a> Stages<'a> {
    fn new(stage: &'a mut dyn FnMut(&str)) -> Self {
        let print = std::env::var_os("NEBULA3D_PREPARE_TIMES").is_some();
        stage(STAGES[0]);
        Self {
            stage,
            t: std::time::Instant::now(),
            name: STAGES[0],
            print,
        }
    }

    fn next(&mut self, name: &'static str) {
        if self.print {
            eprintln!(
                "prepare: {} took {:.3} s",
                self.name,
                self.t.elapsed().as_secs_f64()
            );
        }
        (self.stage)(name);
        self.t = std::time::Instant::now();
        self.name = name;
    }
}

/// `prepare`, telling `stage` the name of each stage (`STAGES`) as it starts.
pub fn prepare_with(
    input: &Path,
    opts: &PrepareOptions,
    stage: &mut dyn FnMut(&str),
) -> Result<Prepared> {
    check_options(opts)?;
    let mut stages = Stages::new(stage);
    let frame = read_frame(input, &opts.read)?;
    let ctx = |msg: String| anyhow!("{}: {msg}", input.display());
    require_signal(&frame).map_err(ctx)?;
    let (wcs, wcs_note) = frame_wcs(&frame, opts.star).map_err(ctx)?;
    let (w, h) = (frame.width, frame.height);
    let gain = frame.key_f64("GAIN").filter(|g| g.is_finite() && *g > 0.0);
    let unit = frame.key("BUNIT").unwrap_or_else(|| "adu".into());
    let picture = match opts.noise {
        NoiseModel::Sky => None,
        NoiseModel::Picture => Some("--noise picture".to_string()),
        NoiseModel::Auto => noise::picture_reason(&frame, gain),
    };

    stages.next(STAGES[1]);
    let sat = saturation(&frame);
    // Where the frame is clipped, the pixels at the clip are bounds: no fit uses them.
    let clipped = sat.clipped(&frame.data);
    let (sky, data, sky_sigma) = background(&frame, &sat, opts.background).map_err(ctx)?;
    // Detection and star fits see blank pixels filled from their neighbours (a blank
    // on a star's peak would hide the star); fits leave them out, the target masks them.
    let blank: Vec<bool> = data.iter().map(|v| !v.is_finite()).collect();
    let filled = stats::fill_blanks(&data, w, h);
    stages.next(STAGES[2]);
    let (psf, psf_note) = measure_psf(
        &data,
        &filled,
        w,
        h,
        &sat,
        &clipped,
        sky_sigma,
        opts.psf_fwhm,
        picture.is_some(),
    );
    let detect = |psf: &Psf, img: &[f32]| {
        let r_hp = ((3.0 * psf.fwhm).ceil() as usize).max(8);
        let hp = stars::high_pass(img, w, h, r_hp, sky_sigma);
        stars::candidates(
            &hp,
            w,
            h,
            sky_sigma,
            psf.fwhm,
            opts.detect_sigma,
            &sky.free,
            // The texture test where no measured profile tells stars from texture,
            // and on processed pictures, whose stars' widths vary with the stretch.
            psf.stars == 0 || picture.is_some(),
        )
    };
    stages.next(STAGES[3]);
    let cands = detect(&psf, &filled);

    let (star_frame, star_note) = locate::locate(
        opts.star,
        &frame,
        wcs.as_ref(),
        &sat,
        &cands,
        psf.fwhm,
        input,
    )?;
    let (sx, sy) = star_frame;
    if !(sx >= 0.5 && sx <= w as f64 + 0.5 && sy >= 0.5 && sy <= h as f64 + 0.5) {
        bail!(
            "{}: the star at pixel ({sx:.1}, {sy:.1}) is outside the {w}x{h} frame",
            input.display()
        );
    }
    let mut other_stars_frame = vec![];
    let mut star_note = star_note;
    for (k, &how) in opts.other_stars.iter().enumerate() {
        if how == StarLocator::Auto {
            bail!(
                "star {}: give its position (--star-pixel or --star-radec)",
                k + 2
            );
        }
        let ((x, y), note) =
            locate::locate(how, &frame, wcs.as_ref(), &sat, &cands, psf.fwhm, input)?;
        if !(x >= 0.5 && x <= w as f64 + 0.5 && y >= 0.5 && y <= h as f64 + 0.5) {
            bail!(
                "{}: star {} at pixel ({x:.1}, {y:.1}) is outside the {w}x{h} frame",
                input.display(),
                k + 2
            );
        }
        star_note += &format!("; star {}: {note}", k + 2);
        other_stars_frame.push((x, y));
    }
    let (x0, y0, side, resolution) = locate::crop(opts, star_frame, w, h, input)?;
    let star0 = (sx - 1.0, sy - 1.0);

    let sat_skip = stats::dilate(&sat.pixels, w, h, 1.5);
    let skip: Vec<bool> = sat_skip
        .iter()
        .zip(&blank)
        .zip(&clipped)
        .map(|((a, b), c)| *a || *b || *c)
        .collect();
    let scene = subtract::Scene {
        w,
        h,
        psf: &psf,
        sigma: sky_sigma,
        skip: &skip,
        sat_skip: &sat_skip,
        star: star0,
        sky_level: sky.level,
        picture: picture.is_some(),
    };
    stages.next(STAGES[4]);
    // A fallback PSF's first models only serve its measurement on them: quick ones
    // (the stars are modelled in full once the profile is settled).
    let first_depth = if psf.stars == 0 && cands.len() >= QUICK_FIRST {
        subtract::Depth::Quick
    } else {
        subtract::Depth::Full
    };
    let mut modelled = if opts.mask_stars {
        subtract::model_stars(
            &scene,
            &filled,
            &sat,
            cands.clone(),
            |i| detect(&psf, i),
            first_depth,
        )
    } else {
        subtract::Modelled {
            entries: vec![],
            work: filled.clone(),
            subtracted: vec![0f32; w * h],
        }
    };
    // A fallback PSF is measured again on the stars just modelled, each with its
    // neighbours subtracted, and the stars are modelled again with the measurement.
    // Where too few stars fit well, their median profile (not a measurement) models
    // the neighbours for one more try.
    let mut psf = psf;
    let mut psf_note = psf_note;
    if opts.mask_stars && psf.stars == 0 {
        stages.next(STAGES[5]);
        let bad = stats::dilate(&sat.pixels, w, h, 3.0);
        // Quick models first (a crowded photograph's thousands of sources take
        // seconds to model in full); where they do not settle the profile, the full
        // models of every trial, as the measurement needs on a hard frame.
        let depths = match first_depth {
            subtract::Depth::Quick => &[subtract::Depth::Quick, subtract::Depth::Full][..],
            subtract::Depth::Full => &[subtract::Depth::Full][..],
        };
        'depths: for &depth in depths {
            let fallback = if depth == first_depth {
                modelled.clone()
            } else {
                subtract::model_stars(
                    &scene,
                    &filled,
                    &sat,
                    cands.clone(),
                    |i| detect(&psf, i),
                    depth,
                )
            };
            modelled = fallback.clone();
            let mut trial = psf;
            for _ in 0..REMEASURE_TRIES {
                let sc = subtract::Scene {
                    psf: &trial,
                    ..scene
                };
                let got = subtract::remeasure_psf(&sc, &modelled, &bad, opts.psf_fwhm);
                if stages.print {
                    eprintln!(
                        "prepare: PSF trial ({depth:?}) FWHM {:.2} beta {:.2} on {} models: {got:?}",
                        trial.fwhm,
                        trial.beta,
                        modelled.entries.len()
                    );
                }
                match got {
                    Ok(p2) => {
                        psf_note = format!(
                            "PSF FWHM {:.2} px, Moffat beta {:.2}, measured on {} stars with their neighbours' models subtracted (too few isolated stars on the frame as read)",
                            p2.fwhm, p2.beta, p2.stars
                        );
                        psf = p2;
                        let sc = subtract::Scene { psf: &psf, ..scene };
                        let cands = detect(&psf, &filled);
                        modelled = subtract::model_stars(
                            &sc,
                            &filled,
                            &sat,
                            cands,
                            |i| detect(&psf, i),
                            subtract::Depth::Full,
                        );
                        break 'depths;
                    }
                    Err(Some((fwhm, beta))) => {
                        trial = Psf {
                            fwhm: opts.psf_fwhm.unwrap_or(fwhm),
                            beta,
                            ..psf
                        };
                        let sc = subtract::Scene {
                            psf: &trial,
                            ..scene
                        };
                        let cands = detect(&trial, &filled);
                        modelled = subtract::model_stars(
                            &sc,
                            &filled,
                            &sat,
                            cands,
                            |i| detect(&trial, i),
                            depth,
                        );
                    }
                    Err(None) => break,
                }
            }
            // Not a measurement: the models with the stated fallback stand.
            modelled = fallback;
        }
    }
    stages.next(STAGES[6]);
    // The sky again, on the frame without the star models: faint stars' wings and
    // blends no longer raise its boxes (nor its noise).
    let (mut sky, mut data, sky_sigma) = if opts.mask_stars {
        let clean: Vec<f32> = frame
            .data
            .iter()
            .zip(&modelled.subtracted)
            .map(|(v, m)| v - m)
            .collect();
        let mut f2 = frame.clone();
        f2.data = clean;
        let (sky2, _, sigma2) = background(&f2, &sat, opts.background).map_err(ctx)?;
        for ((wk, old), new) in modelled.work.iter_mut().zip(&sky.model).zip(&sky2.model) {
            *wk += old - new;
        }
        let data: Vec<f32> = frame
            .data
            .iter()
            .zip(&sky2.model)
            .map(|(v, b)| v - b)
            .collect();
        (sky2, data, sigma2)
    } else {
        (sky, data, sky_sigma)
    };
    if picture.is_some()
        && let Some((lo, _)) = noise::black_point(&frame)
    {
        noise::sky_below_black_point(
            &frame.data,
            lo,
            &mut sky.model,
            &mut data,
            &mut modelled.work,
        );
    }
    // The local noise, on the frame without any star (the central one's profile
    // would count as noise).
    let noise_factor: Vec<f32> = stats::local_noise(&modelled.work, w, h, 32, sky_sigma)
        .iter()
        .map(|v| (*v as f64 / sky_sigma) as f32)
        .collect();
    let other_stars_flux = other_star_counts(&other_stars_frame, &modelled.entries, psf.fwhm);
    let glare = masks::central_policy(opts.central_star, &mut modelled, w, h, 0.01 * sky_sigma);

    // Masks cover only where a star's model is uncertain by more than the noise of a
    // target pixel, which averages (crop / resolution)² frame pixels.
    let binning = (side as f64 / resolution as f64).max(1.0);
    // The picture model's fraction on the crop before the masks (blanks and
    // saturation left out): the central star's mask ends where its light falls
    // below that noise.
    let (picture_fraction, picture_level) = if picture.is_some() {
        let ok: Vec<bool> = (0..side * side)
            .map(|o| {
                let i = (o / side + y0) * w + o % side + x0;
                data[i].is_finite() && !sat_skip[i]
            })
            .collect();
        let crop_work: Vec<f32> = (0..side * side)
            .map(|o| modelled.work[(o / side + y0) * w + o % side + x0])
            .collect();
        let e = noise::picture_errors(&crop_work, &ok, side, resolution, sky_sigma);
        (e.fraction, e.level)
    } else {
        (0.0, 0.0)
    };
    let msc = masks::MaskScene {
        noise_factor: &noise_factor,
        w,
        h,
        psf: &psf,
        sat: &sat,
        floor: sky_sigma / binning,
        binning,
        scale: opts.mask_radius_scale,
        central: opts.central_star,
        star: star0,
        crop: side,
        fraction: picture_fraction,
        level: picture_level,
        signal: &modelled.work,
        stars: &modelled.subtracted,
    };
    if opts.mask_stars {
        masks::measured_errors(&msc, &skip, &modelled.work, &mut modelled.entries);
    }
    let mut mask = vec![0u8; w * h];
    masks::blank_mask(&frame.data, &mut mask);
    let sources = masks::star_masks(&msc, &modelled.entries, &mut mask);
    // A clipped pixel outside the saturated parts (a star's clipped peak) is no
    // measurement either.
    if opts.mask_stars {
        for (m, c) in mask.iter_mut().zip(&clipped) {
            if *c {
                *m |= MASK_SATURATED;
            }
        }
    }
    if opts.mask_stars {
        masks::grow_masks(&msc, &modelled.work, sky_sigma, &sources, &mut mask);
    }
    if let Some(mpath) = &opts.user_mask {
        user_mask(mpath, w, h, &mut mask)?;
    }

    let mut fine = crop_target(
        &modelled.work,
        &data,
        &mask,
        (x0, y0, side),
        w,
        sky_sigma,
        gain,
    );
    let noise = match &picture {
        Some(why) => {
            let ok: Vec<bool> = fine.variance.iter().map(|v| v.is_finite()).collect();
            let e = noise::picture_errors(&fine.value, &ok, side, resolution, sky_sigma);
            // The picture's errors follow its own signal, stars' light included.
            let signal: Vec<f32> = (0..side * side)
                .map(|o| {
                    let v = data[(o / side + y0) * w + o % side + x0];
                    if v.is_finite() { v } else { 0.0 }
                })
                .collect();
            noise::add_fraction(&mut fine, &signal, resolution, e.fraction);
            noise::add_level(&mut fine, resolution, e.level);
            NoiseNumbers {
                model: "picture".into(),
                why: why.clone(),
                sky_sigma,
                fraction: e.fraction,
                sky_level: e.level,
                level_pixels: e.below,
                pixels: e.pixels,
                resolution,
            }
        }
        None => NoiseNumbers {
            model: "sky".into(),
            why: match opts.noise {
                NoiseModel::Sky => "--noise sky".into(),
                _ => "a calibrated frame".into(),
            },
            sky_sigma,
            fraction: 0.0,
            sky_level: 0.0,
            level_pixels: 0,
            pixels: 0,
            resolution,
        },
    };
    if fine.variance.iter().all(|v| !v.is_finite()) {
        bail!(
            "{}: every pixel of the crop is masked; loosen the masks (--mask-radius-scale, --mask-stars off)",
            input.display()
        );
    }
    let target = fine.resample(resolution)?;
    stages.next("done");
    let glare_entry = glare.map(|k| modelled.entries[k]);
    let star_flux = glare_entry.and_then(|e| e.model.map(|m| m.flux));
    let star_saturated = glare_entry.is_some_and(|e| e.part.is_some());
    let central = glare_entry.and_then(|e| e.model).map(|m| CentralStar {
        x: m.x + 0.5 - x0 as f64 - side as f64 / 2.0,
        y: m.y + 0.5 - y0 as f64 - side as f64 / 2.0,
        fwhm: moffat_fwhm(m.alpha, m.beta),
        beta: m.beta,
        flux: m.flux,
        saturated: star_saturated,
        left_in_target: opts.central_star == CentralMode::Keep,
    });
    let f = side as f64 / resolution as f64;
    let wcs_fine = wcs
        .as_ref()
        .map(|w| w.crop_resample(x0 as f64, y0 as f64, 1.0));
    let wcs_target = wcs
        .as_ref()
        .map(|w| w.crop_resample(x0 as f64, y0 as f64, f));
    Ok(Prepared {
        frame_path: input.to_path_buf(),
        frame_origin: frame.origin.clone(),
        frame_size: (w, h),
        checksum: checksum(input)?,
        unit,
        sky: sky.level,
        sky_sigma,
        gain,
        noise,
        psf_fwhm: psf.fwhm,
        psf_beta: psf.beta,
        psf_stars: psf.stars,
        psf_note,
        background: sky.kind,
        sky_model: sky.model,
        subtracted: modelled.subtracted,
        star_flux,
        star_saturated,
        central,
        star_frame,
        other_stars_frame,
        other_stars_flux,
        star_note: match wcs_note {
            Some(n) => format!("{star_note}; {n}"),
            None => star_note,
        },
        crop_origin: (x0, y0),
        fine,
        target,
        wcs: wcs_target,
        wcs_fine,
        sources,
        frame,
        frame_mask: mask,
    })
}

fn check_options(opts: &PrepareOptions) -> Result<()> {
    if let Some(0) = opts.resolution {
        bail!("resolution must be at least 1 pixel");
    }
    if !(opts.mask_radius_scale.is_finite() && opts.mask_radius_scale > 0.0) {
        bail!("--mask-radius-scale must be a positive number");
    }
    Ok(())
}

/// A constant, zero or negative frame has nothing a nebula could explain; said before
/// any sky or mask is fitted to it.
fn require_signal(frame: &Frame) -> std::result::Result<(), String> {
    let (lo, hi) = frame
        .data
        .iter()
        .filter(|v| v.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    if lo == hi || hi <= 0.0 {
        return Err(format!(
            "the image holds no signal: its pixels range over [{lo}, {hi}] (a constant, zero or negative frame)"
        ));
    }
    Ok(())
}

/// The frame's WCS. One we cannot use only matters when the star is given by sky
/// position: with --star-pixel (or found automatically) the run goes on without it
/// and says so.
fn frame_wcs(
    frame: &Frame,
    star: StarLocator,
) -> std::result::Result<(Option<Wcs>, Option<String>), String> {
    match Wcs::from_cards(&frame.cards) {
        Ok(w) => Ok((w, None)),
        Err(e) if !matches!(star, StarLocator::RaDec(..)) => {
            Ok((None, Some(format!("WCS not used: {e}"))))
        }
        Err(e) => Err(format!("{e}")),
    }
}

/// Saturated pixels: candidates, then the shape test against a rough sky.
fn saturation(frame: &Frame) -> stars::Saturation {
    let (w, h) = (frame.width, frame.height);
    let header_sat = frame.key_f64("SATURATE").filter(|s| s.is_finite());
    let mut sat = stars::saturation_candidates(&frame.data, w, h, header_sat);
    let rough_sky = stats::median(&frame.data).unwrap_or(0.0);
    stars::saturation_confirm(&mut sat, &frame.data, w, h, rough_sky);
    sat
}

/// The sky model (saturation left out), the frame without it, and the sky's noise.
fn background(
    frame: &Frame,
    sat: &stars::Saturation,
    choice: Background,
) -> std::result::Result<(sky::Sky, Vec<f32>, f64), String> {
    let (w, h) = (frame.width, frame.height);
    let near_sat = stats::dilate(&sat.pixels, w, h, 2.0);
    let sky = sky::estimate(&frame.data, &near_sat, w, h, choice).map_err(|e| format!("{e}"))?;
    let data: Vec<f32> = frame
        .data
        .iter()
        .zip(&sky.model)
        .map(|(v, b)| v - b)
        .collect();
    let sigma = if sky.sigma > 0.0 {
        sky.sigma
    } else {
        1e-12_f64.max(stats::mad_sigma(&data))
    };
    Ok((sky, data, sigma))
}

/// The PSF measured on isolated, unsaturated stars, and what it rests on for the user
/// (on a processed picture, stars whose fit leaves up to 10% of their peak).
#[allow(clippy::too_many_arguments)]
fn measure_psf(
    data: &[f32],
    filled: &[f32],
    w: usize,
    h: usize,
    sat: &stars::Saturation,
    clipped: &[bool],
    sky_sigma: f64,
    given: Option<f64>,
    picture: bool,
) -> (Psf, String) {
    let hp0 = stars::high_pass(filled, w, h, 8, sky_sigma);
    let pre = gaussian(&hp0, w, h, 1.0);
    let prelim = stars::find_peaks(&hp0, &pre, w, h, 10.0 * stats::mad_sigma(&pre).max(1e-30));
    let bad = stats::dilate(&sat.pixels, w, h, 3.0);
    let start = psf::half_max_fwhm(&hp0, w, h, &prelim, &bad);
    let tol = if picture { 0.1 } else { 0.03 };
    let psf = psf::measure(
        data, w, h, &prelim, &bad, clipped, sky_sigma, start, given, tol,
    );
    let note = match (psf.stars, given) {
        (0, Some(f)) => format!(
            "PSF FWHM {f:.2} px as given, beta {:.2} (default: fewer than {} isolated, unsaturated, well-fitted stars for a measurement)",
            psf.beta,
            psf::MIN_PSF_STARS
        ),
        (0, None) if psf.provisional > 0 => format!(
            "PSF FWHM {:.2} px from {} well-fitted stars and beta {:.2} are defaults: fewer than {} isolated, unsaturated, well-fitted stars qualified for a measurement",
            psf.fwhm,
            psf.provisional,
            psf.beta,
            psf::MIN_PSF_STARS
        ),
        (0, None) => format!(
            "PSF FWHM {:.2} px (half-maximum width of the brightest unsaturated peaks, at least 1.5 px; 3 px without any or where they are wider than {} px, the nebula's knots) and beta {:.2} are defaults: fewer than {} isolated, unsaturated, well-fitted stars qualified for a measurement",
            psf.fwhm,
            psf::MAX_UNMEASURED_FWHM,
            psf.beta,
            psf::MIN_PSF_STARS
        ),
        (n, Some(f)) => format!(
            "PSF FWHM {f:.2} px as given, Moffat beta {:.2} measured on {n} isolated stars",
            psf.beta
        ),
        (n, None) => format!(
            "PSF FWHM {:.2} px, Moffat beta {:.2}, measured on {n} isolated, unsaturated stars",
            psf.fwhm, psf.beta
        ),
    };
    (psf, note)
}

/// The user's mask file: every non-zero or blank pixel is masked.
fn user_mask(path: &Path, w: usize, h: usize, mask: &mut [u8]) -> Result<()> {
    let m = read_frame(path, &ReadOptions::default())?;
    if (m.width, m.height) != (w, h) {
        bail!(
            "{}: the mask is {}x{} but the frame is {w}x{h}",
            path.display(),
            m.width,
            m.height
        );
    }
    for (o, v) in mask.iter_mut().zip(&m.data) {
        if !v.is_finite() || *v != 0.0 {
            *o |= MASK_USER;
        }
    }
    Ok(())
}

/// The crop at full resolution: the frame without its sky and star models, with the
/// noise of every unmasked pixel (the sky's, plus the photon noise of everything that
/// fell on it, stars included, where the gain is known).
fn crop_target(
    work: &[f32],
    data: &[f32],
    mask: &[u8],
    (x0, y0, side): (usize, usize, usize),
    w: usize,
    sky_sigma: f64,
    gain: Option<f64>,
) -> WeightedImage {
    let mut fine = WeightedImage {
        side,
        value: vec![0.0; side * side],
        variance: vec![f32::INFINITY; side * side],
        mask: vec![0; side * side],
    };
    for y in 0..side {
        for x in 0..side {
            let i = (y + y0) * w + x + x0;
            let o = y * side + x;
            fine.mask[o] = mask[i];
            if data[i].is_finite() {
                fine.value[o] = work[i];
                if mask[i] == 0 {
                    let poisson = gain.map(|g| (data[i] as f64).max(0.0) / g).unwrap_or(0.0);
                    fine.variance[o] = (sky_sigma * sky_sigma + poisson) as f32;
                }
            }
        }
    }
    fine
}
