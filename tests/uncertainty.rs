//! Per-voxel uncertainty (issue 21): `--uncertainty off` writes nothing more than a
//! plain fit; `fast` adds /density_lo, /density_hi and /density_std to volume.h5
//! (shaped like /density, lo ≤ density ≤ hi), their FITS cubes and the report's
//! panels, reproducibly. The calibration against known truth is an ignored test
//! (`cargo test --release --test uncertainty -- --ignored --nocapture`), whose table
//! is in docs/BENCHMARKS.md.

mod common;

use common::{nebula3d as run, stderr};
use hdf5_metno as hdf5;
use std::path::{Path, PathBuf};

fn frame(dir: &Path, kind: &str, n: usize, seed: u64, tau: f64) -> (PathBuf, Vec<f32>) {
    let truth = nebula3d::model::nebulae::kind(kind, n, seed, tau).unwrap();
    let path = dir.join(format!("{kind}{seed}.fits"));
    nebula3d::cli::bench::ideal_frame(&path, &truth, 1e-2, seed).unwrap();
    (path, truth.density)
}

fn fit(input: &Path, out: &Path, n: usize, mode: &str) -> std::process::Output {
    let d = nebula3d::model::dust::Dust::default();
    let c = format!("{},{}", n as f64 + 0.5, n as f64 + 0.5);
    let (ns, a, g, k) = (
        n.to_string(),
        d.albedo.to_string(),
        d.g().to_string(),
        d.kappa.to_string(),
    );
    run(&[
        "reconstruct",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--resolution",
        &ns,
        "--crop",
        &ns,
        "--mask-stars",
        "off",
        "--star-pixel",
        &c,
        "--star-luminosity",
        "1",
        "--albedo",
        &a,
        "--g",
        &g,
        "--kappa",
        &k,
        "--cube-side",
        "1",
        "--preset",
        "fast",
        "--backend",
        "cpu",
        "--uncertainty",
        mode,
        "--force",
    ])
}

const ENSEMBLE_DATASETS: [&str; 6] = [
    "density_lo",
    "density_hi",
    "density_std",
    "density_median",
    "density_lo95",
    "density_hi95",
];

fn dataset(path: &Path, name: &str) -> Option<(Vec<usize>, Vec<f32>)> {
    let f = hdf5::File::open(path).unwrap();
    let ds = f.dataset(name).ok()?;
    Some((ds.shape(), ds.read_raw::<f32>().unwrap()))
}

#[test]
fn off_adds_nothing_and_fast_adds_intervals_shaped_like_the_density() {
    let tmp = tempfile::tempdir().unwrap();
    let n = 16;
    let (input, _) = frame(tmp.path(), "clumpy", n, 7, 1.0);
    let off = tmp.path().join("off");
    let o = fit(&input, &off, n, "off");
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let vol = off.join("volume.h5");
    assert!(dataset(&vol, "density").is_some());
    for name in ENSEMBLE_DATASETS {
        assert!(dataset(&vol, name).is_none(), "{name} written with off");
        assert!(!off.join(format!("{name}.fits")).exists());
    }
    let r = nebula3d::fit::report::Numbers::read(&off.join("report.json")).unwrap();
    assert!(r.uncertainty.is_none());

    let fast = tmp.path().join("fast");
    let o = fit(&input, &fast, n, "fast");
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let vol = fast.join("volume.h5");
    let (shape, rho) = dataset(&vol, "density").unwrap();
    // The ensemble runs after the main fit and does not change it.
    assert_eq!(rho, dataset(&off.join("volume.h5"), "density").unwrap().1);
    let (s_lo, lo) = dataset(&vol, "density_lo").unwrap();
    let (s_hi, hi) = dataset(&vol, "density_hi").unwrap();
    let (s_sd, sd) = dataset(&vol, "density_std").unwrap();
    assert_eq!(s_lo, shape);
    assert_eq!(s_hi, shape);
    assert_eq!(s_sd, shape);
    for i in 0..rho.len() {
        assert!(
            lo[i] >= 0.0 && lo[i] <= rho[i] && rho[i] <= hi[i],
            "voxel {i}"
        );
        assert!(sd[i] >= 0.0 && sd[i].is_finite());
    }
    assert!(sd.iter().any(|&s| s > 0.0), "no spread at all");
    let (_, lo95) = dataset(&vol, "density_lo95").unwrap();
    let (_, hi95) = dataset(&vol, "density_hi95").unwrap();
    let (_, median) = dataset(&vol, "density_median").unwrap();
    for i in 0..rho.len() {
        assert!(
            lo95[i] <= lo[i] && hi[i] <= hi95[i],
            "voxel {i}: 95% inside 68%"
        );
        assert_eq!(
            median[i], rho[i],
            "voxel {i}: the noise route's centre is the fit"
        );
    }
    for name in ENSEMBLE_DATASETS {
        assert!(fast.join(format!("{name}.fits")).exists(), "{name}.fits");
    }
    let r = nebula3d::fit::report::Numbers::read(&fast.join("report.json")).unwrap();
    let u = r.uncertainty.expect("uncertainty in report.json");
    assert_eq!(u.members, nebula3d::fit::uncertainty::FAST_MEMBERS);
    assert!(u.extinction_area_lo <= r.extinction_area && r.extinction_area <= u.extinction_area_hi);
    let html = std::fs::read_to_string(fast.join("report.html")).unwrap();
    assert!(html.contains("68% interval"), "the report does not show it");
    assert!(
        html.contains("standard deviation of the side and top views"),
        "the report does not say what its spread panels are"
    );
    // The figure has the two uncertainty panels: a fifth column.
    let w_off = image::open(off.join("report.png")).unwrap().width();
    let w_fast = image::open(fast.join("report.png")).unwrap().width();
    assert!(w_fast > w_off, "{w_fast} vs {w_off}");

    // Reproducible: seeded by the input's checksum.
    let again = tmp.path().join("again");
    let o = fit(&input, &again, n, "fast");
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(
        dataset(&again.join("volume.h5"), "density_std").unwrap().1,
        sd
    );
}

/// Share of voxels whose truth is inside [lo, hi], over all and over the visible
/// ones (true density above 1% of its peak, true optical depth in front below 1).
fn coverage(truth: &[f32], lo: &[f32], hi: &[f32], n: usize) -> (f64, f64) {
    let h = 1.0 / n as f64;
    let peak = truth.iter().fold(0f32, |a, &b| a.max(b));
    let plane = n * n;
    let (mut all, mut vis, mut nvis) = (0usize, 0usize, 0usize);
    for c in 0..plane {
        let mut front = 0.0;
        for z in (0..n).rev() {
            let i = z * plane + c;
            let inside = truth[i] >= lo[i] && truth[i] <= hi[i];
            all += inside as usize;
            if truth[i] > 0.01 * peak && front < 1.0 {
                nvis += 1;
                vis += inside as usize;
            }
            front += truth[i] as f64 * h;
        }
    }
    (
        vis as f64 / nvis.max(1) as f64,
        all as f64 / truth.len() as f64,
    )
}

#[test]
#[ignore = "calibration: 10 seeds, prints the table of docs/BENCHMARKS.md"]
fn calibration_on_ten_seeds() {
    let tmp = tempfile::tempdir().unwrap();
    let n = 32;
    let kinds = ["clumpy", "turbulent", "core", "shell", "cavity"];
    println!("| seed | kind | visible voxels in 68% | all voxels in 68% |");
    let (mut sv, mut sa) = (0.0, 0.0);
    for seed in 1..=10u64 {
        let kind = kinds[(seed as usize - 1) % kinds.len()];
        let (input, truth) = frame(tmp.path(), kind, n, seed, 1.0);
        let out = tmp.path().join(format!("o{seed}"));
        let o = fit(&input, &out, n, "fast");
        assert!(
            matches!(o.status.code(), Some(0) | Some(3)),
            "{}",
            stderr(&o)
        );
        let vol = out.join("volume.h5");
        let lo = dataset(&vol, "density_lo").unwrap().1;
        let hi = dataset(&vol, "density_hi").unwrap().1;
        let (v, a) = coverage(&truth, &lo, &hi, n);
        sv += v;
        sa += a;
        println!(
            "| {seed} | {kind} | {:.1}% | {:.1}% |",
            100.0 * v,
            100.0 * a
        );
    }
    println!("| mean | | {:.1}% | {:.1}% |", 10.0 * sv, 10.0 * sa);
}

/// The honest test at a small size (issue 28): nebulae drawn from the random-field
/// prior itself, fitted with `--prior field --uncertainty fast`; if the posterior
/// samples are right the 68% and 95% intervals hold about that share of the true
/// voxels. The band is loose (two seeds of 4096 correlated voxels), but an ensemble
/// that does not sample the prior's freedom fails it: members refitted from the
/// unshifted best fit held the truth in under 1% of voxels.
#[test]
fn prior_draws_are_covered_under_the_field_prior() {
    use nebula3d::fit::calibration;
    let tmp = tempfile::tempdir().unwrap();
    let seeds = [1u64, 2];
    let (mut c68, mut c95) = (0.0, 0.0);
    for seed in seeds {
        let r = calibration::one(
            tmp.path(),
            16,
            seed,
            nebula3d::fit::uncertainty::Mode::Fast,
            Default::default(),
        )
        .unwrap();
        let c = r.coverage;
        assert!(c.all95 >= c.all68 && c.dense95 >= c.dense68, "{c:?}");
        c68 += c.all68 / seeds.len() as f64;
        c95 += c.all95 / seeds.len() as f64;
    }
    assert!((0.45..=0.85).contains(&c68), "68% intervals hold {c68}");
    assert!((0.75..=0.995).contains(&c95), "95% intervals hold {c95}");
}
