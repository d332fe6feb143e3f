//! Whole reconstructions through the binary: the bundled example, exact resume after
//! kill -9, and refusals.

mod common;

use common::{command as cmd, density, nebula3d as run, same_bits};
use std::path::Path;
use std::time::{Duration, Instant};

const EXAMPLE: &str = "examples/data/ngc7023.fits";
const STAR: &str = "315.40383,68.16328";

#[test]
fn bundled_example_reconstructs_at_32() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let o = run(&[
        "run",
        "pipelines/ngc7023.toml",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    for f in [
        "volume.h5",
        "front.fits",
        "target.fits",
        "mask.png",
        "report.png",
        "log.jsonl",
        "checkpoint.h5",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    let vf = nebula3d::io::volume::VolumeFile::read(&out.join("volume.h5")).unwrap();
    assert_eq!((vf.volume.nx, vf.volume.ny, vf.volume.nz), (32, 32, 32));
    assert!(vf.provenance.input_checksum.starts_with("sha256:"));
    assert!(vf.provenance.wcs.contains("RA---TAN"));
    let log = std::fs::read_to_string(out.join("log.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(log.lines().last().unwrap()).unwrap();
    assert_eq!(last["n"], 32);
    // Graded at worst fair (chi² per pixel 3.34 measured). The picture noise model
    // (a fractional floor on this photograph) weights the faint nebula more than the
    // sky's sigma did, so the weighted relative rms is 0.29 where it was below 0.05.
    assert!(last["chi2_per_pixel"].as_f64().unwrap() <= 10.0, "{last}");
    assert!(last["relative_rms"].as_f64().unwrap() < 0.35, "{last}");
}

#[test]
fn kill_and_resume_gives_the_same_volume() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a");
    let b = dir.path().join("b");
    let args = |out: &Path| {
        vec![
            "reconstruct".to_string(),
            EXAMPLE.into(),
            "--star-radec".into(),
            STAR.into(),
            "--star-luminosity".into(),
            "1e4".into(),
            "--resolution".into(),
            "32".into(),
            "--preset".into(),
            "accurate".into(),
            "--checkpoint-every".into(),
            "0".into(),
            "--backend".into(),
            "cpu".into(),
            "--out".into(),
            out.display().to_string(),
            "-q".into(),
        ]
    };
    let sa: Vec<String> = args(&a);
    let mut child = cmd(&sa.iter().map(String::as_str).collect::<Vec<_>>())
        .spawn()
        .unwrap();
    // Wait for a checkpoint inside the last level, then kill -9.
    let t0 = Instant::now();
    loop {
        std::thread::sleep(Duration::from_millis(20));
        let log = std::fs::read_to_string(a.join("log.jsonl")).unwrap_or_default();
        if log.lines().filter(|l| l.contains("\"n\":32")).count() >= 2 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no checkpoint came"
        );
        if let Some(st) = child.try_wait().unwrap() {
            panic!("finished before it could be killed ({st}); make the problem bigger");
        }
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(
        !a.join("volume.h5").exists(),
        "the run finished before the kill"
    );
    let o = run(&["resume", a.to_str().unwrap(), "-q"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let sb: Vec<String> = args(&b);
    let o = run(&sb.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (da, db) = (density(&a.join("volume.h5")), density(&b.join("volume.h5")));
    assert_eq!(da.len(), 32 * 32 * 32);
    assert!(same_bits(&da, &db), "resumed volume differs");
    let la = std::fs::read_to_string(a.join("log.jsonl"))
        .unwrap()
        .lines()
        .count();
    let lb = std::fs::read_to_string(b.join("log.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(la, lb, "log lines");
}

#[test]
fn resume_refuses_a_changed_input_and_unreachable_targets_are_explained() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("frame.fits");
    std::fs::copy(EXAMPLE, &input).unwrap();
    let out = dir.path().join("run");
    // Star masks off: a 16² fit of the photograph with prepare's masks grades poor,
    // and this test is about resuming, not the fit.
    let o = run(&[
        "reconstruct",
        input.to_str().unwrap(),
        "--mask-stars",
        "off",
        "--star-radec",
        STAR,
        "--star-luminosity",
        "1e4",
        "--resolution",
        "16",
        "--preset",
        "fast",
        "--backend",
        "cpu",
        "--out",
        out.to_str().unwrap(),
        "-q",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Change one pixel of the input.
    let mut bytes = std::fs::read(&input).unwrap();
    bytes[2880 * 2 + 100] ^= 0x40;
    std::fs::write(&input, bytes).unwrap();
    let o = run(&["resume", out.to_str().unwrap()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("input changed"), "{e}");
    // A photograph in 0..255 with a star far too faint: say so, with the luminosity.
    let o = run(&[
        "reconstruct",
        EXAMPLE,
        "--star-radec",
        STAR,
        "--star-luminosity",
        "1",
        "--resolution",
        "16",
        "--out",
        dir.path().join("x").to_str().unwrap(),
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("too faint") && e.contains("--star-luminosity"),
        "{e}"
    );
    assert!(!dir.path().join("x").exists());
}

#[test]
fn masked_pixels_are_filled_from_their_neighbours_with_a_weak_weight() {
    use nebula3d::fit::fill_masked;
    let n = 5;
    let mut target: Vec<f64> = (0..n * n).map(|i| (i % n) as f64 + 1.0).collect();
    let mut weight = vec![4.0; n * n];
    // A 3x3 hole in the middle: filled ring by ring, the centre last.
    for y in 1..4 {
        for x in 1..4 {
            weight[y * n + x] = 0.0;
            target[y * n + x] = 1e9;
        }
    }
    fill_masked(&mut target, &mut weight, n, 0.05);
    for y in 1..4 {
        for x in 1..4 {
            let i = y * n + x;
            assert!((weight[i] - 0.2).abs() < 1e-12, "weight {}", weight[i]);
            assert!(target[i] >= 1.0 && target[i] <= 5.0, "filled {}", target[i]);
        }
    }
    // Symmetric about x = 2, so the centre is the frame's value there.
    assert!(
        (target[2 * n + 2] - 3.0).abs() < 1e-9,
        "{}",
        target[2 * n + 2]
    );
    assert_eq!(weight[0], 4.0);
}
