use glam::DVec3;
use nebula3d::model::dust::Dust;
use nebula3d::model::scene::Star;
use nebula3d::render::Illumination;
use nebula3d::render::adjoint::FrontModel;
use std::time::Instant;
fn main() {
    let n: usize = std::env::args().nth(1).unwrap().parse().unwrap();
    let fast = std::env::args().nth(2).unwrap() == "fast";
    let h = 1.0 / n as f64;
    let dust = Dust::new(0.6, 0.6, 1.0).unwrap();
    let star = Star::new(DVec3::ZERO, 1.0).unwrap();
    let m = FrontModel::new(
        n,
        h,
        dust,
        &[star],
        if fast {
            Illumination::Fast
        } else {
            Illumination::Exact
        },
    )
    .unwrap();
    let x: Vec<f64> = (0..n * n * n)
        .map(|i| ((i * 7919) % 1000) as f64 * 1e-4)
        .collect();
    let g: Vec<f64> = vec![1.0; n * n];
    for _ in 0..2 {
        let t = Instant::now();
        let f = m.forward(&x);
        let t1 = t.elapsed().as_secs_f64();
        let (gr, _) = m.gradient_and_curvature(&x, &f, &g, Some(&g));
        let t2 = t.elapsed().as_secs_f64();
        println!(
            "n={n} fast={fast} forward {:.1} ms, forward+gradient {:.1} ms ({})",
            t1 * 1e3,
            t2 * 1e3,
            gr[0]
        );
    }
}
