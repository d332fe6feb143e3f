//! The OpenCL adjoint (`kernels/adjoint.cl`) against the CPU `FrontModel`, the oracle
//! that tests/adjoint.rs checks against finite differences: image and gradient on
//! random volumes, float64 and float32 kernels, and bit-identical repeats.

mod common;

use glam::DVec3;
use nebula3d::model::dust::Dust;
use nebula3d::model::scene::Star;
use nebula3d::model::synth::Rng;
use nebula3d::render::adjoint::FrontModel;
use nebula3d::render::cpu::tau_field;
use nebula3d::render::{Illumination, Precision, relative_l2_of};

struct Case {
    name: &'static str,
    n: usize,
    g: f64,
    /// Star positions in units of the cube side, box centred on the origin.
    stars: Vec<DVec3>,
    /// Per-voxel optical depth drawn from [0, tau_max] (a fifth of the voxels empty).
    tau_max: f64,
    illumination: Illumination,
    /// Fast sweep: exact radius and step (None: the renderer's defaults).
    sweep: Option<(u32, u32)>,
}

fn cases() -> Vec<Case> {
    use Illumination::{Exact, Fast};
    let c = |name, n, g, stars: &[DVec3], tau_max, illumination, sweep| Case {
        name,
        n,
        g,
        stars: stars.to_vec(),
        tau_max,
        illumination,
        sweep,
    };
    let centre = [DVec3::ZERO];
    let inside = [DVec3::new(0.03, -0.05, 0.02)];
    let off = [DVec3::new(0.011, 0.023, -0.031)];
    let two = [DVec3::new(-0.2, 0.15, 0.1), DVec3::new(0.12, -0.07, -0.18)];
    let outside = [DVec3::new(0.8, 0.1, -0.05)];
    let s = Some((1, 2));
    vec![
        c("thin", 10, 0.6, &centre, 1e-3, Exact, None),
        c("moderate", 10, 0.6, &centre, 1.0, Exact, None),
        c("thick (to 14)", 10, 0.6, &centre, 14.0, Exact, None),
        c("star inside a voxel", 11, 0.6, &inside, 2.0, Exact, None),
        c("g = 0.99", 10, 0.99, &off, 1.0, Exact, None),
        c("g = -0.99", 10, -0.99, &off, 1.0, Exact, None),
        c("two stars", 12, 0.3, &two, 1.0, Exact, None),
        c("star outside the box", 10, 0.6, &outside, 1.0, Exact, None),
        c("fast, thin", 13, 0.6, &centre, 1e-3, Fast, s),
        c("fast, moderate", 13, 0.6, &inside, 1.0, Fast, s),
        c("fast, thick (to 14)", 14, 0.5, &inside, 14.0, Fast, s),
        c("fast, g = 0.99", 13, 0.99, &off, 1.0, Fast, s),
        c("fast, g = -0.99", 13, -0.99, &off, 1.0, Fast, s),
        c("fast, two stars", 14, 0.3, &two, 1.0, Fast, s),
        c("fast, star outside", 13, 0.6, &outside, 1.0, Fast, s),
        c("fast, defaults, 24³", 24, 0.6, &inside, 0.5, Fast, None),
    ]
}

fn model(case: &Case) -> FrontModel {
    let h = 1.0 / case.n as f64;
    let dust = Dust::new(0.6, case.g, 1.0).unwrap();
    let stars: Vec<Star> = case
        .stars
        .iter()
        .enumerate()
        .map(|(i, &p)| Star::new(p, 2.5 / (1 + i) as f64).unwrap())
        .collect();
    FrontModel::with_sweep(case.n, h, dust, &stars, case.illumination, case.sweep).unwrap()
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

fn rel(a: &[f64], b: &[f64]) -> f64 {
    relative_l2_of(a.iter().copied().zip(b.iter().copied()))
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Image and gradient against the CPU for every case, at `precision`; each case
/// twice on the device, which must agree bit for bit.
fn agree(precision: Precision, tolerance: f64) {
    let Some(mut cl) = common::opencl(precision) else {
        return;
    };
    let mut rng = Rng::new(0x2545f4914f6cdd1d);
    let (mut worst_image, mut worst_grad) = (0.0f64, 0.0f64);
    for case in cases() {
        let m = model(&case);
        let x = random_tau(&mut rng, m.len(), case.tau_max);
        let gw: Vec<f64> = (0..case.n * case.n).map(|_| rng.uniform() - 0.3).collect();
        let fwd = m.forward(&x);
        let grad = m.gradient(&x, &fwd, &gw);
        let mut dev = cl.front_upload(&m).unwrap();
        let (image, g) = cl.front_gradient(&mut dev, &x, &gw).unwrap();
        let forward_only = cl.front_forward(&mut dev, &x).unwrap();
        let (image2, g2) = cl.front_gradient(&mut dev, &x, &gw).unwrap();
        let (ei, eg) = (rel(&image, &fwd.image), rel(&g, &grad));
        eprintln!(
            "{precision} {}: image rel. L2 {ei:.2e}, gradient rel. L2 {eg:.2e}",
            case.name
        );
        assert!(
            ei < tolerance && eg < tolerance,
            "{precision} {}: image {ei:e}, gradient {eg:e} (tolerance {tolerance:e})",
            case.name
        );
        assert!(
            bits(&image) == bits(&image2) && bits(&g) == bits(&g2),
            "{precision} {}: two runs differ",
            case.name
        );
        assert_eq!(bits(&image), bits(&forward_only), "{}", case.name);
        worst_image = worst_image.max(ei);
        worst_grad = worst_grad.max(eg);
    }
    eprintln!("{precision}: worst image {worst_image:.2e}, worst gradient {worst_grad:.2e}");
}

/// The CPU `FrontModel` stores its illumination operator's segment lengths and
/// weights in float32 (`cpu::IlluminationOperator`), which puts it some 1e-8 from
/// float64 geometry; `float64_kernels_match_float64_geometry` checks the float64
/// kernels to 1e-9 against float64 geometry.
#[test]
fn float64_kernels_match_the_cpu_adjoint() {
    agree(Precision::F64, 1e-6);
}

/// The front view in float64 from `cpu::tau_field` (exact traversals or the sweep,
/// float64 throughout): the oracle for the float64 kernels' image.
fn image_f64(m: &FrontModel, x: &[f64]) -> Vec<f64> {
    let n = m.n;
    let nxy = n * n;
    let lit: Vec<Vec<f64>> = m
        .stars()
        .map(|(plan, s, s0)| {
            let tau = tau_field(plan, x, s);
            s0.iter().zip(&tau).map(|(a, t)| a * (-t).exp()).collect()
        })
        .collect();
    (0..nxy)
        .map(|p| {
            let (mut trans, mut sum) = (1.0, 0.0);
            for z in (0..n).rev() {
                let v = z * nxy + p;
                let l: f64 = lit.iter().map(|l| l[v]).sum();
                sum += trans * -(-x[v]).exp_m1() * l;
                trans *= (-x[v]).exp();
            }
            sum
        })
        .collect()
}

/// Float64 kernels against float64 geometry: the image against `image_f64` within
/// 1e-9 relative L2, and the gradient against the device's own forward pass along
/// random directions (central differences, Richardson-extrapolated) within 1e-7.
#[test]
fn float64_kernels_match_float64_geometry() {
    let Some(mut cl) = common::opencl(Precision::F64) else {
        return;
    };
    let mut rng = Rng::new(0x51ed2701);
    let (mut worst_image, mut worst_dir) = (0.0f64, 0.0f64);
    for case in cases() {
        let m = model(&case);
        let x = random_tau(&mut rng, m.len(), case.tau_max);
        let gw: Vec<f64> = (0..case.n * case.n).map(|_| rng.uniform() - 0.3).collect();
        let mut dev = cl.front_upload(&m).unwrap();
        let (image, grad) = cl.front_gradient(&mut dev, &x, &gw).unwrap();
        let ei = rel(&image, &image_f64(&m, &x));
        assert!(ei < 1e-9, "{}: image vs float64 geometry {ei:e}", case.name);
        worst_image = worst_image.max(ei);
        let mut e = |x: &[f64]| -> f64 {
            let img = cl.front_forward(&mut dev, x).unwrap();
            img.iter().zip(&gw).map(|(i, g)| i * g).sum()
        };
        for _ in 0..3 {
            // Relative directions keep x >= 0 at every step (empty voxels stay empty;
            // the comparison with the CPU covers them).
            let dir: Vec<f64> = x.iter().map(|&v| v * (rng.uniform() - 0.5)).collect();
            let mut central = |h: f64| {
                let xp: Vec<f64> = x.iter().zip(&dir).map(|(a, d)| a + h * d).collect();
                let xm: Vec<f64> = x.iter().zip(&dir).map(|(a, d)| a - h * d).collect();
                (e(&xp) - e(&xm)) / (2.0 * h)
            };
            let h = 1e-3;
            let fd = (4.0 * central(h / 2.0) - central(h)) / 3.0;
            let ad: f64 = grad.iter().zip(&dir).map(|(g, d)| g * d).sum();
            let scale: f64 = grad.iter().zip(&dir).map(|(g, d)| (g * d).abs()).sum();
            let r = (fd - ad).abs() / scale;
            assert!(
                r < 1e-7,
                "{}: directional derivative {ad:e} vs differences {fd:e} ({r:e} of Σ|g·d|)",
                case.name
            );
            worst_dir = worst_dir.max(r);
        }
    }
    eprintln!(
        "f64 vs float64 geometry: worst image {worst_image:.2e}, worst directional \
         derivative {worst_dir:.2e} of Σ|g·d|"
    );
}

#[test]
fn float32_kernels_match_the_cpu_adjoint() {
    // PoCL reaches 6e-7; the margin is for drivers with looser exp and expm1.
    agree(Precision::F32, 1e-5);
}

/// Luminosities far outside float32's range still give a finite float32 gradient
/// (the device holds sources and G scaled to at most 1), proportional to the
/// float64 one.
#[test]
fn float32_gradient_survives_extreme_scales() {
    let Some(mut cl) = common::opencl(Precision::F32) else {
        return;
    };
    let n = 8;
    let h = 1.0 / n as f64;
    let dust = Dust::new(0.6, 0.6, 1.0).unwrap();
    let stars = [Star::new(DVec3::new(0.02, 0.01, -0.03), 1e50).unwrap()];
    let m = FrontModel::new(n, h, dust, &stars, Illumination::Exact).unwrap();
    let mut rng = Rng::new(99);
    let x = random_tau(&mut rng, m.len(), 1.0);
    let gw: Vec<f64> = (0..n * n).map(|_| 1e-60 * (rng.uniform() - 0.3)).collect();
    let fwd = m.forward(&x);
    let grad = m.gradient(&x, &fwd, &gw);
    let mut dev = cl.front_upload(&m).unwrap();
    let (image, g) = cl.front_gradient(&mut dev, &x, &gw).unwrap();
    assert!(
        rel(&image, &fwd.image) < 1e-4,
        "{:e}",
        rel(&image, &fwd.image)
    );
    assert!(rel(&g, &grad) < 1e-4, "{:e}", rel(&g, &grad));
}

/// Bad inputs are refused with a message, not a crash.
#[test]
fn bad_inputs_are_refused() {
    let Some(mut cl) = common::opencl(Precision::F32) else {
        return;
    };
    let n = 4;
    let dust = Dust::new(0.6, 0.6, 1.0).unwrap();
    let stars = [Star::new(DVec3::ZERO, 1.0).unwrap()];
    let m = FrontModel::new(n, 0.25, dust, &stars, Illumination::Exact).unwrap();
    let mut dev = cl.front_upload(&m).unwrap();
    let x = vec![0.1; n * n * n];
    let short = cl.front_forward(&mut dev, &x[1..]).unwrap_err();
    assert!(format!("{short}").contains("optical depths"), "{short}");
    let mut nan = x.clone();
    nan[5] = f64::NAN;
    let e = cl.front_forward(&mut dev, &nan).unwrap_err();
    assert!(format!("{e}").contains("value 5"), "{e}");
    let mut negative = x.clone();
    negative[7] = -0.5;
    let e = cl.front_forward(&mut dev, &negative).unwrap_err();
    assert!(format!("{e}").contains("below 0"), "{e}");
    let e = cl.front_gradient(&mut dev, &x, &[1.0; 3]).unwrap_err();
    assert!(format!("{e}").contains("image gradient"), "{e}");
    // A zero G gives a zero gradient and the image.
    let (image, g) = cl.front_gradient(&mut dev, &x, &vec![0.0; n * n]).unwrap();
    assert!(g.iter().all(|&v| v == 0.0));
    assert!(image.iter().any(|&v| v > 0.0));
}
