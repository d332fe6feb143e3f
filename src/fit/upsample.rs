//! The step between levels: each voxel split into 8, then a 3D Gaussian, as the paper
//! does.

use glam::DVec3;

/// Splits every voxel into 8 and smooths with a 3D Gaussian (sigma in new voxels),
/// the paper's step between levels; for sizes that are not double, nearest voxel.
/// Voxels within `keep` new voxels of any of `stars` (grid units of the new level) keep their
/// split value: the star's light falls as 1/r², so smoothing the dust right next to it
/// changes the image far more than anywhere else (measured in docs/BENCHMARKS.md).
pub fn upsample(
    rho: &[f32],
    n_old: usize,
    n_new: usize,
    sigma: f64,
    stars: &[DVec3],
    keep: f64,
) -> Vec<f32> {
    let mut out = vec![0f32; n_new * n_new * n_new];
    for z in 0..n_new {
        for y in 0..n_new {
            for x in 0..n_new {
                let m =
                    |i: usize| ((i as f64 + 0.5) * n_old as f64 / n_new as f64).floor() as usize;
                out[(z * n_new + y) * n_new + x] = rho[(m(z) * n_old + m(y)) * n_old + m(x)];
            }
        }
    }
    if sigma <= 0.0 {
        return out;
    }
    let split = out.clone();
    let r = (3.0 * sigma).ceil() as isize;
    let k: Vec<f64> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let n = n_new as isize;
    for axis in 0..3 {
        let src = out.clone();
        for z in 0..n {
            for y in 0..n {
                for x in 0..n {
                    let (mut s, mut ws) = (0.0, 0.0);
                    for (j, kv) in k.iter().enumerate() {
                        let d = j as isize - r;
                        let (xx, yy, zz) = match axis {
                            0 => (x + d, y, z),
                            1 => (x, y + d, z),
                            _ => (x, y, z + d),
                        };
                        if xx < 0 || yy < 0 || zz < 0 || xx >= n || yy >= n || zz >= n {
                            continue;
                        }
                        s += kv * src[((zz * n + yy) * n + xx) as usize] as f64;
                        ws += kv;
                    }
                    out[((z * n + y) * n + x) as usize] = (s / ws) as f32;
                }
            }
        }
    }
    for z in 0..n_new {
        for y in 0..n_new {
            for x in 0..n_new {
                let c = DVec3::new(x as f64 + 0.5, y as f64 + 0.5, z as f64 + 0.5);
                if stars.iter().any(|&s| (c - s).length() <= keep) {
                    let i = (z * n_new + y) * n_new + x;
                    out[i] = split[i];
                }
            }
        }
    }
    out
}
