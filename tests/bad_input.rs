//! The cases of issue 14, each through the binary as a user meets it: a one-line
//! refusal naming the file or option and the problem (exit 2 for a refused option
//! value), or a correct result; never a panic, an abort or a quiet wrong answer.

mod common;

use common::{
    assert_refused, card, command, fits_bytes, nebula3d, nebula3d_ok, stderr, tan_wcs,
    write_fits_f32,
};
use nebula3d::model::synth::Rng;
use std::path::Path;

const EXAMPLE: &str = "examples/data/ngc7023.fits";
const STAR: &str = "315.40383,68.16328";

/// A 64 × 64 frame: noise on a sky of 100, a smooth nebula and a star in the middle.
fn frame(seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..64 * 64)
        .map(|i| {
            let (x, y) = ((i % 64) as f64 - 31.5, (i / 64) as f64 - 31.5);
            let r2 = x * x + y * y;
            let v = 100.0 + 400.0 * (-r2 / 200.0).exp() + 5e4 * (-r2 / 2.0).exp();
            (v + 3.0 * rng.normal()) as f32
        })
        .collect()
}

fn code(o: &std::process::Output) -> i32 {
    o.status.code().unwrap_or(-1)
}

#[test]
fn a_header_claiming_more_pixels_than_the_file_holds_is_refused_before_allocating() {
    let dir = tempfile::tempdir().unwrap();
    let data: Vec<u8> = frame(1).iter().flat_map(|v| v.to_be_bytes()).collect();
    let cards = [
        card("BITPIX", "-32"),
        card("NAXIS", "2"),
        card("NAXIS1", "1000000000"),
        card("NAXIS2", "1000000000"),
    ];
    let p = dir.path().join("huge.fits");
    std::fs::write(&p, fits_bytes(&cards, &data)).unwrap();
    let out = dir.path().join("o");
    let o = nebula3d(&[
        "prepare",
        p.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_refused(&o, "huge.fits");
    assert_refused(&o, "1000000000 x 1000000000");
    assert!(!out.join("target.fits").exists());
}

#[test]
fn sizes_from_options_are_checked_against_memory() {
    let dir = tempfile::tempdir().unwrap();
    let v = dir.path().join("v.h5");
    let o = nebula3d(&["synth", "--n", "2000", "--out", v.to_str().unwrap()]);
    assert_refused(&o, "--n");
    assert_eq!(code(&o), 2);
    // The guard itself: 64³ float32 voxels are 1 MiB, more than a 100 kB limit allows.
    let o = command(&["synth", "--n", "64", "--out", v.to_str().unwrap()])
        .env("NEBULA3D_MEMORY_LIMIT", "100000")
        .output()
        .unwrap();
    assert_refused(&o, "memory");
    assert!(!v.exists());
    let o = command(&["synth", "--n", "16", "--out", v.to_str().unwrap(), "-q"])
        .env("NEBULA3D_MEMORY_LIMIT", "100000")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn scaling_and_gain_cards_that_are_no_numbers_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    for (key, value, needle) in [
        ("BSCALE", "0", "BSCALE = 0"),
        ("BSCALE", "'abc'", "BSCALE = 'abc'"),
        ("GAIN", "'fast'", "GAIN = 'fast'"),
        ("BZERO", "'x'", "BZERO"),
    ] {
        let p = dir.path().join(format!("{key}.fits"));
        write_fits_f32(&p, 64, 64, &frame(2), &[card(key, value)]);
        let o = nebula3d(&[
            "prepare",
            p.to_str().unwrap(),
            "--out",
            dir.path().join("o").to_str().unwrap(),
        ]);
        assert_refused(&o, needle);
        assert_refused(&o, p.to_str().unwrap());
    }
}

#[test]
fn mismatched_ctype_axes_are_no_sky_wcs_but_star_pixel_needs_none() {
    let dir = tempfile::tempdir().unwrap();
    let mut wcs = tan_wcs(32.5, 32.5);
    wcs[1] = card("CTYPE2", "'GLAT-TAN'");
    let p = dir.path().join("glat.fits");
    write_fits_f32(&p, 64, 64, &frame(3), &wcs);
    let out = dir.path().join("o");
    let o = nebula3d(&[
        "prepare",
        p.to_str().unwrap(),
        "--star-radec",
        "83.8,-5.4",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_refused(&o, "GLAT-TAN");
    // --star-pixel works without the broken WCS, and says it was left out.
    let o = nebula3d(&[
        "prepare",
        p.to_str().unwrap(),
        "--star-pixel",
        "32.5,32.5",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("WCS not used"), "{}", stderr(&o));
    assert!(out.join("target.fits").exists());
}

#[test]
fn option_values_are_checked_at_the_boundary_with_exit_status_2() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("o");
    let out = out.to_str().unwrap();
    for (flag, value, needle) in [
        ("--albedo", "-1", "--albedo"),
        ("--star-luminosity", "-1", "--star-luminosity"),
        ("--checkpoint-every", "-1", "--checkpoint-every"),
        ("--teff", "-5", "--teff"),
        ("--albedo", "0", "scatters nothing"),
        ("--device", "99", "--device 99"),
        ("--cube-side", "1e300", "--cube-side"),
        ("--resolution", "100000", "--resolution"),
    ] {
        let o = nebula3d(&[
            "reconstruct",
            EXAMPLE,
            "--star-radec",
            STAR,
            "--out",
            out,
            flag,
            value,
        ]);
        assert_refused(&o, needle);
        assert_eq!(code(&o), 2, "{flag} {value}: {}", stderr(&o));
        assert!(
            !stderr(&o).contains("unexpected argument"),
            "{}",
            stderr(&o)
        );
        assert!(!Path::new(out).exists(), "{flag} {value} wrote output");
    }
    let vol = dir.path().join("v.h5");
    nebula3d_ok(&["synth", "--n", "8", "--out", vol.to_str().unwrap(), "-q"]);
    let png = dir.path().join("a.png");
    let o = nebula3d(&[
        "render",
        vol.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
        "--device",
        "99",
    ]);
    assert_refused(&o, "--device 99");
    assert_eq!(code(&o), 2);
    let o = nebula3d(&[
        "synth",
        "--n",
        "8",
        "--out",
        vol.to_str().unwrap(),
        "--teff",
        "-5",
    ]);
    assert_refused(&o, "--teff");
}

#[test]
fn clap_errors_are_one_line_and_json_when_asked() {
    for args in [
        &["render", "--bogus"][..],
        &["render"][..],
        &["reconstruct", "x", "--out", "o", "--preset", "slow"][..],
        &["reconstruct", "x", "--out", "o", "--albedo", "abc"][..],
    ] {
        let o = nebula3d(args);
        assert_refused(&o, "nebula3d: error:");
        assert_eq!(stderr(&o).lines().count(), 1, "{args:?}: {}", stderr(&o));
        assert_eq!(code(&o), 2, "{args:?}");
    }
    let o = nebula3d(&["--json", "render", "--bogus"]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("an error as JSON");
    assert_eq!(v["type"], "error");
    assert_eq!(v["exit_code"], 2);
    assert!(v["message"].as_str().unwrap().contains("--bogus"), "{v}");
    let o = nebula3d(&["--json", "render", "absent.h5", "--out", "a.png"]);
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("an error as JSON");
    assert_eq!(
        (v["type"].as_str(), v["exit_code"].as_i64()),
        (Some("error"), Some(1))
    );
    assert!(v["message"].as_str().unwrap().contains("absent.h5"), "{v}");
}

#[test]
fn damaged_volume_attributes_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let vol = dir.path().join("v.h5");
    nebula3d_ok(&["synth", "--n", "8", "--out", vol.to_str().unwrap(), "-q"]);
    let png = dir.path().join("a.png");
    let damaged = |name: &str, edit: &dyn Fn(&hdf5_metno::File)| {
        let p = dir.path().join(name);
        std::fs::copy(&vol, &p).unwrap();
        edit(&hdf5_metno::File::append(&p).unwrap());
        p
    };
    let huge = damaged("huge.h5", &|f| {
        f.attr("voxel_size").unwrap().write_scalar(&1e300).unwrap()
    });
    let shape = damaged("shape.h5", &|f| {
        f.attr("shape_xyz")
            .unwrap()
            .write_raw(&[9i64, 8, 8])
            .unwrap()
    });
    for (p, needle) in [(huge, "voxel_size"), (shape, "shape_xyz")] {
        for backend in ["cpu", "auto"] {
            let o = nebula3d(&[
                "render",
                p.to_str().unwrap(),
                "--out",
                png.to_str().unwrap(),
                "--backend",
                backend,
            ]);
            assert_refused(&o, needle);
            assert_refused(&o, p.to_str().unwrap());
            assert!(!png.exists());
        }
    }
    let o = nebula3d(&[
        "render",
        vol.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
        "--luminosity",
        "1e59",
    ]);
    assert_refused(&o, "float32");
    assert_refused(&o, vol.to_str().unwrap());
}

#[test]
fn outputs_into_a_file_or_a_missing_folder_say_so() {
    let dir = tempfile::tempdir().unwrap();
    let vol = dir.path().join("v.h5");
    nebula3d_ok(&["synth", "--n", "8", "--out", vol.to_str().unwrap(), "-q"]);
    let file = dir.path().join("file");
    std::fs::write(&file, "x").unwrap();
    let o = nebula3d(&[
        "render",
        vol.to_str().unwrap(),
        "--out",
        file.join("a.png").to_str().unwrap(),
    ]);
    assert_refused(&o, "is a file, not a folder");
    let o = nebula3d(&["resume", file.to_str().unwrap()]);
    assert_refused(&o, "is a file");
    let o = nebula3d(&["resume", dir.path().to_str().unwrap()]);
    assert_refused(&o, "no checkpoint");
}

/// A fast fit of the bundled example at 8³, one level.
/// A fast fit of the bundled photograph that succeeds, at side `n` over `levels`:
/// these tests are about files and exit codes, so prepare's star masks (which on this
/// photograph's thousands of sources leave an 8² fit `poor`) are off.
fn fit_at(out: &Path, n: &str, levels: &str, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "reconstruct",
        EXAMPLE,
        "--mask-stars",
        "off",
        "--star-radec",
        STAR,
        "--resolution",
        n,
        "--levels",
        levels,
        "--preset",
        "fast",
        "--backend",
        "cpu",
        "--out",
        out.to_str().unwrap(),
        "-q",
        "--json",
    ];
    args.extend_from_slice(extra);
    nebula3d(&args)
}

/// One 8² level.
fn quick_fit(out: &Path, extra: &[&str]) -> std::process::Output {
    fit_at(out, "8", "1", extra)
}

#[test]
fn a_damaged_checkpoint_is_refused_before_anything_is_rewritten() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let o = quick_fit(&out, &["--star-luminosity", "1e4"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let ckpt = out.join("checkpoint.h5");
    let good = std::fs::read(&ckpt).unwrap();
    for bad in [f32::NAN, -1.0] {
        std::fs::write(&ckpt, &good).unwrap();
        {
            let f = hdf5_metno::File::append(&ckpt).unwrap();
            let ds = f.dataset("density").unwrap();
            let mut d: Vec<f32> = ds.read_raw().unwrap();
            d[7] = bad;
            ds.write_raw(&d).unwrap();
        }
        let before: Vec<_> = ["target.fits", "mask.png", "log.jsonl", "volume.h5"]
            .iter()
            .map(|n| std::fs::read(out.join(n)).unwrap())
            .collect();
        let o = nebula3d(&["resume", out.to_str().unwrap()]);
        assert_refused(&o, "checkpoint.h5");
        assert_refused(&o, "density");
        let after: Vec<_> = ["target.fits", "mask.png", "log.jsonl", "volume.h5"]
            .iter()
            .map(|n| std::fs::read(out.join(n)).unwrap())
            .collect();
        assert!(before == after, "resume rewrote outputs before refusing");
    }
}

fn relative_rms(o: &std::process::Output) -> Option<f64> {
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["command"] == "reconstruct")
        .find_map(|v| v["relative_rms"].as_f64())
}

#[test]
fn a_fit_that_explains_nothing_ends_with_exit_status_3() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bright");
    let o = quick_fit(&out, &["--star-luminosity", "1e30"]);
    assert_eq!(code(&o), 3, "{}", stderr(&o));
    assert_refused(&o, "explains almost nothing");
    assert!(
        out.join("volume.h5").exists(),
        "outputs are kept for inspection"
    );
    // The same fit with a luminosity that can light the image succeeds.
    let o = quick_fit(&dir.path().join("ok"), &["--star-luminosity", "1e4"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(relative_rms(&o).unwrap() < 0.95);
}

#[test]
fn a_synthetic_frame_fit_is_never_a_quiet_failure() {
    // synth, render, reconstruct with the star given: either a fit that explains the
    // frame, or exit status 3 with the reason (issue 14: glare masked 940 of 1024).
    let dir = tempfile::tempdir().unwrap();
    let vol = dir.path().join("v.h5");
    let fits = dir.path().join("f.fits");
    nebula3d_ok(&["synth", "--n", "32", "--out", vol.to_str().unwrap(), "-q"]);
    nebula3d_ok(&[
        "render",
        vol.to_str().unwrap(),
        "--out",
        fits.to_str().unwrap(),
        "--backend",
        "cpu",
        "-q",
    ]);
    let out = dir.path().join("o");
    let o = nebula3d(&[
        "reconstruct",
        fits.to_str().unwrap(),
        "--star-pixel",
        "16.5,16.5",
        "--resolution",
        "8",
        "--levels",
        "1",
        "--preset",
        "fast",
        "--backend",
        "cpu",
        "--out",
        out.to_str().unwrap(),
        "-q",
        "--json",
    ]);
    match code(&o) {
        0 => assert!(relative_rms(&o).unwrap() < 0.95, "quiet poor fit"),
        // A poor fit (src/fit/quality.rs) says so, with its chi² and likely cause.
        3 => assert_refused(&o, "poor fit"),
        // prepare refusing the noise-free frame (its glare mask covers the crop) is
        // a clear refusal too, naming the frame.
        1 => assert_refused(&o, fits.to_str().unwrap()),
        c => assert_refused(&o, &format!("unexpected exit {c}")),
    }
}

#[test]
fn images_without_signal_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    for (name, value) in [("zero", 0.0f32), ("negative", -5.0), ("constant", 7.0)] {
        let p = dir.path().join(format!("{name}.fits"));
        write_fits_f32(&p, 64, 64, &vec![value; 64 * 64], &[]);
        let out = dir.path().join(name);
        let o = nebula3d(&[
            "reconstruct",
            p.to_str().unwrap(),
            "--star-pixel",
            "32,32",
            "--resolution",
            "8",
            "--levels",
            "1",
            "--preset",
            "fast",
            "--backend",
            "cpu",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert_refused(&o, p.to_str().unwrap());
        assert_refused(&o, "no signal");
    }
}

// ---- Issue 19: absurd values, damaged files, special files, one exit-code contract.

/// Runs the binary with a time limit: a hang is a failure, not a stuck CI job.
fn within(seconds: u64, args: &[&str]) -> std::process::Output {
    let mut child = command(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed().as_secs() > seconds {
            let _ = child.kill();
            panic!("{args:?} still ran after {seconds} s");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

#[test]
fn values_far_outside_their_range_are_refused_with_status_2_in_every_command() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let vol = d("v.h5");
    nebula3d_ok(&["synth", "--n", "8", "--out", &vol, "-q"]);
    let fit = ["reconstruct", EXAMPLE, "--star-radec", STAR, "--out"];
    let run = d("run");
    let (png, txt, fits, vti, s5) = (d("a.png"), d("a.txt"), d("e.fits"), d("e.vti"), d("s.h5"));
    let cases: Vec<(Vec<&str>, &str)> = vec![
        ([&fit[..], &[&run, "--kappa", "1e-300"]].concat(), "--kappa"),
        (
            [&fit[..], &[&run, "--max-time", "1e30"]].concat(),
            "--max-time",
        ),
        (
            [&fit[..], &[&run, "--albedo", "1e-300"]].concat(),
            "--albedo",
        ),
        (
            [&fit[..], &[&run, "--length-unit", "furlong"]].concat(),
            "furlong",
        ),
        (
            [&fit[..], &[&run, "--star-radec", "400,100"]].concat(),
            "--star-radec",
        ),
        // kappa and the side are each in range; their product is not.
        (
            [&fit[..], &[&run, "--kappa", "1e-15", "--cube-side", "1e-5"]].concat(),
            "kappa",
        ),
        (vec!["resume", &run, "--max-time", "1e30"], "--max-time"),
        (
            vec!["prepare", EXAMPLE, "--out", &run, "--psf-fwhm", "1e30"],
            "--psf-fwhm",
        ),
        (
            vec!["prepare", EXAMPLE, "--out", &run, "--psf-fwhm", "1e4"],
            "--psf-fwhm",
        ),
        (
            vec!["prepare", EXAMPLE, "--out", &run, "--psf-fwhm", "1e8"],
            "--psf-fwhm",
        ),
        (
            vec![
                "prepare",
                EXAMPLE,
                "--out",
                &run,
                "--mask-radius-scale",
                "1e30",
            ],
            "--mask-radius-scale",
        ),
        (
            vec!["prepare", EXAMPLE, "--out", &run, "--crop", "0"],
            "--crop",
        ),
        (
            vec![
                "prepare",
                EXAMPLE,
                "--out",
                &run,
                "--star-radec",
                "21:61:00,10",
            ],
            "--star-radec",
        ),
        (
            vec!["render", &vol, "--out", &png, "--albedo", "-1"],
            "--albedo",
        ),
        (
            vec!["render", &vol, "--out", &png, "--kappa", "1e-300"],
            "--kappa",
        ),
        (vec!["render", &vol, "--out", &txt], "a.txt"),
        (
            vec![
                "export",
                &vol,
                "--format",
                "fits",
                "--length-unit",
                "pc",
                "--cube-side",
                "1e30",
                "--out",
                &fits,
            ],
            "--cube-side",
        ),
        (
            vec![
                "export",
                &vol,
                "--format",
                "fits",
                "--length-unit",
                "furlong",
                "--cube-side",
                "1",
                "--out",
                &fits,
            ],
            "furlong",
        ),
        (
            vec!["export", &vol, "--format", "fits", "--out", &vti],
            "--format fits",
        ),
        (
            vec!["export", &vol, "--format", "vtk", "--out", &fits],
            "--format vtk",
        ),
        (
            vec!["synth", "--out", &s5, "--albedo", "1e-300"],
            "--albedo",
        ),
        (vec!["synth", "--out", &s5, "--tau", "1e30"], "--tau"),
        (vec!["bench", "render", "--sizes", "0"], "--sizes"),
        (vec!["bench", "render", "--runs", "0"], "--runs"),
    ];
    for (args, needle) in cases {
        let o = within(60, &args);
        assert_refused(&o, needle);
        assert_eq!(code(&o), 2, "{args:?}: {}", stderr(&o));
        assert!(!Path::new(&run).exists(), "{args:?} left {run}");
    }
    // A --length-unit from a pipeline file is refused the same way.
    let p = d("p.toml");
    std::fs::write(&p, format!("input = \"{}\"\nout = \"r\"\n[prepare]\nstar_radec = \"{STAR}\"\n[reconstruct]\nlength_unit = \"furlong\"\n", std::fs::canonicalize(EXAMPLE).unwrap().display())).unwrap();
    let o = within(60, &["run", &p]);
    assert_refused(&o, "furlong");
    assert_eq!(code(&o), 2);
    // A value of the wrong type in a pipeline is a refused value too.
    std::fs::write(
        &p,
        "input = \"x.fits\"\nout = \"r\"\n[prepare]\nresolution = \"abc\"\n",
    )
    .unwrap();
    let o = within(60, &["run", &p]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
}

#[test]
fn range_edges_of_psf_and_mask_sizes_end_in_bounded_time() {
    let dir = tempfile::tempdir().unwrap();
    for (flag, value) in [("--psf-fwhm", "200"), ("--mask-radius-scale", "20")] {
        let out = dir.path().join(flag.trim_start_matches('-'));
        let o = within(
            120,
            &[
                "prepare",
                EXAMPLE,
                "--star-radec",
                STAR,
                flag,
                value,
                "--out",
                out.to_str().unwrap(),
                "-q",
            ],
        );
        assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
        assert!(matches!(code(&o), 0..=3), "{flag} {value}: {}", stderr(&o));
    }
}

#[test]
fn pixels_too_small_for_float32_weights_are_refused_not_kept() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tiny.fits");
    let data: Vec<f32> = frame(3).iter().map(|v| v * 1e-36).collect();
    write_fits_f32(&path, 64, 64, &data, &[]);
    let o = nebula3d(&[
        "prepare",
        path.to_str().unwrap(),
        "--star-pixel",
        "32.5,32.5",
        "--out",
        dir.path().join("p").to_str().unwrap(),
    ]);
    assert!(!stderr(&o).contains("% of pixels kept"), "{}", stderr(&o));
    assert_refused(&o, "weight");
    assert_eq!(code(&o), 2);
}

#[test]
fn a_changed_density_in_a_volume_file_is_refused_not_rendered() {
    let dir = tempfile::tempdir().unwrap();
    let vol = dir.path().join("v.h5");
    let v = vol.to_str().unwrap();
    nebula3d_ok(&["synth", "--n", "8", "--out", v, "-q"]);
    {
        let f = hdf5_metno::File::append(&vol).unwrap();
        let ds = f.dataset("density").unwrap();
        let d: Vec<f32> = ds.read_raw().unwrap();
        // What one flipped byte did in the probe: the densities read as zeros.
        let zeros = vec![0f32; d.len()];
        ds.write_raw(&zeros).unwrap();
    }
    let png = dir.path().join("a.png");
    let o = nebula3d(&[
        "render",
        v,
        "--out",
        png.to_str().unwrap(),
        "--backend",
        "cpu",
    ]);
    assert_refused(&o, "checksum");
    assert_refused(&o, "v.h5");
    assert!(!stderr(&o).contains("peak 0"), "{}", stderr(&o));
    assert!(!png.exists());
    let o = nebula3d(&[
        "export",
        v,
        "--format",
        "fits",
        "--out",
        dir.path().join("e.fits").to_str().unwrap(),
    ]);
    assert_refused(&o, "checksum");
}

#[test]
fn a_flipped_bit_or_edited_settings_in_a_checkpoint_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let o = fit16(&out, &["--star-luminosity", "1e4"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let ckpt = out.join("checkpoint.h5");
    let good = std::fs::read(&ckpt).unwrap();
    let c = nebula3d::fit::Checkpoint::read(&ckpt).unwrap();
    let bytes = nebula3d::io::volume::f32_bytes(&c.density);
    let at = good
        .windows(bytes.len())
        .position(|w| w == bytes.as_slice())
        .expect("the density is stored raw");
    // Flips in the density's bytes: the exponent's top bit (the 4.7e17 the probe saw)
    // and the lowest mantissa bit (a change of 1e-7 that no range check can see).
    let mut edits: Vec<Vec<u8>> = vec![];
    for (voxel, byte, bit) in [(5, 3, 6), (9, 0, 0), (c.density.len() - 1, 2, 3)] {
        let mut d = good.clone();
        d[at + 4 * voxel + byte] ^= 1 << bit;
        edits.push(d);
    }
    // The settings' levels edited: [8, 16] to [8, 12], a 12³ grid for a 16³ run.
    let key = b"\"levels\":[8,16]";
    let k = good
        .windows(key.len())
        .position(|w| w == key)
        .expect("settings stored as text");
    let mut d = good.clone();
    d[k + 12..k + 14].copy_from_slice(b"12");
    edits.push(d);
    for (i, bad) in edits.iter().enumerate() {
        std::fs::write(&ckpt, bad).unwrap();
        let before = std::fs::read(out.join("volume.h5")).unwrap();
        let o = nebula3d(&["resume", out.to_str().unwrap(), "--backend", "cpu"]);
        assert_refused(&o, "checkpoint.h5");
        let e = stderr(&o);
        assert!(
            e.contains("checksum") || e.contains("levels"),
            "edit {i}: {e}"
        );
        assert_eq!(std::fs::read(out.join("volume.h5")).unwrap(), before);
    }
}

#[test]
fn a_render_that_shows_nothing_of_real_dust_exits_3() {
    let dir = tempfile::tempdir().unwrap();
    let vol = dir.path().join("v.h5");
    nebula3d_ok(&["synth", "--n", "8", "--out", vol.to_str().unwrap(), "-q"]);
    let fits = dir.path().join("far.fits");
    let o = nebula3d(&[
        "render",
        vol.to_str().unwrap(),
        "--out",
        fits.to_str().unwrap(),
        "--star-position",
        "1e30,0,0",
        "--backend",
        "cpu",
    ]);
    assert_refused(&o, "meaningless");
    assert_eq!(code(&o), 3);
    assert!(fits.exists(), "written for inspection");
}

#[test]
fn outputs_are_regular_files_inside_the_named_folder() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("cloud.h5");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
    let o = within(30, &["synth", "--n", "4", "--out", fifo.to_str().unwrap()]);
    assert_refused(&o, "FIFO");
    use std::os::unix::fs::FileTypeExt;
    assert!(std::fs::metadata(&fifo).unwrap().file_type().is_fifo());
    let o = nebula3d(&["synth", "--n", "4", "--out", "/dev/null"]);
    assert_refused(&o, "character device");
    // A pipeline step aimed outside the run's folder is refused before the fit.
    let p = dir.path().join("p.toml");
    std::fs::write(
        &p,
        format!(
            "input = \"{}\"\nout = \"run\"\n[prepare]\nstar_radec = \"{STAR}\"\nresolution = 8\n[reconstruct]\nbackend = \"cpu\"\n[[render]]\nout = \"../../x.png\"\n",
            std::fs::canonicalize(EXAMPLE).unwrap().display()
        ),
    )
    .unwrap();
    let o = within(30, &["run", p.to_str().unwrap()]);
    assert_refused(&o, "leaves the run's folder");
    assert_eq!(code(&o), 2);
    assert!(!dir.path().join("run").exists(), "the fit ran");
}

#[test]
fn a_pipeline_is_checked_whole_before_its_fit() {
    let dir = tempfile::tempdir().unwrap();
    let input = std::fs::canonicalize(EXAMPLE).unwrap();
    for (step, needle) in [
        ("[[render]]\nout = \"front.txt\"\n", "front.txt"),
        ("[[render]]\nout = \"f.png\"\nalbedo = -1\n", "--albedo"),
        (
            "[[export]]\nformat = \"fits\"\nout = \"d.vti\"\n",
            "--format fits",
        ),
        (
            "[[export]]\nformat = \"radmc3d\"\nout = \"r\"\ndust = \"no-such.toml\"\n",
            "no-such.toml",
        ),
    ] {
        let p = dir.path().join("p.toml");
        std::fs::write(
            &p,
            format!(
                "input = \"{}\"\nout = \"run\"\n[prepare]\nstar_radec = \"{STAR}\"\nresolution = 8\n[reconstruct]\nbackend = \"cpu\"\n{step}",
                input.display()
            ),
        )
        .unwrap();
        let o = within(30, &["run", p.to_str().unwrap()]);
        assert_refused(&o, needle);
        assert_eq!(code(&o), 2, "{step}: {}", stderr(&o));
        assert!(!dir.path().join("run").exists(), "{step}: the fit ran");
    }
}

#[test]
fn prepare_takes_the_run_lock() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("busy");
    let _held = nebula3d::io::lock::DirLock::acquire(&out).unwrap();
    std::fs::write(out.join("target.fits"), b"the running fit's").unwrap();
    let o = nebula3d(&[
        "prepare",
        EXAMPLE,
        "--star-radec",
        STAR,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_refused(&o, "another nebula3d run");
    assert_eq!(
        std::fs::read(out.join("target.fits")).unwrap(),
        b"the running fit's"
    );
}

#[test]
fn a_max_time_stop_exits_75_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let o = fit16(&out, &["--star-luminosity", "1e4", "--max-time", "0.001"]);
    assert_eq!(code(&o), 75, "{}", stderr(&o));
    assert!(stderr(&o).contains("--max-time"), "{}", stderr(&o));
    let last = String::from_utf8_lossy(&o.stdout)
        .lines()
        .last()
        .unwrap_or("")
        .to_string();
    assert!(last.contains("\"interrupted\""), "{last}");
    let c = nebula3d::fit::Checkpoint::read(&out.join("checkpoint.h5")).unwrap();
    assert!(!c.finished);
    let o = nebula3d(&["resume", out.to_str().unwrap(), "-q"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
}

/// `quick_fit` at 16³ over two levels.
fn fit16(out: &Path, extra: &[&str]) -> std::process::Output {
    fit_at(out, "16", "2", extra)
}

/// A long enough fit to signal in the middle of.
fn slow_fit(out: &Path) -> Vec<String> {
    [
        "reconstruct",
        EXAMPLE,
        "--target",
        "NGC 7023",
        "--resolution",
        "64",
        "--preset",
        "accurate",
        "--backend",
        "cpu",
        "--checkpoint-every",
        "0",
        "-q",
        "--out",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([out.to_str().unwrap().to_string()])
    .collect()
}

fn wait_for(path: &Path, needle: &str, seconds: u64) -> String {
    let t0 = std::time::Instant::now();
    loop {
        let text = std::fs::read_to_string(path).unwrap_or_default();
        if text.contains(needle) || t0.elapsed().as_secs() > seconds {
            return text;
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
}

#[test]
fn sigusr1_checkpoints_and_stops_with_75_also_sent_as_slurm_sends_it() {
    let dir = tempfile::tempdir().unwrap();
    // Sent to the process itself.
    let out = dir.path().join("direct");
    let args = slow_fit(&out);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let child = command(&args)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    wait_for(&out.join("checkpoint.h5"), "", 0);
    std::thread::sleep(std::time::Duration::from_millis(1500));
    unsafe { libc::kill(child.id() as i32, libc::SIGUSR1) };
    let o = child.wait_with_output().unwrap();
    assert_eq!(code(&o), 75, "{}", stderr(&o));
    assert!(stderr(&o).contains("SIGUSR1"), "{}", stderr(&o));
    // `--signal=B:USR1@N`: only the batch shell gets it. A script without `exec` or a
    // trap dies of it; nebula3d, its child, must still checkpoint and stop.
    let out = dir.path().join("shell");
    let err = dir.path().join("err.txt");
    let script = format!(
        "\"$0\" {} 2>\"$1\"; echo the shell went on",
        slow_fit(&out)[..]
            .iter()
            .map(|a| format!("'{a}'"))
            .collect::<Vec<_>>()
            .join(" ")
    );
    let mut shell = std::process::Command::new("bash")
        .args([
            "-c",
            &script,
            env!("CARGO_BIN_EXE_nebula3d"),
            err.to_str().unwrap(),
        ])
        .env("SLURM_JOB_ID", "19")
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(2500));
    unsafe { libc::kill(shell.id() as i32, libc::SIGUSR1) };
    let st = shell.wait().unwrap();
    assert!(
        !st.success(),
        "the shell should die of SIGUSR1 as bash does"
    );
    let text = wait_for(&err, "stopped by SIGUSR1", 120);
    assert!(text.contains("stopped by SIGUSR1"), "{text}");
    let c = nebula3d::fit::Checkpoint::read(&out.join("checkpoint.h5")).unwrap();
    assert!(!c.finished, "the run went on to the end");
}
