//! Issue 26: prepare on frames that are not a star field's: nebulae with no star at
//! all keep their pixels, quantised skies stay unbiased, crowded fields are
//! deblended, and processed pictures get the picture noise model.
#![allow(clippy::needless_range_loop)]

#[path = "common/mod.rs"]
mod common;
#[path = "common/frames.rs"]
mod frames;

use frames::{Spec, Storage, make_frame, score};
use nebula3d::prepare::{NoiseModel, PrepareOptions, StarLocator, prepare};

/// The share of the crop's frame pixels that carry no weight.
fn masked_share(p: &nebula3d::prepare::Prepared) -> f64 {
    let v = &p.fine.variance;
    v.iter().filter(|x| !x.is_finite()).count() as f64 / v.len() as f64
}

/// The generator's nebulae with no star at all (none in the field, none at the
/// centre), prepared with masking on and the star's place given, 20 seeds: the
/// issue's floor is at most 2% of the crop masked on every one. With no star on the
/// frame the half-maximum widths of the brightest peaks are the nebula's knots (8-18
/// px here); a fallback PSF that wide is not believed (`psf::MAX_UNMEASURED_FWHM`),
/// so the knots fail the point-source width test, and a broad knot's top is not a
/// clipped star.
#[test]
fn nebulae_without_stars_keep_their_pixels() {
    let dir = tempfile::tempdir().unwrap();
    let mut worst: f64 = 0.0;
    for seed in 0..20u64 {
        let mut spec = Spec::draw(seed, 192);
        spec.n_stars = 0;
        spec.star_snr = 0.0;
        spec.saturation = None;
        spec.write_saturate = false;
        spec.storage = Storage::Float32;
        let path = dir.path().join(format!("n{seed}.fits"));
        let t = make_frame(&spec, seed, &path);
        let p = prepare(
            &path,
            &PrepareOptions {
                star: StarLocator::Pixel(t.central.x + 1.0, t.central.y + 1.0),
                resolution: Some(64),
                ..Default::default()
            },
        )
        .unwrap_or_else(|e| panic!("seed {seed}: {e:#}"));
        let m = masked_share(&p);
        eprintln!(
            "seed {seed:2} fwhm {:.2} nebula S/N {:6.1}: {} sources, {:.2}% masked",
            spec.fwhm,
            spec.nebula_snr,
            p.sources.len(),
            100.0 * m
        );
        worst = worst.max(m);
    }
    assert!(
        worst <= 0.02,
        "a frame without stars lost {:.1}%",
        100.0 * worst
    );
}

/// A 16-bit frame whose quantum (BSCALE) is 0.5, 1 or 3 times the noise, its level
/// anywhere between two steps: the sky subtracted, averaged over the frame, is within
/// 0.35 sigma of the truth on average over 20 seeds per quantum (the mode's median
/// term no longer locks on a level), and within 2 sigma on every frame.
#[test]
fn the_sky_survives_quantisation() {
    let dir = tempfile::tempdir().unwrap();
    let mut worst: f64 = 0.0;
    for q in [0.5, 1.0, 3.0] {
        let mut biases = vec![];
        for seed in 0..20u64 {
            let mut spec = Spec::draw(1000 + seed, 256);
            spec.n_stars = spec.n_stars.min(60);
            // A faint nebula: the frame keeps its sky around it.
            spec.nebula_snr = 10.0;
            spec.saturation = None;
            spec.write_saturate = false;
            spec.grad = (0.0, 0.0);
            spec.curve = 0.0;
            // The level placed anywhere between two steps.
            let offset = (seed as f64 * 0.37) % 1.0;
            spec.storage = Storage::Scaled16 {
                bscale: q * spec.sigma,
                bzero: spec.sky + offset * q * spec.sigma,
            };
            let path = dir.path().join(format!("q{seed}.fits"));
            let t = make_frame(&spec, seed, &path);
            let p = prepare(
                &path,
                &PrepareOptions {
                    star: StarLocator::Pixel(t.central.x + 1.0, t.central.y + 1.0),
                    resolution: Some(32),
                    ..Default::default()
                },
            )
            .unwrap_or_else(|e| panic!("quantum {q}, seed {seed}: {e:#}"));
            let n = spec.n;
            let bias = (0..n * n)
                .map(|i| p.sky_model[i] as f64 - t.sky[i])
                .sum::<f64>()
                / (n * n) as f64
                / spec.sigma;
            biases.push(bias);
            worst = worst.max(bias.abs());
        }
        let mean = biases.iter().sum::<f64>() / biases.len() as f64;
        let max = biases.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        eprintln!(
            "quantum {q} sigma: sky bias mean {mean:+.3} sigma, worst {max:.3} sigma over 20 seeds"
        );
        assert!(
            mean.abs() <= 0.35,
            "quantum {q}: the sky biased by {mean} sigma on average"
        );
    }
    // Single frames (a bright star's wings, a nebula reaching the mesh) are not held
    // to the mean; none may be off by several sigma.
    assert!(worst <= 2.0, "a sky biased by {worst} sigma");
}

/// Crowded fields: 250 stars of beta 2.5 on a 256² frame with a nebula, several
/// seeds: at least 95% of the stars above 5 sigma masked or subtracted.
#[test]
fn crowded_fields_are_deblended() {
    let dir = tempfile::tempdir().unwrap();
    let (mut b, mut hnd) = (0, 0);
    for seed in 0..6u64 {
        let mut spec = Spec::draw(2000 + seed, 256);
        spec.n_stars = 250;
        spec.beta = 2.5;
        let path = dir.path().join(format!("c{seed}.fits"));
        let t = make_frame(&spec, seed, &path);
        let p = prepare(
            &path,
            &PrepareOptions {
                star: StarLocator::Pixel(t.central.x + 1.0, t.central.y + 1.0),
                resolution: Some(64),
                ..Default::default()
            },
        )
        .unwrap_or_else(|e| panic!("seed {seed}: {e:#}"));
        let s = score(&t, &p, Some(p.psf_beta));
        eprintln!(
            "seed {seed}: fwhm {:.2}: {}/{} stars handled, {:.1}% masked",
            spec.fwhm,
            s.stars_handled,
            s.stars_bright,
            100.0 * masked_share(&p)
        );
        b += s.stars_bright;
        hnd += s.stars_handled;
    }
    eprintln!("crowded: {hnd}/{b} = {:.1}%", 100.0 * hnd as f64 / b as f64);
    assert!(hnd as f64 >= 0.95 * b as f64, "{hnd} of {b} stars handled");
}

/// A processed picture (a clipped black point, values 0..255) whose errors are 10%
/// of its signal at the target's resolution gets the picture noise model with that
/// fraction, and its weights follow it; the same frame as calibrated (--noise sky)
/// keeps the sky's sigma.
#[test]
fn pictures_get_a_noise_model_of_their_own() {
    let dir = tempfile::tempdir().unwrap();
    let (n, up) = (64usize, 4usize);
    let side = n * up;
    let mut r = frames::Rand::new(7);
    let err: Vec<f64> = (0..n * n).map(|_| r.gauss()).collect();
    let c = side as f64 / 2.0;
    let data: Vec<f32> = (0..side * side)
        .map(|i| {
            let (x, y) = ((i % side) as f64, (i / side) as f64);
            let d2 = (x - c).powi(2) + (y - c).powi(2);
            let neb = 240.0 * (-d2 / (2.0 * 30.0f64.powi(2))).exp();
            let e = err[(i / side) / up * n + (i % side) / up];
            (neb * (1.0 + 0.1 * e) + 2.0 + 0.5 * r.gauss()).clamp(0.0, 255.0) as f32
        })
        .collect();
    let path = dir.path().join("picture.fits");
    common::write_fits_f32(&path, side, side, &data, &[]);
    let opts = |noise| PrepareOptions {
        star: StarLocator::Pixel(c + 0.5, c + 0.5),
        resolution: Some(n),
        mask_stars: false,
        background: nebula3d::prepare::Background::Constant,
        noise,
        ..Default::default()
    };
    let p = prepare(&path, &opts(NoiseModel::Auto)).unwrap();
    eprintln!("{}", p.noise.note());
    assert_eq!(p.noise.model, "picture");
    assert!(
        (p.noise.fraction - 0.1).abs() < 0.02,
        "fraction {}",
        p.noise.fraction
    );
    // A bright target pixel's variance is the fraction's, the sky's where faint.
    let k = (n / 2) * n + n / 2;
    let signal = p.target.value[k] as f64;
    let sd = (p.target.variance[k] as f64).sqrt();
    assert!(
        (sd / (p.noise.fraction * signal) - 1.0).abs() < 0.1,
        "sigma {sd} at signal {signal}"
    );
    let sky = prepare(&path, &opts(NoiseModel::Sky)).unwrap();
    assert_eq!(sky.noise.model, "sky");
    assert_eq!(sky.noise.fraction, 0.0);
    let sd_sky = (sky.target.variance[k] as f64).sqrt();
    assert!(
        (sd_sky - sky.sky_sigma / up as f64).abs() < 0.05 * sd_sky,
        "{sd_sky}"
    );
}
