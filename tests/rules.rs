//! The fit's rules beyond the plain least squares: the rule against unseen dust (ties
//! keep the lower density), the optical-depth ceiling, the precision-aware render
//! check, the prior against the uniform-depth baseline, and each luminosity route.

use glam::DVec3;
use nebula3d::fit::luminosity::{self, Route};
use nebula3d::fit::optimize::{Optimizer, Order, Prior, Problem, Rules, TAU_MAX};
use nebula3d::model::dust::Dust;
use nebula3d::model::scene::{Camera, Scene, Star, ViewSpec};
use nebula3d::model::synth;
use nebula3d::render::Backend;
use nebula3d::render::cpu::CpuBackend;

fn problem(n: usize, target_scale: f64, weight: f64) -> Problem {
    let truth = synth::nebula(n, n, n, 3, 1.0, 1.0).unwrap();
    let dust = Dust::default();
    let star = Star::new(DVec3::ZERO, 1.0).unwrap();
    let scene = Scene::new(&truth, dust, std::slice::from_ref(&star)).unwrap();
    let cam = Camera::new(ViewSpec::Front, &truth, None, Some(1)).unwrap();
    let img = CpuBackend::new().render(&scene, &cam).unwrap();
    Problem {
        n,
        h: truth.voxel_size,
        dust,
        stars: vec![star],
        target: img.data.iter().map(|&v| v as f64 * target_scale).collect(),
        weight: vec![weight; n * n],
    }
}

#[test]
fn dust_the_image_cannot_see_is_removed() {
    // Weight 0 everywhere: no density changes Err, so every voxel keeps the lower.
    let n = 8;
    let p = problem(n, 1.0, 0.0);
    let mut opt = Optimizer::new(p, vec![0.5; n * n * n], Order::Shells, 1e-3, 3e-3).unwrap();
    let s = opt.sweep(None);
    assert!(opt.rho.iter().all(|&r| r == 0.0), "unseen dust stayed");
    assert_eq!(s.kept_lower, Some((n * n * n) as u64));
    // Even with no tolerance (tie 0) an exact tie keeps the lower density.
    let p = problem(n, 1.0, 0.0);
    let mut plain = Optimizer::new(p, vec![0.5; n * n * n], Order::Shells, 1e-3, 3e-3).unwrap();
    plain.set_rules(Rules {
        tie: 0.0,
        ..Rules::default()
    });
    plain.sweep(None);
    assert!(plain.rho.iter().all(|&r| r == 0.0));
}

#[test]
fn ties_within_the_noise_keep_the_lower_density() {
    // A faint image (weights such that one voxel moves Err by far less than the
    // tie): from a density above the truth's, the fit must not keep dust it cannot
    // tell from none, while the same problem with heavy weights keeps dust.
    let n = 8;
    let mut faint = Optimizer::new(
        problem(n, 1.0, 1e-6),
        vec![0.2; n * n * n],
        Order::Shells,
        1e-3,
        3e-3,
    )
    .unwrap();
    faint.sweep(None);
    let mass = |o: &Optimizer| o.rho.iter().map(|&r| r as f64).sum::<f64>();
    assert_eq!(mass(&faint), 0.0, "dust within the noise was kept");
    let mut bright = Optimizer::new(
        problem(n, 1.0, 1e12),
        vec![0.2; n * n * n],
        Order::Shells,
        1e-3,
        3e-3,
    )
    .unwrap();
    bright.sweep(None);
    assert!(mass(&bright) > 0.0);
}

#[test]
fn no_voxel_exceeds_the_optical_depth_ceiling() {
    // 3³ voxels with the star at the centre of the middle one, whose emission
    // 1 - exp(-tau) then grows with its density without end (no self-shadowing), and a
    // target 100 times brighter than dust can make, seen in its pixel only (so that
    // shading the others costs nothing): its search must stop at TAU_MAX.
    let n = 3;
    let mut p = problem(n, 100.0, 1e12);
    p.weight = (0..n * n)
        .map(|i| if i == 4 { 1e12 } else { 0.0 })
        .collect();
    let kh = Dust::default().kappa * p.h;
    let mut opt = Optimizer::new(p, vec![1e-3; n * n * n], Order::Shells, 1e-3, 3e-3).unwrap();
    let mut at = 0;
    for _ in 0..4 {
        at = opt.sweep(None).at_ceiling;
    }
    let tau_max = opt.rho.iter().fold(0f32, |a, &b| a.max(b)) as f64 * kh;
    assert!(
        tau_max <= TAU_MAX * (1.0 + 1e-6),
        "a voxel reached tau {tau_max}"
    );
    assert!(at >= 1, "nothing at the ceiling: {:?}", opt.rho);
    assert_eq!(
        opt.rho[13] as f64,
        (TAU_MAX / kh) as f32 as f64,
        "{:?}",
        opt.rho
    );
    assert_eq!(opt.rho_max(), TAU_MAX / kh);
}

#[test]
fn the_render_check_bound_follows_the_renderers_precision() {
    use nebula3d::fit::render_check_bound;
    let cpu = CpuBackend::new().describe();
    assert!(render_check_bound(&cpu) <= 1e-5, "{cpu}");
    let f32_bound = render_check_bound("OpenCL device 0 'cpu' (PoCL, CPU, float32)");
    // A float32 render of optical depths up to the ceiling: exp(-14) in float32 is good
    // to about 14 * 6e-8 relative per term; the bound leaves room for sums of n terms.
    assert!(f32_bound > 1e-4 && f32_bound <= 1e-3);
    // And a fitted state agrees with the float64 renderer within its bound.
    let n = 8;
    let mut opt = Optimizer::new(
        problem(n, 1.0, 1e10),
        vec![1e-3; n * n * n],
        Order::Shells,
        1e-3,
        3e-3,
    )
    .unwrap();
    opt.sweep(None);
    let check = opt.check_against(&mut CpuBackend::new()).unwrap();
    assert!(check <= render_check_bound(&cpu), "{check}");
}

#[test]
fn priors_are_local_and_parallel_sweeps_stay_exact() {
    // With a prior that reads neighbours, the parallel sweep must still equal the
    // sequential one bit for bit (runs exclude neighbouring columns).
    let n = 12;
    for prior in [Prior::Smooth, Prior::Tv, Prior::Mass] {
        let rules = Rules {
            prior,
            prior_weight: 1e3,
            ..Rules::default()
        };
        let mut a = Optimizer::new(
            problem(n, 1.0, 1e10),
            vec![1e-3; n * n * n],
            Order::Shells,
            1e-3,
            3e-3,
        )
        .unwrap();
        let mut b = Optimizer::new(
            problem(n, 1.0, 1e10),
            vec![1e-3; n * n * n],
            Order::Shells,
            1e-3,
            3e-3,
        )
        .unwrap();
        a.set_rules(rules);
        b.set_rules(rules);
        for _ in 0..2 {
            a.sweep(None);
            b.sweep_in_order();
        }
        assert!(
            a.rho
                .iter()
                .zip(&b.rho)
                .all(|(x, y)| x.to_bits() == y.to_bits()),
            "{prior:?}: parallel and sequential sweeps differ"
        );
    }
}

#[test]
fn luminosity_from_counts_is_four_pi_a_squared_c() {
    // MODEL.md: a voxel of projected area a² at distance r from a star of luminosity
    // L, optically thick and isotropic-ish, is as bright as the star's counts C spread
    // over 4π r²... the closed form itself: L = 4π a² C.
    let (c, a) = (2.5e4, 1.0 / 512.0);
    let l = luminosity::luminosity_from_counts(c, a);
    assert!((l - 4.0 * std::f64::consts::PI * a * a * c).abs() <= 1e-12 * l);
    // Magnitudes: 5 magnitudes fainter is 100 times fewer counts.
    let c0 = luminosity::counts_from_magnitude(10.0, 25.0);
    let c1 = luminosity::counts_from_magnitude(15.0, 25.0);
    assert!((c0 / c1 - 100.0).abs() < 1e-9);
    assert!((c0 - 1e6).abs() < 1e-6);
    let cards = vec![format!("{:<8}= {:>20} / zero point", "MAGZPT", 24.5)];
    assert_eq!(
        luminosity::header_zero_point(&cards),
        Some((24.5, "MAGZPT"))
    );
}

/// A prepared ideal frame of the clumpy nebula (luminosity 1) at n, and its settings.
fn prepared(
    dir: &std::path::Path,
    n: usize,
    zero_point_card: Option<f64>,
) -> (nebula3d::prepare::Prepared, nebula3d::fit::Settings) {
    use nebula3d::cli::bench::{ideal_frame, ideal_settings};
    let truth = nebula3d::model::nebulae::kind("clumpy", n, 7, 1.0).unwrap();
    let frame = dir.join("frame.fits");
    ideal_frame(&frame, &truth, 1e-2, 7).unwrap();
    if let Some(zp) = zero_point_card {
        // Rewrite with a zero point card: the frame's pixels, plus PHOTZP.
        let img = nebula3d::ingest::read_frame(&frame, &Default::default()).unwrap();
        let im = nebula3d::render::Image {
            width: img.width,
            height: img.height,
            data: img.data.clone(),
        };
        use nebula3d::io::output::{Card, card, write_fits};
        write_fits(
            &frame,
            &[&im],
            &vec![
                card("BUNIT", Card::Text("unit".into()), ""),
                card("PHOTZP", Card::Real(zp), ""),
            ],
        )
        .unwrap();
    }
    let s = ideal_settings(&frame, &dir.join("out"), n, nebula3d::fit::Preset::Fast).unwrap();
    let p = nebula3d::prepare::prepare(&frame, &s.prepare_options().unwrap()).unwrap();
    (p, s)
}

#[test]
fn each_luminosity_route_recovers_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let n = 16;
    let (mut p, mut s) = prepared(dir.path(), n, Some(25.0));
    s.luminosity_auto = true;
    // The frame was made with L = 1, a box of side 1 over n frame pixels: the star's
    // counts are C = L / (4π a²).
    let a = s.cube_side / p.fine.side as f64;
    let c_true = 1.0 / (4.0 * std::f64::consts::PI * a * a);
    let unit = nebula3d::fit::problem_at(&p, &s, n).unwrap();
    // 1. Counts from photometry (unsaturated star; within 15%: here a 5% error).
    p.star_flux = Some(c_true * 1.05);
    p.star_saturated = false;
    let (l, route, note) = luminosity::resolve(&s, &p, &unit).unwrap();
    assert!(matches!(route, Route::StarCounts { .. }), "{note}");
    assert!((l - 1.0).abs() < 0.15, "{l}");
    // 2. A saturated star: magnitude plus the header's zero point.
    p.star_flux = None;
    s.star_mag = Some(25.0 - 2.5 * c_true.log10());
    let (l, route, note) = luminosity::resolve(&s, &p, &unit).unwrap();
    assert!(matches!(route, Route::Magnitude { .. }), "{note}");
    assert!(note.contains("PHOTZP"), "{note}");
    assert!((l - 1.0).abs() < 1e-9, "{l}");
    // --zero-point wins over the header.
    s.zero_point = Some(26.0);
    let (l2, _, note) = luminosity::resolve(&s, &p, &unit).unwrap();
    assert!(note.contains("--zero-point"));
    assert!((l2 / l - 10f64.powf(0.4)).abs() < 1e-9);
    // 3. Nothing measures the star: the least reachable luminosity times the factor,
    // with a warning; at that least luminosity the image is just reachable.
    s.star_mag = None;
    s.zero_point = None;
    let (l, route, note) = luminosity::resolve(&s, &p, &unit).unwrap();
    let Route::Reachable { least } = route else {
        panic!("{note}")
    };
    assert!(note.starts_with("warning"), "{note}");
    assert!((l - nebula3d::fit::settings::REACHABLE_FACTOR * least).abs() < 1e-12 * l);
    assert!(
        least > 0.0 && least <= 1.0 + 1e-9,
        "the truth (L = 1) reaches the image, so the least is at most 1: {least}"
    );
}

#[test]
fn the_default_beats_the_uniform_depth_fit_in_3d() {
    use nebula3d::cli::bench::{fit_ideal, ideal_frame, score};
    let dir = tempfile::tempdir().unwrap();
    // Two kinds at sizes where the margin is clear (measured in docs/BENCHMARKS.md):
    // a cavity in a 1/r envelope at 16³ and a thin shell at 32³.
    for (kind, n) in [("cavity", 16), ("shell", 32)] {
        let truth = nebula3d::model::nebulae::kind(kind, n, 7, 1.0).unwrap();
        let frame = dir.path().join(format!("{kind}.fits"));
        ideal_frame(&frame, &truth, 1e-2, 7).unwrap();
        let fit = |v: &str| {
            let (o, ron, _) = fit_ideal(
                &frame,
                &dir.path().join(format!("{kind}-{v}")),
                n,
                v,
                nebula3d::fit::Preset::Balanced,
            )
            .unwrap();
            score(&truth, &o.volume_file.volume, ron).unwrap()
        };
        let (default, base, none) = (fit("default"), fit("uniform-depth"), fit("none"));
        eprintln!("{kind} {n}³\ndefault {default:?}\nuniform-depth {base:?}\nnone {none:?}");
        assert!(
            default.error_3d < base.error_3d,
            "{kind}: {} vs {}",
            default.error_3d,
            base.error_3d
        );
        assert!(default.error_3d < none.error_3d, "{kind}");
        assert!(default.peak_ratio < 10.0, "{kind}: {}", default.peak_ratio);
        assert!(default.mass_ratio < 2.0, "{kind}: {}", default.mass_ratio);
        // The weight set from the data brings the fit to the noise.
        assert!(
            (0.8..1.2).contains(&default.residual_over_noise),
            "{kind}: {}",
            default.residual_over_noise
        );
    }
}
#[test]
fn a_smooth_prior_from_the_flat_start_beats_the_uniform_depth_fit_on_a_shell() {
    use nebula3d::cli::bench::{fit_ideal, ideal_frame, score};
    let dir = tempfile::tempdir().unwrap();
    // A thin shell at 32³ (measured in docs/BENCHMARKS.md: 16³ resolves it too
    // coarsely for any prior to win there).
    let n = 32;
    let truth = nebula3d::model::nebulae::kind("shell", n, 7, 1.0).unwrap();
    let frame = dir.path().join("shell.fits");
    ideal_frame(&frame, &truth, 1e-2, 7).unwrap();
    let fit = |v: &str| {
        let (o, ron, _) = fit_ideal(
            &frame,
            &dir.path().join(v),
            n,
            v,
            nebula3d::fit::Preset::Balanced,
        )
        .unwrap();
        score(&truth, &o.volume_file.volume, ron).unwrap()
    };
    let (prior, base, none) = (fit("smooth"), fit("uniform-depth"), fit("none"));
    eprintln!("smooth {prior:?}\nuniform-depth {base:?}\nnone {none:?}");
    assert!(
        prior.error_3d < base.error_3d,
        "{} vs {}",
        prior.error_3d,
        base.error_3d
    );
    assert!(prior.error_3d < none.error_3d);
    assert!(prior.peak_ratio < 10.0);
    assert!(prior.residual_over_noise < 1.2);
}
