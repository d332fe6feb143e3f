//! Several illuminating stars in the fit (issue 22), and one-star runs pinned to the
//! numbers they gave before stars became a list.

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
const POWELL_PIN: [u64; 8] = [0x3ff56a32589e5479, 0x403df8aa776bc000, 0x0000000000000000, 0x3f50624de0000000, 0x0000000000000000, 0x3f90873800000000, 0x3f50624de0000000, 0x3ff3b30da0000000];
const GRADIENT_PIN: [u64; 8] = [0x3ec8fe0e696adf64, 0x405a372031b728db, 0x0000000000000000, 0x3fafb11580000000, 0x3eef5e81c0000000, 0x3f60fd3a00000000, 0x3f5aa8c340000000, 0x3ff4317960000000];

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
        assert_eq!(got.to_bits(), want, "Powell value {i}: {got:e} vs {:e}", f64::from_bits(want));
    }
    for (i, (got, &want)) in gradient.iter().zip(&GRADIENT_PIN).enumerate() {
        let want = f64::from_bits(want);
        assert!(
            (got - want).abs() <= 1e-12 * want.abs().max(1e-300),
            "gradient value {i}: {got:e} vs {want:e}"
        );
    }
}
