//! Fit quality gates and reports (issue 21): a fit with the true star is `good`, one
//! with the star's luminosity or position wrong ends `poor` with exit status 3, in
//! `reconstruct` and in a batch (summary.csv, `batch status`, index.html); every run
//! writes a self-contained report.html, report.png and report.json.

mod common;

use common::{nebula3d as run, stderr};
use std::path::{Path, PathBuf};

const N: usize = 16;

/// An ideal frame (no stars, flat sky, noise 1% of the median lit pixel) of a clumpy
/// nebula lit by a star of luminosity 1 at the box centre.
fn frame(dir: &Path) -> PathBuf {
    let truth = nebula3d::model::nebulae::kind("clumpy", N, 7, 1.0).unwrap();
    let path = dir.join("frame.fits");
    nebula3d::cli::bench::ideal_frame(&path, &truth, 1e-2, 7).unwrap();
    path
}

/// The options of a fit with the truth's physics, the star at `star` (frame pixels,
/// FITS 1-based) of luminosity `lum`.
fn fit_args(star: (f64, f64), lum: f64) -> Vec<String> {
    let d = nebula3d::model::dust::Dust::default();
    [
        "--resolution",
        &N.to_string(),
        "--crop",
        &N.to_string(),
        "--mask-stars",
        "off",
        "--star-pixel",
        &format!("{},{}", star.0, star.1),
        "--star-luminosity",
        &lum.to_string(),
        "--albedo",
        &d.albedo.to_string(),
        "--g",
        &d.g().to_string(),
        "--kappa",
        &d.kappa.to_string(),
        "--cube-side",
        "1",
        "--preset",
        "fast",
        "--backend",
        "cpu",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

const CENTRE: (f64, f64) = (N as f64 + 0.5, N as f64 + 0.5);

fn reconstruct(input: &Path, out: &Path, star: (f64, f64), lum: f64) -> std::process::Output {
    let mut args = vec![
        "reconstruct".to_string(),
        input.display().to_string(),
        "--out".into(),
        out.display().to_string(),
    ];
    args.extend(fit_args(star, lum));
    let refs: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
    run(&refs)
}

fn numbers(out: &Path) -> nebula3d::fit::report::Numbers {
    nebula3d::fit::report::Numbers::read(&out.join("report.json")).expect("report.json")
}

/// Every image of the page is inlined (data: URIs) and nothing is fetched.
fn assert_self_contained(html: &str, what: &str) {
    let srcs: Vec<&str> = html.split("src=\"").skip(1).collect();
    assert!(!srcs.is_empty(), "{what}: no image");
    for s in srcs {
        assert!(
            s.starts_with("data:image/png;base64,"),
            "{what}: src {}",
            &s[..40.min(s.len())]
        );
    }
    for bad in ["http://", "https://", "<script", "<link rel=\"stylesheet\""] {
        assert!(!html.contains(bad), "{what}: contains {bad}");
    }
}

#[test]
fn the_true_star_fits_good_and_a_wrong_luminosity_or_position_ends_poor_with_exit_3() {
    let tmp = tempfile::tempdir().unwrap();
    let input = frame(tmp.path());

    let good = tmp.path().join("good");
    let o = reconstruct(&input, &good, CENTRE, 1.0);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let q = numbers(&good).quality;
    assert_eq!(q.grade.name(), "good", "{q:?}");
    assert!(
        q.chi2_per_pixel < nebula3d::fit::quality::GOOD_CHI2,
        "{q:?}"
    );
    let out = String::from_utf8_lossy(&o.stdout).to_string() + &stderr(&o);
    assert!(out.contains("fit quality good"), "{out}");

    // A tenth of the luminosity: the dust cannot make the light; far above the noise.
    // (A third is not wrong enough on this optically thin nebula: three times the
    // density makes the same image within the noise.)
    let faint = tmp.path().join("faint");
    let o = reconstruct(&input, &faint, CENTRE, 0.1);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(3), "{err}");
    assert!(
        err.contains("poor fit") && err.contains("likely cause"),
        "{err}"
    );
    let q = numbers(&faint).quality;
    assert_eq!(q.grade.name(), "poor", "{q:?}");
    assert!(
        q.chi2_per_pixel > nebula3d::fit::quality::POOR_CHI2,
        "{q:?}"
    );
    // The outputs are written for inspection.
    for f in ["volume.h5", "report.html", "report.png", "report.json"] {
        assert!(faint.join(f).exists(), "{f}");
    }

    // The star 7 px (of 16) from its place, bright enough to light the image. (At
    // L = 6 the same misplaced star fits within the noise: the residuals cannot
    // always see a wrong position; docs/MODEL.md.)
    let off = tmp.path().join("off");
    let o = reconstruct(&input, &off, (CENTRE.0 - 6.0, CENTRE.1 + 4.0), 3.0);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(3), "{err}");
    let q = numbers(&off).quality;
    assert_eq!(q.grade.name(), "poor", "{q:?}");
}

#[test]
fn every_run_writes_a_self_contained_report_with_its_numbers() {
    let tmp = tempfile::tempdir().unwrap();
    let input = frame(tmp.path());
    let out = tmp.path().join("out");
    let o = reconstruct(&input, &out, CENTRE, 1.0);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert_self_contained(&html, "report.html");
    let x = numbers(&out);
    // The page states the numbers report.json holds.
    assert!(
        html.contains(&format!("{:.3}", x.quality.chi2_per_pixel)),
        "chi² {} not in the page",
        x.quality.chi2_per_pixel
    );
    assert!(html.contains(&format!("{:.4e}", x.extinction_area)));
    assert!(html.contains("given (--star-luminosity)"));
    // The noise model the weights followed, as the run's log says it.
    let noise = x.noise.as_ref().expect("report.json holds the noise model");
    assert!(
        html.contains(&format!("noise model: {}", noise.model)),
        "no noise model in the page"
    );
    // κ·M is κ Σρ h³ of the volume written.
    let vf = nebula3d::io::volume::VolumeFile::read(&out.join("volume.h5")).unwrap();
    let sum: f64 = vf.volume.density.iter().map(|&d| d as f64).sum();
    let expect = vf.dust.kappa * sum * vf.volume.voxel_size.powi(3);
    assert!((x.extinction_area / expect - 1.0).abs() < 1e-9, "{x:?}");
    assert_eq!(x.sweeps, x.sweeps.max(1));
    // The main figure: a picture big enough to read, with white margins and colour.
    let fig = image::open(out.join("report.png")).unwrap().to_rgb8();
    assert!(
        fig.width() >= 1200 && fig.height() >= 600,
        "{}x{}",
        fig.width(),
        fig.height()
    );
    let coloured = fig
        .pixels()
        .filter(|p| {
            let [r, g, b] = p.0;
            r.abs_diff(g) > 40 || g.abs_diff(b) > 40
        })
        .count();
    assert!(
        coloured > 10_000,
        "{coloured} coloured pixels: no residual or τ map?"
    );
    // The figure inlined in the page is report.png.
    let uri = nebula3d::fit::figure::png_data_uri(&fig).unwrap();
    assert!(
        html.contains(&uri[..200]),
        "the page's figure is not report.png"
    );
    // The volume's plausibility (issue 25): report.json's sheet and runaway numbers
    // are those of the volume written, the page states them and draws the mass per
    // depth plane, and this plausible fit at the noise is neither.
    let p = x.quality.plausibility;
    let again =
        nebula3d::fit::quality::Plausibility::of(&vf.volume, vf.dust.kappa * vf.volume.voxel_size);
    assert_eq!(p, again);
    assert!(p.sheet_ratio > 1.0 && !p.sheet() && !p.runaway(), "{p:?}");
    assert!(html.contains(&format!("sheet ratio {:.2}", p.sheet_ratio)));
    assert!(html.contains(&format!("runaway ratio {:.2}", p.runaway_ratio)));
    assert!(html.contains("id=\"depth\" src=\"data:image/png;base64,"));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    for k in ["sheet_ratio", "runaway_ratio"] {
        assert!(
            json["quality"]["plausibility"][k].is_number(),
            "{k}: {json}"
        );
    }
}

fn csv(dir: &Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(dir.join("summary.csv")).unwrap();
    let mut lines = text.lines();
    let head: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    assert_eq!(head[9], "chi2_per_pixel", "{head:?}");
    lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect()
}

/// A targets file: the same frame fitted right and with a star a tenth as luminous.
pub fn targets(dir: &Path, input: &Path) -> PathBuf {
    let d = nebula3d::model::dust::Dust::default();
    let common = format!(
        "[defaults.prepare]\nresolution = {N}\ncrop = {N}\nmask_stars = \"off\"\nstar_pixel = \"{},{}\"\n\
         [defaults.reconstruct]\npreset = \"fast\"\nbackend = \"cpu\"\nalbedo = {}\ng = {}\nkappa = {}\ncube_side = 1.0\n",
        CENTRE.0,
        CENTRE.1,
        d.albedo,
        d.g(),
        d.kappa
    );
    let text = format!(
        "{common}\n[[target]]\nname = \"right\"\ninput = \"{i}\"\n[target.reconstruct]\nstar_luminosity = 1.0\n\
         \n[[target]]\nname = \"faint\"\ninput = \"{i}\"\n[target.reconstruct]\nstar_luminosity = 0.1\n",
        i = input.display()
    );
    let path = dir.join("targets.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn a_batch_marks_the_poor_target_poor_and_exits_3() {
    let tmp = tempfile::tempdir().unwrap();
    let input = frame(tmp.path());
    let file = targets(tmp.path(), &input);
    let out = tmp.path().join("survey");
    let (f, o) = (file.to_str().unwrap(), out.to_str().unwrap());
    let r = run(&["batch", f, "--out", o, "--jobs", "2"]);
    let err = stderr(&r);
    assert_eq!(r.status.code(), Some(3), "{err}");
    assert!(
        err.contains("1 of 2 targets ended with a poor fit") && err.contains("faint"),
        "{err}"
    );
    let rows = csv(&out);
    assert_eq!(rows[0][0], "right");
    assert_eq!(rows[0][1], "done", "{:?}", rows[0]);
    assert_eq!(rows[1][0], "faint");
    assert_eq!(rows[1][1], "poor", "{:?}", rows[1]);
    assert!(rows[1][2].contains("chi² per pixel"), "{:?}", rows[1]);
    let chi2: f64 = rows[1][9].parse().unwrap();
    assert!(chi2 > nebula3d::fit::quality::POOR_CHI2, "{chi2}");
    assert!(rows[0][9].parse::<f64>().unwrap() < nebula3d::fit::quality::GOOD_CHI2);
    // `batch status` shows it, with chi².
    let s = run(&["batch", "status", o]);
    let text = String::from_utf8_lossy(&s.stdout).to_string() + &stderr(&s);
    let line = text.lines().find(|l| l.starts_with("faint")).unwrap();
    assert!(line.contains("poor") && line.contains("chi²"), "{text}");
    assert!(text.contains("1 done, 1 poor"), "{text}");
    // Running the batch again leaves the poor target poor (it is finished) and exits 3.
    let r = run(&["batch", f, "--out", o]);
    assert_eq!(r.status.code(), Some(3), "{}", stderr(&r));
    assert_eq!(csv(&out)[1][1], "poor");
    // index.html: one row per target with its thumbnail, linking to its report.
    let html = std::fs::read_to_string(out.join("index.html")).unwrap();
    assert_self_contained(&html, "index.html");
    for name in ["right", "faint"] {
        assert!(
            html.contains(&format!("href=\"{name}/report.html\"")),
            "{name}"
        );
        assert!(out.join(name).join("report.html").exists());
    }
    assert_eq!(html.matches("<img ").count(), 2);
    assert!(html.contains("class=\"poor\">poor<"));
}

/// The report's input panel is the crop at the frame's resolution: every pixel
/// without a measurement, and only those, tinted (here the user's mask, magenta), in
/// place (row 0 at the top), and the masked share it prints is the crop's.
#[test]
fn the_input_panel_shows_the_crops_masks_and_their_share() {
    use nebula3d::prepare::{PrepareOptions, StarLocator, prepare};
    let tmp = tempfile::tempdir().unwrap();
    let input = frame(tmp.path());
    // A user mask over a block left of and below the star: frame pixels x 9..14,
    // y 10..13 (0-based; the crop starts near 8, 8).
    let side = 2 * N;
    let user: Vec<f32> = (0..side * side)
        .map(|i| ((9..14).contains(&(i % side)) && (10..13).contains(&(i / side))) as u8 as f32)
        .collect();
    let mask = tmp.path().join("mask.fits");
    common::write_fits_f32(&mask, side, side, &user, &[]);
    let p = prepare(
        &input,
        &PrepareOptions {
            star: StarLocator::Pixel(CENTRE.0, CENTRE.1),
            crop: Some(N),
            mask_stars: false,
            user_mask: Some(mask),
            ..Default::default()
        },
    )
    .unwrap();
    let (raster, share) = nebula3d::fit::report::input_raster(&p);
    assert_eq!((raster.width, raster.height), (N, N));
    let (x0, y0) = p.crop_origin;
    let mut tinted = 0;
    for row in 0..N {
        for x in 0..N {
            let px = raster.rgb[row * N + x];
            let (fx, fy) = (x + x0, N - 1 - row + y0);
            let masked = (9..14).contains(&fx) && (10..13).contains(&fy);
            assert_eq!(px[0] != px[1], masked, "pixel ({fx}, {fy}): {px:?}");
            if masked {
                // Half-way to magenta.
                assert!(px[0] >= 127 && px[2] >= 127 && px[1] <= 128, "{px:?}");
                tinted += 1;
            }
        }
    }
    assert!(tinted > 0, "the mask does not reach the crop");
    assert_eq!(share, nebula3d::fit::report::masked_share(&p));
    assert_eq!(share, tinted as f64 / (N * N) as f64);
}
