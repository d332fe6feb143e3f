//! The optimizer on problems whose answer is known.

use glam::DVec3;
use nebula3d::dust::Dust;
use nebula3d::optimize::{Optimizer, Order, Problem};
use nebula3d::render::Backend;
use nebula3d::render::cpu::CpuBackend;
use nebula3d::scene::{Camera, Scene, Star, ViewSpec};
use nebula3d::synth;

fn own_image_problem(n: usize) -> Problem {
    image_problem(n, 1.0)
}

/// The front view of a synthetic nebula of mean optical depth `tau` from the star.
fn image_problem(n: usize, tau: f64) -> Problem {
    let truth = synth::nebula(n, n, n, 3, tau, 1.0).unwrap();
    let dust = Dust::default();
    let star = Star::new(DVec3::ZERO, 1.0).unwrap();
    let scene = Scene::new(&truth, dust, std::slice::from_ref(&star)).unwrap();
    let cam = Camera::new(ViewSpec::Front, &truth, None, Some(1)).unwrap();
    let img = CpuBackend::new().render(&scene, &cam).unwrap();
    let sigma = 1e-3 * img.max() as f64;
    Problem {
        n,
        h: truth.voxel_size,
        dust,
        star,
        target: img.data.iter().map(|&v| v as f64).collect(),
        weight: vec![1.0 / (sigma * sigma); n * n],
    }
}

#[test]
fn round_trip_reaches_one_percent_and_bookkeeping_matches_full_renders() {
    let p = own_image_problem(16);
    let n = p.n;
    let step = 1e-3 / (p.dust.kappa * 1.0);
    let mut opt =
        Optimizer::new(p, vec![step as f32; n * n * n], Order::Shells, step, 1e-3).unwrap();
    let mut cpu = CpuBackend::new();
    for sweep in 0..40 {
        let (s, _) = opt.sweep(0, None);
        let check = opt.check_against(&mut cpu).unwrap();
        eprintln!(
            "sweep {sweep}: err {:.4e} -> {:.4e}, rel rms {:.4e}, drift {:.2e}, full-render check {:.2e}, {} evals, {:.2}s",
            s.err_before,
            s.err_after,
            opt.relative_rms(),
            s.drift,
            check,
            s.evaluations,
            s.seconds
        );
        assert!(s.drift < 1e-5, "bookkeeping drifted by {}", s.drift);
        assert!(check < 1e-5, "state differs from a full render by {check}");
        if opt.relative_rms() < 0.005 {
            break;
        }
    }
    assert!(opt.relative_rms() < 0.01, "rel rms {}", opt.relative_rms());
}

#[test]
fn shells_beat_scanline_after_the_same_sweeps() {
    // An optically thick nebula: dust near the star shadows the rest, which is what
    // punishes fitting outer voxels before inner ones.
    for n in [16, 24] {
        let mut errs = vec![];
        for order in [Order::Shells, Order::Scanline] {
            let p = image_problem(n, 4.0);
            let step = 1e-3;
            let mut opt =
                Optimizer::new(p, vec![step as f32; n * n * n], order, step, 3e-3).unwrap();
            let mut e = vec![];
            for _ in 0..3 {
                opt.sweep(0, None);
                e.push(opt.err());
            }
            errs.push(e);
        }
        eprintln!("n {n}: shells {:?}, scanline {:?}", errs[0], errs[1]);
        for (k, (sh, sc)) in errs[0].iter().zip(&errs[1]).enumerate() {
            assert!(
                sh < sc,
                "n {n} after {} sweeps: shells {sh} vs scanline {sc}",
                k + 1
            );
        }
    }
}
