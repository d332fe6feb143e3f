//! The priors of the fit (`optimize::Prior`), written once: each prior's value, its
//! gradient and Hessian diagonal (the objective of the gradient fit,
//! `fit::objective`), and the change of its sum when one voxel changes (Powell's line
//! search, `fit::optimize`). `kernels/prior.cl` is the OpenCL twin of
//! `local_change` (the device line search), and `opencl_code` its build option;
//! `tests/prior.rs` holds them all together: finite differences of the value against
//! the gradient and the curvature, the local change against the difference of two
//! sums, and the kernel against the Rust.
//!
//! Every prior is a sum over the six-neighbour pairs of the cube (each pair once) of a
//! function of the pair's difference in optical depth, `τ = κ ρ h`:
//!
//! - smooth: `d²`;
//! - tv: `|d|`; for a gradient method smoothed to `sqrt(d² + ε²) - ε` (`TV_EPSILON`),
//!   Powell's line search (no derivative) takes it exact (ε = 0);
//! - mass: `Σ τ` (no pairs).
//!
//! The objective works in optical depth; Powell keeps densities, so its sum and local
//! change take a `scale` (κ h) from density to optical depth, applied as Powell always
//! has (the factorised differences below keep its results bit for bit).

use super::optimize::Prior;
use rayon::prelude::*;

/// Smoothing of the total-variation prior for a gradient method:
/// `|d| ≈ sqrt(d² + ε²) - ε`, in optical depth per voxel. 1e-3 is far below any
/// contrast the image shows and keeps the curvature finite where neighbours agree.
pub const TV_EPSILON: f64 = 1e-3;

/// Whether a voxel's prior term reads its neighbours (the pair priors): Powell's runs
/// of independent voxels must then keep neighbours' columns apart.
pub fn reads_neighbours(prior: Prior) -> bool {
    matches!(prior, Prior::Smooth | Prior::Tv)
}

/// The `PRIOR` build option of `kernels/prior.cl`.
pub fn opencl_code(prior: Prior) -> u32 {
    match prior {
        // The field's ½|ξ|² lives in its own coordinates (`fit::field`); Powell
        // refuses it at the settings, so the kernel has no term for it.
        Prior::None | Prior::Field => 0,
        Prior::Smooth => 1,
        Prior::Tv => 2,
        Prior::Mass => 3,
    }
}

/// One pair's term and its derivative in `d = τ_a - τ_b`; `epsilon` smooths tv
/// (0: exact). Pair priors only.
pub fn pair(prior: Prior, epsilon: f64, d: f64) -> (f64, f64) {
    match prior {
        Prior::Tv if epsilon > 0.0 => {
            let s = (d * d + epsilon * epsilon).sqrt();
            (s - epsilon, d / s)
        }
        Prior::Tv => (d.abs(), d.signum() * (d != 0.0) as u8 as f64),
        _ => (d * d, 2.0 * d),
    }
}

/// One pair's second derivative in `d`: smooth 2, smoothed tv ε²/(d²+ε²)^{3/2}.
pub fn pair_curvature(prior: Prior, epsilon: f64, d: f64) -> f64 {
    match prior {
        Prior::Tv => {
            let e2 = epsilon * epsilon;
            e2 / (d * d + e2).powf(1.5)
        }
        _ => 2.0,
    }
}

/// Calls `f(u, forward)` for each six-neighbour `u` of voxel `v` of an `n³` cube:
/// `forward` for the +x, +y, +z ones (the pairs `v` owns, so each pair is counted
/// once), then the -x, -y, -z ones.
#[inline]
fn neighbours(n: usize, v: usize, mut f: impl FnMut(usize, bool)) {
    let nxy = n * n;
    let (px, py, pz) = (v % n, (v / n) % n, v / nxy);
    if px + 1 < n {
        f(v + 1, true)
    }
    if py + 1 < n {
        f(v + n, true)
    }
    if pz + 1 < n {
        f(v + nxy, true)
    }
    if px > 0 {
        f(v - 1, false)
    }
    if py > 0 {
        f(v - n, false)
    }
    if pz > 0 {
        f(v - nxy, false)
    }
}

/// R(x) per unit of λ for optical depths `x` on an `n³` cube (tv smoothed by
/// `TV_EPSILON`), adding λ ∂R/∂x to `grad` when given. Parallel over voxels and
/// deterministic: each voxel sums its own pairs, then the voxels are summed in order.
pub fn value_and_gradient(
    prior: Prior,
    lambda: f64,
    n: usize,
    x: &[f64],
    grad: Option<&mut Vec<f64>>,
) -> f64 {
    match prior {
        // The field's ½|ξ|² lives in its own coordinates (`fit::field`).
        Prior::None | Prior::Field => 0.0,
        Prior::Mass => {
            if let Some(g) = grad {
                g.par_iter_mut().for_each(|v| *v += lambda);
            }
            x.iter().sum()
        }
        Prior::Smooth | Prior::Tv => {
            // Per voxel: the pairs to its +x, +y, +z neighbours (value), and the
            // derivative of every pair it belongs to (gathered, so it is parallel
            // and deterministic).
            let per_voxel: Vec<(f64, f64)> = (0..x.len())
                .into_par_iter()
                .map(|v| {
                    let (mut val, mut der) = (0.0, 0.0);
                    neighbours(n, v, |u, forward| {
                        let (p, dp) = pair(prior, TV_EPSILON, x[v] - x[u]);
                        if forward {
                            val += p;
                        }
                        der += dp;
                    });
                    (val, der)
                })
                .collect();
            if let Some(g) = grad {
                g.par_iter_mut()
                    .zip(per_voxel.par_iter())
                    .for_each(|(g, (_, d))| *g += lambda * d);
            }
            per_voxel.iter().map(|(v, _)| v).sum()
        }
    }
}

/// Adds λ times the prior's Hessian diagonal at `x` to `c`: smooth 2 per neighbour,
/// tv its smoothed curvature per neighbour, mass none.
pub fn add_curvature(prior: Prior, lambda: f64, n: usize, x: &[f64], c: &mut [f64]) {
    if lambda == 0.0 || !reads_neighbours(prior) {
        return;
    }
    c.par_iter_mut().enumerate().for_each(|(v, c)| {
        let mut acc = 0.0;
        neighbours(n, v, |u, _| {
            acc += pair_curvature(prior, TV_EPSILON, x[v] - x[u]);
        });
        *c += lambda * acc;
    });
}

/// R per unit of λ for densities `u` on an `n³` cube, optical depth `scale · u`, tv
/// exact: Powell's sum (its start of λ reads it), pair by pair in scanline order.
pub fn sum(prior: Prior, n: usize, scale: f64, u: &[f32]) -> f64 {
    let tau = |i: usize| scale * u[i] as f64;
    match prior {
        Prior::None | Prior::Field => 0.0,
        Prior::Mass => (0..u.len()).map(tau).sum(),
        Prior::Smooth | Prior::Tv => {
            let mut s = 0.0;
            for v in 0..u.len() {
                neighbours(n, v, |w, forward| {
                    if forward {
                        s += pair(prior, 0.0, tau(v) - tau(w)).0;
                    }
                });
            }
            s
        }
    }
}

/// λ times the change of `sum` when voxel `v` goes from its density `u(v)` to `x`,
/// the densities being `u` (tv exact): it reads v's six neighbours only, so it stays
/// as local as Powell's footprints. `kernels/prior.cl`'s `prior_delta` is this, line
/// for line.
pub fn local_change(
    prior: Prior,
    lambda: f64,
    scale: f64,
    n: usize,
    v: usize,
    x: f64,
    u: impl Fn(usize) -> f64,
) -> f64 {
    if lambda == 0.0 {
        return 0.0;
    }
    let x0 = u(v);
    let kh = scale;
    match prior {
        Prior::None | Prior::Field => 0.0,
        Prior::Mass => lambda * kh * (x - x0),
        Prior::Smooth | Prior::Tv => {
            // Neighbours in the order -x, +x, -y, +y, -z, +z (the kernel's).
            let nxy = n * n;
            let (px, py, pz) = (v % n, (v / n) % n, v / nxy);
            let mut s = 0.0;
            let mut add = |w: usize| {
                let r = u(w);
                s += if prior == Prior::Smooth {
                    // (x - r)² - (x0 - r)², factorised
                    kh * kh * (x - x0) * (x + x0 - 2.0 * r)
                } else {
                    kh * ((x - r).abs() - (x0 - r).abs())
                };
            };
            if px > 0 {
                add(v - 1)
            }
            if px + 1 < n {
                add(v + 1)
            }
            if py > 0 {
                add(v - n)
            }
            if py + 1 < n {
                add(v + n)
            }
            if pz > 0 {
                add(v - nxy)
            }
            if pz + 1 < n {
                add(v + nxy)
            }
            lambda * s
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small random field (deterministic), values in [0, 2), some exact ties.
    fn field(n: usize, seed: u64) -> Vec<f64> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n * n * n)
            .map(|i| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                if i % 7 == 3 {
                    0.5
                } else {
                    2.0 * ((s >> 11) as f64 / (1u64 << 53) as f64)
                }
            })
            .collect()
    }

    const PRIORS: [Prior; 3] = [Prior::Smooth, Prior::Tv, Prior::Mass];

    /// The gradient is the value's derivative: central differences (step 1e-6, the
    /// smoothed tv's curvature is at most 1/ε = 1000, so the error is below 1e-9) on
    /// voxels at a corner, an edge, a face and inside.
    #[test]
    fn the_gradient_is_the_values_derivative() {
        let n = 5;
        let x = field(n, 1);
        for prior in PRIORS {
            let mut g = vec![0.0; x.len()];
            value_and_gradient(prior, 1.0, n, &x, Some(&mut g));
            for v in [0, 2, 7, 31, 62, 124] {
                let h = 1e-6;
                let at = |d: f64| {
                    let mut y = x.clone();
                    y[v] += d;
                    value_and_gradient(prior, 1.0, n, &y, None)
                };
                let fd = (at(h) - at(-h)) / (2.0 * h);
                assert!(
                    (fd - g[v]).abs() < 1e-6 * (1.0 + g[v].abs()),
                    "{prior} v {v}: {fd} vs {}",
                    g[v]
                );
            }
        }
    }

    /// The curvature is the gradient's derivative on the diagonal.
    #[test]
    fn the_curvature_is_the_gradients_derivative() {
        let n = 4;
        let x = field(n, 2);
        for prior in [Prior::Smooth, Prior::Tv] {
            let mut c = vec![0.0; x.len()];
            add_curvature(prior, 1.0, n, &x, &mut c);
            for v in [0, 5, 21, 63] {
                let h = 1e-7;
                let grad_at = |d: f64| {
                    let mut y = x.clone();
                    y[v] += d;
                    let mut g = vec![0.0; y.len()];
                    value_and_gradient(prior, 1.0, n, &y, Some(&mut g));
                    g[v]
                };
                let fd = (grad_at(h) - grad_at(-h)) / (2.0 * h);
                assert!(
                    (fd - c[v]).abs() < 1e-5 * (1.0 + c[v].abs()),
                    "{prior} v {v}: {fd} vs {}",
                    c[v]
                );
            }
        }
        // Smooth: exactly 2 per neighbour (a corner has 3, the inside of a 4³ cube 6).
        let mut c = vec![0.0; x.len()];
        add_curvature(Prior::Smooth, 0.5, n, &x, &mut c);
        assert_eq!((c[0], c[21]), (3.0, 6.0));
    }

    /// Powell's local change is the change of Powell's sum, to rounding, and λ-linear.
    #[test]
    fn the_local_change_is_the_change_of_the_sum() {
        let n = 5;
        let kh = 0.37;
        let u: Vec<f32> = field(n, 3).iter().map(|&v| v as f32).collect();
        for prior in PRIORS {
            let before = sum(prior, n, kh, &u);
            for (v, x) in [(0, 1.7f32), (12, 0.0), (62, 0.5), (124, 3.25), (80, u[81])] {
                let mut w = u.clone();
                w[v] = x;
                let diff = sum(prior, n, kh, &w) - before;
                let local = local_change(prior, 2.5, kh, n, v, x as f64, |k| u[k] as f64);
                assert!(
                    (local / 2.5 - diff).abs() < 1e-12 * (1.0 + before.abs()),
                    "{prior} v {v}: {local} vs {diff}"
                );
            }
        }
        assert_eq!(
            local_change(Prior::Smooth, 0.0, kh, n, 3, 1.0, |_| 1.0),
            0.0
        );
        assert_eq!(local_change(Prior::None, 1.0, kh, n, 3, 1.0, |_| 1.0), 0.0);
    }

    /// Powell's sum (densities, exact tv, scanline order) and the objective's value
    /// (optical depths, smoothed tv, per voxel) are one prior: equal to rounding for
    /// smooth and mass; the smoothed tv lies below the exact by at most ε per pair.
    #[test]
    fn powells_sum_is_the_objectives_value() {
        let n = 6;
        let kh = 0.21;
        let u: Vec<f32> = field(n, 4).iter().map(|&v| v as f32).collect();
        let x: Vec<f64> = u.iter().map(|&r| kh * r as f64).collect();
        let pairs = (3 * n * n * (n - 1)) as f64;
        for prior in PRIORS {
            let a = sum(prior, n, kh, &u);
            let b = value_and_gradient(prior, 1.0, n, &x, None);
            if prior == Prior::Tv {
                assert!(b <= a && a - b <= TV_EPSILON * pairs, "{a} {b}");
                assert!(a - b > 0.0);
            } else {
                assert!((a - b).abs() <= 1e-12 * a.abs(), "{prior}: {a} {b}");
            }
        }
    }
}
