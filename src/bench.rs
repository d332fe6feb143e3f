//! `nebula3d bench render`: times the forward model on both backends, front and side
//! views, cubes of several sizes; medians of several runs. Not a test.

use crate::cli::Reporter;
use crate::dust::Dust;
use crate::render::cpu::column_to;
use crate::render::{Backend, BackendChoice, Precision, open_backend};
use crate::scene::{Camera, Scene, Star, ViewSpec};
use crate::synth;
use crate::volume::Volume;
use anyhow::{Result, bail};
use glam::DVec3;
use rayon::prelude::*;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Voxels visited by the star-to-voxel traversals (cells crossed + 1 per voxel).
fn traversal_cells(v: &Volume, star_grid: DVec3) -> u64 {
    let mut total = 0u64;
    for z in 0..v.nz {
        for y in 0..v.ny {
            for x in 0..v.nx {
                let c = [x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5];
                let mut cells = 1u64;
                for a in 0..3 {
                    cells += (c[a].floor() - star_grid[a].floor()).abs() as u64;
                }
                total += cells;
            }
        }
    }
    total
}

/// The floor the issue asks us to compare with: one bare pass over every voxel's
/// traversal from the star (sum of densities, no physics), on the CPU.
fn bare_traversal_pass(v: &Volume, star_grid: DVec3) -> f64 {
    let n = [v.nx, v.ny, v.nz];
    let t0 = Instant::now();
    let s: f64 = (0..v.len())
        .into_par_iter()
        .map(|i| {
            let (x, y, z) = (i % v.nx, (i / v.nx) % v.ny, i / (v.nx * v.ny));
            let c = DVec3::new(x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5);
            column_to(&v.density, n, star_grid, c - star_grid)
        })
        .sum();
    std::hint::black_box(s);
    t0.elapsed().as_secs_f64()
}

pub fn render(
    sizes: &[usize],
    runs: usize,
    backends: &str,
    device: Option<usize>,
    rep: &Reporter,
) -> Result<()> {
    if runs == 0 {
        bail!("--runs must be at least 1");
    }
    let choices: Vec<BackendChoice> = match backends {
        "both" => vec![BackendChoice::Cpu, BackendChoice::Opencl],
        "cpu" => vec![BackendChoice::Cpu],
        "opencl" => vec![BackendChoice::Opencl],
        other => bail!("--backends '{other}' is not cpu, opencl or both"),
    };
    let mut opened: Vec<Box<dyn Backend>> = Vec::new();
    for c in choices {
        match open_backend(c, device, Precision::F32) {
            Ok((b, _)) => opened.push(b),
            Err(e) => rep.say(format!("skipping {c:?}: {e:#}")),
        }
    }
    println!(
        "| n | backend | view | median ms | min ms | traversal cells (M) | ns/cell | bare pass ms | ratio |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let dust = Dust::default();
    for &n in sizes {
        let volume = synth::nebula(n, n, n, 1, 1.0, dust.kappa)?;
        let stars = [Star::new(DVec3::ZERO, 1.0)?];
        let scene = Scene::new(&volume, dust, &stars)?;
        let sg = volume.to_grid(stars[0].position);
        let cells = traversal_cells(&volume, sg) + (n * n * n) as u64;
        let bare = median(
            (0..runs.min(3))
                .map(|_| bare_traversal_pass(&volume, sg))
                .collect(),
        );
        for backend in opened.iter_mut() {
            for view in [ViewSpec::Front, ViewSpec::Side] {
                let cam = Camera::new(view, &volume, None, None)?;
                backend.render(&scene, &cam)?; // warm-up: kernel build, caches
                let times: Vec<f64> = (0..runs)
                    .map(|_| {
                        let t0 = Instant::now();
                        let img = backend.render(&scene, &cam);
                        let dt = t0.elapsed().as_secs_f64();
                        img.map(|_| dt)
                    })
                    .collect::<Result<_>>()?;
                let min = times.iter().copied().fold(f64::INFINITY, f64::min);
                let med = median(times);
                println!(
                    "| {n}³ | {} | {view} | {:.2} | {:.2} | {:.1} | {:.2} | {:.2} | {:.2} |",
                    backend.describe(),
                    med * 1e3,
                    min * 1e3,
                    cells as f64 / 1e6,
                    med * 1e9 / cells as f64,
                    bare * 1e3,
                    med / bare
                );
            }
        }
    }
    Ok(())
}
