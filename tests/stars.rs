//! Several illuminating stars in the fit (issue 22), and one-star runs pinned to the
//! numbers they gave before stars became a list.

mod common;
#[path = "common/frames.rs"]
mod frames;

use common::{assert_refused, nebula3d_ok};

use glam::DVec3;
use nebula3d::fit::gradient::Gradient;
use nebula3d::fit::objective::Nuisance;
use nebula3d::fit::optimize::{Optimizer, Order, Problem, Rules};
use nebula3d::fit::strategy::Strategy;
use nebula3d::model::dust::Dust;
use nebula3d::model::scene::{Camera, Scene, Star, ViewSpec};
use nebula3d::model::synth;
use nebula3d::render::cpu::CpuBackend;
use nebula3d::render::{Backend, Illumination};

fn pin_problem(n: usize) -> Problem {
    let truth = synth::nebula(n, n, n, 5, 1.0, 1.0).unwrap();
    let dust = Dust::default();
    let star = Star::new(DVec3::new(0.05, -0.03, 0.02), 1.0).unwrap();
    let scene = Scene::new(&truth, dust, std::slice::from_ref(&star)).unwrap();
    let cam = Camera::new(ViewSpec::Front, &truth, None, Some(1)).unwrap();
    let img = CpuBackend::new().render(&scene, &cam).unwrap();
    let sigma = 1e-3 * img.max() as f64;
    Problem {
        n,
        h: truth.voxel_size,
        dust,
        stars: vec![star],
        target: img.data.iter().map(|&v| v as f64).collect(),
        weight: vec![1.0 / (sigma * sigma); n * n],
    }
}

fn summary(s: &dyn Strategy) -> Vec<f64> {
    let d = s.density();
    let sum: f64 = d.iter().map(|&r| r as f64).sum();
    let mut v = vec![s.err(), sum];
    for k in [0usize, 333, 777, 1500, 2000] {
        v.push(d[k] as f64);
    }
    v.push(d.iter().fold(0f32, |a, &b| a.max(b)) as f64);
    v
}

/// Bits of (chi², density sum, five voxels, the densest voxel) after 3 Powell sweeps
/// and after 2 gradient sweeps on a 14³ one-star problem, recorded on main before the
/// fit took a list of stars (commit a496718).
const POWELL_PIN: [u64; 8] = [
    0x3ff56a32589e5479,
    0x403df8aa776bc000,
    0x0000000000000000,
    0x3f50624de0000000,
    0x0000000000000000,
    0x3f90873800000000,
    0x3f50624de0000000,
    0x3ff3b30da0000000,
];
const GRADIENT_PIN: [u64; 8] = [
    0x3ec8fe0e696adf64,
    0x405a372031b728db,
    0x0000000000000000,
    0x3fafb11580000000,
    0x3eef5e81c0000000,
    0x3f60fd3a00000000,
    0x3f5aa8c340000000,
    0x3ff4317960000000,
];

fn one_star_fits() -> (Vec<f64>, Vec<f64>) {
    let n = 14;
    let step = 1e-3;
    let p = pin_problem(n);
    let start = vec![step as f32; n * n * n];
    let mut opt = Optimizer::new(p.clone(), start.clone(), Order::Shells, step, 3e-3).unwrap();
    for _ in 0..3 {
        opt.sweep(None);
    }
    let a = summary(&nebula3d::fit::strategy::Powell(opt));
    let mut g = Gradient::new(
        p,
        &start,
        Illumination::Exact,
        Nuisance::default(),
        Rules::default(),
        None,
    )
    .unwrap();
    for _ in 0..2 {
        g.sweep(None, None).unwrap();
    }
    (a, summary(&g))
}

#[test]
fn one_star_fits_give_the_numbers_they_gave_before() {
    let (powell, gradient) = one_star_fits();
    for (i, (got, &want)) in powell.iter().zip(&POWELL_PIN).enumerate() {
        // Powell is deterministic: bit for bit.
        assert_eq!(
            got.to_bits(),
            want,
            "Powell value {i}: {got:e} vs {:e}",
            f64::from_bits(want)
        );
    }
    for (i, (got, &want)) in gradient.iter().zip(&GRADIENT_PIN).enumerate() {
        let want = f64::from_bits(want);
        assert!(
            (got - want).abs() <= 1e-12 * want.abs().max(1e-300),
            "gradient value {i}: {got:e} vs {want:e}"
        );
    }
}

/// The floor scene: a synthetic nebula lit by two stars of luminosities 1 and
/// 0.3, 0.25 cube sides apart, seen from the front (noise-free target, sigma 1e-3 of
/// the brightest pixel).
struct TwoStars {
    truth: Vec<f32>,
    /// The dust's image alone (the target of fits that do not model the stars' light).
    problem: Problem,
    /// The image with the stars' own light (a PSF of unit sum times L / (4π h²)).
    with_stars: Vec<f64>,
    /// Each star's own image at unit luminosity.
    points: Vec<Vec<f64>>,
}

/// A star's own light at unit luminosity in an `n × n` image of pixel side `h`: a
/// Gaussian PSF (sigma 1 pixel) of unit sum times 1 / (4π h²) (MODEL.md's L = 4π a² C).
fn point_image(n: usize, h: f64, at: DVec3) -> Vec<f64> {
    let (cx, cy) = (at.x / h + n as f64 / 2.0, at.y / h + n as f64 / 2.0);
    let mut v: Vec<f64> = (0..n * n)
        .map(|p| {
            let (x, y) = ((p % n) as f64 + 0.5 - cx, (p / n) as f64 + 0.5 - cy);
            (-(x * x + y * y) / 2.0).exp()
        })
        .collect();
    let s: f64 = v.iter().sum();
    v.iter_mut()
        .for_each(|a| *a /= s * 4.0 * std::f64::consts::PI * h * h);
    v
}

fn two_stars(n: usize) -> TwoStars {
    let truth = synth::nebula(n, n, n, 11, 1.0, 1.0).unwrap();
    let dust = Dust::default();
    let stars = vec![
        Star::new(DVec3::new(-0.125, 0.0, 0.0), 1.0).unwrap(),
        Star::new(DVec3::new(0.125, 0.0, 0.0), 0.3).unwrap(),
    ];
    let scene = Scene::new(&truth, dust, &stars).unwrap();
    let cam = Camera::new(ViewSpec::Front, &truth, None, Some(1)).unwrap();
    let img = CpuBackend::new().render(&scene, &cam).unwrap();
    let sigma = 1e-3 * img.max() as f64;
    let h = truth.voxel_size;
    let target: Vec<f64> = img.data.iter().map(|&v| v as f64).collect();
    let points: Vec<Vec<f64>> = stars
        .iter()
        .map(|s| point_image(n, h, s.position))
        .collect();
    let mut with_stars = target.clone();
    for (s, p) in stars.iter().zip(&points) {
        with_stars
            .iter_mut()
            .zip(p)
            .for_each(|(a, b)| *a += s.luminosity * b);
    }
    TwoStars {
        truth: truth.density.clone(),
        problem: Problem {
            n,
            h,
            dust,
            stars,
            target,
            weight: vec![1.0 / (sigma * sigma); n * n],
        },
        with_stars,
        points,
    }
}

/// sqrt(Σ w (I − t)² / Σ w t²) of the dust's image against the truth's.
fn rms_against(image: &[f64], p: &Problem) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for ((i, t), w) in image.iter().zip(&p.target).zip(&p.weight) {
        num += w * (i - t) * (i - t);
        den += w * t * t;
    }
    (num / den).sqrt()
}

/// sqrt(Σ (ρ − ρ_true)² / Σ ρ_true²).
fn error_3d(rho: &[f32], truth: &[f32]) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for (&a, &b) in rho.iter().zip(truth) {
        num += (a as f64 - b as f64).powi(2);
        den += (b as f64).powi(2);
    }
    (num / den).sqrt()
}

/// Which stars a fit knows and whose luminosities it fits.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Fit {
    /// The primary only, at its true luminosity.
    OneStar,
    /// Both stars, both luminosities fitted (from 1 each) on the dust's image alone.
    BothFitted,
    /// Both stars, the primary's given, the second's fitted (from 1), dust alone.
    SecondFitted,
    /// Both fitted on the image that keeps the stars' own light.
    BothFittedStarsKept,
    /// The primary only, its luminosity fitted, on the image with the stars' light.
    OneStarKept,
    /// Both stars at their true luminosities.
    Truth,
}

struct Result3 {
    rms: f64,
    err3d: f64,
    lums: Vec<f64>,
    /// The fit's dust over the truth's.
    mass: f64,
}

fn fit(s: &TwoStars, how: Fit, gradient: bool, sweeps: usize) -> Result3 {
    use nebula3d::fit::luminosity::{StarLuminosity, star_luminosities};
    let mut p = s.problem.clone();
    let specs = match how {
        Fit::OneStar => {
            p.stars.truncate(1);
            vec![StarLuminosity::Given(1.0)]
        }
        Fit::OneStarKept => {
            p.stars.truncate(1);
            vec![StarLuminosity::Fit]
        }
        Fit::BothFitted | Fit::BothFittedStarsKept => {
            vec![StarLuminosity::Fit, StarLuminosity::Fit]
        }
        Fit::SecondFitted => vec![StarLuminosity::Given(1.0), StarLuminosity::Fit],
        Fit::Truth => vec![StarLuminosity::Given(1.0), StarLuminosity::Given(0.3)],
    };
    let (lums, groups) = star_luminosities(&specs, 1.0).unwrap();
    let mut free = nebula3d::fit::luminosity::Free {
        groups,
        points: vec![],
    };
    let kept = matches!(how, Fit::BothFittedStarsKept | Fit::OneStarKept);
    if kept {
        p.target = s.with_stars.clone();
        free.points = s.points[..p.stars.len()]
            .iter()
            .cloned()
            .map(Some)
            .collect();
    }
    // The image residual against the image the fit was given (with the stars' light
    // where it was kept, the fitted stars' light added to the dust's image).
    let rms = |image: &[f64], lums: &[f64]| {
        let mut model = image.to_vec();
        if kept {
            for (l, pt) in lums.iter().zip(&s.points) {
                model.iter_mut().zip(pt).for_each(|(a, b)| *a += l * b);
            }
        }
        let mut q = s.problem.clone();
        if kept {
            q.target = s.with_stars.clone();
        }
        rms_against(&model, &q)
    };
    for (st, l) in p.stars.iter_mut().zip(&lums) {
        st.luminosity = *l;
    }
    let n = p.n;
    let step = 1e-3;
    let start = vec![step as f32; n * n * n];
    if gradient {
        let mut g = Gradient::new(
            p,
            &start,
            Illumination::Exact,
            Nuisance::default(),
            Rules::default(),
            None,
        )
        .unwrap();
        g.set_free_luminosities(free.clone(), false).unwrap();
        for _ in 0..sweeps {
            g.sweep(None, None).unwrap();
        }
        let lums: Vec<f64> = g.problem.stars.iter().map(|s| s.luminosity).collect();
        Result3 {
            rms: rms(&g.image(), &lums),
            err3d: error_3d(&g.density(), &s.truth),
            lums,
            mass: g.density().iter().map(|&r| r as f64).sum::<f64>()
                / s.truth.iter().map(|&r| r as f64).sum::<f64>(),
        }
    } else {
        let mut o = Optimizer::new(p, start, Order::Shells, step, 3e-3).unwrap();
        o.set_free_luminosities(free.clone(), false).unwrap();
        for _ in 0..sweeps {
            o.sweep(None);
        }
        let mut cpu = CpuBackend::new();
        let check = o.check_against(&mut cpu).unwrap();
        assert!(
            check < 1e-5,
            "{how:?}: the state differs from a full render by {check}"
        );
        let lums: Vec<f64> = o.problem.stars.iter().map(|s| s.luminosity).collect();
        Result3 {
            rms: rms(o.image(), &lums),
            err3d: error_3d(&o.rho, &s.truth),
            lums,
            mass: o.rho.iter().map(|&r| r as f64).sum::<f64>()
                / s.truth.iter().map(|&r| r as f64).sum::<f64>(),
        }
    }
}

/// The floor, both strategies: on the image that keeps the stars' own light,
/// the two-star fit with both luminosities fitted recovers them within 15%, and its
/// image residual and 3D error beat the one-star fit's (the primary alone, its
/// luminosity fitted the same way). On the dust's image alone (stars removed, as
/// prepare does) the two-star fit at given luminosities beats the one-star fit too.
#[test]
fn two_stars_recover_their_luminosities_and_beat_one() {
    let s = two_stars(16);
    for gradient in [false, true] {
        let name = if gradient { "gradient" } else { "powell" };
        let sweeps = 10;
        let one = fit(&s, Fit::OneStarKept, gradient, sweeps);
        let two = fit(&s, Fit::BothFittedStarsKept, gradient, sweeps);
        for (k, (&got, want)) in two.lums.iter().zip([1.0, 0.3]).enumerate() {
            assert!(
                (got / want - 1.0).abs() < 0.15,
                "{name}: star {} luminosity {got} against the truth's {want}",
                k + 1
            );
        }
        assert!(
            two.rms < one.rms,
            "{name}: residual {} vs one star's {}",
            two.rms,
            one.rms
        );
        assert!(
            two.err3d < one.err3d,
            "{name}: 3D error {} vs one star's {}",
            two.err3d,
            one.err3d
        );
        let one = fit(&s, Fit::OneStar, gradient, sweeps);
        let two = fit(&s, Fit::Truth, gradient, sweeps);
        assert!(
            two.rms < one.rms,
            "{name}, dust alone: residual {} vs {}",
            two.rms,
            one.rms
        );
        assert!(
            two.err3d < one.err3d,
            "{name}, dust alone: 3D error {} vs {}",
            two.err3d,
            one.err3d
        );
    }
}

/// With two stars the Powell bookkeeping (per-star optical depths and emission, a
/// pixel in both shadows) agrees with full renders, and the parallel sweep with the
/// one-by-one sweep, bit for bit.
#[test]
fn two_star_powell_bookkeeping_is_exact() {
    let s = two_stars(12);
    let n = s.problem.n;
    let step = 1e-3;
    let start = vec![step as f32; n * n * n];
    let mut a =
        Optimizer::new(s.problem.clone(), start.clone(), Order::Shells, step, 3e-3).unwrap();
    let mut b = Optimizer::new(s.problem.clone(), start, Order::Shells, step, 3e-3).unwrap();
    let mut cpu = CpuBackend::new();
    for _ in 0..3 {
        let sa = a.sweep(None);
        let sb = b.sweep_in_order();
        assert!(sa.drift < 1e-9, "drift {}", sa.drift);
        assert_eq!(sa.err_after.to_bits(), sb.err_after.to_bits());
        assert_eq!(a.rho, b.rho);
        let check = a.check_against(&mut cpu).unwrap();
        assert!(
            check < 1e-5,
            "the state differs from a full render by {check}"
        );
    }
    // The per-star images add up to the image.
    let parts = a.star_images();
    for (p, &i) in a.image().iter().enumerate() {
        let sum = parts[0][p] + parts[1][p];
        assert!(
            (sum - i).abs() <= 1e-12 * i.abs().max(1e-300),
            "pixel {p}: {sum} vs {i}"
        );
    }
}

/// Ties, chains of ties and loops among the luminosity specs.
#[test]
fn luminosity_specs_resolve_ties() {
    use nebula3d::fit::luminosity::{StarLuminosity as S, star_luminosities};
    // Star 1's luminosity is the primary's as its route found it.
    let (l, g) = star_luminosities(&[S::Given(2.0), S::Tied { to: 0, dmag: 2.5 }], 2.0).unwrap();
    assert_eq!(l[0], 2.0);
    assert!((l[1] / l[0] - 0.1).abs() < 1e-12, "{l:?}");
    assert!(g.is_empty());
    let (l, g) = star_luminosities(
        &[
            S::Fit,
            S::Tied { to: 0, dmag: 1.0 },
            S::Tied { to: 1, dmag: 1.5 },
        ],
        3.0,
    )
    .unwrap();
    assert_eq!(g.len(), 1);
    assert_eq!(g[0].len(), 3);
    assert!((l[2] / l[0] - 10f64.powf(-1.0)).abs() < 1e-12);
    assert!(star_luminosities(&[S::Given(1.0), S::Tied { to: 1, dmag: 1.0 }], 1.0).is_err());
    assert!(star_luminosities(&[S::Given(1.0), S::Tied { to: 5, dmag: 1.0 }], 1.0).is_err());
}

/// The measured numbers of the floor (printed; `STARS_N=32 cargo test --release
/// --test stars measure -- --ignored --nocapture`).
#[test]
#[ignore]
fn measure_two_stars() {
    // STARS_N sets the cube's side (default 16, the floor test's).
    let n = std::env::var("STARS_N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(16);
    let s = two_stars(n);
    println!("{n}³:");
    for gradient in [false, true] {
        for how in [
            Fit::OneStar,
            Fit::BothFitted,
            Fit::SecondFitted,
            Fit::Truth,
            Fit::OneStarKept,
            Fit::BothFittedStarsKept,
        ] {
            let t = std::time::Instant::now();
            let r = fit(&s, how, gradient, 10);
            println!(
                "{} {how:?}: rel rms {:.4e}, 3D error {:.4}, mass ratio {:.3}, L {:?} ({:.1} s)",
                if gradient { "gradient" } else { "powell" },
                r.rms,
                r.err3d,
                r.mass,
                r.lums,
                t.elapsed().as_secs_f64()
            );
        }
    }
}

/// A two-star synthetic frame (synth --star twice, rendered from the front), for the
/// command line: returns the frame's path.
fn two_star_frame(dir: &std::path::Path) -> std::path::PathBuf {
    let vol = dir.join("two.h5");
    let frame = dir.join("front.fits");
    nebula3d_ok(&[
        "synth",
        "--n",
        "32",
        "--seed",
        "11",
        "--star=-0.125,0,0,1",
        "--star=0.125,0,0,0.3",
        "--out",
        vol.to_str().unwrap(),
        "-q",
    ]);
    let vf = nebula3d::io::volume::VolumeFile::read(&vol).unwrap();
    assert_eq!(vf.scene_stars().unwrap().len(), 2);
    nebula3d_ok(&[
        "render",
        vol.to_str().unwrap(),
        "--out",
        frame.to_str().unwrap(),
        "--size",
        "64",
        "--backend",
        "cpu",
        "-q",
    ]);
    frame
}

/// Through the binary: two stars by pixel, the second tied by a magnitude difference;
/// prepare places it from its frame position, the fit, report.json and the volume
/// file carry both.
#[test]
fn reconstruct_takes_several_stars() {
    let dir = tempfile::tempdir().unwrap();
    let frame = two_star_frame(dir.path());
    let out = dir.path().join("run");
    // 64 frame pixels over the unit box: the stars at x = -0.125 and 0.125 are at
    // FITS pixels 24.5 and 40.5.
    let o = nebula3d_ok(&[
        "reconstruct",
        frame.to_str().unwrap(),
        "--star-pixel",
        "24.5,32.5",
        "--star-pixel",
        "40.5,32.5",
        "--star-luminosity",
        "1",
        "--star-dmag",
        "2=1.3072",
        "--resolution",
        "16",
        "--backend",
        "cpu",
        "--json",
        "--out",
        out.to_str().unwrap(),
    ]);
    let text = String::from_utf8_lossy(&o.stdout);
    let json: serde_json::Value = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v["command"] == "reconstruct")
        .expect("the reconstruct line");
    let stars = json["stars"].as_array().unwrap();
    assert_eq!(stars.len(), 2, "{json}");
    let l2 = stars[1]["luminosity"].as_f64().unwrap();
    assert!((l2 - 0.3).abs() < 1e-4, "tied luminosity {l2}");
    assert!(
        stars[1]["route"]
            .as_str()
            .unwrap()
            .contains("1.3072 mag fainter than star 1")
    );
    // The crop is centred on star 1; star 2 sits to its right, inside the unit box.
    let x: Vec<f64> = stars
        .iter()
        .map(|s| s["position"][0].as_f64().unwrap())
        .collect();
    assert!(x[0].abs() < 1e-9 && x[1] > 0.0 && x[1] < 0.5, "{x:?}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["stars"].as_array().unwrap().len(), 2);
    let vf = nebula3d::io::volume::VolumeFile::read(&out.join("volume.h5")).unwrap();
    let recs = vf.star_records();
    assert_eq!(recs.len(), 2);
    assert!((recs[1].luminosity - l2).abs() < 1e-12);
    assert!(
        recs[1].origin.contains("frame position"),
        "{}",
        recs[1].origin
    );
}

/// Refusals of the several-stars options, each one line naming the problem.
#[test]
fn several_star_options_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let frame = dir.path().join("none.fits");
    std::fs::write(&frame, b"").unwrap();
    let f = frame.to_str().unwrap();
    let out = dir.path().join("o");
    let o = out.to_str().unwrap();
    let base = [
        "reconstruct",
        f,
        "--star-pixel",
        "10,10",
        "--star-pixel",
        "20,20",
        "--out",
        o,
    ];
    let run = |extra: &[&str]| {
        let mut a: Vec<&str> = base.to_vec();
        a.extend_from_slice(extra);
        common::nebula3d(&a)
    };
    assert_refused(&run(&[]), "star 2 has no luminosity");
    assert_refused(
        &run(&[
            "--star-luminosity",
            "1",
            "--star-luminosity",
            "2",
            "--star-luminosity",
            "3",
        ]),
        "3 --star-luminosity values for 2 stars",
    );
    assert_refused(&run(&["--star-dmag", "2:1"]), "is not K=D");
    assert_refused(&run(&["--star-dmag", "3=1"]), "there is no star 3");
    assert_refused(
        &run(&[
            "--star-luminosity",
            "1",
            "--star-luminosity",
            "0.5",
            "--star-dmag",
            "2=1",
        ]),
        "give one or the other",
    );
}

/// A fit with a luminosity fitted resumes bit for bit: the luminosities are a function
/// of the densities at every sweep boundary, which is where checkpoints are.
#[test]
fn a_fitted_luminosity_resumes_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let frame = two_star_frame(dir.path());
    let args = |out: &std::path::Path, extra: &[&str]| {
        let mut a: Vec<String> = [
            "reconstruct",
            frame.to_str().unwrap(),
            "--star-pixel",
            "24.5,32.5",
            "--star-pixel",
            "40.5,32.5",
            "--star-luminosity",
            "1",
            "--star-luminosity",
            "fit",
            "--resolution",
            "16",
            "--backend",
            "cpu",
            "--checkpoint-every",
            "0",
            "-q",
            "--out",
            out.to_str().unwrap(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let straight = dir.path().join("straight");
    let a = args(&straight, &[]);
    nebula3d_ok(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let chained = dir.path().join("chained");
    let a = args(&chained, &["--max-time", "0.001"]);
    let o = common::nebula3d(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(
        matches!(o.status.code(), Some(0 | 75)),
        "{}",
        common::stderr(&o)
    );
    let mut resumes = 0;
    while !nebula3d::fit::Checkpoint::read(&chained.join("checkpoint.h5"))
        .unwrap()
        .finished
    {
        resumes += 1;
        assert!(resumes < 400, "resume --max-time makes no progress");
        let o = common::nebula3d(&[
            "resume",
            chained.to_str().unwrap(),
            "--max-time",
            "0.001",
            "-q",
        ]);
        assert!(
            matches!(o.status.code(), Some(0 | 75)),
            "{}",
            common::stderr(&o)
        );
    }
    assert!(resumes > 2, "the chain stopped only {resumes} times");
    let (va, vb) = (
        nebula3d::io::volume::VolumeFile::read(&straight.join("volume.h5")).unwrap(),
        nebula3d::io::volume::VolumeFile::read(&chained.join("volume.h5")).unwrap(),
    );
    assert!(common::same_bits(&va.volume.density, &vb.volume.density));
    let (la, lb) = (va.star_records(), vb.star_records());
    assert_eq!(la[1].luminosity.to_bits(), lb[1].luminosity.to_bits());
}

/// Catalog entries may list further stars (old entries, without, stay valid).
#[test]
fn catalog_entries_may_list_several_stars() {
    let neb: nebula3d::model::catalog::Nebula = toml::from_str(
        "name = \"X\"\nstar = \"A\"\nra_deg = 10.0\ndec_deg = 20.0\nspectral_type = \"B5\"\n\
         teff_k = 15000\nv_mag = 8.0\n[[other_stars]]\nname = \"B\"\nra_deg = 10.01\n\
         dec_deg = 20.0\nv_mag = 9.5\n",
    )
    .unwrap();
    assert_eq!(
        neb.star_radecs(),
        vec!["10,20".to_string(), "10.01,20".to_string()]
    );
    for n in nebula3d::model::catalog::nebulae().unwrap() {
        assert_eq!(n.star_radecs().len(), 1 + n.other_stars.len());
    }
}

/// `--star-luminosity auto` for a further star takes its counts from prepare's model
/// of it: on frames from the independent generator (tests/common/frames.rs), the
/// counts of isolated, unsaturated field stars named as further stars match the
/// truth's.
#[test]
fn further_stars_counts_match_the_truth() {
    use nebula3d::prepare::{PrepareOptions, StarLocator, prepare};
    let dir = tempfile::tempdir().unwrap();
    let mut errors = vec![];
    let mut last = None;
    for seed in [3u64, 8] {
        let mut spec = frames::Spec::draw(seed, 256);
        spec.saturation = None;
        let path = dir.path().join(format!("f{seed}.fits"));
        let t = frames::make_frame(&spec, seed, &path);
        let n = spec.n as f64;
        let fw = spec.fwhm;
        let picks: Vec<&frames::TrueStar> = t
            .stars
            .iter()
            .filter(|s| {
                s.x > 12.0
                    && s.y > 12.0
                    && s.x < n - 12.0
                    && s.y < n - 12.0
                    && (100.0 * spec.sigma..3000.0 * spec.sigma).contains(&s.peak)
                    && (s.x - t.central.x).hypot(s.y - t.central.y) > 8.0 * fw
                    && t.stars.iter().all(|o| {
                        std::ptr::eq(o, *s)
                            || (o.x - s.x).hypot(o.y - s.y) > 5.0 * fw
                            || o.peak < 0.02 * s.peak
                    })
            })
            .take(4)
            .collect();
        if picks.is_empty() {
            continue;
        }
        let p = prepare(
            &path,
            &PrepareOptions {
                star: StarLocator::Pixel(t.central.x + 1.0, t.central.y + 1.0),
                other_stars: picks
                    .iter()
                    .map(|s| StarLocator::Pixel(s.x + 1.0, s.y + 1.0))
                    .collect(),
                resolution: Some(32),
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(p.other_stars_frame.len(), picks.len());
        last = Some((
            path.clone(),
            (t.central.x + 1.0, t.central.y + 1.0),
            (picks[0].x + 1.0, picks[0].y + 1.0, picks[0].flux),
        ));
        for (s, c) in picks.iter().zip(&p.other_stars_flux) {
            let c = c.unwrap_or_else(|| {
                panic!("seed {seed}: no counts for the star at ({}, {})", s.x, s.y)
            });
            errors.push(c / s.flux - 1.0);
        }
    }
    eprintln!("relative count errors: {errors:?}");
    assert!(
        errors.len() >= 3,
        "too few isolated stars: {}",
        errors.len()
    );
    for e in &errors {
        assert!(e.abs() < 0.1, "counts off by {e}: {errors:?}");
    }
    // Through the binary: star 2's luminosity is 4π a² C (a: the frame pixel's side).
    let (path, central, star) = last.expect("a frame with an isolated star");
    let out = dir.path().join("run");
    let o = nebula3d_ok(&[
        "reconstruct",
        path.to_str().unwrap(),
        "--star-pixel",
        &format!("{},{}", central.0, central.1),
        "--star-pixel",
        &format!("{},{}", star.0, star.1),
        "--star-luminosity",
        "1e4",
        "--star-luminosity",
        "auto",
        "--resolution",
        "16",
        "--backend",
        "cpu",
        "-q",
        "--out",
        out.to_str().unwrap(),
    ]);
    drop(o);
    let vf = nebula3d::io::volume::VolumeFile::read(&out.join("volume.h5")).unwrap();
    let a = vf.frame_pixel.unwrap();
    let recs = vf.star_records();
    let want = 4.0 * std::f64::consts::PI * a * a * star.2;
    assert!(
        (recs[1].luminosity / want - 1.0).abs() < 0.1,
        "{} vs {want}",
        recs[1].luminosity
    );
    assert!(recs[1].origin.contains("counts"), "{}", recs[1].origin);
}
