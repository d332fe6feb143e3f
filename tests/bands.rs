//! Several bands in one fit (`fit::bands`): one band is the one-band objective to the
//! bit, the multi-band gradient matches finite differences for every zero-point
//! option, the zero points are recovered exactly, and bad band sets are refused.

use glam::DVec3;
use nebula3d::fit::bands::{Band, BandsObjective, FluxScale, band_models};
use nebula3d::fit::objective::{Nuisance, Objective};
use nebula3d::fit::optimize::Prior;
use nebula3d::model::catalog::DustModel;
use nebula3d::model::synth::Rng;
use nebula3d::render::Illumination;

const N: usize = 10;

fn bvr() -> Vec<String> {
    ["B", "V", "R"].iter().map(|s| s.to_string()).collect()
}

/// B, V and R of the bundled dust model around a 6000 K star near the centre.
fn models() -> Vec<(String, f64, nebula3d::render::adjoint::FrontModel)> {
    band_models(
        N,
        1.0 / N as f64,
        &DustModel::default_model(),
        &bvr(),
        1.0,
        DVec3::new(0.02, -0.03, 0.01),
        1.0,
        6000.0,
        Illumination::Exact,
    )
    .unwrap()
}

fn random_bands(rng: &mut Rng) -> Vec<Band> {
    models()
        .into_iter()
        .map(|(name, tau_scale, model)| Band {
            name,
            tau_scale,
            model,
            target: (0..N * N).map(|_| 1e-3 * rng.uniform()).collect(),
            weight: (0..N * N).map(|_| 1e6 * (0.5 + rng.uniform())).collect(),
        })
        .collect()
}

#[test]
fn the_catalog_gives_each_band_its_own_dust_and_star() {
    let m = models();
    let s: Vec<f64> = m.iter().map(|(_, s, _)| *s).collect();
    // Extinction falls with wavelength (A_B/A_V > 1 > A_R/A_V) and V is the reference.
    assert!(s[0] > 1.0 && s[1] == 1.0 && s[2] < 1.0, "{s:?}");
    // The same optical depths look different in each band.
    let x = vec![0.05; N * N * N];
    let imgs: Vec<Vec<f64>> = m
        .iter()
        .map(|(_, s, f)| {
            f.forward(&x.iter().map(|v| v * s).collect::<Vec<_>>())
                .image
        })
        .collect();
    assert!(imgs[0] != imgs[1] && imgs[1] != imgs[2]);
}

#[test]
fn one_band_is_the_one_band_objective_exactly() {
    let mut rng = Rng::new(5);
    let x: Vec<f64> = (0..N * N * N).map(|_| 0.4 * rng.uniform()).collect();
    let mut bands = random_bands(&mut rng);
    let v = bands.swap_remove(1);
    assert_eq!(v.name, "V");
    for (prior, sky) in [
        (Prior::Smooth, true),
        (Prior::Tv, false),
        (Prior::None, true),
    ] {
        let one = Objective {
            model: v.model.clone(),
            target: v.target.clone(),
            weight: v.weight.clone(),
            prior,
            prior_weight: 2.5,
            nuisance: Nuisance {
                sky,
                star_psf: None,
            },
            unseen_weight: 0.01,
        };
        let several = BandsObjective {
            n: N,
            bands: vec![v.clone()],
            sky,
            flux: FluxScale::Fixed,
            prior,
            prior_weight: 2.5,
            unseen_weight: 0.01,
        };
        let (a, ga, ca) = one.evaluate_with_curvature(&x, true);
        let (b, gb, cb) = several.evaluate_with_curvature(&x, true);
        assert_eq!(a.chi2.to_bits(), b.chi2.to_bits(), "{prior:?}");
        assert_eq!(a.value.to_bits(), b.value.to_bits());
        assert_eq!(a.sky, b.bands[0].sky);
        assert_eq!(a.image, b.bands[0].image);
        assert_eq!(ga, gb);
        assert_eq!(ca, cb);
    }
}

#[test]
fn the_multi_band_gradient_matches_finite_differences() {
    let mut rng = Rng::new(42);
    let x: Vec<f64> = (0..N * N * N).map(|_| 0.4 * rng.uniform()).collect();
    let bands = random_bands(&mut rng);
    for (flux, sky, prior) in [
        (FluxScale::Fixed, false, Prior::Smooth),
        (FluxScale::Fixed, true, Prior::Tv),
        (FluxScale::Common, true, Prior::Smooth),
        (FluxScale::PerBand, true, Prior::Mass),
    ] {
        let o = BandsObjective {
            n: N,
            bands: bands.clone(),
            sky,
            flux,
            prior,
            prior_weight: 3.0,
            unseen_weight: 0.01,
        };
        o.validate().unwrap();
        let (_, grad) = o.evaluate(&x);
        let f = |x: &[f64]| o.evaluate(x).0.value;
        let scale = grad.iter().fold(0.0f64, |a, g| a.max(g.abs()));
        let mut worst = 0.0f64;
        for v in (0..N * N * N).step_by(7) {
            let central = |h: f64| {
                let (mut a, mut b) = (x.clone(), x.clone());
                a[v] += h;
                b[v] -= h;
                (f(&a) - f(&b)) / (2.0 * h)
            };
            let h = 1e-4;
            let fd = (4.0 * central(h / 2.0) - central(h)) / 3.0;
            worst = worst.max((fd - grad[v]).abs() / grad[v].abs().max(1e-3 * scale));
        }
        assert!(
            worst < 1e-6,
            "{flux:?} sky {sky}: worst relative error {worst:e}"
        );
    }
}

/// Targets made by the bands' own models with known zero points: the solve finds
/// them exactly at the truth and chi² is 0 there.
#[test]
fn zero_points_are_recovered_exactly() {
    let mut rng = Rng::new(9);
    let x: Vec<f64> = (0..N * N * N).map(|_| 0.3 * rng.uniform()).collect();
    let mut bands = random_bands(&mut rng);
    let scales = [0.7, 1.3, 2.0];
    let skies = [[1e-4, 2e-5, -3e-5], [0.0, 1e-5, 1e-5], [-2e-4, 0.0, 4e-5]];
    for (k, b) in bands.iter_mut().enumerate() {
        let xb: Vec<f64> = x.iter().map(|v| v * b.tau_scale).collect();
        let img = b.model.forward(&xb).image;
        b.target = (0..N * N)
            .map(|p| {
                let u = ((p % N) as f64 + 0.5) / N as f64 - 0.5;
                let v = ((p / N) as f64 + 0.5) / N as f64 - 0.5;
                let [a, bu, bv] = skies[k];
                scales[k] * img[p] + a + bu * u + bv * v
            })
            .collect();
    }
    let o = BandsObjective {
        n: N,
        bands,
        sky: true,
        flux: FluxScale::PerBand,
        prior: Prior::None,
        prior_weight: 0.0,
        unseen_weight: 0.0,
    };
    let (t, _) = o.evaluate(&x);
    for (k, b) in t.bands.iter().enumerate() {
        assert!(
            (b.scale - scales[k]).abs() < 1e-9,
            "{}: {}",
            b.name,
            b.scale
        );
        let s = b.sky.unwrap();
        for j in 0..3 {
            assert!((s[j] - skies[k][j]).abs() < 1e-11, "{}: {s:?}", b.name);
        }
    }
    assert!(t.chi2 < 1e-12, "{}", t.chi2);
}

#[test]
fn bad_band_sets_are_refused_in_one_line() {
    let mut rng = Rng::new(1);
    let mut bands = random_bands(&mut rng);
    let mut o = BandsObjective {
        n: N,
        bands: bands.clone(),
        sky: false,
        flux: FluxScale::Fixed,
        prior: Prior::None,
        prior_weight: 0.0,
        unseen_weight: 0.0,
    };
    bands[2].name = "b".into();
    o.bands = bands.clone();
    let e = o.validate().unwrap_err().to_string();
    assert!(e.contains("given twice") && !e.contains('\n'), "{e}");
    bands[2].name = "R".into();
    bands[2].target.pop();
    o.bands = bands;
    let e = o.validate().unwrap_err().to_string();
    assert!(e.contains("band R") && !e.contains('\n'), "{e}");
    o.bands.clear();
    assert!(o.validate().is_err());
    // A band the dust model lacks is named with the ones it has.
    let e = band_models(
        N,
        0.1,
        &DustModel::default_model(),
        &["V".into(), "Hα".into()],
        1.0,
        DVec3::ZERO,
        1.0,
        6000.0,
        Illumination::Exact,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("Hα") && e.contains("it has") && !e.contains('\n'),
        "{e}"
    );
}

mod input {
    use nebula3d::ingest::ReadOptions;
    use nebula3d::ingest::bands::read_bands;
    use nebula3d::io::output::{Card, card, write_fits};
    use nebula3d::render::Image;
    use std::path::PathBuf;

    fn plane(w: usize, h: usize, v: f32) -> Image {
        Image {
            width: w,
            height: h,
            data: (0..w * h).map(|i| v + i as f32).collect(),
        }
    }

    fn text(k: &str, v: &str) -> (String, Card, String) {
        card(k, Card::Text(v.into()), "")
    }

    #[test]
    fn cube_planes_are_read_with_their_band_names() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("bvr.fits");
        let planes = [plane(6, 5, 1.0), plane(6, 5, 100.0), plane(6, 5, 1000.0)];
        let refs: Vec<&Image> = planes.iter().collect();
        let h = vec![
            text("FILTER1", "B"),
            text("FILTER2", "V"),
            text("FILTER3", "R"),
        ];
        write_fits(&p, &refs, &h).unwrap();
        let b = read_bands(std::slice::from_ref(&p), &ReadOptions::default(), None).unwrap();
        let names: Vec<&str> = b.iter().map(|b| b.band.as_str()).collect();
        assert_eq!(names, ["B", "V", "R"]);
        for (k, b) in b.iter().enumerate() {
            assert_eq!((b.frame.width, b.frame.height), (6, 5));
            assert_eq!(b.frame.data, planes[k].data, "plane {k}");
            assert_eq!(b.named_by, format!("FILTER{}", k + 1));
        }
        // --bands names the planes where the header agrees (case aside); one that
        // contradicts a FILTERn card is refused, naming both (issue 27: it overrode
        // the header silently); its count must match the planes.
        let same: Vec<String> = ["b", "v", "r"].iter().map(|s| s.to_string()).collect();
        let b = read_bands(
            std::slice::from_ref(&p),
            &ReadOptions::default(),
            Some(&same),
        )
        .unwrap();
        assert_eq!(b[2].band, "r");
        let n: Vec<String> = ["U", "B", "V"].iter().map(|s| s.to_string()).collect();
        let e = read_bands(std::slice::from_ref(&p), &ReadOptions::default(), Some(&n))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("--bands names it U") && e.contains("FILTER1 says 'B'"),
            "{e}"
        );
        let e = read_bands(&[p], &ReadOptions::default(), Some(&n[..2]))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("2 band(s)") && e.contains("3 plane(s)") && !e.contains('\n'),
            "{e}"
        );
    }

    #[test]
    fn an_rgb_photograph_is_r_v_b() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("rgb.fits");
        let planes = [plane(4, 4, 1.0), plane(4, 4, 2.0), plane(4, 4, 3.0)];
        let refs: Vec<&Image> = planes.iter().collect();
        write_fits(&p, &refs, &vec![]).unwrap();
        let b = read_bands(&[p], &ReadOptions::default(), None).unwrap();
        let names: Vec<&str> = b.iter().map(|b| b.band.as_str()).collect();
        assert_eq!(names, ["R", "V", "B"]);
        assert_eq!(b[2].frame.data, planes[2].data);
    }

    #[test]
    fn several_files_are_named_by_filter_and_bad_sets_refused() {
        let d = tempfile::tempdir().unwrap();
        let file = |name: &str, filter: Option<&str>, w: usize| -> PathBuf {
            let p = d.path().join(name);
            let h = filter.map(|f| vec![text("FILTER", f)]).unwrap_or_default();
            write_fits(&p, &[&plane(w, 4, 1.0)], &h).unwrap();
            p
        };
        let (b, v) = (file("b.fits", Some("B"), 4), file("v.fits", Some("V"), 4));
        let got = read_bands(&[b.clone(), v.clone()], &ReadOptions::default(), None).unwrap();
        assert_eq!((got[0].band.as_str(), got[1].band.as_str()), ("B", "V"));
        let one_line = |r: anyhow::Result<Vec<nebula3d::ingest::bands::BandFrame>>, what: &str| {
            let e = format!("{:#}", r.unwrap_err());
            assert!(e.contains(what) && !e.contains('\n'), "{e}");
        };
        let v2 = file("v2.fits", Some("v"), 4);
        one_line(
            read_bands(&[b.clone(), v.clone(), v2], &ReadOptions::default(), None),
            "given twice",
        );
        let wide = file("wide.fits", Some("R"), 5);
        one_line(
            read_bands(&[b.clone(), wide], &ReadOptions::default(), None),
            "one pixel grid",
        );
        let bare = file("bare.fits", None, 4);
        one_line(
            read_bands(&[b.clone(), bare.clone()], &ReadOptions::default(), None),
            "no FILTER keyword",
        );
        one_line(
            read_bands(&[b, bare], &ReadOptions::default(), Some(&["B".into()])),
            "1 band(s) for 2 input files",
        );
        one_line(
            read_bands(&[d.path().join("none.fits")], &ReadOptions::default(), None),
            "none.fits",
        );
    }
}

mod reconstruct {
    use nebula3d::cli::bench::{ideal_bands_frame, ideal_settings};
    use nebula3d::fit::Preset;
    use nebula3d::fit::quality::Grade;
    use nebula3d::fit::strategy::OptimizerKind;
    use nebula3d::io::volume::VolumeFile;
    use nebula3d::model::catalog::DustModel;

    const N: usize = 16;

    fn frame(dir: &std::path::Path) -> std::path::PathBuf {
        let truth = nebula3d::model::nebulae::kind("shell", N, 7, 1.0).unwrap();
        let p = dir.join("bvr.fits");
        let bands: Vec<String> = ["B", "V", "R"].iter().map(|s| s.to_string()).collect();
        ideal_bands_frame(&p, &truth, &bands, 1e-2, 7, 10_000.0).unwrap();
        p
    }

    /// A 3-band cube through `reconstruct --bands`: the planes are read by their
    /// FILTERn, each band fitted and reported, the volume file holds their dust.
    #[test]
    fn a_three_band_cube_round_trips_through_reconstruct() {
        let d = tempfile::tempdir().unwrap();
        let input = frame(d.path());
        let out = d.path().join("run");
        let mut s = ideal_settings(&input, &out, N, Preset::Fast).unwrap();
        s.teff = Some(10_000.0);
        s.optimizer = OptimizerKind::Gradient;
        let o = nebula3d::fit::bands::reconstruct(&s, None).unwrap();
        for note in &o.notes {
            eprintln!("{note}");
        }
        let names: Vec<&str> = o.terms.bands.iter().map(|b| b.name.as_str()).collect();
        assert_eq!(names, ["B", "V", "R"]);
        assert_eq!(o.named_by, ["FILTER1", "FILTER2", "FILTER3"]);
        for b in &o.terms.bands {
            let per_pixel = b.chi2 / b.pixels as f64;
            // The true physics, 1% noise: each band explained to a few sigma.
            assert!(
                per_pixel.is_finite() && per_pixel < 10.0,
                "{}: chi² per pixel {per_pixel}",
                b.name
            );
            assert_eq!(b.pixels, N * N);
        }
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap())
                .unwrap();
        assert_eq!(report["bands"].as_array().unwrap().len(), 3);
        assert_eq!(report["bands"][1]["name"], "V");
        assert!(report["bands"][2]["chi2_per_pixel"].as_f64().unwrap() > 0.0);
        // The true physics at 1% noise is a result: graded good or fair, each band
        // and the bands together, and the grade is in report.json.
        let q = &o.quality;
        eprintln!("{}", q.summary());
        assert_ne!(q.grade, Grade::Poor, "{}", q.summary());
        assert_eq!(q.bands.len(), 3);
        let (mut sum, mut m) = (0.0, 0);
        for (b, t) in q.bands.iter().zip(&o.terms.bands) {
            assert_eq!(b.name, t.name);
            assert_ne!(b.quality.grade, Grade::Poor, "{}", q.summary());
            assert!(b.quality.grade <= q.grade, "{}", q.summary());
            // No pixel is masked here: the band's grade is on its own chi².
            assert_eq!(b.pixels, N * N);
            let rel = (b.quality.chi2_per_pixel * b.pixels as f64 - t.chi2).abs() / t.chi2;
            assert!(
                rel < 1e-5,
                "{}: {} vs {}",
                b.name,
                b.quality.chi2_per_pixel,
                t.chi2
            );
            sum += t.chi2;
            m += b.pixels;
        }
        assert!((q.chi2_per_pixel - sum / m as f64).abs() < 1e-5 * q.chi2_per_pixel);
        let grade = report["quality"]["grade"].as_str().unwrap();
        assert_eq!(grade, q.grade.name());
        assert_eq!(report["quality"]["bands"][1]["name"], "V");
        assert!(report["quality"]["bands"][1]["grade"].is_string());
        let vf = VolumeFile::read(&out.join("volume.h5")).unwrap();
        let model = DustModel::default_model();
        assert_eq!(vf.bands.len(), 3);
        for b in &vf.bands {
            assert_eq!(
                b.dust,
                model.dust_for(&b.name, s.kappa).unwrap(),
                "{}",
                b.name
            );
        }
        assert_eq!(vf.star_teff, Some(10_000.0));
        assert_eq!(vf.volume.nx, N);
        // The targets keep one plane per band.
        let t = nebula3d::ingest::bands::read_bands(
            &[out.join("targets.fits")],
            &Default::default(),
            None,
        )
        .unwrap();
        let tn: Vec<&str> = t.iter().map(|b| b.band.as_str()).collect();
        assert_eq!(tn, ["B", "V", "R"]);
    }

    /// Refusals on the command line: one line, exit 2, nothing written.
    #[test]
    fn bad_multi_band_runs_are_refused_in_one_line() {
        let d = tempfile::tempdir().unwrap();
        let input = frame(d.path());
        let run = |extra: &[&str]| {
            let out = d.path().join("x");
            let mut args: Vec<String> = vec![
                "reconstruct".into(),
                input.display().to_string(),
                "--out".into(),
                out.display().to_string(),
                "--resolution".into(),
                "16".into(),
            ];
            args.extend(extra.iter().map(|s| s.to_string()));
            let o = std::process::Command::new(env!("CARGO_BIN_EXE_nebula3d"))
                .args(&args)
                .output()
                .unwrap();
            let e = String::from_utf8_lossy(&o.stderr).trim().to_string();
            assert_eq!(o.status.code(), Some(2), "{extra:?}: {e}");
            assert_eq!(e.lines().count(), 1, "{e}");
            assert!(!out.exists(), "{extra:?} wrote {}", out.display());
            e
        };
        let e = run(&["--bands", "auto", "--teff", "9000", "--optimizer", "powell"]);
        assert!(e.contains("several bands need --optimizer gradient"), "{e}");
        let e = run(&["--bands", "B,V", "--teff", "9000"]);
        assert!(e.contains("2 band(s)") && e.contains("3 plane(s)"), "{e}");
        let e = run(&["--bands", "B,V,X", "--teff", "9000"]);
        assert!(e.contains("band 'X'"), "{e}");
        let e = run(&["--bands", "auto"]);
        assert!(e.contains("--teff"), "{e}");
        let e = run(&[
            "--bands",
            "auto",
            "--teff",
            "9000",
            "--optimizer",
            "gradient",
            "--prior",
            "field",
        ]);
        assert!(e.contains("--prior field") && e.contains("--bands"), "{e}");
        // Several stars with several bands: refused before anything is written.
        let e = run(&[
            "--bands",
            "auto",
            "--teff",
            "9000",
            "--star-pixel",
            "16.5,16.5",
            "--star-pixel",
            "20,20",
            "--star-luminosity",
            "1",
            "--star-luminosity",
            "0.3",
        ]);
        assert!(e.contains("several stars with several bands"), "{e}");
    }

    /// The volume of a run's volume.h5, bit for bit.
    fn volume_bits(out: &std::path::Path) -> Vec<u32> {
        VolumeFile::read(&out.join("volume.h5"))
            .unwrap()
            .volume
            .density
            .iter()
            .map(|d| d.to_bits())
            .collect()
    }

    /// The band fit runs in the level driver: `--max-time` stops it with exit 75 (as
    /// one band's, README's exit table) and a checkpoint that knows its bands, and a
    /// chain of `resume --max-time` runs ends at the uninterrupted run's volume, bit
    /// for bit (mid-level checkpoints hold the optical depths, the L-BFGS memory and,
    /// in the log, λ).
    #[test]
    fn a_band_fit_stopped_by_max_time_resumes_to_the_uninterrupted_volume() {
        use nebula3d::fit::Checkpoint;
        let d = tempfile::tempdir().unwrap();
        let input = frame(d.path());
        let with = |out: &std::path::Path, extra: &[&str]| {
            let mut a = flags(&input, out);
            a.extend(["--checkpoint-every", "0"].iter().map(|s| s.to_string()));
            a.extend(extra.iter().map(|s| s.to_string()));
            a
        };
        let reference = d.path().join("reference");
        let (code, e) = nebula3d(&with(&reference, &[]));
        assert_eq!(code, Some(0), "{e}");
        let want = volume_bits(&reference);
        let out = d.path().join("chain");
        let (code, e) = nebula3d(&with(&out, &["--max-time", "0.05"]));
        assert_eq!(code, Some(75), "{e}");
        assert!(e.contains("--max-time") && !e.contains('\n'), "{e}");
        let mut mid_level = 0;
        let mut resumes = 0;
        loop {
            let c = Checkpoint::read(&out.join("checkpoint.h5")).unwrap();
            let b = c
                .bands
                .as_ref()
                .expect("a band fit's checkpoint names its bands");
            assert_eq!(b.inputs, std::slice::from_ref(&input));
            if c.finished {
                break;
            }
            if let Some(g) = &c.gradient {
                mid_level += 1;
                let n = c.settings.levels[c.level];
                assert_eq!(g.x.len(), n * n * n);
            }
            resumes += 1;
            assert!(resumes < 200, "resume --max-time makes no progress");
            let r = [
                "resume".to_string(),
                out.display().to_string(),
                "--max-time".into(),
                "0.05".into(),
                "-q".into(),
            ];
            let (code, e) = nebula3d(&r);
            assert!(matches!(code, Some(0 | 75)), "{code:?}: {e}");
        }
        assert!(
            mid_level >= 1,
            "no checkpoint stopped a level mid-way ({resumes} resumes)"
        );
        assert!(
            volume_bits(&out) == want,
            "the band fit after {resumes} --max-time resumes differs from the uninterrupted one"
        );
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap())
                .unwrap();
        assert_eq!(report["complete"], true);
    }

    /// The synthetic cube's own flags on the command line (`ideal_settings`).
    fn flags(input: &std::path::Path, out: &std::path::Path) -> Vec<String> {
        flags_of(&[input.to_path_buf()], out)
    }

    fn flags_of(inputs: &[std::path::PathBuf], out: &std::path::Path) -> Vec<String> {
        let c = (N as f64 + 0.5).to_string();
        let mut args = vec!["reconstruct".to_string()];
        args.extend(inputs.iter().map(|p| p.display().to_string()));
        let rest: Vec<String> = [
            "--out",
            &out.display().to_string(),
            "--resolution",
            &N.to_string(),
            "--crop",
            &N.to_string(),
            "--star-pixel",
            &format!("{c},{c}"),
            "--mask-stars",
            "off",
            "--cube-side",
            "1",
            "--preset",
            "fast",
            "--backend",
            "cpu",
            "--bands",
            "auto",
            "--teff",
            "10000",
            "--quiet",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        args.extend(rest);
        args
    }

    fn nebula3d(args: &[String]) -> (Option<i32>, String) {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_nebula3d"))
            .args(args)
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr).trim().to_string();
        (o.status.code(), e)
    }

    /// The cube's planes as one file per band: `name`'s FILTER is `filter` (none
    /// where `None`), `crop` trims its width by that many columns.
    fn band_file(
        dir: &std::path::Path,
        cube: &std::path::Path,
        k: usize,
        name: &str,
        filter: Option<&str>,
        crop: usize,
    ) -> std::path::PathBuf {
        use nebula3d::io::output::{Card, card, write_fits};
        let b =
            nebula3d::ingest::bands::read_bands(&[cube.to_path_buf()], &Default::default(), None)
                .unwrap();
        let f = &b[k].frame;
        let w = f.width - crop;
        let img = nebula3d::render::Image {
            width: w,
            height: f.height,
            data: (0..w * f.height)
                .map(|i| f.data[(i / w) * f.width + i % w])
                .collect(),
        };
        let mut h = vec![card("BUNIT", Card::Text("unit".into()), "")];
        if let Some(filter) = filter {
            h.push(card("FILTER", Card::Text(filter.into()), ""));
        }
        let p = dir.join(name);
        write_fits(&p, &[&img], &h).unwrap();
        p
    }

    /// A band whose calibration is off (R's file at twice its counts, as a zero point
    /// 0.75 mag off would give): one flux scale for all bands cannot fit it, a scale per
    /// band (`--band-flux per-band`) can and finds the factor; `given` without a
    /// luminosity is refused.
    #[test]
    fn a_zero_point_per_band_absorbs_a_band_off_calibration() {
        let d = tempfile::tempdir().unwrap();
        let cube = frame(d.path());
        let mut files: Vec<_> = ["B", "V", "R"]
            .iter()
            .enumerate()
            .map(|(k, b)| band_file(d.path(), &cube, k, &format!("{b}.fits"), Some(b), 0))
            .collect();
        {
            use nebula3d::io::output::{Card, card, write_fits};
            let b = nebula3d::ingest::bands::read_bands(
                std::slice::from_ref(&cube),
                &Default::default(),
                None,
            )
            .unwrap();
            let f = &b[2].frame;
            let img = nebula3d::render::Image {
                width: f.width,
                height: f.height,
                data: f.data.iter().map(|v| 2.0 * v).collect(),
            };
            let p = d.path().join("R2.fits");
            let h = vec![
                card("BUNIT", Card::Text("unit".into()), ""),
                card("FILTER", Card::Text("R".into()), ""),
            ];
            write_fits(&p, &[&img], &h).unwrap();
            files[2] = p;
        }
        let run = |flux: &str| -> serde_json::Value {
            let out = d.path().join(flux);
            let mut args = flags_of(&files, &out);
            args.extend(["--band-flux".to_string(), flux.to_string()]);
            let (code, e) = nebula3d(&args);
            assert!(matches!(code, Some(0) | Some(3)), "{flux}: {code:?} {e}");
            // The bands' brightness was fitted: a poor grade never blames the
            // luminosity the user did not give.
            assert!(
                !e.contains(nebula3d::fit::quality::LOW_LUMINOSITY),
                "{flux}: {e}"
            );
            serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap())
                .unwrap()
        };
        let chi =
            |r: &serde_json::Value, k: usize| r["bands"][k]["chi2_per_pixel"].as_f64().unwrap();
        let shared = run("shared");
        let per_band = run("per-band");
        eprintln!(
            "R chi² per pixel: shared {:.3}, per-band {:.3}",
            chi(&shared, 2),
            chi(&per_band, 2)
        );
        assert!(
            chi(&per_band, 2) < 10.0,
            "per-band R: {}",
            chi(&per_band, 2)
        );
        assert!(chi(&shared, 2) > 3.0 * chi(&per_band, 2));
        let scale = |k: usize| per_band["bands"][k]["flux_scale"].as_f64().unwrap();
        // The factor trades a little with the density (2.13 measured): within 10%.
        let ratio = scale(2) / scale(1);
        assert!((ratio / 2.0 - 1.0).abs() < 0.1, "R/V flux scale {ratio}");
        assert!(
            per_band["luminosity_route"]
                .as_str()
                .unwrap()
                .contains("zero point per band"),
            "{}",
            per_band["luminosity_route"]
        );
        // `given` needs a luminosity to be given.
        let mut args = flags_of(&files, &d.path().join("g"));
        args.extend(["--band-flux".to_string(), "given".to_string()]);
        let (code, e) = nebula3d(&args);
        assert_eq!(code, Some(2), "{e}");
        assert!(
            e.contains("--star-luminosity") && e.lines().count() == 1,
            "{e}"
        );
    }

    /// Three files, one band each, named by their FILTER: the same fit as the cube
    /// they were cut from, number for number; bad sets refused in one line, exit 2,
    /// nothing written.
    #[test]
    fn one_file_per_band_is_the_cube_and_bad_sets_are_refused() {
        let d = tempfile::tempdir().unwrap();
        let cube = frame(d.path());
        let files: Vec<_> = ["B", "V", "R"]
            .iter()
            .enumerate()
            .map(|(k, b)| band_file(d.path(), &cube, k, &format!("{b}.fits"), Some(b), 0))
            .collect();
        let report = |out: &std::path::Path| -> serde_json::Value {
            serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap())
                .unwrap()
        };
        let (code, e) = nebula3d(&flags(&cube, &d.path().join("cube")));
        assert_eq!(code, Some(0), "{e}");
        let (code, e) = nebula3d(&flags_of(&files, &d.path().join("files")));
        assert_eq!(code, Some(0), "{e}");
        let (a, b) = (
            report(&d.path().join("cube")),
            report(&d.path().join("files")),
        );
        for k in 0..3 {
            assert_eq!(a["bands"][k]["name"], b["bands"][k]["name"]);
            let by = b["bands"][k]["named_by"].as_str().unwrap();
            assert!(by.starts_with("FILTER of"), "{by}");
            let (x, y) = (
                a["bands"][k]["chi2_per_pixel"].as_f64().unwrap(),
                b["bands"][k]["chi2_per_pixel"].as_f64().unwrap(),
            );
            assert_eq!(x, y, "{}", a["bands"][k]["name"]);
        }
        assert_eq!(a["quality"]["grade"], b["quality"]["grade"]);
        let vf = nebula3d::io::volume::VolumeFile::read(&d.path().join("files/volume.h5")).unwrap();
        assert!(
            vf.provenance.input_file.contains("B.fits, "),
            "{}",
            vf.provenance.input_file
        );
        assert_eq!(vf.provenance.input_checksum.split(", ").count(), 3);

        let refused = |inputs: &[std::path::PathBuf], extra: &[&str], what: &str| {
            let out = d.path().join("refused");
            let mut args = flags_of(inputs, &out);
            // The flags' `--bands auto` gives way to `extra`'s.
            let i = args.iter().position(|a| a == "--bands").unwrap();
            args.drain(i..i + 2);
            args.extend(extra.iter().map(|s| s.to_string()));
            let (code, e) = nebula3d(&args);
            eprintln!("{e}");
            assert_eq!(code, Some(2), "{what}: {e}");
            assert_eq!(e.lines().count(), 1, "{e}");
            assert!(e.contains(what), "{e}");
            assert!(!out.exists(), "{what}: wrote {}", out.display());
        };
        let narrow = band_file(d.path(), &cube, 2, "narrow.fits", Some("R"), 1);
        let bare = band_file(d.path(), &cube, 2, "bare.fits", None, 0);
        let twice = band_file(d.path(), &cube, 1, "v2.fits", Some("v"), 0);
        let (b, v) = (files[0].clone(), files[1].clone());
        refused(
            &[b.clone(), v.clone(), narrow],
            &["--bands", "auto"],
            "one pixel grid",
        );
        refused(
            &[b.clone(), v.clone(), bare],
            &["--bands", "auto"],
            "no FILTER keyword",
        );
        refused(
            &[b.clone(), v.clone(), twice],
            &["--bands", "auto"],
            "given twice",
        );
        refused(
            &[b.clone(), v.clone()],
            &["--bands", "B"],
            "1 band(s) for 2 input files",
        );
        refused(&[b, v], &[], "several files are several bands");
        // In another order each file keeps its band (the first locates the star and
        // starts the fit).
        let order = [files[2].clone(), files[0].clone(), files[1].clone()];
        let (code, e) = nebula3d(&flags_of(&order, &d.path().join("rbv")));
        assert_eq!(code, Some(0), "{e}");
        let r = report(&d.path().join("rbv"));
        let names: Vec<&str> = r["bands"]
            .as_array()
            .unwrap()
            .iter()
            .map(|b| b["name"].as_str().unwrap())
            .collect();
        assert_eq!(names, ["R", "B", "V"]);
    }

    /// A star 1000 times too faint: no dust can make that much light. Refused as the
    /// one-band fit refuses it (issue 27: one rule for both), exit status 2 in one
    /// line naming the band and the least luminosity that could, nothing written.
    #[test]
    fn a_target_no_dust_can_reach_is_refused_in_one_line() {
        let d = tempfile::tempdir().unwrap();
        let input = frame(d.path());
        let out = d.path().join("faint");
        let mut args = flags(&input, &out);
        args.extend(["--star-luminosity".to_string(), "1e-3".to_string()]);
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_nebula3d"))
            .args(&args)
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr).trim().to_string();
        eprintln!("{e}");
        assert_eq!(o.status.code(), Some(2), "{e}");
        assert_eq!(e.lines().count(), 1, "{e}");
        assert!(e.contains("too faint to light this image"), "{e}");
        assert!(e.contains("--star-luminosity"), "{e}");
        assert!(!out.join("volume.h5").exists());
    }
}
