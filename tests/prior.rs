//! The prior written once (`fit::prior`) against its OpenCL twin (`kernels/prior.cl`,
//! the device line search's `prior_delta`): the same change of the prior sum for
//! every prior, on voxels at corners, edges, faces and inside, on both precisions.
//! (`fit::prior`'s unit tests check the value against the gradient and curvature by
//! finite differences, the local change against the difference of two sums, and
//! Powell's sum against the objective's value.)

mod common;

use glam::DVec3;
use nebula3d::fit::optimize::{Optimizer, Order, Prior, Problem, Rules};
use nebula3d::fit::prior;
use nebula3d::model::dust::Dust;
use nebula3d::model::scene::Star;
use nebula3d::render::Precision;

fn optimizer(n: usize) -> Optimizer {
    let rho = common::random_volume(n, n, n, 11, 0.5).density;
    let p = Problem {
        n,
        h: 1.0 / n as f64,
        dust: Dust::default(),
        stars: vec![Star::new(DVec3::ZERO, 1.0).unwrap()],
        target: vec![0.0; n * n],
        weight: vec![1.0; n * n],
    };
    Optimizer::new(p, rho, Order::Shells, 0.01, 1e-3).unwrap()
}

#[test]
fn the_device_prior_is_the_rust_prior() {
    let n = 6;
    let mut opt = optimizer(n);
    let kh = opt.problem.dust.kappa * opt.problem.h;
    let nn = n * n * n;
    // A corner, an edge, a face, the inside, the far corner; densities zero, the
    // voxel's own, above and far above.
    let voxels = [0usize, 3, 2 * n * n + 2 * n, nn / 2 + n / 2, 100, nn - 1];
    for (precision, tol) in [(Precision::F64, 1e-13), (Precision::F32, 2e-6)] {
        let Some(mut cl) = common::opencl(precision) else {
            return;
        };
        let mut worst = 0.0f64;
        for prior in [Prior::None, Prior::Smooth, Prior::Tv, Prior::Mass] {
            for weight in [0.0, 3.7] {
                opt.set_rules(Rules {
                    prior,
                    prior_weight: weight,
                    ..Rules::default()
                });
                let at: Vec<(u32, f64)> = voxels
                    .iter()
                    .flat_map(|&v| {
                        let r = opt.rho[v] as f64;
                        [0.0, r, 1.5 * r + 0.1, 40.0].map(|x| (v as u32, x as f32 as f64))
                    })
                    .collect();
                let options = opt.opencl_options(cl.is_double()).unwrap();
                let device = cl.prior_probe(&options, &opt.rho, &at).unwrap();
                for (&(v, x), d) in at.iter().zip(&device) {
                    let v = v as usize;
                    let rust =
                        prior::local_change(prior, weight, kh, n, v, x, |u| opt.rho[u] as f64);
                    // The size of the terms summed: λ (kh x)² over six neighbours.
                    let scale = weight * (1.0 + 6.0 * kh * kh * x * x + 6.0 * kh * x);
                    let e = (d - rust).abs() / scale.max(1e-300);
                    worst = worst.max(e);
                    assert!(
                        (d - rust).abs() <= tol * scale,
                        "{precision} {prior} λ {weight} v {v} x {x}: device {d} rust {rust}"
                    );
                    if weight == 0.0 || prior == Prior::None {
                        assert_eq!(*d, 0.0);
                    }
                }
            }
        }
        eprintln!("{precision}: worst |device - rust| / term size {worst:.2e}");
    }
}
