//! The gradient fit's objective (data term with nuisance terms, priors) against finite
//! differences, the nuisance terms recovered from a frame that has them, and the
//! projected L-BFGS on it.

use glam::DVec3;
use nebula3d::fit::lbfgs::{Memory, Point, projected_gradient_norm};
use nebula3d::fit::objective::{Nuisance, Objective};
use nebula3d::fit::optimize::Prior;
use nebula3d::model::dust::Dust;
use nebula3d::model::scene::Star;
use nebula3d::model::synth::Rng;
use nebula3d::render::Illumination;
use nebula3d::render::adjoint::FrontModel;

const N: usize = 10;

fn model() -> FrontModel {
    let dust = Dust::new(0.6, 0.6, 1.0).unwrap();
    let star = Star::new(DVec3::new(0.02, -0.03, 0.01), 1.0).unwrap();
    FrontModel::new(N, 1.0 / N as f64, dust, &[star], Illumination::Exact).unwrap()
}

/// A Gaussian blob of unit total for the star's "PSF" column.
fn psf() -> Vec<f64> {
    let c = N as f64 / 2.0;
    let mut v: Vec<f64> = (0..N * N)
        .map(|p| {
            let (x, y) = ((p % N) as f64 + 0.5 - c, (p / N) as f64 + 0.5 - c);
            (-(x * x + y * y) / 2.0).exp()
        })
        .collect();
    let s: f64 = v.iter().sum();
    v.iter_mut().for_each(|a| *a /= s);
    v
}

/// A smooth cloud with a clump: optical depths 0 .. ~0.3 per voxel.
fn truth() -> Vec<f64> {
    (0..N * N * N)
        .map(|v| {
            let (x, y, z) = (v % N, (v / N) % N, v / (N * N));
            let d = |a: usize, c: f64| (a as f64 + 0.5) / N as f64 - c;
            let r2 = d(x, 0.6).powi(2) + d(y, 0.4).powi(2) + d(z, 0.5).powi(2);
            0.05 + 0.25 * (-r2 / 0.02).exp()
        })
        .collect()
}

#[test]
fn the_whole_objective_matches_finite_differences() {
    let m = model();
    let mut rng = Rng::new(42);
    let x: Vec<f64> = (0..m.len()).map(|_| 0.4 * rng.uniform()).collect();
    let target: Vec<f64> = (0..N * N).map(|_| 1e-3 * rng.uniform()).collect();
    let weight: Vec<f64> = (0..N * N).map(|_| 1e6 * (0.5 + rng.uniform())).collect();
    for prior in [Prior::None, Prior::Smooth, Prior::Tv, Prior::Mass] {
        let o = Objective {
            model: m.clone(),
            target: target.clone(),
            weight: weight.clone(),
            prior,
            prior_weight: 3.0,
            nuisance: Nuisance {
                sky: true,
                star_psf: Some(psf()),
            },
            unseen_weight: 0.01,
        };
        let (_, grad) = o.evaluate(&x);
        let f = |x: &[f64]| o.evaluate(x).0.value;
        let scale = grad.iter().fold(0.0f64, |a, g| a.max(g.abs()));
        let mut worst = 0.0f64;
        for v in (0..m.len()).step_by(7) {
            let central = |h: f64| {
                let (mut a, mut b) = (x.clone(), x.clone());
                a[v] += h;
                b[v] -= h;
                (f(&a) - f(&b)) / (2.0 * h)
            };
            let h = 1e-4;
            let fd = (4.0 * central(h / 2.0) - central(h)) / 3.0;
            worst = worst.max((fd - grad[v]).abs() / grad[v].abs().max(1e-3 * scale));
        }
        assert!(worst < 1e-6, "{prior:?}: worst relative error {worst:e}");
    }
}

/// A frame made of dust light, a sky plane and the central star on its PSF: the fit
/// of the density with both nuisance terms recovers the plane and the star's flux.
#[test]
fn a_sky_plane_and_the_central_star_are_recovered() {
    let m = model();
    let x_true = truth();
    let dust_image = m.forward(&x_true).image;
    let peak = dust_image.iter().fold(0.0f64, |a, &b| a.max(b));
    let (a, b, c) = (0.2 * peak, 0.05 * peak, -0.08 * peak);
    let flux = 30.0 * peak;
    let psf = psf();
    let target: Vec<f64> = (0..N * N)
        .map(|p| {
            let u = ((p % N) as f64 + 0.5) / N as f64 - 0.5;
            let v = ((p / N) as f64 + 0.5) / N as f64 - 0.5;
            dust_image[p] + a + b * u + c * v + flux * psf[p]
        })
        .collect();
    let sigma = 1e-3 * peak;
    let o = Objective {
        model: m,
        target,
        weight: vec![1.0 / (sigma * sigma); N * N],
        prior: Prior::None,
        prior_weight: 0.0,
        nuisance: Nuisance {
            sky: true,
            star_psf: Some(psf),
        },
        unseen_weight: 0.0,
    };
    // From the truth, the amplitudes are exact (variable projection).
    let (t, _) = o.evaluate(&x_true);
    let [sa, sb, sc] = t.sky.unwrap();
    assert!(
        (sa - a).abs() < 1e-9 * peak
            && (sb - b).abs() < 1e-9 * peak
            && (sc - c).abs() < 1e-9 * peak
    );
    assert!((t.star_flux.unwrap() - flux).abs() < 1e-9 * flux);
    // From a uniform start, the fit finds them again.
    let mean = x_true.iter().sum::<f64>() / x_true.len() as f64;
    let x0 = vec![mean; x_true.len()];
    let (t0, g0, d0) = o.evaluate_with_curvature(&x0, true);
    let mut p = Point {
        x: x0,
        f: t0.value,
        g: g0,
        diag: d0.unwrap(),
    };
    let mut mem = Memory::default();
    let mut eval = |x: &[f64]| {
        let (t, g, d) = o.evaluate_with_curvature(x, true);
        (t.value, g, d.unwrap())
    };
    for _ in 0..600 {
        if !mem.step(&mut p, 14.0, 0.1, &mut eval).moved {
            break;
        }
    }
    let (t, _) = o.evaluate(&p.x);
    let chi2 = t.chi2 / (N * N) as f64;
    assert!(
        chi2 < 1.0,
        "chi² per pixel {chi2} (start {})",
        t0.chi2 / (N * N) as f64
    );
    let [fa, fb, fc] = t.sky.unwrap();
    let rel = |x: f64, y: f64| (x - y).abs() / peak;
    assert!(
        rel(fa, a) < 0.02 && rel(fb, b) < 0.02 && rel(fc, c) < 0.02,
        "sky {fa:e} {fb:e} {fc:e}, true {a:e} {b:e} {c:e}"
    );
    let fs = t.star_flux.unwrap();
    assert!(
        (fs - flux).abs() < 0.05 * flux,
        "star flux {fs:e}, true {flux:e}"
    );
    assert!(projected_gradient_norm(&p, 14.0).is_finite());
}
