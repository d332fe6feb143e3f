//! The README's exit contract (0 done, 1 failed, 2 refused input, 3 poor, 75 stopped
//! and resumable) as a table: each case of issue 27 is a cause, the status it must
//! give, and whether the run's outputs are kept, run through the binary with a time
//! limit (an input that blocks is a failure here, not a hang of the suite). Every
//! refusal is one line naming the file or the option, and nothing is written outside
//! the case's folder (its parent is compared before and after).

mod common;

use common::{card, tan_wcs, write_fits_f32};
use nebula3d::model::synth::Rng;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// A 64 × 64 frame: a sky of 100 with noise, a smooth nebula and a star in the middle.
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

/// Writes the frame with a TAN WCS (centred on the star, 1 arcsec per pixel) and
/// `extra` cards.
fn write_frame(path: &Path, extra: &[String]) {
    let mut cards = tan_wcs(32.5, 32.5);
    cards.extend_from_slice(extra);
    write_fits_f32(path, 64, 64, &frame(1), &cards);
}

/// The binary under test; `NEBULA3D_CONTRACT_BIN` runs the table against another
/// build (an older main, to see which cases it breaks).
fn command(args: &[&str]) -> std::process::Command {
    let exe = std::env::var_os("NEBULA3D_CONTRACT_BIN")
        .unwrap_or_else(|| env!("CARGO_BIN_EXE_nebula3d").into());
    let mut c = std::process::Command::new(exe);
    c.args(args);
    c
}

fn mkfifo(path: &Path) {
    let c = std::ffi::CString::new(path.to_str().unwrap()).unwrap();
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0, "mkfifo");
}

/// Every file under `dir` with its size and modification time (a snapshot).
fn snapshot(dir: &Path) -> Vec<(PathBuf, u64, std::time::SystemTime)> {
    let mut out = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.flatten() {
            let p = e.path();
            let Ok(m) = std::fs::symlink_metadata(&p) else {
                continue;
            };
            if m.is_dir() {
                stack.push(p.clone());
            }
            out.push((p, m.len(), m.modified().unwrap_or(std::time::UNIX_EPOCH)));
        }
    }
    out.sort();
    out
}

/// Runs the binary with a limit; None when it had to be killed (it hung).
fn run_limited(args: &[String], cwd: &Path, limit: Duration) -> Option<std::process::Output> {
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut child = command(&args)
        .current_dir(cwd)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            return Some(child.wait_with_output().unwrap());
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            return None;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// One row of the table.
struct Case {
    /// The cause, as the issue names it.
    cause: &'static str,
    args: Vec<String>,
    code: i32,
    /// Text the message must hold (the file or the option).
    needle: &'static str,
    /// Text it must not hold (raw parser text, a 300-digit number, a wrong cause).
    not: &'static [&'static str],
    /// The run's folder holds a volume.h5 afterwards (outputs kept).
    kept: bool,
}

fn s(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

/// Issue 27's cases in `root/case/`: the files each needs, and its row.
fn cases(root: &Path) -> Vec<(PathBuf, Case)> {
    let mut rows = vec![];
    let mut n = 0;
    let mut case = |f: &dyn Fn(&Path) -> Case| {
        n += 1;
        let dir = root.join(format!("case{n:02}"));
        std::fs::create_dir_all(&dir).unwrap();
        let c = f(&dir);
        rows.push((dir, c));
    };
    // A fit's usual flags: the frame's star, 16³, one level, the CPU.
    let fit = |dir: &Path, extra: &[&str]| -> Vec<String> {
        let input = dir.join("f.fits");
        if !input.exists() {
            write_frame(&input, &[]);
        }
        let mut a = s(&["reconstruct", input.to_str().unwrap()]);
        a.extend(s(&[
            "--out",
            dir.join("out").to_str().unwrap(),
            "--resolution",
            "16",
            "--levels",
            "1",
            "--preset",
            "fast",
        ]));
        a.extend(s(extra));
        a
    };
    let refused = |cause, args, needle, not: &'static [&'static str]| Case {
        cause,
        args,
        code: 2,
        needle,
        not,
        kept: false,
    };

    // The random-field prior's refusals (issue 25): 2, nothing written.
    case(&|d| {
        refused(
            "--prior field with Powell",
            fit(d, &["--prior", "field", "--optimizer", "powell"]),
            "--optimizer gradient",
            &[],
        )
    });
    case(&|d| {
        refused(
            "--optimizer newton without --prior field",
            fit(d, &["--optimizer", "newton"]),
            "add --prior field",
            &[],
        )
    });
    case(&|d| {
        refused(
            "--prior field with a prior weight",
            fit(d, &["--prior", "field", "--prior-weight", "2"]),
            "--prior-weight",
            &[],
        )
    });
    // The band fit has no ensemble (issue 28: every fit gives intervals or refuses).
    case(&|d| {
        refused(
            "--uncertainty with --bands",
            fit(
                d,
                &[
                    "--bands",
                    "auto",
                    "--teff",
                    "10000",
                    "--uncertainty",
                    "fast",
                ],
            ),
            "--uncertainty",
            &[],
        )
    });
    // Star positions that cannot be used: 2, nothing written.
    case(&|d| {
        refused(
            "a second star off the frame",
            fit(
                d,
                &[
                    "--star-pixel",
                    "32.5,32.5",
                    "--star-pixel",
                    "200,200",
                    "--star-luminosity",
                    "1e4",
                    "--star-luminosity",
                    "fit",
                ],
            ),
            "200,200",
            &[],
        )
    });
    case(&|d| {
        refused(
            "a first star off the frame",
            fit(d, &["--star-pixel", "100,10", "--star-luminosity", "1e4"]),
            "outside the 64x64 frame",
            &[],
        )
    });
    case(&|d| {
        refused(
            "a star at (0, 0)",
            fit(d, &["--star-pixel", "0,0", "--star-luminosity", "1e4"]),
            "--star-pixel 0,0",
            &[],
        )
    });
    case(&|d| {
        refused(
            "a star at (-5, 10)",
            fit(d, &["--star-pixel=-5,10", "--star-luminosity", "1e4"]),
            "-5,10",
            &[],
        )
    });
    case(&|d| {
        refused(
            "a star at (1e308, 1): no 300-digit number",
            fit(d, &["--star-pixel", "1e308,1", "--star-luminosity", "1e4"]),
            "1.0000e308",
            &["0000000000"],
        )
    });
    case(&|d| {
        refused(
            "an RA/Dec off the frame",
            fit(
                d,
                &["--star-radec", "83.9,-5.4", "--star-luminosity", "1e4"],
            ),
            "--star-radec",
            &[],
        )
    });
    case(&|d| {
        refused(
            "an RA/Dec behind the projection",
            fit(
                d,
                &["--star-radec", "263.8,5.4", "--star-luminosity", "1e4"],
            ),
            "far side",
            &[],
        )
    });
    case(&|d| {
        let input = d.join("nowcs.fits");
        write_fits_f32(&input, 64, 64, &frame(2), &[]);
        let mut a = fit(
            d,
            &["--star-radec", "83.8,-5.4", "--star-luminosity", "1e4"],
        );
        a[1] = input.to_str().unwrap().into();
        refused(
            "--star-radec on a frame without WCS",
            a,
            "needs a celestial WCS",
            &[],
        )
    });
    case(&|d| {
        refused(
            "--target on another field",
            fit(d, &["--target", "NGC 7023", "--star-luminosity", "1e4"]),
            "Dec 68.16328",
            &[],
        )
    });
    case(&|d| {
        let input = d.join("f.fits");
        write_frame(&input, &[]);
        let p = d.join("p.toml");
        std::fs::write(
            &p,
            "input = \"f.fits\"\nout = \"out\"\n[prepare]\nstar_pixel = \"200,200\"\nresolution = 16\n[reconstruct]\nstar_luminosity = 1e4\nlevels = 1\n",
        )
        .unwrap();
        refused(
            "a pipeline's star off the frame",
            s(&["run", p.to_str().unwrap()]),
            "outside the 64x64 frame",
            &[],
        )
    });
    case(&|d| {
        let files: Vec<String> = ["B", "V", "R"]
            .iter()
            .map(|b| {
                let p = d.join(format!("{b}.fits"));
                write_frame(&p, &[card("FILTER", &format!("'{b}'"))]);
                p.to_str().unwrap().to_string()
            })
            .collect();
        let mut a = s(&["reconstruct"]);
        a.extend(files);
        a.extend(s(&[
            "--bands",
            "auto",
            "--teff",
            "10000",
            "--star-pixel",
            "200,200",
            "--resolution",
            "16",
            "--out",
            d.join("out").to_str().unwrap(),
        ]));
        refused("a star off the frame, several bands", a, "200,200", &[])
    });
    // Too faint to light the image: a refusal of the input, one band or several.
    case(&|d| {
        refused(
            "too faint, one band",
            fit(
                d,
                &["--star-pixel", "32.5,32.5", "--star-luminosity", "1e-20"],
            ),
            "too faint to light this image",
            &[],
        )
    });
    case(&|d| {
        let files: Vec<String> = ["B", "V", "R"]
            .iter()
            .map(|b| {
                let p = d.join(format!("{b}.fits"));
                write_frame(&p, &[card("FILTER", &format!("'{b}'"))]);
                p.to_str().unwrap().to_string()
            })
            .collect();
        let mut a = s(&["reconstruct"]);
        a.extend(files);
        a.extend(s(&[
            "--bands",
            "auto",
            "--teff",
            "10000",
            "--star-pixel",
            "32.5,32.5",
            "--star-luminosity",
            "1e-20",
            "--resolution",
            "16",
            "--levels",
            "1",
            "--out",
            d.join("out").to_str().unwrap(),
        ]));
        refused(
            "too faint, several bands",
            a,
            "too faint to light this image",
            &[],
        )
    });
    // Options of resume as reconstruct refuses them.
    case(&|d| {
        std::fs::create_dir_all(d.join("out")).unwrap();
        refused(
            "resume --backend bogus",
            s(&[
                "resume",
                d.join("out").to_str().unwrap(),
                "--backend",
                "bogus",
            ]),
            "--backend",
            &[],
        )
    });
    case(&|d| {
        std::fs::create_dir_all(d.join("out")).unwrap();
        refused(
            "resume --device 7",
            s(&["resume", d.join("out").to_str().unwrap(), "--device", "7"]),
            "--device 7",
            &[],
        )
    });
    // Luminosity options.
    case(&|d| {
        refused(
            "--star-dmag 2=1e300",
            fit(
                d,
                &[
                    "--star-pixel",
                    "32.5,32.5",
                    "--star-pixel",
                    "40,40",
                    "--star-luminosity",
                    "1e4",
                    "--star-dmag",
                    "2=1e300",
                ],
            ),
            "--star-dmag",
            &["(inf)"],
        )
    });
    case(&|d| {
        refused(
            "--star-dmag given twice for one star",
            fit(
                d,
                &[
                    "--star-pixel",
                    "32.5,32.5",
                    "--star-pixel",
                    "40,40",
                    "--star-luminosity",
                    "1e4",
                    "--star-dmag",
                    "2=1",
                    "--star-dmag",
                    "2=3",
                ],
            ),
            "--star-dmag",
            &[],
        )
    });
    case(&|d| {
        refused(
            "--star-luminosity -inf",
            fit(d, &["--star-luminosity", "-inf"]),
            "star-luminosity",
            &["unexpected argument"],
        )
    });
    // Bands.
    case(&|d| {
        let mut a = fit(d, &["--bands", "auto", "--teff", "10000", "--plane", "2"]);
        let cube = d.join("cube.fits");
        let mut data = frame(3);
        data.extend(frame(4));
        data.extend(frame(5));
        let mut cards = vec![
            card("BITPIX", "-32"),
            card("NAXIS", "3"),
            card("NAXIS1", "64"),
            card("NAXIS2", "64"),
            card("NAXIS3", "3"),
            card("FILTER", "'B,V,R'"),
        ];
        cards.extend(tan_wcs(32.5, 32.5));
        let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_be_bytes()).collect();
        std::fs::write(&cube, common::fits_bytes(&cards, &bytes)).unwrap();
        a[1] = cube.to_str().unwrap().into();
        refused("--plane with --bands", a, "--plane", &[])
    });
    case(&|d| {
        let files: Vec<String> = ["B", "V", "R"]
            .iter()
            .map(|b| {
                let p = d.join(format!("{b}.fits"));
                write_frame(&p, &[card("FILTER", &format!("'{b}'"))]);
                p.to_str().unwrap().to_string()
            })
            .collect();
        let mut a = s(&["reconstruct"]);
        a.extend(files);
        a.extend(s(&[
            "--bands",
            "R,V,B",
            "--teff",
            "10000",
            "--resolution",
            "16",
            "--out",
            d.join("out").to_str().unwrap(),
        ]));
        refused("--bands contradicting FILTER", a, "FILTER says 'B'", &[])
    });
    for (cause, shift) in [
        ("several bands, one WCS 5 px off", "37.5"),
        ("several bands, one WCS degrees off", "-3000"),
    ] {
        case(&|d| {
            let files: Vec<String> = ["B", "V", "R"]
                .iter()
                .map(|b| {
                    let p = d.join(format!("{b}.fits"));
                    let mut cards = vec![card("FILTER", &format!("'{b}'"))];
                    let mut wcs = tan_wcs(32.5, 32.5);
                    if *b == "R" {
                        wcs = tan_wcs(shift.parse().unwrap(), 32.5);
                    }
                    cards.extend(wcs);
                    write_fits_f32(&p, 64, 64, &frame(1), &cards);
                    p.to_str().unwrap().to_string()
                })
                .collect();
            let mut a = s(&["reconstruct"]);
            a.extend(files);
            a.extend(s(&[
                "--bands",
                "auto",
                "--teff",
                "10000",
                "--resolution",
                "16",
                "--out",
                d.join("out").to_str().unwrap(),
            ]));
            refused(cause, a, "R.fits: its WCS", &[])
        });
    }
    // Pipeline files: parser text turned into sentences, keys that are not option
    // names, outputs outside the run's folder.
    let pipeline = |d: &Path, steps: &str| -> Vec<String> {
        write_frame(&d.join("f.fits"), &[]);
        let p = d.join("p.toml");
        std::fs::write(
            &p,
            format!(
                "input = \"f.fits\"\nout = \"out\"\n[prepare]\nstar_pixel = \"32.5,32.5\"\nresolution = 16\n[reconstruct]\nstar_luminosity = 1e4\nlevels = 1\npreset = \"fast\"\n{steps}"
            ),
        )
        .unwrap();
        s(&["run", p.to_str().unwrap()])
    };
    for (cause, text) in [
        ("a [render] that is not a table", "render = 3\n"),
        (
            "a star luminosity that is a word",
            "[reconstruct]\nstar_luminosity = \"bright\"\n",
        ),
        (
            "a list of star luminosities with a word",
            "[reconstruct]\nstar_luminosity = [1e4, \"bright\"]\n",
        ),
    ] {
        case(&|d| {
            write_frame(&d.join("f.fits"), &[]);
            let p = d.join("p.toml");
            std::fs::write(&p, format!("input = \"f.fits\"\nout = \"out\"\n{text}")).unwrap();
            refused(
                cause,
                s(&["run", p.to_str().unwrap()]),
                "p.toml",
                &["untagged"],
            )
        });
    }
    case(&|d| {
        refused(
            "a quoted key `\"out=/abs.png\" = true`",
            pipeline(
                d,
                &format!(
                    "[[render]]\n\"out={}\" = true\n",
                    d.join("abs.png").to_str().unwrap()
                ),
            ),
            "not an option name",
            &[],
        )
    });
    case(&|d| {
        refused(
            "a quoted key `\"out=../../x.png\" = true`",
            pipeline(
                d,
                "[[export]]\nformat = \"fits\"\n\"out=../../x.fits\" = true\n",
            ),
            "not an option name",
            &[],
        )
    });
    case(&|d| {
        std::fs::create_dir_all(d.join("out")).unwrap();
        std::fs::create_dir_all(d.join("elsewhere")).unwrap();
        std::os::unix::fs::symlink(d.join("elsewhere"), d.join("out/link")).unwrap();
        refused(
            "[[render]] out through a link out of the run's folder",
            pipeline(d, "[[render]]\nout = \"link/x.png\"\n"),
            "symbolic link",
            &[],
        )
    });
    case(&|d| {
        std::fs::create_dir_all(d.join("out")).unwrap();
        std::fs::create_dir_all(d.join("elsewhere")).unwrap();
        std::os::unix::fs::symlink(d.join("elsewhere"), d.join("out/deck")).unwrap();
        refused(
            "[[export]] radmc3d whose out is a link",
            pipeline(d, "[[export]]\nformat = \"radmc3d\"\nout = \"deck\"\n"),
            "symbolic link",
            &[],
        )
    });
    case(&|d| Case {
        cause: "a [[render]] out in a subfolder that does not exist yet",
        args: pipeline(d, "[[render]]\nout = \"views/front.png\"\n"),
        code: 0,
        needle: "",
        not: &[],
        kept: true,
    });
    // Special files: refused in one line naming them, without blocking.
    case(&|d| {
        let fifo = d.join("fifo.fits");
        mkfifo(&fifo);
        let mut a = fit(d, &["--star-pixel", "32.5,32.5"]);
        a[1] = fifo.to_str().unwrap().into();
        refused("reconstruct FIFO.fits", a, "fifo.fits", &[])
    });
    case(&|d| {
        let fifo = d.join("p.toml");
        mkfifo(&fifo);
        refused(
            "run FIFO.toml",
            s(&["run", fifo.to_str().unwrap()]),
            "p.toml: is a FIFO",
            &[],
        )
    });
    case(&|d| {
        std::fs::create_dir_all(d.join("out")).unwrap();
        mkfifo(&d.join("out/checkpoint.h5"));
        refused(
            "a FIFO named checkpoint.h5",
            s(&["resume", d.join("out").to_str().unwrap()]),
            "checkpoint.h5: is a FIFO",
            &["damaged"],
        )
    });
    case(&|d| {
        std::fs::create_dir_all(d.join("out")).unwrap();
        mkfifo(&d.join("out/.nebula3d.lock"));
        refused(
            "a lock file that is a FIFO",
            fit(
                d,
                &["--star-pixel", "32.5,32.5", "--star-luminosity", "1e4"],
            ),
            ".nebula3d.lock",
            &["os error 22"],
        )
    });
    case(&|d| {
        std::fs::create_dir_all(d.join("out")).unwrap();
        std::fs::write(d.join("precious.txt"), "keep me").unwrap();
        std::os::unix::fs::symlink(d.join("precious.txt"), d.join("out/.nebula3d.lock")).unwrap();
        refused(
            "a lock file that is a symbolic link",
            fit(
                d,
                &["--star-pixel", "32.5,32.5", "--star-luminosity", "1e4"],
            ),
            "symbolic link",
            &[],
        )
    });
    // A damaged checkpoint is not blamed on an older nebula3d.
    case(&|d| {
        std::fs::create_dir_all(d.join("out")).unwrap();
        let f = hdf5_metno::File::create(d.join("out/checkpoint.h5")).unwrap();
        f.new_dataset::<f32>()
            .shape([4])
            .create("density")
            .unwrap()
            .write_raw(&[1.0f32; 4])
            .unwrap();
        drop(f);
        Case {
            cause: "a checkpoint without its attributes",
            args: s(&["resume", d.join("out").to_str().unwrap()]),
            code: 1,
            needle: "checkpoint.h5",
            not: &["older nebula3d"],
            kept: false,
        }
    });
    rows
}

#[test]
fn every_cause_gives_its_status_and_keeps_or_leaves_its_outputs() {
    let top = tempfile::tempdir().unwrap();
    let root = top.path().join("cases");
    std::fs::create_dir_all(&root).unwrap();
    let table = cases(&root);
    let mut failures = vec![];
    for (dir, c) in &table {
        let before = snapshot(top.path());
        let limit = std::env::var("NEBULA3D_CONTRACT_LIMIT")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(120);
        let Some(o) = run_limited(&c.args, dir, Duration::from_secs(limit)) else {
            failures.push(format!("{}: hung (killed after {limit} s)", c.cause));
            eprintln!("{:<60} hung  FAIL", c.cause);
            continue;
        };
        let e = String::from_utf8_lossy(&o.stderr).to_string();
        let got = o.status.code().unwrap_or(-1);
        let kept = dir.join("out/volume.h5").exists();
        let lines: Vec<&str> = e.lines().filter(|l| l.contains("error:")).collect();
        let mut why = vec![];
        if got != c.code {
            why.push(format!("exit {got}, not {}", c.code));
        }
        if kept != c.kept {
            why.push(format!("outputs kept: {kept}, not {}", c.kept));
        }
        if c.code != 0 {
            if lines.len() != 1 {
                why.push(format!("{} error lines", lines.len()));
            }
            if !e.contains(c.needle) {
                why.push(format!("no '{}' in the message", c.needle));
            }
        }
        for n in c.not {
            if e.contains(n) {
                why.push(format!("'{n}' in the message"));
            }
        }
        if e.contains("panicked") {
            why.push("a panic".into());
        }
        // Nothing written outside the case's own folder.
        let after = snapshot(top.path());
        let outside: Vec<_> = after
            .iter()
            .filter(|f| !f.0.starts_with(dir) && !before.contains(f))
            .map(|f| f.0.display().to_string())
            .collect();
        if !outside.is_empty() {
            why.push(format!("wrote outside its folder: {outside:?}"));
        }
        if !why.is_empty() {
            failures.push(format!("{}: {} ({})", c.cause, why.join("; "), e.trim()));
        }
        eprintln!(
            "{:<60} exit {got}{}",
            c.cause,
            if why.is_empty() { "" } else { "  FAIL" }
        );
    }
    // The lock that was a link left its target alone.
    for (dir, c) in &table {
        if c.cause.contains("lock file that is a symbolic link") {
            assert_eq!(
                std::fs::read_to_string(dir.join("precious.txt")).unwrap(),
                "keep me"
            );
        }
        if c.cause.contains("subfolder") {
            assert!(dir.join("out/views/front.png").is_file());
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} cases break the contract:\n{}",
        failures.len(),
        table.len(),
        failures.join("\n")
    );
}

/// A fit long enough to signal in the middle of, on the default backend (OpenCL
/// where a device exists: PoCL installs its own SIGUSR1 handler when it starts).
fn slow_fit(out: &Path, extra: &[&str]) -> Vec<String> {
    let mut a = s(&[
        "reconstruct",
        "examples/data/ngc7023.fits",
        "--target",
        "NGC 7023",
        "--resolution",
        "64",
        "--preset",
        "accurate",
        "--checkpoint-every",
        "0",
        "-q",
        "--out",
        out.to_str().unwrap(),
    ]);
    a.extend(s(extra));
    a
}

fn wait_until(seconds: u64, mut f: impl FnMut() -> bool) -> bool {
    let t0 = Instant::now();
    while t0.elapsed().as_secs() < seconds {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    false
}

/// SIGUSR1, SIGTERM and SIGINT stop the default backend's fit with 75 and a
/// checkpoint that is not finished (the signals are taken on a thread of ours, so
/// no driver can take them over).
#[test]
fn signals_stop_the_default_backend_with_75_and_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    for sig in [libc::SIGUSR1, libc::SIGTERM, libc::SIGINT] {
        let out = dir.path().join(format!("sig{sig}"));
        let args = slow_fit(&out, &[]);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let child = command(&args)
            .env_remove("SLURM_JOB_ID")
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        assert!(
            wait_until(120, || out.join("checkpoint.h5").exists()),
            "no checkpoint"
        );
        std::thread::sleep(Duration::from_millis(1000));
        unsafe { libc::kill(child.id() as i32, sig) };
        let o = child.wait_with_output().unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(75), "signal {sig}: {e}");
        assert!(e.contains("stopped by SIG"), "{e}");
        let c = nebula3d::fit::Checkpoint::read(&out.join("checkpoint.h5")).unwrap();
        assert!(!c.finished, "signal {sig}: the run went on to the end");
    }
}

/// SIGTERM during the uncertainty ensemble (after the fit's final checkpoint) stops
/// the run with 75; `resume` then finishes it, ensemble included.
#[test]
fn sigterm_stops_the_uncertainty_ensemble_with_75() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ens");
    let args = s(&[
        "reconstruct",
        "examples/data/ngc7023.fits",
        "--target",
        "NGC 7023",
        "--resolution",
        "32",
        "--preset",
        "fast",
        "--uncertainty",
        "full",
        "--backend",
        "cpu",
        "-q",
        "--out",
        out.to_str().unwrap(),
    ]);
    let argv: Vec<&str> = args.iter().map(String::as_str).collect();
    let child = command(&argv)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // The final checkpoint is written before the ensemble starts.
    let finished = wait_until(300, || {
        nebula3d::fit::Checkpoint::read(&out.join("checkpoint.h5")).is_ok_and(|c| c.finished)
    });
    assert!(finished, "no finished checkpoint");
    std::thread::sleep(Duration::from_millis(300));
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let o = child.wait_with_output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(75), "{e}");
    assert!(e.contains("uncertainty ensemble"), "{e}");
    assert!(!out.join("density_std.fits").exists());
    let o = command(&["resume", out.to_str().unwrap(), "-q"])
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(out.join("density_std.fits").exists());
}

/// `resume DIR --input FIFO` is refused by the file's type at once (it blocked for
/// ever), and the run resumes afterwards from the real input.
#[test]
fn resume_with_a_fifo_as_input_is_refused_without_blocking() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("f.fits");
    write_frame(&input, &[]);
    let out = dir.path().join("out");
    let o = command(&[
        "reconstruct",
        input.to_str().unwrap(),
        "--star-pixel",
        "32.5,32.5",
        "--star-luminosity",
        "1e4",
        "--resolution",
        "16",
        "--max-time",
        "0.001",
        "--backend",
        "cpu",
        "-q",
        "--out",
        out.to_str().unwrap(),
    ])
    .output()
    .unwrap();
    assert_eq!(
        o.status.code(),
        Some(75),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let fifo = dir.path().join("fifo.fits");
    mkfifo(&fifo);
    let args = s(&[
        "resume",
        out.to_str().unwrap(),
        "--input",
        fifo.to_str().unwrap(),
    ]);
    let o = run_limited(&args, dir.path(), Duration::from_secs(30)).expect("resume blocked");
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("fifo.fits: is a FIFO"), "{e}");
    assert_eq!(e.lines().count(), 1, "{e}");
    let o = command(&["resume", out.to_str().unwrap(), "-q"])
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
