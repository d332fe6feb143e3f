//! The fast illumination's error against the exact one as a function of resolution
//! and optical depth, and what `--illumination auto` makes of it (issue 25): per bench
//! volume (`render::cases`) scaled to a fraction of its optical depth, the front
//! view's relative L2 (full CPU renders), `render::auto`'s estimate, its choice, and
//! the times of the two renders and of the estimate.
//!
//!     cargo run --release --example illumination_auto -- 64,128 0.01,0.1,1

use nebula3d::model::scene::{Camera, Scene, ViewSpec};
use nebula3d::render::cpu::CpuBackend;
use nebula3d::render::{Backend, Illumination, Plan, auto, relative_l2};
use std::time::Instant;

fn list<T: std::str::FromStr>(s: Option<String>, default: &str) -> Vec<T> {
    s.unwrap_or_else(|| default.into())
        .split(',')
        .filter_map(|v| v.parse().ok())
        .collect()
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let sizes: Vec<usize> = list(args.next(), "64");
    let scales: Vec<f64> = list(args.next(), "0.01,0.1,1");
    let mut cpu = CpuBackend::new();
    println!(
        "| n | volume | optical depth × | front rel. L2, fast vs exact | estimate | auto | exact ms | fast ms | estimate ms |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for &n in &sizes {
        for case in nebula3d::render::cases::illumination_cases(n)? {
            for &f in &scales {
                let mut vol = case.volume.clone();
                vol.density.iter_mut().for_each(|d| *d *= f as f32);
                let scene = Scene::new(&vol, case.dust, &case.stars)?;
                let cam = Camera::new(ViewSpec::Front, &vol, None, None)?;
                let mut time = |ill| -> anyhow::Result<_> {
                    cpu.set_illumination(ill);
                    let t0 = Instant::now();
                    let img = cpu.render(&scene, &cam)?;
                    Ok((img, t0.elapsed().as_secs_f64() * 1e3))
                };
                let (e, te) = time(Illumination::Exact)?;
                let (fa, tf) = time(Illumination::Fast)?;
                let t0 = Instant::now();
                let c = auto::choose(&scene, &cam);
                let ta = t0.elapsed().as_secs_f64() * 1e3;
                let plan = Plan::new(&scene, &cam, true);
                let est = if c.how.starts_with("estimated") {
                    c.estimate
                } else {
                    auto::fast_error(&plan, &vol.density)
                };
                println!(
                    "| {n}³ | {} | {f} | {:.2e} | {est:.2e} | {} | {te:.0} | {tf:.0} | {ta:.0} |",
                    case.name,
                    relative_l2(&fa, &e),
                    c.illumination,
                );
            }
        }
    }
    Ok(())
}
