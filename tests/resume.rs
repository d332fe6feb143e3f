//! Resume that always finishes: after SIGTERM or SIGUSR1 (checkpoint at the next sweep
//! boundary, exit 75), after --max-time (a fresh budget), from another folder; and the
//! refusals that keep a folder's run safe (unfinished checkpoint, lock).

mod common;

use common::{command as cmd, density, same_bits as same};
use std::path::Path;
use std::process::Output;
use std::time::{Duration, Instant};

const EXAMPLE: &str = "examples/data/ngc7023.fits";

fn run_in(dir: &Path, args: &[String]) -> Output {
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    cmd(&a).current_dir(dir).output().unwrap()
}

/// The fit of the kill -9 test in tests/reconstruct.rs; `input` as given (relative to
/// the folder the run starts in, which is what the checkpoint must survive).
fn fit_args(input: &str, out: &Path, extra: &[&str]) -> Vec<String> {
    // Star masks off: prepare then takes 0.6 s instead of 17 (CPU) on this
    // photograph, and every resume prepares again; these tests are about resuming.
    let mut v: Vec<String> = [
        "reconstruct",
        input,
        "--mask-stars",
        "off",
        "--star-radec",
        "315.40383,68.16328",
        "--star-luminosity",
        "1e4",
        "--resolution",
        "32",
        "--preset",
        "accurate",
        "--checkpoint-every",
        "0",
        "--backend",
        "cpu",
        "-q",
        "--out",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    v.push(out.display().to_string());
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

/// Runs the whole fit once, uninterrupted: the reference volume.
fn reference(root: &Path) -> Vec<f32> {
    reference_with(root, "accurate")
}

/// The uninterrupted run with `preset`.
fn reference_with(root: &Path, preset: &str) -> Vec<f32> {
    let out = root.join(format!("reference-{preset}"));
    let args: Vec<String> = fit_args(EXAMPLE, &out, &[])
        .into_iter()
        .map(|a| if a == "accurate" { preset.into() } else { a })
        .collect();
    let o = run_in(Path::new("."), &args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    density(&out.join("volume.h5"))
}

/// Starts the fit in `cwd`, waits until its 16³ level has begun (the 32³ level is
/// still to come, however fast the machine), sends `sig`.
fn interrupted_run(cwd: &Path, input: &str, out: &Path, sig: i32) -> Output {
    let a = fit_args(input, out, &[]);
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    let child = cmd(&a)
        .current_dir(cwd)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    loop {
        std::thread::sleep(Duration::from_millis(10));
        let log = std::fs::read_to_string(out.join("log.jsonl")).unwrap_or_default();
        if log.lines().any(|l| l.contains("\"n\":16")) {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no sweep at 16³ came"
        );
    }
    unsafe { libc_kill(child.id() as i32, sig) };
    child.wait_with_output().unwrap()
}

unsafe extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}
const SIGTERM: i32 = 15;
const SIGUSR1: i32 = 10;

#[test]
fn signals_and_max_time_leave_checkpoints_that_resume_to_the_uninterrupted_volume() {
    let root = tempfile::tempdir().unwrap();
    let want = reference(root.path());
    // The input as a relative path from a folder of its own; resumes run elsewhere.
    let start = root.path().join("start");
    std::fs::create_dir_all(start.join("frames")).unwrap();
    std::fs::copy(EXAMPLE, start.join("frames/f.fits")).unwrap();
    let elsewhere = root.path().join("elsewhere");
    std::fs::create_dir_all(&elsewhere).unwrap();
    for (sig, name) in [(SIGTERM, "term"), (SIGUSR1, "usr1")] {
        let out = root.path().join(name);
        let o = interrupted_run(&start, "frames/f.fits", &out, sig);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(75), "{name}: {err}");
        assert!(err.contains("checkpoint written"), "{err}");
        assert!(
            !out.join("volume.h5").exists(),
            "{name}: finished before the signal"
        );
        let r = run_in(
            &elsewhere,
            &["resume".into(), out.display().to_string(), "-q".into()],
        );
        assert!(
            r.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&r.stderr)
        );
        assert!(
            same(&density(&out.join("volume.h5")), &want),
            "{name}: resumed volume differs"
        );
    }
    // --max-time: each resume gets a fresh budget, so a chain of short resumes ends.
    let out = root.path().join("maxtime");
    // The fast preset: a handful of sweeps in all, so the chain of one-second resumes
    // is short even on a loaded machine (every resume completes at least one sweep).
    let args: Vec<String> = fit_args("frames/f.fits", &out, &["--max-time", "0.5"])
        .into_iter()
        .map(|a| if a == "accurate" { "fast".into() } else { a })
        .collect();
    let o = run_in(&start, &args);
    assert!(
        stopped_or_done(&o),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let resumes = resume_chain(&elsewhere, &out, "1", 60, false, |_| {});
    assert!(
        resumes >= 1,
        "the budget was too large to test anything ({resumes} resumes)"
    );
    assert!(
        same(
            &density(&out.join("volume.h5")),
            &reference_with(root.path(), "fast")
        ),
        "volume after --max-time resumes differs"
    );
}

/// A --max-time run ends done (0) or stopped and resumable (75), never otherwise.
/// Runs `resume OUT --max-time BUDGET` from `cwd` until the checkpoint is finished
/// (at most `limit` times), showing `look` every unfinished checkpoint; returns the
/// number of resumes. With `graded`, a run that ends graded poor (3, its outputs
/// written) counts as done too.
fn resume_chain(
    cwd: &Path,
    out: &Path,
    budget: &str,
    limit: usize,
    graded: bool,
    mut look: impl FnMut(&nebula3d::fit::Checkpoint),
) -> usize {
    let mut resumes = 0;
    loop {
        let c = nebula3d::fit::Checkpoint::read(&out.join("checkpoint.h5")).unwrap();
        if c.finished {
            return resumes;
        }
        look(&c);
        resumes += 1;
        assert!(resumes < limit, "resume --max-time makes no progress");
        let r = run_in(
            cwd,
            &[
                "resume".into(),
                out.display().to_string(),
                "--max-time".into(),
                budget.into(),
                "-q".into(),
            ],
        );
        assert!(
            stopped_or_done(&r) || (graded && r.status.code() == Some(3)),
            "{}",
            String::from_utf8_lossy(&r.stderr)
        );
    }
}

fn stopped_or_done(o: &Output) -> bool {
    matches!(o.status.code(), Some(0 | 75))
}

#[test]
fn resume_finds_a_moved_input_only_by_its_checksum_and_new_runs_do_not_overwrite() {
    let root = tempfile::tempdir().unwrap();
    let frame = root.path().join("f.fits");
    std::fs::copy(EXAMPLE, &frame).unwrap();
    let out = root.path().join("run");
    let f = frame.display().to_string();
    let o = run_in(Path::new("."), &fit_args(&f, &out, &["--max-time", "0.3"]));
    assert_eq!(
        o.status.code(),
        Some(75),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // A new run into the unfinished folder is refused, with the way out.
    let o = run_in(Path::new("."), &fit_args(&f, &out, &[]));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("unfinished run")
            && err.contains("nebula3d resume")
            && err.contains("--force"),
        "{err}"
    );
    // The input moves: resume says so, takes --input with the same bytes, refuses others.
    let moved = root.path().join("moved.fits");
    std::fs::rename(&frame, &moved).unwrap();
    let d = out.display().to_string();
    let o = run_in(Path::new("."), &["resume".into(), d.clone()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--input"), "{err}");
    let other = root.path().join("other.fits");
    let mut bytes = std::fs::read(&moved).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&other, bytes).unwrap();
    let o = run_in(
        Path::new("."),
        &[
            "resume".into(),
            d.clone(),
            "--input".into(),
            other.display().to_string(),
        ],
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("input changed"),
        "{err}"
    );
    let o = run_in(
        Path::new("."),
        &[
            "resume".into(),
            d.clone(),
            "--input".into(),
            moved.display().to_string(),
            "--backend".into(),
            "cpu".into(),
            "-q".into(),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.join("volume.h5").exists());
    // --force starts afresh over a finished or unfinished run alike.
    let o = run_in(
        Path::new("."),
        &fit_args(
            &moved.display().to_string(),
            &out,
            &["--max-time", "0.3", "--force"],
        ),
    );
    assert!(
        stopped_or_done(&o),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn a_second_run_into_a_folder_in_use_is_refused() {
    let root = tempfile::tempdir().unwrap();
    let out = root.path().join("run");
    let a = fit_args(EXAMPLE, &out, &[]);
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    let mut first = cmd(&a).spawn().unwrap();
    let t0 = Instant::now();
    while !out.join("log.jsonl").exists() {
        std::thread::sleep(Duration::from_millis(10));
        assert!(t0.elapsed() < Duration::from_secs(60));
    }
    let o = run_in(Path::new("."), &fit_args(EXAMPLE, &out, &["--force"]));
    let _ = first.kill();
    first.wait().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "the second run was let in");
    assert!(
        err.contains("another nebula3d run is writing into this folder"),
        "{err}"
    );
    assert!(err.contains(&format!("pid {}", first.id())), "{err}");
}

/// The gradient fit through a chain of `--max-time` resumes: its checkpoints hold the
/// optical depths and the L-BFGS memory mid-level, and the resumed volume is the
/// uninterrupted one, bit for bit.
#[test]
fn gradient_fit_resumes_bit_for_bit() {
    let root = tempfile::tempdir().unwrap();
    let with = |out: &Path, extra: &[&str]| -> Vec<String> {
        let mut e = vec!["--optimizer", "gradient"];
        e.extend_from_slice(extra);
        fit_args(EXAMPLE, out, &e)
            .into_iter()
            .map(|a| if a == "accurate" { "fast".into() } else { a })
            .collect()
    };
    let reference = root.path().join("reference");
    let o = run_in(Path::new("."), &with(&reference, &[]));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want = density(&reference.join("volume.h5"));
    let out = root.path().join("chain");
    let o = run_in(Path::new("."), &with(&out, &["--max-time", "0.3"]));
    assert!(
        stopped_or_done(&o),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let mut mid_level = 0;
    let resumes = resume_chain(Path::new("."), &out, "0.3", 80, false, |c| {
        if let Some(g) = &c.gradient {
            mid_level += 1;
            let n = c.settings.levels[c.level];
            assert_eq!(g.x.len(), n * n * n);
        }
    });
    assert!(
        mid_level >= 1,
        "no checkpoint stopped a gradient level mid-way ({resumes} resumes)"
    );
    assert!(
        same(&density(&out.join("volume.h5")), &want),
        "gradient fit after {resumes} --max-time resumes differs from the uninterrupted one"
    );
}

/// The random-field fit through a chain of `--max-time` resumes: its checkpoints hold
/// (ξ, envelope) and the L-BFGS memory mid-level and a finished level's ξ for the
/// next, and the resumed volume is the uninterrupted one, bit for bit; with
/// `--optimizer newton` too (no memory: a sweep is a function of θ alone).
#[test]
fn field_fit_resumes_bit_for_bit() {
    field_chain(&[]);
}

#[test]
fn newton_field_fit_resumes_bit_for_bit() {
    field_chain(&["--optimizer", "newton"]);
}

fn field_chain(solver: &[&str]) {
    let root = tempfile::tempdir().unwrap();
    let with = |out: &Path, extra: &[&str]| -> Vec<String> {
        let mut e = vec!["--prior", "field"];
        e.extend_from_slice(solver);
        e.extend_from_slice(extra);
        fit_args(EXAMPLE, out, &e)
            .into_iter()
            .map(|a| if a == "accurate" { "fast".into() } else { a })
            .collect()
    };
    let reference = root.path().join("reference");
    // The photograph with its stars unmasked grades poor under this prior (exit 3,
    // outputs written): the test is about resuming, not the grade.
    let graded = |o: &Output| matches!(o.status.code(), Some(0 | 3 | 75));
    let o = run_in(Path::new("."), &with(&reference, &[]));
    assert!(graded(&o), "{}", String::from_utf8_lossy(&o.stderr));
    let want = density(&reference.join("volume.h5"));
    let out = root.path().join("chain");
    let o = run_in(Path::new("."), &with(&out, &["--max-time", "0.3"]));
    assert!(graded(&o), "{}", String::from_utf8_lossy(&o.stderr));
    let mut mid_level = 0;
    let resumes = resume_chain(Path::new("."), &out, "0.3", 80, true, |c| {
        let n = c.settings.levels[c.level];
        if let Some(g) = &c.gradient {
            assert!(nebula3d::fit::field::is_state_of(g.x.len(), n));
            if c.level_done {
                assert!(g.memory.s.is_empty());
            } else {
                mid_level += 1;
            }
        }
    });
    assert!(
        mid_level >= 1,
        "no checkpoint stopped a field level mid-way ({resumes} resumes)"
    );
    assert!(
        same(&density(&out.join("volume.h5")), &want),
        "field fit after {resumes} --max-time resumes differs from the uninterrupted one"
    );
}

/// A run stopped by SIGTERM during the uncertainty ensemble keeps the members it had
/// finished (`OUT/ensemble/`); `resume` reads them back instead of redoing them, and
/// its intervals are the uninterrupted run's, bit for bit; the folder is gone after.
#[test]
fn an_ensemble_stopped_after_a_member_resumes_from_it_to_the_uninterrupted_intervals() {
    let root = tempfile::tempdir().unwrap();
    let args = |out: &Path| -> Vec<String> {
        fit_args(EXAMPLE, out, &["--prior", "field", "--uncertainty", "full"])
            .into_iter()
            .map(|a| match a.as_str() {
                "accurate" => "fast".into(),
                "32" => "16".into(),
                _ => a,
            })
            .collect()
    };
    // Exit 3 (graded poor: the photograph's stars are not masked) writes every output.
    let graded = |o: &Output| matches!(o.status.code(), Some(0 | 3));
    let reference = root.path().join("reference");
    let o = run_in(Path::new("."), &args(&reference));
    assert!(graded(&o), "{}", String::from_utf8_lossy(&o.stderr));
    let out = root.path().join("stopped");
    let a = args(&out);
    let a: Vec<&str> = a.iter().map(String::as_str).collect();
    let child = cmd(&a)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let first = out.join("ensemble").join("member-001.bin");
    let t0 = Instant::now();
    while !first.exists() {
        std::thread::sleep(Duration::from_millis(5));
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "no member finished"
        );
    }
    unsafe { libc_kill(child.id() as i32, SIGTERM) };
    let o = child.wait_with_output().unwrap();
    assert_eq!(
        o.status.code(),
        Some(75),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(first.exists(), "the finished member was not kept");
    let r = run_in(
        Path::new("."),
        &["resume".into(), out.display().to_string(), "-q".into()],
    );
    assert!(graded(&r), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(
        !out.join("ensemble").exists(),
        "the members' folder was left behind"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let resumed = report["uncertainty"]["members_resumed"].as_u64().unwrap();
    assert!(resumed >= 1, "resume redid every member");
    let read = |dir: &Path, name: &str| -> Vec<f32> {
        let f = hdf5_metno::File::open(dir.join("volume.h5")).unwrap();
        f.dataset(name).unwrap().read_raw::<f32>().unwrap()
    };
    for name in [
        "density",
        "density_lo",
        "density_hi",
        "density_median",
        "density_lo95",
        "density_hi95",
        "density_std",
    ] {
        assert!(
            same(&read(&out, name), &read(&reference, name)),
            "{name} after resuming with {resumed} kept members differs from the uninterrupted run's"
        );
    }
}
