//! The reports in a real browser (issue 21): headless Chromium opens a run's
//! report.html and a batch's index.html; every image must load, no console message
//! or page error may appear, every link of the index must lead to a file, and a
//! screenshot of each page is saved (under target/tmp/browser/). Skipped with a
//! message where no Chromium is installed, except in CI (CI=true), where .ci/run
//! installs Debian's `chromium` and its absence fails the test.
//!
//! Each page is opened as a copy beside itself with a probe script put first in its
//! head: it records load errors (captured, so a broken <img> counts) and
//! console.error calls, and on `load` writes what it saw into the DOM, which
//! `--dump-dom` prints. The page itself has no script.

mod common;

use common::{nebula3d as run, stderr};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const N: usize = 16;

fn chromium() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("NEBULA3D_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    for dir in std::env::split_paths(&path) {
        for name in ["chromium", "chromium-browser", "google-chrome"] {
            let p = dir.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    None
}

/// Chromium with the flags that work on a machine without a display, a GPU, a
/// network or a D-Bus; a fresh profile per call. Killed after 120 s.
fn browse(exe: &Path, profile: &Path, args: &[String]) -> (String, String) {
    let mut cmd = Command::new(exe);
    cmd.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--hide-scrollbars",
        "--enable-logging=stderr",
        "--v=0",
    ])
    .arg(format!("--user-data-dir={}", profile.display()))
    .args(args)
    .stdin(Stdio::null());
    let out_path = profile.with_extension("stdout");
    let err_path = profile.with_extension("stderr");
    cmd.stdout(std::fs::File::create(&out_path).unwrap());
    cmd.stderr(std::fs::File::create(&err_path).unwrap());
    let mut child = cmd.spawn().expect("start chromium");
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > Duration::from_secs(120) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("chromium did not finish within 120 s: {args:?}");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    (
        std::fs::read_to_string(out_path).unwrap_or_default(),
        std::fs::read_to_string(err_path).unwrap_or_default(),
    )
}

const PROBE: &str = r#"<script>window.__errors=[];
window.addEventListener('error',function(e){window.__errors.push(e.message||('failed to load '+(e.target&&(e.target.src||e.target.href))));},true);
window.addEventListener('unhandledrejection',function(e){window.__errors.push('unhandled rejection: '+e.reason);});
var __ce=console.error;console.error=function(){window.__errors.push(Array.prototype.join.call(arguments,' '));__ce.apply(console,arguments);};
window.addEventListener('load',function(){var im=document.images,ok=0,bad=[];
for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0)ok++;else bad.push(im[i].src.slice(0,80));}
var d=document.createElement('pre');d.id='nebula3d-probe';
d.textContent=JSON.stringify({images:im.length,loaded:ok,broken:bad,errors:window.__errors});document.body.appendChild(d);});</script>"#;

/// Opens `page` in Chromium; asserts every image loads and nothing is logged; saves
/// a screenshot to `shot`. Returns the number of images.
fn check_page(exe: &Path, page: &Path, work: &Path, shot: &Path) -> usize {
    let html = std::fs::read_to_string(page).unwrap();
    assert!(html.contains("<head>"), "{}", page.display());
    let probe = page.with_file_name(".probe.html");
    std::fs::write(
        &probe,
        html.replacen("<head>", &format!("<head>{PROBE}"), 1),
    )
    .unwrap();
    let url = format!("file://{}", probe.display());
    let name = page.file_stem().unwrap().to_string_lossy().to_string();
    let (dom, log) = browse(
        exe,
        &work.join(format!(
            "profile-{name}-{}",
            shot.display().to_string().len()
        )),
        &[
            "--virtual-time-budget=10000".into(),
            "--dump-dom".into(),
            url.clone(),
        ],
    );
    let start = dom.find("<pre id=\"nebula3d-probe\">").unwrap_or_else(|| {
        panic!(
            "{}: the probe did not report; chromium said:\n{log}",
            page.display()
        )
    });
    let rest = &dom[start + "<pre id=\"nebula3d-probe\">".len()..];
    let json = &rest[..rest.find("</pre>").unwrap()];
    let json = json.replace("&quot;", "\"").replace("&amp;", "&");
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    let images = v["images"].as_u64().unwrap() as usize;
    assert!(images > 0, "{}: no image", page.display());
    assert_eq!(
        v["loaded"].as_u64().unwrap() as usize,
        images,
        "{}: broken images {}",
        page.display(),
        v["broken"]
    );
    assert_eq!(v["errors"], serde_json::json!([]), "{}", page.display());
    // Console messages Chromium logged from the page (any: the page has no script).
    let console: Vec<&str> = log
        .lines()
        .filter(|l| l.contains(":CONSOLE") && l.contains(&url))
        .collect();
    assert!(
        console.is_empty(),
        "{}: console: {console:?}",
        page.display()
    );
    std::fs::remove_file(&probe).unwrap();

    // The screenshot of the page as it is (no probe).
    let _ = browse(
        exe,
        &work.join(format!("shot-{name}-{}", shot.display().to_string().len())),
        &[
            "--window-size=1400,1800".into(),
            format!("--screenshot={}", shot.display()),
            format!("file://{}", page.display()),
        ],
    );
    let img = image::open(shot)
        .unwrap_or_else(|e| panic!("{}: no screenshot: {e}", shot.display()))
        .to_rgb8();
    let inked = img
        .pixels()
        .filter(|p| p.0.iter().any(|&c| c < 200))
        .count();
    assert!(
        inked > 10_000,
        "{}: the screenshot is blank",
        shot.display()
    );
    images
}

fn targets(dir: &Path, input: &Path) -> PathBuf {
    let d = nebula3d::model::dust::Dust::default();
    let c = N as f64 + 0.5;
    let text = format!(
        "[defaults.prepare]\nresolution = {N}\ncrop = {N}\nmask_stars = \"off\"\nstar_pixel = \"{c},{c}\"\n\
         [defaults.reconstruct]\npreset = \"fast\"\nbackend = \"cpu\"\nalbedo = {}\ng = {}\nkappa = {}\ncube_side = 1.0\n\
         \n[[target]]\nname = \"right\"\ninput = \"{i}\"\n[target.reconstruct]\nstar_luminosity = 1.0\n\
         \n[[target]]\nname = \"faint\"\ninput = \"{i}\"\n[target.reconstruct]\nstar_luminosity = 0.1\n",
        d.albedo,
        d.g(),
        d.kappa,
        i = input.display()
    );
    let path = dir.join("targets.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn reports_and_the_batch_index_load_whole_in_chromium() {
    let Some(exe) = chromium() else {
        if std::env::var("CI").is_ok_and(|v| v == "true") {
            panic!("CI has no Chromium: .ci/run installs Debian's chromium package");
        }
        eprintln!(
            "skipping the browser test: no chromium on PATH (apt-get install chromium, or NEBULA3D_CHROMIUM=PATH)"
        );
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let truth = nebula3d::model::nebulae::kind("clumpy", N, 7, 1.0).unwrap();
    let input = tmp.path().join("frame.fits");
    nebula3d::cli::bench::ideal_frame(&input, &truth, 1e-2, 7).unwrap();
    let file = targets(tmp.path(), &input);
    let out = tmp.path().join("survey");
    let r = run(&[
        "batch",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--jobs",
        "2",
    ]);
    // One target is poor by design: the batch says so with exit 3.
    assert_eq!(r.status.code(), Some(3), "{}", stderr(&r));
    let shots = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("browser");
    std::fs::create_dir_all(&shots).unwrap();
    let work = tmp.path().join("chromium");
    std::fs::create_dir_all(&work).unwrap();

    let index = out.join("index.html");
    let html = std::fs::read_to_string(&index).unwrap();
    let links: Vec<&str> = html
        .split("href=\"")
        .skip(1)
        .map(|s| &s[..s.find('"').unwrap()])
        .filter(|s| !s.starts_with("data:"))
        .collect();
    assert_eq!(links, ["right/report.html", "faint/report.html"]);
    for l in &links {
        assert!(out.join(l).is_file(), "{l}");
    }
    assert_eq!(check_page(&exe, &index, &work, &shots.join("index.png")), 2);
    for name in ["right", "faint"] {
        let page = out.join(name).join("report.html");
        let images = check_page(
            &exe,
            &page,
            &work,
            &shots.join(format!("report-{name}.png")),
        );
        assert!(images >= 1, "{name}");
    }
    eprintln!("screenshots in {}", shots.display());
}
