//! The optimizer on problems whose answer is known.

mod common;

use glam::DVec3;
use nebula3d::fit::optimize::{Optimizer, Order, Problem, Rules};
use nebula3d::model::dust::Dust;
use nebula3d::model::scene::{Camera, Scene, Star, ViewSpec};
use nebula3d::model::synth;
use nebula3d::render::Backend;
use nebula3d::render::Precision;
use nebula3d::render::cpu::CpuBackend;
use nebula3d::render::opencl::OpenClBackend;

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
        stars: vec![star],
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
        let s = opt.sweep(None);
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
            // The order's effect on convergence, far below this image's noise: no rule
            // against unseen dust, which settles differences smaller than the noise.
            opt.set_rules(Rules {
                tie: 0.0,
                ..Rules::default()
            });
            let mut e = vec![];
            for _ in 0..3 {
                opt.sweep(None);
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

#[test]
fn independent_runs_cover_the_order() {
    let p = own_image_problem(if std::env::var("NEB_N").is_ok() {
        64
    } else {
        32
    });
    let n = p.n;
    let opt = Optimizer::new(p, vec![1e-3; n * n * n], Order::Shells, 1e-3, 1e-3).unwrap();
    let runs = opt.independent_runs();
    assert_eq!(*runs.first().unwrap(), 0);
    assert_eq!(*runs.last().unwrap(), n * n * n);
    let lens: Vec<usize> = runs.windows(2).map(|w| w[1] - w[0]).collect();
    let mean = lens.iter().sum::<usize>() as f64 / lens.len() as f64;
    eprintln!(
        "{} runs, mean length {mean:.1}, longest {}",
        lens.len(),
        lens.iter().max().unwrap()
    );
}

#[test]
fn parallel_runs_equal_the_sequential_sweep_bit_for_bit() {
    let p = image_problem(20, 2.0);
    let n = p.n;
    let mut a =
        Optimizer::new(p.clone(), vec![1e-3; n * n * n], Order::Shells, 1e-3, 3e-3).unwrap();
    let mut b = Optimizer::new(p, vec![1e-3; n * n * n], Order::Shells, 1e-3, 3e-3).unwrap();
    for _ in 0..2 {
        a.sweep(None);
        b.sweep_in_order();
    }
    assert!(
        a.rho
            .iter()
            .zip(&b.rho)
            .all(|(x, y)| x.to_bits() == y.to_bits())
    );
    assert_eq!(a.err().to_bits(), b.err().to_bits());
}

/// The OpenCL device (see `common::opencl`) and two optimizers on the same thick
/// nebula, one for the CPU and one for the device.
fn cpu_and_device(precision: Precision) -> Option<(OpenClBackend, Optimizer, Optimizer)> {
    let cl = common::opencl(precision)?;
    let p = image_problem(16, 2.0);
    let n = p.n;
    let cpu = Optimizer::new(p.clone(), vec![1e-3; n * n * n], Order::Shells, 1e-3, 3e-3).unwrap();
    let dev = Optimizer::new(p, vec![1e-3; n * n * n], Order::Shells, 1e-3, 3e-3).unwrap();
    Some((cl, cpu, dev))
}

#[test]
fn opencl_sweeps_match_the_cpu_reference() {
    let Some((mut cl, mut cpu, mut dev)) = cpu_and_device(Precision::F64) else {
        return;
    };
    for sweep in 0..3 {
        let a = cpu.sweep(None);
        let b = dev.sweep_opencl(&mut cl, None).unwrap();
        assert!(b.drift < 1e-5, "device bookkeeping drifted by {}", b.drift);
        let (mut num, mut den) = (0.0, 0.0);
        for (x, y) in cpu.rho.iter().zip(&dev.rho) {
            num += ((x - y) as f64).powi(2);
            den += (*x as f64).powi(2);
        }
        let rel = (num / den).sqrt();
        eprintln!(
            "sweep {sweep}: cpu err {:.6e} ({} evals), opencl err {:.6e} ({} evals), density rel L2 {rel:.2e}",
            a.err_after, a.evaluations, b.err_after, b.evaluations
        );
        assert!(rel < 1e-4, "densities differ by {rel}");
        assert!(
            (a.err_after - b.err_after).abs() <= 1e-4 * a.err_after.max(1e-30) + 1e-12,
            "{} vs {}",
            a.err_after,
            b.err_after
        );
    }
}

#[test]
fn opencl_float32_sweeps_fit_as_well() {
    let Some((mut cl, mut cpu, mut dev)) = cpu_and_device(Precision::F32) else {
        return;
    };
    for _ in 0..3 {
        cpu.sweep(None);
        let b = dev.sweep_opencl(&mut cl, None).unwrap();
        assert!(
            b.drift < 1e-4,
            "float32 device bookkeeping drifted by {}",
            b.drift
        );
    }
    eprintln!(
        "relative rms: cpu {:.3e}, opencl f32 {:.3e}",
        cpu.relative_rms(),
        dev.relative_rms()
    );
    // float32 rounds the state, so the path differs; the fit must be as good to 1e-3.
    assert!(
        dev.relative_rms() < cpu.relative_rms() + 1e-3,
        "{} vs {}",
        dev.relative_rms(),
        cpu.relative_rms()
    );
}

#[test]
#[ignore]
fn time_parallel_against_sequential() {
    let p = image_problem(64, 1.0);
    let n = p.n;
    let mut a =
        Optimizer::new(p.clone(), vec![1e-3; n * n * n], Order::Shells, 1e-3, 3e-3).unwrap();
    let mut b = Optimizer::new(p, vec![1e-3; n * n * n], Order::Shells, 1e-3, 3e-3).unwrap();
    for _ in 0..2 {
        let t0 = std::time::Instant::now();
        a.sweep(None);
        let ta = t0.elapsed().as_secs_f64();
        let t0 = std::time::Instant::now();
        b.sweep_in_order();
        let tb = t0.elapsed().as_secs_f64();
        eprintln!("parallel runs {ta:.3}s, in order {tb:.3}s");
    }
}
