//! The benchmarks' fixtures and fits: synthetic and ideal frames of known nebulae,
//! the settings that fit them with the true physics, scores against the truth, and
//! the multi-band fit of ideal bands through the level driver. `nebula3d bench`
//! (`cli::bench`) times them and prints the tables; tests use the frames. Not tests.

use crate::model::dust::Dust;
use crate::model::scene::{Camera, Scene, Star, ViewSpec};
use crate::model::synth;
use crate::model::volume::Volume;
use crate::render::{Backend, Illumination};
use anyhow::{Context, Result};
use glam::DVec3;
use std::time::Instant;

/// A synthetic frame for the reconstruction benchmark: the front view of a 64³
/// synthetic nebula at `side` pixels, plus sky, foreground stars and noise; returns
/// the path written and the truth volume.
pub fn synthetic_frame(path: &std::path::Path, side: usize, seed: u64) -> Result<(Volume, f64)> {
    let dust = Dust::default();
    let truth = synth::nebula(64, 64, 64, seed, 1.0, dust.kappa)?;
    let stars = [Star::new(DVec3::ZERO, 1.0)?];
    let scene = Scene::new(&truth, dust, &stars)?;
    let cam = Camera::new(ViewSpec::Front, &truth, Some(side), None)?;
    let mut img = crate::render::cpu::CpuBackend::new().render(&scene, &cam)?;
    let peak = img.max() as f64;
    // Noise per frame pixel: 0.1% of the brightest (star-adjacent) nebula pixel.
    let sigma = 1e-3 * peak;
    let mut rng = synth::Rng::new(seed ^ 0xABCD);
    let sky = 10.0 * sigma;
    let fwhm = 3.0;
    let alpha = fwhm / (2.0 * (2f64.powf(1.0 / 2.5) - 1.0).sqrt());
    // The illuminating star itself, unsaturated, as real frames show it.
    let mut fg: Vec<(f64, f64, f64)> = vec![(side as f64 / 2.0, side as f64 / 2.0, 5.0 * peak)];
    fg.extend((0..(side * side / 2000).max(10)).map(|_| {
        (
            rng.range(0.0, side as f64),
            rng.range(0.0, side as f64),
            peak * 10f64.powf(rng.range(-1.5, 0.5)),
        )
    }));
    for y in 0..side {
        for x in 0..side {
            let mut v = img.data[y * side + x] as f64 + sky + sigma * rng.normal();
            for &(sx, sy, a) in &fg {
                let r2 = (x as f64 + 0.5 - sx).powi(2) + (y as f64 + 0.5 - sy).powi(2);
                if r2 < 400.0 {
                    v += a * (1.0 + r2 / (alpha * alpha)).powf(-2.5);
                }
            }
            img.data[y * side + x] = v as f32;
        }
    }
    write_frame(path, &img)?;
    Ok((truth, sigma))
}

/// An ideal frame of `truth` (box side 1, star at the centre, luminosity 1): its
/// front view at the volume's own grid in the middle of a frame twice as wide (the
/// border is the sky that prepare measures), plus a sky of 10 sigma and Gaussian
/// noise of `noise` times the median lit pixel; no stars. Returns sigma.
pub fn ideal_frame(path: &std::path::Path, truth: &Volume, noise: f64, seed: u64) -> Result<f64> {
    let stars = [Star::new(DVec3::ZERO, 1.0)?];
    let scene = Scene::new(truth, Dust::default(), &stars)?;
    let cam = Camera::new(ViewSpec::Front, truth, None, Some(1))?;
    let img = crate::render::cpu::CpuBackend::new().render(&scene, &cam)?;
    let mut rng = synth::Rng::new(seed ^ 0xF00D);
    let (frame, sigma) = framed(&img, noise, &mut rng);
    write_frame(path, &frame)?;
    Ok(sigma)
}

/// Writes a benchmark frame: one image HDU in arbitrary units.
fn write_frame(path: &std::path::Path, img: &crate::render::Image) -> Result<()> {
    use crate::io::output::{Card, card, write_fits};
    write_fits(
        path,
        &[img],
        &vec![card("BUNIT", Card::Text("unit".into()), "")],
    )
}

/// The lit pixels of `img` (above 1e-6 of its peak), sorted.
fn lit_pixels(img: &crate::render::Image) -> Vec<f32> {
    let peak = img.max();
    let mut lit: Vec<f32> = img
        .data
        .iter()
        .copied()
        .filter(|&v| v > 1e-6 * peak)
        .collect();
    lit.sort_by(f32::total_cmp);
    lit
}

/// `img` in the middle of a frame twice as wide, on a sky of 10 sigma, with Gaussian
/// noise of sigma = `noise` times the median lit pixel; and sigma.
pub fn framed(
    img: &crate::render::Image,
    noise: f64,
    rng: &mut synth::Rng,
) -> (crate::render::Image, f64) {
    let lit = lit_pixels(img);
    let sigma = noise * lit[lit.len() / 2] as f64;
    let n = img.width;
    let side = 2 * n;
    let mut data = vec![0f32; side * side];
    for y in 0..side {
        for x in 0..side {
            let (ix, iy) = (x as i64 - (n / 2) as i64, y as i64 - (n / 2) as i64);
            let v = if (0..n as i64).contains(&ix) && (0..n as i64).contains(&iy) {
                img.data[iy as usize * n + ix as usize] as f64
            } else {
                0.0
            };
            data[y * side + x] = (v + 10.0 * sigma + sigma * rng.normal()) as f32;
        }
    }
    let frame = crate::render::Image {
        width: side,
        height: side,
        data,
    };
    (frame, sigma)
}

/// A two-star layout of `bench stars`: the second star's offset from the primary in
/// the box's mid-plane (cube sides; prepare places every further star at depth 0) and
/// its luminosity (the primary's is 1).
pub const STAR_LAYOUTS: [(f64, f64, f64); 3] =
    [(0.25, 0.0, 0.4), (0.0, -0.25, 0.4), (-0.177, 0.177, 0.25)];

/// An ideal frame of `truth` lit by `stars` (`ideal_frame`'s layout: the box in the
/// middle of a frame twice as wide, a sky of 10 sigma), the noise `noise` times the
/// 90th percentile of the lit pixels; returns sigma and the clean front view.
pub fn ideal_frame_stars(
    path: &std::path::Path,
    truth: &Volume,
    stars: &[Star],
    noise: f64,
    seed: u64,
) -> Result<(f64, crate::render::Image)> {
    let scene = Scene::new(truth, Dust::default(), stars)?;
    let cam = Camera::new(ViewSpec::Front, truth, None, Some(1))?;
    let img = crate::render::cpu::CpuBackend::new().render(&scene, &cam)?;
    let lit = lit_pixels(&img);
    // `framed` takes the noise as a fraction of the median lit pixel.
    let p90 = lit[(lit.len() * 9 / 10).min(lit.len() - 1)] as f64;
    let median = lit[lit.len() / 2] as f64;
    let mut rng = synth::Rng::new(seed ^ 0x57A2);
    let (frame, sigma) = framed(&img, noise * p90 / median, &mut rng);
    write_frame(path, &frame)?;
    Ok((sigma, img))
}

/// The fit's front view against the true clean view in noise units (rms over the
/// pixels more than 2 px from the primary star, as `shared/frames/score.py` does):
/// the fitted volume rendered by the CPU oracle with the true stars.
pub fn front_against_truth(
    fit: &Volume,
    stars: &[Star],
    clean: &crate::render::Image,
    sigma: f64,
) -> Result<f64> {
    let scene = Scene::new(fit, Dust::default(), stars)?;
    let cam = Camera::new(ViewSpec::Front, fit, None, Some(1))?;
    let img = crate::render::cpu::CpuBackend::new().render(&scene, &cam)?;
    let n = img.width;
    let (mut s, mut k) = (0.0, 0usize);
    for y in 0..n {
        for x in 0..n {
            let r = (x as f64 + 0.5 - n as f64 / 2.0).hypot(y as f64 + 0.5 - n as f64 / 2.0);
            if r > 2.0 {
                let d = (img.data[y * n + x] as f64 - clean.data[y * n + x] as f64) / sigma;
                s += d * d;
                k += 1;
            }
        }
    }
    Ok((s / k.max(1) as f64).sqrt())
}

/// A multi-band ideal frame of `truth`: `ideal_frame`'s layout (box in the middle of
/// a frame twice as wide, sky of 10 sigma, noise `noise` times each band's median lit
/// pixel), one plane per band of the bundled dust model, named by FILTERn, the star a
/// blackbody of `teff_k` with luminosity 1 in V. Returns each band's sigma.
pub fn ideal_bands_frame(
    path: &std::path::Path,
    truth: &Volume,
    bands: &[String],
    noise: f64,
    seed: u64,
    teff_k: f64,
) -> Result<Vec<f64>> {
    use crate::io::output::{Card, card, write_fits};
    let model = crate::model::catalog::DustModel::default_model();
    let kappa = Dust::default().kappa;
    let setups = crate::render::spectral::band_setups(&model, bands, "V", kappa, 1.0, teff_k)?;
    let cam = Camera::new(ViewSpec::Front, truth, None, Some(1))?;
    let mut rng = synth::Rng::new(seed ^ 0xF00D);
    let (mut planes, mut sigmas) = (vec![], vec![]);
    for s in &setups {
        let stars = [Star::new(DVec3::ZERO, s.luminosity)?];
        let img = crate::render::cpu::CpuBackend::new()
            .render(&Scene::new(truth, s.dust, &stars)?, &cam)?;
        let (plane, sigma) = framed(&img, noise, &mut rng);
        planes.push(plane);
        sigmas.push(sigma);
    }
    let mut header = vec![card("BUNIT", Card::Text("unit".into()), "")];
    for (k, s) in setups.iter().enumerate() {
        header.push(card(
            &format!("FILTER{}", k + 1),
            Card::Text(s.name.clone()),
            "",
        ));
    }
    write_fits(path, &planes.iter().collect::<Vec<_>>(), &header)?;
    Ok(sigmas)
}

/// Settings for a fit of an ideal frame of side `n` with the true physics.
pub fn ideal_settings(
    frame: &std::path::Path,
    out: &std::path::Path,
    n: usize,
    preset: crate::fit::Preset,
) -> Result<crate::fit::Settings> {
    let dust = Dust::default();
    let prep = crate::prepare::PrepareOptions {
        // The box's centre in the frame of `ideal_frame` (FITS 1-based), cropped to the box.
        star: crate::prepare::StarLocator::Pixel(n as f64 + 0.5, n as f64 + 0.5),
        mask_stars: false,
        crop: Some(n),
        ..Default::default()
    };
    Ok(crate::fit::Settings {
        sampler: Default::default(),
        prepare: prep,
        ..synthetic_settings(frame, out, n, dust, preset)?
    })
}

/// A fit of a synthetic frame of side `n` with the true physics (`dust`, L = 1, a
/// box of side 1), on the CPU, with the command line's defaults otherwise.
pub fn synthetic_settings(
    frame: &std::path::Path,
    out: &std::path::Path,
    n: usize,
    dust: Dust,
    preset: crate::fit::Preset,
) -> Result<crate::fit::Settings> {
    Ok(crate::fit::Settings {
        sampler: Default::default(),
        input: frame.to_path_buf(),
        out: out.to_path_buf(),
        prepare: crate::prepare::PrepareOptions::default(),
        resolution: n,
        levels: crate::fit::level_sizes_from(n, None, preset.coarsest())?,
        star_luminosity: 1.0,
        star_luminosities: vec![],
        field: Default::default(),
        albedo: dust.albedo,
        g: dust.g(),
        kappa: dust.kappa,
        cube_side: 1.0,
        length_unit: "cube".into(),
        order: crate::fit::optimize::Order::Shells,
        preset,
        max_time: None,
        backend: "cpu".into(),
        device: None,
        checkpoint_every: 1e9,
        smooth: 0.75,
        teff: None,
        target_name: None,
        masked_weight: 0.05,
        luminosity_default: false,
        luminosity_auto: false,
        star_mag: None,
        zero_point: None,
        prior: crate::fit::optimize::Prior::Smooth,
        prior_weight: None,
        init: crate::fit::settings::DEFAULT_INIT,
        sweeps: None,
        distance_pc: None,
        band: None,
        optimizer: crate::fit::settings::DEFAULT_OPTIMIZER,
        fit_illumination: Default::default(),
        fit_sky: crate::fit::settings::Switch::Off,
        fit_star_flux: crate::fit::settings::Switch::Off,
        input_absolute: None,
        uncertainty: Default::default(),
    })
}

/// Scores of a fitted volume against the truth.
#[derive(Debug, Clone, Copy)]
pub struct DepthScore {
    pub error_3d: f64,
    pub side_error: f64,
    pub mass_ratio: f64,
    pub peak_ratio: f64,
    pub residual_over_noise: f64,
}

pub fn score(truth: &Volume, fit: &Volume, residual_over_noise: f64) -> Result<DepthScore> {
    let (mut num, mut den) = (0.0, 0.0);
    for (a, b) in fit.density.iter().zip(&truth.density) {
        num += (*a as f64 - *b as f64).powi(2);
        den += (*b as f64).powi(2);
    }
    let dust = Dust::default();
    let stars = [Star::new(DVec3::ZERO, 1.0)?];
    let side = |v: &Volume| -> Result<crate::render::Image> {
        let scene = Scene::new(v, dust, &stars)?;
        let cam = Camera::new(ViewSpec::Side, v, None, Some(1))?;
        crate::render::cpu::CpuBackend::new().render(&scene, &cam)
    };
    let sum = |v: &Volume| v.density.iter().map(|&x| x as f64).sum::<f64>();
    let peak = |v: &Volume| v.density.iter().fold(0f32, |a, &b| a.max(b)) as f64;
    Ok(DepthScore {
        error_3d: (num / den).sqrt(),
        side_error: crate::render::relative_l2(&side(fit)?, &side(truth)?),
        mass_ratio: sum(fit) / sum(truth),
        peak_ratio: peak(fit) / peak(truth),
        residual_over_noise,
    })
}

/// One fit of an ideal frame: `variant` is a prior's name (from the flat start),
/// `prior@init` (e.g. `smooth@uniform-depth`), "uniform-depth" (the baseline alone)
/// or "default" (the settings `reconstruct` uses by default).
pub fn fit_ideal(
    frame: &std::path::Path,
    out: &std::path::Path,
    n: usize,
    variant: &str,
    preset: crate::fit::Preset,
) -> Result<(crate::fit::Outcome, f64, f64)> {
    fit_variant(ideal_settings(frame, out, n, preset)?, variant)
}

/// `fit_ideal`'s fit of `variant` from settings `s` (`ideal_settings` with any
/// changes: further stars, their luminosities), into `s.out`.
pub fn fit_variant(
    mut s: crate::fit::Settings,
    variant: &str,
) -> Result<(crate::fit::Outcome, f64, f64)> {
    let parse_err = |e: String| anyhow::anyhow!(e);
    // `VARIANT+gradient` / `VARIANT+powell`: the same fit with that strategy.
    let variant = match variant.rsplit_once('+') {
        Some((v, strategy)) => {
            s.optimizer = strategy.parse().map_err(parse_err)?;
            v
        }
        None => variant,
    };
    if variant == "uniform-depth" {
        s.prior = crate::fit::optimize::Prior::None;
        s.init = crate::fit::Init::UniformDepth;
        s.sweeps = Some(0);
    } else if variant == "default" {
        // What `reconstruct` does without options: the smooth prior, weight from the
        // data, `DEFAULT_INIT`.
        s.prior = crate::fit::optimize::Prior::Smooth;
        s.init = crate::fit::settings::DEFAULT_INIT;
    } else if let Some((prior, init)) = variant.split_once('@') {
        s.prior = prior.parse().map_err(parse_err)?;
        s.init = init.parse().map_err(parse_err)?;
    } else {
        // A prior alone: from the flat start.
        s.prior = variant.parse().map_err(parse_err)?;
        s.init = crate::fit::Init::Flat;
    }
    // The random field is fitted in its own coordinates: by the gradient strategy
    // unless `+newton` asked for Newton–CG.
    if s.prior == crate::fit::optimize::Prior::Field
        && s.optimizer != crate::fit::strategy::OptimizerKind::Newton
    {
        s.optimizer = crate::fit::strategy::OptimizerKind::Gradient;
    }
    let _ = std::fs::remove_dir_all(&s.out);
    let t0 = Instant::now();
    let o = crate::fit::run(&s, None, &mut crate::fit::Silent)?;
    let secs = t0.elapsed().as_secs_f64();
    let chi2 = o.log.last().map(|l| l.chi2_per_pixel).unwrap_or(f64::NAN);
    Ok((o, chi2.sqrt(), secs))
}

/// The bands of a multi-band `bench depth` variant: `bands-V`, `bands-BVR` (each
/// letter a band of the dust model), `lum-V`, `lum-BVR` (the same with the star's
/// luminosity fitted, not given); `@flat` after any: from the flat start.
pub fn band_variant(variant: &str) -> Option<Vec<String>> {
    let variant = variant.strip_suffix("@flat").unwrap_or(variant);
    let letters = variant
        .strip_prefix("bands-")
        .or_else(|| variant.strip_prefix("lum-"))?;
    Some(letters.chars().map(|c| c.to_string()).collect())
}

/// The star's temperature in the multi-band benchmark (a B9/A0 star, as many
/// reflection nebulae have): bluer than the dust's scattering alone makes it.
pub const BANDS_TEFF_K: f64 = 10_000.0;

/// A multi-band fit's scores.
pub struct BandsRun {
    pub score: DepthScore,
    pub seconds: f64,
    /// Per band chi² per pixel, the flux scale, the prior's weight.
    pub note: String,
}

/// Ideal multi-band targets of `truth` (box side 1, star at the centre, luminosity 1
/// in V, a `BANDS_TEFF_K` blackbody) rendered by the CPU oracle in each band with the
/// bundled dust model's albedo, g and opacity, noise 1% of each band's median lit
/// pixel; on the fit's own grid (no prepare, no sky: what the bands add to the fit
/// alone). Fitted in the level driver (`fit::bands::BandsLevels`, as `reconstruct
/// --bands` fits) with the smooth prior (λ from the data), the balanced preset,
/// coarse to fine (n/4, n/2, n), from the V band's uniform-depth start at n/4, the
/// same for every band set (`flat`: from the flat optical depth that fits the
/// bands best instead); `fit_luminosity`: with one free flux scale for all bands
/// (the luminosity from the data; the true one is 1).
pub fn fit_bands_ideal(
    truth: &Volume,
    bands: &[String],
    fit_luminosity: bool,
    flat: bool,
) -> Result<BandsRun> {
    use crate::fit::bands::FluxScale;
    use crate::model::catalog::DustModel;
    let n = truth.nx;
    let kappa = Dust::default().kappa;
    let model = DustModel::default_model();
    let illumination = Illumination::default();
    let t0 = Instant::now();
    // The targets: every band of the dust model that is asked for, V first for the start.
    let mut all: Vec<String> = vec!["V".into()];
    all.extend(
        bands
            .iter()
            .filter(|b| !b.eq_ignore_ascii_case("V"))
            .cloned(),
    );
    let setups = crate::render::spectral::band_setups(&model, &all, "V", kappa, 1.0, BANDS_TEFF_K)?;
    let cam = Camera::new(ViewSpec::Front, truth, None, Some(1))?;
    let mut rng = synth::Rng::new(0xBA4D5);
    let mut targets = vec![];
    for s in &setups {
        let stars = [Star::new(DVec3::ZERO, s.luminosity)?];
        let img = crate::render::cpu::CpuBackend::new()
            .render(&Scene::new(truth, s.dust, &stars)?, &cam)?;
        let mut lit: Vec<f64> = img
            .data
            .iter()
            .map(|&v| v as f64)
            .filter(|&v| v > 1e-6 * img.max() as f64)
            .collect();
        lit.sort_by(f64::total_cmp);
        let sigma = 1e-2 * lit[lit.len() / 2];
        let target: Vec<f64> = img
            .data
            .iter()
            .map(|&v| v as f64 + sigma * rng.normal())
            .collect();
        targets.push((target, vec![1.0 / (sigma * sigma); n * n]));
    }
    // Coarse to fine through the level driver, as `reconstruct --bands` fits: n/4,
    // n/2, n (targets averaged in blocks, weights summed), each level from the one
    // before upsampled; the first from V's uniform-depth column fit (V fitted first:
    // the same start for every band set), or (`flat`) from the flat optical depth
    // that fits the bands best (`scaled_start`).
    let fitted: Vec<String> = all
        .iter()
        .filter(|a| bands.iter().any(|b| b.eq_ignore_ascii_case(a)))
        .cloned()
        .collect();
    let at_level = |m: usize| -> Result<Vec<(Vec<f64>, Vec<f64>)>> {
        let f = n / m;
        Ok(all
            .iter()
            .zip(&targets)
            .filter(|(name, _)| fitted.contains(name))
            .map(|(_, (target, weight))| {
                // The mean of f² pixels, with the sum of their weights.
                let mut t = vec![0.0; m * m];
                let mut w = vec![0.0; m * m];
                for p in 0..n * n {
                    let q = (p / n / f) * m + (p % n) / f;
                    t[q] += target[p] / (f * f) as f64;
                    w[q] += weight[p];
                }
                (t, w)
            })
            .collect())
    };
    let run = tempfile::tempdir()?;
    let mut settings = synthetic_settings(
        &run.path().join("none.fits"),
        run.path(),
        n,
        Dust::default(),
        crate::fit::Preset::Balanced,
    )?;
    settings.levels = [n / 4, n / 2, n].into_iter().filter(|&m| m >= 4).collect();
    settings.init = if flat {
        crate::fit::Init::Flat
    } else {
        crate::fit::Init::UniformStart
    };
    settings.fit_illumination = illumination;
    let fit = crate::fit::bands::BandsLevels {
        settings: &settings,
        names: fitted.clone(),
        dust_model: model.clone(),
        targets: &at_level,
        star: DVec3::ZERO,
        l_ref: 1.0,
        teff: BANDS_TEFF_K,
        sky: false,
        flux: if fit_luminosity {
            FluxScale::Common
        } else {
            FluxScale::Fixed
        },
        scaled_flat_start: flat,
        unit: "image units".into(),
        run: None,
    };
    let levels = crate::fit::driver::run(
        crate::fit::driver::Run {
            settings: &settings,
            fit: &fit,
            input_checksum: "",
            free: &Default::default(),
            backend: &mut crate::render::cpu::CpuBackend::new(),
            device: None,
            started: t0,
        },
        None,
        &mut crate::fit::Silent,
    )?;
    let volume = levels.strategy.volume();
    let x = levels
        .strategy
        .gradient_state()
        .context("the bands' fit keeps its optical depths")?
        .x;
    let mut objective = fit.objective(n)?;
    objective.prior_weight = levels.prior_weight;
    let npix = objective.pixels() as f64;
    let r = crate::fit::bands::BandsFit {
        terms: objective.evaluate(&x).0,
        x,
        prior_weight: levels.prior_weight,
    };
    let score = score(truth, &volume, (r.terms.chi2 / npix).sqrt())?;
    let per_band: Vec<String> = r
        .terms
        .bands
        .iter()
        .map(|b| format!("chi²/px {} {:.2}", b.name, b.chi2 / b.pixels.max(1) as f64))
        .collect();
    let lum = if fit_luminosity {
        format!(", luminosity fitted {:.3} (true 1)", r.terms.bands[0].scale)
    } else {
        String::new()
    };
    Ok(BandsRun {
        score,
        seconds: t0.elapsed().as_secs_f64(),
        note: format!(
            "{}{lum}, {} sweeps, λ {:.3e}",
            per_band.join(", "),
            levels.log.len(),
            r.prior_weight
        ),
    })
}
