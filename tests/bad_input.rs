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
        ("--albedo", "-1", "albedo -1"),
        ("--star-luminosity", "-1", "--star-luminosity"),
        ("--checkpoint-every", "-1", "--checkpoint-every"),
        ("--teff", "-5", "--teff -5"),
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
    assert_refused(&o, "--teff -5");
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
        "1e300",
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
fn quick_fit(out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "reconstruct",
        EXAMPLE,
        "--star-radec",
        STAR,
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
    ];
    args.extend_from_slice(extra);
    nebula3d(&args)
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
