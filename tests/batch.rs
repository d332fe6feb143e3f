//! `nebula3d batch`: the example survey on the local engine (with a target whose input
//! is missing, which must not stop the others), idempotent reruns, summary.csv and
//! `batch status`; and, where `NEBULA3D_SLURM=1` says a Slurm is running here (.ci/run
//! starts one), the same on Slurm with a task requeued mid-run, which must end with the
//! volume of the uninterrupted local run, bit for bit.

mod common;

use common::{density, nebula3d as run, same_bits};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn same_volume(a: &Path, b: &Path) -> bool {
    same_bits(&density(a), &density(b))
}

/// examples/batch.toml with absolute inputs, plus `extra` targets.
fn targets_file(dir: &Path, extra: &str) -> PathBuf {
    let examples = std::fs::canonicalize("examples").unwrap();
    let text = std::fs::read_to_string("examples/batch.toml")
        .unwrap()
        .replace(
            "input = \"data/",
            &format!("input = \"{}/data/", examples.display()),
        );
    let path = dir.join("targets.toml");
    std::fs::write(&path, text + extra).unwrap();
    path
}

fn csv(dir: &Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(dir.join("summary.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(String::from).collect())
        .collect()
}

#[test]
fn local_batch_fits_every_target_and_a_bad_one_stops_no_other() {
    let tmp = tempfile::tempdir().unwrap();
    let file = targets_file(
        tmp.path(),
        "\n[[target]]\nname = \"missing\"\ninput = \"nowhere/frame.fits\"\n",
    );
    let out = tmp.path().join("survey");
    let (f, o) = (file.to_str().unwrap(), out.to_str().unwrap());
    let r = run(&["batch", f, "--out", o, "--jobs", "2"]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(err.contains("1 of 4 targets failed: missing"), "{err}");
    let rows = csv(&out);
    let names: Vec<&str> = rows.iter().map(|r| r[0].as_str()).collect();
    assert_eq!(names, ["ngc7023", "synth-seed3", "synth-seed5", "missing"]);
    for r in &rows[..3] {
        assert_eq!(r[1], "done", "{r:?}");
        assert_eq!(r[3], "32", "{r:?}");
        assert!(r[4].parse::<usize>().unwrap() > 0, "{r:?}");
        assert!(r[6].parse::<f64>().unwrap().is_finite(), "{r:?}");
        let vf = nebula3d::io::volume::VolumeFile::read(Path::new(&r[8])).unwrap();
        assert_eq!(vf.volume.nx, 32);
    }
    assert_eq!(rows[3][1], "failed");
    assert!(rows[3][2].contains("nowhere/frame.fits"), "{:?}", rows[3]);
    // The batch's target is the pipeline's run: same options, same volume.
    let single = tmp.path().join("single");
    let r = run(&[
        "run",
        "pipelines/ngc7023.toml",
        "--out",
        single.to_str().unwrap(),
        "-q",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(same_volume(
        &single.join("volume.h5"),
        &out.join("ngc7023/volume.h5")
    ));
    // Again: the finished targets are skipped (their files untouched), the failed retried.
    let before = std::fs::metadata(out.join("ngc7023/volume.h5"))
        .unwrap()
        .modified()
        .unwrap();
    let r = run(&["batch", f, "--out", o]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(err.contains("ngc7023: done; skipped"), "{err}");
    let after = std::fs::metadata(out.join("ngc7023/volume.h5"))
        .unwrap()
        .modified()
        .unwrap();
    assert_eq!(before, after);
    let r = run(&["batch", "status", o, "--json", "-q"]);
    assert!(r.status.success());
    let v: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    let st: Vec<&str> = v["targets"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["status"].as_str().unwrap())
        .collect();
    assert_eq!(st, ["done", "done", "done", "failed"]);
}

#[test]
fn targets_files_with_mistakes_are_refused_before_anything_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("o");
    for (extra, says, code) in [
        (
            "\n[[target]]\nname = \"ngc7023\"\ninput = \"x.fits\"\n",
            "appears twice",
            2,
        ),
        (
            "\n[[target]]\nname = \"a/b\"\ninput = \"x.fits\"\n",
            "names a folder",
            2,
        ),
        (
            "\n[[target]]\nname = \"z\"\ninput = \"x.fits\"\n[target.reconstruct]\nalbedo = -3\n",
            "target 'z'",
            2, // a refused value, as on the command line
        ),
        (
            "\n[[target]]\nname = \"z\"\ninput = \"x.fits\"\nresolutoin = 3\n",
            "unknown field",
            2, // a file's mistakes are refused input too
        ),
    ] {
        let f = targets_file(tmp.path(), extra);
        let r = run(&["batch", f.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(code), "{err}");
        assert!(
            err.contains("targets.toml") && err.contains(says),
            "{says}: {err}"
        );
        assert!(!out.join("batch.json").exists());
    }
}

#[test]
fn slurm_batch_survives_a_requeue_with_the_same_volume() {
    if std::env::var("NEBULA3D_SLURM").as_deref() != Ok("1") {
        eprintln!("skipped: set NEBULA3D_SLURM=1 where a Slurm runs (.ci/run starts one)");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    // A target long enough to be caught running: every sweep checkpoints, and the
    // 64³ level still lies ahead when the 32³ one shows in the log (a 32³ level alone
    // can end before Slurm delivers the requeue's SIGTERM).
    let slow = "\n[[target]]\nname = \"slow\"\ninput = \"data/ngc7023.fits\"\n[target.prepare]\n\
        star_radec = \"315.40383,68.16328\"\nresolution = 64\n[target.reconstruct]\nstar_luminosity = 1e4\n\
        preset = \"accurate\"\ncheckpoint_every = 0\nbackend = \"cpu\"\n";
    let examples = std::fs::canonicalize("examples").unwrap();
    let file = targets_file(
        tmp.path(),
        &slow.replace("data/", &format!("{}/data/", examples.display())),
    );
    let f = file.to_str().unwrap();
    let (sl, lo) = (tmp.path().join("slurm"), tmp.path().join("local"));
    let r = run(&[
        "batch",
        f,
        "--out",
        sl.to_str().unwrap(),
        "--engine",
        "slurm",
        "--time-limit",
        "20",
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let job = std::fs::read_to_string(sl.join("slurm/job_id"))
        .unwrap()
        .trim()
        .to_string();
    // Requeue the slow target's task once it is fitting its last level.
    let t0 = Instant::now();
    loop {
        let log = std::fs::read_to_string(sl.join("slow/log.jsonl")).unwrap_or_default();
        if log.lines().any(|l| l.contains("\"n\":32")) {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "the slow target never ran"
        );
        assert!(
            !sl.join("slow/volume.h5").exists(),
            "finished before the requeue"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let r = Command::new("scontrol")
        .args(["requeue", &format!("{job}_3")])
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let t0 = Instant::now();
    while nebula3d::batch::slurm::active(&job).unwrap() {
        assert!(
            t0.elapsed() < Duration::from_secs(600),
            "job {job} never ended"
        );
        std::thread::sleep(Duration::from_secs(1));
    }
    let out = std::fs::read_to_string(sl.join(format!("slurm/{job}_3.out"))).unwrap();
    assert!(out.contains("stopped by SIGTERM"), "{out}");
    assert!(out.contains("resuming from its checkpoint"), "{out}");
    // The same file on this machine, uninterrupted.
    let r = run(&["batch", f, "--out", lo.to_str().unwrap(), "--jobs", "2"]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    for row in csv(&sl) {
        assert_eq!(row[1], "done", "{row:?}");
        let name = &row[0];
        assert!(
            same_volume(
                &sl.join(name).join("volume.h5"),
                &lo.join(name).join("volume.h5")
            ),
            "{name}: Slurm and local volumes differ"
        );
    }
    // Idempotent on Slurm too: nothing left to submit.
    let r = run(&[
        "batch",
        f,
        "--out",
        sl.to_str().unwrap(),
        "--engine",
        "slurm",
        "--wait",
    ]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(r.status.success() && err.contains("4 done"), "{err}");
}

/// Issue 19: a --max-time stop is resumable (75), and `batch status` says
/// `interrupted` for a target with a checkpoint even where no status file says so
/// (a task killed before it could write one), never `pending`.
#[test]
fn stopped_targets_are_interrupted_not_pending() {
    let tmp = tempfile::tempdir().unwrap();
    let file = targets_file(tmp.path(), "");
    let out = tmp.path().join("o");
    let o = out.to_str().unwrap();
    let r = run(&[
        "batch",
        file.to_str().unwrap(),
        "--out",
        o,
        "--max-time",
        "0.001",
        "--backend",
        "cpu",
        "--resolution",
        "16",
        "-q",
    ]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(75), "{err}");
    let rows = csv(&out);
    assert!(rows.iter().all(|r| r[1] == "interrupted"), "{rows:?}");
    let name = &rows[0][0];
    std::fs::remove_file(out.join(name).join("status.json")).unwrap();
    let r = run(&["batch", "status", o, "--json"]);
    assert!(r.status.success());
    let rows = csv(&out);
    assert_eq!(rows[0][1], "interrupted", "{rows:?}");
}
