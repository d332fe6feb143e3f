//! Prints the sheet and runaway numbers (`fit::quality::Plausibility`) of volumes:
//! nebula3d volume files (`volume.h5`) or truth files with a `density` (z, y, x)
//! dataset (../shared/frames/*_truth.h5, cube side 1, kappa 1).
//!
//!     cargo run --release --example plausibility -- ngc7023-out/volume.h5 ../shared/frames/*_truth.h5

use nebula3d::fit::quality::Plausibility;
use nebula3d::model::volume::Volume;
use std::path::Path;

fn load(path: &Path) -> anyhow::Result<(Volume, f64)> {
    // kind:NAME:N:SEED, a volume of the project's generator (model::nebulae).
    if let Some(k) = path.to_str().and_then(|s| s.strip_prefix("kind:")) {
        let parts: Vec<&str> = k.split(':').collect();
        let n: usize = parts[1].parse()?;
        let v = nebula3d::model::nebulae::kind(parts[0], n, parts[2].parse()?, 1.0)?;
        return Ok((v, 1.0 / n as f64));
    }
    if let Ok(vf) = nebula3d::io::volume::VolumeFile::read(path) {
        let kh = vf.dust.kappa * vf.volume.voxel_size;
        return Ok((vf.volume, kh));
    }
    let f = nebula3d::io::h5::open(path)?;
    let d = f.dataset("density")?;
    let shape = d.shape();
    let rho: Vec<f32> = d.read_raw::<f64>()?.iter().map(|&v| v as f32).collect();
    let (nz, ny, nx) = (shape[0], shape[1], shape[2]);
    let h = 1.0 / nx as f64;
    Ok((Volume::from_density(nx, ny, nz, h, rho)?, h))
}

fn main() -> anyhow::Result<()> {
    println!(
        "| volume | n | sheet ratio | plane | runaway ratio | densest voxel tau | at | col median | col mean | max nb26 |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for a in std::env::args().skip(1) {
        let (v, kh) = load(Path::new(&a))?;
        let p = Plausibility::of(&v, kh);
        let [x, y, z] = p.runaway_voxel;
        let (nx, ny, nz) = (v.nx, v.ny, v.nz);
        let peak = v.at(x, y, z) as f64;
        let mut col: Vec<f64> = (0..nz).map(|k| v.at(x, y, k) as f64).collect();
        let mean = col.iter().sum::<f64>() / nz as f64;
        col.sort_by(f64::total_cmp);
        let med = 0.5 * (col[(nz - 1) / 2] + col[nz / 2]);
        let mut nb = 0.0f64;
        for dz in -1i64..=1 {
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (a, b, c) = (x as i64 + dx, y as i64 + dy, z as i64 + dz);
                    if (dx, dy, dz) != (0, 0, 0)
                        && a >= 0
                        && b >= 0
                        && c >= 0
                        && (a as usize) < nx
                        && (b as usize) < ny
                        && (c as usize) < nz
                    {
                        nb = nb.max(v.at(a as usize, b as usize, c as usize) as f64);
                    }
                }
            }
        }
        println!(
            "| {a} | {} | {:.2} | {} | {:.2} | {:.3} | {:?} | {:.1} | {:.1} | {:.2} |",
            v.nx,
            p.sheet_ratio,
            p.sheet_plane,
            p.runaway_ratio,
            p.runaway_tau,
            p.runaway_voxel,
            peak / med,
            peak / mean,
            peak / nb
        );
    }
    Ok(())
}
