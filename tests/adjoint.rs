//! The gradient fit's exact adjoint against central finite differences in float64,
//! and its forward pass against the renderer.

use glam::DVec3;
use nebula3d::model::dust::Dust;
use nebula3d::model::scene::{Camera, Scene, Star, ViewSpec};
use nebula3d::model::synth::Rng;
use nebula3d::model::volume::Volume;
use nebula3d::render::adjoint::FrontModel;
use nebula3d::render::cpu::CpuBackend;
use nebula3d::render::{Backend, Illumination};

struct Case {
    name: &'static str,
    n: usize,
    g: f64,
    /// Star position in units of the cube side, box centred on the origin.
    star: DVec3,
    /// Per-voxel optical depth drawn from [0, tau_max] (a fraction of voxels empty).
    tau_max: f64,
    illumination: Illumination,
}

fn cases() -> Vec<Case> {
    let c = |name, n, g, star, tau_max, illumination| Case {
        name,
        n,
        g,
        star,
        tau_max,
        illumination,
    };
    use Illumination::{Exact, Fast};
    vec![
        c("thin, centre", 6, 0.6, DVec3::ZERO, 1e-3, Exact),
        c("moderate, centre", 6, 0.6, DVec3::ZERO, 1.0, Exact),
        c("thick (to 14)", 6, 0.6, DVec3::ZERO, 14.0, Exact),
        c(
            "star inside a voxel",
            7,
            0.6,
            DVec3::new(0.03, -0.05, 0.02),
            2.0,
            Exact,
        ),
        c(
            "star off-centre",
            8,
            0.3,
            DVec3::new(-0.2, 0.15, 0.1),
            1.0,
            Exact,
        ),
        c(
            "g = 0.99",
            6,
            0.99,
            DVec3::new(0.01, 0.02, -0.03),
            1.0,
            Exact,
        ),
        c(
            "g = -0.99",
            6,
            -0.99,
            DVec3::new(0.01, 0.02, -0.03),
            1.0,
            Exact,
        ),
        c("fast, thin", 9, 0.6, DVec3::ZERO, 1e-3, Fast),
        c(
            "fast, moderate",
            9,
            0.6,
            DVec3::new(0.04, -0.03, 0.05),
            1.0,
            Fast,
        ),
        c(
            "fast, thick",
            10,
            0.5,
            DVec3::new(0.1, 0.02, -0.07),
            14.0,
            Fast,
        ),
        c("fast, g = 0.99", 9, 0.99, DVec3::ZERO, 1.0, Fast),
    ]
}

fn model(case: &Case) -> FrontModel {
    let h = 1.0 / case.n as f64;
    let dust = Dust::new(0.6, case.g, 1.0).unwrap();
    let star = Star::new(case.star, 2.5).unwrap();
    // Small grids are all exact by default: sweep everything beyond one voxel.
    let sweep = (case.illumination == Illumination::Fast).then_some((1, 2));
    FrontModel::with_sweep(case.n, h, dust, &[star], case.illumination, sweep).unwrap()
}

fn random_tau(rng: &mut Rng, len: usize, tau_max: f64) -> Vec<f64> {
    (0..len)
        .map(|_| {
            if rng.uniform() < 0.2 {
                0.0
            } else {
                tau_max * rng.uniform()
            }
        })
        .collect()
}

#[test]
fn adjoint_matches_finite_differences() {
    let mut rng = Rng::new(0x9e3779b97f4a7c15);
    for case in cases() {
        let m = model(&case);
        let x = random_tau(&mut rng, m.len(), case.tau_max);
        // E = Σ G I, a linear functional with random weights of both signs.
        let gw: Vec<f64> = (0..case.n * case.n).map(|_| rng.uniform() - 0.3).collect();
        let e = |x: &[f64]| -> f64 {
            let f = m.forward(x);
            f.image.iter().zip(&gw).map(|(i, g)| i * g).sum()
        };
        let fwd = m.forward(&x);
        let grad = m.gradient(&x, &fwd, &gw);
        let scale = grad.iter().fold(0.0f64, |a, g| a.max(g.abs()));
        assert!(scale > 0.0, "{}: zero gradient", case.name);
        let mut worst = 0.0f64;
        let mut worst_at = (0, 0.0, 0.0);
        for v in 0..m.len() {
            // Central differences at h and h/2, extrapolated (Richardson): the
            // truncation error falls to O(h⁴) while rounding stays at ε/h.
            let central = |step: f64| {
                let mut xp = x.clone();
                xp[v] += step;
                let mut xm = x.clone();
                xm[v] -= step;
                (e(&xp) - e(&xm)) / (2.0 * step)
            };
            let step = 1e-3 * x[v].max(1e-2);
            let fd = (4.0 * central(step / 2.0) - central(step)) / 3.0;
            let rel = (fd - grad[v]).abs() / grad[v].abs().max(1e-3 * scale);
            if rel > worst {
                worst_at = (v, fd, grad[v]);
            }
            worst = worst.max(rel);
        }
        assert!(
            worst < 1e-6,
            "{}: adjoint vs finite differences, worst relative error {worst:e} at voxel {} \
             (difference quotient {:e}, adjoint {:e})",
            case.name,
            worst_at.0,
            worst_at.1,
            worst_at.2
        );
        eprintln!("{}: worst relative error {worst:.2e}", case.name);
    }
}

/// The linearised front view `J v` (Newton–CG's products) against central differences
/// of the forward pass along random directions, and against the adjoint: `<J v, w>`
/// equals `<v, Jᵀ w>` to rounding, in every case (thin to thick, star in a voxel,
/// g near ±1, the fast sweep).
#[test]
fn linearised_forward_matches_differences_and_the_adjoint() {
    let mut rng = Rng::new(0x2545f4914f6cdd1d);
    for case in cases() {
        let m = model(&case);
        let x = random_tau(&mut rng, m.len(), case.tau_max);
        let fwd = m.forward(&x);
        for _ in 0..3 {
            // A direction of both signs, scaled to each voxel's depth (as a log step).
            let v: Vec<f64> = x
                .iter()
                .map(|&xv| (rng.uniform() - 0.5) * xv.max(1e-2))
                .collect();
            let jv = m.linearised(&x, &fwd, &v);
            let along = |t: f64| {
                let xt: Vec<f64> = x.iter().zip(&v).map(|(a, b)| a + t * b).collect();
                m.forward(&xt).image
            };
            let central = |t: f64| -> Vec<f64> {
                along(t)
                    .iter()
                    .zip(along(-t))
                    .map(|(a, b)| (a - b) / (2.0 * t))
                    .collect()
            };
            let (c1, c2) = (central(1e-3), central(5e-4));
            let scale = jv.iter().fold(0.0f64, |a, g| a.max(g.abs()));
            assert!(scale > 0.0, "{}: J v is zero", case.name);
            let worst = jv
                .iter()
                .zip(c1.iter().zip(&c2))
                .map(|(j, (a, b))| (j - (4.0 * b - a) / 3.0).abs())
                .fold(0.0f64, f64::max);
            assert!(
                worst < 1e-7 * scale,
                "{}: J v vs differences, worst {worst:e} of {scale:e}",
                case.name
            );
            let w: Vec<f64> = (0..case.n * case.n).map(|_| rng.uniform() - 0.4).collect();
            let jtw = m.gradient(&x, &fwd, &w);
            let lhs: f64 = jv.iter().zip(&w).map(|(a, b)| a * b).sum();
            let rhs: f64 = v.iter().zip(&jtw).map(|(a, b)| a * b).sum();
            let size: f64 = jv.iter().zip(&w).map(|(a, b)| (a * b).abs()).sum();
            assert!(
                (lhs - rhs).abs() <= 1e-12 * size,
                "{}: <J v, w> {lhs:e} vs <v, Jt w> {rhs:e}",
                case.name
            );
        }
    }
}

/// The forward pass is MODEL.md's front view: it equals the renderer's.
#[test]
fn forward_equals_the_renderer() {
    let mut rng = Rng::new(12345);
    for case in cases()
        .iter()
        .filter(|c| c.illumination == Illumination::Exact)
    {
        let m = model(case);
        let x = random_tau(&mut rng, m.len(), case.tau_max);
        let n = case.n;
        let h = 1.0 / n as f64;
        let kappa = 1.0;
        let density: Vec<f32> = x.iter().map(|t| (t / (kappa * h)) as f32).collect();
        // Compare at the float32 densities the renderer reads.
        let x32: Vec<f64> = density.iter().map(|&d| d as f64 * kappa * h).collect();
        let vol = Volume::from_density(n, n, n, h, density).unwrap();
        let dust = Dust::new(0.6, case.g, kappa).unwrap();
        let stars = [Star::new(case.star, 2.5).unwrap()];
        let scene = Scene::new(&vol, dust, &stars).unwrap();
        let cam = Camera::new(ViewSpec::Front, &vol, None, Some(1)).unwrap();
        let img = CpuBackend::new().render(&scene, &cam).unwrap();
        let mine = m.forward(&x32).image;
        let (mut num, mut den) = (0.0, 0.0);
        for (a, b) in mine.iter().zip(&img.data) {
            num += (a - *b as f64).powi(2);
            den += (*b as f64).powi(2);
        }
        let rel = (num / den).sqrt();
        assert!(rel < 1e-6, "{}: forward vs renderer {rel:e}", case.name);
    }
}

/// The fast adjoint's forward pass equals the renderer's fast illumination at the
/// default sweep settings (64³ resolves to fast under auto).
#[test]
fn fast_forward_equals_the_fast_renderer() {
    let n = 24;
    let h = 1.0 / n as f64;
    let mut rng = Rng::new(777);
    let x = random_tau(&mut rng, n * n * n, 0.5);
    let density: Vec<f32> = x.iter().map(|t| (t / h) as f32).collect();
    let x32: Vec<f64> = density.iter().map(|&d| d as f64 * h).collect();
    let vol = Volume::from_density(n, n, n, h, density).unwrap();
    let dust = Dust::new(0.6, 0.6, 1.0).unwrap();
    let stars = [Star::new(DVec3::new(0.02, -0.01, 0.03), 1.0).unwrap()];
    let scene = Scene::new(&vol, dust, &stars).unwrap();
    let cam = Camera::new(ViewSpec::Front, &vol, None, Some(1)).unwrap();
    let mut cpu = CpuBackend::new();
    cpu.set_illumination(Illumination::Fast);
    let img = cpu.render(&scene, &cam).unwrap();
    let m = FrontModel::new(n, h, dust, &stars, Illumination::Fast).unwrap();
    let mine = m.forward(&x32).image;
    let (mut num, mut den) = (0.0, 0.0);
    for (a, b) in mine.iter().zip(&img.data) {
        num += (a - *b as f64).powi(2);
        den += (*b as f64).powi(2);
    }
    assert!((num / den).sqrt() < 1e-6);
}
