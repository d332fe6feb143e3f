//! Preparing synthetic frames whose truth is known, the bundled example, and bad input.
#![allow(clippy::needless_range_loop)]

mod common;

use common::nebula3d;
use fitsio::FitsFile;
use fitsio::images::{ImageDescription, ImageType};
use nebula3d::ingest::wcs::Wcs;
use nebula3d::model::synth::Rng;
use nebula3d::prepare::{
    MASK_GLARE, MASK_SATURATED, MASK_STAR, PrepareOptions, StarLocator, WeightedImage, prepare,
};
use std::path::Path;

const N: usize = 320;
const SKY: f64 = 100.0;
const SIGMA: f64 = 5.0;
const FWHM: f64 = 3.0;
const STAR: (f64, f64) = (160.3, 158.7); // 1-based

fn moffat(peak: f64, dx: f64, dy: f64) -> f64 {
    let beta = 2.5;
    let alpha = FWHM / (2.0 * (2f64.powf(1.0 / beta) - 1.0).sqrt());
    peak * (1.0 + (dx * dx + dy * dy) / (alpha * alpha)).powf(-beta)
}

fn nebula(x: f64, y: f64) -> f64 {
    let (dx, dy) = (x - STAR.0, y - STAR.1);
    300.0 * (-(dx * dx + dy * dy) / (2.0 * 35.0 * 35.0)).exp()
        + 120.0 * (-((x - 190.0).powi(2) + (y - 130.0).powi(2)) / (2.0 * 18.0 * 18.0)).exp()
}

struct Truth {
    stars: Vec<(f64, f64, f64)>,
    clean: Vec<f64>,
    starlight: Vec<f64>,
}

const WCS_KEYS: [(&str, &str); 8] = [
    ("CTYPE1", "RA---TAN"),
    ("CTYPE2", "DEC--TAN"),
    ("CRPIX1", "150.0"),
    ("CRPIX2", "170.0"),
    ("CRVAL1", "83.82"),
    ("CRVAL2", "-5.39"),
    ("CD1_1", "-2.8E-4"),
    ("CD2_2", "2.8E-4"),
];

fn write_frame(path: &Path, data: &[f32], wcs: bool, extra: &[(&str, f64)]) {
    let desc = ImageDescription {
        data_type: ImageType::Float,
        dimensions: &[N, N],
    };
    let mut f = FitsFile::create(path)
        .with_custom_primary(&desc)
        .open()
        .unwrap();
    let hdu = f.primary_hdu().unwrap();
    hdu.write_image(&mut f, data).unwrap();
    if wcs {
        for (k, v) in WCS_KEYS {
            match v.parse::<f64>() {
                Ok(x) => hdu.write_key(&mut f, k, x).unwrap(),
                Err(_) => hdu.write_key(&mut f, k, v).unwrap(),
            }
        }
        hdu.write_key(&mut f, "CD1_2", 1.0e-5).unwrap();
        hdu.write_key(&mut f, "CD2_1", 1.2e-5).unwrap();
    }
    for (k, v) in extra {
        hdu.write_key(&mut f, k, *v).unwrap();
    }
}

/// Sky + noise + nebula + a bright central star + foreground stars at known places.
fn synthetic_frame(path: &Path, seed: u64) -> Truth {
    let mut rng = Rng::new(seed);
    let mut stars = vec![];
    while stars.len() < 80 {
        let (x, y) = (
            rng.range(8.0, N as f64 - 8.0),
            rng.range(8.0, N as f64 - 8.0),
        );
        if ((x - STAR.0).powi(2) + (y - STAR.1).powi(2)).sqrt() < 25.0 {
            continue;
        }
        let peak = 3.0 * SIGMA * (100f64).powf(rng.uniform()); // 3 to 300 sigma
        stars.push((x, y, peak));
    }
    let mut clean = vec![0.0; N * N];
    let mut starlight = vec![0.0; N * N];
    let mut data = vec![0f32; N * N];
    for yi in 0..N {
        for xi in 0..N {
            let (x, y) = (xi as f64 + 1.0, yi as f64 + 1.0);
            let neb = nebula(x, y);
            let mut s = moffat(20000.0, x - STAR.0, y - STAR.1);
            for &(sx, sy, p) in &stars {
                if (x - sx).abs() < 40.0 && (y - sy).abs() < 40.0 {
                    s += moffat(p, x - sx, y - sy);
                }
            }
            let i = yi * N + xi;
            clean[i] = neb;
            starlight[i] = s;
            data[i] = (SKY + neb + s + SIGMA * rng.normal()) as f32;
        }
    }
    write_frame(path, &data, true, &[]);
    Truth {
        stars,
        clean,
        starlight,
    }
}

#[test]
fn synthetic_frame_is_prepared_as_the_truth_says() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("frame.fits");
    let truth = synthetic_frame(&path, 5);
    let wcs = Wcs::from_cards(
        &nebula3d::ingest::read_frame(&path, &Default::default())
            .unwrap()
            .cards,
    )
    .unwrap()
    .unwrap();
    let (ra, dec) = wcs.pixel_to_world(STAR.0, STAR.1);
    let p = prepare(
        &path,
        &PrepareOptions {
            star: StarLocator::RaDec(ra, dec),
            ..Default::default()
        },
    )
    .unwrap();
    // The star from RA/Dec, within 0.1 pixel.
    let (sx, sy) = p.star_frame;
    assert!(
        (sx - STAR.0).abs() < 0.1 && (sy - STAR.1).abs() < 0.1,
        "star at {sx},{sy}"
    );
    eprintln!("sky {} (true {SKY}), noise {}", p.sky, p.sky_sigma);
    assert!((p.sky - SKY).abs() < 0.1 * SIGMA, "sky {}", p.sky);
    assert!(
        (p.sky_sigma / SIGMA - 1.0).abs() < 0.1,
        "noise {}",
        p.sky_sigma
    );

    let m = &p.frame_mask;
    let bright: Vec<_> = truth.stars.iter().filter(|s| s.2 > 5.0 * SIGMA).collect();
    // Stars are modelled and subtracted; only cores whose model is uncertain are
    // masked. A star counts when it is masked or a subtracted model sits on it.
    let hit = bright
        .iter()
        .filter(|s| {
            m[(s.1 - 1.0).round() as usize * N + (s.0 - 1.0).round() as usize] & MASK_STAR != 0
                || p.sources.iter().any(|q| {
                    q.kind == MASK_STAR && q.subtracted && (q.x - s.0).hypot(q.y - s.1) <= 1.5
                })
        })
        .count();
    eprintln!(
        "masked or subtracted {hit} of {} stars brighter than 5 sigma; {} detections",
        bright.len(),
        p.count(MASK_STAR)
    );
    assert!(
        hit as f64 >= 0.95 * bright.len() as f64,
        "only {hit} of {} bright stars masked or subtracted",
        bright.len()
    );

    let (mut neb, mut lost) = (0usize, 0usize);
    for i in 0..N * N {
        if truth.clean[i] > SIGMA && truth.starlight[i] < 0.5 * SIGMA {
            neb += 1;
            if m[i] != 0 {
                lost += 1;
            }
        }
    }
    eprintln!("lost {lost} of {neb} star-free nebula pixels");
    assert!(neb > 5000);
    assert!(
        (lost as f64) <= 0.10 * neb as f64,
        "lost {lost} of {neb} star-free nebula pixels"
    );
    assert!(p.count(MASK_GLARE) == 1);

    // Residuals in units of the noise over the kept pixels: mean ~0, RMS ~1.
    let check = |img: &WeightedImage, clean: &[f64], what: &str, mean_tol: f64, rms_hi: f64| {
        let (mut s, mut s2, mut k) = (0.0, 0.0, 0usize);
        for i in 0..img.side * img.side {
            let v = img.variance[i];
            if v.is_finite() {
                let z = (img.value[i] as f64 - clean[i]) / (v as f64).sqrt();
                s += z;
                s2 += z * z;
                k += 1;
            }
        }
        let (mean, rms) = (s / k as f64, (s2 / k as f64).sqrt());
        eprintln!("{what}: {k} pixels, mean {mean:.3}, rms {rms:.3}");
        assert!(
            mean.abs() < mean_tol && rms > 0.9 && rms < rms_hi,
            "{what}: mean {mean}, rms {rms}"
        );
    };
    let side = p.fine.side;
    let (x0, y0) = p.crop_origin;
    let clean_crop: Vec<f64> = (0..side * side)
        .map(|i| truth.clean[(i / side + y0) * N + i % side + x0])
        .collect();
    check(&p.fine, &clean_crop, "full resolution", 0.1, 1.1);
    // At 64 pixels a side the noise is ~5x lower, so the uncertain cores grow to match.
    let p64 = prepare(
        &path,
        &PrepareOptions {
            star: StarLocator::RaDec(ra, dec),
            resolution: Some(64),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!((p64.fine.side, p64.crop_origin), (side, (x0, y0)));
    let coarse = p64.target.clone();
    let clean_img = WeightedImage {
        side,
        value: clean_crop.iter().map(|&v| v as f32).collect(),
        variance: p64.fine.variance.clone(),
        mask: p64.fine.mask.clone(),
    };
    let clean_coarse: Vec<f64> = clean_img
        .resample(64)
        .unwrap()
        .value
        .iter()
        .map(|&v| v as f64)
        .collect();
    // Stars are subtracted rather than masked out to where their light is below the
    // coarse noise, so stars below the detection limit stay in: the floors
    // (|mean| <= 0.35, rms <= 1.3) rather than the old masks' 0.1.
    check(&coarse, &clean_coarse, "resampled to 64", 0.35, 1.3);
}

#[test]
fn the_star_is_found_without_help_and_saturation_is_masked() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sat.fits");
    let mut rng = Rng::new(2);
    let sat = 30000.0;
    let mut data = vec![0f32; N * N];
    for yi in 0..N {
        for xi in 0..N {
            let (x, y) = (xi as f64 + 1.0, yi as f64 + 1.0);
            let mut v = SKY
                + nebula(x, y)
                + moffat(5e5, x - STAR.0, y - STAR.1)
                + moffat(2e5, x - 60.0, y - 250.0);
            // A bleed trail from the second star, down its column.
            if (xi as f64 - 59.0).abs() < 1.0 && y > 200.0 && y < 250.0 {
                v = 2.0 * sat;
            }
            v += SIGMA * rng.normal();
            data[yi * N + xi] = v.min(sat) as f32;
        }
    }
    write_frame(&path, &data, false, &[("SATURATE", sat)]);
    let p = prepare(&path, &PrepareOptions::default()).unwrap();
    let (sx, sy) = p.star_frame;
    assert!(
        (sx - STAR.0).abs() < 1.0 && (sy - STAR.1).abs() < 1.0,
        "found {sx},{sy}"
    );
    assert_eq!(p.count(MASK_SATURATED), 1, "{:?}", p.sources);
    for y in 201..249 {
        assert!(
            p.frame_mask[(y - 1) * N + 58] & MASK_SATURATED != 0,
            "trail row {y} not masked"
        );
    }
    assert!(
        p.frame_mask[(STAR.1.round() as usize - 1) * N + STAR.0.round() as usize - 1] & MASK_GLARE
            != 0
    );
}

#[test]
fn bad_requests_are_refused_without_output() {
    let dir = tempfile::tempdir().unwrap();
    let frame = dir.path().join("f.fits");
    synthetic_frame(&frame, 9);
    let nowcs = dir.path().join("nowcs.fits");
    // Not constant: a flat frame would be refused as having no signal first.
    let ramp: Vec<f32> = (0..N * N).map(|i| 1.0 + (i % N) as f32).collect();
    write_frame(&nowcs, &ramp, false, &[]);
    let f = frame.to_str().unwrap();
    let out = dir.path().join("out");
    let o = out.to_str().unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec![
                "prepare",
                f,
                "--crop",
                "400",
                "--star-pixel",
                "160,160",
                "--out",
                o,
            ],
            "larger than",
        ),
        (
            vec![
                "prepare",
                f,
                "--crop",
                "300",
                "--star-pixel",
                "40,40",
                "--out",
                o,
            ],
            "runs off the edge",
        ),
        (
            vec!["prepare", f, "--star-pixel", "500,20", "--out", o],
            "outside",
        ),
        (
            vec![
                "prepare",
                nowcs.to_str().unwrap(),
                "--star-radec",
                "83.8,-5.4",
                "--out",
                o,
            ],
            "has none",
        ),
        (
            vec!["prepare", f, "--resolution", "0", "--out", o],
            "--resolution",
        ),
        (
            vec!["prepare", f, "--resolution", "-4", "--out", o],
            "--resolution",
        ),
        (
            vec![
                "prepare",
                f,
                "--resolution",
                "4000",
                "--star-pixel",
                "160,160",
                "--out",
                o,
            ],
            "exceeds the crop",
        ),
        (
            vec!["prepare", f, "--hdu", "3", "--out", o],
            "does not exist",
        ),
        (
            vec!["prepare", "/nonexistent.fits", "--out", o],
            "no such file",
        ),
    ];
    for (args, needle) in cases {
        let r = nebula3d(&args);
        let e = String::from_utf8_lossy(&r.stderr);
        assert!(!r.status.success(), "{args:?} succeeded");
        assert!(
            e.contains(needle) && !e.contains("panicked"),
            "{args:?}: {e}"
        );
        assert_eq!(e.trim().lines().count(), 1, "{args:?}: {e}");
        assert!(!out.exists(), "{args:?} left output behind");
    }
}

#[test]
fn bundled_example_puts_hd200775_where_expected() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("prep");
    let r = nebula3d(&[
        "prepare",
        "examples/data/ngc7023.fits",
        "--star-radec",
        "315.40383,68.16328",
        "--resolution",
        "64",
        "--json",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let log: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    let (x, y) = (
        log["star_frame"][0].as_f64().unwrap(),
        log["star_frame"][1].as_f64().unwrap(),
    );
    assert!(
        ((x - 256.0).powi(2) + (y - 257.0).powi(2)).sqrt() < 2.0,
        "star at {x},{y}"
    );
    assert!(out.join("mask.png").exists());
    let mut f = FitsFile::open(out.join("target.fits")).unwrap();
    let hdu = f.hdu("WEIGHT").unwrap();
    let w: Vec<f32> = hdu.read_image(&mut f).unwrap();
    assert_eq!(w.len(), 64 * 64);
    let prim = f.primary_hdu().unwrap();
    let ctype: String = prim.read_key(&mut f, "CTYPE1").unwrap();
    assert_eq!(ctype, "RA---TAN");
}

#[test]
fn sky_of_pure_noise_is_unbiased() {
    let dir = tempfile::tempdir().unwrap();
    let mut errs = vec![];
    for seed in 0..4 {
        let path = dir.path().join(format!("n{seed}.fits"));
        let mut rng = Rng::new(100 + seed);
        let mut data: Vec<f32> = (0..N * N)
            .map(|_| (SKY + SIGMA * rng.normal()) as f32)
            .collect();
        data[(N / 2) * N + N / 2] += 2000.0;
        write_frame(&path, &data, false, &[]);
        let p = prepare(
            &path,
            &PrepareOptions {
                star: StarLocator::Pixel(161.0, 161.0),
                ..Default::default()
            },
        )
        .unwrap();
        errs.push((p.sky - SKY) / SIGMA);
    }
    eprintln!("sky errors in sigma: {errs:?}");
    // N² = 1e5 pixels: the standard error of the mean is 0.003 sigma.
    assert!(errs.iter().all(|e| e.abs() < 0.02), "{errs:?}");
}

/// A cube whose planes differ from the bundled frame by rounding-sized noise becomes
/// a luminance that differs as little; the sky estimate must not jump on that.
#[test]
fn sky_is_stable_under_rounding_of_the_frame() {
    let dir = tempfile::tempdir().unwrap();
    let lum =
        nebula3d::ingest::read_frame(Path::new("examples/data/ngc7023.fits"), &Default::default())
            .unwrap();
    let cube = dir.path().join("rgb.fits");
    {
        let desc = ImageDescription {
            data_type: ImageType::Float,
            dimensions: &[3, lum.height, lum.width],
        };
        let mut f = FitsFile::create(&cube)
            .with_custom_primary(&desc)
            .open()
            .unwrap();
        // Rounding-sized differences, as a real RGB cube has against its luminance.
        let mut rng = Rng::new(4);
        let planes: Vec<f32> = (0..3)
            .flat_map(|_| lum.data.clone())
            .map(|v| v + 3e-5 * rng.normal() as f32)
            .collect();
        f.primary_hdu()
            .unwrap()
            .write_image(&mut f, &planes)
            .unwrap();
    }
    let opts = PrepareOptions {
        star: StarLocator::Pixel(255.0, 258.0),
        resolution: Some(64),
        ..Default::default()
    };
    let a = prepare(Path::new("examples/data/ngc7023.fits"), &opts).unwrap();
    let b = prepare(&cube, &opts).unwrap();
    assert!(
        (a.sky - b.sky).abs() <= 1e-3 * a.sky_sigma,
        "sky {} vs {}",
        a.sky,
        b.sky
    );
}

#[test]
fn a_users_mask_is_applied_and_a_mismatched_one_refused() {
    let dir = tempfile::tempdir().unwrap();
    let frame = dir.path().join("f.fits");
    synthetic_frame(&frame, 3);
    let mut m = vec![0f32; N * N];
    for y in 20..40 {
        for x in 200..230 {
            m[y * N + x] = 1.0;
        }
    }
    let mask = dir.path().join("mask.fits");
    write_frame(&mask, &m, false, &[]);
    let opts = PrepareOptions {
        star: StarLocator::Pixel(STAR.0, STAR.1),
        mask_stars: false,
        user_mask: Some(mask),
        ..Default::default()
    };
    let p = prepare(&frame, &opts).unwrap();
    for y in 0..N {
        for x in 0..N {
            let user = p.frame_mask[y * N + x] & nebula3d::prepare::MASK_USER != 0;
            assert_eq!(user, m[y * N + x] != 0.0, "pixel ({x}, {y})");
        }
    }
    // Those pixels carry no weight in the target.
    let (x0, y0) = p.crop_origin;
    let side = p.fine.side;
    let i = (30 - y0) * side + (210 - x0);
    assert!(!p.fine.variance[i].is_finite());
    let small = dir.path().join("small.png");
    image::GrayImage::new(10, 10).save(&small).unwrap();
    let e = format!(
        "{:#}",
        prepare(
            &frame,
            &PrepareOptions {
                user_mask: Some(small),
                ..opts
            }
        )
        .unwrap_err()
    );
    assert!(e.contains("10x10") && e.contains("320x320"), "{e}");
}

#[test]
fn close_pairs_are_deblended() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pair.fits");
    let mut rng = Rng::new(8);
    let pair = [(100.0, 100.0), (105.0, 101.0)]; // 5 px apart, FWHM 3
    let mut data = vec![0f32; N * N];
    for yi in 0..N {
        for xi in 0..N {
            let (x, y) = (xi as f64 + 1.0, yi as f64 + 1.0);
            let mut v = SKY + moffat(5000.0, x - STAR.0, y - STAR.1) + SIGMA * rng.normal();
            for (sx, sy) in pair {
                v += moffat(400.0, x - sx, y - sy);
            }
            data[yi * N + xi] = v as f32;
        }
    }
    write_frame(&path, &data, false, &[]);
    let p = prepare(
        &path,
        &PrepareOptions {
            star: StarLocator::Pixel(STAR.0, STAR.1),
            ..Default::default()
        },
    )
    .unwrap();
    for (sx, sy) in pair {
        let near = p
            .sources
            .iter()
            .filter(|s| s.kind == MASK_STAR && (s.x - sx).abs() <= 1.0 && (s.y - sy).abs() <= 1.0)
            .count();
        assert_eq!(near, 1, "star at ({sx}, {sy}): {:?}", p.sources);
    }
}

/// The bundled photograph (processed, saturated stars, fine nebular texture): its
/// texture must not pass as stars, the central star HD 200775 (a flat-topped core at
/// about (256, 257)) must be found from OBJECT, and the PSF must rest on enough
/// stars or say that it fell back to the defaults.
#[test]
fn the_bundled_photograph_keeps_its_nebula_and_finds_its_star() {
    let p = prepare(
        Path::new("examples/data/ngc7023.fits"),
        &PrepareOptions {
            resolution: Some(64),
            ..Default::default()
        },
    )
    .unwrap();
    let n = p.target.side * p.target.side;
    let kept = p.target.variance.iter().filter(|v| v.is_finite()).count();
    assert!(
        kept as f64 >= 0.9 * n as f64,
        "kept {kept} of {n} target pixels"
    );
    let (x, y) = p.star_frame;
    assert!(
        (x - 256.0).hypot(y - 257.0) <= 3.0,
        "star at ({x:.1}, {y:.1}): {}",
        p.star_note
    );
    let min = nebula3d::prepare::psf::MIN_PSF_STARS;
    assert!(
        (p.psf_stars == 0 && p.psf_note.contains("defaults")) || p.psf_stars >= min.min(3),
        "PSF from {} stars: {}",
        p.psf_stars,
        p.psf_note
    );
}
