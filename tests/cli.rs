//! The `nebula3d` binary as a user runs it: outputs, headers, and bad input.

mod common;

use common::{assert_refused, nebula3d, stderr};
use fitsio::FitsFile;
use std::path::Path;

fn synth(dir: &Path, n: &str) -> String {
    let vol = dir.join("v.h5").display().to_string();
    let o = nebula3d(&["synth", "--n", n, "--seed", "3", "--out", &vol, "-q"]);
    assert!(o.status.success(), "{}", stderr(&o));
    vol
}

#[test]
fn render_writes_fits_with_the_model_and_a_png() {
    let dir = tempfile::tempdir().unwrap();
    let vol = synth(dir.path(), "16");
    let fits = dir.path().join("f.fits");
    let png = dir.path().join("f.png");
    let o = nebula3d(&[
        "render",
        &vol,
        "--out",
        fits.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
        "--backend",
        "cpu",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("CPU"),
        "does not say which backend: {}",
        stderr(&o)
    );
    let log: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(log["width"], 16);
    let mut f = FitsFile::open(&fits).unwrap();
    let hdu = f.primary_hdu().unwrap();
    let data: Vec<f32> = hdu.read_image(&mut f).unwrap();
    assert_eq!(data.len(), 256);
    assert!(data.iter().all(|v| v.is_finite() && *v >= 0.0));
    assert!(
        (data.iter().map(|&v| v as f64).sum::<f64>() - log["sum"].as_f64().unwrap()).abs() < 1e-9
    );
    // The synthetic volume's unit "arbitrary" is no FITS unit: left out, not written invalid.
    assert!(hdu.read_key::<String>(&mut f, "BUNIT").is_err());
    let g: f64 = hdu.read_key(&mut f, "HG_G").unwrap();
    assert_eq!(g, 0.6);
    let img = image::open(&png).unwrap();
    assert_eq!((img.width(), img.height()), (16, 16));
    // Nothing else was left in the folder.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);
}

#[test]
fn auto_backend_names_the_device_it_used() {
    let dir = tempfile::tempdir().unwrap();
    let vol = synth(dir.path(), "8");
    let out = dir.path().join("s.png");
    let o = nebula3d(&[
        "render",
        &vol,
        "--view",
        "side",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("OpenCL device") || e.contains("rendering on the CPU"),
        "{e}"
    );
}

#[test]
fn bad_input_is_refused_without_output() {
    let dir = tempfile::tempdir().unwrap();
    let vol = synth(dir.path(), "8");
    let out = dir.path().join("o.fits");
    let o = out.to_str().unwrap();
    let missing = dir.path().join("missing.h5");
    assert_refused(
        &nebula3d(&["render", missing.to_str().unwrap(), "--out", o]),
        "no such file",
    );
    let junk = dir.path().join("junk.h5");
    std::fs::write(&junk, b"\x89HDF\r\n junk").unwrap();
    assert_refused(
        &nebula3d(&["render", junk.to_str().unwrap(), "--out", o]),
        "not a readable HDF5 file",
    );
    assert_refused(&nebula3d(&["render", &vol, "--g", "1", "--out", o]), "--g");
    assert_refused(
        &nebula3d(&["render", &vol, "--albedo", "1.5", "--out", o]),
        "albedo",
    );
    assert_refused(
        &nebula3d(&["render", &vol, "--view", "upside", "--out", o]),
        "not 'front'",
    );
    assert_refused(
        &nebula3d(&["render", &vol, "--size", "0", "--out", o]),
        "--size",
    );
    assert_refused(
        &nebula3d(&["render", &vol, "--luminosity", "-3", "--out", o]),
        "luminosity",
    );
    assert_refused(
        &nebula3d(&[
            "render",
            &vol,
            "--out",
            dir.path().join("x.jpg").to_str().unwrap(),
        ]),
        "unknown output format",
    );
    assert_refused(
        &nebula3d(&[
            "render",
            &vol,
            "--out",
            dir.path().join("no/dir.fits").to_str().unwrap(),
        ]),
        "does not exist",
    );
    assert_refused(
        &nebula3d(&[
            "render",
            &vol,
            "--backend",
            "opencl",
            "--device",
            "99",
            "--out",
            o,
        ]),
        "device 99",
    );
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    let mut names = names;
    names.sort();
    assert_eq!(names, vec!["junk.h5", "v.h5"], "left behind: {names:?}");
}

#[test]
fn output_names_with_brackets_and_parentheses_are_taken_literally() {
    let dir = tempfile::tempdir().unwrap();
    let sub = dir.path().join("run (1) [a]");
    std::fs::create_dir(&sub).unwrap();
    let vol = synth(&sub, "6");
    let fits = sub.join("view[0](x).fits");
    let o = nebula3d(&[
        "render",
        &vol,
        "--backend",
        "cpu",
        "--out",
        fits.to_str().unwrap(),
        "-q",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let f = nebula3d::ingest::read_frame(&fits, &Default::default()).unwrap();
    assert_eq!((f.width, f.height), (6, 6));
}

const EXAMPLE: &str = "examples/data/ngc7023.fits";
const STAR: &str = "315.40383,68.16328";

fn code(o: &std::process::Output) -> i32 {
    o.status.code().unwrap_or(-1)
}

/// `--json`'s standard output: every line a JSON object with a `type`, exactly one
/// `result`, and it is the last line.
fn json_lines(o: &std::process::Output, what: &str) -> Vec<serde_json::Value> {
    let out = String::from_utf8_lossy(&o.stdout);
    let lines: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{what}: not JSON ({e}): {l}")))
        .collect();
    assert!(lines.iter().all(|l| l["type"].is_string()), "{what}: {out}");
    let results = lines.iter().filter(|l| l["type"] == "result").count();
    assert_eq!(results, 1, "{what}: {results} result lines: {out}");
    assert_eq!(lines.last().unwrap()["type"], "result", "{what}: {out}");
    lines
}

/// Issue 19's contract, per command: 0 done, 1 failed, 2 refused input, 3 poor or
/// meaningless result, 75 stopped and resumable.
#[test]
fn every_command_keeps_one_exit_code_contract() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let (vol, run, fit) = (d("v.h5"), d("run"), d("fit"));
    let pipeline = d("p.toml");
    std::fs::write(
        &pipeline,
        format!(
            "input = \"{}\"\nout = \"piped\"\n[prepare]\nstar_radec = \"{STAR}\"\nresolution = 8\nmask_stars = \"off\"\n\
             [reconstruct]\nbackend = \"cpu\"\nlevels = 1\npreset = \"fast\"\nstar_luminosity = 1e4\n\
             [[render]]\nout = \"f.png\"\n[[export]]\nformat = \"fits\"\nout = \"d.fits\"\n",
            std::fs::canonicalize(EXAMPLE).unwrap().display()
        ),
    )
    .unwrap();
    // Star masks off: an 8² fit of the photograph with prepare's masks grades poor
    // (exit 3), and these cases are about the contract, not the fit.
    let quick = [
        "--mask-stars",
        "off",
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
        "--star-luminosity",
        "1e4",
    ];
    let fit_args: Vec<&str> = [&["reconstruct", EXAMPLE, "--out", &fit][..], &quick[..]].concat();
    let (missing, png, fits) = (d("no-such.h5"), d("a.png"), d("e.fits"));
    let cases: Vec<(i32, Vec<&str>)> = vec![
        (0, vec!["synth", "--n", "8", "--out", &vol, "-q"]),
        (2, vec!["synth", "--n", "0", "--out", &vol]),
        (
            1,
            vec!["synth", "--n", "4", "--out", "/no/such/folder/v.h5"],
        ),
        (
            0,
            vec!["render", &vol, "--out", &png, "--backend", "cpu", "-q"],
        ),
        (2, vec!["render", &vol, "--out", &png, "--size", "0"]),
        (1, vec!["render", &missing, "--out", &png]),
        (
            0,
            vec!["export", &vol, "--format", "fits", "--out", &fits, "-q"],
        ),
        (2, vec!["export", &vol, "--format", "vtk", "--out", &fits]),
        (
            1,
            vec!["export", &missing, "--format", "fits", "--out", &fits],
        ),
        (
            0,
            vec![
                "prepare",
                EXAMPLE,
                "--star-radec",
                STAR,
                "--out",
                &run,
                "-q",
            ],
        ),
        (
            2,
            vec!["prepare", EXAMPLE, "--star-radec", "1,2,3", "--out", &run],
        ),
        (1, vec!["prepare", &missing, "--out", &run]),
        (0, [&fit_args[..], &["-q"]].concat()),
        (
            2,
            vec!["reconstruct", EXAMPLE, "--out", &fit, "--kappa", "0"],
        ),
        (1, vec!["reconstruct", &missing, "--out", &fit]),
        (0, vec!["resume", &fit, "-q"]),
        (2, vec!["resume", &fit, "--max-time", "-1"]),
        (1, vec!["resume", &missing]),
        (0, vec!["run", &pipeline, "-q"]),
        (2, vec!["run", &pipeline, "--albedo", "7"]),
        (1, vec!["run", &missing]),
        (2, vec!["batch", &pipeline, "--out", &run, "--jobs", "0"]),
        (1, vec!["batch", "status", &missing]),
        (0, vec!["devices"]),
        (
            0,
            vec![
                "bench",
                "render",
                "--sizes",
                "4",
                "--runs",
                "1",
                "--backends",
                "cpu",
                "-q",
            ],
        ),
        (2, vec!["bench", "render", "--runs", "0"]),
        (2, vec!["bench", "nothing"]),
    ];
    for (want, args) in cases {
        let o = nebula3d(&args);
        assert_eq!(code(&o), want, "{args:?}: {}", stderr(&o));
        assert!(!stderr(&o).contains("panicked"), "{args:?}: {}", stderr(&o));
        if want != 0 {
            let e = stderr(&o);
            assert!(
                e.lines().any(|l| l.starts_with("nebula3d: error: ")),
                "{args:?}: {e}"
            );
        }
    }
    // 3 (a fit that explains nothing) and 75 (--max-time, signals) have tests of their
    // own in tests/bad_input.rs.
}

#[test]
fn every_command_ends_its_json_with_one_result_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let vol = d("v.h5");
    let o = nebula3d(&["synth", "--n", "8", "--out", &vol, "--json"]);
    assert_eq!(json_lines(&o, "synth")[0]["command"], "synth");
    let o = nebula3d(&[
        "render",
        &vol,
        "--out",
        &d("a.png"),
        "--backend",
        "cpu",
        "--json",
    ]);
    json_lines(&o, "render");
    let o = nebula3d(&[
        "export",
        &vol,
        "--format",
        "fits",
        "--out",
        &d("e.fits"),
        "--json",
    ]);
    json_lines(&o, "export");
    let o = nebula3d(&[
        "prepare",
        EXAMPLE,
        "--star-radec",
        STAR,
        "--out",
        &d("p"),
        "--json",
    ]);
    json_lines(&o, "prepare");
    let o = nebula3d(&["devices", "--json"]);
    json_lines(&o, "devices");
    let o = nebula3d(&[
        "bench",
        "render",
        "--sizes",
        "4",
        "--runs",
        "1",
        "--backends",
        "cpu",
        "--json",
    ]);
    json_lines(&o, "bench");
    // A pipeline: its fit, renders and exports are `step` lines; one result ends it.
    // The dust-scale guess (no luminosity, no zero point) is a warning line, and it
    // stays on standard error under --quiet: it changes what the result means.
    let p = d("p.toml");
    std::fs::write(
        &p,
        format!(
            "input = \"{}\"\nout = \"piped\"\n[prepare]\nstar_radec = \"{STAR}\"\nresolution = 8\nmask_stars = \"off\"\n\
             [reconstruct]\nbackend = \"cpu\"\nlevels = 1\npreset = \"fast\"\n\
             [[render]]\nout = \"f.png\"\n[[render]]\nout = \"f.fits\"\n[[export]]\nformat = \"fits\"\nout = \"d.fits\"\n",
            std::fs::canonicalize(EXAMPLE).unwrap().display()
        ),
    )
    .unwrap();
    let o = nebula3d(&["run", &p, "--json", "--quiet"]);
    assert!(matches!(code(&o), 0 | 3), "{}", stderr(&o));
    if code(&o) == 0 {
        let lines = json_lines(&o, "run");
        assert_eq!(lines.iter().filter(|l| l["type"] == "step").count(), 4);
        assert_eq!(lines.last().unwrap()["command"], "run");
        assert!(
            lines.iter().any(|l| l["type"] == "warning"),
            "no warning line"
        );
    }
    assert!(
        stderr(&o).contains("warning: "),
        "--quiet hid the warning: {}",
        stderr(&o)
    );
}

#[test]
fn a_catalog_batch_names_the_frames_it_skips() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    std::fs::copy(EXAMPLE, frames.join("ngc7023.fits")).unwrap();
    std::fs::copy(EXAMPLE, frames.join("mystery.fits")).unwrap();
    std::fs::write(frames.join("notes.txt"), "observing log").unwrap();
    // kappa x side out of range stops the batch after its plan: only the skips matter.
    let o = nebula3d(&[
        "batch",
        "--catalog",
        "catalogs/nebulae.toml",
        "--frames",
        frames.to_str().unwrap(),
        "--out",
        dir.path().join("b").to_str().unwrap(),
        "--kappa",
        "1e-15",
        "--cube-side",
        "1e-5",
        "--json",
    ]);
    let e = stderr(&o);
    assert!(e.contains("mystery.fits: skipped: no entry"), "{e}");
    assert!(e.contains("notes.txt: skipped: not a frame"), "{e}");
    assert!(!e.contains("ngc7023.fits: skipped"), "{e}");
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(out.matches("\"warning\"").count(), 2, "{out}");
    assert_eq!(code(&o), 2, "{e}");
}
