//! The sky: a constant (SExtractor's clipped mode of the source-free pixels), a
//! plane, or a mesh of such modes interpolated bilinearly (as SExtractor and
//! photutils' Background2D do), for frames with gradients.

use super::stats::{box_mean, clipped_stats, mode, solve3};
use anyhow::{Result, anyhow};
use rayon::prelude::*;

/// Sky model subtracted from the frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Background {
    /// A mesh where the frame shows a significant gradient, else a constant.
    Auto,
    /// A constant: the sigma-clipped mode of the pixels outside every source.
    Constant,
    /// A plane fitted to the modes of source-free mesh boxes.
    Plane,
    /// Modes of source-free mesh boxes, interpolated bilinearly.
    Mesh,
    /// The frame is already background-subtracted.
    None,
}

crate::keywords!(Background {
    Auto => "auto",
    Constant => "constant",
    Plane => "plane",
    Mesh => "mesh",
    None => "none",
});

/// The sky that was subtracted.
#[derive(Debug, Clone)]
pub struct Sky {
    /// Mean level subtracted (frame units).
    pub level: f64,
    pub sigma: f64,
    /// Per-pixel model subtracted.
    pub model: Vec<f32>,
    /// The model used (Auto resolved).
    pub kind: Background,
    /// Pixels free of every source (the nebula included), as far as the sky saw.
    pub free: Vec<bool>,
}

/// Sky level and noise of `data` (NaN and `exclude` ignored): sigma-clipped mode,
/// first of all pixels, then again with every source (the nebula included) masked by
/// a smoothed threshold and dilation, so extended nebulosity does not raise the sky.
pub fn sky_level(
    data: &[f32],
    exclude: &[bool],
    w: usize,
    h: usize,
) -> Result<(f64, f64, Vec<bool>)> {
    let valid: Vec<f32> = data
        .iter()
        .zip(exclude)
        .map(|(&v, &e)| if e { f32::NAN } else { v })
        .collect();
    // Sources at two scales: compact (5×5 box) and faint extended wings (13×13 box),
    // each above 4 sigma of its smoothed noise (rarely reached by noise alone, which
    // would bias the sky low), then dilated; iterated so the threshold rests on the
    // cleaner sky. (The first statistics and the two smoothings at once.)
    let (first, (small, large)) = rayon::join(
        || clipped_stats(&mut valid.clone()),
        || rayon::join(|| box_mean(&valid, w, h, 2), || box_mean(&valid, w, h, 6)),
    );
    let (m1, med1, s1) = first.ok_or_else(|| anyhow!("no valid pixel"))?;
    let mut sky1 = mode(m1, med1, s1);
    let mut s_now = s1;
    let mut is_source = vec![false; w * h];
    let free_of = |is_source: &[bool]| -> Vec<f32> {
        valid
            .iter()
            .zip(is_source)
            .filter(|(v, s)| v.is_finite() && !**s)
            .map(|(v, _)| *v)
            .collect()
    };
    // The statistics of the last round's free pixels (the final ones when the
    // rounds ran to the end) and how many they were.
    let mut last = None;
    for _ in 0..2 {
        last = None;
        let (t_small, t_large) = (sky1 + 4.0 * s_now / 5.0, sky1 + 4.0 * s_now / 13.0);
        let source: Vec<f32> = small
            .iter()
            .zip(&large)
            .map(|(&a, &b)| {
                if (a.is_finite() && a as f64 > t_small) || (b.is_finite() && b as f64 > t_large) {
                    1.0
                } else {
                    0.0
                }
            })
            .collect();
        let grown = box_mean(&source, w, h, 6);
        is_source = grown.iter().map(|&v| v > 0.0).collect();
        let mut free = free_of(&is_source);
        if free.len() < 16 {
            break;
        }
        let (m, med, sd) = clipped_stats(&mut free).expect("non-empty");
        sky1 = mode(m, med, sd);
        s_now = sd;
        last = Some((free.len(), (m, med, sd)));
    }
    let n_free = match last {
        Some((n, _)) => n,
        None => valid
            .iter()
            .zip(&is_source)
            .filter(|(v, s)| v.is_finite() && !**s)
            .count(),
    };
    let n_valid = valid.iter().filter(|v| v.is_finite()).count();
    // A frame filled by the nebula leaves few source-free pixels; they are still the
    // best sky there is (a threshold on their share would make the estimate jump).
    let (mean, median, std) = if n_free >= (n_valid / 200).max(16) {
        match last {
            Some((_, st)) => st,
            None => clipped_stats(&mut free_of(&is_source)).expect("non-empty"),
        }
    } else {
        (m1, med1, s1)
    };
    // Where sources (a crowded field, a nebula filling the frame) leave few free
    // pixels, their scatter is polluted: the noise then comes from differences of
    // neighbouring pixels, which smooth structure does not raise.
    let std = if n_free < (n_valid / 20).max(500) {
        let d = diff_sigma(&valid, w, h);
        if d > 0.0 { d.min(std) } else { std }
    } else {
        std
    };
    Ok((mode(mean, median, std), std, is_source))
}

/// Robust noise from differences of horizontally adjacent pixels (MAD / sqrt 2).
pub fn diff_sigma(data: &[f32], w: usize, h: usize) -> f64 {
    let mut d: Vec<f32> = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w.saturating_sub(1) {
            let (a, b) = (data[y * w + x], data[y * w + x + 1]);
            if a.is_finite() && b.is_finite() {
                d.push(a - b);
            }
        }
    }
    super::stats::mad_sigma(&d) / std::f64::consts::SQRT_2
}

/// A mesh node: centre x, centre y, value (NaN when undefined), free pixels.
type Node = (f64, f64, f64, usize);

/// Modes of the source-free pixels in boxes of `b` pixels: (centre x, centre y,
/// value or NaN, free pixels).
/// With `prev` (an earlier model) the mode is taken of the data minus that model and
/// the model's value at the box centre added back, so a box whose free pixels lie
/// to one side of it does not tilt its node along a gradient.
fn mesh_nodes(
    data: &[f32],
    skip: &[bool],
    w: usize,
    h: usize,
    b: usize,
    prev: Option<&[f32]>,
) -> (usize, usize, Vec<Node>) {
    let (nx, ny) = (w.div_ceil(b).max(1), h.div_ceil(b).max(1));
    // Each box on its own (in parallel), in order.
    let nodes: Vec<Node> = (0..nx * ny)
        .into_par_iter()
        .map(|k| {
            let (bx, by) = (k % nx, k / nx);
            let (xa, xb) = (bx * b, ((bx + 1) * b).min(w));
            let (ya, yb) = (by * b, ((by + 1) * b).min(h));
            let mut v = vec![];
            for y in ya..yb {
                for x in xa..xb {
                    let i = y * w + x;
                    if !skip[i] && data[i].is_finite() {
                        v.push(data[i] - prev.map_or(0.0, |p| p[i]));
                    }
                }
            }
            let area = (xb - xa) * (yb - ya);
            let cx = (xa + xb) as f64 / 2.0 - 0.5;
            let cy = (ya + yb) as f64 / 2.0 - 0.5;
            let k = v.len();
            let at_centre = prev.map_or(0.0, |p| {
                let (xc, yc) = ((xa + xb) / 2, (ya + yb) / 2);
                p[yc.min(h - 1) * w + xc.min(w - 1)] as f64
            });
            let val = if k >= 50 && k * 10 >= area * 3 {
                clipped_stats(&mut v)
                    .map(|(m, md, sd)| mode(m, md, sd) + at_centre)
                    .unwrap_or(f64::NAN)
            } else {
                f64::NAN
            };
            (cx, cy, val, k)
        })
        .collect();
    (nx, ny, nodes)
}

/// A smooth surface (quadratic where there are enough nodes, else a plane, else a
/// level) fitted to the defined node values on the node grid.
fn surface(nx: usize, ny: usize, v: &[f64]) -> Option<Vec<f64>> {
    let pts: Vec<(f64, f64, f64)> = (0..v.len())
        .filter(|&i| v[i].is_finite())
        .map(|i| {
            (
                (i % nx) as f64 / nx as f64 - 0.5,
                (i / nx) as f64 / ny as f64 - 0.5,
                v[i],
            )
        })
        .collect();
    let terms = if pts.len() >= 12 {
        6
    } else if pts.len() >= 4 {
        3
    } else if !pts.is_empty() {
        1
    } else {
        return None;
    };
    let basis = |x: f64, y: f64| [1.0, x, y, x * x, x * y, y * y];
    let mut a = vec![0.0; terms * terms];
    let mut b = vec![0.0; terms];
    for &(x, y, z) in &pts {
        let r = basis(x, y);
        for i in 0..terms {
            for j in 0..terms {
                a[i * terms + j] += r[i] * r[j];
            }
            b[i] += r[i] * z;
        }
    }
    let c = super::stats::solve_linear(a, b)?;
    Some(
        (0..v.len())
            .map(|i| {
                let r = basis(
                    (i % nx) as f64 / nx as f64 - 0.5,
                    (i / nx) as f64 / ny as f64 - 0.5,
                );
                (0..terms).map(|k| c[k] * r[k]).sum()
            })
            .collect(),
    )
}

/// Drops nodes raised by sources (more than `tol` and three residual rms above a
/// smooth surface through the nodes, repeatedly), then fills every undefined node
/// from that surface.
fn repair(nx: usize, ny: usize, v: &mut [f64], tol: f64) -> bool {
    for _ in 0..5 {
        let Some(s) = surface(nx, ny, v) else {
            return false;
        };
        let res: Vec<f64> = (0..v.len())
            .filter(|&i| v[i].is_finite())
            .map(|i| v[i] - s[i])
            .collect();
        let rms = (res.iter().map(|r| r * r).sum::<f64>() / res.len().max(1) as f64).sqrt();
        let cut = tol.max(3.0 * rms);
        let mut dropped = false;
        for i in 0..v.len() {
            if v[i].is_finite() && v[i] - s[i] > cut {
                v[i] = f64::NAN;
                dropped = true;
            }
        }
        if !dropped {
            break;
        }
    }
    let Some(s) = surface(nx, ny, v) else {
        return false;
    };
    for i in 0..v.len() {
        if !v[i].is_finite() {
            v[i] = s[i];
        }
    }
    true
}

/// Bilinear interpolation between node centres, linear extrapolation beyond them.
fn interpolate(nx: usize, ny: usize, b: usize, v: &[f64], w: usize, h: usize) -> Vec<f32> {
    let mut out = vec![0f32; w * h];
    let centre = |k: usize, n: usize, len: usize| {
        ((k * b + ((k + 1) * b).min(len)) as f64 / 2.0 - 0.5).min(n as f64)
    };
    let cxs: Vec<f64> = (0..nx).map(|k| centre(k, w, w)).collect();
    let cys: Vec<f64> = (0..ny).map(|k| centre(k, h, h)).collect();
    let locate = |c: &[f64], p: f64| -> (usize, usize, f64) {
        if c.len() == 1 {
            return (0, 0, 0.0);
        }
        let mut k = 0;
        while k + 2 < c.len() && p > c[k + 1] {
            k += 1;
        }
        (k, k + 1, (p - c[k]) / (c[k + 1] - c[k]))
    };
    for y in 0..h {
        let (y0, y1, ty) = locate(&cys, y as f64);
        for x in 0..w {
            let (x0, x1, tx) = locate(&cxs, x as f64);
            let g = |a: usize, b: usize| v[b * nx + a];
            let top = g(x0, y0) * (1.0 - tx) + g(x1, y0) * tx;
            let bot = g(x0, y1) * (1.0 - tx) + g(x1, y1) * tx;
            out[y * w + x] = (top * (1.0 - ty) + bot * ty) as f32;
        }
    }
    out
}

/// Mesh box side for a frame: a sixth of the shorter side, 24 to 128 pixels.
pub fn mesh_box(w: usize, h: usize) -> usize {
    (w.min(h) / 6).clamp(24, 128)
}

/// Plane a + b x + c y fitted to the mesh nodes.
fn plane_from(nodes: &[Node], fallback: f64) -> [f64; 3] {
    let mut a = [[0f64; 3]; 3];
    let mut b = [0f64; 3];
    let mut k = 0;
    for &(x, y, z, _) in nodes.iter().filter(|n| n.2.is_finite()) {
        let r = [1.0, x, y];
        for i in 0..3 {
            for j in 0..3 {
                a[i][j] += r[i] * r[j];
            }
            b[i] += r[i] * z;
        }
        k += 1;
    }
    solve3(a, b)
        .filter(|_| k >= 6)
        .unwrap_or([fallback, 0.0, 0.0])
}

/// Estimates and resolves the sky model. `exclude` marks pixels that say nothing
/// about the sky (saturation).
pub fn estimate(
    data: &[f32],
    exclude: &[bool],
    w: usize,
    h: usize,
    choice: Background,
) -> Result<Sky> {
    let (level, sigma, is_source) = sky_level(data, exclude, w, h)?;
    let b = mesh_box(w, h);
    let constant = |kind| Sky {
        level: if kind == Background::None { 0.0 } else { level },
        sigma,
        model: vec![
            if kind == Background::None {
                0.0
            } else {
                level as f32
            };
            w * h
        ],
        kind,
        free: is_source.iter().map(|s| !s).collect(),
    };
    match choice {
        Background::None | Background::Constant => return Ok(constant(choice)),
        _ => {}
    }
    let skip: Vec<bool> = is_source
        .iter()
        .zip(exclude)
        .map(|(a, b)| *a || *b)
        .collect();
    let (_, _, nodes) = mesh_nodes(data, &skip, w, h, b, None);
    if choice == Background::Plane {
        let p = plane_from(&nodes, level);
        let model: Vec<f32> = (0..w * h)
            .map(|i| (p[0] + p[1] * (i % w) as f64 + p[2] * (i / w) as f64) as f32)
            .collect();
        let lvl = model.iter().map(|&v| v as f64).sum::<f64>() / (w * h) as f64;
        return Ok(Sky {
            level: lvl,
            sigma,
            model,
            kind: Background::Plane,
            free: is_source.iter().map(|s| !s).collect(),
        });
    }
    // Mesh: first the boxes' clipped modes of every pixel (stars clip away; boxes
    // raised by the nebula stand out of their neighbours and are replaced), then
    // sources are found against that mesh (against a constant a gradient makes half
    // the frame look like a source) and the mesh made again without them, twice.
    // The mode estimator 2.5 median - 1.5 mean scatters by about 2.1 sigma / sqrt(n)
    // for Gaussian noise; a little more allows for other noise.
    let node_err = |k: usize| 2.5 * sigma / (k.max(1) as f64).sqrt();
    let (nx, ny, nodes) = mesh_nodes(data, exclude, w, h, b, None);
    let mut vals: Vec<f64> = nodes.iter().map(|n| n.2).collect();
    if !repair(nx, ny, &mut vals, 5.0 * node_err(b * b / 3)) {
        return Ok(constant(Background::Constant));
    }
    let mut model = interpolate(nx, ny, b, &vals, w, h);
    let mut sigma2 = sigma;
    let mut free: Vec<bool> = is_source.iter().map(|s| !s).collect();
    let mut nodes = nodes;
    for _ in 0..2 {
        let flat: Vec<f32> = data.iter().zip(&model).map(|(&v, &m)| v - m).collect();
        let (_, s2, src) = sky_level(&flat, exclude, w, h)?;
        sigma2 = s2;
        free = src.iter().map(|s| !s).collect();
        let skip: Vec<bool> = src.iter().zip(exclude).map(|(a, b)| *a || *b).collect();
        let (_, _, nd) = mesh_nodes(data, &skip, w, h, b, Some(&model));
        let mut v: Vec<f64> = nd.iter().map(|n| n.2).collect();
        // A crowded field can leave no box free of sources: the clipped modes of
        // every pixel are then the best there is.
        if !repair(nx, ny, &mut v, 5.0 * node_err(b * b / 3)) {
            break;
        }
        nodes = nd;
        vals = v;
        model = interpolate(nx, ny, b, &vals, w, h);
    }
    // Auto: a mesh only where the nodes differ from one level by more than their
    // own estimation noise would make them.
    if choice == Background::Auto {
        // Fewer than four boxes a side cannot tell a gradient from a nebula that
        // fills the middle of a small frame: on a 64² frame (3 x 3 boxes of 24 px)
        // the nebula raised every box, and the mesh took 2.5 sigma from the target's
        // centre (shared/frames ideal_twostars32), where the frame's constant level
        // is right to 0.1 sigma.
        if nx < 4 || ny < 4 {
            return Ok(constant(Background::Constant));
        }
        let def: Vec<(f64, usize)> = nodes
            .iter()
            .filter(|n| n.2.is_finite())
            .map(|n| (n.2, n.3))
            .collect();
        let mean = def.iter().map(|d| d.0).sum::<f64>() / def.len().max(1) as f64;
        let chi2 = def
            .iter()
            .map(|d| ((d.0 - mean) / node_err(d.1)).powi(2))
            .sum::<f64>()
            / def.len().max(1) as f64;
        let spread = def.iter().map(|d| (d.0 - mean).abs()).fold(0.0, f64::max);
        if def.len() < 4 || chi2 < 4.0 || spread < 0.05 * sigma2 {
            return Ok(constant(Background::Constant));
        }
    }
    let lvl = model.iter().map(|&v| v as f64).sum::<f64>() / (w * h) as f64;
    Ok(Sky {
        level: lvl,
        sigma: sigma2,
        model,
        kind: Background::Mesh,
        free,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mesh_follows_a_gradient_and_auto_keeps_a_flat_sky_constant() {
        let (w, h) = (192, 160);
        let mut s = 99u64;
        let mut noise = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        // Nearly Gaussian, sigma 1: the sum of four uniforms.
        let mut noise = move || (0..4).map(|_| noise()).sum::<f64>() * 1.732 - 2.0 * 1.732;
        let ramp: Vec<f32> = (0..w * h)
            .map(|i| (100.0 + 0.2 * (i % w) as f64 - 0.1 * (i / w) as f64 + noise()) as f32)
            .collect();
        let none = vec![false; w * h];
        let sky = estimate(&ramp, &none, w, h, Background::Auto).unwrap();
        assert_eq!(sky.kind, Background::Mesh);
        // Within 0.1 sigma inside; the corners are extrapolated from the outer
        // nodes (within 2 sigma: the ramp spans 54 sigma).
        for &(x, y, tol) in &[
            (0usize, 0usize, 2.0),
            (191, 0, 2.0),
            (96, 80, 0.1),
            (191, 159, 2.0),
            (60, 50, 0.3),
        ] {
            let truth = 100.0 + 0.2 * x as f64 - 0.1 * y as f64;
            let got = sky.model[y * w + x] as f64;
            assert!((got - truth).abs() < tol, "({x},{y}): {got} vs {truth}");
        }
        let flat: Vec<f32> = (0..w * h).map(|_| (100.0 + noise()) as f32).collect();
        let sky = estimate(&flat, &none, w, h, Background::Auto).unwrap();
        assert_eq!(sky.kind, Background::Constant);
        assert!((sky.level - 100.0).abs() < 0.05);
        // A 64² frame whose middle a nebula fills (3 x 3 boxes): a constant sky, at
        // the true level.
        let n = 64;
        let bump: Vec<f32> = (0..n * n)
            .map(|i| {
                let (x, y) = ((i % n) as f64 - 31.5, (i / n) as f64 - 31.5);
                (100.0 + 200.0 * (-(x * x + y * y) / 72.0).exp() + noise()) as f32
            })
            .collect();
        let sky = estimate(&bump, &vec![false; n * n], n, n, Background::Auto).unwrap();
        assert_eq!(sky.kind, Background::Constant);
        assert!((sky.level - 100.0).abs() < 0.1, "{}", sky.level);
    }
}
